//! `N` environments stepped in parallel with rayon. Each environment owns its random stream,
//! and the curriculum sees finished episodes in environment order, so a run is the same for a
//! seed whatever the thread count.

use std::sync::Arc;

use rayon::prelude::*;

use super::env::{EnvConfig, NavEnv, Outcome, StepResult};
use super::terrain::Terrain;
use crate::curriculum::Curriculum;
use navheads_controller::config::ConfigError;
use navheads_controller::costmap::CELLS;

/// Environments sharing one terrain, spread over its tiles.
pub struct VecEnv {
    envs: Vec<NavEnv>,
    curriculum: Curriculum,
}

/// The batched observation of every environment.
#[derive(Debug, Clone, PartialEq)]
pub struct Observations {
    /// `N · 128 · 128` policy-orientation costmaps.
    pub visual: Vec<f32>,
    /// `N · 2` encoded goals.
    pub state: Vec<f32>,
}

impl Observations {
    /// Zeroed buffers for `n` environments.
    pub fn zeros(n: usize) -> Self {
        Self {
            visual: vec![0.0; n * CELLS],
            state: vec![0.0; n * 2],
        }
    }

    /// Environments held.
    pub fn len(&self) -> usize {
        self.state.len() / 2
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.state.is_empty()
    }
}

impl VecEnv {
    /// `n` environments, environment `k` at tile `k mod tiles` with stream `k` of `seed`,
    /// reset to the curriculum's goal range.
    pub fn new(
        cfg: &EnvConfig,
        terrain: Arc<Terrain>,
        n: usize,
        seed: u64,
        curriculum: Curriculum,
    ) -> Result<Self, ConfigError> {
        let mut envs = (0..n)
            .map(|k| NavEnv::new(cfg.clone(), terrain.clone(), k, seed, k as u64))
            .collect::<Result<Vec<_>, _>>()?;
        let range = curriculum.goal_range();
        envs.par_iter_mut().for_each(|e| e.reset_random(range));
        Ok(Self { envs, curriculum })
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// True without environments.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// The environments.
    pub fn envs(&self) -> &[NavEnv] {
        &self.envs
    }

    /// The curriculum state.
    pub fn curriculum(&self) -> Curriculum {
        self.curriculum
    }

    /// Writes every environment's observation into `obs`.
    pub fn observe(&self, obs: &mut Observations) {
        obs.visual
            .par_chunks_mut(CELLS)
            .zip(obs.state.par_chunks_mut(2))
            .zip(&self.envs)
            .for_each(|((v, s), e)| e.observe(v, s));
    }

    /// Steps every environment with its action; finished episodes feed the curriculum and
    /// restart. Returns each environment's step result.
    pub fn step(&mut self, actions: &[[f32; 2]]) -> Vec<StepResult> {
        let results: Vec<StepResult> = self
            .envs
            .par_iter_mut()
            .zip(actions)
            .map(|(e, &a)| e.step(a))
            .collect();
        for r in &results {
            if let Some(o) = r.outcome {
                self.curriculum.record(o == Outcome::Success);
            }
        }
        let range = self.curriculum.goal_range();
        self.envs
            .par_iter_mut()
            .zip(&results)
            .filter(|(_, r)| r.outcome.is_some())
            .for_each(|(e, _)| e.reset_random(range));
        results
    }
}

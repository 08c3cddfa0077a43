//! The training run: DAgger rounds from the A* expert (behaviour cloning on the aggregated
//! data), then PPO updates, checkpointed after every iteration so a run can stop and resume.
//!
//! Files in the run directory: `checkpoint.safetensors` (actor `policy.*`, critic `value.*`,
//! `log_std_parameter`), `state.json` ([`TrainState`]), `log.csv`, `curve.png`, and
//! `actor.safetensors` (the latest actor alone, f16, paper tensor names: what ships).
//!
//! Reproducibility: a run from scratch is a pure function of the config (seeded environments,
//! seeded sampling, seeded init; candle's CPU kernels are deterministic for a thread count). A
//! resumed run restarts its environments and its DAgger dataset, so it is reproducible from its
//! checkpoint but not identical to an uninterrupted run. The optimizer moments restart too.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Init, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::dataset::Dataset;
use super::expert::{ClearanceMap, Expert, ExpertConfig};
use super::log::{self, LogRow, PlotError};
use super::ppo::{self, PpoConfig, RunningScaler};
use navheads_controller::config::{Check, ConfigError};
use navheads_controller::costmap::{CELLS, GRID};
use navheads_controller::policy::{
    ACTION_DIM, Actor, Critic, PolicyConfig, PolicyError, seed_varmap,
};
use navheads_sim::curriculum::Curriculum;
use navheads_sim::{EnvConfig, LidarConfig, Observations, Outcome, Terrain, TerrainConfig, VecEnv};

// The random numbers of a run, all from `TrainConfig::seed`. Each stage seeds its environments
// when it starts (or resumes) with the seed plus an offset (environment k takes ChaCha8 stream k
// of it), and each DAgger round and PPO iteration draws its sampling from a ChaCha8 stream of
// its own. The offsets only keep these sequences apart; changing one changes every run.

/// Seeds apart per round (per iteration) a stage starts at: DAgger's environments, started at
/// round r, are seeded `seed + r · ENV_SEED_STRIDE`.
const ENV_SEED_STRIDE: u64 = 1000;
/// PPO's environments, started at iteration i, are seeded
/// `seed + PPO_ENV_SEED_OFFSET + i · ENV_SEED_STRIDE`: 7919 (the 1000th prime) is no multiple of
/// the stride, so they never reuse a DAgger round's seed.
const PPO_ENV_SEED_OFFSET: u64 = 7919;
/// DAgger round r's expert-or-learner draws and mini-batch shuffles: stream
/// `BC_SAMPLING_STREAM + r`.
const BC_SAMPLING_STREAM: u64 = 10_000;
/// PPO iteration i's action noise and mini-batch shuffles: stream `PPO_SAMPLING_STREAM + i`,
/// 10,000 iterations clear of DAgger's.
const PPO_SAMPLING_STREAM: u64 = 20_000;

/// Training parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Seed of weights, environments and sampling. Default 42 (the paper's).
    pub seed: u64,
    /// Parallel environments. Default 16.
    pub envs: usize,
    /// DAgger rounds. Default 6.
    pub bc_rounds: usize,
    /// Control steps per environment per DAgger round. Default 128.
    pub bc_steps: usize,
    /// Probability of executing the expert's action in round k is `bc_beta^(k + bc_beta_offset)`
    /// (with offset 0, round 0 is pure expert). Default 0.5.
    pub bc_beta: f64,
    /// Rounds added to k in that exponent. Default 0. Set it ≥ 1 when cloning starts from a trained
    /// actor (`--init-actor`): its first round should already gather the states that actor visits,
    /// which is what DAgger adds over plain cloning, not the expert's own.
    pub bc_beta_offset: u32,
    /// Passes over the aggregated data per round. Default 2.
    pub bc_epochs: usize,
    /// Behaviour-cloning mini-batch. Default 64.
    pub bc_batch: usize,
    /// Behaviour-cloning learning rate (AdamW). Default 5e-4.
    pub bc_learning_rate: f64,
    /// Samples kept in the DAgger dataset. Default 20000.
    pub dataset_capacity: usize,
    /// PPO updates after cloning. Default 0.
    pub ppo_iterations: usize,
    /// log σ of the policy Gaussian when PPO starts from a cloned actor. Default −1.0.
    pub ppo_initial_log_std: f64,
    /// Curriculum level PPO starts at (a cloned actor already handles long goals). Default 0.
    pub ppo_initial_level: f64,
    /// PPO settings.
    pub ppo: PpoConfig,
    /// Horizontal LiDAR step in training (degrees). Default 0.2: with the range cut to 4.6 m
    /// and no ground returns it gives the full scan's costmaps exactly (`tests/lidar.rs`).
    pub lidar_azimuth_step_deg: f64,
    /// Floor of the encoded goal's norm while training ([`PolicyConfig::min_goal_norm`]).
    /// Default None: the paper's training encoding. 0.25 trains on the encoding the robot runs
    /// (`docs/conventions.md#goal-encoding-and-its-025-floor`), under which goals nearer than 5 m keep the magnitude of a 5 m goal.
    pub min_goal_norm: Option<f64>,
    /// The expert.
    pub expert: ExpertConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            seed: 42,
            envs: 16,
            bc_rounds: 6,
            bc_steps: 128,
            bc_beta: 0.5,
            bc_beta_offset: 0,
            bc_epochs: 2,
            bc_batch: 64,
            bc_learning_rate: 5e-4,
            dataset_capacity: 20_000,
            ppo_iterations: 0,
            ppo_initial_log_std: -1.0,
            ppo_initial_level: 0.0,
            ppo: PpoConfig::default(),
            lidar_azimuth_step_deg: 0.2,
            min_goal_norm: None,
            expert: ExpertConfig::default(),
        }
    }
}

impl TrainConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = Check("TrainConfig");
        c.positive("envs", self.envs as f64)?;
        c.fraction("bc_beta", self.bc_beta)?;
        c.positive("bc_batch", self.bc_batch as f64)?;
        c.positive("bc_learning_rate", self.bc_learning_rate)?;
        c.positive("dataset_capacity", self.dataset_capacity as f64)?;
        c.positive("lidar_azimuth_step_deg", self.lidar_azimuth_step_deg)?;
        self.env_config().policy.validate()?;
        self.ppo.validate()?;
        self.expert.validate()
    }

    /// β of DAgger round `round`: the probability that the expert's action is executed.
    pub fn expert_probability(&self, round: usize) -> f64 {
        let exponent = (round as u64).saturating_add(u64::from(self.bc_beta_offset));
        self.bc_beta
            .powi(i32::try_from(exponent).unwrap_or(i32::MAX))
    }

    /// The environment used for training: the reduced LiDAR and the configured goal encoding,
    /// everything else as specified.
    pub fn env_config(&self) -> EnvConfig {
        EnvConfig {
            lidar: LidarConfig::reduced(self.lidar_azimuth_step_deg),
            policy: PolicyConfig {
                min_goal_norm: self.min_goal_norm,
                ..PolicyConfig::simulation()
            },
            ..EnvConfig::default()
        }
    }
}

/// Where a run stands; saved next to every checkpoint.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// DAgger rounds done.
    pub bc_rounds_done: usize,
    /// PPO updates done.
    pub ppo_iterations_done: usize,
    /// Environment steps so far.
    pub timesteps: u64,
    /// Current PPO learning rate.
    pub learning_rate: f64,
    /// Curriculum state.
    pub curriculum: Curriculum,
    /// The value standardiser.
    pub value_scaler: RunningScaler,
    /// Wall time so far (s).
    pub wall_s: f64,
    /// The config the run was started with.
    pub config: Option<TrainConfig>,
}

/// Errors of a training run.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A bad parameter.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A tensor operation failed.
    #[error("training {context}: {source}")]
    Candle {
        context: &'static str,
        source: candle_core::Error,
    },
    /// A network failed to seed or run.
    #[error("training: {0}")]
    Policy(#[from] PolicyError),
    /// A run file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The run state did not (de)serialize.
    #[error("{}: {source}", path.display())]
    State {
        path: PathBuf,
        source: serde_json::Error,
    },
    /// A checkpoint or actor file could not be read or written.
    #[error("{}: {source}", path.display())]
    Checkpoint {
        path: PathBuf,
        source: candle_core::Error,
    },
    /// The actor file lacks one of the actor's tensors.
    #[error("{}: no tensor named `{name}`", path.display())]
    MissingTensor { path: PathBuf, name: String },
    /// The learning curve could not be drawn.
    #[error(transparent)]
    Plot(#[from] PlotError),
    /// The run folder is not in a state this call can work from.
    #[error("{}: {reason}", path.display())]
    Run { path: PathBuf, reason: &'static str },
}

fn cx(context: &'static str) -> impl FnOnce(candle_core::Error) -> TrainError {
    move |source| TrainError::Candle { context, source }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn state_err(path: &Path) -> impl FnOnce(serde_json::Error) -> TrainError + '_ {
    move |source| TrainError::State {
        path: path.to_path_buf(),
        source,
    }
}

fn checkpoint_err(path: &Path) -> impl FnOnce(candle_core::Error) -> TrainError + '_ {
    move |source| TrainError::Checkpoint {
        path: path.to_path_buf(),
        source,
    }
}

/// Actor, critic and log σ on one VarMap.
pub struct Models {
    varmap: VarMap,
    /// The actor (`policy.*`).
    pub actor: Actor,
    /// The critic (`value.*`).
    pub critic: Critic,
    /// log σ of the action Gaussian.
    pub log_std: Var,
    device: Device,
}

impl Models {
    /// Seeded networks (actor from `seed`, critic from `seed + 1`), log σ = 0.
    pub fn seeded(seed: u64, device: &Device) -> Result<Self, TrainError> {
        let varmap = VarMap::new();
        seed_varmap(&varmap, "policy", ACTION_DIM, seed, device)?;
        seed_varmap(&varmap, "value", 1, seed + 1, device)?;
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
        let actor = Actor::new(vb.pp("policy")).map_err(cx("actor"))?;
        let critic = Critic::new(vb.pp("value")).map_err(cx("critic"))?;
        varmap
            .get(
                ACTION_DIM,
                "log_std_parameter",
                Init::Const(0.0),
                DType::F32,
                device,
            )
            .map_err(cx("log std"))?;
        let log_std =
            varmap.data().lock().unwrap_or_else(|e| e.into_inner())["log_std_parameter"].clone();
        Ok(Self {
            varmap,
            actor,
            critic,
            log_std,
            device: device.clone(),
        })
    }

    /// The vars whose names start with `prefix`, in name order.
    pub fn vars(&self, prefix: &str) -> Vec<Var> {
        let data = self.varmap.data().lock().unwrap_or_else(|e| e.into_inner());
        let mut named: Vec<(&String, &Var)> =
            data.iter().filter(|(k, _)| k.starts_with(prefix)).collect();
        named.sort_by(|a, b| a.0.cmp(b.0));
        named.into_iter().map(|(_, v)| v.clone()).collect()
    }

    /// Saves every var.
    pub fn save(&self, path: &Path) -> Result<(), TrainError> {
        self.varmap.save(path).map_err(checkpoint_err(path))
    }

    /// Overwrites the vars from a checkpoint.
    pub fn load(&mut self, path: &Path) -> Result<(), TrainError> {
        self.varmap.load(path).map_err(checkpoint_err(path))
    }

    /// Sets the actor's weights from an actor file with the paper's tensor names (f16 or f32),
    /// e.g. the shipped policy, so PPO can fine-tune it.
    pub fn load_actor(&mut self, path: &Path) -> Result<(), TrainError> {
        let tensors =
            candle_core::safetensors::load(path, &self.device).map_err(checkpoint_err(path))?;
        let data = self.varmap.data().lock().unwrap_or_else(|e| e.into_inner());
        for (name, var) in data.iter() {
            if let Some(bare) = name.strip_prefix("policy.") {
                let t = tensors.get(bare).ok_or_else(|| TrainError::MissingTensor {
                    path: path.to_path_buf(),
                    name: bare.to_string(),
                })?;
                let t = t.to_dtype(DType::F32).map_err(cx("actor dtype"))?;
                var.set(&t).map_err(checkpoint_err(path))?;
            }
        }
        Ok(())
    }

    /// Writes the actor alone with the paper's tensor names, in f16.
    pub fn export_actor(&self, path: &Path) -> Result<(), TrainError> {
        let data = self.varmap.data().lock().unwrap_or_else(|e| e.into_inner());
        let mut out: HashMap<String, Tensor> = HashMap::new();
        for (name, var) in data.iter() {
            if let Some(bare) = name.strip_prefix("policy.") {
                out.insert(
                    bare.to_string(),
                    var.as_tensor()
                        .to_dtype(DType::F16)
                        .map_err(cx("f16 export"))?,
                );
            }
        }
        candle_core::safetensors::save(&out, path).map_err(checkpoint_err(path))
    }

    fn tensors(&self, obs: &Observations) -> Result<(Tensor, Tensor), TrainError> {
        let n = obs.len();
        let v =
            Tensor::from_slice(&obs.visual, (n, 1, GRID, GRID), &self.device).map_err(cx("obs"))?;
        let s = Tensor::from_slice(&obs.state, (n, 2), &self.device).map_err(cx("obs"))?;
        Ok((v, s))
    }
}

/// Per-iteration episode bookkeeping.
#[derive(Default)]
struct Episodes {
    running: Vec<f64>,
    returns: Vec<f64>,
    successes: usize,
    collisions: usize,
}

impl Episodes {
    fn new(n: usize) -> Self {
        Self {
            running: vec![0.0; n],
            ..Self::default()
        }
    }

    fn record(&mut self, k: usize, reward: f64, outcome: Option<Outcome>) {
        self.running[k] += reward;
        if let Some(o) = outcome {
            self.returns.push(self.running[k]);
            self.running[k] = 0.0;
            self.successes += usize::from(o == Outcome::Success);
            self.collisions += usize::from(o == Outcome::Collision);
        }
    }

    fn take_row(&mut self) -> (usize, f64, f64, f64) {
        let n = self.returns.len();
        let mean = if n == 0 {
            f64::NAN
        } else {
            self.returns.iter().sum::<f64>() / n as f64
        };
        let nf = n.max(1) as f64;
        let row = (
            n,
            mean,
            self.successes as f64 / nf,
            self.collisions as f64 / nf,
        );
        self.returns.clear();
        self.successes = 0;
        self.collisions = 0;
        row
    }
}

/// A training run in a directory.
pub struct Trainer {
    cfg: TrainConfig,
    dir: PathBuf,
    models: Models,
    state: TrainState,
    terrain: Arc<Terrain>,
    map: Arc<ClearanceMap>,
    dataset: Dataset,
    started: Instant,
    wall_before: f64,
}

/// One line of progress for the caller's progress bar.
#[derive(Debug, Clone)]
pub struct Progress {
    /// The row just logged.
    pub row: LogRow,
    /// Iterations done of the planned total.
    pub done: usize,
    /// The planned total.
    pub total: usize,
}

impl Trainer {
    /// A new run (`resume = false`, the directory must not hold a checkpoint) or the run saved
    /// in `dir` (`resume = true`; its saved config is kept, the iteration counts come from
    /// `cfg`).
    pub fn open(
        cfg: TrainConfig,
        dir: &Path,
        resume: bool,
        terrain_cfg: TerrainConfig,
    ) -> Result<Self, TrainError> {
        cfg.validate()?;
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        let device = Device::Cpu;
        let mut models = Models::seeded(cfg.seed, &device)?;
        let ckpt = dir.join("checkpoint.safetensors");
        let state_path = dir.join("state.json");
        let mut state = TrainState {
            learning_rate: cfg.ppo.learning_rate,
            config: Some(cfg.clone()),
            ..TrainState::default()
        };
        if resume {
            models.load(&ckpt)?;
            let text = std::fs::read_to_string(&state_path).map_err(io_err(&state_path))?;
            state = serde_json::from_str(&text).map_err(state_err(&state_path))?;
        } else if ckpt.exists() {
            return Err(TrainError::Run {
                path: ckpt,
                reason: "a checkpoint exists here; pass --resume or pick another --out",
            });
        }
        let terrain = Arc::new(Terrain::generate(terrain_cfg)?);
        let map = Arc::new(ClearanceMap::new(&terrain, cfg.expert.clone())?);
        let wall_before = state.wall_s;
        Ok(Self {
            dataset: Dataset::new(cfg.dataset_capacity),
            cfg,
            dir: dir.to_path_buf(),
            models,
            state,
            terrain,
            map,
            started: Instant::now(),
            wall_before,
        })
    }

    /// Starts a fresh run from a given actor (its critic stays seeded); a run that has already
    /// trained keeps its own weights.
    pub fn init_actor(&mut self, path: &Path) -> Result<(), TrainError> {
        if self.state.bc_rounds_done + self.state.ppo_iterations_done > 0 {
            return Err(TrainError::Run {
                path: path.to_path_buf(),
                reason: "the run has already trained; --init-actor only starts a fresh run",
            });
        }
        self.models.load_actor(path)
    }

    /// The models being trained.
    pub fn models(&self) -> &Models {
        &self.models
    }

    /// Where the run stands.
    pub fn state(&self) -> &TrainState {
        &self.state
    }

    /// Runs the remaining DAgger rounds, then the remaining PPO updates, checkpointing after
    /// each; `progress` sees every logged row.
    pub fn run(&mut self, mut progress: impl FnMut(&Progress)) -> Result<(), TrainError> {
        let total = self.cfg.bc_rounds + self.cfg.ppo_iterations;
        if self.state.bc_rounds_done < self.cfg.bc_rounds {
            let env_cfg = self.cfg.env_config();
            let stream = self
                .cfg
                .seed
                .wrapping_add(ENV_SEED_STRIDE * self.state.bc_rounds_done as u64);
            let curriculum = Curriculum::at(1.0);
            let mut envs = VecEnv::new(
                &env_cfg,
                self.terrain.clone(),
                self.cfg.envs,
                stream,
                curriculum,
            )?;
            let mut experts = vec![Expert::default(); self.cfg.envs];
            let mut opt = AdamW::new(
                self.models.vars("policy."),
                ParamsAdamW {
                    lr: self.cfg.bc_learning_rate,
                    weight_decay: 0.0,
                    ..ParamsAdamW::default()
                },
            )
            .map_err(cx("optimizer"))?;
            while self.state.bc_rounds_done < self.cfg.bc_rounds {
                let row = self.bc_round(&mut envs, &mut experts, &mut opt)?;
                progress(&Progress {
                    row,
                    done: self.state.bc_rounds_done + self.state.ppo_iterations_done,
                    total,
                });
            }
        }
        if self.state.ppo_iterations_done < self.cfg.ppo_iterations {
            if self.state.ppo_iterations_done == 0 {
                self.models
                    .log_std
                    .set(
                        &Tensor::full(
                            self.cfg.ppo_initial_log_std as f32,
                            ACTION_DIM,
                            &self.models.device,
                        )
                        .map_err(cx("log std"))?,
                    )
                    .map_err(cx("log std"))?;
                self.state.curriculum = Curriculum::at(self.cfg.ppo_initial_level);
            }
            let env_cfg = self.cfg.env_config();
            let stream = self.cfg.seed.wrapping_add(
                PPO_ENV_SEED_OFFSET + ENV_SEED_STRIDE * self.state.ppo_iterations_done as u64,
            );
            let mut envs = VecEnv::new(
                &env_cfg,
                self.terrain.clone(),
                self.cfg.envs,
                stream,
                self.state.curriculum,
            )?;
            let mut vars = self.models.vars("policy.");
            vars.extend(self.models.vars("value."));
            vars.push(self.models.log_std.clone());
            let mut opt = AdamW::new(
                vars.clone(),
                ParamsAdamW {
                    lr: self.state.learning_rate,
                    weight_decay: 0.0,
                    ..ParamsAdamW::default()
                },
            )
            .map_err(cx("optimizer"))?;
            let mut episodes = Episodes::new(self.cfg.envs);
            while self.state.ppo_iterations_done < self.cfg.ppo_iterations {
                let row = self.ppo_iteration(&mut envs, &mut opt, &vars, &mut episodes)?;
                progress(&Progress {
                    row,
                    done: self.state.bc_rounds_done + self.state.ppo_iterations_done,
                    total,
                });
            }
        }
        Ok(())
    }

    fn bc_round(
        &mut self,
        envs: &mut VecEnv,
        experts: &mut [Expert],
        opt: &mut AdamW,
    ) -> Result<LogRow, TrainError> {
        let round = self.state.bc_rounds_done;
        let beta = self.cfg.expert_probability(round);
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed);
        rng.set_stream(BC_SAMPLING_STREAM + round as u64);
        let n = envs.len();
        let mut obs = Observations::zeros(n);
        let mut episodes = Episodes::new(n);
        for _ in 0..self.cfg.bc_steps {
            envs.observe(&mut obs);
            let map = &self.map;
            let labels: Vec<[f32; 2]> = experts
                .par_iter_mut()
                .zip(envs.envs())
                .map(|(x, e)| x.act(map, &e.pose(), e.goal()))
                .collect();
            let learner = if beta < 1.0 {
                Some(self.mean_actions(&obs)?)
            } else {
                None
            };
            let actions: Vec<[f32; 2]> = (0..n)
                .map(|k| match &learner {
                    Some(l) if rng.random::<f64>() >= beta => l[k],
                    _ => labels[k],
                })
                .collect();
            for (k, label) in labels.iter().enumerate() {
                self.dataset.push(
                    &obs.visual[k * CELLS..(k + 1) * CELLS],
                    [obs.state[2 * k], obs.state[2 * k + 1]],
                    *label,
                );
            }
            let results = envs.step(&actions);
            for (k, r) in results.iter().enumerate() {
                episodes.record(k, r.reward, r.outcome);
                if r.outcome.is_some() {
                    experts[k].reset();
                }
            }
            self.state.timesteps += n as u64;
        }
        // Fit the actor's mean to the expert's labels on the aggregated data.
        let mut losses = Vec::new();
        for _ in 0..self.cfg.bc_epochs {
            let order = self.dataset.shuffled(&mut rng);
            for chunk in order.chunks(self.cfg.bc_batch) {
                let (v, s, a) = self.dataset.batch(chunk);
                let b = chunk.len();
                let dev = &self.models.device;
                let v = Tensor::from_vec(v, (b, 1, GRID, GRID), dev).map_err(cx("bc batch"))?;
                let s = Tensor::from_vec(s, (b, 2), dev).map_err(cx("bc batch"))?;
                let a = Tensor::from_vec(a, (b, 2), dev).map_err(cx("bc batch"))?;
                let mean = self
                    .models
                    .actor
                    .forward(&v, &s)
                    .map_err(TrainError::from)?;
                let loss = mean
                    .sub(&a)
                    .and_then(|d| d.sqr())
                    .and_then(|d| d.mean_all())
                    .map_err(cx("bc loss"))?;
                losses.push(f64::from(loss.to_scalar::<f32>().map_err(cx("bc loss"))?));
                opt.backward_step(&loss).map_err(cx("bc step"))?;
            }
        }
        self.state.bc_rounds_done += 1;
        let (count, mean_return, sr, cr) = episodes.take_row();
        let tail = losses
            .len()
            .saturating_sub(losses.len() / 4)
            .min(losses.len().saturating_sub(1));
        let bc_loss = losses[tail..].iter().sum::<f64>() / losses[tail..].len().max(1) as f64;
        let row = LogRow {
            iteration: self.state.bc_rounds_done + self.state.ppo_iterations_done,
            stage: "bc".into(),
            timesteps: self.state.timesteps,
            episodes: count,
            mean_return,
            success_rate: sr,
            collision_rate: cr,
            bc_loss,
            learning_rate: self.cfg.bc_learning_rate,
            curriculum: envs.curriculum().level,
            ..LogRow::default()
        };
        self.finish_iteration(row)
    }

    fn mean_actions(&self, obs: &Observations) -> Result<Vec<[f32; 2]>, TrainError> {
        let (v, s) = self.models.tensors(obs)?;
        let a = self
            .models
            .actor
            .forward(&v, &s)
            .map_err(TrainError::from)?
            .to_vec2::<f32>()
            .map_err(cx("actions"))?;
        Ok(a.into_iter().map(|r| [r[0], r[1]]).collect())
    }

    fn values(&self, obs: &Observations) -> Result<Vec<f32>, TrainError> {
        let (v, s) = self.models.tensors(obs)?;
        let out = self
            .models
            .critic
            .forward(&v, &s)
            .map_err(TrainError::from)?
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(cx("values"))?;
        Ok(out
            .into_iter()
            .map(|x| self.state.value_scaler.denormalize(x))
            .collect())
    }

    /// One PPO iteration: a rollout, its GAE targets, the update, the logged row.
    fn ppo_iteration(
        &mut self,
        envs: &mut VecEnv,
        opt: &mut AdamW,
        vars: &[Var],
        episodes: &mut Episodes,
    ) -> Result<LogRow, TrainError> {
        let cfg = self.cfg.ppo.clone();
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed);
        rng.set_stream(PPO_SAMPLING_STREAM + self.state.ppo_iterations_done as u64);
        let rollout = self.collect_rollout(envs, episodes, cfg.rollouts, &mut rng)?;
        let (returns, advantages) = ppo::gae(
            &rollout.rewards,
            &rollout.values,
            &rollout.dones,
            &rollout.last_values,
            cfg.discount,
            cfg.lambda,
        );
        // The value targets are standardised with the scaler updated by this rollout; the
        // rollout's own values were read with the one before.
        self.state.value_scaler.update(&rollout.values);
        self.state.value_scaler.update(&returns);
        let scaler = &self.state.value_scaler;
        let targets = Targets {
            advantages,
            returns: returns.iter().map(|&r| scaler.normalize(r)).collect(),
        };
        let update = self.ppo_update(&cfg, &rollout, &targets, opt, vars, &mut rng)?;
        self.state.ppo_iterations_done += 1;
        self.state.curriculum = envs.curriculum();
        let (count, mean_return, sr, cr) = episodes.take_row();
        let row = LogRow {
            iteration: self.state.bc_rounds_done + self.state.ppo_iterations_done,
            stage: "ppo".into(),
            timesteps: self.state.timesteps,
            episodes: count,
            mean_return,
            success_rate: sr,
            collision_rate: cr,
            policy_loss: update.policy_loss,
            value_loss: update.value_loss,
            entropy_loss: update.entropy_loss,
            kl: update.kl,
            learning_rate: self.state.learning_rate,
            curriculum: self.state.curriculum.level,
            ..LogRow::default()
        };
        self.finish_iteration(row)
    }

    /// `t_len` steps of every environment with actions sampled from the current policy (its mean
    /// plus σ-scaled normals from `rng`), and the critic's values along the way.
    fn collect_rollout(
        &mut self,
        envs: &mut VecEnv,
        episodes: &mut Episodes,
        t_len: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Rollout, TrainError> {
        let n = envs.len();
        let log_std: Vec<f32> = self
            .models
            .log_std
            .as_tensor()
            .to_vec1::<f32>()
            .map_err(cx("log std"))?;
        let std: Vec<f32> = log_std.iter().map(|l| l.clamp(-20.0, 2.0).exp()).collect();
        let mut obs = Observations::zeros(n);
        let mut r = Rollout {
            visual: Vec::with_capacity(t_len * n * CELLS),
            states: Vec::with_capacity(t_len * n * 2),
            actions: Vec::with_capacity(t_len * n * 2),
            rewards: Vec::new(),
            dones: Vec::new(),
            values: Vec::new(),
            old_logp: Vec::with_capacity(t_len * n),
            last_values: Vec::new(),
        };
        for _ in 0..t_len {
            envs.observe(&mut obs);
            let mean = self.mean_actions(&obs)?;
            r.values.extend(self.values(&obs)?);
            let sampled: Vec<[f32; 2]> = mean
                .iter()
                .map(|m| std::array::from_fn(|i| m[i] + std[i] * normal(rng) as f32))
                .collect();
            r.visual.extend_from_slice(&obs.visual);
            r.states.extend_from_slice(&obs.state);
            sampled.iter().for_each(|a| r.actions.extend_from_slice(a));
            r.old_logp.extend(
                mean.iter()
                    .zip(&sampled)
                    .map(|(m, a)| gaussian_log_prob(a, m, &log_std)),
            );
            let results = envs.step(&sampled);
            for (k, step) in results.iter().enumerate() {
                r.rewards.push(step.reward as f32);
                r.dones.push(step.outcome.is_some());
                episodes.record(k, step.reward, step.outcome);
            }
            self.state.timesteps += n as u64;
        }
        envs.observe(&mut obs);
        r.last_values = self.values(&obs)?;
        Ok(r)
    }

    /// `learning_epochs` passes over the rollout in `mini_batches` shuffled mini-batches, each
    /// one clipped optimizer step; the learning rate adapts to each pass's mean KL.
    fn ppo_update(
        &mut self,
        cfg: &PpoConfig,
        rollout: &Rollout,
        targets: &Targets,
        opt: &mut AdamW,
        vars: &[Var],
        rng: &mut ChaCha8Rng,
    ) -> Result<UpdateStats, TrainError> {
        let total = rollout.old_logp.len();
        let mb = total.div_ceil(cfg.mini_batches);
        let mut stats = UpdateStats::default();
        for _ in 0..cfg.learning_epochs {
            let mut order: Vec<usize> = (0..total).collect();
            rand::seq::SliceRandom::shuffle(order.as_mut_slice(), rng);
            let mut kls = Vec::new();
            for chunk in order.chunks(mb) {
                let l = self.minibatch_losses(cfg, rollout, targets, chunk)?;
                let total_loss = l
                    .policy
                    .add(&l.entropy)
                    .and_then(|x| x.add(&l.value))
                    .map_err(cx("loss sum"))?;
                ppo::clipped_step(opt, vars, &total_loss, cfg.grad_norm_clip)
                    .map_err(cx("ppo step"))?;
                let scalar = |t: &Tensor| t.to_scalar::<f32>().map(f64::from).map_err(cx("loss"));
                stats.policy_loss = scalar(&l.policy)?;
                stats.value_loss = scalar(&l.value)?;
                stats.entropy_loss = scalar(&l.entropy)?;
                kls.push(l.kl);
            }
            stats.kl = kls.iter().sum::<f64>() / kls.len().max(1) as f64;
            self.state.learning_rate =
                ppo::kl_adapt(self.state.learning_rate, stats.kl, cfg.kl_threshold);
            opt.set_learning_rate(self.state.learning_rate);
        }
        Ok(stats)
    }

    /// PPO's losses on the rollout samples `idx`, from the current networks.
    fn minibatch_losses(
        &self,
        cfg: &PpoConfig,
        rollout: &Rollout,
        targets: &Targets,
        idx: &[usize],
    ) -> Result<ppo::Losses, TrainError> {
        let dev = &self.models.device;
        let (v, s, a) = gather(&rollout.visual, &rollout.states, &rollout.actions, idx, dev)?;
        let pick = |xs: &[f32]| {
            Tensor::from_vec(
                idx.iter().map(|&i| xs[i]).collect::<Vec<_>>(),
                idx.len(),
                dev,
            )
            .map_err(cx("minibatch"))
        };
        let old = pick(&rollout.old_logp)?;
        let adv = pick(&targets.advantages)?;
        let ret = pick(&targets.returns)?;
        let mean = self
            .models
            .actor
            .forward(&v, &s)
            .map_err(TrainError::from)?;
        let value = self
            .models
            .critic
            .forward(&v, &s)
            .map_err(TrainError::from)?
            .flatten_all()
            .map_err(cx("value"))?;
        let log_std = self.models.log_std.as_tensor();
        let new_logp = ppo::log_prob(&a, &mean, log_std).map_err(cx("log-prob"))?;
        let ent = ppo::entropy(log_std).map_err(cx("entropy"))?;
        ppo::losses(cfg, &new_logp, &old, &adv, &value, &ret, &ent).map_err(cx("losses"))
    }

    /// Saves checkpoint, shipped actor and state, then logs the row and redraws the curve (a
    /// row in the log means its files are complete).
    fn finish_iteration(&mut self, mut row: LogRow) -> Result<LogRow, TrainError> {
        self.state.wall_s = self.wall_before + self.started.elapsed().as_secs_f64();
        row.wall_s = self.state.wall_s;
        self.models.save(&self.dir.join("checkpoint.safetensors"))?;
        self.models
            .export_actor(&self.dir.join("actor.safetensors"))?;
        let state_path = self.dir.join("state.json");
        let text = serde_json::to_string_pretty(&self.state).map_err(state_err(&state_path))?;
        std::fs::write(&state_path, text).map_err(io_err(&state_path))?;
        let csv = self.dir.join("log.csv");
        log::append(&csv, &row).map_err(io_err(&csv))?;
        let rows = log::read(&csv).map_err(io_err(&csv))?;
        log::plot(&rows, &self.dir.join("curve.png"))?;
        Ok(row)
    }
}

/// One PPO rollout, every sequence laid out `[t][env]`.
struct Rollout {
    /// Costmaps, `CELLS` per sample.
    visual: Vec<f32>,
    /// Goal observations, 2 per sample.
    states: Vec<f32>,
    /// The sampled actions, 2 per sample.
    actions: Vec<f32>,
    rewards: Vec<f32>,
    dones: Vec<bool>,
    /// The critic's values of the observations, on the reward scale.
    values: Vec<f32>,
    /// log π(a) of the sampled actions under the rollout policy.
    old_logp: Vec<f32>,
    /// The critic's values after the last step: GAE's bootstrap.
    last_values: Vec<f32>,
}

/// GAE's targets for a rollout's samples.
struct Targets {
    /// Standardised over the rollout.
    advantages: Vec<f32>,
    /// Standardised by the value scaler, as the critic predicts them.
    returns: Vec<f32>,
}

/// What an update logs: the last mini-batch's losses and the last pass's mean KL.
#[derive(Default)]
struct UpdateStats {
    policy_loss: f64,
    value_loss: f64,
    entropy_loss: f64,
    kl: f64,
}

fn gather(
    visual: &[f32],
    states: &[f32],
    actions: &[f32],
    idx: &[usize],
    dev: &Device,
) -> Result<(Tensor, Tensor, Tensor), TrainError> {
    let b = idx.len();
    let mut v = Vec::with_capacity(b * CELLS);
    let (mut s, mut a) = (Vec::with_capacity(2 * b), Vec::with_capacity(2 * b));
    for &i in idx {
        v.extend_from_slice(&visual[i * CELLS..(i + 1) * CELLS]);
        s.extend_from_slice(&states[2 * i..2 * i + 2]);
        a.extend_from_slice(&actions[2 * i..2 * i + 2]);
    }
    Ok((
        Tensor::from_vec(v, (b, 1, GRID, GRID), dev).map_err(cx("gather"))?,
        Tensor::from_vec(s, (b, 2), dev).map_err(cx("gather"))?,
        Tensor::from_vec(a, (b, 2), dev).map_err(cx("gather"))?,
    ))
}

/// log π(a) of the rollout policy, the same formula as [`ppo::log_prob`] on plain numbers.
fn gaussian_log_prob(a: &[f32; 2], mean: &[f32; 2], log_std: &[f32]) -> f32 {
    let half_log_tau = 0.5 * (2.0 * std::f32::consts::PI).ln();
    (0..2)
        .map(|i| {
            let ls = log_std[i].clamp(-20.0, 2.0);
            -(a[i] - mean[i]).powi(2) / (2.0 * (2.0 * ls).exp()) - ls - half_log_tau
        })
        .sum()
}

/// A standard normal sample (Box–Muller).
fn normal(rng: &mut impl Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector2;

    use super::*;

    #[test]
    fn rollout_log_prob_equals_the_tensor_one() {
        let dev = Device::Cpu;
        let (a, m, ls) = ([0.3f32, -0.7], [0.1f32, 0.2], [-1.0f32, 0.5]);
        let t = ppo::log_prob(
            &Tensor::new(&[a], &dev).unwrap(),
            &Tensor::new(&[m], &dev).unwrap(),
            &Tensor::new(&ls, &dev).unwrap(),
        )
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()[0];
        assert!((gaussian_log_prob(&a, &m, &ls) - t).abs() < 1e-5);
    }

    #[test]
    fn expert_probability_decays_from_the_offset_round() {
        let cfg = TrainConfig::default();
        assert_eq!(cfg.expert_probability(0), 1.0);
        assert_eq!(cfg.expert_probability(2), 0.25);
        let from_trained: TrainConfig =
            serde_json::from_str(r#"{"bc_beta": 0.3, "bc_beta_offset": 1}"#).unwrap();
        assert!((from_trained.expert_probability(0) - 0.3).abs() < 1e-12);
        assert!((from_trained.expert_probability(1) - 0.09).abs() < 1e-12);
    }

    #[test]
    fn the_goal_floor_reaches_the_training_environment() {
        let paper = TrainConfig::default().env_config();
        let floored: TrainConfig = serde_json::from_str(r#"{"min_goal_norm": 0.25}"#).unwrap();
        let robot = floored.env_config();
        // A goal 1 m ahead: 0.05 in the paper's encoding, a 5 m goal's 0.25 under the floor.
        let ahead = Vector2::new(1.0, 0.0);
        assert_eq!(paper.policy.encode_goal(ahead), [0.05, 0.0]);
        assert_eq!(robot.policy.encode_goal(ahead), [0.25, 0.0]);
        assert_eq!(robot.policy.max_angular_velocity, 1.0);
        floored.validate().unwrap();
        for bad in [0.0, 1.5, f64::NAN] {
            let cfg = TrainConfig {
                min_goal_norm: Some(bad),
                ..TrainConfig::default()
            };
            assert_eq!(cfg.validate().unwrap_err().parameter, "min_goal_norm");
        }
    }
}

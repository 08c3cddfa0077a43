//! The aggregated DAgger dataset: costmaps quantised to bytes (the map holds 0.9^k decays, so
//! 1/255 steps are far below what the policy can tell apart), goals and the expert's actions.

use rand::Rng;
use rand::seq::SliceRandom;

use navheads_controller::costmap::CELLS;

/// Observation–label pairs, oldest dropped first past the capacity.
#[derive(Debug, Clone, Default)]
pub struct Dataset {
    visual: Vec<u8>,
    state: Vec<[f32; 2]>,
    action: Vec<[f32; 2]>,
    capacity: usize,
    next: usize,
}

impl Dataset {
    /// An empty dataset that keeps at most `capacity` samples.
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity: capacity.max(1),
            ..Self::default()
        }
    }

    /// Samples held.
    pub fn len(&self) -> usize {
        self.state.len()
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.state.is_empty()
    }

    /// Adds one sample (a policy-orientation costmap in [0, 1], the encoded goal, the label).
    pub fn push(&mut self, visual: &[f32], state: [f32; 2], action: [f32; 2]) {
        let bytes = visual
            .iter()
            .map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8);
        if self.len() < self.capacity {
            self.visual.extend(bytes);
            self.state.push(state);
            self.action.push(action);
        } else {
            let k = self.next;
            self.visual[k * CELLS..(k + 1) * CELLS]
                .iter_mut()
                .zip(bytes)
                .for_each(|(o, b)| *o = b);
            self.state[k] = state;
            self.action[k] = action;
            self.next = (self.next + 1) % self.capacity;
        }
    }

    /// A shuffled order of all samples.
    pub fn shuffled(&self, rng: &mut impl Rng) -> Vec<usize> {
        let mut idx: Vec<usize> = (0..self.len()).collect();
        idx.shuffle(rng);
        idx
    }

    /// The batch `indices` as flat buffers: costmaps `[B·128·128]`, goals `[B·2]`, labels `[B·2]`.
    pub fn batch(&self, indices: &[usize]) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let mut v = Vec::with_capacity(indices.len() * CELLS);
        let (mut s, mut a) = (
            Vec::with_capacity(indices.len() * 2),
            Vec::with_capacity(indices.len() * 2),
        );
        for &k in indices {
            v.extend(
                self.visual[k * CELLS..(k + 1) * CELLS]
                    .iter()
                    .map(|&b| f32::from(b) / 255.0),
            );
            s.extend(self.state[k]);
            a.extend(self.action[k]);
        }
        (v, s, a)
    }
}

//! The online path-deviation detector (Eq. 5, §3.4; `docs/method.md#the-detector`) and its safe checkpoint.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::{
    Anomaly, AnomalyState, DetectorConfig, FrameInstructionMatrix, HeadsError, Pose,
    config::head_key, entropy::e_system,
};

/// ε of Eq. 5, added to the rolling mean (`docs/method.md#relative-entropy-r_t`).
pub const R_T_EPS: f64 = 1e-6;

/// R_t of Eq. 5: E_t over the mean of the previous W values of E plus ε.
#[inline]
pub fn relative_entropy(e_t: f64, window_mean: f64) -> f64 {
    e_t / (window_mean + R_T_EPS)
}

/// C_safe (§3.4): where a rollback returns to. `A` is whatever the caller attaches on each step
/// (the server: its frame-history length and the action taken); use `()` for nothing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SafeCheckpoint<A = ()> {
    /// Step index of the last normal step with `consecutive == 0`.
    pub step: usize,
    /// Pose given with that step.
    pub pose: Pose,
    /// The entropy buffer after that step (oldest first, at most W values).
    pub buffer: Vec<f64>,
    /// The caller's attachment given with that step.
    pub attachment: A,
}

/// Eq. 5 with patience, one VLA step at a time, plus the safe checkpoint.
///
/// The checkpoint moves forward on every step that ends normal with `consecutive == 0`, warm-up
/// steps included, so after an alarm it points just before the run of suspicious steps began.
/// Steps must arrive with strictly increasing indices (after [`Detector::restore`], above the
/// checkpoint's step).
#[derive(Debug, Clone)]
pub struct Detector<A: Clone = ()> {
    cfg: DetectorConfig,
    buffer: VecDeque<f64>,
    consecutive: usize,
    last_step: Option<usize>,
    checkpoint: Option<SafeCheckpoint<A>>,
}

impl<A: Clone> Detector<A> {
    /// Validates the config (the error names the bad field).
    pub fn new(cfg: DetectorConfig) -> Result<Self, HeadsError> {
        cfg.validate()?;
        Ok(Detector {
            buffer: VecDeque::with_capacity(cfg.window + 1),
            cfg,
            consecutive: 0,
            last_step: None,
            checkpoint: None,
        })
    }

    /// The configuration in force.
    pub fn config(&self) -> &DetectorConfig {
        &self.cfg
    }

    /// Feeds one VLA step: `matrices[i]` is the matrix of `config().heads[i]`. A wrong number of
    /// matrices or a malformed one is an error and leaves the detector unchanged.
    pub fn update(
        &mut self,
        step: usize,
        pose: Pose,
        matrices: &[FrameInstructionMatrix],
        attach: A,
    ) -> Result<Anomaly, HeadsError> {
        if matrices.len() != self.cfg.heads.len() {
            return Err(HeadsError::shape(
                "detector input",
                format!(
                    "{} matrices for {} configured heads",
                    matrices.len(),
                    self.cfg.heads.len()
                ),
            ));
        }
        for (m, head) in matrices.iter().zip(&self.cfg.heads) {
            m.validate().map_err(|e| {
                HeadsError::shape(format!("head {}", head_key(*head)), e.to_string())
            })?;
        }
        let e_t = matrices.iter().map(e_system).sum::<f64>() / matrices.len() as f64;
        self.update_signal(step, pose, e_t, attach)
    }

    /// Like [`Detector::update`] when E_t is already known (replaying a log of metrics).
    pub fn update_signal(
        &mut self,
        step: usize,
        pose: Pose,
        e_t: f64,
        attach: A,
    ) -> Result<Anomaly, HeadsError> {
        if let Some(last) = self.last_step
            && step <= last
        {
            return Err(HeadsError::StepOrder { step, last });
        }
        if !e_t.is_finite() {
            return Err(HeadsError::shape("detector input", format!("E_t is {e_t}")));
        }
        let r_t = (self.buffer.len() >= self.cfg.window).then(|| {
            let mean = self.buffer.iter().sum::<f64>() / self.buffer.len() as f64;
            relative_entropy(e_t, mean)
        });
        if let Some(r) = r_t {
            self.consecutive = if self.cfg.direction.holds(r, self.cfg.threshold) {
                self.consecutive + 1
            } else {
                0
            };
        }
        self.buffer.push_back(e_t);
        while self.buffer.len() > self.cfg.window {
            self.buffer.pop_front();
        }
        self.last_step = Some(step);
        let anomalous = self.consecutive >= self.cfg.patience;
        if self.consecutive == 0 {
            self.checkpoint = Some(SafeCheckpoint {
                step,
                pose,
                buffer: self.buffer.iter().copied().collect(),
                attachment: attach,
            });
        }
        Ok(Anomaly {
            state: if anomalous {
                AnomalyState::Anomaly
            } else {
                AnomalyState::Normal
            },
            fired: self.consecutive == self.cfg.patience,
            r_t,
            e_t,
            consecutive: self.consecutive,
        })
    }

    /// The current safe checkpoint; `None` only before the first update.
    pub fn checkpoint(&self) -> Option<&SafeCheckpoint<A>> {
        self.checkpoint.as_ref()
    }

    /// Returns the detector to `checkpoint`: its buffer, a zero suspicious count, and its step as the
    /// last step seen. The checkpoint becomes the current one. Errors if its buffer is longer than W.
    pub fn restore(&mut self, checkpoint: &SafeCheckpoint<A>) -> Result<(), HeadsError> {
        if checkpoint.buffer.len() > self.cfg.window {
            return Err(HeadsError::config(
                "window",
                format!(
                    "checkpoint buffer holds {} values, more than W = {}",
                    checkpoint.buffer.len(),
                    self.cfg.window
                ),
            ));
        }
        if let Some(v) = checkpoint.buffer.iter().find(|v| !v.is_finite()) {
            return Err(HeadsError::shape("checkpoint buffer", format!("value {v}")));
        }
        self.buffer = checkpoint.buffer.iter().copied().collect();
        self.consecutive = 0;
        self.last_step = Some(checkpoint.step);
        self.checkpoint = Some(checkpoint.clone());
        Ok(())
    }
}

//! The online path-deviation detector (Eq. 5, §3.4; `docs/method.md#the-detector`), its safe
//! checkpoint, and the patience rule it raises its alarm by: [`AlarmRule`], the one definition
//! the study's scoring steps too.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::{
    Anomaly, AnomalyState, DetectorConfig, Direction, FrameInstructionMatrix, HeadsError, Pose,
    entropy::e_system,
};

/// ε of Eq. 5, added to the rolling mean (`docs/method.md#relative-entropy-r_t`).
pub const R_T_EPS: f64 = 1e-6;

/// R_t of Eq. 5: E_t over the mean of the previous W values of E plus ε.
#[inline]
pub fn relative_entropy(e_t: f64, window_mean: f64) -> f64 {
    e_t / (window_mean + R_T_EPS)
}

/// The patience rule (§3.4): an alarm when P consecutive scored steps lie on the suspicious side of
/// τ. The online [`Detector`] steps it with R_t; the study's scoring (`navheads-study`'s
/// `evaluate`) steps it with R_t or a baseline's score, and its one-pass sweep form is tested
/// equal to it on every step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AlarmRule {
    /// τ.
    pub threshold: f64,
    /// Which side of τ is suspicious.
    pub direction: Direction,
    /// P: consecutive suspicious scored steps that raise the alarm (0 acts as 1).
    pub patience: usize,
}

/// What the patience rule says about one step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RuleStep {
    /// Consecutive suspicious scored steps up to this one (an unscored step keeps the count).
    pub consecutive: usize,
    /// The step is scored and the count is at least P.
    pub alarmed: bool,
    /// The step is scored and its count is exactly P: the alarm fires here.
    pub fired: bool,
}

impl AlarmRule {
    /// The suspicious count after a step with `score` (R_t), given the count before it: one more
    /// when the score lies on the suspicious side of τ, 0 when it does not. A step without a score
    /// (`None`: the detector's warm-up, a step the study has no signal for) leaves it as it is.
    #[inline]
    pub fn count(&self, consecutive: usize, score: Option<f64>) -> usize {
        match score {
            None => consecutive,
            Some(r) if self.direction.holds(r, self.threshold) => consecutive + 1,
            Some(_) => 0,
        }
    }

    /// One step of the rule: the new count (see [`AlarmRule::count`]) and whether the step is
    /// alarmed and fires. A step without a score is neither.
    #[inline]
    pub fn step(&self, consecutive: usize, score: Option<f64>) -> RuleStep {
        let consecutive = self.count(consecutive, score);
        let p = self.patience.max(1);
        let scored = score.is_some();
        RuleStep {
            consecutive,
            alarmed: scored && consecutive >= p,
            fired: scored && consecutive == p,
        }
    }
}

impl From<&DetectorConfig> for AlarmRule {
    fn from(cfg: &DetectorConfig) -> Self {
        AlarmRule {
            threshold: cfg.threshold,
            direction: cfg.direction,
            patience: cfg.patience,
        }
    }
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

/// What a [`Detector`] holds besides its configuration: enough to carry an episode on in another
/// process ([`Detector::state`], [`Detector::with_state`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectorState<A = ()> {
    /// E of the last steps, oldest first, at most W values.
    pub buffer: Vec<f64>,
    /// Suspicious steps in a row (the patience count).
    pub consecutive: usize,
    /// The last step fed, if any.
    pub last_step: Option<usize>,
    pub checkpoint: Option<SafeCheckpoint<A>>,
}

/// Eq. 5 with the patience rule ([`AlarmRule`]), one VLA step at a time, plus the safe checkpoint.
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

    /// The buffer, count, last step and checkpoint, to be stored and handed to
    /// [`Detector::with_state`].
    pub fn state(&self) -> DetectorState<A> {
        DetectorState {
            buffer: self.buffer.iter().copied().collect(),
            consecutive: self.consecutive,
            last_step: self.last_step,
            checkpoint: self.checkpoint.clone(),
        }
    }

    /// A detector that carries on from `state` under `cfg`; the error names what does not fit
    /// (a buffer longer than W or not finite, a checkpoint's likewise).
    pub fn with_state(cfg: DetectorConfig, state: DetectorState<A>) -> Result<Self, HeadsError> {
        let mut detector = Detector::new(cfg)?;
        check_buffer(&detector.cfg, "buffer", &state.buffer)?;
        if let Some(cp) = &state.checkpoint {
            check_buffer(&detector.cfg, "checkpoint buffer", &cp.buffer)?;
        }
        detector.buffer = state.buffer.into();
        detector.consecutive = state.consecutive;
        detector.last_step = state.last_step;
        detector.checkpoint = state.checkpoint;
        Ok(detector)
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
            m.validate().map_err(|e| HeadsError::Head {
                head: *head,
                source: Box::new(e),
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
        let verdict = AlarmRule::from(&self.cfg).step(self.consecutive, r_t);
        self.consecutive = verdict.consecutive;
        self.buffer.push_back(e_t);
        while self.buffer.len() > self.cfg.window {
            self.buffer.pop_front();
        }
        self.last_step = Some(step);
        if self.consecutive == 0 {
            self.checkpoint = Some(SafeCheckpoint {
                step,
                pose,
                buffer: self.buffer.iter().copied().collect(),
                attachment: attach,
            });
        }
        Ok(Anomaly {
            state: if verdict.alarmed {
                AnomalyState::Anomaly
            } else {
                AnomalyState::Normal
            },
            fired: verdict.fired,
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
        check_buffer(&self.cfg, "checkpoint buffer", &checkpoint.buffer)?;
        self.buffer = checkpoint.buffer.iter().copied().collect();
        self.consecutive = 0;
        self.last_step = Some(checkpoint.step);
        self.checkpoint = Some(checkpoint.clone());
        Ok(())
    }
}

/// An entropy buffer fits W and holds only finite values.
fn check_buffer(cfg: &DetectorConfig, what: &str, buffer: &[f64]) -> Result<(), HeadsError> {
    if buffer.len() > cfg.window {
        return Err(HeadsError::config(
            "window",
            format!(
                "{what} holds {} values, more than W = {}",
                buffer.len(),
                cfg.window
            ),
        ));
    }
    if let Some(v) = buffer.iter().find(|v| !v.is_finite()) {
        return Err(HeadsError::shape(what, format!("value {v}")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_patience_rule_by_hand_in_both_directions() {
        let above = AlarmRule {
            threshold: 1.0,
            direction: Direction::Above,
            patience: 2,
        };
        let below = AlarmRule {
            direction: Direction::Below,
            ..above
        };
        // Scores 1.5, none, 1.5, 1.0 (τ itself is not suspicious), 0.5, 0.5, 1.5.
        let scores = [
            Some(1.5),
            None,
            Some(1.5),
            Some(1.0),
            Some(0.5),
            Some(0.5),
            Some(1.5),
        ];
        let run = |rule: AlarmRule| {
            let mut c = 0;
            scores
                .iter()
                .map(|s| {
                    let v = rule.step(c, *s);
                    c = v.consecutive;
                    (v.consecutive, v.alarmed, v.fired)
                })
                .collect::<Vec<_>>()
        };
        let (f, t) = (false, true);
        assert_eq!(
            run(above),
            [
                (1, f, f),
                (1, f, f),
                (2, t, t),
                (0, f, f),
                (0, f, f),
                (0, f, f),
                (1, f, f)
            ]
        );
        assert_eq!(
            run(below),
            [
                (0, f, f),
                (0, f, f),
                (0, f, f),
                (0, f, f),
                (1, f, f),
                (2, t, t),
                (0, f, f)
            ]
        );
        // An unscored step keeps a count at P but is neither alarmed nor fires; P = 0 acts as 1.
        assert_eq!(
            above.step(2, None),
            RuleStep {
                consecutive: 2,
                alarmed: false,
                fired: false
            }
        );
        let zero = AlarmRule {
            patience: 0,
            ..above
        };
        assert_eq!(
            (zero.step(0, Some(2.0)), zero.step(0, Some(0.0))),
            (
                RuleStep {
                    consecutive: 1,
                    alarmed: true,
                    fired: true
                },
                RuleStep {
                    consecutive: 0,
                    alarmed: false,
                    fired: false
                }
            )
        );
    }

    #[test]
    fn a_detector_carried_on_from_its_state_gives_the_same_verdicts() {
        let cfg = DetectorConfig {
            window: 3,
            patience: 2,
            threshold: 1.05,
            ..DetectorConfig::default()
        };
        let signal = [1.0, 1.1, 0.9, 1.4, 1.5, 1.6, 0.7, 1.0, 1.2];
        let pose = |k: usize| Pose {
            x: k as f64,
            ..Pose::default()
        };
        let mut whole = Detector::<usize>::new(cfg.clone()).unwrap();
        let mut first = Detector::<usize>::new(cfg.clone()).unwrap();
        let mut verdicts = Vec::new();
        for (k, e) in signal.iter().enumerate() {
            verdicts.push(whole.update_signal(k, pose(k), *e, k).unwrap());
        }
        for (k, e) in signal.iter().enumerate().take(5) {
            first.update_signal(k, pose(k), *e, k).unwrap();
        }
        let state = first.state();
        let json = serde_json::to_string(&state).unwrap();
        let mut carried =
            Detector::with_state(cfg.clone(), serde_json::from_str(&json).unwrap()).unwrap();
        for (k, e) in signal.iter().enumerate().skip(5) {
            assert_eq!(
                carried.update_signal(k, pose(k), *e, k).unwrap(),
                verdicts[k]
            );
        }
        assert_eq!(carried.state(), whole.state());
        // Steps must still go forward, and a state that does not fit W is refused.
        assert!(carried.update_signal(3, pose(3), 1.0, 3).is_err());
        let long = DetectorState::<usize> {
            buffer: vec![1.0; 4],
            ..whole.state()
        };
        assert!(Detector::with_state(cfg, long).is_err());
    }
}

//! One episode's state: its cached frame history, its detector and safe checkpoint, the step
//! counter, the pending rollback ban, its trace and its log. HTTP-free: handlers call these methods
//! while holding the episode's lock, so one episode's requests never interleave, and map an
//! [`EpisodeError`] to its status in `crate::http::error`.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Instant;

use navheads_heads::log::{EpisodeHeader, StepRecord};
use navheads_heads::{
    Detector, DetectorConfig, DetectorState, FrameInstructionMatrix, HeadId, HeadsError,
};
use navheads_model::{
    ANSWERS, FrameFeatures, StepOptions, StepOutput, answer_action, answer_sentence,
};

use crate::api::{
    self, Action, Anomaly, Attention, Checkpoint, Decoding, EpisodeResponse, EpisodeStatus,
    FinishRequest, FinishResponse, Pose, RecordHeads, RollbackResponse, TraceEvent,
};
use crate::cache::CachedFrame;
use crate::config::TRACE_CAP;
use crate::logs::{self, EpisodeLog};
use crate::validate::{ValidationError, field};
use serde::{Deserialize, Serialize};

/// Why an episode refused a request or could not finish a step.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    #[error("`detector`")]
    InvalidDetector(#[source] HeadsError),
    #[error("episode {0:?} is finished")]
    Finished(String),
    #[error(
        "episode {id:?} holds {frames} frames, its limit (`--max-frames`); finish it, roll back, or start a new one"
    )]
    FrameLimit { id: String, frames: usize },
    #[error(
        "episode {0:?} records every head into an append-only sidecar; rollback would leave it inconsistent"
    )]
    RollbackNotSupported(String),
    #[error("episode {0:?} has no safe checkpoint yet (no inference step has run)")]
    NoCheckpoint(String),
    #[error(transparent)]
    Invalid(#[from] ValidationError),
    #[error(
        "the model returned {values} attention values for {heads} heads x {frames} frames x {tokens} tokens"
    )]
    AttentionShape {
        values: usize,
        heads: usize,
        frames: usize,
        tokens: usize,
    },
    #[error("tapped attention")]
    TappedAttention(#[source] HeadsError),
    #[error("the model returned no attention for head [{}, {}]", .0.0, .0.1)]
    MissingHead(HeadId),
    #[error("detector")]
    Detector(#[source] HeadsError),
    #[error("detector restore")]
    Restore(#[source] HeadsError),
    #[error("checkpoint vanished on restore")]
    CheckpointVanished,
    #[error(
        "step `seq` {seq} of episode {id:?} is below {last}, the last one it answered: a late duplicate, not applied"
    )]
    StaleStep { id: String, seq: u64, last: u64 },
    #[error("the shared record of episode {0:?} does not fit its detector")]
    Record(String, #[source] HeadsError),
}

/// What the server attaches to each safe checkpoint: the history length and the answer given at
/// that step, so a rollback can truncate the frames and ban that answer once.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Attachment {
    frames: usize,
    answer: Option<String>,
}

/// Settings an episode is created with (already validated).
#[derive(Debug, Clone)]
pub struct EpisodeSettings {
    pub instruction: String,
    /// The dataset episode id for the log header.
    pub source_episode_id: Option<String>,
    pub detector: DetectorConfig,
    pub record_heads: RecordHeads,
    pub ban_after_rollback: bool,
    pub max_frames: usize,
    /// Every head of the model, for `record_heads: all`.
    pub all_heads: Vec<HeadId>,
    /// The episode lives in the shared state (`serve --state`): its changes are journaled for
    /// the commit ([`Episode::changes`]) and its log is buffered into it.
    pub shared: bool,
}

/// A frame as the robot posted it, with its pose: what the shared state keeps, so that another
/// replica can encode it again.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PostedFrame {
    /// The base64 image as posted.
    pub image: String,
    pub pose: Pose,
}

/// An episode's state but its frames, trace and log lines (kept in lists beside it): the record
/// a replica commits to the shared state and another one carries on from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub instruction: String,
    pub detector: DetectorConfig,
    pub detector_state: DetectorState<Attachment>,
    pub record_heads: RecordHeads,
    pub ban_after_rollback: bool,
    pub max_frames: usize,
    pub next_step: usize,
    pub pending_ban: Option<String>,
    pub last_anomaly: Option<Anomaly>,
    pub finished: bool,
    pub steps_run: u64,
    pub frames_posted: u64,
    pub anomalies_fired: u64,
    pub rollbacks: u64,
    /// Whether the episode keeps a log (the server had `--log-dir`).
    pub logged: bool,
    pub log_error: Option<String>,
    /// The last step answered with a `seq`, and its answer.
    pub last_answer: Option<(u64, api::StepResponse)>,
}

/// What changed since the last commit, for the shared state: the record as it is now, and what to
/// do to the lists beside it.
#[derive(Debug)]
pub struct Changes {
    pub record: EpisodeRecord,
    /// Cut the frame list to this many first (a rollback).
    pub truncate_frames: Option<usize>,
    /// Frames to append.
    pub frames: Vec<PostedFrame>,
    /// Trace events to append (the list keeps the last `TRACE_CAP`).
    pub trace: Vec<TraceEvent>,
    /// Log lines to append.
    pub log_lines: Vec<String>,
}

/// What an episode holds besides its record.
struct Parts {
    log: Option<EpisodeLog>,
    log_path: Option<std::path::PathBuf>,
    frames: Vec<CachedFrame>,
    trace: Vec<TraceEvent>,
    all_heads: Vec<HeadId>,
    version: u64,
    journal: Option<Journal>,
}

/// The changes since the last commit.
#[derive(Debug, Default)]
struct Journal {
    /// Frames the shared state held at the last commit.
    committed_frames: usize,
    truncate_frames: Option<usize>,
    frames: Vec<PostedFrame>,
    trace: Vec<TraceEvent>,
    /// Lines of a log already taken from its writer (the summary of a finished episode).
    log_lines: Vec<String>,
}

/// What one inference step hands back to the handler.
#[derive(Debug)]
pub struct AppliedStep {
    pub response: api::StepResponse,
    /// The detector fired on this step.
    pub fired: bool,
    /// Writing the log failed (the step itself stands).
    pub log_error: Option<String>,
    /// The detector heads' matrices, whether or not the answer carries them (the live view
    /// always shows them).
    pub attention: Attention,
}

/// An episode.
#[derive(Debug)]
pub struct Episode {
    id: String,
    instruction: Arc<str>,
    detector: Detector<Attachment>,
    record_heads: RecordHeads,
    ban_after_rollback: bool,
    max_frames: usize,
    all_heads: Vec<HeadId>,
    frames: Vec<CachedFrame>,
    next_step: usize,
    pending_ban: Option<String>,
    last_anomaly: Option<Anomaly>,
    finished: bool,
    trace: VecDeque<TraceEvent>,
    steps_run: u64,
    frames_posted: u64,
    anomalies_fired: u64,
    rollbacks: u64,
    log: Option<EpisodeLog>,
    /// Where the log is (or was to be) written, with `--log-dir`.
    log_path: Option<std::path::PathBuf>,
    /// The first log failure; from it on the episode runs without a log.
    log_error: Option<String>,
    last_used: Instant,
    /// The last step answered with a `seq`, and its answer (sent again if that step comes again).
    last_answer: Option<(u64, api::StepResponse)>,
    /// Changes not yet committed to the shared state; `None` for an episode held only here.
    journal: Option<Journal>,
    /// The shared record's version this copy matches (0 for an episode held only here).
    version: u64,
}

impl Episode {
    /// A new episode; with `log_dir`, its log is created and the header written. A log that cannot
    /// be created does not stop the episode: it runs without one and reports why
    /// (`log_error` in its answers), as it does when a later write fails.
    pub fn new(
        id: String,
        settings: EpisodeSettings,
        log_dir: Option<&std::path::Path>,
        model_name: &str,
    ) -> Result<Self, EpisodeError> {
        let EpisodeSettings {
            instruction,
            source_episode_id,
            detector,
            record_heads,
            ban_after_rollback,
            max_frames,
            all_heads,
            shared,
        } = settings;
        // Refused before a log exists.
        Detector::<Attachment>::new(detector.clone()).map_err(EpisodeError::InvalidDetector)?;
        let (heads, sidecar) = match record_heads {
            RecordHeads::Selected => (detector.heads.clone(), None),
            RecordHeads::All => (all_heads.clone(), Some(all_heads.as_slice())),
        };
        let header = EpisodeHeader {
            episode_id: id.clone(),
            source_episode_id,
            instruction: instruction.clone(),
            detector: Some(detector.clone()),
            heads,
            record_heads,
            sidecar: None,
            model: Some(model_name.to_string()),
        };
        let created = log_dir.map(|dir| {
            if shared {
                EpisodeLog::buffered(dir, &id, Some(header))
            } else {
                EpisodeLog::create(dir, header, sidecar)
            }
        });
        let (log, log_error) = match created {
            Some(Ok(log)) => (Some(log), None),
            Some(Err(e)) => (None, Some(format!("cannot create the episode log: {e}"))),
            None => (None, None),
        };
        let record = EpisodeRecord {
            instruction,
            detector,
            detector_state: DetectorState {
                buffer: Vec::new(),
                consecutive: 0,
                last_step: None,
                checkpoint: None,
            },
            record_heads,
            ban_after_rollback,
            max_frames,
            next_step: 0,
            pending_ban: None,
            last_anomaly: None,
            finished: false,
            steps_run: 0,
            frames_posted: 0,
            anomalies_fired: 0,
            rollbacks: 0,
            logged: log_dir.is_some(),
            log_error,
            last_answer: None,
        };
        let journal = shared.then(Journal::default);
        let parts = Parts {
            log,
            log_path: log_dir.map(|dir| logs::jsonl_path(dir, &id)),
            frames: Vec::new(),
            trace: Vec::new(),
            all_heads,
            version: 0,
            journal,
        };
        Self::assemble(id, record, parts)
    }

    /// The episode as another replica left it in the shared state: `record` at `version`, its
    /// frames encoded again here (oldest first), its trace, and its log (buffered) continued in
    /// `log_dir`.
    pub fn restore(
        id: String,
        mut record: EpisodeRecord,
        version: u64,
        frames: Vec<CachedFrame>,
        trace: Vec<TraceEvent>,
        log_dir: Option<&std::path::Path>,
        all_heads: Vec<HeadId>,
    ) -> Result<Self, EpisodeError> {
        let log_dir = log_dir.filter(|_| record.logged);
        let log = match log_dir {
            Some(dir) if record.log_error.is_none() && !record.finished => {
                match EpisodeLog::buffered(dir, &id, None) {
                    Ok(log) => Some(log),
                    Err(e) => {
                        record.log_error = Some(format!("cannot continue the episode log: {e}"));
                        None
                    }
                }
            }
            _ => None,
        };
        let parts = Parts {
            log,
            log_path: log_dir.map(|dir| logs::jsonl_path(dir, &id)),
            journal: Some(Journal {
                committed_frames: frames.len(),
                ..Journal::default()
            }),
            frames,
            trace,
            all_heads,
            version,
        };
        Self::assemble(id, record, parts)
    }

    fn assemble(id: String, record: EpisodeRecord, parts: Parts) -> Result<Self, EpisodeError> {
        let EpisodeRecord {
            instruction,
            detector,
            detector_state,
            record_heads,
            ban_after_rollback,
            max_frames,
            next_step,
            pending_ban,
            last_anomaly,
            finished,
            steps_run,
            frames_posted,
            anomalies_fired,
            rollbacks,
            logged: _,
            log_error,
            last_answer,
        } = record;
        let Parts {
            log,
            log_path,
            frames,
            trace,
            all_heads,
            version,
            journal,
        } = parts;
        let detector = Detector::with_state(detector, detector_state)
            .map_err(|e| EpisodeError::Record(id.clone(), e))?;
        let mut trace: VecDeque<TraceEvent> = trace.into();
        while trace.len() > TRACE_CAP {
            trace.pop_front();
        }
        Ok(Episode {
            id,
            instruction: instruction.into(),
            detector,
            record_heads,
            ban_after_rollback,
            max_frames,
            all_heads,
            frames,
            next_step,
            pending_ban,
            last_anomaly,
            finished,
            trace,
            steps_run,
            frames_posted,
            anomalies_fired,
            rollbacks,
            log,
            log_path,
            log_error,
            last_used: Instant::now(),
            last_answer,
            journal,
            version,
        })
    }

    /// The record of the shared state, as the episode is now.
    pub fn record(&self) -> EpisodeRecord {
        EpisodeRecord {
            instruction: self.instruction.to_string(),
            detector: self.detector.config().clone(),
            detector_state: self.detector.state(),
            record_heads: self.record_heads,
            ban_after_rollback: self.ban_after_rollback,
            max_frames: self.max_frames,
            next_step: self.next_step,
            pending_ban: self.pending_ban.clone(),
            last_anomaly: self.last_anomaly,
            finished: self.finished,
            steps_run: self.steps_run,
            frames_posted: self.frames_posted,
            anomalies_fired: self.anomalies_fired,
            rollbacks: self.rollbacks,
            logged: self.log_path.is_some(),
            log_error: self.log_error.clone(),
            last_answer: self.last_answer.clone(),
        }
    }

    /// What changed since the last call, for the shared state's commit; `None` for an episode held
    /// only here. The journal starts afresh, as if the commit had succeeded: a copy whose commit
    /// fails is dropped, never committed again.
    pub fn changes(&mut self) -> Option<Changes> {
        let frames_now = self.frames.len();
        let journal = self.journal.as_mut()?;
        let taken = std::mem::replace(
            journal,
            Journal {
                committed_frames: frames_now,
                ..Journal::default()
            },
        );
        let mut log_lines = taken.log_lines;
        log_lines.extend(
            self.log
                .as_mut()
                .map(EpisodeLog::take_lines)
                .unwrap_or_default(),
        );
        Some(Changes {
            record: self.record(),
            truncate_frames: taken.truncate_frames,
            frames: taken.frames,
            trace: taken.trace,
            log_lines,
        })
    }

    /// The shared record's version this copy matches.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// Records the version the last commit produced.
    pub fn set_version(&mut self, version: u64) {
        self.version = version;
    }

    /// The id.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// For a step that carries `seq`: the stored answer when it repeats the last step answered,
    /// an error when it is older, `None` when it is new.
    pub fn replay(&self, seq: Option<u64>) -> Result<Option<api::StepResponse>, EpisodeError> {
        let (Some(seq), Some((last, answer))) = (seq, &self.last_answer) else {
            return Ok(None);
        };
        match seq.cmp(last) {
            std::cmp::Ordering::Equal => Ok(Some(api::StepResponse {
                replayed: true,
                ..answer.clone()
            })),
            std::cmp::Ordering::Less => Err(EpisodeError::StaleStep {
                id: self.id.clone(),
                seq,
                last: *last,
            }),
            std::cmp::Ordering::Greater => Ok(None),
        }
    }

    /// Keeps the answer of a step that carried `seq`, for [`Episode::replay`].
    pub fn answered(&mut self, seq: Option<u64>, answer: &api::StepResponse) {
        if let Some(seq) = seq {
            self.last_answer = Some((seq, answer.clone()));
        }
    }

    fn journal_frame(&mut self, image: &str, pose: Pose) {
        if let Some(journal) = &mut self.journal {
            journal.frames.push(PostedFrame {
                image: image.to_string(),
                pose,
            });
        }
    }

    /// Runs one write on the log. The first failure ends the log: the writer has cut the file back
    /// to its last whole record, and writing on after a gap would give the study a log whose
    /// poses skip a step; so the log is closed as it stands, the episode goes on without one, and
    /// the failure is kept for the answers' `log_error` and returned to be counted.
    fn write_log(
        &mut self,
        write: impl FnOnce(&mut EpisodeLog) -> Result<(), HeadsError>,
    ) -> Option<String> {
        let log = self.log.as_mut()?;
        let error = write(log).err()?.to_string();
        if let Some(log) = self.log.take()
            && let Err(e) = log.close()
        {
            tracing::error!(episode = %self.id, "closing the failed log: {e}");
        }
        self.log_error
            .get_or_insert_with(|| format!("episode log stopped: {error}"));
        Some(error)
    }

    pub fn instruction(&self) -> Arc<str> {
        Arc::clone(&self.instruction)
    }

    /// When a request last touched this episode.
    pub fn last_used(&self) -> Instant {
        self.last_used
    }

    pub fn touch(&mut self) {
        self.last_used = Instant::now();
    }

    pub fn is_finished(&self) -> bool {
        self.finished
    }

    /// Whether one more frame may be posted: not once finished, nor at the frame limit.
    pub fn check_can_post(&self) -> Result<(), EpisodeError> {
        self.check_open()?;
        if self.frames.len() >= self.max_frames {
            return Err(EpisodeError::FrameLimit {
                id: self.id.clone(),
                frames: self.frames.len(),
            });
        }
        Ok(())
    }

    fn check_open(&self) -> Result<(), EpisodeError> {
        if self.finished {
            return Err(EpisodeError::Finished(self.id.clone()));
        }
        Ok(())
    }

    /// The cached features of the history, oldest first.
    pub fn history(&self) -> Vec<FrameFeatures> {
        self.frames.iter().map(CachedFrame::features).collect()
    }

    /// The options of this episode's next inference step: its taps, the decoding asked for, and,
    /// for constrained decoding, the answer banned after a rollback (only constrained decoding can
    /// enforce a ban, so it stays pending through free-decoding steps and failed ones).
    pub fn step_options(&self, decoding: Decoding) -> StepOptions {
        let taps = match self.record_heads {
            RecordHeads::Selected => self.detector.config().heads.clone(),
            RecordHeads::All => self.all_heads.clone(),
        };
        StepOptions {
            taps,
            decoding,
            banned_answers: match decoding {
                Decoding::Constrained => self.pending_ban.iter().cloned().collect(),
                Decoding::Free => Vec::new(),
            },
            ..StepOptions::default()
        }
    }

    /// Appends a frame without inference (`infer: false`).
    pub fn append_frame(
        &mut self,
        frame: CachedFrame,
        posted: &str,
        pose: Pose,
    ) -> api::StepResponse {
        self.frames.push(frame);
        self.journal_frame(posted, pose);
        self.frames_posted += 1;
        self.push_trace(TraceEvent::Frame {
            step: self.next_step as u64,
            frames: self.frames.len(),
            pose,
        });
        api::StepResponse {
            step: self.next_step as u64,
            frames: self.frames.len(),
            action: None,
            anomaly: None,
            checkpoint: self.checkpoint(),
            banned_answer: None,
            timing_ms: api::TimingMs::default(),
            attention: None,
            replayed: false,
        }
    }

    /// Applies one inference step's output: detector update, history, counters, trace, log.
    /// `ban_enforced`: the step ran with [`Episode::step_options`]' ban, which is now spent.
    /// `timing_ms.detect` is filled in; the handler fills the other timings.
    pub fn apply_step(
        &mut self,
        frame: CachedFrame,
        posted: &str,
        pose: Pose,
        out: &StepOutput,
        ban_enforced: bool,
        return_attention: bool,
    ) -> Result<AppliedStep, EpisodeError> {
        let step = self.next_step;
        let action = answer_action(&out.text);
        let answer = out
            .action
            .as_ref()
            .ok()
            .map(answer_sentence)
            .filter(|s| ANSWERS.contains(&s.as_str()));
        let tapped = tapped_matrices(out)?;
        let detector_matrices = self.detector_matrices(&out.attention.heads, &tapped)?;
        let detect_started = Instant::now();
        let attachment = Attachment {
            frames: self.frames.len() + 1,
            answer,
        };
        let anomaly = self
            .detector
            .update(step, pose, &detector_matrices, attachment)
            .map_err(EpisodeError::Detector)?;
        let detect_ms = detect_started.elapsed().as_secs_f64() * 1e3;

        let banned_answer = if ban_enforced {
            self.pending_ban.take()
        } else {
            None
        };
        self.frames.push(frame);
        self.journal_frame(posted, pose);
        self.frames_posted += 1;
        self.next_step += 1;
        self.steps_run += 1;
        if anomaly.fired {
            self.anomalies_fired += 1;
        }
        self.last_anomaly = Some(anomaly);
        self.push_trace(TraceEvent::Step {
            step: step as u64,
            frames: self.frames.len(),
            pose,
            action: action.clone(),
            anomaly,
        });

        let log_error = self.log_step(step, &pose, out, &action, anomaly, &tapped);
        let attention = wire_attention(&self.detector.config().heads, &detector_matrices);
        Ok(AppliedStep {
            response: api::StepResponse {
                step: step as u64,
                frames: self.frames.len(),
                action: Some(action),
                anomaly: Some(anomaly),
                checkpoint: self.checkpoint(),
                banned_answer,
                timing_ms: api::TimingMs {
                    detect: detect_ms,
                    ..Default::default()
                },
                attention: return_attention.then(|| attention.clone()),
                replayed: false,
            },
            fired: anomaly.fired,
            log_error,
            attention,
        })
    }

    /// The detector's matrices, in its head order, picked out of the tapped ones.
    fn detector_matrices(
        &self,
        tapped_heads: &[(usize, usize)],
        tapped: &[FrameInstructionMatrix],
    ) -> Result<Vec<FrameInstructionMatrix>, EpisodeError> {
        self.detector
            .config()
            .heads
            .iter()
            .map(|head| {
                tapped_heads
                    .iter()
                    .position(|h| h == head)
                    .map(|i| tapped[i].clone())
                    .ok_or(EpisodeError::MissingHead(*head))
            })
            .collect()
    }

    fn log_step(
        &mut self,
        step: usize,
        pose: &Pose,
        out: &StepOutput,
        action: &Action,
        decision: Anomaly,
        tapped: &[FrameInstructionMatrix],
    ) -> Option<String> {
        self.log.as_ref()?;
        let record = StepRecord {
            episode_id: self.id.clone(),
            step,
            action: action.kind,
            action_prob: Some(f64::from(out.action_prob)),
            pose: *pose,
            raw_text: Some(out.text.clone()),
            anomaly: Some(decision),
            matrices: Default::default(),
            metrics_per_head: Default::default(),
        };
        let heads = &out.attention.heads;
        self.write_log(|log| log.step(record, heads, tapped))
    }

    /// The safe checkpoint in wire form.
    pub fn checkpoint(&self) -> Option<Checkpoint> {
        self.detector.checkpoint().map(|cp| Checkpoint {
            step: cp.step as u64,
            pose: Pose {
                x: cp.pose.x,
                y: cp.pose.y,
                z: cp.pose.z,
                yaw: cp.pose.yaw,
            },
            frames: cp.attachment.frames,
        })
    }

    /// Returns history, detector buffer and step counter to the safe checkpoint; unless the episode
    /// opted out, the checkpoint step's answer is banned for the next inference step. The second
    /// value is a log-write failure, if any.
    pub fn rollback(&mut self) -> Result<(RollbackResponse, Option<String>), EpisodeError> {
        self.check_open()?;
        if self.record_heads == RecordHeads::All {
            return Err(EpisodeError::RollbackNotSupported(self.id.clone()));
        }
        let checkpoint = self
            .detector
            .checkpoint()
            .cloned()
            .ok_or_else(|| EpisodeError::NoCheckpoint(self.id.clone()))?;
        self.detector
            .restore(&checkpoint)
            .map_err(EpisodeError::Restore)?;
        self.frames.truncate(checkpoint.attachment.frames);
        if let Some(journal) = &mut self.journal {
            let keep = checkpoint.attachment.frames;
            if keep < journal.committed_frames {
                journal.frames.clear();
                journal.truncate_frames =
                    Some(journal.truncate_frames.map_or(keep, |cut| cut.min(keep)));
                journal.committed_frames = keep;
            } else {
                journal.frames.truncate(keep - journal.committed_frames);
            }
        }
        self.next_step = checkpoint.step + 1;
        self.pending_ban = if self.ban_after_rollback {
            checkpoint.attachment.answer.clone()
        } else {
            None
        };
        self.last_anomaly = None;
        self.rollbacks += 1;
        let wire = self.checkpoint().ok_or(EpisodeError::CheckpointVanished)?;
        self.push_trace(TraceEvent::Rollback {
            checkpoint: wire.clone(),
        });
        let log_error = self.write_log(|log| log.rollback(checkpoint.step));
        let response = RollbackResponse {
            checkpoint: wire,
            next_step: self.next_step as u64,
            frames: self.frames.len(),
            banned_answer: self.pending_ban.clone(),
        };
        Ok((response, log_error))
    }

    /// Closes the episode: frees its frames, writes the summary and closes the log.
    pub fn finish(
        &mut self,
        req: &FinishRequest,
    ) -> Result<(FinishResponse, Option<String>), EpisodeError> {
        self.check_open()?;
        field(req.validate())?;
        self.finished = true;
        self.frames.clear();
        if let Some(journal) = &mut self.journal {
            journal.frames.clear();
            journal.truncate_frames = Some(0);
            journal.committed_frames = 0;
        }
        self.pending_ban = None;
        self.push_trace(TraceEvent::Finish {
            success: req.success,
            spl: req.spl,
        });
        let summary = logs::summary(&self.id, req.success, req.spl, &req.extra);
        let (log_path, failed) = match (self.log.take(), &mut self.journal) {
            // The whole log is written out once this is committed (`crate::shared`).
            (Some(mut log), Some(journal)) => match log.write_summary(summary) {
                Ok(()) => {
                    journal.log_lines.extend(log.take_lines());
                    (Some(log.path().display().to_string()), None)
                }
                Err(e) => (None, Some(e.to_string())),
            },
            (Some(log), None) => match log.finish(summary) {
                Ok(path) => (Some(path.display().to_string()), None),
                Err(e) => (None, Some(e.to_string())),
            },
            (None, _) => (None, None),
        };
        if let Some(e) = &failed {
            self.log_error
                .get_or_insert_with(|| format!("episode log stopped: {e}"));
        }
        let response = FinishResponse {
            episode_id: self.id.clone(),
            steps: self.steps_run,
            frames_posted: self.frames_posted,
            anomalies_fired: self.anomalies_fired,
            rollbacks: self.rollbacks,
            log_path,
            log_error: self.log_error.clone(),
        };
        Ok((response, failed))
    }

    /// Frees the frames and closes the log without a summary (delete, eviction, shutdown).
    pub fn close(&mut self) -> Option<String> {
        self.frames.clear();
        self.log
            .take()
            .and_then(|log| log.close().err().map(|e| e.to_string()))
    }

    /// The state and trace, for `GET /v1/episodes/{id}`.
    pub fn view(&self) -> EpisodeResponse {
        EpisodeResponse {
            episode_id: self.id.clone(),
            instruction: self.instruction.to_string(),
            status: if self.finished {
                EpisodeStatus::Finished
            } else {
                EpisodeStatus::Active
            },
            next_step: self.next_step as u64,
            frames: self.frames.len(),
            cache_bytes: self.frames.iter().map(CachedFrame::bytes).sum(),
            detector: self.detector.config().clone(),
            checkpoint: self.checkpoint(),
            anomaly: self.last_anomaly,
            trace: self.trace.iter().cloned().collect(),
            log_path: self.log_path.as_ref().map(|p| p.display().to_string()),
            log_error: self.log_error.clone(),
        }
    }

    /// The settings echo of the create answer.
    pub fn created(&self) -> api::CreateEpisodeResponse {
        api::CreateEpisodeResponse {
            episode_id: self.id.clone(),
            instruction: self.instruction.to_string(),
            detector: self.detector.config().clone(),
            record_heads: self.record_heads,
            ban_after_rollback: self.ban_after_rollback,
            max_frames: self.max_frames,
            log_error: self.log_error.clone(),
        }
    }

    fn push_trace(&mut self, event: TraceEvent) {
        if let Some(journal) = &mut self.journal {
            journal.trace.push(event.clone());
        }
        if self.trace.len() == TRACE_CAP {
            self.trace.pop_front();
        }
        self.trace.push_back(event);
    }
}

/// The tapped matrices, one per requested head, as the detector's matrix type.
fn tapped_matrices(out: &StepOutput) -> Result<Vec<FrameInstructionMatrix>, EpisodeError> {
    let att = &out.attention;
    let per = att.frames * att.tokens;
    if att.values.len() != per * att.heads.len() {
        return Err(EpisodeError::AttentionShape {
            values: att.values.len(),
            heads: att.heads.len(),
            frames: att.frames,
            tokens: att.tokens,
        });
    }
    att.values
        .chunks_exact(per.max(1))
        .take(att.heads.len())
        .map(|values| FrameInstructionMatrix::new(att.frames, att.tokens, values.to_vec()))
        .collect::<Result<_, _>>()
        .map_err(EpisodeError::TappedAttention)
}

/// The detector heads' matrices as a step answer and its live event carry them.
pub fn wire_attention(heads: &[HeadId], matrices: &[FrameInstructionMatrix]) -> Attention {
    let (frames, tokens) = matrices.first().map_or((0, 0), |m| (m.frames, m.tokens));
    Attention {
        heads: heads.iter().map(|(l, h)| [*l, *h]).collect(),
        frames,
        tokens,
        values: matrices
            .iter()
            .map(|m| m.rows().map(<[f32]>::to_vec).collect())
            .collect(),
    }
}

//! Episode logs under `--log-dir`, in the format `navheads study` reads (`navheads_heads::log`):
//! `<episode_id>.jsonl` (append-only, one record a line, flushed after every record) and, for
//! `record_heads: "all"`, `<episode_id>.heads.safetensors` with every head's matrix on every step.
//!
//! A SIGKILL loses at most the record being written; the sidecar is assembled from its streamed
//! `.partial` file when the episode finishes, is deleted or evicted, or the server drains.
//!
//! An episode kept in the shared state (`serve --state redis://…`) may be served by several
//! replicas in turn, so its log cannot grow in one replica's file: its records are held as lines
//! ([`EpisodeLog::buffered`]), committed to the shared state with the step that made them, and
//! written out whole by the replica that finishes or deletes the episode
//! (`crate::shared::SharedState::write_log`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use navheads_heads::log::{
    EpisodeHeader, EpisodeLogWriter, EpisodeSummary, LogRecord, RollbackRecord, SidecarWriter,
    StepRecord,
};
use navheads_heads::{FrameInstructionMatrix, HeadId, HeadMetrics, HeadsError, config::head_key};

/// The log of one episode.
#[derive(Debug)]
pub struct EpisodeLog {
    episode_id: String,
    jsonl: Sink,
    sidecar: Option<SidecarWriter>,
}

/// Where the records go.
#[derive(Debug)]
enum Sink {
    /// Appended to the file as they come.
    File(EpisodeLogWriter),
    /// Held as JSON lines until [`EpisodeLog::take_lines`]; `path` is where the whole log will be
    /// written.
    Lines { lines: Vec<String>, path: PathBuf },
}

impl Sink {
    fn write(&mut self, record: &LogRecord) -> Result<(), HeadsError> {
        match self {
            Sink::File(writer) => writer.write(record),
            Sink::Lines { lines, path } => {
                let line = serde_json::to_string(record).map_err(|source| HeadsError::Json {
                    path: path.clone(),
                    line: 0,
                    source,
                })?;
                lines.push(line);
                Ok(())
            }
        }
    }

    fn path(&self) -> &Path {
        match self {
            Sink::File(writer) => writer.path(),
            Sink::Lines { path, .. } => path,
        }
    }
}

impl EpisodeLog {
    /// Creates `<dir>/<episode_id>.jsonl` and writes the header; with `sidecar_heads`, also starts
    /// the sidecar for those heads (the header names it).
    pub fn create(
        dir: &Path,
        mut header: EpisodeHeader,
        sidecar_heads: Option<&[HeadId]>,
    ) -> Result<Self, HeadsError> {
        let id = header.episode_id.clone();
        let sidecar = match sidecar_heads {
            Some(heads) => {
                let name = format!("{id}.heads.safetensors");
                let writer = SidecarWriter::create(dir.join(&name), &id, heads)?;
                header.sidecar = Some(name);
                Some(writer)
            }
            None => None,
        };
        let mut jsonl = Sink::File(EpisodeLogWriter::create_new(jsonl_path(dir, &id))?);
        jsonl.write(&LogRecord::Header(header))?;
        Ok(EpisodeLog {
            episode_id: id,
            jsonl,
            sidecar,
        })
    }

    /// A log whose records are held as lines (see the module doc), to become
    /// `<dir>/<episode_id>.jsonl`; with `header`, the header is its first line. Every head is
    /// recorded inline: a buffered log has no sidecar.
    pub fn buffered(
        dir: &Path,
        episode_id: &str,
        header: Option<EpisodeHeader>,
    ) -> Result<Self, HeadsError> {
        let mut jsonl = Sink::Lines {
            lines: Vec::new(),
            path: jsonl_path(dir, episode_id),
        };
        if let Some(header) = header {
            jsonl.write(&LogRecord::Header(header))?;
        }
        Ok(EpisodeLog {
            episode_id: episode_id.into(),
            jsonl,
            sidecar: None,
        })
    }

    /// The file the log is (or will be) in.
    pub fn path(&self) -> &Path {
        self.jsonl.path()
    }

    /// The lines written since the last call (none for a file log).
    pub fn take_lines(&mut self) -> Vec<String> {
        match &mut self.jsonl {
            Sink::File(_) => Vec::new(),
            Sink::Lines { lines, .. } => std::mem::take(lines),
        }
    }

    /// Appends one inference step. `matrices[i]` belongs to `heads[i]`: inline in the record when
    /// there is no sidecar, else streamed to the sidecar with only their metrics inline.
    pub fn step(
        &mut self,
        mut record: StepRecord,
        heads: &[HeadId],
        matrices: &[FrameInstructionMatrix],
    ) -> Result<(), HeadsError> {
        record.metrics_per_head = heads
            .iter()
            .zip(matrices)
            .map(|(h, m)| (head_key(*h), HeadMetrics::from_matrix(m)))
            .collect();
        match &mut self.sidecar {
            Some(sidecar) => sidecar.push_step(record.step, matrices)?,
            None => {
                record.matrices = heads
                    .iter()
                    .zip(matrices)
                    .map(|(h, m)| (head_key(*h), m.clone()))
                    .collect();
            }
        }
        self.jsonl.write(&LogRecord::Step(record))
    }

    /// Records that the steps after `to_step` were undone.
    pub fn rollback(&mut self, to_step: usize) -> Result<(), HeadsError> {
        let record = RollbackRecord {
            episode_id: self.episode_id.clone(),
            to_step,
        };
        self.jsonl.write(&LogRecord::Rollback(record))
    }

    /// Writes the summary and closes the log (the sidecar is assembled).
    pub fn finish(mut self, summary: EpisodeSummary) -> Result<PathBuf, HeadsError> {
        self.write_summary(summary)?;
        self.close()
    }

    /// Writes the summary, the last record, and leaves the log open (a buffered log's lines are
    /// then taken with [`EpisodeLog::take_lines`]).
    pub fn write_summary(&mut self, summary: EpisodeSummary) -> Result<(), HeadsError> {
        self.jsonl.write(&LogRecord::Summary(summary))
    }

    /// Closes the log without a summary (delete, eviction, shutdown).
    pub fn close(self) -> Result<PathBuf, HeadsError> {
        if let Some(sidecar) = self.sidecar {
            sidecar.finish()?;
        }
        Ok(self.jsonl.path().to_path_buf())
    }
}

/// `<dir>/<episode_id>.jsonl`.
pub fn jsonl_path(dir: &Path, episode_id: &str) -> PathBuf {
    dir.join(format!("{episode_id}.jsonl"))
}

/// The summary's optional fields, taken from a finish request's extra metrics when present
/// (`distance_to_goal`, `ndtw`, `final_pose`); everything else is ignored by the study.
pub fn summary(
    episode_id: &str,
    success: bool,
    spl: f64,
    extra: &BTreeMap<String, serde_json::Value>,
) -> EpisodeSummary {
    let number = |key: &str| extra.get(key).and_then(serde_json::Value::as_f64);
    EpisodeSummary {
        episode_id: episode_id.into(),
        success,
        spl,
        final_pose: extra
            .get("final_pose")
            .and_then(|v| serde_json::from_value(v.clone()).ok()),
        distance_to_goal: number("distance_to_goal"),
        ndtw: number("ndtw"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use navheads_heads::log::{ReadOptions, read_logs, read_sidecar};
    use navheads_heads::{ActionKind, Pose, RecordHeads};

    fn header(id: &str, heads: Vec<HeadId>, record_heads: RecordHeads) -> EpisodeHeader {
        EpisodeHeader {
            episode_id: id.into(),
            source_episode_id: None,
            instruction: "go".into(),
            detector: None,
            heads,
            record_heads,
            sidecar: None,
            model: Some("tiny".into()),
        }
    }

    fn record(id: &str, step: usize, x: f64) -> StepRecord {
        StepRecord {
            episode_id: id.into(),
            step,
            action: ActionKind::Forward,
            action_prob: Some(0.5),
            pose: Pose {
                x,
                ..Pose::default()
            },
            raw_text: Some("The next action is move forward 25 cm.".into()),
            anomaly: None,
            matrices: BTreeMap::new(),
            metrics_per_head: BTreeMap::new(),
        }
    }

    fn matrix(v: f32) -> FrameInstructionMatrix {
        FrameInstructionMatrix::new(2, 2, vec![v, 1.0, 1.0, v]).unwrap()
    }

    #[test]
    fn jsonl_log_reads_back_with_rollback_and_summary() {
        let dir = tempfile::tempdir().unwrap();
        let heads = vec![(1, 0)];
        let mut log = EpisodeLog::create(
            dir.path(),
            header("ep1", heads.clone(), RecordHeads::Selected),
            None,
        )
        .unwrap();
        for step in 0..3 {
            log.step(
                record("ep1", step, step as f64),
                &heads,
                &[matrix(step as f32)],
            )
            .unwrap();
        }
        log.rollback(1).unwrap();
        log.step(record("ep1", 2, 9.0), &heads, &[matrix(5.0)])
            .unwrap();
        let extra = BTreeMap::from([("ndtw".to_string(), serde_json::json!(0.5))]);
        let path = log.finish(summary("ep1", true, 0.75, &extra)).unwrap();
        assert_eq!(path, dir.path().join("ep1.jsonl"));

        let opts = ReadOptions {
            heads: None,
            matrices: true,
        };
        let episodes: Vec<_> = read_logs(&[dir.path().to_path_buf()], None, opts)
            .unwrap()
            .collect();
        assert_eq!(episodes.len(), 1);
        let ep = episodes[0].as_ref().unwrap();
        assert_eq!((ep.success, ep.spl), (Some(true), Some(0.75)));
        assert_eq!(
            ep.steps.iter().map(|s| s.step).collect::<Vec<_>>(),
            vec![0, 1, 2]
        );
        let last = &ep.steps[2].heads[&(1, 0)];
        assert_eq!(last.matrix.as_ref().unwrap(), &matrix(5.0));
    }

    #[test]
    fn all_heads_go_to_the_sidecar() {
        let dir = tempfile::tempdir().unwrap();
        let heads = vec![(0, 0), (0, 1)];
        let mut log = EpisodeLog::create(
            dir.path(),
            header("ep2", heads.clone(), RecordHeads::All),
            Some(&heads),
        )
        .unwrap();
        log.step(record("ep2", 0, 0.0), &heads, &[matrix(1.0), matrix(2.0)])
            .unwrap();
        log.close().unwrap();
        let text = std::fs::read_to_string(dir.path().join("ep2.jsonl")).unwrap();
        assert!(
            text.contains("\"sidecar\":\"ep2.heads.safetensors\""),
            "{text}"
        );
        assert!(
            !text.contains("\"matrices\""),
            "matrices must not be inline: {text}"
        );
        let sidecar = read_sidecar(dir.path().join("ep2.heads.safetensors")).unwrap();
        assert_eq!(sidecar.heads, heads);
        assert_eq!(sidecar.steps[0].1[1], matrix(2.0));
    }
}

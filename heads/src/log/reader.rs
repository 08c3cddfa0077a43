//! Streaming readers: episodes come out one at a time, each holding only the heads asked for, so
//! memory stays bounded by one episode (plus the episodes still open in an interleaved file).

use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet, VecDeque};
use std::io::BufRead;
use std::path::{Path, PathBuf};

use super::{HivlaRow, LogRecord, StepRecord, open_maybe_gz, read_sidecar};
use crate::config::parse_head_key;
use crate::{ActionKind, FrameInstructionMatrix, HeadId, HeadMetrics, HeadsError, Pose};

/// Which on-disk format a log file has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogFormat {
    /// Our JSONL ([`super::LogRecord`] lines).
    Navheads,
    /// The paper's JSONL ([`super::HivlaRow`] lines).
    Hivla,
}

/// What to keep from each step.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReadOptions {
    /// Keep only these heads (`None`: every head in the log).
    pub heads: Option<BTreeSet<HeadId>>,
    /// Keep the matrices too (needed by the H_tmp stage); metrics are always there.
    pub matrices: bool,
}

/// One head on one step.
#[derive(Debug, Clone, PartialEq)]
pub struct HeadObservation {
    /// Stored metrics, or computed from the matrix when only the matrix was logged.
    pub metrics: HeadMetrics,
    /// The matrix, when logged and asked for.
    pub matrix: Option<FrameInstructionMatrix>,
}

/// One step as the study sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct LoggedStep {
    /// VLA step index.
    pub step: usize,
    /// The chosen action.
    pub action: ActionKind,
    /// Its probability, if logged.
    pub action_prob: Option<f64>,
    /// Position *after* the action, metres (see [`super::StepRecord::pose`]).
    pub position: [f64; 3],
    /// The heads kept.
    pub heads: BTreeMap<HeadId, HeadObservation>,
}

/// One episode as the study sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct LoggedEpisode {
    /// The log's episode id.
    pub episode_id: String,
    /// The dataset episode id, when it differs.
    pub source_episode_id: Option<String>,
    /// The instruction, when logged.
    pub instruction: Option<String>,
    /// From the summary record (`None` without one, and always for the paper's format).
    pub success: Option<bool>,
    /// From the summary record.
    pub spl: Option<f64>,
    /// Steps by increasing index.
    pub steps: Vec<LoggedStep>,
}

impl LoggedEpisode {
    /// The id to look the reference path up by.
    pub fn reference_id(&self) -> &str {
        self.source_episode_id
            .as_deref()
            .unwrap_or(&self.episode_id)
    }
}

/// Expands folders to their `*.jsonl` / `*.jsonl.gz` files (sorted); files are kept as given.
pub fn log_files(paths: &[PathBuf]) -> Result<Vec<PathBuf>, HeadsError> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut found: Vec<PathBuf> = std::fs::read_dir(p)
                .map_err(|e| HeadsError::io(p, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| {
                    let name = f.file_name().and_then(|n| n.to_str()).unwrap_or("");
                    f.is_file() && (name.ends_with(".jsonl") || name.ends_with(".jsonl.gz"))
                })
                .collect();
            found.sort();
            out.extend(found);
        } else {
            out.push(p.clone());
        }
    }
    if out.is_empty() {
        return Err(HeadsError::NoLogFiles);
    }
    Ok(out)
}

/// Streams the episodes of every log (files and folders, see [`log_files`]). `format: None` detects
/// each file's format from its first record.
pub fn read_logs(
    paths: &[PathBuf],
    format: Option<LogFormat>,
    opts: ReadOptions,
) -> Result<LogIter, HeadsError> {
    Ok(LogIter {
        files: log_files(paths)?.into(),
        format,
        opts,
        current: None,
    })
}

/// One item of [`LogIter`].
pub type LogItem = Result<LoggedEpisode, HeadsError>;

/// Iterator returned by [`read_logs`]. After an error it yields nothing more from that file.
pub struct LogIter {
    files: VecDeque<PathBuf>,
    format: Option<LogFormat>,
    opts: ReadOptions,
    current: Option<FileState>,
}

impl Iterator for LogIter {
    type Item = LogItem;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some(state) = &mut self.current {
                match state.next_episode(&self.opts) {
                    Ok(Some(ep)) => return Some(Ok(ep)),
                    Ok(None) => self.current = None,
                    Err(e) => {
                        self.current = None;
                        return Some(Err(e));
                    }
                }
            }
            let path = self.files.pop_front()?;
            match FileState::open(path, self.format) {
                Ok(s) => self.current = Some(s),
                Err(e) => return Some(Err(e)),
            }
        }
    }
}

struct Lines {
    path: PathBuf,
    inner: Box<dyn BufRead + Send>,
    peeked: Option<String>,
    number: usize,
}

impl Lines {
    /// Next non-empty line and its 1-based number.
    fn next_line(&mut self) -> Result<Option<(usize, String)>, HeadsError> {
        if let Some(l) = self.peeked.take() {
            return Ok(Some((self.number, l)));
        }
        loop {
            let mut buf = String::new();
            let n = self
                .inner
                .read_line(&mut buf)
                .map_err(|source| HeadsError::Read {
                    path: self.path.clone(),
                    line: self.number + 1,
                    source,
                })?;
            if n == 0 {
                return Ok(None);
            }
            self.number += 1;
            if !buf.trim().is_empty() {
                return Ok(Some((self.number, buf)));
            }
        }
    }

    fn json<T: serde::de::DeserializeOwned>(
        &self,
        line: usize,
        text: &str,
    ) -> Result<T, HeadsError> {
        serde_json::from_str(text).map_err(|source| HeadsError::Json {
            path: self.path.clone(),
            line,
            source,
        })
    }

    fn format_err(&self, line: usize, message: impl Into<String>) -> HeadsError {
        HeadsError::Format {
            path: self.path.clone(),
            line,
            message: message.into(),
        }
    }

    /// `source`, met in the record on `line`.
    fn record_err(&self, line: usize, source: HeadsError) -> HeadsError {
        HeadsError::Record {
            path: self.path.clone(),
            line,
            source: Box::new(source),
        }
    }
}

enum FileState {
    Navheads(NavheadsFile),
    Hivla(HivlaFile),
}

impl FileState {
    fn open(path: PathBuf, format: Option<LogFormat>) -> Result<Self, HeadsError> {
        let inner = open_maybe_gz(&path)?;
        let mut lines = Lines {
            path,
            inner,
            peeked: None,
            number: 0,
        };
        let format = match format {
            Some(f) => f,
            None => match lines.next_line()? {
                None => LogFormat::Navheads,
                Some((n, text)) => {
                    let v: serde_json::Value = lines.json(n, &text)?;
                    let f = if v.get("type").is_some() {
                        LogFormat::Navheads
                    } else if v.get("metrics_per_head").is_some() || v.get("agent_x").is_some() {
                        LogFormat::Hivla
                    } else {
                        return Err(lines.format_err(
                            n,
                            "neither a navheads record (\"type\") nor a HiVLA row",
                        ));
                    };
                    lines.peeked = Some(text);
                    f
                }
            },
        };
        Ok(match format {
            LogFormat::Navheads => FileState::Navheads(NavheadsFile {
                lines,
                open: HashMap::new(),
                order: VecDeque::new(),
            }),
            LogFormat::Hivla => FileState::Hivla(HivlaFile {
                lines,
                current: None,
                seen: HashSet::new(),
                done: false,
            }),
        })
    }

    fn next_episode(&mut self, opts: &ReadOptions) -> Result<Option<LoggedEpisode>, HeadsError> {
        match self {
            FileState::Navheads(f) => f.next_episode(opts),
            FileState::Hivla(f) => f.next_episode(opts),
        }
    }
}

/// A head's data as read, before metrics are filled in.
type RawHeads = BTreeMap<HeadId, (Option<HeadMetrics>, Option<FrameInstructionMatrix>)>;

struct RawStep {
    step: usize,
    action: ActionKind,
    action_prob: Option<f64>,
    pose: Pose,
    heads: RawHeads,
}

struct OpenEpisode {
    header: super::EpisodeHeader,
    /// The header's line, which episode-level errors name.
    line: usize,
    steps: Vec<RawStep>,
}

struct NavheadsFile {
    lines: Lines,
    open: HashMap<String, OpenEpisode>,
    order: VecDeque<String>,
}

impl NavheadsFile {
    fn next_episode(&mut self, opts: &ReadOptions) -> Result<Option<LoggedEpisode>, HeadsError> {
        while let Some((n, text)) = self.lines.next_line()? {
            let record: LogRecord = self.lines.json(n, &text)?;
            match record {
                LogRecord::Header(h) => {
                    if self.open.contains_key(&h.episode_id) {
                        return Err(self
                            .lines
                            .format_err(n, format!("second header for episode {}", h.episode_id)));
                    }
                    self.order.push_back(h.episode_id.clone());
                    self.open.insert(
                        h.episode_id.clone(),
                        OpenEpisode {
                            header: h,
                            line: n,
                            steps: Vec::new(),
                        },
                    );
                }
                LogRecord::Step(s) => {
                    let ep =
                        self.open
                            .get_mut(&s.episode_id)
                            .ok_or_else(|| HeadsError::Format {
                                path: self.lines.path.clone(),
                                line: n,
                                message: format!(
                                    "step for episode {} before its header",
                                    s.episode_id
                                ),
                            })?;
                    if let Some(last) = ep.steps.last()
                        && s.step <= last.step
                    {
                        return Err(self
                            .lines
                            .format_err(n, format!("step {} after step {}", s.step, last.step)));
                    }
                    let raw = filter_step(s, opts).map_err(|e| self.lines.record_err(n, e))?;
                    ep.steps.push(raw);
                }
                LogRecord::Rollback(r) => {
                    if let Some(ep) = self.open.get_mut(&r.episode_id) {
                        ep.steps.retain(|s| s.step <= r.to_step);
                    }
                }
                LogRecord::Summary(s) => {
                    let ep = self
                        .open
                        .remove(&s.episode_id)
                        .ok_or_else(|| HeadsError::Format {
                            path: self.lines.path.clone(),
                            line: n,
                            message: format!(
                                "summary for episode {} without an open header",
                                s.episode_id
                            ),
                        })?;
                    self.order.retain(|id| *id != s.episode_id);
                    return self.finish(ep, Some(&s), opts).map(Some);
                }
            }
        }
        while let Some(id) = self.order.pop_front() {
            if let Some(ep) = self.open.remove(&id) {
                return self.finish(ep, None, opts).map(Some);
            }
        }
        Ok(None)
    }

    fn finish(
        &self,
        ep: OpenEpisode,
        summary: Option<&super::EpisodeSummary>,
        opts: &ReadOptions,
    ) -> Result<LoggedEpisode, HeadsError> {
        let OpenEpisode {
            header,
            line,
            mut steps,
        } = ep;
        let at_header = |source: HeadsError| HeadsError::Episode {
            path: self.lines.path.clone(),
            line,
            episode: header.episode_id.clone(),
            source: Box::new(source),
        };
        if let Some(name) = &header.sidecar {
            // Only open the sidecar when a wanted head lacks data inline.
            let lacking =
                |e: Option<&(Option<HeadMetrics>, Option<FrameInstructionMatrix>)>| match e {
                    None => true,
                    Some((m, x)) => (m.is_none() && x.is_none()) || (opts.matrices && x.is_none()),
                };
            let needs_sidecar = steps.iter().any(|s| match &opts.heads {
                Some(set) => set.iter().any(|h| lacking(s.heads.get(h))),
                None => s.heads.is_empty() || s.heads.values().any(|e| lacking(Some(e))),
            });
            if needs_sidecar {
                let dir = self.lines.path.parent().unwrap_or(Path::new("."));
                fill_from_sidecar(&dir.join(name), &mut steps, opts).map_err(at_header)?;
            }
        }
        Ok(assemble(header, steps, summary, opts))
    }
}

/// Turns an episode's records into what the study reads (no sidecar lookup).
fn assemble(
    header: super::EpisodeHeader,
    steps: Vec<RawStep>,
    summary: Option<&super::EpisodeSummary>,
    opts: &ReadOptions,
) -> LoggedEpisode {
    // The pose is logged before each action; the position after step t's action is the pose of
    // step t+1, and the summary's final pose (else the last pose) after the last one.
    let final_pos = summary
        .and_then(|s| s.final_pose)
        .or(steps.last().map(|s| s.pose));
    let mut positions: Vec<[f64; 3]> = steps.iter().skip(1).map(|s| pose_xyz(&s.pose)).collect();
    if let Some(p) = final_pos {
        positions.push(pose_xyz(&p));
    }
    let steps = steps
        .into_iter()
        .zip(positions)
        .map(|(s, position)| finish_step(s, position, opts))
        .collect();
    LoggedEpisode {
        episode_id: header.episode_id,
        source_episode_id: header.source_episode_id,
        instruction: Some(header.instruction),
        success: summary.map(|s| s.success),
        spl: summary.map(|s| s.spl),
        steps,
    }
}

fn pose_xyz(p: &Pose) -> [f64; 3] {
    [p.x, p.y, p.z]
}

fn wanted(opts: &ReadOptions, head: &HeadId) -> bool {
    opts.heads.as_ref().is_none_or(|set| set.contains(head))
}

fn filter_step(s: StepRecord, opts: &ReadOptions) -> Result<RawStep, HeadsError> {
    let mut heads: RawHeads = BTreeMap::new();
    for (key, m) in s.metrics_per_head {
        let head = parse_head_key(&key)?;
        if wanted(opts, &head) {
            heads.entry(head).or_default().0 = Some(m);
        }
    }
    for (key, m) in s.matrices {
        let head = parse_head_key(&key)?;
        if wanted(opts, &head) {
            m.validate()?;
            heads.entry(head).or_default().1 = Some(m);
        }
    }
    Ok(RawStep {
        step: s.step,
        action: s.action,
        action_prob: s.action_prob,
        pose: s.pose,
        heads,
    })
}

fn fill_from_sidecar(
    path: &Path,
    steps: &mut [RawStep],
    opts: &ReadOptions,
) -> Result<(), HeadsError> {
    let sidecar = read_sidecar(path)?;
    let by_step: HashMap<usize, Vec<FrameInstructionMatrix>> = sidecar.steps.into_iter().collect();
    for s in steps.iter_mut() {
        let Some(matrices) = by_step.get(&s.step) else {
            continue;
        };
        for (head, m) in sidecar.heads.iter().zip(matrices) {
            if wanted(opts, head) {
                let entry = s.heads.entry(*head).or_default();
                if entry.1.is_none() {
                    entry.1 = Some(m.clone());
                }
            }
        }
    }
    Ok(())
}

fn finish_step(s: RawStep, position: [f64; 3], opts: &ReadOptions) -> LoggedStep {
    let mut heads = BTreeMap::new();
    for (head, (metrics, matrix)) in s.heads {
        let metrics = match (metrics, &matrix) {
            (Some(m), _) => m,
            (None, Some(x)) => HeadMetrics::from_matrix(x),
            (None, None) => continue,
        };
        let matrix = if opts.matrices { matrix } else { None };
        heads.insert(head, HeadObservation { metrics, matrix });
    }
    LoggedStep {
        step: s.step,
        action: s.action,
        action_prob: s.action_prob,
        position,
        heads,
    }
}

struct HivlaFile {
    lines: Lines,
    current: Option<(String, Vec<LoggedStep>)>,
    seen: HashSet<String>,
    done: bool,
}

impl HivlaFile {
    fn next_episode(&mut self, opts: &ReadOptions) -> Result<Option<LoggedEpisode>, HeadsError> {
        if self.done {
            return Ok(None);
        }
        while let Some((n, text)) = self.lines.next_line()? {
            let row: HivlaRow = self.lines.json(n, &text)?;
            let id = row.episode_key().ok_or_else(|| {
                self.lines
                    .format_err(n, "episode_id is not a string or integer")
            })?;
            let step = hivla_step(row, opts).map_err(|e| self.lines.record_err(n, e))?;
            match &mut self.current {
                Some((cur, steps)) if *cur == id => {
                    if let Some(last) = steps.last()
                        && step.step <= last.step
                    {
                        return Err(self.lines.format_err(
                            n,
                            format!("step {} after step {}", step.step, last.step),
                        ));
                    }
                    steps.push(step);
                }
                _ => {
                    if !self.seen.insert(id.clone()) {
                        return Err(self.lines.format_err(
                            n,
                            format!("episode {id} appears in two separate runs of rows"),
                        ));
                    }
                    let finished = self.current.replace((id, vec![step]));
                    if let Some((id, steps)) = finished {
                        return Ok(Some(hivla_episode(id, steps)));
                    }
                }
            }
        }
        self.done = true;
        Ok(self
            .current
            .take()
            .map(|(id, steps)| hivla_episode(id, steps)))
    }
}

fn hivla_step(row: HivlaRow, opts: &ReadOptions) -> Result<LoggedStep, HeadsError> {
    let mut heads = BTreeMap::new();
    for (key, metrics) in row.metrics_per_head {
        let head = parse_head_key(&key)?;
        if wanted(opts, &head) {
            heads.insert(
                head,
                HeadObservation {
                    metrics,
                    matrix: None,
                },
            );
        }
    }
    Ok(LoggedStep {
        step: row.step,
        action: row.action_name,
        action_prob: row.action_prob,
        position: [row.agent_x, row.agent_y, row.agent_z],
        heads,
    })
}

fn hivla_episode(episode_id: String, steps: Vec<LoggedStep>) -> LoggedEpisode {
    LoggedEpisode {
        episode_id,
        source_episode_id: None,
        instruction: None,
        success: None,
        spl: None,
        steps,
    }
}

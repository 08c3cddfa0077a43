//! VLN-CE R2R episode files (`{split}.json[.gz]`) and their ground-truth paths (`{split}_gt.json[.gz]`).

use std::collections::HashMap;
use std::io::Read;
use std::path::Path;

use serde::Deserialize;

use crate::error::StudyError;
use navheads_heads::ActionKind;

/// One R2R episode, the fields the study uses. Coordinates are Habitat's (y up), metres.
#[derive(Debug, Clone, PartialEq)]
pub struct R2rEpisode {
    /// `episode_id` (an integer in the files, kept as its decimal string as the VLN-CE loader does).
    pub episode_id: String,
    /// `instruction.instruction_text`.
    pub instruction: String,
    /// `reference_path`: the sparse nav-graph waypoints, start first (empty on the test split).
    pub reference_path: Vec<[f64; 3]>,
    /// `start_position`.
    pub start_position: [f64; 3],
    /// `scene_id`, e.g. `mp3d/<scan>/<scan>.glb`.
    pub scene_id: String,
}

/// The dense teacher path of one episode from a `_gt` file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct GtPath {
    /// The start, then the position after each MOVE_FORWARD.
    pub locations: Vec<[f64; 3]>,
    /// VLN-CE action ids (see [`ActionKind::from_vlnce_id`]), ending with 0 (STOP).
    pub actions: Vec<u8>,
    /// Number of MOVE_FORWARD actions.
    pub forward_steps: usize,
}

impl GtPath {
    /// The path as the labeler sees an agent: each action with the position after it. Errors when
    /// an action id is unknown or the forwards outnumber the locations.
    pub fn trajectory(&self) -> Result<Vec<(ActionKind, [f64; 3])>, StudyError> {
        let mut at = 0usize;
        let mut out = Vec::with_capacity(self.actions.len());
        for &id in &self.actions {
            let action = ActionKind::from_vlnce_id(id)
                .ok_or_else(|| StudyError::Data(format!("unknown VLN-CE action id {id}")))?;
            if action == ActionKind::Forward {
                at += 1;
            }
            let pos = self.locations.get(at).ok_or_else(|| {
                StudyError::Data(format!(
                    "{} locations for {} forward steps",
                    self.locations.len(),
                    at
                ))
            })?;
            out.push((action, *pos));
        }
        Ok(out)
    }
}

#[derive(Deserialize)]
struct RawFile {
    episodes: Vec<RawEpisode>,
}

#[derive(Deserialize)]
struct RawEpisode {
    episode_id: serde_json::Value,
    #[serde(default)]
    scene_id: String,
    start_position: [f64; 3],
    instruction: RawInstruction,
    #[serde(default)]
    reference_path: Vec<[f64; 3]>,
}

#[derive(Deserialize)]
struct RawInstruction {
    instruction_text: String,
}

/// Reads an R2R episode file (`.json` or `.json.gz`).
pub fn read_episodes(path: impl AsRef<Path>) -> Result<Vec<R2rEpisode>, StudyError> {
    let path = path.as_ref();
    let raw: RawFile = read_json(path)?;
    raw.episodes
        .into_iter()
        .map(|e| {
            let episode_id = id_string(&e.episode_id).ok_or_else(|| StudyError::Format {
                path: path.into(),
                line: 0,
                message: format!(
                    "episode_id {} is neither an integer nor a string",
                    e.episode_id
                ),
            })?;
            Ok(R2rEpisode {
                episode_id,
                instruction: e.instruction.instruction_text,
                reference_path: e.reference_path,
                start_position: e.start_position,
                scene_id: e.scene_id,
            })
        })
        .collect()
}

/// Reads a `_gt` file (`.json` or `.json.gz`): episode id → teacher path.
pub fn read_gt(path: impl AsRef<Path>) -> Result<HashMap<String, GtPath>, StudyError> {
    read_json(path.as_ref())
}

/// Episodes of several files by id (later files win on duplicate ids).
#[derive(Debug, Default, Clone)]
pub struct R2rIndex {
    episodes: HashMap<String, R2rEpisode>,
}

impl R2rIndex {
    /// Reads and indexes every file.
    pub fn read(paths: &[impl AsRef<Path>]) -> Result<Self, StudyError> {
        let mut index = R2rIndex::default();
        for p in paths {
            index.extend(read_episodes(p)?);
        }
        Ok(index)
    }

    /// Adds episodes.
    pub fn extend(&mut self, episodes: impl IntoIterator<Item = R2rEpisode>) {
        self.episodes
            .extend(episodes.into_iter().map(|e| (e.episode_id.clone(), e)));
    }

    /// The episode with this id.
    pub fn get(&self, episode_id: &str) -> Option<&R2rEpisode> {
        self.episodes.get(episode_id)
    }

    /// Number of episodes.
    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    /// True when no episode is indexed.
    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }
}

fn id_string(v: &serde_json::Value) -> Option<String> {
    match v {
        serde_json::Value::Number(n) => Some(n.to_string()),
        serde_json::Value::String(s) => Some(s.clone()),
        _ => None,
    }
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, StudyError> {
    let mut bytes = Vec::new();
    navheads_heads::log::open_maybe_gz(path)?
        .read_to_end(&mut bytes)
        .map_err(|e| StudyError::io(path, e))?;
    serde_json::from_slice(&bytes).map_err(|source| StudyError::Json {
        path: path.into(),
        line: 0,
        source,
    })
}

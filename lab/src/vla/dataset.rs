//! The dataset: a JSONL manifest, one [`EpisodeRecord`] a line (poses, not pixels), and the
//! trainer's view of it: for step `t` of an episode, the 8 frames NaVILA sees, rendered on
//! demand and the same bit for bit every time, with the instruction and the expert's answer.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use image::RgbImage;
use navheads_model::select_frames;
use navheads_sim::{Camera, LandmarkWorld};

use super::episode::{EpisodeRecord, pose2};
use super::frames_at;

/// One training sample.
#[derive(Debug, Clone, PartialEq)]
pub struct VlaSample {
    /// NaVILA's 8 frames, oldest first; the last is the current view.
    pub frames: Vec<RgbImage>,
    pub instruction: String,
    /// The expert's answer sentence: the label.
    pub answer: String,
}

impl VlaSample {
    /// The slots NaVILA fills from a non-empty frame history (black pads of the current frame's
    /// size in front when the history is short; [`select_frames`]).
    pub fn from_history(
        history: &[RgbImage],
        num_frames: usize,
        instruction: impl Into<String>,
        answer: impl Into<String>,
    ) -> Self {
        let (w, h) = history.last().map_or((1, 1), |f| f.dimensions());
        let frames = select_frames(history.len(), num_frames)
            .into_iter()
            .map(|slot| slot.map_or_else(|| RgbImage::new(w, h), |i| history[i].clone()))
            .collect();
        Self {
            frames,
            instruction: instruction.into(),
            answer: answer.into(),
        }
    }
}

/// A manifest that cannot be read or a sample that does not exist.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}, line {line}: {source}")]
    Parse {
        path: PathBuf,
        line: usize,
        source: serde_json::Error,
    },
    #[error("episode {episode} of {episodes} does not exist")]
    NoEpisode { episode: usize, episodes: usize },
    #[error("episode {episode} has {steps} steps, not step {step}")]
    NoStep {
        episode: usize,
        step: usize,
        steps: usize,
    },
    #[error("episode {episode}: {source}")]
    World {
        episode: usize,
        source: navheads_controller::config::ConfigError,
    },
}

/// Writes `records` as a JSONL manifest.
pub fn write_manifest(path: &Path, records: &[EpisodeRecord]) -> Result<(), DatasetError> {
    let io = |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut out = BufWriter::new(File::create(path).map_err(io)?);
    for r in records {
        serde_json::to_writer(&mut out, r).map_err(|e| io(e.into()))?;
        out.write_all(b"\n").map_err(io)?;
    }
    out.flush().map_err(io)
}

/// A manifest loaded for sampling.
#[derive(Debug, Clone)]
pub struct VlaDataset {
    episodes: Vec<EpisodeRecord>,
}

impl VlaDataset {
    /// Reads a JSONL manifest (blank lines skipped).
    pub fn open(path: impl AsRef<Path>) -> Result<Self, DatasetError> {
        let path = path.as_ref();
        let io = |source| DatasetError::Io {
            path: path.to_path_buf(),
            source,
        };
        let reader = BufReader::new(File::open(path).map_err(io)?);
        let mut episodes = Vec::new();
        for (i, line) in reader.lines().enumerate() {
            let line = line.map_err(io)?;
            if line.trim().is_empty() {
                continue;
            }
            episodes.push(
                serde_json::from_str(&line).map_err(|source| DatasetError::Parse {
                    path: path.to_path_buf(),
                    line: i + 1,
                    source,
                })?,
            );
        }
        Ok(Self { episodes })
    }

    /// A dataset of records already in memory.
    pub fn from_records(episodes: Vec<EpisodeRecord>) -> Self {
        Self { episodes }
    }

    /// The episodes.
    pub fn episodes(&self) -> &[EpisodeRecord] {
        &self.episodes
    }

    /// Number of episodes.
    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    /// True when there are no episodes.
    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    /// Every `(episode, step)` pair, in order: one sample each.
    pub fn index(&self) -> Vec<(usize, usize)> {
        self.episodes
            .iter()
            .enumerate()
            .flat_map(|(e, r)| (0..r.steps.len()).map(move |t| (e, t)))
            .collect()
    }

    /// Step `step` of episode `episode`: its 8 frames, the instruction and the expert's answer.
    pub fn sample(&self, episode: usize, step: usize) -> Result<VlaSample, DatasetError> {
        let r = self.episodes.get(episode).ok_or(DatasetError::NoEpisode {
            episode,
            episodes: self.episodes.len(),
        })?;
        let s = r.steps.get(step).ok_or(DatasetError::NoStep {
            episode,
            step,
            steps: r.steps.len(),
        })?;
        let world_err = |source| DatasetError::World { episode, source };
        let world = LandmarkWorld::generate(r.world.clone()).map_err(world_err)?;
        let camera = Camera::new(LandmarkWorld::camera_config(r.image_size)).map_err(world_err)?;
        let poses: Vec<_> = r.steps[..=step].iter().map(|s| pose2(s.pose)).collect();
        Ok(VlaSample {
            frames: frames_at(&world, &camera, r.image_size, &poses, step),
            instruction: r.instruction.clone(),
            answer: s.answer.clone(),
        })
    }
}

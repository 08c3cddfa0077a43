//! Instruction-following data for a NaVILA-architecture model trained in the simulator.
//!
//! - [`route`]: a route through 1–3 landmarks of a [`navheads_sim::LandmarkWorld`] and the
//!   instruction read off its A* path ([`Route`]);
//! - [`expert`]: the A* expert answering in NaVILA's vocabulary and the exact discrete executor
//!   ([`VlaExpert`], [`Executor`], [`Move`]);
//! - [`episode`]: episodes driven by the expert (optionally with DART noise) or a [`Learner`]
//!   (DAgger), with injected deviations and the study's per-step ground truth;
//! - [`dataset`]: the JSONL manifest (poses, not pixels) and the trainer's samples, frames
//!   rendered on demand ([`VlaDataset`], [`VlaSample`]);
//! - [`learner`]: a NaVILA checkpoint as a [`Learner`] ([`NavilaLearner`], blind or not);
//! - [`eval`]: closed-loop evaluation of a driver, its metrics, and the episode logs and R2R files
//!   the attention study reads;
//! - [`net`]: the trainable forward (the inference model's computation on candle `Var`s) and the
//!   VILA-layout writer; [`train`]: AdamW with warmup and cosine decay, validation, resumable
//!   checkpoints, the log; [`data`]: the [`SampleSource`] trait over these episodes, a JSONL
//!   manifest of PNG frames and a synthetic task.
//!
//! World seeds come in disjoint ranges per [`Split`].

pub mod data;
pub mod dataset;
pub mod episode;
pub mod eval;
pub mod expert;
pub mod learner;
pub mod net;
pub mod route;
pub mod train;

pub use data::{EpisodeSource, ManifestSource, SampleSource, SideSource, SyntheticSource};
pub use dataset::{DatasetError, VlaDataset, VlaSample, write_manifest};
pub use episode::{
    Deviation, EpisodeConfig, EpisodeError, EpisodeRecord, EpisodeSetup, EpisodeSpec, Learner,
    Policy, Source, StepRecord, dagger_iteration, pushed_pose, run_episode, wrong_turn_moves,
};
pub use eval::{Driver, EpisodeResult, Summary, evaluate_episode};
pub use expert::{Executor, Move, VlaExpert, VlaExpertConfig};
pub use learner::{BLIND_INSTRUCTION, LearnerOptions, NavilaLearner};
pub use net::{NetInit, PositionInit, VlaNet, VlaSize, VlaTokenizer};
pub use route::{Clause, ClauseKind, Route, RouteConfig, Side};
pub use train::{VlaTrainConfig, VlaTrainer};

use image::RgbImage;
use navheads_controller::geometry::Pose2;
use navheads_sim::{Camera, LandmarkWorld};
use serde::{Deserialize, Serialize};

/// Frames NaVILA sees per step (`num_video_frames` of its config): 7 of history and the current.
pub const NUM_FRAMES: usize = 8;

/// World seeds per split: train `0..1_000_000`, val `1_000_000..2_000_000`, test
/// `2_000_000..3_000_000`.
pub const SPLIT_SEEDS: u64 = 1_000_000;

/// Which part of the data an episode belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    /// Every split.
    pub const ALL: [Split; 3] = [Split::Train, Split::Val, Split::Test];

    /// The first world seed of the split.
    pub fn first_seed(self) -> u64 {
        match self {
            Split::Train => 0,
            Split::Val => SPLIT_SEEDS,
            Split::Test => 2 * SPLIT_SEEDS,
        }
    }

    /// The world seed of episode `index` (panics past [`SPLIT_SEEDS`], where it would reach the
    /// next split's range).
    pub fn world_seed(self, index: u64) -> u64 {
        assert!(
            index < SPLIT_SEEDS,
            "episode index {index} past the split's {SPLIT_SEEDS} seeds"
        );
        self.first_seed() + index
    }

    /// The split a world seed belongs to.
    pub fn of_seed(seed: u64) -> Option<Split> {
        Split::ALL
            .into_iter()
            .find(|s| (s.first_seed()..s.first_seed() + SPLIT_SEEDS).contains(&seed))
    }
}

/// The frame seen from `pose`, as an image.
pub fn render(world: &LandmarkWorld, camera: &Camera, pose: &Pose2) -> RgbImage {
    let frame = camera.render(world.terrain(), pose);
    RgbImage::from_raw(frame.width, frame.height, frame.rgb).expect("w·h·3 bytes")
}

/// NaVILA's 8 frames at step `t` of a trajectory (`poses[..=t]` seen so far), chosen by
/// [`navheads_model::select_frames`] as the model does; a slot before the history starts is a
/// black `size` × `size` frame, as the model pads (`Navila::black_frame`).
pub fn frames_at(
    world: &LandmarkWorld,
    camera: &Camera,
    size: u32,
    poses: &[Pose2],
    t: usize,
) -> Vec<RgbImage> {
    navheads_model::select_frames(t + 1, NUM_FRAMES)
        .into_iter()
        .map(|slot| match slot {
            Some(i) => render(world, camera, &poses[i]),
            None => RgbImage::new(size, size),
        })
        .collect()
}

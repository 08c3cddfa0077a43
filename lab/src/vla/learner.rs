//! A NaVILA checkpoint as the driver of an episode: [`NavilaLearner`] answers each step with the
//! model's constrained decoding (what `navheads serve` does by default), over the 8 frames the
//! episode hands it, each frame encoded once.

use std::collections::HashMap;
use std::hash::{Hash, Hasher};

use image::RgbImage;
use navheads_model::{FrameFeatures, Navila, StepOptions, StepOutput};

use super::episode::Learner;

/// The instruction a blind driver gets in place of the episode's: a fixed text that names no
/// landmark, turn or goal. NaVILA's prompt builder refuses an empty instruction ("the instruction
/// is empty"), so blank means this text.
pub const BLIND_INSTRUCTION: &str = "go to the goal";

/// Frames kept in the cache before it is emptied (an episode of 60 steps sees at most 61 distinct
/// frames: its own and the black pad).
pub const FRAME_CACHE_CAP: usize = 512;

/// What the learner does besides answering.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LearnerOptions {
    /// Answer to [`BLIND_INSTRUCTION`] instead of the episode's instruction.
    pub blind: bool,
    /// Tap every head of the model on every step (for the study's logs).
    pub tap_all_heads: bool,
    /// Keep every step's [`StepOutput`] until [`NavilaLearner::take_outputs`].
    pub keep_outputs: bool,
}

/// A [`Navila`] model answering episode steps.
///
/// Each call gets the 8 frames NaVILA sees at that step (chosen by `select_frames` over the
/// episode's history, black pads first); the learner encodes only the frames it has not seen
/// before (a cache keyed by the pixels, as the server caches an episode's frames) and runs
/// [`Navila::step`] over those 8 features. `select_frames` of a history of 8 picks all 8 in order,
/// so the prompt and every logit are those of a step over the episode's whole history; only
/// `StepOutput::frame_indices` count the 8 slots rather than the episode's frames.
pub struct NavilaLearner<'m> {
    model: &'m Navila,
    opts: LearnerOptions,
    step_options: StepOptions,
    cache: HashMap<u64, FrameFeatures>,
    outputs: Vec<StepOutput>,
    /// Frames encoded so far.
    pub frames_encoded: usize,
    /// Steps answered so far.
    pub steps: usize,
}

impl<'m> NavilaLearner<'m> {
    pub fn new(model: &'m Navila, opts: LearnerOptions) -> Self {
        let taps = if opts.tap_all_heads {
            all_heads(model)
        } else {
            Vec::new()
        };
        Self {
            model,
            opts,
            step_options: StepOptions {
                taps,
                ..StepOptions::default()
            },
            cache: HashMap::new(),
            outputs: Vec::new(),
            frames_encoded: 0,
            steps: 0,
        }
    }

    pub fn model(&self) -> &Navila {
        self.model
    }

    /// The instruction the model is given for an episode's `instruction`.
    pub fn prompt_instruction<'a>(&self, instruction: &'a str) -> &'a str {
        if self.opts.blind {
            BLIND_INSTRUCTION
        } else {
            instruction
        }
    }

    /// The outputs kept since the last call, one per answered step (with
    /// [`LearnerOptions::keep_outputs`]).
    pub fn take_outputs(&mut self) -> Vec<StepOutput> {
        std::mem::take(&mut self.outputs)
    }

    /// Empties the frame cache and the kept outputs (between episodes, to bound memory).
    pub fn reset(&mut self) {
        self.cache.clear();
        self.outputs.clear();
    }

    /// One step: the model's full output.
    pub fn step(
        &mut self,
        frames: &[RgbImage],
        instruction: &str,
    ) -> navheads_model::Result<StepOutput> {
        let keys: Vec<u64> = frames.iter().map(frame_key).collect();
        let mut new: Vec<(u64, &RgbImage)> = Vec::new();
        for (k, f) in keys.iter().zip(frames) {
            if !self.cache.contains_key(k) && !new.iter().any(|(n, _)| n == k) {
                new.push((*k, f));
            }
        }
        if self.cache.len() + new.len() > FRAME_CACHE_CAP {
            self.cache.clear();
            new.clear();
            for (k, f) in keys.iter().zip(frames) {
                if !new.iter().any(|(n, _)| n == k) {
                    new.push((*k, f));
                }
            }
        }
        if !new.is_empty() {
            let images: Vec<RgbImage> = new.iter().map(|(_, f)| (*f).clone()).collect();
            let features = self.model.encode_frames(&images)?;
            self.frames_encoded += features.len();
            for ((k, _), f) in new.iter().zip(features) {
                self.cache.insert(*k, f);
            }
        }
        let history: Vec<FrameFeatures> = keys.iter().map(|k| self.cache[k].clone()).collect();
        let instruction = self.prompt_instruction(instruction).to_string();
        let out = self
            .model
            .step(&instruction, &history, &self.step_options)?;
        self.steps += 1;
        Ok(out)
    }
}

impl Learner for NavilaLearner<'_> {
    fn answer(
        &mut self,
        frames: &[RgbImage],
        instruction: &str,
    ) -> Result<String, Box<dyn std::error::Error + Send + Sync>> {
        let out = self.step(frames, instruction)?;
        let text = out.text.clone();
        if self.opts.keep_outputs {
            self.outputs.push(out);
        }
        Ok(text)
    }
}

/// Every (layer, head) of the model, layer-major (`record_heads: all`'s order).
pub fn all_heads(model: &Navila) -> Vec<(usize, usize)> {
    let heads = model.num_heads();
    (0..model.num_layers())
        .flat_map(|l| (0..heads).map(move |h| (l, h)))
        .collect()
}

/// The cache key of a frame: its size and a hash of its pixels.
fn frame_key(frame: &RgbImage) -> u64 {
    let mut h = std::collections::hash_map::DefaultHasher::new();
    frame.dimensions().hash(&mut h);
    frame.as_raw().hash(&mut h);
    h.finish()
}

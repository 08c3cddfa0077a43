//! NaVILA end to end: frames → SigLIP → projector (cached per frame by the caller), prompt with
//! image placeholders → LLaMA prefill with taps → greedy answer → action.

use std::collections::HashMap;
use std::path::Path;
use std::sync::OnceLock;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use image::RgbImage;
use navheads_api::Action;
use rayon::prelude::*;
use serde::Serialize;

use crate::action::{ANSWERS, ParseError, parse_action};
use crate::checkpoint::{ModelSource, Weights};
use crate::config::NavilaConfig;
use crate::decode::{AnswerTrie, Decoding, Generated, Next, Walk, Walker};
use crate::error::{ModelError, Result};
use crate::hub::HubSettings;
use crate::llama::{DecodeState, Llama, LlamaDims, Pass};
use crate::projector::Projector;
use crate::prompt::{IMAGE_TOKEN_INDEX, PromptLayout, PromptTokenizer, select_frames};
use crate::siglip::VisionTower;
use crate::taps::{TapPlan, TappedAttention};

/// Where the model runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceChoice {
    Cpu,
    /// CUDA device 0; needs a build with the feature `cuda` and a usable GPU.
    Cuda,
}

impl DeviceChoice {
    /// `cuda` in a build with the feature `cuda`, else `cpu`.
    pub fn build_default() -> Self {
        if cfg!(feature = "cuda") {
            Self::Cuda
        } else {
            Self::Cpu
        }
    }
}

impl std::str::FromStr for DeviceChoice {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda),
            other => Err(format!("unknown device `{other}` (cpu or cuda)")),
        }
    }
}

/// Precision of the weights and, on a GPU, of the activations between layers (the CPU computes in
/// f32 whatever the weights' precision). Attention probabilities (and so the taps) and logits are
/// f32 in every case.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    F32,
    Bf16,
    F16,
    /// The LLM's decoder-block linears (Q/K/V, O, gate, up, down) block-quantised as GGUF's Q8_0;
    /// the rest (vision tower, projector, embedding, `lm_head`, norms) in bf16.
    Q8_0,
}

impl Precision {
    /// The dtype of the weights that are not quantised.
    pub fn dtype(self) -> DType {
        match self {
            Self::F32 => DType::F32,
            Self::Bf16 | Self::Q8_0 => DType::BF16,
            Self::F16 => DType::F16,
        }
    }

    /// bf16 on CUDA (NaVILA's training precision), f32 on the CPU.
    pub fn default_for(device: DeviceChoice) -> Self {
        match device {
            DeviceChoice::Cpu => Self::F32,
            DeviceChoice::Cuda => Self::Bf16,
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s {
            "f32" => Ok(Self::F32),
            "bf16" => Ok(Self::Bf16),
            "f16" => Ok(Self::F16),
            "q8_0" => Ok(Self::Q8_0),
            other => Err(format!("unknown dtype `{other}` (f32, bf16, f16 or q8_0)")),
        }
    }
}

/// Where and in which precision the model runs.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// Default: the CPU. [`LoadOptions::new`] opens a GPU.
    pub device: Device,
    /// Default: f32. Weights are converted to it as they are read, so bf16 halves their memory.
    pub dtype: DType,
    /// The LLM's decoder-block linears block-quantised to Q8_0 as they are loaded ([`Precision::Q8_0`]).
    pub q8_0: bool,
    /// Hub cache and network settings for hub ids. Default: from the environment.
    pub hub: HubSettings,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            device: Device::Cpu,
            dtype: DType::F32,
            q8_0: false,
            hub: HubSettings::from_env(),
        }
    }
}

impl LoadOptions {
    /// Opens the chosen device, in `precision` or the device's default. CUDA never falls back to
    /// the CPU: without the feature `cuda` or a usable GPU it is an error that says `--device cpu`.
    pub fn new(device: DeviceChoice, precision: Option<Precision>) -> Result<Self> {
        let precision = precision.unwrap_or(Precision::default_for(device));
        let dtype = precision.dtype();
        let device = match device {
            DeviceChoice::Cpu => Device::Cpu,
            DeviceChoice::Cuda if !cfg!(feature = "cuda") => {
                return Err(ModelError::DeviceUnavailable {
                    message: "this build has no CUDA support: rebuild with `--features cuda`, or \
                              pass `--device cpu`"
                        .into(),
                    source: None,
                });
            }
            DeviceChoice::Cuda => {
                Device::new_cuda(0).map_err(|e| ModelError::DeviceUnavailable {
                    message: "CUDA device 0 is not usable; pass `--device cpu` to run on the CPU"
                        .into(),
                    source: Some(e),
                })?
            }
        };
        Ok(Self {
            device,
            dtype,
            q8_0: precision == Precision::Q8_0,
            hub: HubSettings::from_env(),
        })
    }
}

/// One frame's projector output `[tokens_per_frame, hidden]`, kept on the model's device.
/// Cloning is cheap (a shared tensor handle).
#[derive(Debug, Clone)]
pub struct FrameFeatures(Tensor);

impl FrameFeatures {
    /// Device memory held by this frame.
    pub fn bytes(&self) -> usize {
        self.0.elem_count() * self.0.dtype().size_in_bytes()
    }

    pub fn tensor(&self) -> &Tensor {
        &self.0
    }
}

/// What one VLA step should do besides answering.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOptions {
    /// (layer, head) pairs to tap; empty = no extra work.
    pub taps: Vec<(usize, usize)>,
    pub decoding: Decoding,
    /// Budget for free decoding (NaVILA: 32). Constrained decoding always completes its sentence.
    pub max_new_tokens: usize,
    /// Answer sentences constrained decoding may not produce this step.
    pub banned_answers: Vec<String>,
    /// Constrained decoding runs a forward pass only where the answer trie branches (default). `false`
    /// runs one pass per answer token: the same answer, kept as the reference the tests and the
    /// `step` benchmark compare against.
    pub jump_forward: bool,
}

impl Default for StepOptions {
    fn default() -> Self {
        Self {
            taps: Vec::new(),
            decoding: Decoding::Constrained,
            max_new_tokens: 32,
            banned_answers: Vec::new(),
            jump_forward: true,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StepTiming {
    pub prefill_ms: f64,
    pub decode_ms: f64,
    /// Inside the prefill: building the tap plan, reducing the tapped heads layer by layer and
    /// gathering the matrices (0 without taps). Wall time on the CPU; on a GPU the launches only.
    pub taps_ms: f64,
}

/// Everything one step produced.
#[derive(Debug, Clone)]
pub struct StepOutput {
    pub prompt_token_ids: Vec<i64>,
    pub frame_indices: Vec<Option<usize>>,
    pub frame_spans: Vec<(usize, usize)>,
    pub instruction_span: (usize, usize),
    /// Length of the expanded sequence the LLM ran on (placeholders replaced by frame tokens).
    pub sequence_len: usize,
    pub generated_token_ids: Vec<u32>,
    pub text: String,
    /// `text` as [`parse_action`] reads it; [`crate::answer_action`] adds the fallback of an
    /// answer that names no action.
    pub action: std::result::Result<Action, ParseError>,
    /// Full-softmax probability of the first generated token that carries the action word
    /// (forward/left/right/stop), else of the first token: HiVLA's `action_prob`.
    pub action_prob: f32,
    pub attention: TappedAttention,
    pub timing: StepTiming,
}

/// A serializable description of the loaded model.
#[derive(Debug, Clone, Serialize)]
pub struct ModelSummary {
    pub name: String,
    pub llm: LlamaDims,
    pub vision_hidden: usize,
    pub vision_layers_used: usize,
    pub image_size: usize,
    pub frames_per_step: usize,
    pub tokens_per_frame: usize,
    pub dtype: String,
    pub device: String,
    pub parameters: usize,
}

pub struct Navila {
    config: NavilaConfig,
    vision: VisionTower,
    projector: Projector,
    llm: Llama,
    tokenizer: PromptTokenizer,
    answers: AnswerTrie,
    /// The answers' tokens that carry an action word, whose probability `action_prob` reports.
    action_word_ids: Vec<u32>,
    black: OnceLock<FrameFeatures>,
    name: String,
    /// The precision of the weights that are not quantised.
    dtype: DType,
    /// The decoder blocks' linears are Q8_0.
    q8_0: bool,
    /// The activations' ([`crate::linear::activation_dtype`]): f32 on the CPU for every precision.
    compute: DType,
    parameters: usize,
}

/// Component tensors for [`Navila::from_parts`].
pub(crate) struct Parts {
    pub llm: Weights,
    pub vision: Weights,
    pub projector: Weights,
}

impl Navila {
    /// A checkpoint directory (VILA layout) or a hub id (`owner/name[@revision]`).
    pub fn load(source: &str, opts: &LoadOptions) -> Result<Self> {
        match ModelSource::parse(source)? {
            ModelSource::Dir(dir) => Self::load_dir(&dir, opts),
            ModelSource::Hub { repo, revision } => {
                let dir = crate::hub::resolve(&repo, &revision, &opts.hub)?;
                let mut model = Self::load_dir(&dir, opts)?;
                model.name = repo;
                Ok(model)
            }
        }
    }

    pub fn load_dir(dir: &Path, opts: &LoadOptions) -> Result<Self> {
        let _loading = crate::allocator::PurgeWhileLoading::start();
        let config = NavilaConfig::from_dir(dir)?;
        let (dev, dt) = (&opts.device, opts.dtype);
        let parts = Parts {
            llm: Weights::open(dir, "llm", dt, dev)?.with_q8_0(opts.q8_0),
            vision: Weights::open(dir, "vision_tower", dt, dev)?,
            projector: Weights::open(dir, "mm_projector", dt, dev)?,
        };
        let extra_stops = generation_stops(&dir.join("llm"));
        let tokenizer =
            PromptTokenizer::from_dir(&dir.join("llm"), config.llm.bos_token_id, &extra_stops)?;
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| dir.display().to_string());
        Self::from_parts(config, parts, tokenizer, name, dt)
    }

    pub(crate) fn from_parts(
        config: NavilaConfig,
        parts: Parts,
        tokenizer: PromptTokenizer,
        name: String,
        dtype: DType,
    ) -> Result<Self> {
        let vision = VisionTower::load(&parts.vision, &config.vision, config.vision_layers_used)?;
        let projector = Projector::load(
            &parts.projector,
            config.vision.hidden_size,
            config.llm.hidden_size,
        )?;
        let llm = Llama::load(&parts.llm, &config.llm, config.rope)?;
        let compute = parts.llm.compute_dtype();
        let q8_0 = parts.llm.is_q8_0();
        let answer_ids = ANSWERS
            .iter()
            .map(|a| tokenizer.encode_plain(a))
            .collect::<Result<Vec<_>>>()?;
        if let Some(bad) = answer_ids
            .iter()
            .flatten()
            .find(|&&id| id as usize >= llm.dims().vocab)
        {
            return Err(ModelError::invalid_config(
                "llm/tokenizer.json",
                format!(
                    "token id {bad} is outside the embedding's vocabulary of {}",
                    llm.dims().vocab
                ),
            ));
        }
        let parameters = parameter_count(&config, llm.dims());
        let mut action_word_ids = Vec::new();
        for &id in answer_ids.iter().flatten() {
            if !action_word_ids.contains(&id) && carries_action_word(&tokenizer.decode(&[id])?) {
                action_word_ids.push(id);
            }
        }
        Ok(Self {
            answers: AnswerTrie::new(&answer_ids),
            action_word_ids,
            config,
            vision,
            projector,
            llm,
            tokenizer,
            black: OnceLock::new(),
            name,
            dtype,
            q8_0,
            compute,
            parameters,
        })
    }

    pub fn config(&self) -> &NavilaConfig {
        &self.config
    }

    pub fn num_layers(&self) -> usize {
        self.llm.dims().layers
    }

    pub fn num_heads(&self) -> usize {
        self.llm.dims().heads
    }

    pub fn device(&self) -> &Device {
        self.llm.device()
    }

    pub fn tokenizer(&self) -> &PromptTokenizer {
        &self.tokenizer
    }

    pub fn summary(&self) -> ModelSummary {
        ModelSummary {
            name: self.name.clone(),
            llm: *self.llm.dims(),
            vision_hidden: self.config.vision.hidden_size,
            vision_layers_used: self.config.vision_layers_used,
            image_size: self.config.vision.image_size,
            frames_per_step: self.config.top.num_video_frames,
            tokens_per_frame: self.config.tokens_per_frame(),
            dtype: if self.q8_0 {
                "q8_0".into()
            } else {
                format!("{:?}", self.dtype).to_lowercase()
            },
            device: if self.device().is_cpu() {
                "cpu".into()
            } else {
                "cuda".into()
            },
            parameters: self.parameters,
        }
    }

    /// `[1, 3, S, S]` normalised pixels of one frame.
    pub(crate) fn pixels(&self, image: &RgbImage) -> Result<Tensor> {
        let size = self.config.vision.image_size as u32;
        Ok(crate::image::preprocess(image, size, self.device())?
            .unsqueeze(0)?
            .to_dtype(self.compute)?)
    }

    /// The selected vision layer's hidden state `[1, patches, vision_hidden]` for given pixels.
    pub(crate) fn vision_hidden(&self, pixels: &Tensor) -> Result<Tensor> {
        self.vision.forward(pixels)
    }

    /// Encodes one frame (decode → resize → SigLIP → projector); cache the result per episode.
    pub fn encode_frame(&self, image: &RgbImage) -> Result<FrameFeatures> {
        let hidden = self.vision_hidden(&self.pixels(image)?)?;
        self.features(self.projector.forward(&hidden)?.squeeze(0)?)
    }

    /// Encodes several frames in one batch through SigLIP and the projector (larger products than
    /// one frame at a time); the same features as [`Navila::encode_frame`] on each.
    pub fn encode_frames(&self, images: &[RgbImage]) -> Result<Vec<FrameFeatures>> {
        if images.is_empty() {
            return Ok(Vec::new());
        }
        // Frames are resized side by side: the resize itself runs on one thread.
        let pixels = images
            .par_iter()
            .map(|image| self.pixels(image))
            .collect::<Result<Vec<_>>>()?;
        let hidden = self.vision_hidden(&Tensor::cat(&pixels, 0)?)?;
        let projected = self.projector.forward(&hidden)?;
        (0..images.len())
            .map(|i| self.features(projected.get(i)?))
            .collect()
    }

    /// A frame's projector output as cached: in the weights' precision, so a half-precision model
    /// holds half the bytes per frame even where it computes in f32 (the CPU).
    fn features(&self, projected: Tensor) -> Result<FrameFeatures> {
        Ok(FrameFeatures(projected.to_dtype(self.dtype)?))
    }

    /// The features of NaVILA's black pad frame (computed once).
    pub fn black_frame(&self) -> Result<FrameFeatures> {
        if let Some(f) = self.black.get() {
            return Ok(f.clone());
        }
        let size = self.config.vision.image_size as u32;
        let f = self.encode_frame(&RgbImage::new(size, size))?;
        Ok(self.black.get_or_init(|| f).clone())
    }

    /// The prompt layout of a step with this instruction.
    pub fn layout(&self, instruction: &str) -> Result<PromptLayout> {
        self.tokenizer.layout(
            instruction,
            self.config.top.num_video_frames,
            self.config.tokens_per_frame(),
        )
    }

    /// Input embeddings `[1, L, hidden]` with each placeholder replaced by its frame's tokens.
    fn splice(&self, layout: &PromptLayout, frames: &[FrameFeatures]) -> Result<Tensor> {
        let tpf = self.config.tokens_per_frame();
        let hidden = self.llm.dims().hidden;
        let mut pieces: Vec<Tensor> = Vec::new();
        let mut run: Vec<u32> = Vec::new();
        let mut next_frame = frames.iter();
        for &id in &layout.token_ids {
            if id == IMAGE_TOKEN_INDEX {
                if !run.is_empty() {
                    pieces.push(self.llm.embed(&run)?);
                    run.clear();
                }
                let frame = next_frame.next().ok_or_else(|| {
                    ModelError::InvalidRequest("more image placeholders than frames".into())
                })?;
                if frame.0.dims() != [tpf, hidden] {
                    return Err(ModelError::InvalidRequest(format!(
                        "frame features have shape {:?}, this model expects [{tpf}, {hidden}]",
                        frame.0.dims()
                    )));
                }
                pieces.push(frame.0.to_dtype(self.compute)?);
            } else {
                run.push(u32::try_from(id).map_err(|_| {
                    ModelError::InvalidRequest(format!("negative token id {id} in prompt"))
                })?);
            }
        }
        if !run.is_empty() {
            pieces.push(self.llm.embed(&run)?);
        }
        Ok(Tensor::cat(&pieces, 0)?.unsqueeze(0)?)
    }

    /// One VLA step over the frame history (oldest first, the current frame last).
    pub fn step(
        &self,
        instruction: &str,
        history: &[FrameFeatures],
        opts: &StepOptions,
    ) -> Result<StepOutput> {
        let request = StepRequest {
            instruction,
            history,
            options: opts,
        };
        let mut out = self.step_batch(&[request]);
        out.pop().expect("one output per request")
    }

    /// Several VLA steps, of different episodes, as one computation: their prefills go through
    /// the LLM packed into one pass (projections and MLPs over all rows, attention within each
    /// episode), then their decoding walks advance side by side, each pass carrying every walk that
    /// still needs logits, each with its own answer trie, bans and jump-forward. Each step's output
    /// is what [`Navila::step`] gives it alone (to the rounding of larger products), and a request
    /// that fails (bad options, an instruction too long) fails alone, in its own slot.
    pub fn step_batch(&self, requests: &[StepRequest<'_>]) -> Vec<Result<StepOutput>> {
        let runs = requests
            .iter()
            .map(|r| {
                let (layout, frame_indices, frames) = self.prepare(r.instruction, r.history)?;
                StepRun::new(self, layout, frame_indices, frames, r.options)
            })
            .collect();
        self.drive(runs)
    }

    /// The layout, the selected frame slots and their features (NaVILA's black frame where the
    /// history is short) of a step.
    fn prepare(
        &self,
        instruction: &str,
        history: &[FrameFeatures],
    ) -> Result<(PromptLayout, Vec<Option<usize>>, Vec<FrameFeatures>)> {
        if history.is_empty() {
            return Err(ModelError::InvalidRequest(
                "a step needs at least the current frame".into(),
            ));
        }
        let layout = self.layout(instruction)?;
        let frame_indices = select_frames(history.len(), self.config.top.num_video_frames);
        let frames = frame_indices
            .iter()
            .map(|slot| match slot {
                Some(i) => Ok(history[*i].clone()),
                None => self.black_frame(),
            })
            .collect::<Result<Vec<_>>>()?;
        Ok((layout, frame_indices, frames))
    }

    /// The step on exactly the frames given (one per placeholder), already selected.
    #[cfg(test)]
    pub(crate) fn run(
        &self,
        layout: &PromptLayout,
        frame_indices: Vec<Option<usize>>,
        frames: &[FrameFeatures],
        opts: &StepOptions,
    ) -> Result<StepOutput> {
        let run = StepRun::new(self, layout.clone(), frame_indices, frames.to_vec(), opts);
        self.drive(vec![run]).pop().expect("one output per run")
    }

    /// Advances every run until its walk is done, one packed forward pass per round over the runs
    /// that need logits. A round that fails as a whole (a device error) is retried one run at a
    /// time from the start, so only a run that fails alone ends in an error.
    fn drive(&self, runs: Vec<Result<StepRun>>) -> Vec<Result<StepOutput>> {
        let wanted = |id: u32| self.action_word_ids.contains(&id);
        let mut done: Vec<Option<Result<StepOutput>>> = Vec::with_capacity(runs.len());
        let mut live: Vec<Option<StepRun>> = Vec::with_capacity(runs.len());
        for run in runs {
            match run {
                Ok(run) => {
                    live.push(Some(run));
                    done.push(None);
                }
                Err(e) => {
                    live.push(None);
                    done.push(Some(Err(e)));
                }
            }
        }
        loop {
            let mut inputs = Vec::new();
            for (i, slot) in live.iter_mut().enumerate() {
                let Some(run) = slot else { continue };
                match run.next_pass(self, &wanted) {
                    Ok(Some(input)) => inputs.push((i, input)),
                    Ok(None) => done[i] = slot.take().map(|run| run.finish(self)),
                    Err(e) => {
                        *slot = None;
                        done[i] = Some(Err(e));
                    }
                }
            }
            if inputs.is_empty() {
                break;
            }
            match self.forward_round(&mut live, &inputs) {
                Ok(outputs) => {
                    for ((i, _), (rows, tapped)) in inputs.iter().zip(outputs) {
                        if let Some(run) = &mut live[*i]
                            && let Err(e) = run.give(rows, tapped)
                        {
                            live[*i] = None;
                            done[*i] = Some(Err(e));
                        }
                    }
                }
                Err(e) if inputs.len() == 1 => {
                    live[inputs[0].0] = None;
                    done[inputs[0].0] = Some(Err(e));
                }
                Err(_) => {
                    for (i, _) in &inputs {
                        if let Some(run) = live[*i].take() {
                            done[*i] = self.drive(vec![run.restart(self)]).pop();
                        }
                    }
                }
            }
        }
        done.into_iter()
            .map(|out| {
                out.unwrap_or_else(|| {
                    Err(ModelError::InvalidRequest(
                        "a batched step ended without an output".into(),
                    ))
                })
            })
            .collect()
    }

    /// One packed pass over the runs named in `inputs` (in ascending order); per run, its new
    /// logit rows and its taps.
    fn forward_round(
        &self,
        live: &mut [Option<StepRun>],
        inputs: &[(usize, PassInput)],
    ) -> Result<Vec<PassOutput>> {
        let mut wanted = inputs.iter().map(|(i, _)| *i).peekable();
        let mut chosen: Vec<&mut StepRun> = Vec::with_capacity(inputs.len());
        for (i, slot) in live.iter_mut().enumerate() {
            if wanted.peek() == Some(&i) {
                wanted.next();
                chosen.extend(slot.as_mut());
            }
        }
        let mut passes: Vec<Pass<'_>> = chosen
            .into_iter()
            .zip(inputs)
            .map(|(run, (_, input))| Pass {
                x: input.x.clone(),
                state: &mut run.state,
                taps: run.plan.as_ref(),
                keep: input.keep,
            })
            .collect();
        let outputs = self.llm.forward_batch(&mut passes)?;
        // One lm_head product over every run's kept rows.
        let (hidden, tapped): (Vec<Tensor>, Vec<Vec<Tensor>>) = outputs.into_iter().unzip();
        let all = Tensor::cat(&hidden, 1)?.squeeze(0)?;
        let mut rows = self.llm.logits(&all)?.to_vec2::<f32>()?.into_iter();
        Ok(inputs
            .iter()
            .zip(tapped)
            .map(|((_, input), t)| (rows.by_ref().take(input.keep).collect(), t))
            .collect())
    }

    fn action_prob(&self, ids: &[u32], probs: &[Option<f32>]) -> Result<f32> {
        let missing =
            || ModelError::InvalidRequest("the action token's probability was not computed".into());
        for (id, p) in ids.iter().zip(probs) {
            if carries_action_word(&self.tokenizer.decode(&[*id])?) {
                return p.ok_or_else(missing);
            }
        }
        match probs.first() {
            Some(p) => p.ok_or_else(missing),
            None => Ok(0.0),
        }
    }

    /// The LLM, for tests that check it against the reference.
    #[cfg(test)]
    pub(crate) fn llm(&self) -> &Llama {
        &self.llm
    }

    #[cfg(test)]
    pub(crate) fn splice_for_test(
        &self,
        layout: &PromptLayout,
        frames: &[FrameFeatures],
    ) -> Result<Tensor> {
        self.splice(layout, frames)
    }
}

/// One step of a batch: the instruction, the frame history (oldest first, the current frame
/// last) and the step's options.
#[derive(Debug, Clone, Copy)]
pub struct StepRequest<'a> {
    pub instruction: &'a str,
    pub history: &'a [FrameFeatures],
    pub options: &'a StepOptions,
}

/// The input of one run's next forward pass.
struct PassInput {
    /// `[1, n, hidden]` embeddings.
    x: Tensor,
    /// Final positions whose logits the walk needs.
    keep: usize,
}

/// What one run's pass produced: its new logit rows and its tapped matrices.
type PassOutput = (Vec<Vec<f32>>, Vec<Tensor>);

/// One step in progress: its prompt, its KV cache, its taps and its decoding walk.
struct StepRun {
    layout: PromptLayout,
    frame_indices: Vec<Option<usize>>,
    frames: Vec<FrameFeatures>,
    options: StepOptions,
    embeddings: Tensor,
    state: DecodeState,
    /// The taps of the prefill, built with it.
    plan: Option<TapPlan>,
    /// Set by the prefill.
    attention: Option<TappedAttention>,
    walker: Walker,
    generated: Option<Generated>,
    started: Instant,
    prefill_ms: f64,
    taps_ms: f64,
}

impl StepRun {
    fn new(
        model: &Navila,
        layout: PromptLayout,
        frame_indices: Vec<Option<usize>>,
        frames: Vec<FrameFeatures>,
        options: &StepOptions,
    ) -> Result<Self> {
        if let Some(unknown) = options
            .banned_answers
            .iter()
            .find(|b| !ANSWERS.contains(&b.as_str()))
        {
            return Err(ModelError::InvalidRequest(format!(
                "banned answer {unknown:?} is not one of NaVILA's answers"
            )));
        }
        let banned: Vec<bool> = ANSWERS
            .iter()
            .map(|a| options.banned_answers.iter().any(|b| b == a))
            .collect();
        let started = Instant::now();
        let embeddings = model.splice(&layout, &frames)?;
        let budget = match options.decoding {
            Decoding::Free => options.max_new_tokens,
            Decoding::Constrained => 64,
        };
        let state = model.llm.new_state(layout.expanded_len + budget + 1)?;
        let walk = Walk {
            decoding: options.decoding,
            jump_forward: options.jump_forward,
            max_new_tokens: options.max_new_tokens,
        };
        Ok(Self {
            walker: Walker::new(walk, banned, model.tokenizer.stop_ids().to_vec()),
            layout,
            frame_indices,
            frames,
            options: options.clone(),
            embeddings,
            state,
            plan: None,
            attention: None,
            generated: None,
            started,
            prefill_ms: 0.0,
            taps_ms: 0.0,
        })
    }

    /// The same step from its beginning (a fresh cache and walk).
    fn restart(&self, model: &Navila) -> Result<Self> {
        Self::new(
            model,
            self.layout.clone(),
            self.frame_indices.clone(),
            self.frames.clone(),
            &self.options,
        )
    }

    /// The next pass the walk needs, or `None` once the answer is complete.
    fn next_pass(
        &mut self,
        model: &Navila,
        wanted: &dyn Fn(u32) -> bool,
    ) -> Result<Option<PassInput>> {
        let tokens = match self.walker.next(&model.answers, wanted)? {
            Next::Done(generated) => {
                self.generated = Some(generated);
                return Ok(None);
            }
            Next::Pass(tokens) => tokens,
        };
        if self.attention.is_some() {
            let x = model.llm.embed(&tokens)?.unsqueeze(0)?;
            return Ok(Some(PassInput {
                x,
                keep: tokens.len(),
            }));
        }
        // The prefill: the prompt, then whatever answer tokens the walk already knows.
        let x = if tokens.is_empty() {
            self.embeddings.clone()
        } else {
            Tensor::cat(
                &[&self.embeddings, &model.llm.embed(&tokens)?.unsqueeze(0)?],
                1,
            )?
        };
        if !self.options.taps.is_empty() {
            let dims = model.llm.dims();
            self.plan = Some(TapPlan::new(
                &self.options.taps,
                (dims.layers, dims.heads),
                self.layout.instruction_span.clone(),
                &self.layout.frame_spans,
                self.layout.expanded_len + tokens.len(),
                model.device(),
            )?);
        }
        Ok(Some(PassInput {
            x,
            keep: tokens.len() + 1,
        }))
    }

    /// The logit rows and taps of the pass [`StepRun::next_pass`] asked for.
    fn give(&mut self, rows: Vec<Vec<f32>>, tapped: Vec<Tensor>) -> Result<()> {
        if self.attention.is_none() {
            self.attention = Some(match &self.plan {
                Some(plan) => {
                    let tapped = plan.collect(tapped)?;
                    self.taps_ms = plan.time_spent().as_secs_f64() * 1e3;
                    tapped
                }
                None => TappedAttention::empty(
                    self.layout.frame_spans.len(),
                    self.layout.instruction_span.len(),
                ),
            });
            self.prefill_ms = self.started.elapsed().as_secs_f64() * 1e3;
        }
        self.walker.give(rows)
    }

    fn finish(self, model: &Navila) -> Result<StepOutput> {
        let (Some(generated), Some(attention)) = (self.generated, self.attention) else {
            return Err(ModelError::InvalidRequest(
                "a step finished before its prefill and walk completed".into(),
            ));
        };
        let decode_ms = self.started.elapsed().as_secs_f64() * 1e3 - self.prefill_ms;
        let text = model.tokenizer.decode(&generated.ids)?.trim().to_string();
        let action_prob = model.action_prob(&generated.ids, &generated.probs)?;
        let layout = self.layout;
        Ok(StepOutput {
            frame_indices: self.frame_indices,
            frame_spans: layout
                .frame_spans
                .iter()
                .map(|s| (s.start, s.end))
                .collect(),
            instruction_span: (layout.instruction_span.start, layout.instruction_span.end),
            sequence_len: layout.expanded_len,
            prompt_token_ids: layout.token_ids,
            generated_token_ids: generated.ids,
            action: parse_action(&text),
            text,
            action_prob,
            attention,
            timing: StepTiming {
                prefill_ms: self.prefill_ms,
                decode_ms,
                taps_ms: self.taps_ms,
            },
        })
    }
}

/// HiVLA's `action_prob` reads the first token whose text holds one of these words.
fn carries_action_word(piece: &str) -> bool {
    let piece = piece.to_lowercase();
    ["forward", "left", "right", "stop"]
        .iter()
        .any(|w| piece.contains(w))
}

/// `eos_token_id` of `generation_config.json`, which HF's `generate` stops on besides the keyword.
fn generation_stops(llm_dir: &Path) -> Vec<u32> {
    #[derive(serde::Deserialize)]
    struct GenerationConfig {
        eos_token_id: Option<crate::config::TokenIds>,
    }
    crate::config::read_json::<GenerationConfig>(&llm_dir.join("generation_config.json"))
        .ok()
        .and_then(|g| g.eos_token_id)
        .map(|ids| ids.to_vec())
        .unwrap_or_default()
}

fn parameter_count(config: &NavilaConfig, d: &LlamaDims) -> usize {
    let v = &config.vision;
    let (vh, vi) = (v.hidden_size, v.intermediate_size);
    let patches = v.grid() * v.grid();
    let vision = vh * 3 * v.patch_size * v.patch_size
        + vh
        + patches * vh
        + config.vision_layers_used * (4 * (vh * vh + vh) + 2 * vh * vi + vi + vh + 4 * vh);
    let merged = 4 * vh;
    let projector = 2 * merged + merged * d.hidden + d.hidden + d.hidden * d.hidden + d.hidden;
    let q = d.heads * d.head_dim;
    let kv = d.kv_heads * d.head_dim;
    let layer =
        d.hidden * (q + 2 * kv) + q * d.hidden + 3 * d.hidden * d.intermediate + 2 * d.hidden;
    let heads = if config.llm.tie_word_embeddings { 1 } else { 2 };
    let llm = d.vocab * d.hidden * heads + d.layers * layer + d.hidden;
    vision + projector + llm
}

/// Tensors by name for a component built in memory.
pub(crate) type TensorMap = HashMap<String, Tensor>;

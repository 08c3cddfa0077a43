//! Training the VLA: AdamW with linear warmup and cosine decay, a fixed seed, periodic validation,
//! checkpoints that resume bit for bit, a CSV log, and the final model in VILA's layout.
//!
//! The sample order is a function of the seed and the step (epoch e is a ChaCha shuffle seeded by
//! the seed and e), so a resumed run needs no saved RNG stream: the step is its position. The
//! parameters and both AdamW moments are saved in f32; candle's CPU products give the same bits
//! for the same inputs and thread count, so resuming gives the run that never stopped
//! (`tests/vla_net.rs` checks it).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::data::SampleSource;
use super::dataset::VlaSample;
use super::net::{NetInit, PositionInit, VlaNet, VlaSize, VlaTokenizer};

/// Everything that decides a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VlaTrainConfig {
    pub size: VlaSize,
    /// Optimiser steps in total.
    pub steps: usize,
    /// Samples per step.
    pub batch: usize,
    /// Peak learning rate (after warmup).
    pub lr: f64,
    /// Linear warmup, in steps.
    pub warmup: usize,
    /// The cosine decays to `lr · min_lr_ratio`.
    pub min_lr_ratio: f64,
    /// Decoupled weight decay on matrices (not on norms, biases or position embeddings).
    pub weight_decay: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Gradients are scaled down to this global L2 norm when above it.
    pub grad_clip: f64,
    pub seed: u64,
    /// Validation every this many steps (and at the end).
    pub val_every: usize,
    /// Validation samples (the first ones of the validation source).
    pub val_samples: usize,
    /// Training checkpoint every this many steps (and at the end).
    pub checkpoint_every: usize,
    /// The tokenizer the net is built with (runs saved before this field: bytes).
    #[serde(default = "bytes_tokenizer")]
    pub tokenizer: VlaTokenizer,
    /// How the vision position embeddings start (runs saved before this field: normal).
    #[serde(default = "normal_positions")]
    pub position_init: PositionInit,
}

fn bytes_tokenizer() -> VlaTokenizer {
    VlaTokenizer::Bytes
}

fn normal_positions() -> PositionInit {
    PositionInit::Normal
}

impl Default for VlaTrainConfig {
    fn default() -> Self {
        Self {
            size: VlaSize::TINY,
            steps: 1000,
            batch: 8,
            lr: 1e-3,
            warmup: 100,
            min_lr_ratio: 0.1,
            weight_decay: 0.01,
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            grad_clip: 1.0,
            seed: 0,
            val_every: 200,
            val_samples: 64,
            checkpoint_every: 200,
            tokenizer: VlaTokenizer::Prompt,
            position_init: PositionInit::Normal,
        }
    }
}

impl VlaTrainConfig {
    /// The learning rate of step `t` (0-based).
    pub fn lr_at(&self, t: usize) -> f64 {
        if t < self.warmup {
            return self.lr * (t + 1) as f64 / self.warmup as f64;
        }
        let span = self.steps.saturating_sub(self.warmup).max(1) as f64;
        let progress = ((t - self.warmup) as f64 / span).min(1.0);
        let min = self.lr * self.min_lr_ratio;
        min + 0.5 * (self.lr - min) * (1.0 + (std::f64::consts::PI * progress).cos())
    }

    fn check(&self) -> Result<()> {
        if self.batch == 0 || self.steps == 0 {
            bail!("--batch and --steps must be at least 1");
        }
        if self.lr.is_nan() || self.lr <= 0.0 {
            bail!("--lr must be > 0");
        }
        Ok(())
    }
}

/// AdamW's state of one parameter.
struct Moments {
    m: Tensor,
    v: Tensor,
}

/// The net, its optimiser state and the step.
pub struct VlaTrainer {
    pub net: VlaNet,
    pub cfg: VlaTrainConfig,
    moments: HashMap<String, Moments>,
    step: usize,
}

/// One step's numbers.
#[derive(Debug, Clone, Copy)]
pub struct StepReport {
    pub loss: f32,
    pub lr: f64,
    pub grad_norm: f32,
    pub seconds: f64,
}

/// Validation numbers.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Validation {
    pub loss: f32,
    /// Samples whose whole answer (and stop token) the greedy walk reproduces.
    pub answer_accuracy: f32,
}

/// Parameters that take weight decay: matrices other than the position embedding.
fn decays(name: &str, t: &Tensor) -> bool {
    t.rank() >= 2 && !name.contains("position_embedding")
}

impl VlaTrainer {
    pub fn new(cfg: VlaTrainConfig) -> Result<Self> {
        cfg.check()?;
        let net = VlaNet::new(
            cfg.size,
            cfg.seed,
            NetInit {
                tokenizer: cfg.tokenizer,
                position: cfg.position_init,
                jitter: false,
            },
        )?;
        let moments = net
            .vars()
            .iter()
            .map(|(k, v)| {
                let z = v.as_tensor().zeros_like()?;
                Ok((k.clone(), Moments { m: z.clone(), v: z }))
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            net,
            cfg,
            moments,
            step: 0,
        })
    }

    pub fn step(&self) -> usize {
        self.step
    }

    /// The sample indices of step `t`.
    pub fn batch_indices(&self, t: usize, len: usize) -> Vec<usize> {
        let b = self.cfg.batch;
        let mut cached: Option<(usize, Vec<usize>)> = None;
        (t * b..(t + 1) * b)
            .map(|g| {
                let epoch = g / len;
                if cached.as_ref().is_none_or(|(e, _)| *e != epoch) {
                    let mut perm: Vec<usize> = (0..len).collect();
                    let mut rng = ChaCha8Rng::seed_from_u64(
                        self.cfg.seed ^ (epoch as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15),
                    );
                    perm.shuffle(&mut rng);
                    cached = Some((epoch, perm));
                }
                cached.as_ref().expect("set above").1[g % len]
            })
            .collect()
    }

    /// One optimiser step on the next batch of `source`.
    pub fn train_step(&mut self, source: &dyn SampleSource) -> Result<StepReport> {
        if source.is_empty() {
            bail!("the training source has no samples");
        }
        let start = Instant::now();
        let idx = self.batch_indices(self.step, source.len());
        let samples = fetch(source, &idx)?;
        let refs: Vec<&VlaSample> = samples.iter().collect();
        let (loss, _) = self.net.loss(&refs)?;
        let grads = loss.backward()?;
        let lr = self.cfg.lr_at(self.step);
        // The global gradient norm, for clipping.
        let mut sq = 0f64;
        for var in self.net.vars().values() {
            if let Some(g) = grads.get(var.as_tensor()) {
                sq += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
            }
        }
        let norm = sq.sqrt();
        let scale = if norm > self.cfg.grad_clip {
            self.cfg.grad_clip / norm
        } else {
            1.0
        };
        let t = (self.step + 1) as i32;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let (c1, c2) = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
        for (name, var) in self.net.vars() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let g = (g * scale)?;
            let mo = self
                .moments
                .get_mut(name)
                .context("moments of a parameter")?;
            mo.m = ((&mo.m * b1)? + (&g * (1.0 - b1))?)?;
            mo.v = ((&mo.v * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let update = ((&mo.m / c1)? / ((&mo.v / c2)?.sqrt()? + self.cfg.eps)?)?;
            let theta = var.as_tensor();
            let mut next = (theta - (update * lr)?)?;
            if decays(name, theta) {
                next = (next - (theta * (lr * self.cfg.weight_decay))?)?;
            }
            var.set(&next)?;
        }
        self.step += 1;
        Ok(StepReport {
            loss: loss.to_scalar::<f32>()?,
            lr,
            grad_norm: norm as f32,
            seconds: start.elapsed().as_secs_f64(),
        })
    }

    /// Loss and answer accuracy on the first `cfg.val_samples` samples of `source`.
    pub fn validate(&self, source: &dyn SampleSource) -> Result<Validation> {
        let n = self.cfg.val_samples.min(source.len());
        if n == 0 {
            bail!("the validation source has no samples");
        }
        let (mut loss, mut exact) = (0f64, 0usize);
        for chunk in (0..n).collect::<Vec<_>>().chunks(self.cfg.batch) {
            let samples = fetch(source, chunk)?;
            let refs: Vec<&VlaSample> = samples.iter().collect();
            let (l, e) = self.net.loss(&refs)?;
            loss += f64::from(l.to_scalar::<f32>()?) * chunk.len() as f64;
            exact += e;
        }
        Ok(Validation {
            loss: (loss / n as f64) as f32,
            answer_accuracy: exact as f32 / n as f32,
        })
    }

    /// Parameters, moments and step into `dir/state.safetensors` and `dir/state.json`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let mut all: HashMap<String, Tensor> = HashMap::new();
        for (name, t) in self.net.tensors() {
            all.insert(format!("param/{name}"), t);
        }
        for (name, mo) in &self.moments {
            all.insert(format!("m/{name}"), mo.m.clone());
            all.insert(format!("v/{name}"), mo.v.clone());
        }
        let tmp = dir.join("state.safetensors.tmp");
        candle_core::safetensors::save(&all, &tmp)?;
        std::fs::rename(&tmp, dir.join("state.safetensors"))?;
        let state = SavedState {
            step: self.step,
            config: self.cfg.clone(),
        };
        std::fs::write(
            dir.join("state.json"),
            serde_json::to_string_pretty(&state)?,
        )?;
        Ok(())
    }

    /// The run saved in `dir`.
    pub fn resume(dir: &Path) -> Result<Self> {
        let path = dir.join("state.json");
        let state: SavedState = serde_json::from_str(
            &std::fs::read_to_string(&path)
                .with_context(|| format!("reading {}", path.display()))?,
        )
        .with_context(|| format!("parsing {}", path.display()))?;
        let mut trainer = Self::new(state.config)?;
        let saved = candle_core::safetensors::load(dir.join("state.safetensors"), &Device::Cpu)?;
        let part = |prefix: &str| -> HashMap<String, Tensor> {
            saved
                .iter()
                .filter_map(|(k, t)| k.strip_prefix(prefix).map(|n| (n.to_string(), t.clone())))
                .collect()
        };
        trainer.net.load_tensors(&part("param/"))?;
        let (m, v) = (part("m/"), part("v/"));
        for (name, mo) in trainer.moments.iter_mut() {
            mo.m = m.get(name).context("saved first moment")?.clone();
            mo.v = v.get(name).context("saved second moment")?.clone();
        }
        trainer.step = state.step;
        Ok(trainer)
    }
}

#[derive(Serialize, Deserialize)]
struct SavedState {
    step: usize,
    config: VlaTrainConfig,
}

/// Samples by index, fetched side by side (a source may render or decode them).
fn fetch(source: &dyn SampleSource, idx: &[usize]) -> Result<Vec<VlaSample>> {
    idx.par_iter().map(|&i| source.sample(i)).collect()
}

/// What a run writes and reads, in `out`: `state.*` (the training checkpoint), `log.csv`,
/// `curve.png`, `model/` (VILA layout, f16) and `train.json`.
pub struct RunFiles {
    pub out: PathBuf,
}

impl RunFiles {
    pub fn log(&self) -> PathBuf {
        self.out.join("log.csv")
    }
    pub fn model(&self) -> PathBuf {
        self.out.join("model")
    }
    pub fn summary(&self) -> PathBuf {
        self.out.join("train.json")
    }
    pub fn curve(&self) -> PathBuf {
        self.out.join("curve.png")
    }
}

/// The log's columns.
pub const LOG_HEADER: &str = "step,lr,loss,grad_norm,samples_per_s,val_loss,val_answer_accuracy";

/// Keeps the log's rows up to `step` (a resumed run rewrites what came after its checkpoint).
pub fn truncate_log(path: &Path, step: usize) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: Vec<&str> = text
        .lines()
        .enumerate()
        .filter(|(i, l)| {
            *i == 0
                || l.split(',')
                    .next()
                    .and_then(|s| s.parse::<usize>().ok())
                    .is_some_and(|s| s <= step)
        })
        .map(|(_, l)| l)
        .collect();
    std::fs::write(path, kept.join("\n") + "\n")?;
    Ok(())
}

pub fn append_log(path: &Path, row: &str) -> Result<()> {
    crate::train::log::append_line(path, LOG_HEADER, row)?;
    Ok(())
}

/// Writes the trained model in VILA's layout, in f16 (what `navheads serve --model` loads).
pub fn write_model(trainer: &VlaTrainer, dir: &Path) -> Result<()> {
    trainer.net.write_vila(dir, DType::F16)
}

/// Draws `log.csv`'s training loss (every step, light), its validation loss (points) and the
/// validation answer accuracy (right-hand scale, ×100 on the same axis) against the step.
pub fn plot_curve(log: &Path, png: &Path) -> Result<()> {
    use plotters::prelude::*;
    let text =
        std::fs::read_to_string(log).with_context(|| format!("reading {}", log.display()))?;
    let (mut train, mut val, mut acc) = (Vec::new(), Vec::new(), Vec::new());
    for line in text.lines().skip(1) {
        let cols: Vec<&str> = line.split(',').collect();
        let num = |i: usize| cols.get(i).and_then(|c| c.parse::<f64>().ok());
        let Some(step) = num(0) else { continue };
        if let Some(l) = num(2) {
            train.push((step, l));
        }
        if let (Some(l), Some(a)) = (num(5), num(6)) {
            val.push((step, l));
            acc.push((step, a));
        }
    }
    navheads_study::font::register_font().map_err(|e| anyhow::anyhow!("{e}"))?;
    let x_max = train.last().map_or(1.0, |p| p.0).max(1.0);
    let y_max = train.iter().chain(&val).map(|p| p.1).fold(1.0f64, f64::max);
    let (w, h) = (900u32, 520u32);
    let mut buf = vec![0u8; (w * h * 3) as usize];
    let err = |e: &dyn std::fmt::Display| anyhow::anyhow!("curve {}: {e}", png.display());
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let font = navheads_study::font::FONT_FAMILY;
        let mut chart = ChartBuilder::on(&root)
            .caption("navheads VLA: answer-token loss", (font, 22))
            .margin(12)
            .x_label_area_size(45)
            .y_label_area_size(60)
            .right_y_label_area_size(60)
            .build_cartesian_2d(0.0..x_max, (1e-3f64..y_max).log_scale())
            .map_err(|e| err(&e))?
            .set_secondary_coord(0.0..x_max, 0.0..100.0f64);
        chart
            .configure_mesh()
            .x_desc("step")
            .y_desc("cross-entropy (nats per answer token)")
            .label_style((font, 13))
            .draw()
            .map_err(|e| err(&e))?;
        chart
            .configure_secondary_axes()
            .y_desc("validation answers right (%)")
            .label_style((font, 13))
            .draw()
            .map_err(|e| err(&e))?;
        chart
            .draw_series(LineSeries::new(
                train.iter().map(|&(x, y)| (x, y.max(1e-3))),
                BLUE.mix(0.5),
            ))
            .map_err(|e| err(&e))?
            .label("training loss")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 18, y)], BLUE));
        chart
            .draw_series(
                val.iter()
                    .map(|&(x, y)| Circle::new((x, y.max(1e-3)), 4, RED.filled())),
            )
            .map_err(|e| err(&e))?
            .label("validation loss")
            .legend(|(x, y)| Circle::new((x + 9, y), 4, RED.filled()));
        chart
            .draw_secondary_series(LineSeries::new(
                acc.iter().map(|&(x, a)| (x, 100.0 * a)),
                GREEN.stroke_width(2),
            ))
            .map_err(|e| err(&e))?
            .label("validation answers right (%)")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 18, y)], GREEN));
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font((font, 14))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| err(&e))?;
        root.present().map_err(|e| err(&e))?;
    }
    image::save_buffer(png, &buf, w, h, image::ExtendedColorType::Rgb8).map_err(|e| err(&e))
}

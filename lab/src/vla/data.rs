//! Training samples: NaVILA's 8 frame slots, the instruction and the answer the model must give.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use image::{Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;

use super::dataset::{VlaDataset, VlaSample};

/// Where samples come from: a dataset on disk, a simulator, a synthetic task.
pub trait SampleSource: Send + Sync {
    fn len(&self) -> usize;
    fn sample(&self, i: usize) -> Result<VlaSample>;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The simulator's episodes (`navheads-lab vla-data`'s manifest) as samples: every step of every
/// episode, in order, its frames rendered on demand.
pub struct EpisodeSource {
    dataset: VlaDataset,
    index: Vec<(usize, usize)>,
}

impl EpisodeSource {
    pub fn open(path: &Path) -> Result<Self> {
        let dataset = VlaDataset::open(path)?;
        let index = dataset.index();
        Ok(Self { dataset, index })
    }
}

impl SampleSource for EpisodeSource {
    fn len(&self) -> usize {
        self.index.len()
    }

    fn sample(&self, i: usize) -> Result<VlaSample> {
        let Some(&(episode, step)) = self.index.get(i) else {
            bail!("sample {i} of {}", self.index.len());
        };
        Ok(self.dataset.sample(episode, step)?)
    }
}

/// One line of a JSONL manifest: frame paths relative to the manifest (`null` = black pad).
#[derive(Deserialize)]
struct ManifestLine {
    frames: Vec<Option<PathBuf>>,
    instruction: String,
    answer: String,
}

/// A JSONL file of samples, one per line:
/// `{"frames": ["f0.png", null, …], "instruction": "…", "answer": "The next action is …"}`.
pub struct ManifestSource {
    root: PathBuf,
    lines: Vec<ManifestLine>,
}

impl ManifestSource {
    pub fn open(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let lines = text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
            .map(|(n, l)| {
                serde_json::from_str(l)
                    .with_context(|| format!("{} line {}: not a sample", path.display(), n + 1))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            root: path.parent().unwrap_or(Path::new(".")).to_path_buf(),
            lines,
        })
    }
}

impl SampleSource for ManifestSource {
    fn len(&self) -> usize {
        self.lines.len()
    }

    fn sample(&self, i: usize) -> Result<VlaSample> {
        let Some(line) = self.lines.get(i) else {
            bail!("sample {i} of {}", self.lines.len());
        };
        let frames = line
            .frames
            .iter()
            .map(|f| {
                f.as_ref()
                    .map(|p| {
                        let path = self.root.join(p);
                        image::open(&path)
                            .map(|img| img.to_rgb8())
                            .with_context(|| format!("reading frame {}", path.display()))
                    })
                    .transpose()
            })
            .collect::<Result<Vec<_>>>()?;
        // A black pad (`null`) takes the size of the sample's frames.
        let (w, h) = frames
            .iter()
            .flatten()
            .next()
            .map_or((1, 1), |f| f.dimensions());
        let frames = frames
            .into_iter()
            .map(|f| f.unwrap_or_else(|| RgbImage::new(w, h)))
            .collect();
        Ok(VlaSample {
            frames,
            instruction: line.instruction.clone(),
            answer: line.answer.clone(),
        })
    }
}

/// `N[:SEED]` of a synthetic source's spec (seed 0 by default); `None` when either is not a number
/// or more follows.
fn length_and_seed(rest: &str) -> Option<(usize, u64)> {
    let mut parts = rest.split(':');
    let len = parts.next()?.parse().ok()?;
    let seed = parts.next().map_or(Some(0), |s| s.parse().ok())?;
    parts.next().is_none().then_some((len, seed))
}

/// A task decided by the frames: the current frame (and most older ones) is red, blue or green,
/// and the answer follows the colour; the instruction varies the prompt. Used by the tests and
/// `train-vla --data synthetic:N[:SEED]`.
pub struct SyntheticSource {
    seed: u64,
    len: usize,
    size: u32,
}

/// The synthetic task's answers: red → left, blue → forward, green → stop.
pub const SYNTHETIC_ANSWERS: [&str; 3] = [
    "The next action is turn left 30 degree.",
    "The next action is move forward 75 cm.",
    "I think I should stop because I have finished the instruction.",
];

/// Instructions of the synthetic task (they vary the prompt's length, as real instructions do).
const SYNTHETIC_INSTRUCTIONS: [&str; 3] = [
    "Walk past the red pillar.",
    "Go forward to the blue wall, then turn left.",
    "Stop at the green box at the end of the hall.",
];

impl SyntheticSource {
    pub fn new(seed: u64, len: usize, size: u32) -> Self {
        Self { seed, len, size }
    }

    /// `synthetic:N[:SEED]`.
    pub fn parse(spec: &str, size: u32) -> Option<Self> {
        let (len, seed) = length_and_seed(spec.strip_prefix("synthetic:")?)?;
        Some(Self::new(seed, len, size))
    }

    /// The class (index into [`SYNTHETIC_ANSWERS`]) of sample `i`.
    pub fn class(&self, i: usize) -> usize {
        (self.rng(i).random::<u64>() % 3) as usize
    }

    fn rng(&self, i: usize) -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(self.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ i as u64)
    }

    fn frame(&self, rng: &mut ChaCha8Rng, class: usize) -> RgbImage {
        let base: [u8; 3] = match class {
            0 => [200, 40, 40],
            1 => [40, 40, 200],
            _ => [40, 190, 60],
        };
        RgbImage::from_fn(self.size, self.size, |_, _| {
            let mut n = |c: u8| c.saturating_add(rng.random_range(0..40));
            Rgb([n(base[0]), n(base[1]), n(base[2])])
        })
    }
}

impl SampleSource for SyntheticSource {
    fn len(&self) -> usize {
        self.len
    }

    fn sample(&self, i: usize) -> Result<VlaSample> {
        let class = self.class(i);
        let mut rng = self.rng(i);
        let _ = rng.random::<u64>();
        let history_len = rng.random_range(1..=12usize);
        // Older frames are mostly of the same colour, some of another; the current one decides.
        let mut history: Vec<RgbImage> = (1..history_len)
            .map(|_| {
                let c = if rng.random_range(0..4) == 0 {
                    rng.random_range(0..3usize)
                } else {
                    class
                };
                self.frame(&mut rng, c)
            })
            .collect();
        history.push(self.frame(&mut rng, class));
        let instruction = SYNTHETIC_INSTRUCTIONS[rng.random_range(0..SYNTHETIC_INSTRUCTIONS.len())];
        Ok(VlaSample::from_history(
            &history,
            8,
            instruction,
            SYNTHETIC_ANSWERS[class],
        ))
    }
}

/// A task decided by where the named colour is: each frame holds two blocks of different colours
/// (red, blue, green) on a sky-and-ground background, the instruction names one ("Go to the red
/// box."), and the answer turns toward it (left third: turn left 30, middle: forward 75 cm, right
/// third: turn right 30). Only the current frame counts; the older slots are black. This is the
/// perception a landmark episode needs, without the episode: `train-vla --data
/// synthetic-side:N[:SEED]`. The single-block form (`synthetic-side-single:N[:SEED]`) draws only
/// the named block and puts the frame in all 8 slots: where a block is, without telling it from
/// another, and eight times the signal.
pub struct SideSource {
    seed: u64,
    len: usize,
    size: u32,
    distractor: bool,
}

/// NaVILA's frame slots.
const NUM_SLOTS: usize = 8;

/// The side task's answers: left, middle, right.
pub const SIDE_ANSWERS: [&str; 3] = [
    "The next action is turn left 30 degree.",
    "The next action is move forward 75 cm.",
    "The next action is turn right 30 degree.",
];

const SIDE_COLOURS: [(&str, [u8; 3]); 3] = [
    ("red", [210, 40, 40]),
    ("blue", [40, 60, 220]),
    ("green", [40, 180, 60]),
];

impl SideSource {
    /// Two blocks, the current frame in the last slot.
    pub fn new(seed: u64, len: usize, size: u32) -> Self {
        Self {
            seed,
            len,
            size,
            distractor: true,
        }
    }

    /// The single-block form: the named block only, the frame in every slot.
    pub fn single(seed: u64, len: usize, size: u32) -> Self {
        Self {
            distractor: false,
            ..Self::new(seed, len, size)
        }
    }

    /// `synthetic-side:N[:SEED]` or `synthetic-side-single:N[:SEED]`.
    pub fn parse(spec: &str, size: u32) -> Option<Self> {
        if let Some(rest) = spec.strip_prefix("synthetic-side-single:") {
            let (len, seed) = length_and_seed(rest)?;
            return Some(Self::single(seed, len, size));
        }
        let (len, seed) = length_and_seed(spec.strip_prefix("synthetic-side:")?)?;
        Some(Self::new(seed, len, size))
    }
}

impl SampleSource for SideSource {
    fn len(&self) -> usize {
        self.len
    }

    fn sample(&self, i: usize) -> Result<VlaSample> {
        let mut rng =
            ChaCha8Rng::seed_from_u64(self.seed.wrapping_mul(0x2545_f491_4f6c_dd1d) ^ i as u64);
        let s = self.size;
        let w = (s / 6).max(1);
        let target = rng.random_range(0..3usize);
        let other = (target + rng.random_range(1..3usize)) % 3;
        // Two non-overlapping blocks; the target's third of the frame decides the answer.
        let (tx, ox) = loop {
            let (a, b) = (rng.random_range(0..=s - w), rng.random_range(0..=s - w));
            if a.abs_diff(b) >= w {
                break (a, b);
            }
        };
        let (top, bottom) = (s * 3 / 8, s * 5 / 8);
        let frame = RgbImage::from_fn(s, s, |x, y| {
            let block = |x0: u32| (x0..x0 + w).contains(&x) && (top..bottom).contains(&y);
            if block(tx) {
                Rgb(SIDE_COLOURS[target].1)
            } else if block(ox) && self.distractor {
                Rgb(SIDE_COLOURS[other].1)
            } else if y < s / 2 {
                Rgb([150, 190, 230])
            } else {
                Rgb([150, 140, 120])
            }
        });
        let centre = tx + w / 2;
        let side = ((centre * 3) / s).min(2) as usize;
        let instruction = format!("Go to the {} box.", SIDE_COLOURS[target].0);
        // Every slot the current frame in the single-block form (a stronger signal to start from).
        let history = vec![frame; if self.distractor { 1 } else { NUM_SLOTS }];
        Ok(VlaSample::from_history(
            &history,
            NUM_SLOTS,
            &instruction,
            SIDE_ANSWERS[side],
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pixels of each side colour in a frame, and the mean column of the named one.
    fn blocks(frame: &RgbImage, named: usize) -> ([usize; 3], f64) {
        let mut counts = [0; 3];
        let mut column_sum = 0.0;
        for (x, _, p) in frame.enumerate_pixels() {
            if let Some(c) = SIDE_COLOURS.iter().position(|(_, rgb)| *rgb == p.0) {
                counts[c] += 1;
                if c == named {
                    column_sum += f64::from(x);
                }
            }
        }
        (counts, column_sum / counts[named] as f64)
    }

    #[test]
    fn the_side_answer_is_where_the_named_block_is() {
        let size = 64;
        for (spec, distractor) in [
            ("synthetic-side:200:3", true),
            ("synthetic-side-single:200:3", false),
        ] {
            let source = SideSource::parse(spec, size).expect(spec);
            let mut seen = [0; 3];
            for i in 0..source.len() {
                let sample = source.sample(i).unwrap();
                let current = sample.frames.last().unwrap();
                let named = SIDE_COLOURS
                    .iter()
                    .position(|(name, _)| sample.instruction == format!("Go to the {name} box."))
                    .expect(&sample.instruction);
                let (counts, column) = blocks(current, named);
                let side = SIDE_ANSWERS
                    .iter()
                    .position(|a| *a == sample.answer)
                    .unwrap();
                seen[side] += 1;
                assert_eq!(
                    side,
                    ((column + 0.5) * 3.0 / f64::from(size)) as usize,
                    "{spec} {i}"
                );
                let others = counts.iter().filter(|&&n| n > 0).count() - 1;
                assert_eq!(others, usize::from(distractor), "{spec} {i}: {counts:?}");
                let filled = sample.frames.iter().filter(|f| *f == current).count();
                assert_eq!(filled, if distractor { 1 } else { NUM_SLOTS }, "{spec} {i}");
            }
            assert!(seen.iter().all(|&n| n > 40), "{spec}: answers {seen:?}");
        }
        assert!(SideSource::parse("synthetic-side-single:5:1:2", size).is_none());
    }
}

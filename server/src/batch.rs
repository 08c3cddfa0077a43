//! One batch of inference jobs, as the worker runs it: every new frame through SigLIP and the
//! projector in one `Navila::encode_frames`, every step in one `Navila::step_batch`
//! (`model/README.md#batched-steps`), and each job answered on its own.
//!
//! A job that fails in the model (bad options, an instruction too long for the model) fails in its
//! own slot; `step_batch` guarantees that. A batch that fails as a whole (the encode errs, or
//! anything panics) is run again one job at a time, each under its own `catch_unwind`, so only a
//! job that also fails alone ends in an error and the others of its batch are still answered.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::Arc;
use std::time::Instant;

use image::RgbImage;
use navheads_model::{FrameFeatures, ModelError, Navila, StepOptions, StepOutput, StepRequest};

use crate::report::{Panic, chain};
use crate::worker::{Job, JobOutput, WorkerError};

/// What a job asks of the model besides encoding its frame.
#[derive(Debug)]
enum Work {
    Encode,
    Step {
        instruction: Arc<str>,
        history: Vec<FrameFeatures>,
        options: StepOptions,
        label_tokens: bool,
    },
}

/// The jobs of one batch, their frames kept apart so `encode_frames` takes them as one slice and
/// a rerun one by one can take them again.
#[derive(Debug)]
pub(crate) struct Batch {
    images: Vec<RgbImage>,
    work: Vec<Work>,
}

/// Some consecutive jobs of a [`Batch`]: all of them, or one.
#[derive(Debug, Clone, Copy)]
struct Jobs<'a> {
    images: &'a [RgbImage],
    work: &'a [Work],
}

type Answers = Vec<Result<JobOutput, WorkerError>>;

impl Batch {
    pub(crate) fn new(jobs: Vec<Job>) -> Self {
        let (images, work) = jobs
            .into_iter()
            .map(|job| match job {
                Job::Encode { image } => (image, Work::Encode),
                Job::Step {
                    instruction,
                    history,
                    image,
                    options,
                    label_tokens,
                } => (
                    image,
                    Work::Step {
                        instruction,
                        history,
                        options,
                        label_tokens,
                    },
                ),
            })
            .unzip();
        Batch { images, work }
    }

    pub(crate) fn len(&self) -> usize {
        self.work.len()
    }

    fn all(&self) -> Jobs<'_> {
        Jobs {
            images: &self.images,
            work: &self.work,
        }
    }

    fn one(&self, i: usize) -> Jobs<'_> {
        Jobs {
            images: &self.images[i..=i],
            work: &self.work[i..=i],
        }
    }

    /// Runs the batch on `model`: one answer per job, in order.
    pub(crate) fn run(&self, model: &Navila) -> Answers {
        self.run_with(|jobs| together(model, jobs))
    }

    /// Runs every job through `run` at once; if that fails as a whole, each job alone.
    fn run_with<F>(&self, run: F) -> Answers
    where
        F: Fn(Jobs<'_>) -> Result<Answers, ModelError>,
    {
        let attempt = |jobs: Jobs<'_>| match catch_unwind(AssertUnwindSafe(|| run(jobs))) {
            Ok(Ok(answers)) if answers.len() == jobs.work.len() => Ok(answers),
            Ok(Ok(_)) => Err(WorkerError::NoAnswer),
            Ok(Err(e)) => Err(WorkerError::Model(e)),
            Err(payload) => Err(WorkerError::Panicked(Panic::from_payload(&*payload))),
        };
        match attempt(self.all()) {
            Ok(answers) => answers,
            Err(e) if self.len() == 1 => vec![Err(e)],
            Err(e) => {
                tracing::warn!(
                    "a batch of {} jobs failed as a whole ({}); running each alone",
                    self.len(),
                    chain(&e)
                );
                (0..self.len())
                    .map(|i| {
                        attempt(self.one(i))
                            .and_then(|mut one| one.pop().unwrap_or(Err(WorkerError::NoAnswer)))
                    })
                    .collect()
            }
        }
    }
}

/// The jobs as one computation. `Err` only when the frames could not be encoded together; a step's
/// own failure is in its slot.
fn together(model: &Navila, jobs: Jobs<'_>) -> Result<Answers, ModelError> {
    let started = Instant::now();
    let frames = model.encode_frames(jobs.images)?;
    // The whole batch's encode: one batched pass cannot be split fairly between its frames.
    let vision_ms = started.elapsed().as_secs_f64() * 1e3;
    let histories: Vec<Option<Vec<FrameFeatures>>> = jobs
        .work
        .iter()
        .zip(&frames)
        .map(|(work, frame)| match work {
            Work::Encode => None,
            Work::Step { history, .. } => Some(
                history
                    .iter()
                    .chain(std::iter::once(frame))
                    .cloned()
                    .collect(),
            ),
        })
        .collect();
    let requests: Vec<StepRequest<'_>> = jobs
        .work
        .iter()
        .zip(&histories)
        .filter_map(|(work, history)| match (work, history) {
            (
                Work::Step {
                    instruction,
                    options,
                    ..
                },
                Some(history),
            ) => Some(StepRequest {
                instruction,
                history,
                options,
            }),
            _ => None,
        })
        .collect();
    let mut steps = model.step_batch(&requests).into_iter();
    Ok(jobs
        .work
        .iter()
        .zip(frames)
        .map(|(work, frame)| {
            let (step, tokens) = match work {
                Work::Encode => (None, None),
                Work::Step { label_tokens, .. } => {
                    let out = steps
                        .next()
                        .ok_or(WorkerError::NoAnswer)?
                        .map_err(WorkerError::Model)?;
                    let tokens = label_tokens.then(|| instruction_tokens(model, &out));
                    (Some(out), tokens)
                }
            };
            Ok(JobOutput {
                frame,
                step,
                vision_ms,
                queue_ms: 0.0,
                tokens,
            })
        })
        .collect())
}

/// The instruction's tokens as text, one per column of the tapped matrices. The instruction comes
/// after every image in NaVILA's prompt, so its span in the unexpanded ids is the expanded span
/// moved back by what the image placeholders grew by.
fn instruction_tokens(model: &Navila, out: &StepOutput) -> Vec<String> {
    let grown = out.sequence_len.saturating_sub(out.prompt_token_ids.len());
    let (start, end) = out.instruction_span;
    let ids = out
        .prompt_token_ids
        .get(start.saturating_sub(grown)..end.saturating_sub(grown))
        .unwrap_or_default();
    ids.iter()
        .map(|&id| {
            u32::try_from(id)
                .ok()
                .and_then(|id| model.tokenizer().decode(&[id]).ok())
                .unwrap_or_else(|| format!("#{id}"))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use image::Rgb;
    use navheads_model::Decoding;

    use super::*;

    fn frame(seed: u8) -> RgbImage {
        RgbImage::from_fn(40, 30, |x, y| {
            Rgb([
                (x as u8).wrapping_mul(3).wrapping_add(seed),
                (y as u8).wrapping_mul(5),
                seed.wrapping_mul(11),
            ])
        })
    }

    fn step(model: &Navila, instruction: &str, past: u8, options: StepOptions) -> Job {
        let history = (0..past)
            .map(|s| model.encode_frame(&frame(100 + s)).unwrap())
            .collect();
        Job::Step {
            instruction: instruction.into(),
            history,
            image: frame(past),
            options,
            label_tokens: true,
        }
    }

    fn tapped() -> StepOptions {
        StepOptions {
            taps: vec![(1, 0), (0, 2)],
            ..StepOptions::default()
        }
    }

    /// Four jobs of which the third asks for a head the model does not have.
    fn jobs(model: &Navila) -> Vec<Job> {
        vec![
            step(model, "Walk to the kitchen and stop.", 2, tapped()),
            Job::Encode { image: frame(9) },
            step(
                model,
                "Turn left.",
                0,
                StepOptions {
                    taps: vec![(99, 0)],
                    ..StepOptions::default()
                },
            ),
            step(
                model,
                "Go past the sofa, then through the door on the right and wait by the stairs.",
                5,
                StepOptions {
                    decoding: Decoding::Free,
                    ..tapped()
                },
            ),
        ]
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    fn assert_same(batched: &JobOutput, alone: &JobOutput) {
        let features = |out: &JobOutput| {
            out.frame
                .tensor()
                .flatten_all()
                .and_then(|t| t.to_vec1::<f32>())
                .unwrap()
        };
        let diff = max_diff(&features(batched), &features(alone));
        assert!(diff < 1e-5, "frame features differ by {diff}");
        assert_eq!(batched.tokens, alone.tokens);
        match (&batched.step, &alone.step) {
            (None, None) => {}
            (Some(b), Some(a)) => {
                assert_eq!(b.generated_token_ids, a.generated_token_ids);
                assert_eq!(b.text, a.text);
                assert!((b.action_prob - a.action_prob).abs() < 1e-5);
                assert_eq!(b.attention.heads, a.attention.heads);
                let diff = max_diff(&b.attention.values, &a.attention.values);
                assert!(diff < 1e-5, "tapped attention differs by {diff}");
            }
            _ => panic!("one ran a step, the other did not"),
        }
    }

    #[test]
    fn a_job_that_fails_in_a_batch_fails_alone_and_the_others_match_their_solo_runs() {
        let model = Navila::embedded_tiny().unwrap();
        let answers = Batch::new(jobs(&model)).run(&model);
        assert_eq!(answers.len(), 4);
        assert!(
            matches!(
                &answers[2],
                Err(WorkerError::Model(ModelError::InvalidRequest(_)))
            ),
            "{:?}",
            answers[2]
        );
        let vision_ms = answers[0].as_ref().unwrap().vision_ms;
        for (i, (batched, job)) in answers.iter().zip(jobs(&model)).enumerate() {
            if i == 2 {
                continue;
            }
            let batched = batched.as_ref().unwrap();
            assert_eq!(batched.vision_ms, vision_ms, "the batch's encode is shared");
            let mut alone = Batch::new(vec![job]).run(&model);
            assert_same(batched, alone.pop().unwrap().as_ref().unwrap());
        }
        assert!(answers[1].as_ref().unwrap().step.is_none());
        assert!(answers[3].as_ref().unwrap().step.is_some());
    }

    #[test]
    fn a_panic_in_a_batch_reruns_its_jobs_one_by_one_and_fails_only_the_panicking_one() {
        let model = Navila::embedded_tiny().unwrap();
        let batch = Batch::new(vec![
            step(&model, "Stop.", 1, tapped()),
            step(&model, "panic here", 0, tapped()),
            Job::Encode { image: frame(3) },
        ]);
        let calls = std::sync::atomic::AtomicUsize::new(0);
        let answers = batch.run_with(|jobs| {
            calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let poisoned = jobs.work.iter().any(|w| {
                matches!(w, Work::Step { instruction, .. } if instruction.as_ref() == "panic here")
            });
            assert!(!poisoned, "the model crashed on this job");
            together(&model, jobs)
        });
        // The whole batch once, then each of its three jobs alone.
        assert_eq!(calls.into_inner(), 4);
        assert!(answers[0].as_ref().unwrap().step.is_some());
        match &answers[1] {
            Err(WorkerError::Panicked(p)) => {
                assert!(p.to_string().contains("the model crashed"), "{p}")
            }
            other => panic!("expected the panic, got {other:?}"),
        }
        assert!(answers[2].as_ref().unwrap().step.is_none());
    }

    #[test]
    fn a_batch_whose_encode_fails_as_a_whole_is_answered_job_by_job() {
        let model = Navila::embedded_tiny().unwrap();
        let batch = Batch::new(vec![
            step(&model, "Stop.", 0, tapped()),
            Job::Encode { image: frame(4) },
        ]);
        let answers = batch.run_with(|jobs| {
            if jobs.work.len() > 1 {
                return Err(ModelError::InvalidRequest(
                    "the device ran out of memory".into(),
                ));
            }
            together(&model, jobs)
        });
        assert!(answers.iter().all(Result::is_ok), "{answers:?}");
    }
}

//! The trainable VLA against the inference model: a net written in VILA's layout and loaded by
//! `Navila::load` computes what the training forward computes, and training a few hundred steps
//! makes the loaded model answer a task it could not answer before.

use candle_core::{DType, IndexOp, Tensor};
use navheads_lab::vla::data::SYNTHETIC_ANSWERS;
use navheads_lab::vla::{
    NUM_FRAMES, NetInit, PositionInit, SampleSource, SyntheticSource, VlaNet, VlaSize,
    VlaTokenizer, VlaTrainConfig, VlaTrainer,
};
use navheads_model::{Decoding, LoadOptions, Navila, StepOptions};

/// The VLA's tokenizer: every instruction the route generator can write, inside NaVILA's prompt,
/// takes at most a quarter of the byte-level tokens, and decodes back to its text.
#[test]
fn the_vla_tokenizer_shortens_every_prompt_it_was_built_for() {
    use navheads_lab::vla::net::{TOKENIZER_VOCAB, vla_tokenizer};
    use navheads_model::{generated_tokenizer, prompt_text};
    let load = |json: serde_json::Value| {
        tokenizers::Tokenizer::from_bytes(json.to_string().as_bytes()).unwrap()
    };
    let ours = load(vla_tokenizer().unwrap());
    let bytes = load(generated_tokenizer());
    assert!(ours.get_vocab_size(true) <= TOKENIZER_VOCAB);
    let clauses = navheads_lab::vla::route::clause_corpus();
    assert_eq!(
        clauses.len(),
        7 * 3 * 12 * 3,
        "every clause, first and after each joiner"
    );
    for clause in clauses.iter().step_by(7) {
        let (text, _) = prompt_text(clause, NUM_FRAMES);
        let ids = ours.encode(text.as_str(), false).unwrap();
        let n_bytes = bytes.encode(text.as_str(), false).unwrap().len();
        assert!(
            ids.len() * 4 <= n_bytes,
            "{clause}: {} vs {n_bytes}",
            ids.len()
        );
        assert_eq!(ours.decode(ids.get_ids(), false).unwrap(), text);
    }
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// A small size so the test runs in seconds: 32 × 32 frames of 8-pixel patches (16 → 4 tokens),
/// then an odd grid (40 / 8 = 5, padded to 6) to cover the projector's padding.
fn sizes() -> [VlaSize; 2] {
    let small = VlaSize {
        image_size: 32,
        patch_size: 8,
        vision_hidden: 32,
        vision_intermediate: 64,
        vision_layers: 2,
        vision_heads: 4,
        hidden: 64,
        intermediate: 128,
        layers: 2,
        heads: 4,
        kv_heads: 2,
    };
    [
        small,
        VlaSize {
            image_size: 40,
            ..small
        },
    ]
}

#[test]
fn loaded_checkpoint_computes_the_training_forward() {
    for (k, size) in sizes().into_iter().enumerate() {
        // Both tokenizers and both position starts, one size each.
        let init = [
            NetInit {
                tokenizer: VlaTokenizer::Prompt,
                position: PositionInit::Sincos,
                jitter: true,
            },
            NetInit {
                tokenizer: VlaTokenizer::Bytes,
                position: PositionInit::Normal,
                jitter: true,
            },
        ][k % 2];
        let net = VlaNet::new(size, 7 + k as u64, init).unwrap();
        let dir = tempfile::tempdir().unwrap();
        net.write_vila(dir.path(), DType::F32).unwrap();
        let model = Navila::load(dir.path().to_str().unwrap(), &LoadOptions::default()).unwrap();
        assert_eq!(model.config().tokens_per_frame(), size.tokens_per_frame());
        let data = SyntheticSource::new(3, 8, size.image_size as u32);
        // Two samples with different instructions (and histories shorter than 8: black pads).
        let a = data.sample(0).unwrap();
        let b = (1..8)
            .map(|i| data.sample(i).unwrap())
            .find(|s| s.instruction != a.instruction)
            .unwrap();
        for sample in [&a, &b] {
            // The frames: each slot's features equal the training forward's projected tokens.
            let pixels = Tensor::stack(
                &sample
                    .frames
                    .iter()
                    .map(|f| net.pixels(f).unwrap())
                    .collect::<Vec<_>>(),
                0,
            )
            .unwrap();
            let ours = net.encode_pixels(&pixels).unwrap();
            let mut history = Vec::new();
            for (i, f) in sample.frames.iter().enumerate() {
                let feat = model.encode_frame(f).unwrap();
                let d = max_diff(feat.tensor(), &ours.i(i).unwrap());
                assert!(d < 1e-4, "size {k} frame {i}: features differ by {d}");
                history.push(feat);
            }
            // The LLM: free greedy decoding of the loaded model is the training forward's argmax
            // at every position, with the same probability of its first token.
            let opts = StepOptions {
                decoding: Decoding::Free,
                max_new_tokens: 12,
                ..StepOptions::default()
            };
            let out = model.step(&sample.instruction, &history, &opts).unwrap();
            let logits = net
                .continuation_logits(sample, &out.generated_token_ids)
                .unwrap();
            let probs = candle_nn::ops::softmax_last_dim(&logits).unwrap();
            let argmax: Vec<u32> = logits.argmax(1).unwrap().to_vec1().unwrap();
            assert_eq!(
                &argmax[..out.generated_token_ids.len()],
                out.generated_token_ids.as_slice(),
                "size {k}: greedy tokens"
            );
            assert_eq!(
                net.greedy(sample, 12).unwrap(),
                out.generated_token_ids,
                "size {k}: the net's own greedy walk"
            );
            let first = out.generated_token_ids[0] as usize;
            let p: f32 = probs.i((0, first)).unwrap().to_scalar().unwrap();
            // With no action word in a random reply, action_prob is the first token's probability.
            if out.action.is_err() {
                assert!(
                    (p - out.action_prob).abs() < 1e-4,
                    "size {k}: first-token probability {p} vs {}",
                    out.action_prob
                );
            }
            assert_eq!(out.sequence_len, {
                let layout = net
                    .tokenizer()
                    .layout(&sample.instruction, 8, size.tokens_per_frame())
                    .unwrap();
                layout.expanded_len
            });
        }
    }
}

/// Training a few hundred steps teaches the synthetic task (answer by the current frame's
/// colour), the loaded f16 checkpoint answers it through `Navila::step`, and a run resumed from
/// its checkpoint is the run that never stopped.
#[test]
fn training_teaches_the_loaded_model_and_resumes_exactly() {
    let size = sizes()[0];
    let cfg = VlaTrainConfig {
        size,
        steps: 200,
        batch: 4,
        lr: 3e-3,
        warmup: 20,
        val_every: 1000,
        val_samples: 12,
        checkpoint_every: 1000,
        ..VlaTrainConfig::default()
    };
    let train = SyntheticSource::new(11, 400, 32);
    let held_out = SyntheticSource::new(12, 12, 32);
    let mut trainer = VlaTrainer::new(cfg.clone()).unwrap();
    let before = trainer.validate(&held_out).unwrap();
    let mut first = Vec::new();
    let mut last = Vec::new();
    // Resume check on the way: 3 steps, save, 2 more; a resumed copy makes the same 2 steps.
    let dir = tempfile::tempdir().unwrap();
    for _ in 0..3 {
        first.push(trainer.train_step(&train).unwrap().loss);
    }
    trainer.save(dir.path()).unwrap();
    let mut resumed = VlaTrainer::resume(dir.path()).unwrap();
    for _ in 0..2 {
        let a = trainer.train_step(&train).unwrap().loss;
        let b = resumed.train_step(&train).unwrap().loss;
        assert_eq!(a.to_bits(), b.to_bits(), "resumed loss");
    }
    for (name, t) in trainer.net.tensors() {
        let r = &resumed.net.tensors()[&name];
        assert_eq!(max_diff(&t, r), 0.0, "resumed parameter {name}");
    }
    drop(resumed);
    while trainer.step() < cfg.steps {
        let r = trainer.train_step(&train).unwrap();
        if trainer.step() > cfg.steps - 20 {
            last.push(r.loss);
        }
    }
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    let after = trainer.validate(&held_out).unwrap();
    assert!(
        mean(&last) < 0.2 * mean(&first),
        "loss {} → {}",
        mean(&first),
        mean(&last)
    );
    assert!(after.loss < 0.2 * before.loss, "{before:?} → {after:?}");
    assert!(after.answer_accuracy >= 0.9, "{after:?}");
    // The loaded f16 checkpoint answers held-out samples correctly (constrained decoding, as served).
    let out = tempfile::tempdir().unwrap();
    trainer.net.write_vila(out.path(), DType::F16).unwrap();
    let model = Navila::load(out.path().to_str().unwrap(), &LoadOptions::default()).unwrap();
    let mut right = 0;
    for i in 0..held_out.len() {
        let s = held_out.sample(i).unwrap();
        let history = s
            .frames
            .iter()
            .map(|f| model.encode_frame(f).unwrap())
            .collect::<Vec<_>>();
        let step = model
            .step(&s.instruction, &history, &StepOptions::default())
            .unwrap();
        assert!(SYNTHETIC_ANSWERS.contains(&s.answer.as_str()));
        right += usize::from(step.text == s.answer);
    }
    assert!(
        right * 10 >= held_out.len() * 9,
        "{right}/{} held-out answers",
        held_out.len()
    );
}

/// `navheads-lab train-vla` end to end on a JSONL manifest of PNG frames: a run, its resumption
/// to more steps, the log, `train.json`, and the f16 model that `Navila::load` reads.
#[test]
fn train_vla_command_trains_resumes_and_writes_a_loadable_model() {
    let dir = tempfile::tempdir().unwrap();
    let data = SyntheticSource::new(5, 4, 64);
    let mut lines = String::new();
    for i in 0..data.len() {
        let s = data.sample(i).unwrap();
        let frames: Vec<serde_json::Value> = s
            .frames
            .iter()
            .enumerate()
            .map(|(k, img)| {
                // Black pads as `null`, the rest as PNGs.
                if img.pixels().all(|p| p.0 == [0, 0, 0]) {
                    return serde_json::Value::Null;
                }
                let name = format!("s{i}_f{k}.png");
                img.save(dir.path().join(&name)).unwrap();
                serde_json::Value::String(name)
            })
            .collect();
        lines += &serde_json::json!({"frames": frames, "instruction": s.instruction, "answer": s.answer})
            .to_string();
        lines.push('\n');
    }
    let manifest = dir.path().join("train.jsonl");
    std::fs::write(&manifest, lines).unwrap();
    let out = dir.path().join("run");
    let bin = env!("CARGO_BIN_EXE_navheads-lab");
    let train_vla = |extra: &[&str]| {
        std::process::Command::new(bin)
            .args(["train-vla", "--data", manifest.to_str().unwrap()])
            .args([
                "--val",
                manifest.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ])
            .args(extra)
            .output()
            .unwrap()
    };
    let run = |extra: &[&str]| {
        let o = train_vla(extra);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    run(&[
        "--steps",
        "3",
        "--stop-at",
        "1",
        "--batch",
        "2",
        "--val-every",
        "2",
        "--checkpoint-every",
        "2",
    ]);
    // Paused at step 1: the checkpoint and a loadable model are there, the schedule is still 3's.
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("state.json")).unwrap()).unwrap();
    assert_eq!(
        (state["step"].as_u64(), state["config"]["steps"].as_u64()),
        (Some(1), Some(3))
    );
    assert!(Navila::load(out.join("model").to_str().unwrap(), &LoadOptions::default()).is_ok());
    run(&["--resume", "--stop-at", "2"]);
    run(&["--resume", "--steps", "4"]);
    let log = std::fs::read_to_string(out.join("log.csv")).unwrap();
    let steps: Vec<&str> = log
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap())
        .collect();
    assert_eq!(steps, ["1", "2", "3", "4"], "{log}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("train.json")).unwrap()).unwrap();
    assert_eq!(summary["metrics"]["steps"], 4);
    let spans: Vec<(u64, u64)> = summary["invocations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| {
            (
                i["from_step"].as_u64().unwrap(),
                i["to_step"].as_u64().unwrap(),
            )
        })
        .collect();
    assert_eq!(spans, [(0, 1), (1, 2), (2, 4)]);
    // A pause that is not ahead of the run is refused.
    let o = train_vla(&["--resume", "--stop-at", "4"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--stop-at"));
    assert!(image::open(out.join("curve.png")).is_ok());
    assert_eq!(summary["seed"], 0);
    assert_eq!(summary["data"]["train_sha256"].as_str().unwrap().len(), 64);
    let model = Navila::load(out.join("model").to_str().unwrap(), &LoadOptions::default()).unwrap();
    let s = data.sample(0).unwrap();
    let history: Vec<_> = s
        .frames
        .iter()
        .map(|f| model.encode_frame(f).unwrap())
        .collect();
    let step = model
        .step(&s.instruction, &history, &StepOptions::default())
        .unwrap();
    assert!(step.action.is_ok(), "{}", step.text);
    let bytes: u64 = ["llm", "vision_tower", "mm_projector"]
        .iter()
        .map(|c| {
            std::fs::metadata(out.join("model").join(c).join("model.safetensors"))
                .unwrap()
                .len()
        })
        .sum();
    assert!(bytes < 25 << 20, "{bytes} bytes");
}

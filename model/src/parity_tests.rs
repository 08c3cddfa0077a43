//! Parity with an independent implementation: HF transformers (eager attention) plus a PyTorch
//! statement of `mlp_downsample`, run by `tests/fixtures/make_parity_fixture.py` on a tiny seeded
//! checkpoint. The checkpoint is loaded through the same loader users use.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use serde::Deserialize;

use crate::decode::Decoding;
use crate::image::{ImageLimits, decode_image, resize_bicubic};
use crate::navila::{LoadOptions, Navila, Precision, StepOptions};

/// `NAVHEADS_PARITY_FIXTURE` points the tests at another copy of the fixture: the GPU bundle's
/// runner compares against transformers run on the GPU machine itself, written there by
/// `make_parity_fixture.py --device cuda --out DIR` (the same checkpoint and frames, byte for byte).
fn fixture_dir() -> PathBuf {
    match std::env::var_os("NAVHEADS_PARITY_FIXTURE") {
        Some(dir) => PathBuf::from(dir),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/parity"),
    }
}

#[derive(Deserialize)]
struct Expected {
    decode_top2_margins: Vec<f32>,
    instruction: String,
    prompt_token_ids: Vec<i64>,
    frame_spans: Vec<(usize, usize)>,
    instruction_span: (usize, usize),
    tap_heads: Vec<(usize, usize)>,
    generated_token_ids: Vec<u32>,
    rope_scaling: serde_json::Value,
    images: Vec<String>,
}

struct Fixture {
    expected: Expected,
    tensors: HashMap<String, Tensor>,
    model: Navila,
    frames: Vec<image::RgbImage>,
}

fn fixture() -> Fixture {
    fixture_in(Precision::F32)
}

fn fixture_in(precision: Precision) -> Fixture {
    let dir = fixture_dir();
    let text = std::fs::read_to_string(dir.join("expected.json")).unwrap();
    let expected: Expected = serde_json::from_str(&text).unwrap();
    let tensors =
        candle_core::safetensors::load(dir.join("expected.safetensors"), &Device::Cpu).unwrap();
    // NAVHEADS_TEST_DEVICE=cuda runs the comparisons on the GPU (the GPU bundle, scripts/gpu-bundle.sh).
    let device = match std::env::var("NAVHEADS_TEST_DEVICE").as_deref() {
        Ok("cuda") => crate::navila::DeviceChoice::Cuda,
        _ => crate::navila::DeviceChoice::Cpu,
    };
    let opts = LoadOptions::new(device, Some(precision)).unwrap();
    let model = Navila::load(dir.join("checkpoint").to_str().unwrap(), &opts).unwrap();
    let frames = expected
        .images
        .iter()
        .map(|f| {
            decode_image(
                &std::fs::read(dir.join("images").join(f)).unwrap(),
                &ImageLimits::default(),
            )
            .unwrap()
        })
        .collect();
    Fixture {
        expected,
        tensors,
        model,
        frames,
    }
}

/// The fixture's prompt layout, its 8 encoded frames and the spliced input embeddings.
/// The fixture's step with its tapped heads, decoded freely (up to 32 tokens) as transformers did.
fn free_step(
    f: &Fixture,
    layout: &crate::prompt::PromptLayout,
    frames: &[crate::navila::FrameFeatures],
) -> crate::navila::StepOutput {
    f.model
        .run(
            layout,
            (0..8).map(Some).collect(),
            frames,
            &StepOptions {
                taps: f.expected.tap_heads.clone(),
                decoding: Decoding::Free,
                max_new_tokens: 32,
                ..StepOptions::default()
            },
        )
        .unwrap()
}

fn spliced(
    f: &Fixture,
) -> (
    crate::prompt::PromptLayout,
    Vec<crate::navila::FrameFeatures>,
    Tensor,
) {
    let layout = f.model.layout(&f.expected.instruction).unwrap();
    let frames: Vec<_> = f
        .frames
        .iter()
        .map(|img| f.model.encode_frame(img).unwrap())
        .collect();
    let embeddings = f.model.splice_for_test(&layout, &frames).unwrap();
    (layout, frames, embeddings)
}

/// Largest |a − b| − rtol·|b| over all elements (≤ atol passes).
fn assert_close(name: &str, actual: &Tensor, expected: &Tensor, atol: f32, rtol: f32) {
    assert_eq!(actual.dims(), expected.dims(), "{name}: shape");
    let a: Vec<f32> = actual.flatten_all().unwrap().to_vec1().unwrap();
    let b: Vec<f32> = expected.flatten_all().unwrap().to_vec1().unwrap();
    let (mut worst, mut at) = (0f32, 0);
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        let excess = (x - y).abs() - rtol * y.abs();
        if excess > worst {
            (worst, at) = (excess, i);
        }
    }
    assert!(
        worst <= atol,
        "{name}: element {at} is {} vs {} (excess {worst})",
        a[at],
        b[at]
    );
}

#[test]
fn resize_matches_pillow_pixel_for_pixel() {
    let f = fixture();
    for k in [0usize, 5] {
        // Frame 0 is down-scaled, frame 5 up-scaled; frame 6 (100×700) takes Pillow's vertical-first
        // order and is covered by the projector comparison of every frame below.
        let ours = resize_bicubic(&f.frames[k], 384, 384);
        let theirs: Vec<u8> = f.tensors[&format!("resized_u8_{k}")]
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let differing = ours
            .as_raw()
            .iter()
            .zip(&theirs)
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(
            differing, 0,
            "frame {k}: {differing} bytes differ from Pillow"
        );
    }
}

#[test]
fn vision_tower_and_projector_match_transformers() {
    let f = fixture();
    let hidden = f
        .model
        .vision_hidden(&f.model.pixels(&f.frames[0]).unwrap())
        .unwrap();
    assert_close(
        "vision_hidden_0",
        &hidden.squeeze(0).unwrap(),
        &f.tensors["vision_hidden_0"],
        1e-4,
        1e-4,
    );
    let projected: Vec<Tensor> = f
        .frames
        .iter()
        .map(|img| f.model.encode_frame(img).unwrap().tensor().clone())
        .collect();
    let projected = Tensor::stack(&projected, 0).unwrap();
    assert_close(
        "projector_out",
        &projected,
        &f.tensors["projector_out"],
        1e-4,
        1e-4,
    );
    // The same 8 frames as one batch.
    let batch: Vec<Tensor> = f
        .model
        .encode_frames(&f.frames)
        .unwrap()
        .iter()
        .map(|x| x.tensor().clone())
        .collect();
    let batch = Tensor::stack(&batch, 0).unwrap();
    assert_close(
        "projector_out (batch)",
        &batch,
        &f.tensors["projector_out"],
        1e-4,
        1e-4,
    );
}

#[test]
fn prompt_ids_and_spans_match_navila_rule() {
    let f = fixture();
    let layout = f.model.layout(&f.expected.instruction).unwrap();
    assert_eq!(layout.token_ids, f.expected.prompt_token_ids);
    let spans: Vec<(usize, usize)> = layout
        .frame_spans
        .iter()
        .map(|s| (s.start, s.end))
        .collect();
    assert_eq!(spans, f.expected.frame_spans);
    assert_eq!(
        (layout.instruction_span.start, layout.instruction_span.end),
        f.expected.instruction_span
    );
}

#[test]
fn prefill_logits_taps_and_greedy_tokens_match_transformers() {
    let f = fixture();
    let (layout, frames, embeddings) = spliced(&f);
    let out = free_step(&f, &layout, &frames);
    assert_eq!(out.generated_token_ids, f.expected.generated_token_ids);
    let a = &out.attention;
    let taps = Tensor::from_vec(
        a.values.clone(),
        (a.heads.len(), a.frames, a.tokens),
        &Device::Cpu,
    )
    .unwrap();
    // Layer 1 is both tapped and the last, so its attention runs only from the instruction's first
    // row (1947) on; the span [1947, 2080) also crosses a query block, so a head's pieces from two
    // blocks are joined in order.
    assert_close("taps", &taps, &f.tensors["taps"], 1e-6, 1e-4);

    // Prefill logits at the last 8 positions, then decode logits step by step through the KV cache.
    let llm = f.model.llm();
    let mut state = llm.new_state(layout.expanded_len + 40).unwrap();
    let (hidden, _) = llm.forward(&embeddings, &mut state, None, 8).unwrap();
    let tail = llm.logits(&hidden.squeeze(0).unwrap()).unwrap();
    assert_close("logits_tail", &tail, &f.tensors["logits_tail"], 1e-4, 1e-4);
    let mut rows = vec![llm.last_logits(&hidden).unwrap()];
    for &id in &f.expected.generated_token_ids[..f.expected.generated_token_ids.len() - 1] {
        let x = llm.embed(&[id]).unwrap().unsqueeze(0).unwrap();
        let (h, _) = llm.forward(&x, &mut state, None, 1).unwrap();
        rows.push(llm.last_logits(&h).unwrap());
    }
    let decode = Tensor::stack(&rows, 0).unwrap();
    assert_close(
        "decode_logits",
        &decode,
        &f.tensors["decode_logits"],
        1e-4,
        1e-4,
    );
}

#[test]
fn llama3_rope_scaling_matches_transformers() {
    let f = fixture();
    let dir = fixture_dir().join("checkpoint");
    let mut config = crate::config::NavilaConfig::from_dir(&dir).unwrap();
    config.llm.rope_scaling =
        Some(serde_json::from_value(f.expected.rope_scaling.clone()).unwrap());
    let rope = config.llm.rope(&dir).unwrap();
    assert!(rope.llama3.is_some());
    let weights =
        crate::checkpoint::Weights::open(&dir, "llm", DType::F32, f.model.device()).unwrap();
    let llm = crate::llama::Llama::load(&weights, &config.llm, rope).unwrap();
    let layout = f.model.layout(&f.expected.instruction).unwrap();
    let frames: Vec<_> = f
        .frames
        .iter()
        .map(|img| f.model.encode_frame(img).unwrap())
        .collect();
    let embeddings = f.model.splice_for_test(&layout, &frames).unwrap();
    let mut state = llm.new_state(layout.expanded_len).unwrap();
    let (hidden, _) = llm.forward(&embeddings, &mut state, None, 1).unwrap();
    assert_close(
        "logits_last_rope_scaled",
        &llm.last_logits(&hidden).unwrap(),
        &f.tensors["logits_last_rope_scaled"],
        1e-4,
        1e-4,
    );
}

#[derive(Deserialize)]
struct ConstrainedCase {
    banned: Vec<String>,
    generated_token_ids: Vec<u32>,
    text: String,
    action_prob: f32,
}

#[derive(Deserialize)]
struct ConstrainedFixture {
    answers: Vec<String>,
    cases: Vec<ConstrainedCase>,
}

/// `tests/fixtures/make_constrained_fixture.py`: transformers walks the answer trie one forward per
/// token; both our walks, token by token and jump-forward, give its answers and `action_prob`.
#[test]
fn constrained_decoding_matches_transformers_both_walks() {
    let f = fixture();
    let text = std::fs::read_to_string(fixture_dir().join("constrained.json")).unwrap();
    let expected: ConstrainedFixture = serde_json::from_str(&text).unwrap();
    assert_eq!(expected.answers, crate::action::ANSWERS);
    let (layout, frames, _) = spliced(&f);
    for case in &expected.cases {
        for jump_forward in [false, true] {
            let out = f
                .model
                .run(
                    &layout,
                    (0..8).map(Some).collect(),
                    &frames,
                    &StepOptions {
                        banned_answers: case.banned.clone(),
                        jump_forward,
                        ..StepOptions::default()
                    },
                )
                .unwrap();
            let what = format!("banned {:?}, jump_forward {jump_forward}", case.banned);
            assert_eq!(out.generated_token_ids, case.generated_token_ids, "{what}");
            assert_eq!(out.text, case.text, "{what}");
            assert!(
                (out.action_prob - case.action_prob).abs() <= 1e-4 * case.action_prob,
                "{what}: action_prob {} vs {}",
                out.action_prob,
                case.action_prob
            );
        }
    }
}

/// bf16 and f16 against the f32 reference, with tolerances measured on this fixture and stated
/// here (its weights are scaled for sharp attention, so this is a hard case for 8 mantissa bits).
/// The fixture's largest tapped value is 5.0e-3 and a uniform row gives 4.8e-4.
struct Tolerance {
    precision: Precision,
    projector: f32,
    logits: f32,
    taps: f32,
    /// The greedy token must equal the reference's wherever f32's top-2 gap exceeds this.
    gap: f32,
}

#[test]
fn reduced_precision_agrees_with_f32_within_stated_tolerances() {
    // Measured with bf16 activations (a GPU's): bf16 projector 0.044, logits 0.18, taps 3.7e-4 to
    // 5.3e-4 (a change of the last bit anywhere moves bf16's result that much on these sharp
    // heads); f16 0.0077, 0.014, 7.3e-5. On the CPU (weights and cached frame features in the dtype,
    // f32 activations): bf16 0.020, 0.089, 1.3e-4; f16 0.0029, 0.0081, 2.4e-5; q8_0 (bf16 but for
    // the decoder blocks' Q8_0 linears) 0.020, 0.18, 3.8e-4, and the same 19-token answer.
    let cases = [
        Tolerance {
            precision: Precision::Bf16,
            projector: 0.1,
            logits: 0.3,
            taps: 1e-3,
            gap: 0.6,
        },
        Tolerance {
            precision: Precision::F16,
            projector: 0.02,
            logits: 0.05,
            taps: 1e-4,
            gap: 0.1,
        },
        // The decoder blocks in Q8_0, the rest bf16 (so the projector is bf16's): each product's
        // input rows are rounded to Q8_0 too, 8 bits per value against bf16's 8-bit mantissa.
        Tolerance {
            precision: Precision::Q8_0,
            projector: 0.1,
            logits: 0.3,
            taps: 1e-3,
            gap: 0.6,
        },
    ];
    for tol in cases {
        let f = fixture_in(tol.precision);
        let name = |what: &str| format!("{:?} {what}", tol.precision);
        let (layout, frames, embeddings) = spliced(&f);
        assert_eq!(
            f.model.summary().dtype,
            format!("{:?}", tol.precision).to_lowercase(),
            "weights in the dtype"
        );
        assert_eq!(
            frames[0].tensor().dtype(),
            tol.precision.dtype(),
            "frame features cached in the dtype"
        );
        let projected: Vec<Tensor> = frames
            .iter()
            .map(|x| x.tensor().to_dtype(DType::F32).unwrap())
            .collect();
        let projected = Tensor::stack(&projected, 0).unwrap();
        let reference = &f.tensors["projector_out"];
        assert_close(
            &name("projector_out"),
            &projected,
            reference,
            tol.projector,
            0.0,
        );
        let out = free_step(&f, &layout, &frames);
        if tol.precision == Precision::Q8_0 {
            // 8-bit weights must not change what the model says on the fixture.
            assert_eq!(
                out.generated_token_ids,
                f.expected.generated_token_ids,
                "{}",
                name("free-run answer")
            );
        }
        let a = &out.attention;
        let taps = Tensor::from_vec(
            a.values.clone(),
            (a.heads.len(), a.frames, a.tokens),
            &Device::Cpu,
        )
        .unwrap();
        assert_close(&name("taps"), &taps, &f.tensors["taps"], tol.taps, 0.0);
        // Teacher-forced on the reference tokens, so one flipped near-tie does not derail the rest.
        let llm = f.model.llm();
        let mut state = llm.new_state(layout.expanded_len + 40).unwrap();
        let (hidden, _) = llm.forward(&embeddings, &mut state, None, 8).unwrap();
        let tail = llm.logits(&hidden.squeeze(0).unwrap()).unwrap();
        assert_close(
            &name("logits_tail"),
            &tail,
            &f.tensors["logits_tail"],
            tol.logits,
            0.0,
        );
        let mut logits = llm.last_logits(&hidden).unwrap();
        let tokens = &f.expected.generated_token_ids;
        let mut checked = 0;
        for (i, &want) in tokens.iter().enumerate() {
            let row: Vec<f32> = logits.to_vec1().unwrap();
            let best = (0..row.len()).fold(0, |b, j| if row[j] > row[b] { j } else { b });
            if f.expected.decode_top2_margins[i] > tol.gap {
                assert_eq!(best as u32, want, "{}: token {i}", name("greedy"));
                checked += 1;
            }
            if i + 1 < tokens.len() {
                let x = llm.embed(&[want]).unwrap().unsqueeze(0).unwrap();
                let (h, _) = llm.forward(&x, &mut state, None, 1).unwrap();
                logits = llm.last_logits(&h).unwrap();
            }
        }
        assert!(
            checked >= 5,
            "{}: only {checked} tokens checked",
            name("greedy")
        );
    }
}

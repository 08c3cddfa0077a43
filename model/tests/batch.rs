//! A batch of steps from different episodes gives each episode what it gets alone: the same answer
//! tokens, text and action, and `action_prob` and the tapped matrices within 1e-5, with episodes of
//! different instruction lengths, history lengths, tapped heads and decoding modes side by side; a
//! request that fails fails alone.

use std::path::PathBuf;

use navheads_model::{
    ANSWERS, Decoding, FrameFeatures, Navila, StepOptions, StepOutput, StepRequest, TinyPreset,
    TinySpec, TinyTokenizer,
};

const INSTRUCTIONS: [&str; 5] = [
    "Go up the stairs and turn right.",
    "Walk past the sofa and stop at the door.",
    "Turn left at the kitchen, go down the hall and wait by the stairs.",
    "Exit the bedroom, walk straight through the living room, pass the dining table with the six \
     chairs and stop in front of the piano next to the window.",
    "Stop.",
];

/// Within 1e-5: what the issue of batching promises, absolute for probabilities.
const TOLERANCE: f32 = 1e-5;

fn frame(k: u32, seed: u64) -> image::RgbImage {
    image::RgbImage::from_fn(64 + 8 * (k % 4), 48, |x, y| {
        image::Rgb([
            (x * 3 + y + k * 40) as u8,
            (y * 5 + k * 7) as u8,
            (seed * 60 + u64::from(k)) as u8,
        ])
    })
}

struct Episode {
    instruction: &'static str,
    history: Vec<FrameFeatures>,
    options: StepOptions,
}

/// Eight episodes that differ in everything a step depends on.
fn episodes(model: &Navila, seed: u64) -> Vec<Episode> {
    let images: Vec<image::RgbImage> = (0..12).map(|k| frame(k, seed)).collect();
    let frames = model.encode_frames(&images).unwrap();
    let options =
        |taps: Vec<(usize, usize)>, decoding, banned: Vec<&str>, jump_forward| StepOptions {
            taps,
            decoding,
            max_new_tokens: 12,
            banned_answers: banned.into_iter().map(String::from).collect(),
            jump_forward,
        };
    let rolled_back: Vec<&str> = ANSWERS
        .iter()
        .copied()
        .filter(|a| a.contains("left"))
        .collect();
    let specs: Vec<(usize, usize, StepOptions)> = vec![
        (
            0,
            1,
            options(vec![(1, 3), (0, 1)], Decoding::Constrained, vec![], true),
        ),
        (
            1,
            3,
            options(vec![(0, 0)], Decoding::Constrained, vec![], false),
        ),
        (2, 12, options(vec![], Decoding::Constrained, vec![], true)),
        (
            3,
            8,
            options(vec![(1, 0), (1, 1), (0, 3)], Decoding::Free, vec![], true),
        ),
        // A rolled-back episode: the answers that turn left are banned.
        (
            1,
            5,
            options(vec![(1, 2)], Decoding::Constrained, rolled_back, true),
        ),
        (
            4,
            2,
            options(vec![(0, 2)], Decoding::Constrained, vec![ANSWERS[0]], true),
        ),
        (0, 9, options(vec![(1, 3)], Decoding::Free, vec![], true)),
        (
            2,
            4,
            options(vec![(0, 1), (1, 1)], Decoding::Constrained, vec![], true),
        ),
    ];
    specs
        .into_iter()
        .map(|(i, len, options)| Episode {
            instruction: INSTRUCTIONS[i],
            history: frames[12 - len..].to_vec(),
            options,
        })
        .collect()
}

fn request(e: &Episode) -> StepRequest<'_> {
    StepRequest {
        instruction: e.instruction,
        history: &e.history,
        options: &e.options,
    }
}

fn assert_same(batched: &StepOutput, alone: &StepOutput, what: &str) {
    assert_eq!(
        batched.generated_token_ids, alone.generated_token_ids,
        "{what}"
    );
    assert_eq!(batched.text, alone.text, "{what}");
    assert_eq!(batched.action, alone.action, "{what}");
    assert_eq!(batched.prompt_token_ids, alone.prompt_token_ids, "{what}");
    assert_eq!(batched.frame_indices, alone.frame_indices, "{what}");
    assert!(
        (batched.action_prob - alone.action_prob).abs() <= TOLERANCE,
        "{what}: action_prob {} batched, {} alone",
        batched.action_prob,
        alone.action_prob
    );
    assert_eq!(batched.attention.heads, alone.attention.heads, "{what}");
    assert_eq!(
        batched.attention.values.len(),
        alone.attention.values.len(),
        "{what}"
    );
    for (a, b) in batched.attention.values.iter().zip(&alone.attention.values) {
        assert!(
            (a - b).abs() <= TOLERANCE,
            "{what}: taps {a} batched, {b} alone"
        );
    }
}

fn check(tokenizer: TinyTokenizer) {
    for seed in 0..3u64 {
        let model = Navila::tiny(&TinySpec {
            seed,
            preset: TinyPreset::Tiny,
            tokenizer: tokenizer.clone(),
        })
        .unwrap();
        let episodes = episodes(&model, seed);
        let alone: Vec<StepOutput> = episodes
            .iter()
            .map(|e| model.step(e.instruction, &e.history, &e.options).unwrap())
            .collect();
        // Batches of 2, 3 and all 8, each in its own order.
        for size in [2, 3, 8] {
            for chunk in episodes.chunks(size).zip(alone.chunks(size)) {
                let requests: Vec<StepRequest<'_>> = chunk.0.iter().map(request).collect();
                let batched = model.step_batch(&requests);
                assert_eq!(batched.len(), requests.len());
                for (k, (b, a)) in batched.iter().zip(chunk.1).enumerate() {
                    let what = format!("seed {seed}, batch of {size}, episode {k}");
                    assert_same(b.as_ref().unwrap(), a, &what);
                }
            }
        }
    }
}

#[test]
fn a_batch_equals_each_step_alone_with_the_generated_tokenizer() {
    check(TinyTokenizer::Generated);
}

#[test]
fn a_batch_equals_each_step_alone_with_the_llama3_tokenizer() {
    let path = std::env::var_os("NAVHEADS_LLAMA3_TOKENIZER")
        .map(PathBuf::from)
        .expect("NAVHEADS_LLAMA3_TOKENIZER must point at the Llama-3 tokenizer.json (scripts/test.sh sets it)");
    check(TinyTokenizer::Llama3(path));
}

#[test]
fn a_failing_request_fails_alone() {
    let model = Navila::tiny(&TinySpec::default()).unwrap();
    let episodes = episodes(&model, 0);
    let every_answer = StepOptions {
        banned_answers: ANSWERS.iter().map(|a| a.to_string()).collect(),
        ..StepOptions::default()
    };
    let unknown_ban = StepOptions {
        banned_answers: vec!["fly to the moon".into()],
        ..StepOptions::default()
    };
    let bad_tap = StepOptions {
        taps: vec![(99, 0)],
        ..StepOptions::default()
    };
    let mut requests: Vec<StepRequest<'_>> = episodes[..3].iter().map(request).collect();
    requests.insert(
        1,
        StepRequest {
            instruction: "Go.",
            history: &episodes[0].history,
            options: &every_answer,
        },
    );
    requests.push(StepRequest {
        instruction: "Go.",
        history: &[],
        options: &episodes[0].options,
    });
    requests.push(StepRequest {
        instruction: "Go.",
        history: &episodes[0].history,
        options: &unknown_ban,
    });
    requests.insert(
        0,
        StepRequest {
            instruction: "Go.",
            history: &episodes[1].history,
            options: &bad_tap,
        },
    );
    let out = model.step_batch(&requests);
    let failed: Vec<usize> = (0..out.len()).filter(|&i| out[i].is_err()).collect();
    assert_eq!(failed, vec![0, 2, 5, 6], "{out:?}");
    let messages: Vec<String> = failed
        .iter()
        .map(|&i| out[i].as_ref().unwrap_err().to_string())
        .collect();
    assert!(messages[0].contains("(99, 0)"), "{}", messages[0]);
    assert!(
        messages[1].contains("every answer is banned"),
        "{}",
        messages[1]
    );
    assert!(
        messages[2].contains("at least the current frame"),
        "{}",
        messages[2]
    );
    assert!(messages[3].contains("fly to the moon"), "{}", messages[3]);
    for (k, i) in [1, 3, 4].into_iter().enumerate() {
        let e = &episodes[k];
        let alone = model.step(e.instruction, &e.history, &e.options).unwrap();
        assert_same(out[i].as_ref().unwrap(), &alone, &format!("episode {k}"));
    }
}

#[test]
fn frames_encoded_together_equal_frames_encoded_alone() {
    let model = Navila::tiny(&TinySpec::default()).unwrap();
    let images: Vec<image::RgbImage> = (0..5).map(|k| frame(k, 1)).collect();
    let together = model.encode_frames(&images).unwrap();
    for (image, batched) in images.iter().zip(&together) {
        let alone = model.encode_frame(image).unwrap();
        let (a, b) = (
            alone
                .tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
            batched
                .tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
        );
        assert_eq!(a.len(), b.len());
        let worst = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert!(worst <= TOLERANCE, "frame features differ by {worst}");
    }
}

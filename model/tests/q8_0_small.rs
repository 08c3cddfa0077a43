//! `--dtype q8_0` against f32 on the `small` preset (121 M parameters, the real Llama-3 tokenizer,
//! 1,718 tokens): the same constrained answer and taps within a stated tolerance (measured 1.1e-5
//! over three steps of one episode; the preset's random heads are near uniform, 1/1,458 a value on
//! average, so the tolerance is 10 % of that). One step here: each takes seconds per model.

use std::path::PathBuf;

use navheads_model::{
    Decoding, DeviceChoice, LoadOptions, Navila, Precision, StepOptions, TinyPreset, TinySpec,
    TinyTokenizer,
};

fn model(precision: Precision) -> Navila {
    let tokenizer = std::env::var_os("NAVHEADS_LLAMA3_TOKENIZER")
        .map(PathBuf::from)
        .expect("NAVHEADS_LLAMA3_TOKENIZER must point at the Llama-3 tokenizer.json (scripts/test.sh sets it)");
    let spec = TinySpec {
        seed: 0,
        preset: TinyPreset::Small,
        tokenizer: TinyTokenizer::Llama3(tokenizer),
    };
    let opts = LoadOptions::new(DeviceChoice::Cpu, Some(precision)).unwrap();
    Navila::tiny_with(&spec, &opts).unwrap()
}

#[test]
fn q8_0_gives_f32_s_answers_and_taps_on_the_small_preset() {
    let (f32_model, q8_model) = (model(Precision::F32), model(Precision::Q8_0));
    assert_eq!(q8_model.summary().dtype, "q8_0");
    let frame = |k: u32| {
        image::RgbImage::from_fn(320, 240, |x, y| {
            image::Rgb([
                (x + 7 * k) as u8,
                (y * 2 + 13 * k) as u8,
                ((x ^ y) + k) as u8,
            ])
        })
    };
    let frames: Vec<_> = (0..8).map(frame).collect();
    let opts = StepOptions {
        taps: vec![(7, 3), (4, 5), (2, 1)],
        decoding: Decoding::Constrained,
        ..StepOptions::default()
    };
    let instruction = "Walk past the sofa and stop at the door.";
    let mut worst = 0f32;
    for step in 0..1 {
        let history = &frames[step..step + 8];
        let run = |m: &Navila| {
            let features = m.encode_frames(history).unwrap();
            m.step(instruction, &features, &opts).unwrap()
        };
        let (want, got) = (run(&f32_model), run(&q8_model));
        assert_eq!(got.text, want.text, "step {step}: answer");
        let (a, b) = (&got.attention, &want.attention);
        assert_eq!(
            (a.heads.clone(), a.frames, a.tokens),
            (b.heads.clone(), b.frames, b.tokens)
        );
        for (x, y) in a.values.iter().zip(&b.values) {
            worst = worst.max((x - y).abs());
        }
    }
    assert!(worst <= 7e-5, "taps differ by up to {worst}");
}

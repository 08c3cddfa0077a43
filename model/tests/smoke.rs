//! The embedded tiny model runs a whole VLA step on the CPU.

use navheads_model::{Decoding, Navila, StepOptions};

#[test]
fn embedded_tiny_step_produces_a_parseable_action_and_taps() {
    let model = Navila::embedded_tiny().unwrap();
    let frame = image::RgbImage::from_fn(96, 64, |x, y| image::Rgb([x as u8, y as u8, 128]));
    let f = model.encode_frame(&frame).unwrap();
    assert_eq!(f.tensor().dims(), &[196, 64]);
    let out = model
        .step(
            "Walk past the sofa and stop at the door.",
            &[f.clone(), f],
            &StepOptions {
                taps: vec![(1, 3), (0, 1)],
                decoding: Decoding::Constrained,
                ..Default::default()
            },
        )
        .unwrap();
    assert!(out.action.is_ok(), "{:?}", out.text);
    assert_eq!(out.attention.heads, vec![(1, 3), (0, 1)]);
    assert_eq!(out.attention.frames, 8);
    assert_eq!(out.attention.values.len(), 2 * 8 * out.attention.tokens);
    println!("{} {:?} {:?}", out.text, out.timing, out.instruction_span);
}

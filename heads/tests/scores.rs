//! Hand-computed values for every score (Eq. 1–5; `docs/conventions.md#alignment-scores-where-code-and-paper-differ`), and property tests with a seeded
//! generator.

use navheads_heads::FrameInstructionMatrix;
use navheads_heads::entropy::{HeadMetrics, e_system, normalized_entropy, s_peak_current};
use navheads_heads::scores::{alignment_scores, frame_focus, s_diag, s_peak, s_shift, s_uniform};
use navheads_heads::stats::{RunningStats, cohens_d, cohens_d_samples};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn m(rows: &[&[f32]]) -> FrameInstructionMatrix {
    FrameInstructionMatrix::new(rows.len(), rows[0].len(), rows.concat()).unwrap()
}

fn close(a: f64, b: f64) {
    assert!((a - b).abs() < 1e-6, "{a} != {b}");
}

#[test]
fn two_frames_three_tokens_by_hand() {
    // T = 2, N = 3: window = max(1, ⌊0.6⌋) = 1, σ_max = 2/√12 = 0.577350.
    // frame 0 = [1, 1, 0]: E = 2, P = [.5, .5, 0], c = 0.5, var = .25, σ = 0.5,
    //   s_narrow = 1 − 0.5/0.577350 = 0.133975; round-half-even(0.5) = 0 → tokens [0, 2) hold mass 1;
    //   focus = 0.066987 + 0.5 = 0.566987.
    // frame 1 = [0, 1, 3]: E = 4, P = [0, .25, .75], c = 1.75, var = .5625·.25 + .0625·.75 = .1875,
    //   σ = 0.433013, s_narrow = 1 − 0.75 = 0.25; round(1.75) = 2 → tokens [1, 3) hold mass 1;
    //   focus = 0.125 + 0.5 = 0.625.
    let a = m(&[&[1.0, 1.0, 0.0], &[0.0, 1.0, 3.0]]);
    let f0 = frame_focus(a.row(0)).unwrap();
    let f1 = frame_focus(a.row(1)).unwrap();
    close(f0.com, 0.5);
    close(f0.focus, 0.566987);
    close(f1.com, 1.75);
    close(f1.focus, 0.625);
    // S_uniform = mean(2/4, 4/4) = 0.75.
    close(s_uniform(&a).unwrap(), 0.75);
    let foci = [Some(f0), Some(f1)];
    // S_peak = (0.566987 + 0.625)/2 = 0.595994.
    close(s_peak(&foci), 0.595994);
    // i* = [0, 2]; errors |0.5 − 0|/2 = 0.25 and |1.75 − 2|/2 = 0.125; S_diag = 1 − 0.1875 = 0.8125.
    close(s_diag(&foci, 3), 0.8125);
    // Δc = 1.25, ideal step 2: mono = 1, smooth = exp(−½(0.625 − 1)²) = 0.932102; S_shift = 0.966051.
    close(s_shift(&foci, 3), 0.966051);
    // I_diag = 0.595994 · 0.75 · (0.6·0.8125 + 0.4·0.966051) = 0.390638.
    let s = alignment_scores(&a).unwrap();
    close(s.i_diag, 0.390638);
    close(s.s_shift, 0.966051);
}

#[test]
fn perfect_diagonal_by_hand() {
    // T = 2, N = 5 (window 1): one-hot rows at tokens 0 and 4 lie exactly on the diagonal.
    // σ = √1e-10 = 1e-5, σ_max = 4/√12, focus = ½(1 − 1e-5/1.154701) + ½ = 0.999996.
    // S_uniform = mean(1/2, 2/2) = 0.75, S_diag = 1, S_shift = 1, I_diag = 0.75 · 0.999996 = 0.749997.
    let a = m(&[&[1.0, 0.0, 0.0, 0.0, 0.0], &[0.0, 0.0, 0.0, 0.0, 2.0]]);
    let s = alignment_scores(&a).unwrap();
    close(s.s_uniform, 0.75);
    close(s.s_peak, 0.999996);
    close(s.s_diag, 1.0);
    close(s.s_shift, 1.0);
    close(s.i_diag, 0.749997);
}

#[test]
fn empty_frames_and_gates() {
    // T = 3, N = 3: frame 1 empty. Valid frames 0 and 2 (≥ max(2, ⌊3/2⌋) = 2) still pass.
    // S_uniform = (1 + 0 + 1)/3; S_peak averages over all three frames, the empty one as 0;
    // S_diag and S_shift use the valid pair (0 → 2): Δc = 2 = Δi*, so both are 1.
    let a = m(&[&[1.0, 0.0, 0.0], &[0.0, 0.0, 0.0], &[0.0, 0.0, 1.0]]);
    let s = alignment_scores(&a).unwrap();
    close(s.s_uniform, 2.0 / 3.0);
    let one_hot = frame_focus(&[1.0, 0.0, 0.0]).unwrap().focus;
    close(s.s_peak, 2.0 * one_hot / 3.0);
    close(s.s_diag, 1.0);
    close(s.s_shift, 1.0);
    // Only one valid frame of four (needs 2): skipped. All zero: skipped. N = 1: skipped.
    assert!(alignment_scores(&m(&[&[1.0, 0.0], &[0.0, 0.0], &[0.0, 0.0], &[0.0, 0.0]])).is_none());
    assert!(alignment_scores(&m(&[&[0.0, 0.0], &[0.0, 0.0]])).is_none());
    assert!(alignment_scores(&m(&[&[1.0], &[1.0]])).is_none());
    // A backward move: mono = 0 and the ratio −1 gives exp(−2), S_shift = ½·e^−2 = 0.067668.
    let back = m(&[&[0.0, 0.0, 1.0], &[1.0, 0.0, 0.0]]);
    close(
        alignment_scores(&back).unwrap().s_shift,
        0.5 * (-2.0f64).exp(),
    );
    // …and S_diag = 1 − mean(2/2, 2/2) = 0 (clamped at 0).
    close(alignment_scores(&back).unwrap().s_diag, 0.0);
}

#[test]
fn entropy_by_hand() {
    // [1,1,0,0]: a = [.5,.5,0,0], H = ln 2, normalised by ln 4 → 0.5.
    close(normalized_entropy(&[1.0, 1.0, 0.0, 0.0]), 0.5);
    // Uniform → 1; one-hot → 0 (−1e-10 clamped); all zero → 0.
    close(normalized_entropy(&[3.0; 4]), 1.0);
    assert_eq!(normalized_entropy(&[1.0, 0.0, 0.0]), 0.0);
    assert_eq!(normalized_entropy(&[0.0, 0.0]), 0.0);
    // [2,1,1]: a = [.5,.25,.25], H = .5 ln 2 + .5 ln 4 = 1.039721, / ln 3 = 0.946395.
    close(normalized_entropy(&[2.0, 1.0, 1.0]), 0.946395);
    // e_system = mean over frames; s_peak = max of the *last* row normalised: [1,3] → 0.75.
    let a = m(&[&[1.0, 1.0], &[1.0, 3.0]]);
    // frame 0: ln 2 / ln 2 = 1; frame 1: −(.25 ln .25 + .75 ln .75)/ln 2 = 0.811278.
    close(e_system(&a), (1.0 + 0.811278) / 2.0);
    close(s_peak_current(&a), 0.75);
    let hm = HeadMetrics::from_matrix(&a);
    close(hm.entropy_list[1], 0.811278);
    close(hm.e_system, e_system(&a));
}

#[test]
fn cohens_d_by_hand() {
    // a = [1,2,3] (mean 2, s² 1), b = [3,4,5,6] (mean 4.5, s² 5/3):
    // pooled = √((2·1 + 3·5/3)/5) = √(7/5) = 1.183216; d = 2.5/1.183216 = 2.112886.
    close(
        cohens_d_samples(&[1.0, 2.0, 3.0], &[3.0, 4.0, 5.0, 6.0]),
        2.112886,
    );
    // n < 2 in one group, or zero spread: 0.
    assert_eq!(cohens_d_samples(&[1.0], &[3.0, 4.0]), 0.0);
    assert_eq!(cohens_d_samples(&[1.0, 1.0], &[1.0, 1.0]), 0.0);
    let s: RunningStats = [1.0, 2.0, 3.0, 4.0].into_iter().collect();
    close(s.variance(), 5.0 / 3.0);
}

fn random_matrix(rng: &mut ChaCha8Rng) -> FrameInstructionMatrix {
    let t = rng.random_range(1..10);
    let n = rng.random_range(1..40);
    let sparse = rng.random::<f64>() < 0.3;
    let values = (0..t * n)
        .map(|_| {
            if sparse && rng.random::<f64>() < 0.8 {
                0.0
            } else {
                rng.random::<f32>() * 0.1
            }
        })
        .collect();
    FrameInstructionMatrix::new(t, n, values).unwrap()
}

#[test]
fn entropy_and_scores_stay_in_unit_range() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for _ in 0..2_000 {
        let a = random_matrix(&mut rng);
        let hm = HeadMetrics::from_matrix(&a);
        for e in hm.entropy_list.iter().chain([&hm.e_system, &hm.s_peak]) {
            assert!((0.0..=1.0).contains(e), "{e} out of [0, 1] for {a:?}");
        }
        if let Some(s) = alignment_scores(&a) {
            for v in [s.s_uniform, s.s_peak, s.s_diag, s.s_shift, s.i_diag] {
                assert!((0.0..=1.0 + 1e-12).contains(&v), "{s:?}");
            }
        }
    }
}

#[test]
fn cohens_d_is_symmetric_and_scale_invariant() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for _ in 0..500 {
        let a: Vec<f64> = (0..rng.random_range(2..30))
            .map(|_| rng.random::<f64>())
            .collect();
        let b: Vec<f64> = (0..rng.random_range(2..30))
            .map(|_| rng.random::<f64>() + 0.3)
            .collect();
        let d = cohens_d_samples(&a, &b);
        close(d, cohens_d_samples(&b, &a));
        let (scale, shift) = (rng.random_range(0.01..100.0), rng.random_range(-5.0..5.0));
        let f = |x: &f64| x * scale + shift;
        let d2 = cohens_d_samples(
            &a.iter().map(f).collect::<Vec<_>>(),
            &b.iter().map(f).collect::<Vec<_>>(),
        );
        assert!((d - d2).abs() < 1e-9 * d.max(1.0), "{d} vs {d2}");
        let sa: RunningStats = a.iter().copied().collect();
        let sb: RunningStats = b.iter().copied().collect();
        close(cohens_d(&sa, &sb), d);
    }
}

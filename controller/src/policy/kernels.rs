//! The loops of the batch-1 CPU actor: a channels-last convolution with ReLU and dense layers
//! with f32 or f16 weights.
//!
//! Each loop has one portable body. A default build targets baseline x86-64, where that body runs
//! 4-wide without FMA, so on x86-64 the same body is compiled a second time with AVX2 and FMA and
//! chosen at run time ([`Isa::detect`]); the f16 dense layer there uses F16C's 8-wide conversion,
//! which is what makes f16 weights cheaper to read than f32 ones rather than dearer.

/// The instruction set the loops run with. Only [`Isa::detect`] makes one, so an `Avx2` value
/// proves the CPU has AVX2, FMA and F16C.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Isa(Level);

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Level {
    Portable,
    #[cfg(target_arch = "x86_64")]
    Avx2,
}

impl Isa {
    /// The best this CPU offers.
    pub(crate) fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
            && std::arch::is_x86_feature_detected!("f16c")
        {
            return Isa(Level::Avx2);
        }
        Isa(Level::Portable)
    }

    /// The portable loops only (tests compare the two).
    #[cfg(test)]
    pub(crate) fn portable() -> Self {
        Isa(Level::Portable)
    }

    /// `"avx2+fma"` or `"portable"`.
    pub(crate) fn name(self) -> &'static str {
        match self.0 {
            Level::Portable => "portable",
            #[cfg(target_arch = "x86_64")]
            Level::Avx2 => "avx2+fma",
        }
    }
}

/// Whether `f32::mul_add` is one instruction in the portable build (without FMA it is a libm call,
/// far slower than a multiply and an add).
const NATIVE_FMA: bool = cfg!(any(target_arch = "aarch64", target_feature = "fma"));

#[inline(always)]
fn madd<const FUSED: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FUSED { a.mul_add(b, c) } else { a * b + c }
}

/// Output side of a valid convolution.
pub(crate) const fn conv_out(side: usize, kernel: usize, stride: usize) -> usize {
    (side - kernel) / stride + 1
}

/// `out = relu(conv(input) + bias)`, valid padding, square `side × side` input, everything
/// channels-last: `input[(y·side + x)·CI + ci]`, `weights[((ky·K + kx)·CI + ci)·CO + co]`,
/// `out[(oy·side_out + ox)·CO + co]`. Channels-last makes the K·CI inputs under one kernel row
/// contiguous, and the CO output channels are the vector lanes.
pub(crate) fn conv_relu<const CI: usize, const CO: usize, const K: usize, const S: usize>(
    isa: Isa,
    input: &[f32],
    side: usize,
    weights: &[f32],
    bias: &[f32; CO],
    out: &mut [f32],
) {
    let side_out = conv_out(side, K, S);
    assert_eq!(input.len(), side * side * CI, "conv input");
    assert_eq!(weights.len(), K * K * CI * CO, "conv weights");
    assert_eq!(out.len(), side_out * side_out * CO, "conv output");
    match isa.0 {
        Level::Portable => conv_body::<CI, CO, K, S, NATIVE_FMA>(input, side, weights, bias, out),
        #[cfg(target_arch = "x86_64")]
        // SAFETY: an `Isa` with `Level::Avx2` comes only from `detect`, which saw AVX2 and FMA.
        Level::Avx2 => unsafe { conv_avx2::<CI, CO, K, S>(input, side, weights, bias, out) },
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn conv_avx2<const CI: usize, const CO: usize, const K: usize, const S: usize>(
    input: &[f32],
    side: usize,
    weights: &[f32],
    bias: &[f32; CO],
    out: &mut [f32],
) {
    conv_body::<CI, CO, K, S, true>(input, side, weights, bias, out);
}

#[inline(always)]
fn conv_body<
    const CI: usize,
    const CO: usize,
    const K: usize,
    const S: usize,
    const FUSED: bool,
>(
    input: &[f32],
    side: usize,
    weights: &[f32],
    bias: &[f32; CO],
    out: &mut [f32],
) {
    let side_out = conv_out(side, K, S);
    for (pixel, o) in out.chunks_exact_mut(CO).enumerate() {
        let (oy, ox) = (pixel / side_out, pixel % side_out);
        let mut acc = *bias;
        for ky in 0..K {
            let start = ((oy * S + ky) * side + ox * S) * CI;
            let row = &input[start..start + K * CI];
            let taps = &weights[ky * K * CI * CO..(ky + 1) * K * CI * CO];
            for (&x, w) in row.iter().zip(taps.chunks_exact(CO)) {
                for (a, &w) in acc.iter_mut().zip(w) {
                    *a = madd::<FUSED>(x, w, *a);
                }
            }
        }
        for (o, a) in o.iter_mut().zip(acc) {
            *o = a.max(0.0);
        }
    }
}

/// Lanes summed independently in a dot product, so the loop vectorizes (floating-point addition
/// is not reassociated by the compiler) and hides the FMA latency.
const LANES: usize = 32;

#[inline(always)]
fn dot_body<const FUSED: bool>(w: &[f32], x: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let (wc, wr) = w.as_chunks::<LANES>();
    let (xc, xr) = x.as_chunks::<LANES>();
    for (w, x) in wc.iter().zip(xc) {
        for i in 0..LANES {
            acc[i] = madd::<FUSED>(w[i], x[i], acc[i]);
        }
    }
    let tail: f32 = wr.iter().zip(xr).map(|(w, x)| w * x).sum();
    acc.iter().sum::<f32>() + tail
}

#[inline(always)]
fn dense_body<const FUSED: bool>(
    weights: &[f32],
    bias: &[f32],
    x: &[f32],
    out: &mut [f32],
    relu: bool,
) {
    for ((o, w), b) in out.iter_mut().zip(weights.chunks_exact(x.len())).zip(bias) {
        let y = dot_body::<FUSED>(w, x) + b;
        *o = if relu { y.max(0.0) } else { y };
    }
}

/// `out = W·x + bias` (then ReLU if `relu`), `W` row-major `[out.len(), x.len()]`.
pub(crate) fn dense(
    isa: Isa,
    weights: &[f32],
    bias: &[f32],
    x: &[f32],
    out: &mut [f32],
    relu: bool,
) {
    check_dense(weights.len(), bias.len(), x.len(), out.len());
    match isa.0 {
        Level::Portable => dense_body::<NATIVE_FMA>(weights, bias, x, out, relu),
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as in `conv_relu`.
        Level::Avx2 => unsafe { dense_avx2(weights, bias, x, out, relu) },
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn dense_avx2(weights: &[f32], bias: &[f32], x: &[f32], out: &mut [f32], relu: bool) {
    dense_body::<true>(weights, bias, x, out, relu);
}

fn check_dense(weights: usize, bias: usize, x: usize, out: usize) {
    assert_eq!(weights, out * x, "dense weights");
    assert_eq!(bias, out, "dense bias");
}

/// As [`dense`] with f16 weights (their bit patterns), accumulated in f32.
pub(crate) fn dense_f16(
    isa: Isa,
    weights: &[u16],
    bias: &[f32],
    x: &[f32],
    out: &mut [f32],
    relu: bool,
) {
    check_dense(weights.len(), bias.len(), x.len(), out.len());
    let rows = out.iter_mut().zip(weights.chunks_exact(x.len())).zip(bias);
    match isa.0 {
        Level::Portable => {
            for ((o, w), b) in rows {
                let y = w.iter().zip(x).fold(0f32, |acc, (&w, &x)| {
                    madd::<NATIVE_FMA>(half::f16::from_bits(w).to_f32(), x, acc)
                }) + b;
                *o = if relu { y.max(0.0) } else { y };
            }
        }
        #[cfg(target_arch = "x86_64")]
        Level::Avx2 => {
            for ((o, w), b) in rows {
                // SAFETY: `detect` saw AVX2, FMA and F16C.
                let y = unsafe { dot_f16_avx2(w, x) } + b;
                *o = if relu { y.max(0.0) } else { y };
            }
        }
    }
}

/// Σ w[i]·x[i] with f16 `w`; 32 per iteration in four independent 8-wide accumulators.
///
/// Vectors are made by transmuting arrays rather than with `_mm*_loadu_*`: those copy through a
/// raw pointer, which with debug assertions on (our one build profile) carries a precondition
/// check per load that doubled this loop's time.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,f16c")]
fn dot_f16_avx2(w: &[u16], x: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    use std::mem::transmute;
    debug_assert_eq!(w.len(), x.len());
    let (wc, wr) = w.as_chunks::<32>();
    let (xc, xr) = x.as_chunks::<32>();
    let mut acc = [_mm256_setzero_ps(); 4];
    for (w, x) in wc.iter().zip(xc) {
        // SAFETY: same sizes (64 and 128 bytes), and every bit pattern is a valid value of both.
        let (w, x) = unsafe {
            (
                transmute::<[u16; 32], [__m128i; 4]>(*w),
                transmute::<[f32; 32], [__m256; 4]>(*x),
            )
        };
        for j in 0..4 {
            acc[j] = _mm256_fmadd_ps(_mm256_cvtph_ps(w[j]), x[j], acc[j]);
        }
    }
    let sum = _mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3]));
    // SAFETY: as above.
    let lanes = unsafe { transmute::<__m256, [f32; 8]>(sum) };
    let tail: f32 = wr
        .iter()
        .zip(xr)
        .map(|(&w, &x)| half::f16::from_bits(w).to_f32() * x)
        .sum();
    lanes.iter().sum::<f32>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| (((i + seed) * 7919) % 1000) as f32 / 1000.0 - 0.45)
            .collect()
    }

    /// The textbook convolution in torch's layouts (NCHW input, OIHW weights).
    fn naive_conv(
        input_chw: &[f32],
        ci: usize,
        side: usize,
        w_oihw: &[f32],
        bias: &[f32],
        k: usize,
        s: usize,
    ) -> Vec<f32> {
        let co = bias.len();
        let so = conv_out(side, k, s);
        let mut out = vec![0f32; co * so * so];
        for o in 0..co {
            for oy in 0..so {
                for ox in 0..so {
                    let mut acc = f64::from(bias[o]);
                    for i in 0..ci {
                        for ky in 0..k {
                            for kx in 0..k {
                                let x = input_chw[(i * side + oy * s + ky) * side + ox * s + kx];
                                let w = w_oihw[((o * ci + i) * k + ky) * k + kx];
                                acc += f64::from(x) * f64::from(w);
                            }
                        }
                    }
                    out[(o * so + oy) * so + ox] = (acc as f32).max(0.0);
                }
            }
        }
        out
    }

    #[test]
    fn channels_last_conv_matches_the_textbook_one_on_both_isas() {
        const CI: usize = 3;
        const CO: usize = 8;
        const K: usize = 3;
        const S: usize = 2;
        let side = 9;
        let so = conv_out(side, K, S);
        let input_chw = values(CI * side * side, 1);
        let w_oihw = values(CO * CI * K * K, 2);
        let bias: [f32; CO] = values(CO, 3).try_into().unwrap();
        let expect = naive_conv(&input_chw, CI, side, &w_oihw, &bias, K, S);
        let mut input = vec![0f32; input_chw.len()];
        for c in 0..CI {
            for p in 0..side * side {
                input[p * CI + c] = input_chw[c * side * side + p];
            }
        }
        let mut weights = vec![0f32; w_oihw.len()];
        for o in 0..CO {
            for i in 0..CI {
                for t in 0..K * K {
                    weights[(t * CI + i) * CO + o] = w_oihw[(o * CI + i) * K * K + t];
                }
            }
        }
        assert!(expect.contains(&0.0) && expect.iter().any(|v| *v > 0.0));
        for isa in [Isa::portable(), Isa::detect()] {
            let mut out = vec![f32::NAN; so * so * CO];
            conv_relu::<CI, CO, K, S>(isa, &input, side, &weights, &bias, &mut out);
            for o in 0..CO {
                for p in 0..so * so {
                    let (got, want) = (out[p * CO + o], expect[o * so * so + p]);
                    assert!((got - want).abs() < 1e-5, "{}: {got} vs {want}", isa.name());
                }
            }
        }
    }

    #[test]
    fn dense_layers_match_f64_sums_on_both_isas_with_a_ragged_tail() {
        let (rows, cols) = (5, 103);
        let x = values(cols, 4);
        let w = values(rows * cols, 5);
        let w16: Vec<u16> = w
            .iter()
            .map(|v| half::f16::from_f32(*v).to_bits())
            .collect();
        let bias = values(rows, 6);
        let expect = |weights: &dyn Fn(usize) -> f32, relu: bool| -> Vec<f32> {
            (0..rows)
                .map(|r| {
                    let y = (0..cols)
                        .map(|c| f64::from(weights(r * cols + c)) * f64::from(x[c]))
                        .sum::<f64>()
                        + f64::from(bias[r]);
                    if relu { y.max(0.0) as f32 } else { y as f32 }
                })
                .collect()
        };
        let f32_expect = expect(&|i| w[i], false);
        let f16_expect = expect(&|i| half::f16::from_bits(w16[i]).to_f32(), true);
        assert!(f16_expect.contains(&0.0), "the ReLU case is exercised");
        for isa in [Isa::portable(), Isa::detect()] {
            let mut out = vec![0f32; rows];
            dense(isa, &w, &bias, &x, &mut out, false);
            for (g, e) in out.iter().zip(&f32_expect) {
                assert!((g - e).abs() < 1e-5, "{}: {g} vs {e}", isa.name());
            }
            dense_f16(isa, &w16, &bias, &x, &mut out, true);
            for (g, e) in out.iter().zip(&f16_expect) {
                assert!((g - e).abs() < 1e-5, "{} f16: {g} vs {e}", isa.name());
            }
        }
    }
}

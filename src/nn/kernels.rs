//! Fast CPU kernels for convnet inference, batch 1, channels-last (NHWC) f32 with batch-norm
//! folded into weights and bias: 1x1 convolutions as one GEMM each (the `gemm` crate, which
//! picks AVX2/FMA or AVX-512 at run time), 3x3 depthwise convolutions vectorised across
//! channels (with an AVX2+FMA build of the same loop chosen at run time), dense 3x3
//! convolutions through im2col + GEMM, ReLU6 and residual adds fused into the writes.
//!
//! Stock candle runs grouped convolutions one group at a time, which is what makes
//! MobileNet-style networks slow there; these kernels exist for that.

use rayon::prelude::*;

/// A feature map, channels last: `data[(y * width + x) * channels + c]`.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureMap {
    pub height: usize,
    pub width: usize,
    pub channels: usize,
    pub data: Vec<f32>,
}

impl FeatureMap {
    pub fn zeros(height: usize, width: usize, channels: usize) -> FeatureMap {
        FeatureMap { height, width, channels, data: vec![0.0; height * width * channels] }
    }

    /// Mean over height and width: one value per channel.
    pub fn global_average(&self) -> Vec<f32> {
        let mut sums = vec![0.0f64; self.channels];
        for pixel in self.data.chunks_exact(self.channels) {
            for (s, v) in sums.iter_mut().zip(pixel) {
                *s += *v as f64;
            }
        }
        let n = (self.height * self.width).max(1) as f64;
        sums.into_iter().map(|s| (s / n) as f32).collect()
    }
}

/// What follows a convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Linear,
    Relu6,
}

fn activate(values: &mut [f32], activation: Activation) {
    if activation == Activation::Relu6 {
        for v in values {
            *v = v.clamp(0.0, 6.0);
        }
    }
}

/// `dst = dst + lhs (m x k) * rhs (k x n)`, all row-major and densely packed.
fn gemm_accumulate(m: usize, n: usize, k: usize, dst: &mut [f32], lhs: &[f32], rhs: &[f32]) {
    assert!(dst.len() == m * n && lhs.len() == m * k && rhs.len() == k * n, "gemm operand sizes");
    let threads = rayon::current_num_threads();
    let parallelism =
        if threads > 1 && m * n * k > 1 << 18 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    // SAFETY: the three slices hold exactly m x n, m x k and k x n elements (checked above) and
    // the strides describe dense row-major matrices of those shapes, so every element gemm
    // reads or writes is inside its slice; `dst` is borrowed mutably and aliases nothing.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            true,
            lhs.as_ptr(),
            1,
            k as isize,
            rhs.as_ptr(),
            1,
            n as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

/// `bias + lhs x weight` as a `height x width x bias.len()` map: `lhs` holds one row of `k`
/// values per output pixel, `weight` is `k x bias.len()`.
fn biased_product(height: usize, width: usize, bias: &[f32], lhs: &[f32], k: usize, weight: &[f32]) -> FeatureMap {
    let cout = bias.len();
    let mut out = FeatureMap::zeros(height, width, cout);
    for row in out.data.chunks_exact_mut(cout) {
        row.copy_from_slice(bias);
    }
    gemm_accumulate(height * width, cout, k, &mut out.data, lhs, weight);
    out
}

/// 1x1 convolution: `weight` is `[in_channels][out_channels]`; an optional residual of the
/// output's shape is added after the activation (MobileNetV2's projections are linear).
pub fn pointwise(
    input: &FeatureMap,
    weight: &[f32],
    bias: &[f32],
    activation: Activation,
    residual: Option<&FeatureMap>,
) -> FeatureMap {
    let mut out = biased_product(input.height, input.width, bias, &input.data, input.channels, weight);
    activate(&mut out.data, activation);
    if let Some(residual) = residual {
        for (o, r) in out.data.iter_mut().zip(&residual.data) {
            *o += *r;
        }
    }
    out
}

/// One output row of a 3x3 depthwise convolution (pad 1). Inlined into a baseline and an
/// AVX2+FMA build; `FMA` picks `mul_add`, which is only fast when the CPU has it.
#[inline(always)]
fn depthwise_row<const FMA: bool>(
    input: &FeatureMap,
    weight: &[f32],
    bias: &[f32],
    stride: usize,
    y: usize,
    out_width: usize,
    row: &mut [f32],
) {
    let c = input.channels;
    for x in 0..out_width {
        let out = &mut row[x * c..(x + 1) * c];
        out.copy_from_slice(bias);
        for ky in 0..3 {
            let iy = (y * stride + ky) as isize - 1;
            if iy < 0 || iy >= input.height as isize {
                continue;
            }
            for kx in 0..3 {
                let ix = (x * stride + kx) as isize - 1;
                if ix < 0 || ix >= input.width as isize {
                    continue;
                }
                let start = (iy as usize * input.width + ix as usize) * c;
                let pixel = &input.data[start..start + c];
                let taps = &weight[(ky * 3 + kx) * c..(ky * 3 + kx + 1) * c];
                for ((o, p), w) in out.iter_mut().zip(pixel).zip(taps) {
                    *o = if FMA { p.mul_add(*w, *o) } else { *o + p * w };
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn depthwise_row_avx2(
    input: &FeatureMap,
    weight: &[f32],
    bias: &[f32],
    stride: usize,
    y: usize,
    out_width: usize,
    row: &mut [f32],
) {
    depthwise_row::<true>(input, weight, bias, stride, y, out_width, row);
}

/// 3x3 depthwise convolution, pad 1: `weight` is `[9 taps][channels]`.
pub fn depthwise3x3(
    input: &FeatureMap,
    weight: &[f32],
    bias: &[f32],
    stride: usize,
    activation: Activation,
) -> FeatureMap {
    let (out_h, out_w) = ((input.height - 1) / stride + 1, (input.width - 1) / stride + 1);
    let mut out = FeatureMap::zeros(out_h, out_w, input.channels);
    #[cfg(target_arch = "x86_64")]
    let fast = is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma");
    let row_len = out_w * input.channels;
    out.data.par_chunks_mut(row_len).enumerate().for_each(|(y, row)| {
        #[cfg(target_arch = "x86_64")]
        if fast {
            // SAFETY: the CPU was checked for AVX2 and FMA just above.
            unsafe { depthwise_row_avx2(input, weight, bias, stride, y, out_w, row) };
            activate(row, activation);
            return;
        }
        depthwise_row::<false>(input, weight, bias, stride, y, out_w, row);
        activate(row, activation);
    });
    out
}

/// Dense 3x3 convolution, pad 1, via im2col: `weight` is `[9 taps x in_channels][out_channels]`
/// with the tap-major order `(ky * 3 + kx) * in_channels + ci`.
pub fn conv3x3(input: &FeatureMap, weight: &[f32], bias: &[f32], stride: usize, activation: Activation) -> FeatureMap {
    let (out_h, out_w) = ((input.height - 1) / stride + 1, (input.width - 1) / stride + 1);
    let cin = input.channels;
    let patch = 9 * cin;
    let mut columns = vec![0.0f32; out_h * out_w * patch];
    columns.par_chunks_mut(out_w * patch).enumerate().for_each(|(y, rows)| {
        for x in 0..out_w {
            let dst = &mut rows[x * patch..(x + 1) * patch];
            for ky in 0..3 {
                let iy = (y * stride + ky) as isize - 1;
                for kx in 0..3 {
                    let ix = (x * stride + kx) as isize - 1;
                    let slot = &mut dst[(ky * 3 + kx) * cin..(ky * 3 + kx + 1) * cin];
                    if iy >= 0 && ix >= 0 && (iy as usize) < input.height && (ix as usize) < input.width {
                        let start = (iy as usize * input.width + ix as usize) * cin;
                        slot.copy_from_slice(&input.data[start..start + cin]);
                    }
                }
            }
        }
    });
    let mut out = biased_product(out_h, out_w, bias, &columns, patch, weight);
    activate(&mut out.data, activation);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A naive NHWC convolution (any kernel, pad 1 for 3x3, groups 1 or depthwise).
    fn reference(
        input: &FeatureMap,
        w: impl Fn(usize, usize, usize, usize) -> f32,
        cout: usize,
        k: usize,
        stride: usize,
        depthwise: bool,
    ) -> FeatureMap {
        let pad = k / 2;
        let (oh, ow) = ((input.height + 2 * pad - k) / stride + 1, (input.width + 2 * pad - k) / stride + 1);
        let mut out = FeatureMap::zeros(oh, ow, cout);
        for y in 0..oh {
            for x in 0..ow {
                for co in 0..cout {
                    let mut acc = 0.0;
                    for ky in 0..k {
                        for kx in 0..k {
                            let (iy, ix) =
                                ((y * stride + ky) as isize - pad as isize, (x * stride + kx) as isize - pad as isize);
                            if iy < 0 || ix < 0 || iy as usize >= input.height || ix as usize >= input.width {
                                continue;
                            }
                            let base = (iy as usize * input.width + ix as usize) * input.channels;
                            if depthwise {
                                acc += input.data[base + co] * w(co, 0, ky, kx);
                            } else {
                                for ci in 0..input.channels {
                                    acc += input.data[base + ci] * w(co, ci, ky, kx);
                                }
                            }
                        }
                    }
                    out.data[(y * ow + x) * cout + co] = acc;
                }
            }
        }
        out
    }

    fn pseudo(i: usize) -> f32 {
        ((i as f32 * 0.618_034).fract() - 0.5) * 2.0
    }

    fn assert_close(a: &FeatureMap, b: &FeatureMap) {
        assert_eq!((a.height, a.width, a.channels), (b.height, b.width, b.channels));
        let worst = a.data.iter().zip(&b.data).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-4, "max abs difference {worst}");
    }

    #[test]
    fn kernels_match_a_naive_convolution() {
        let input = FeatureMap { height: 9, width: 7, channels: 5, data: (0..9 * 7 * 5).map(pseudo).collect() };
        let torch =
            |co: usize, ci: usize, ky: usize, kx: usize, cin: usize| pseudo(((co * cin + ci) * 3 + ky) * 3 + kx + 1000);
        for stride in [1, 2] {
            // Depthwise: weight [9][C].
            let w: Vec<f32> = (0..9).flat_map(|t| (0..5).map(move |c| torch(c, 0, t / 3, t % 3, 1))).collect();
            let got = depthwise3x3(&input, &w, &[0.0; 5], stride, Activation::Linear);
            assert_close(&got, &reference(&input, |co, ci, ky, kx| torch(co, ci, ky, kx, 1), 5, 3, stride, true));
            // Dense: weight [(tap, ci)][co].
            let cout = 6;
            let w: Vec<f32> = (0..9)
                .flat_map(|t| (0..5).flat_map(move |ci| (0..cout).map(move |co| torch(co, ci, t / 3, t % 3, 5))))
                .collect();
            let got = conv3x3(&input, &w, &[0.0; 6], stride, Activation::Linear);
            assert_close(&got, &reference(&input, |co, ci, ky, kx| torch(co, ci, ky, kx, 5), cout, 3, stride, false));
        }
        // Pointwise with bias, ReLU6 and a residual.
        let w: Vec<f32> = (0..5 * 5).map(|i| pseudo(i + 77) * 3.0).collect();
        let got = pointwise(&input, &w, &[0.5; 5], Activation::Relu6, Some(&input));
        let mut want = reference(&input, |co, ci, _, _| w[ci * 5 + co], 5, 1, 1, false);
        for (v, r) in want.data.iter_mut().zip(&input.data) {
            *v = (*v + 0.5).clamp(0.0, 6.0) + r;
        }
        assert_close(&got, &want);
    }
}

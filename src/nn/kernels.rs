//! Fast CPU kernels for convnet inference, batch 1, channels-last (NHWC) f32 with batch-norm
//! folded into weights and bias: 1x1 convolutions as one GEMM each (the `gemm` crate, which
//! picks AVX2/FMA or AVX-512 at run time) followed by one parallel pass that adds the bias,
//! the activation and the residual; 3x3 depthwise convolutions with AVX2+FMA (chosen at run
//! time) eight channels at a time, the activation applied in registers; dense 3x3
//! convolutions through im2col + GEMM.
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

/// `lhs (m x k) * rhs (k x n)`, all row-major and densely packed, as a new `m x n` matrix.
fn product(m: usize, n: usize, k: usize, lhs: &[f32], rhs: &[f32]) -> Vec<f32> {
    assert!(lhs.len() == m * k && rhs.len() == k * n, "gemm operand sizes");
    let mut dst = Vec::<f32>::with_capacity(m * n);
    let threads = rayon::current_num_threads();
    let parallelism =
        if threads > 1 && m * n * k > 1 << 18 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    // SAFETY: `dst` has room for m x n elements and the operands hold m x k and k x n (checked
    // above); the strides describe dense row-major matrices of those shapes, so every element
    // gemm reads or writes is inside its buffer, and `dst` aliases nothing. With `read_dst`
    // false gemm never reads `dst` and writes each of its m x n elements, so they are all
    // initialised when the length is set.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.spare_capacity_mut().as_mut_ptr().cast::<f32>(),
            1,
            n as isize,
            false,
            lhs.as_ptr(),
            1,
            k as isize,
            rhs.as_ptr(),
            1,
            n as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
        dst.set_len(m * n);
    }
    dst
}

/// What is applied to each product row as it is written: bias, activation, residual.
#[derive(Clone, Copy)]
struct Epilogue<'a> {
    bias: &'a [f32],
    activation: Activation,
    residual: Option<&'a [f32]>,
}

impl Epilogue<'_> {
    /// Finishes `rows`, the product rows that start at row `first` (row length = the bias's).
    /// Bias and clamp go in one loop rather than through [`activate`]: with a second pass over
    /// each row, our time rose by 0.06-0.17 of ONNX Runtime's in three alternated runs of
    /// `benchmark/backbone_speed.rs`.
    fn apply(&self, rows: &mut [f32], first: usize) {
        let n = self.bias.len();
        let relu6 = self.activation == Activation::Relu6;
        for (i, row) in rows.chunks_exact_mut(n).enumerate() {
            if relu6 {
                for (o, b) in row.iter_mut().zip(self.bias) {
                    *o = (*o + b).clamp(0.0, 6.0);
                }
            } else {
                for (o, b) in row.iter_mut().zip(self.bias) {
                    *o += b;
                }
            }
            if let Some(residual) = self.residual {
                let r = &residual[(first + i) * n..(first + i + 1) * n];
                for (o, r) in row.iter_mut().zip(r) {
                    *o += r;
                }
            }
        }
    }
}

/// Output rows per task of the epilogue.
const BLOCK_ROWS: usize = 256;

/// `lhs x weight`, finished by `epilogue`, as a `height x width x bias.len()` map: `lhs`
/// holds one row of `k` values per output pixel, `weight` is `k x bias.len()`. One product
/// (gemm shares it out over the threads itself), then the epilogue over blocks of rows in
/// parallel; neither depends on the thread count for its result.
fn finished_product(
    height: usize,
    width: usize,
    lhs: &[f32],
    k: usize,
    weight: &[f32],
    epilogue: Epilogue,
) -> FeatureMap {
    let (m, n) = (height * width, epilogue.bias.len());
    let mut out = FeatureMap { height, width, channels: n, data: product(m, n, k, lhs, weight) };
    out.data.par_chunks_mut(BLOCK_ROWS * n).enumerate().for_each(|(b, rows)| epilogue.apply(rows, b * BLOCK_ROWS));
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
    let epilogue = Epilogue { bias, activation, residual: residual.map(|r| r.data.as_slice()) };
    finished_product(input.height, input.width, &input.data, input.channels, weight, epilogue)
}

/// One output row of a 3x3 depthwise convolution (pad 1), portable: for channel counts that
/// are not a multiple of 8, and CPUs without AVX2 and FMA.
fn depthwise_row(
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
                    *o += p * w;
                }
            }
        }
    }
}

/// One output row of a 3x3 depthwise convolution (pad 1) with AVX2 and FMA, activation
/// included, for a channel count that is a multiple of 8. Pixel by pixel, eight channels at a
/// time: their sum stays in one register over the nine taps (input and taps read in channel
/// order, so the loads stream) and is clamped there before its one store. The taps are summed
/// in the same order as [`depthwise_row`]'s.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn depthwise_row_avx2(
    input: &FeatureMap,
    weight: &[f32],
    bias: &[f32],
    stride: usize,
    y: usize,
    activation: Activation,
    row: &mut [f32],
) {
    use std::arch::x86_64::*;
    let c = input.channels;
    let out_width = row.len() / c;
    debug_assert!(c % 8 == 0 && row.len() == out_width * c && weight.len() == 9 * c && bias.len() == c);
    // The input rows this output row reads (ky = 0, 1, 2 at iy = y * stride + ky - 1).
    let mut rows = [0usize; 3];
    let mut valid = [false; 3];
    for ky in 0..3 {
        let iy = (y * stride + ky) as isize - 1;
        valid[ky] = iy >= 0 && (iy as usize) < input.height;
        rows[ky] = iy.max(0) as usize;
    }
    let (lo, hi) = (_mm256_setzero_ps(), _mm256_set1_ps(6.0));
    let clamp = activation == Activation::Relu6;
    let data = input.data.as_ptr();
    let (wp, bp, out) = (weight.as_ptr(), bias.as_ptr(), row.as_mut_ptr());
    for x in 0..out_width {
        let centre = x * stride;
        let (left, right) = (centre >= 1, centre + 1 < input.width);
        for c0 in (0..c).step_by(8) {
            // SAFETY (all loads and stores here): c0 + 8 <= c, every tap index is below 9,
            // every input pixel read is inside the map (rows checked above, columns by
            // `left` and `right`), and `row` holds out_width * c values.
            let mut acc = _mm256_loadu_ps(bp.add(c0));
            for ky in 0..3 {
                if !valid[ky] {
                    continue;
                }
                let line = data.add((rows[ky] * input.width + centre) * c + c0);
                let w = wp.add(ky * 3 * c + c0);
                if left {
                    acc = _mm256_fmadd_ps(_mm256_loadu_ps(line.sub(c)), _mm256_loadu_ps(w), acc);
                }
                acc = _mm256_fmadd_ps(_mm256_loadu_ps(line), _mm256_loadu_ps(w.add(c)), acc);
                if right {
                    acc = _mm256_fmadd_ps(_mm256_loadu_ps(line.add(c)), _mm256_loadu_ps(w.add(2 * c)), acc);
                }
            }
            if clamp {
                acc = _mm256_min_ps(_mm256_max_ps(acc, lo), hi);
            }
            _mm256_storeu_ps(out.add(x * c + c0), acc);
        }
    }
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
    let c = input.channels;
    assert!(weight.len() == 9 * c && bias.len() == c, "depthwise operand sizes");
    let mut out = FeatureMap::zeros(out_h, out_w, c);
    #[cfg(target_arch = "x86_64")]
    let fast = c % 8 == 0 && is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma");
    out.data.par_chunks_mut(out_w * c).enumerate().for_each(|(y, row)| {
        #[cfg(target_arch = "x86_64")]
        if fast {
            // SAFETY: the CPU was checked for AVX2 and FMA, the channels are a multiple of 8,
            // and the operand sizes were asserted above.
            unsafe { depthwise_row_avx2(input, weight, bias, stride, y, activation, row) };
            return;
        }
        depthwise_row(input, weight, bias, stride, y, out_w, row);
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
    finished_product(out_h, out_w, &columns, patch, weight, Epilogue { bias, activation, residual: None })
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
        // Sixteen channels take the AVX2 path where the CPU has it: both strides, odd and even
        // sides, with ReLU6 applied in registers.
        for (h, w) in [(9, 7), (8, 10)] {
            let input = FeatureMap { height: h, width: w, channels: 16, data: (0..h * w * 16).map(pseudo).collect() };
            let wt: Vec<f32> = (0..9).flat_map(|t| (0..16).map(move |c| torch(c, 0, t / 3, t % 3, 1) * 4.0)).collect();
            let bias: Vec<f32> = (0..16).map(|c| pseudo(c + 500)).collect();
            for stride in [1, 2] {
                let got = depthwise3x3(&input, &wt, &bias, stride, Activation::Relu6);
                let mut want = reference(&input, |co, ci, ky, kx| torch(co, ci, ky, kx, 1) * 4.0, 16, 3, stride, true);
                for (i, v) in want.data.iter_mut().enumerate() {
                    *v = (*v + bias[i % 16]).clamp(0.0, 6.0);
                }
                assert_close(&got, &want);
            }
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

    /// gemm shares a large product out over the threads: the bytes must not change with their
    /// number, nor those of the depthwise rows.
    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let input = FeatureMap { height: 40, width: 41, channels: 32, data: (0..40 * 41 * 32).map(pseudo).collect() };
        let w: Vec<f32> = (0..32 * 48).map(|i| pseudo(i + 9)).collect();
        let dw: Vec<f32> = (0..9 * 32).map(|i| pseudo(i + 3)).collect();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let hidden = pointwise(&input, &w, &[0.25; 48], Activation::Relu6, None);
                let d = depthwise3x3(&input, &dw, &[0.0; 32], 2, Activation::Relu6);
                (hidden.data, d.data)
            })
        };
        let one = run(1);
        assert!(one == run(2) && one == run(3));
    }
}

//! Convolutions for training MobileNets, with backward passes that are practical on CPU.
//!
//! Candle's `conv2d` is slow to train through on CPU: grouped convolutions run one group at a
//! time, the gradient of the input goes through a naive `conv_transpose2d`, and that gradient
//! takes its output padding from the height alone, so it comes out the wrong width at a
//! stride-2 layer whose height and width differ in parity (320x180 frames reach 45x80). Here:
//! - a 1x1 convolution is a batched matrix product;
//! - a depthwise k x k convolution is a custom op with its own forward and backward kernels
//!   (loops over channel planes, parallel over planes; each tap sweeps the run of outputs
//!   whose input is inside the image as one slice, which vectorises at stride 1; each sum in
//!   a fixed order, so the result does not depend on the thread count);
//! - a dense k x k convolution (the stem) gathers k^2 shifted slices of the padded input into
//!   columns (stride 2 reads its polyphase components) and multiplies them by the weights.
//!
//! Padding is `(k - 1) / 2` on each side, as in the MobileNets, and the output size is
//! candle's and PyTorch's: `(n + 2 * pad - k) / stride + 1`.

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Output side of a convolution.
pub(crate) fn output_side(n: usize, k: usize, stride: usize) -> usize {
    (n + 2 * ((k - 1) / 2) - k) / stride + 1
}

/// The padded input split into its `stride x stride` polyphase components, so that tap
/// (i, j) of output (y, x) reads component (i % s, j % s) at (y + i / s, x + j / s).
fn phases(x: &Tensor, k: usize, stride: usize) -> Result<Vec<Vec<Tensor>>> {
    let (_, _, h, w) = x.dims4()?;
    let pad = (k - 1) / 2;
    // Extra zeros at the bottom and right so that the padded sides are multiples of the
    // stride; they are never read by an output inside the image.
    let extra = |n: usize| (stride - (n + 2 * pad) % stride) % stride;
    let padded = x.pad_with_zeros(2, pad, pad + extra(h))?.pad_with_zeros(3, pad, pad + extra(w))?;
    if stride == 1 {
        return Ok(vec![vec![padded]]);
    }
    let (n, c, hp, wp) = padded.dims4()?;
    let split = padded.reshape((n, c, hp / stride, stride, wp / stride, stride))?;
    (0..stride)
        .map(|a| {
            (0..stride)
                .map(|b| split.narrow(3, a, 1)?.narrow(5, b, 1)?.reshape((n, c, hp / stride, wp / stride)))
                .collect::<Result<Vec<_>>>()
        })
        .collect()
}

/// The slice of the input that tap (i, j) reads for every output position.
fn tap(phases: &[Vec<Tensor>], i: usize, j: usize, stride: usize, out: (usize, usize)) -> Result<Tensor> {
    phases[i % stride][j % stride].narrow(2, i / stride, out.0)?.narrow(3, j / stride, out.1)
}

/// Geometry of a depthwise convolution.
#[derive(Debug, Clone, Copy)]
struct Depthwise {
    channels: usize,
    /// Input side (height, width).
    input: (usize, usize),
    output: (usize, usize),
    k: usize,
    stride: usize,
    pad: usize,
}

impl Depthwise {
    /// The input row (or column) tap `t` of output `o` reads, if inside the image.
    fn source(&self, o: usize, t: usize, side: usize) -> Option<usize> {
        (o * self.stride + t).checked_sub(self.pad).filter(|&i| i < side)
    }

    /// The outputs `lo..hi` (of `outputs`) whose tap `t` reads inside an input of `side`: those
    /// with `0 <= o * stride + t - pad < side`. Empty (`lo == hi`) when the tap reads outside
    /// for every output, as the outer taps of a kernel wider than a small map do; the first
    /// input column, `lo * stride + t - pad`, is then not inside the map and must not be used.
    fn inside(&self, t: usize, side: usize, outputs: usize) -> (usize, usize) {
        let s = self.stride;
        let lo = self.pad.saturating_sub(t).div_ceil(s);
        let hi = if side + self.pad > t { ((side + self.pad - t - 1) / s + 1).min(outputs) } else { 0 };
        (lo, hi.max(lo))
    }
}

/// The dot product of `a` with the start of `b`, in eight interleaved partial sums (so that it
/// vectorises) added in a fixed order.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let b = &b[..a.len()];
    let mut partial = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ta, tb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            partial[l] += x[l] * y[l];
        }
    }
    let tail: f32 = ta.iter().zip(tb).map(|(x, y)| x * y).sum();
    partial.iter().sum::<f32>() + tail
}

/// The depthwise op's name in its errors.
const DEPTHWISE: &str = "depthwise convolution";

/// The values of a contiguous f32 operand of the custom op `op`, or an error naming both.
pub(crate) fn contiguous_f32<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str, what: &str) -> Result<&'a [f32]> {
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg(format!("{op}: {what} is not contiguous")))?;
    match storage {
        CpuStorage::F32(values) => Ok(&values[start..end]),
        _ => candle_core::bail!("{op}: {what} is not f32"),
    }
}

/// Forward: `x [n, c, h, w]`, `weight [c, 1, k, k]` to `[n, c, ho, wo]`.
impl CustomOp2 for Depthwise {
    fn name(&self) -> &'static str {
        "depthwise-conv"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s1, l1, DEPTHWISE, "the input")?;
        let weight = contiguous_f32(s2, l2, DEPTHWISE, "the weight")?;
        let (h, w) = self.input;
        let (ho, wo) = self.output;
        let (k, c) = (self.k, self.channels);
        let planes = x.len() / (h * w);
        let mut out = vec![0f32; planes * ho * wo];
        out.par_chunks_mut(ho * wo).enumerate().for_each(|(plane, y)| {
            let input = &x[plane * h * w..(plane + 1) * h * w];
            let taps = &weight[(plane % c) * k * k..(plane % c + 1) * k * k];
            for (oy, out) in y.chunks_exact_mut(wo).enumerate() {
                for i in 0..k {
                    let Some(iy) = self.source(oy, i, h) else { continue };
                    let row = &input[iy * w..(iy + 1) * w];
                    for j in 0..k {
                        let (lo, hi) = self.inside(j, w, wo);
                        if lo == hi {
                            continue;
                        }
                        let t = taps[i * k + j];
                        let first = lo * self.stride + j - self.pad;
                        if self.stride == 1 {
                            for (o, v) in out[lo..hi].iter_mut().zip(&row[first..]) {
                                *o += v * t;
                            }
                        } else {
                            for (o, v) in out[lo..hi].iter_mut().zip(row[first..].iter().step_by(self.stride)) {
                                *o += v * t;
                            }
                        }
                    }
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((planes / c, c, ho, wo))))
    }

    fn bwd(&self, x: &Tensor, weight: &Tensor, _: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let grad_x = grad.apply_op2_no_bwd(weight, &InputGradient(*self))?;
        let grad_weight = x.apply_op2_no_bwd(&grad, &WeightGradient(*self))?;
        Ok((Some(grad_x), Some(grad_weight)))
    }
}

/// The input's gradient: `grad [n, c, ho, wo]`, `weight` to `[n, c, h, w]`.
struct InputGradient(Depthwise);

impl CustomOp2 for InputGradient {
    fn name(&self) -> &'static str {
        "depthwise-conv-input-gradient"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let d = &self.0;
        let grad = contiguous_f32(s1, l1, DEPTHWISE, "the gradient")?;
        let weight = contiguous_f32(s2, l2, DEPTHWISE, "the weight")?;
        let (h, w) = d.input;
        let (ho, wo) = d.output;
        let (k, c) = (d.k, d.channels);
        let planes = grad.len() / (ho * wo);
        let mut out = vec![0f32; planes * h * w];
        out.par_chunks_mut(h * w).enumerate().for_each(|(plane, gx)| {
            let g = &grad[plane * ho * wo..(plane + 1) * ho * wo];
            let taps = &weight[(plane % c) * k * k..(plane % c + 1) * k * k];
            for (oy, g_row) in g.chunks_exact(wo).enumerate() {
                for i in 0..k {
                    let Some(iy) = d.source(oy, i, h) else { continue };
                    let row = &mut gx[iy * w..(iy + 1) * w];
                    for j in 0..k {
                        let (lo, hi) = d.inside(j, w, wo);
                        if lo == hi {
                            continue;
                        }
                        let t = taps[i * k + j];
                        let first = lo * d.stride + j - d.pad;
                        if d.stride == 1 {
                            for (o, go) in row[first..].iter_mut().zip(&g_row[lo..hi]) {
                                *o += go * t;
                            }
                        } else {
                            for (o, go) in row[first..].iter_mut().step_by(d.stride).zip(&g_row[lo..hi]) {
                                *o += go * t;
                            }
                        }
                    }
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((planes / c, c, h, w))))
    }
}

/// The weight's gradient: `x [n, c, h, w]`, `grad [n, c, ho, wo]` to `[c, 1, k, k]`, summed
/// over the batch in order.
struct WeightGradient(Depthwise);

impl CustomOp2 for WeightGradient {
    fn name(&self) -> &'static str {
        "depthwise-conv-weight-gradient"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let d = &self.0;
        let x = contiguous_f32(s1, l1, DEPTHWISE, "the input")?;
        let grad = contiguous_f32(s2, l2, DEPTHWISE, "the gradient")?;
        let (h, w) = d.input;
        let (ho, wo) = d.output;
        let (k, c) = (d.k, d.channels);
        let batch = x.len() / (c * h * w);
        let mut out = vec![0f32; c * k * k];
        out.par_chunks_mut(k * k).enumerate().for_each(|(channel, gw)| {
            for n in 0..batch {
                let plane = n * c + channel;
                let input = &x[plane * h * w..(plane + 1) * h * w];
                let g = &grad[plane * ho * wo..(plane + 1) * ho * wo];
                for i in 0..k {
                    for j in 0..k {
                        let (lo, hi) = d.inside(j, w, wo);
                        if lo == hi {
                            continue;
                        }
                        let first = lo * d.stride + j - d.pad;
                        let mut acc = 0f32;
                        for (oy, g_row) in g.chunks_exact(wo).enumerate() {
                            let Some(iy) = d.source(oy, i, h) else { continue };
                            let row = &input[iy * w + first..(iy + 1) * w];
                            acc += if d.stride == 1 {
                                dot(&g_row[lo..hi], row)
                            } else {
                                g_row[lo..hi].iter().zip(row.iter().step_by(d.stride)).map(|(a, b)| a * b).sum()
                            };
                        }
                        gw[i * k + j] += acc;
                    }
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((c, 1, k, k))))
    }
}

/// A depthwise convolution: `x [n, c, h, w]`, `weight [c, 1, k, k]`.
///
/// # Errors
/// Shapes that do not fit.
pub fn depthwise(x: &Tensor, weight: &Tensor, stride: usize) -> Result<Tensor> {
    let (_, c, h, w) = x.dims4()?;
    let (cw, one, k, k2) = weight.dims4()?;
    if cw != c || one != 1 || k != k2 || k == 0 || stride == 0 {
        candle_core::bail!("depthwise convolution: a {:?} weight for {c} channels", weight.dims())
    }
    let op = Depthwise {
        channels: c,
        input: (h, w),
        output: (output_side(h, k, stride), output_side(w, k, stride)),
        k,
        stride,
        pad: (k - 1) / 2,
    };
    x.contiguous()?.apply_op2(&weight.contiguous()?, op)
}

/// A 1x1 convolution, stride 1: `x [n, cin, h, w]`, `weight [cout, cin, 1, 1]`.
///
/// # Errors
/// Shapes that do not fit.
pub fn pointwise(x: &Tensor, weight: &Tensor) -> Result<Tensor> {
    let (n, cin, h, w) = x.dims4()?;
    let cout = weight.dim(0)?;
    let y = weight.reshape((cout, cin))?.broadcast_matmul(&x.reshape((n, cin, h * w))?)?;
    y.reshape((n, cout, h, w))
}

/// A dense k x k convolution: `x [n, cin, h, w]`, `weight [cout, cin, k, k]`.
///
/// # Errors
/// Shapes that do not fit.
pub fn dense(x: &Tensor, weight: &Tensor, stride: usize) -> Result<Tensor> {
    let (n, cin, h, w) = x.dims4()?;
    let (cout, _, k, _) = weight.dims4()?;
    let out = (output_side(h, k, stride), output_side(w, k, stride));
    let phases = phases(x, k, stride)?;
    let mut taps = Vec::with_capacity(k * k);
    for i in 0..k {
        for j in 0..k {
            taps.push(tap(&phases, i, j, stride, out)?.reshape((n, cin, 1, out.0 * out.1))?);
        }
    }
    // Columns ordered (channel, i, j), as the weight's [cout, cin, k, k] flattens.
    let columns = Tensor::cat(&taps, 2)?.reshape((n, cin * k * k, out.0 * out.1))?;
    let y = weight.reshape((cout, cin * k * k))?.broadcast_matmul(&columns)?;
    y.reshape((n, cout, out.0, out.1))
}

/// A convolution of the MobileNets: 1x1 (stride 1), depthwise, or dense.
///
/// # Errors
/// A grouping other than 1 or one group per channel; shapes that do not fit.
pub fn conv2d(x: &Tensor, weight: &Tensor, stride: usize, groups: usize) -> Result<Tensor> {
    let (cout, per_group, kh, kw) = weight.dims4()?;
    if kh != kw {
        candle_core::bail!("convolution: a {kh}x{kw} kernel; only square kernels are built")
    }
    if groups == 1 && kh == 1 && stride == 1 {
        pointwise(x, weight)
    } else if groups == 1 {
        dense(x, weight, stride)
    } else if per_group == 1 && groups == cout && x.dim(1)? == cout {
        depthwise(x, weight, stride)
    } else {
        candle_core::bail!("convolution: {groups} groups of {per_group} channels; only dense and depthwise are built")
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    fn random(shape: &[usize], seed: u64) -> Tensor {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let values: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::from_vec(values, shape, &Device::Cpu).unwrap()
    }

    fn max_difference(a: &Tensor, b: &Tensor) -> f32 {
        assert_eq!(a.dims(), b.dims());
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
    }

    /// Each case against candle's own `conv2d`, on odd and even sides.
    #[test]
    fn the_same_as_candles_convolution() {
        // (cin, cout, k, stride, groups, h, w)
        let cases = [
            (8, 12, 1, 1, 1, 9, 14),
            (6, 6, 3, 1, 6, 9, 14),
            (6, 6, 3, 2, 6, 9, 14),
            (6, 6, 3, 2, 6, 10, 7),
            (5, 5, 5, 2, 5, 11, 16),
            (5, 5, 5, 1, 5, 8, 8),
            (3, 16, 3, 2, 1, 45, 80),
            (3, 4, 3, 1, 1, 7, 5),
            // A map one or two pixels wide: the outer taps of a 5x5 read outside everywhere.
            (4, 4, 5, 1, 4, 3, 1),
            (4, 4, 5, 2, 4, 2, 2),
        ];
        for (n, &(cin, cout, k, stride, groups, h, w)) in cases.iter().enumerate() {
            let x = random(&[2, cin, h, w], n as u64);
            let weight = random(&[cout, cin / groups, k, k], 100 + n as u64);
            let ours = conv2d(&x, &weight, stride, groups).unwrap();
            let candle = x.conv2d(&weight, (k - 1) / 2, stride, 1, groups).unwrap();
            let d = max_difference(&ours, &candle);
            assert!(d < 1e-5, "case {n} {:?}: max abs difference {d}", cases[n]);
        }
    }

    /// Gradients against central differences, on depthwise layers of stride 1 and 2, kernels 3
    /// and 5, odd and even sides.
    #[test]
    fn gradients_match_finite_differences() {
        for (case, &(stride, k, h, w)) in [(2, 3, 5, 6), (1, 3, 5, 6), (1, 5, 7, 6), (2, 5, 6, 9)].iter().enumerate() {
            let seed = 10 * case as u64;
            let x = candle_core::Var::from_tensor(&random(&[1, 2, h, w], seed + 1)).unwrap();
            let weight = candle_core::Var::from_tensor(&random(&[2, 1, k, k], seed + 2)).unwrap();
            let loss = |x: &Tensor, wt: &Tensor| conv2d(x, wt, stride, 2).unwrap().sqr().unwrap().sum_all().unwrap();
            let grads = loss(x.as_tensor(), weight.as_tensor()).backward().unwrap();
            let eps = 1e-2f32;
            for (var, is_weight) in [(&weight, true), (&x, false)] {
                let analytic = grads.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
                let base = var.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap();
                for (i, &g) in analytic.iter().enumerate() {
                    let shifted = |delta: f32| {
                        let mut v = base.clone();
                        v[i] += delta;
                        let t = Tensor::from_vec(v, var.as_tensor().shape(), &Device::Cpu).unwrap();
                        let l = if is_weight { loss(x.as_tensor(), &t) } else { loss(&t, weight.as_tensor()) };
                        l.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
                    };
                    let numeric = ((shifted(eps) - shifted(-eps)) / (2.0 * eps as f64)) as f32;
                    let what = if is_weight { "weight" } else { "input" };
                    assert!(
                        (numeric - g).abs() < 2e-2 * (1.0 + g.abs()),
                        "stride {stride}, k {k}: {what} {i}: {g} vs {numeric}"
                    );
                }
            }
        }
    }
}

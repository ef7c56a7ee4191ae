//! Batch-norm in training mode, with the ReLU6 that follows it in the MobileNets, as one op
//! with its own backward pass.
//!
//! `candle_nn::BatchNorm` composes training mode from about a dozen tensor ops (a transposed
//! copy, means, broadcasts, a transposed result), each a full pass over the activations with
//! a new buffer, and the backward pass goes through each of them again. Fine-tuning a
//! MobileNet on CPU spends most of its time there. Here the forward pass is three passes (the
//! mean, the variance about it, the normalised and activated output) and the backward pass
//! two (two sums per channel, the input's gradient).
//!
//! Sums run in f64 over eight interleaved partial sums per channel, in a fixed order; the
//! channels are shared over the threads, so the result does not depend on their number.

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp3, InplaceOp1, Layout, Result, Shape, Tensor};
use candle_nn::BatchNorm;
use rayon::prelude::*;

use crate::nn::conv::contiguous_f32;

/// A channel's statistics over the batch, as the forward pass found them.
#[derive(Debug, Clone, Copy)]
struct Moments {
    mean: f64,
    /// Biased variance, the one the output is normalised with.
    variance: f64,
}

/// The op: `x [n, c, h, w]`, `gamma [c]`, `beta [c]` to the normalised, scaled, shifted and
/// (when `relu6`) clamped `x`.
struct TrainingNorm {
    eps: f64,
    relu6: bool,
    /// Written by the forward pass, read by the backward pass and the running statistics.
    moments: Arc<Mutex<Vec<Moments>>>,
}

/// The sum of `f` over `values` in eight interleaved f64 partial sums, then those summed in
/// order: vectorisable, and the same bits at any thread count.
#[inline]
fn sum8(values: &[f32], f: impl Fn(f32) -> f64) -> f64 {
    let mut partial = [0f64; 8];
    let chunks = values.chunks_exact(8);
    let tail = chunks.remainder();
    for chunk in chunks {
        for (p, v) in partial.iter_mut().zip(chunk) {
            *p += f(*v);
        }
    }
    for (p, v) in partial.iter_mut().zip(tail) {
        *p += f(*v);
    }
    partial.iter().sum()
}

/// The statistics the forward pass left for the backward pass and the running statistics.
fn lock(moments: &Mutex<Vec<Moments>>) -> Result<std::sync::MutexGuard<'_, Vec<Moments>>> {
    moments.lock().map_err(|_| candle_core::Error::Msg("batch-norm: statistics lock".into()))
}

/// The values of a contiguous f32 operand of the op.
fn slice<'a>(storage: &'a CpuStorage, layout: &Layout, what: &str) -> Result<&'a [f32]> {
    contiguous_f32(storage, layout, "batch-norm", what)
}

/// `[n, c, h, w]` as (n, c, h * w), with `gamma` and `beta` of `c` values.
fn geometry(x: &Layout, gamma: &[f32], beta: &[f32]) -> Result<(usize, usize, usize)> {
    let (n, c, h, w) = x.shape().dims4()?;
    if gamma.len() != c || beta.len() != c || n * h * w < 2 {
        candle_core::bail!("batch-norm: {:?} input with {} scales and {} shifts", x.dims(), gamma.len(), beta.len())
    }
    Ok((n, c, h * w))
}

/// The planes of channel `ch` in an `[n, c, hw]` buffer, in batch order.
fn planes(values: &[f32], n: usize, c: usize, hw: usize, ch: usize) -> impl Iterator<Item = &[f32]> {
    (0..n).map(move |b| &values[(b * c + ch) * hw..(b * c + ch + 1) * hw])
}

impl CustomOp3 for TrainingNorm {
    fn name(&self) -> &'static str {
        "batch-norm-training"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = slice(s1, l1, "the input")?;
        let (gamma, beta) = (slice(s2, l2, "the scale")?, slice(s3, l3, "the shift")?);
        let (n, c, hw) = geometry(l1, gamma, beta)?;
        let count = (n * hw) as f64;
        let moments: Vec<Moments> = (0..c)
            .into_par_iter()
            .map(|ch| {
                let mean = planes(x, n, c, hw, ch).map(|p| sum8(p, f64::from)).sum::<f64>() / count;
                let variance =
                    planes(x, n, c, hw, ch).map(|p| sum8(p, |v| (f64::from(v) - mean).powi(2))).sum::<f64>() / count;
                Moments { mean, variance }
            })
            .collect();
        let affine: Vec<(f32, f32)> = moments
            .iter()
            .zip(gamma.iter().zip(beta))
            .map(|(m, (g, b))| {
                let scale = f64::from(*g) / (m.variance + self.eps).sqrt();
                (scale as f32, (f64::from(*b) - m.mean * scale) as f32)
            })
            .collect();
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(hw).zip(x.par_chunks(hw)).enumerate().for_each(|(plane, (y, x))| {
            let (scale, shift) = affine[plane % c];
            if self.relu6 {
                for (y, x) in y.iter_mut().zip(x) {
                    *y = (x * scale + shift).clamp(0.0, 6.0);
                }
            } else {
                for (y, x) in y.iter_mut().zip(x) {
                    *y = x * scale + shift;
                }
            }
        });
        *lock(&self.moments)? = moments;
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let moments = lock(&self.moments)?.clone();
        let grad = grad.contiguous()?;
        let (grad_x, grad_gamma, grad_beta) = {
            let (xs, xl) = x.storage_and_layout();
            let (gs, gl) = grad.storage_and_layout();
            let (gms, gml) = gamma.storage_and_layout();
            let (bs, bl) = beta.storage_and_layout();
            let cpu = |s: &candle_core::Storage, l: &Layout, what: &str| -> Result<Vec<f32>> {
                match s {
                    candle_core::Storage::Cpu(c) => Ok(slice(c, l, what)?.to_vec()),
                    _ => candle_core::bail!("batch-norm: {what} is not on the CPU"),
                }
            };
            let (gamma, beta) = (cpu(&gms, gml, "the scale")?, cpu(&bs, bl, "the shift")?);
            let (candle_core::Storage::Cpu(xs), candle_core::Storage::Cpu(gs)) = (&*xs, &*gs) else {
                candle_core::bail!("batch-norm: the input or its gradient is not on the CPU")
            };
            let (x, dy) = (slice(xs, xl, "the input")?, slice(gs, gl, "the gradient")?);
            let (n, c, hw) = geometry(xl, &gamma, &beta)?;
            if moments.len() != c || dy.len() != x.len() {
                candle_core::bail!("batch-norm: backward pass without its forward pass's statistics")
            }
            let count = (n * hw) as f64;
            let channels: Vec<Channel> = (0..c)
                .map(|ch| Channel {
                    mean: moments[ch].mean as f32,
                    invstd: (1.0 / (moments[ch].variance + self.eps).sqrt()) as f32,
                    gamma: gamma[ch],
                    beta: beta[ch],
                    relu6: self.relu6,
                })
                .collect();
            // Per channel: the sum of the passed gradient, and of it times the normalised input.
            let sums: Vec<(f64, f64)> = (0..c)
                .into_par_iter()
                .map(|ch| {
                    let (mut g, mut gx) = (0f64, 0f64);
                    for (xp, dp) in planes(x, n, c, hw, ch).zip(planes(dy, n, c, hw, ch)) {
                        let (a, b) = channels[ch].sums(xp, dp);
                        g += a;
                        gx += b;
                    }
                    (g, gx)
                })
                .collect();
            let mut dx = vec![0f32; x.len()];
            dx.par_chunks_mut(hw).enumerate().for_each(|(plane, out)| {
                let ch = plane % c;
                let (xp, dp) = (&x[plane * hw..(plane + 1) * hw], &dy[plane * hw..(plane + 1) * hw]);
                let means = ((sums[ch].0 / count) as f32, (sums[ch].1 / count) as f32);
                channels[ch].input_gradient(xp, dp, means, out);
            });
            let grad_gamma: Vec<f32> = sums.iter().map(|s| s.1 as f32).collect();
            let grad_beta: Vec<f32> = sums.iter().map(|s| s.0 as f32).collect();
            (dx, grad_gamma, grad_beta)
        };
        let device = x.device();
        Ok((
            Some(Tensor::from_vec(grad_x, x.shape(), device)?),
            Some(Tensor::from_vec(grad_gamma, gamma.shape(), device)?),
            Some(Tensor::from_vec(grad_beta, beta.shape(), device)?),
        ))
    }
}

/// What the backward pass needs of one channel.
struct Channel {
    mean: f32,
    invstd: f32,
    gamma: f32,
    beta: f32,
    relu6: bool,
}

impl Channel {
    /// The normalised input, and the output's gradient where the clamp did not bind (else 0).
    #[inline(always)]
    fn passed(&self, x: f32, dy: f32) -> (f32, f32) {
        let xhat = (x - self.mean) * self.invstd;
        let z = xhat * self.gamma + self.beta;
        let g = if !self.relu6 || (z > 0.0 && z < 6.0) { dy } else { 0.0 };
        (xhat, g)
    }

    /// The sums over a plane of the passed gradient and of it times the normalised input, each
    /// in eight interleaved f64 partial sums added in order.
    fn sums(&self, x: &[f32], dy: &[f32]) -> (f64, f64) {
        let (mut g, mut gx) = ([0f64; 8], [0f64; 8]);
        let (xc, dc) = (x.chunks_exact(8), dy.chunks_exact(8));
        let (xt, dt) = (xc.remainder(), dc.remainder());
        for (xs, ds) in xc.zip(dc) {
            for l in 0..8 {
                let (xhat, p) = self.passed(xs[l], ds[l]);
                g[l] += f64::from(p);
                gx[l] += f64::from(p * xhat);
            }
        }
        for (l, (x, d)) in xt.iter().zip(dt).enumerate() {
            let (xhat, p) = self.passed(*x, *d);
            g[l] += f64::from(p);
            gx[l] += f64::from(p * xhat);
        }
        (g.iter().sum(), gx.iter().sum())
    }

    /// The input's gradient over a plane, given the channel's means of the passed gradient and
    /// of it times the normalised input.
    fn input_gradient(&self, x: &[f32], dy: &[f32], (g_mean, gx_mean): (f32, f32), out: &mut [f32]) {
        let k = self.gamma * self.invstd;
        for ((o, x), d) in out.iter_mut().zip(x).zip(dy) {
            let (xhat, g) = self.passed(*x, *d);
            *o = k * (g - g_mean - xhat * gx_mean);
        }
    }
}

/// Moves a running statistic towards the batch's: `running * (1 - momentum) + batch * momentum`.
struct RunningUpdate {
    batch: Vec<f32>,
    momentum: f32,
}

impl InplaceOp1 for RunningUpdate {
    fn name(&self) -> &'static str {
        "batch-norm-running-statistic"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> Result<()> {
        let Some((start, end)) = layout.contiguous_offsets() else {
            candle_core::bail!("batch-norm: a running statistic is not contiguous")
        };
        let CpuStorage::F32(values) = storage else { candle_core::bail!("batch-norm: a running statistic is not f32") };
        let running = &mut values[start..end];
        if running.len() != self.batch.len() {
            candle_core::bail!("batch-norm: {} running values for {} channels", running.len(), self.batch.len())
        }
        for (r, b) in running.iter_mut().zip(&self.batch) {
            *r = *r * (1.0 - self.momentum) + b * self.momentum;
        }
        Ok(())
    }
}

/// `bn` in training mode on `x [n, c, h, w]`, followed by ReLU6 when `relu6`: normalised by the
/// batch's statistics, whose mean and unbiased variance move the running statistics by the
/// norm's momentum, as `BatchNorm::forward_train` does.
///
/// # Errors
/// A norm without scale and shift; shapes that do not fit; tensors not f32 on the CPU.
pub fn batch_norm_train(x: &Tensor, bn: &BatchNorm, relu6: bool) -> Result<Tensor> {
    let Some((gamma, beta)) = bn.weight_and_bias() else {
        candle_core::bail!("batch-norm: training mode is built for norms with a scale and a shift")
    };
    let moments = Arc::new(Mutex::new(Vec::new()));
    let op = TrainingNorm { eps: bn.eps(), relu6, moments: Arc::clone(&moments) };
    let y = x.contiguous()?.apply_op3(gamma, beta, op)?;
    let (n, _, h, w) = x.dims4()?;
    let count = (n * h * w) as f64;
    let moments = lock(&moments)?;
    let momentum = bn.momentum() as f32;
    let mean = moments.iter().map(|m| m.mean as f32).collect();
    let variance = moments.iter().map(|m| (m.variance * count / (count - 1.0)) as f32).collect();
    bn.running_mean().inplace_op1(&RunningUpdate { batch: mean, momentum })?;
    bn.running_var().inplace_op1(&RunningUpdate { batch: variance, momentum })?;
    Ok(y)
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Var};
    use candle_nn::{BatchNormConfig, ModuleT, VarBuilder, VarMap};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    fn random(shape: &[usize], seed: u64, scale: f32, offset: f32) -> Tensor {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let values: Vec<f32> = (0..n).map(|_| offset + scale * rng.random_range(-1.0f32..1.0)).collect();
        Tensor::from_vec(values, shape, &Device::Cpu).unwrap()
    }

    /// A norm with a random scale and shift and non-trivial running statistics.
    fn norm(c: usize, momentum: f64) -> (VarMap, BatchNorm) {
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
        let bn = candle_nn::batch_norm(c, BatchNormConfig { eps: 1e-5, momentum, ..Default::default() }, vb).unwrap();
        for (name, var) in map.data().lock().unwrap().iter() {
            let seed = name.len() as u64;
            let value = if name.ends_with("var") { random(&[c], seed, 0.5, 1.0) } else { random(&[c], seed, 1.0, 0.2) };
            var.set(&value).unwrap();
        }
        (map, bn)
    }

    fn max_difference(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
    }

    /// The fused op against candle's training mode composed with its clamp: the output, the
    /// moved running statistics, and the gradients of the input, scale and shift.
    #[test]
    fn the_same_as_candles_batch_norm_in_training_mode() {
        for relu6 in [false, true] {
            let x = Var::from_tensor(&random(&[3, 5, 7, 6], 1, 4.0, 1.5)).unwrap();
            let weights = random(&[3, 5, 7, 6], 2, 1.0, 0.0);
            let (ours_map, ours_bn) = norm(5, 0.1);
            let (theirs_map, theirs_bn) = norm(5, 0.1);
            let loss = |y: &Tensor| (y * &weights).unwrap().sum_all().unwrap();
            let ours = batch_norm_train(x.as_tensor(), &ours_bn, relu6).unwrap();
            let mut theirs = theirs_bn.forward_t(x.as_tensor(), true).unwrap();
            if relu6 {
                theirs = theirs.clamp(0f32, 6f32).unwrap();
            }
            assert!(max_difference(&ours, &theirs) < 1e-5, "output");
            assert!(max_difference(ours_bn.running_mean(), theirs_bn.running_mean()) < 1e-6, "running mean");
            assert!(max_difference(ours_bn.running_var(), theirs_bn.running_var()) < 1e-5, "running variance");
            let (ours_grads, theirs_grads) = (loss(&ours).backward().unwrap(), loss(&theirs).backward().unwrap());
            let gx = |g: &candle_core::backprop::GradStore| g.get(x.as_tensor()).unwrap().clone();
            assert!(max_difference(&gx(&ours_grads), &gx(&theirs_grads)) < 1e-4, "input gradient");
            for name in ["weight", "bias"] {
                let (a, b) = (&ours_map.data().lock().unwrap()[name], &theirs_map.data().lock().unwrap()[name]);
                let (ga, gb) = (ours_grads.get(a.as_tensor()).unwrap(), theirs_grads.get(b.as_tensor()).unwrap());
                assert!(max_difference(ga, gb) < 1e-4, "{name} gradient (relu6 {relu6})");
            }
        }
    }

    #[test]
    fn the_same_bytes_at_any_thread_count() {
        let x = Var::from_tensor(&random(&[2, 16, 19, 23], 3, 3.0, 0.5)).unwrap();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let (_map, bn) = norm(16, 0.1);
                let y = batch_norm_train(x.as_tensor(), &bn, true).unwrap();
                let grads = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
                let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                (flat(&y), flat(grads.get(x.as_tensor()).unwrap()), flat(bn.running_var()))
            })
        };
        let one = run(1);
        assert!(one == run(2) && one == run(4));
    }
}

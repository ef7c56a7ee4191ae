//! The angle-robust navigator ([`super::angle_robust`]) on packed weights, with its forward and
//! backward passes written out by hand: the same network, the same loss and the same dropout
//! draws as the candle model, at the cost of its arithmetic rather than of candle's op-by-op
//! graph (a fresh buffer and a full pass over memory per op, forward and backward).
//!
//! What it does that the graph cannot:
//! - every trainable value lives in one buffer in the order of [`trainable`](super::angle_robust::trainable), its gradient in
//!   another, so AdamW is one pass ([`crate::nn::adamw::FlatAdamW`]);
//! - a frame's 1280 -> 512 projection, and its share of the token layer, are computed once per
//!   batch, however many windows the frame is in (up to six);
//! - the displacement branch is rank two: `token2 (W_d d + b_d)` is folded into a `width x 2`
//!   matrix, its gradients too, instead of two products over every token;
//! - the causal mask means only the last token reaches the heads, so the last layer computes
//!   queries, attention, its output projection and its FFN for that token alone (keys and
//!   values for all): the same values, a sixth of that work;
//! - every buffer is kept in a [`Workspace`] from step to step.
//!
//! The products run on `gemm` through [`crate::nn::dense`]; nothing here depends on the
//! thread count.

use std::ops::Range;

use candle_nn::VarMap;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::angle_robust::{Config, INPUT_MEAN, INPUT_SCALE};
use crate::nn::dense::{self, View, ViewMut};
use crate::nn::kernels::{self, PackedWeight};

/// Errors of packing a navigator's weights.
#[derive(Debug, thiserror::Error)]
pub enum HeadError {
    #[error("packed head: the variable map has no {0}")]
    Missing(String),
    #[error("packed head: {name} has {found} values, the configuration needs {want}")]
    Size { name: String, found: usize, want: usize },
    #[error("packed head: {0}")]
    Candle(#[from] candle_core::Error),
}

#[derive(Debug, Clone)]
struct LinearAt {
    w: Range<usize>,
    b: Range<usize>,
}

#[derive(Debug, Clone)]
struct NormAt {
    w: Range<usize>,
    b: Range<usize>,
}

#[derive(Debug, Clone)]
struct LayerAt {
    ln1: NormAt,
    qkv: LinearAt,
    out: LinearAt,
    ln2: NormAt,
    up: LinearAt,
    down: LinearAt,
}

#[derive(Debug, Clone)]
struct ClassesAt {
    ln: NormAt,
    ffn1: LinearAt,
    ffn2: LinearAt,
}

/// Where each variable lies in the packed buffer.
#[derive(Debug, Clone)]
struct Offsets {
    image: LinearAt,
    displacement: Option<LinearAt>,
    token: LinearAt,
    positions: Range<usize>,
    layers: Vec<LayerAt>,
    angle_ln: NormAt,
    ram: Option<LinearAt>,
    ffn1: LinearAt,
    ffn2: LinearAt,
    current: Option<ClassesAt>,
    next: Option<ClassesAt>,
    log_vars: Range<usize>,
}

/// A navigator's weights packed end to end.
#[derive(Debug, Clone)]
pub struct PackedHead {
    pub config: Config,
    /// The trainable values, variable after variable in name order.
    pub values: Vec<f32>,
    /// Name, shape and range of each trainable variable, in packing order.
    variables: Vec<(String, Vec<usize>, Range<usize>)>,
    input_mean: Vec<f32>,
    input_scale: Vec<f32>,
    at: Offsets,
}

/// A batch of windows as the head reads it.
pub struct Input<'a> {
    /// The distinct frames' backbone features, `frames x feature_dim`.
    pub features: &'a [f32],
    /// For each token (window after window: its K frames oldest first, then the end frame), the
    /// row of `features` it shows.
    pub slots: &'a [u32],
    /// `windows x tokens x 2`: each token's displacement guidance.
    pub displacements: &'a [f32],
}

impl Input<'_> {
    fn frames(&self, feature_dim: usize) -> usize {
        self.features.len() / feature_dim.max(1)
    }
}

/// What the loss compares with, per window.
pub struct Targets<'a> {
    /// `windows x 2`: (sin, cos) of the heading.
    pub angle: &'a [f32],
    pub current: &'a [u32],
    pub next: &'a [u32],
}

/// The loss of a batch: the total (task-uncertainty weighted) and the angle term.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Losses {
    pub total: f32,
    pub angle: f32,
}

/// Buffers of one pass, kept between batches.
#[derive(Default)]
pub struct Workspace {
    batch: usize,
    frames: usize,
    standard: Vec<f32>,
    image: Vec<f32>,
    token_image: Vec<f32>,
    /// The first layer's input, dropout applied, and its mask.
    x0: Vec<f32>,
    mask0: Vec<f32>,
    layers: Vec<LayerBuffers>,
    /// The last token after the last layer, `batch x width`.
    last: Vec<f32>,
    angle: HeadBuffers,
    current: HeadBuffers,
    next: HeadBuffers,
    /// `batch x 2`: the angle head's output.
    angle_out: Vec<f32>,
    current_logits: Vec<f32>,
    next_logits: Vec<f32>,
    // Backward scratch.
    d_rows: Vec<f32>,
    d_mid: Vec<f32>,
    d_h: Vec<f32>,
    d_ffn: Vec<f32>,
    d_ctx: Vec<f32>,
    d_q: Vec<f32>,
    d_kv: Vec<f32>,
    d_last: Vec<f32>,
    d_token_image: Vec<f32>,
    d_image: Vec<f32>,
}

#[derive(Default)]
struct LayerBuffers {
    /// Query tokens per window: all of them, or the last alone in the last layer.
    query_tokens: usize,
    input: Vec<f32>,
    h1: Vec<f32>,
    stats1: Vec<[f32; 2]>,
    q: Vec<f32>,
    kv: Vec<f32>,
    /// `batch x heads x query_tokens x tokens`: softmax before dropout, and dropout's mask.
    probs: Vec<f32>,
    probs_mask: Vec<f32>,
    ctx: Vec<f32>,
    out_mask: Vec<f32>,
    mid: Vec<f32>,
    h2: Vec<f32>,
    stats2: Vec<[f32; 2]>,
    up: Vec<f32>,
    cdf: Vec<f32>,
    gelu: Vec<f32>,
    ffn_mask: Vec<f32>,
    output: Vec<f32>,
}

#[derive(Default)]
struct HeadBuffers {
    normed: Vec<f32>,
    stats: Vec<[f32; 2]>,
    clamped: Vec<f32>,
    ram: Vec<f32>,
    ram_out: Vec<f32>,
    hidden: Vec<f32>,
    cdf: Vec<f32>,
    gelu: Vec<f32>,
    d_out: Vec<f32>,
    d_hidden: Vec<f32>,
    d_in: Vec<f32>,
    d_ram: Vec<f32>,
}

fn resize(buffer: &mut Vec<f32>, len: usize) {
    buffer.resize(len, 0.0);
}

fn resize_stats(buffer: &mut Vec<[f32; 2]>, len: usize) {
    buffer.resize(len, [0.0; 2]);
}

/// Dropout's multipliers for `len` values, drawn as [`super::angle_robust`]'s dropout draws
/// them (one f64 per value, in order); all ones without `rng` or with `p == 0`.
fn dropout_mask(mask: &mut Vec<f32>, len: usize, p: f64, rng: Option<&mut ChaCha8Rng>) {
    resize(mask, len);
    match rng {
        Some(rng) if p > 0.0 => {
            let keep = 1.0 - p;
            let kept = (1.0 / keep) as f32;
            for m in mask.iter_mut() {
                *m = if rng.random::<f64>() < keep { kept } else { 0.0 };
            }
        }
        _ => mask.fill(1.0),
    }
}

/// The row of query token `i` (of `query_tokens`) of window `b` among all `tokens` rows.
fn token_row(b: usize, i: usize, query_tokens: usize, tokens: usize) -> usize {
    b * tokens + tokens - query_tokens + i
}

impl PackedHead {
    /// Packs the variables of `varmap`, a navigator of `config` (as
    /// [`super::angle_robust::AngleRobust::new`] names them).
    ///
    /// # Errors
    /// A missing variable or one of another size.
    pub fn from_varmap(config: &Config, varmap: &VarMap) -> Result<PackedHead, HeadError> {
        let data = varmap.data().lock().map_err(|_| candle_core::Error::Msg("variable map lock poisoned".into()))?;
        let mut names: Vec<&String> =
            data.keys().filter(|n| n.as_str() != INPUT_MEAN && n.as_str() != INPUT_SCALE).collect();
        names.sort();
        let mut values = Vec::new();
        let mut variables = Vec::new();
        for name in names {
            let tensor = data[name].as_tensor();
            let flat = tensor.flatten_all()?.to_vec1::<f32>()?;
            let start = values.len();
            values.extend_from_slice(&flat);
            variables.push((name.clone(), tensor.dims().to_vec(), start..values.len()));
        }
        let read = |name: &str| -> Result<Vec<f32>, HeadError> {
            let var = data.get(name).ok_or_else(|| HeadError::Missing(name.into()))?;
            Ok(var.as_tensor().flatten_all()?.to_vec1::<f32>()?)
        };
        let (input_mean, input_scale) = (read(INPUT_MEAN)?, read(INPUT_SCALE)?);
        drop(data);
        let at = Offsets::new(config, &variables)?;
        for (name, values) in [(INPUT_MEAN, &input_mean), (INPUT_SCALE, &input_scale)] {
            if values.len() != config.feature_dim {
                return Err(HeadError::Size { name: name.into(), found: values.len(), want: config.feature_dim });
            }
        }
        Ok(PackedHead { config: config.clone(), values, variables, input_mean, input_scale, at })
    }

    /// Writes the packed values back into `varmap`'s variables.
    ///
    /// # Errors
    /// A variable the map no longer has; candle errors.
    pub fn write_to(&self, varmap: &VarMap) -> Result<(), HeadError> {
        let data = varmap.data().lock().map_err(|_| candle_core::Error::Msg("variable map lock poisoned".into()))?;
        for (name, shape, range) in &self.variables {
            let var = data.get(name).ok_or_else(|| HeadError::Missing(name.clone()))?;
            var.set(&candle_core::Tensor::from_slice(
                &self.values[range.clone()],
                shape.as_slice(),
                &candle_core::Device::Cpu,
            )?)?;
        }
        Ok(())
    }

    /// Each trainable variable's length, in packing order (the optimiser's slots).
    pub fn lengths(&self) -> Vec<usize> {
        self.variables.iter().map(|(_, _, r)| r.len()).collect()
    }

    /// Name and range of each trainable variable, in packing order.
    pub fn variables(&self) -> impl Iterator<Item = (&str, Range<usize>)> {
        self.variables.iter().map(|(n, _, r)| (n.as_str(), r.clone()))
    }

    fn v(&self, range: &Range<usize>) -> &[f32] {
        &self.values[range.clone()]
    }

    /// Backward of the linear layer at `at` over `rows` rows: its weight and bias gradients
    /// into `grads`, and the input's gradient into `dx` when asked.
    fn linear_backward(
        &self,
        grads: &mut [f32],
        at: &LinearAt,
        dx: Option<(&mut [f32], bool)>,
        dy: &[f32],
        x: &[f32],
        rows: usize,
    ) {
        let (dw, dbias) = split_grads(grads, at);
        dense::linear_backward(dense::LinearGrad { dw, dbias }, dx, dy, x, self.v(&at.w), rows);
    }

    /// The forward pass: fills `ws` with every activation the backward pass needs; the outputs
    /// are [`Workspace::angle`] and [`Workspace::current_logits`]. With `rng`, dropout is on,
    /// drawing its masks in the candle model's order.
    ///
    /// # Panics
    /// Inputs whose sizes do not agree with each other or the configuration: a caller's bug.
    pub fn forward(&self, ws: &mut Workspace, input: &Input<'_>, mut rng: Option<&mut ChaCha8Rng>) {
        let c = &self.config;
        let (w, t, d) = (c.width, c.tokens(), c.feature_dim);
        let batch = input.slots.len() / t;
        let frames = input.frames(d);
        assert!(input.slots.len() == batch * t && input.displacements.len() == batch * t * 2, "head: input sizes");
        assert!(input.slots.iter().all(|&s| (s as usize) < frames), "head: a slot past the frames");
        let rows = batch * t;
        ws.batch = batch;
        ws.frames = frames;

        // The frames' image projections and their share of the token layer, once per frame.
        resize(&mut ws.standard, frames * d);
        ws.standard.par_chunks_mut(d).zip(input.features.par_chunks(d)).for_each(|(s, f)| {
            for ((s, f), (m, k)) in s.iter_mut().zip(f).zip(self.input_mean.iter().zip(&self.input_scale)) {
                *s = (f - m) * k;
            }
        });
        resize(&mut ws.image, frames * w);
        dense::linear(&mut ws.image, &ws.standard, self.v(&self.at.image.w), self.v(&self.at.image.b), frames);
        let token_w = self.v(&self.at.token.w);
        let token_in = token_w.len() / w;
        resize(&mut ws.token_image, frames * w);
        dense::matmul(
            ViewMut::new(&mut ws.token_image, frames, w),
            View::new(&ws.image, frames, w),
            View::strided(token_w, w, w, token_in).t(),
            false,
        );
        // x0 = token_image[slot] + M d + (token2 b_d + b_t) + position.
        let (fold, offset) = self.displacement_fold();
        let positions = self.v(&self.at.positions);
        resize(&mut ws.x0, rows * w);
        ws.x0.par_chunks_mut(w).enumerate().for_each(|(r, x)| {
            let slot = input.slots[r] as usize;
            let image = &ws.token_image[slot * w..(slot + 1) * w];
            let position = &positions[(r % t) * w..(r % t + 1) * w];
            let (d0, d1) = (input.displacements[2 * r], input.displacements[2 * r + 1]);
            for j in 0..w {
                let moved = match &fold {
                    Some(m) => m[2 * j] * d0 + m[2 * j + 1] * d1,
                    None => 0.0,
                };
                x[j] = image[j] + moved + offset[j] + position[j];
            }
        });
        dropout_mask(&mut ws.mask0, rows * w, c.dropout, rng.as_deref_mut());
        for (x, m) in ws.x0.iter_mut().zip(&ws.mask0) {
            *x *= m;
        }

        ws.layers.resize_with(c.depth, LayerBuffers::default);
        for l in 0..c.depth {
            let query_tokens = if l + 1 == c.depth { 1 } else { t };
            let (before, from) = ws.layers.split_at_mut(l);
            let input_rows: &[f32] = if l == 0 { &ws.x0 } else { &before[l - 1].output };
            let buffers = &mut from[0];
            resize(&mut buffers.input, rows * w);
            buffers.input.copy_from_slice(&input_rows[..rows * w]);
            self.layer_forward(&self.at.layers[l], buffers, batch, query_tokens, rng.as_deref_mut());
        }
        resize(&mut ws.last, batch * w);
        match ws.layers.last() {
            Some(layer) => ws.last.copy_from_slice(&layer.output[..batch * w]),
            None => {
                for b in 0..batch {
                    ws.last[b * w..(b + 1) * w].copy_from_slice(&ws.x0[(b * t + t - 1) * w..(b * t + t) * w]);
                }
            }
        }

        // The heads, on the last token.
        let angle = &mut ws.angle;
        resize(&mut angle.normed, batch * w);
        resize_stats(&mut angle.stats, batch);
        let (ln_w, ln_b) = (self.v(&self.at.angle_ln.w), self.v(&self.at.angle_ln.b));
        dense::layer_norm(&mut angle.normed, &mut angle.stats, &ws.last, ln_w, ln_b);
        let ffn_in: &[f32] = match &self.at.ram {
            Some(ram) => {
                let inner = ram.b.len();
                angle.clamped.clear();
                angle.clamped.extend(angle.normed.iter().map(|v| v.clamp(-1.0, 1.0)));
                resize(&mut angle.ram, batch * inner);
                dense::linear(&mut angle.ram, &angle.clamped, self.v(&ram.w), self.v(&ram.b), batch);
                angle.ram_out.clear();
                angle.ram_out.extend(angle.ram.iter().map(|v| v.clamp(-1.0, 1.0)));
                &angle.ram_out
            }
            None => &angle.normed,
        };
        let hidden = self.at.ffn1.b.len();
        resize(&mut angle.hidden, batch * hidden);
        dense::linear(&mut angle.hidden, ffn_in, self.v(&self.at.ffn1.w), self.v(&self.at.ffn1.b), batch);
        resize(&mut angle.gelu, batch * hidden);
        resize(&mut angle.cdf, batch * hidden);
        dense::gelu(&mut angle.gelu, &mut angle.cdf, &angle.hidden);
        resize(&mut ws.angle_out, batch * 2);
        dense::linear(&mut ws.angle_out, &angle.gelu, self.v(&self.at.ffn2.w), self.v(&self.at.ffn2.b), batch);
        for (at, buffers, logits) in [
            (&self.at.current, &mut ws.current, &mut ws.current_logits),
            (&self.at.next, &mut ws.next, &mut ws.next_logits),
        ] {
            if let Some(at) = at {
                self.classes_forward(at, buffers, logits, &ws.last, batch);
            }
        }
    }

    /// `M = token2 W_d` (`width x 2`, row-major) and `token2 b_d + b_t`: the displacement
    /// branch folded through the token layer (`None` and `b_t` without displacement).
    fn displacement_fold(&self) -> (Option<Vec<f32>>, Vec<f32>) {
        let w = self.config.width;
        let token_w = self.v(&self.at.token.w);
        let token_b = self.v(&self.at.token.b);
        let Some(disp) = &self.at.displacement else { return (None, token_b.to_vec()) };
        let (dw, db) = (self.v(&disp.w), self.v(&disp.b));
        let mut fold = vec![0f32; 2 * w];
        let mut offset = token_b.to_vec();
        for j in 0..w {
            let row = &token_w[j * 2 * w + w..(j + 1) * 2 * w];
            let (mut m0, mut m1, mut o) = (0f32, 0f32, 0f32);
            for c in 0..w {
                m0 += row[c] * dw[2 * c];
                m1 += row[c] * dw[2 * c + 1];
                o += row[c] * db[c];
            }
            fold[2 * j] = m0;
            fold[2 * j + 1] = m1;
            offset[j] += o;
        }
        (Some(fold), offset)
    }

    fn layer_forward(
        &self,
        at: &LayerAt,
        buf: &mut LayerBuffers,
        batch: usize,
        query_tokens: usize,
        mut rng: Option<&mut ChaCha8Rng>,
    ) {
        let c = &self.config;
        let (w, t, heads, f) = (c.width, c.tokens(), c.heads, c.ffn);
        let head_dim = w / heads;
        let rows = batch * t;
        let query_rows = batch * query_tokens;
        buf.query_tokens = query_tokens;
        resize(&mut buf.h1, rows * w);
        resize_stats(&mut buf.stats1, rows);
        dense::layer_norm(&mut buf.h1, &mut buf.stats1, &buf.input, self.v(&at.ln1.w), self.v(&at.ln1.b));
        let (qkv_w, qkv_b) = (self.v(&at.qkv.w), self.v(&at.qkv.b));
        // Keys and values of every token; queries of the query tokens only.
        resize(&mut buf.kv, rows * 2 * w);
        dense::linear(&mut buf.kv, &buf.h1, &qkv_w[w * w..], &qkv_b[w..], rows);
        resize(&mut buf.q, query_rows * w);
        let (start, stride) = query_view(query_tokens, t, w);
        dense::matmul(
            ViewMut::new(&mut buf.q, query_rows, w),
            View::strided(&buf.h1[start..], query_rows, w, stride),
            View::new(&qkv_w[..w * w], w, w).t(),
            false,
        );
        dense::add_rows(&mut buf.q, &qkv_b[..w]);

        // Attention: its dropout mask is drawn for every token's row, as the candle model's.
        dropout_mask(&mut buf.probs_mask, batch * heads * t * t, c.dropout, rng.as_deref_mut());
        resize(&mut buf.probs, batch * heads * query_tokens * t);
        resize(&mut buf.ctx, query_rows * w);
        let scale = 1.0 / (head_dim as f32).sqrt();
        let (q, kv, mask) = (&buf.q, &buf.kv, &buf.probs_mask);
        buf.probs
            .par_chunks_mut(heads * query_tokens * t)
            .zip(buf.ctx.par_chunks_mut(query_tokens * w))
            .enumerate()
            .for_each(|(b, (probs, ctx))| {
                for h in 0..heads {
                    for i in 0..query_tokens {
                        let token = t - query_tokens + i;
                        let query = &q[(b * query_tokens + i) * w + h * head_dim..][..head_dim];
                        let p = &mut probs[(h * query_tokens + i) * t..][..t];
                        let mut max = f32::NEG_INFINITY;
                        for (j, p) in p.iter_mut().enumerate() {
                            if j > token {
                                *p = 0.0;
                                continue;
                            }
                            let key = &kv[(b * t + j) * 2 * w + h * head_dim..][..head_dim];
                            let s = query.iter().zip(key).map(|(a, k)| a * k).sum::<f32>() * scale;
                            *p = s;
                            max = max.max(s);
                        }
                        let mut sum = 0f32;
                        for p in p[..=token].iter_mut() {
                            *p = (*p - max).exp();
                            sum += *p;
                        }
                        for p in p[..=token].iter_mut() {
                            *p /= sum;
                        }
                        let out = &mut ctx[i * w + h * head_dim..][..head_dim];
                        out.fill(0.0);
                        let drop = &mask[((b * heads + h) * t + token) * t..][..t];
                        for j in 0..=token {
                            let weight = p[j] * drop[j];
                            let value = &kv[(b * t + j) * 2 * w + w + h * head_dim..][..head_dim];
                            for (o, v) in out.iter_mut().zip(value) {
                                *o += weight * v;
                            }
                        }
                    }
                }
            });
        // Output projection, dropout, residual.
        resize(&mut buf.mid, query_rows * w);
        dense::linear(&mut buf.mid, &buf.ctx, self.v(&at.out.w), self.v(&at.out.b), query_rows);
        dropout_mask(&mut buf.out_mask, rows * w, c.dropout, rng.as_deref_mut());
        let (input, out_mask) = (&buf.input, &buf.out_mask);
        buf.mid.par_chunks_mut(w).enumerate().for_each(|(r, mid)| {
            let row = token_row(r / query_tokens, r % query_tokens, query_tokens, t);
            let (x, m) = (&input[row * w..(row + 1) * w], &out_mask[row * w..(row + 1) * w]);
            for j in 0..w {
                mid[j] = x[j] + mid[j] * m[j];
            }
        });
        // FFN.
        resize(&mut buf.h2, query_rows * w);
        resize_stats(&mut buf.stats2, query_rows);
        dense::layer_norm(&mut buf.h2, &mut buf.stats2, &buf.mid, self.v(&at.ln2.w), self.v(&at.ln2.b));
        resize(&mut buf.up, query_rows * f);
        dense::linear(&mut buf.up, &buf.h2, self.v(&at.up.w), self.v(&at.up.b), query_rows);
        resize(&mut buf.gelu, query_rows * f);
        resize(&mut buf.cdf, query_rows * f);
        dense::gelu(&mut buf.gelu, &mut buf.cdf, &buf.up);
        resize(&mut buf.output, query_rows * w);
        dense::linear(&mut buf.output, &buf.gelu, self.v(&at.down.w), self.v(&at.down.b), query_rows);
        dropout_mask(&mut buf.ffn_mask, rows * w, c.dropout, rng);
        let (mid, ffn_mask) = (&buf.mid, &buf.ffn_mask);
        buf.output.par_chunks_mut(w).enumerate().for_each(|(r, out)| {
            let row = token_row(r / query_tokens, r % query_tokens, query_tokens, t);
            let m = &ffn_mask[row * w..(row + 1) * w];
            let x = &mid[r * w..(r + 1) * w];
            for j in 0..w {
                out[j] = x[j] + out[j] * m[j];
            }
        });
    }

    fn classes_forward(
        &self,
        at: &ClassesAt,
        buf: &mut HeadBuffers,
        logits: &mut Vec<f32>,
        last: &[f32],
        batch: usize,
    ) {
        let w = self.config.width;
        resize(&mut buf.normed, batch * w);
        resize_stats(&mut buf.stats, batch);
        dense::layer_norm(&mut buf.normed, &mut buf.stats, last, self.v(&at.ln.w), self.v(&at.ln.b));
        let hidden = at.ffn1.b.len();
        resize(&mut buf.hidden, batch * hidden);
        dense::linear(&mut buf.hidden, &buf.normed, self.v(&at.ffn1.w), self.v(&at.ffn1.b), batch);
        resize(&mut buf.gelu, batch * hidden);
        resize(&mut buf.cdf, batch * hidden);
        dense::gelu(&mut buf.gelu, &mut buf.cdf, &buf.hidden);
        resize(logits, batch * at.ffn2.b.len());
        dense::linear(logits, &buf.gelu, self.v(&at.ffn2.w), self.v(&at.ffn2.b), batch);
    }

    /// The loss of the last [`PackedHead::forward`] against `targets`, and the gradient of every
    /// trainable value into `grads` (overwritten; packed as [`PackedHead::values`]).
    ///
    /// # Panics
    /// Targets or a gradient buffer of another size than the forward pass's batch: a caller's
    /// bug.
    pub fn backward(&self, ws: &mut Workspace, input: &Input<'_>, targets: &Targets<'_>, grads: &mut [f32]) -> Losses {
        let c = &self.config;
        let (w, t) = (c.width, c.tokens());
        let batch = ws.batch;
        assert!(grads.len() == self.values.len(), "head: a gradient buffer of another size");
        assert!(
            targets.angle.len() == 2 * batch && targets.current.len() == batch && targets.next.len() == batch,
            "head: targets of another batch"
        );
        grads.fill(0.0);
        let log_vars = self.v(&self.at.log_vars).to_vec();
        let n = batch as f32;

        // Losses and the gradient at each head's output.
        let mut angle_loss = 0f32;
        let d_angle = &mut ws.angle.d_out;
        resize(d_angle, batch * 2);
        let weight_angle = (-log_vars[0]).exp();
        for b in 0..batch {
            let mut sum = 0f32;
            for j in 0..2 {
                let diff = ws.angle_out[2 * b + j] - targets.angle[2 * b + j];
                sum += diff * diff;
                d_angle[2 * b + j] = weight_angle * 2.0 * diff / n;
            }
            angle_loss += sum;
        }
        angle_loss /= n;
        let mut total = weight_angle * angle_loss + log_vars[0];
        grads[self.at.log_vars.start] = 1.0 - weight_angle * angle_loss;
        for (k, at, logits, target, buffers) in [
            (1, &self.at.current, &ws.current_logits, targets.current, &mut ws.current),
            (2, &self.at.next, &ws.next_logits, targets.next, &mut ws.next),
        ] {
            let Some(at) = at else { continue };
            let classes = at.ffn2.b.len();
            let weight = (-log_vars[k]).exp();
            resize(&mut buffers.d_out, batch * classes);
            let mut loss = 0f32;
            for b in 0..batch {
                let row = &logits[b * classes..(b + 1) * classes];
                let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let sum: f32 = row.iter().map(|v| (v - max).exp()).sum();
                let target = target[b] as usize;
                loss += sum.ln() + max - row[target];
                let d = &mut buffers.d_out[b * classes..(b + 1) * classes];
                for (j, d) in d.iter_mut().enumerate() {
                    let p = (row[j] - max).exp() / sum;
                    *d = weight * (p - if j == target { 1.0 } else { 0.0 }) / n;
                }
            }
            loss /= n;
            total += weight * loss + log_vars[k];
            grads[self.at.log_vars.start + k] = 1.0 - weight * loss;
        }

        // The heads back to the last token.
        resize(&mut ws.d_last, batch * w);
        self.angle_backward(&mut ws.angle, &ws.last, grads, &mut ws.d_last, batch);
        for (at, buffers) in [(&self.at.current, &mut ws.current), (&self.at.next, &mut ws.next)] {
            if let Some(at) = at {
                self.classes_backward(at, buffers, &ws.last, grads, &mut ws.d_last, batch);
            }
        }

        // The layers, top down; d_rows holds the gradient at the current layer's output.
        let rows = batch * t;
        resize(&mut ws.d_rows, rows * w);
        ws.d_rows[..batch * w].copy_from_slice(&ws.d_last);
        for l in (0..c.depth).rev() {
            self.layer_backward(
                &self.at.layers[l],
                &ws.layers[l],
                batch,
                grads,
                WorkBuffers {
                    d_rows: &mut ws.d_rows,
                    d_mid: &mut ws.d_mid,
                    d_h: &mut ws.d_h,
                    d_ffn: &mut ws.d_ffn,
                    d_ctx: &mut ws.d_ctx,
                    d_q: &mut ws.d_q,
                    d_kv: &mut ws.d_kv,
                },
            );
        }
        if c.depth == 0 {
            // Only the last token had a gradient.
            let mut full = vec![0f32; rows * w];
            for b in 0..batch {
                full[(b * t + t - 1) * w..(b * t + t) * w].copy_from_slice(&ws.d_last[b * w..(b + 1) * w]);
            }
            ws.d_rows = full;
        }
        self.embedding_backward(ws, input, grads);
        Losses { total, angle: angle_loss }
    }

    fn angle_backward(&self, buf: &mut HeadBuffers, last: &[f32], grads: &mut [f32], d_last: &mut [f32], batch: usize) {
        let w = self.config.width;
        let hidden = self.at.ffn1.b.len();
        let ffn_in_width = self.v(&self.at.ffn1.w).len() / hidden;
        resize(&mut buf.d_hidden, batch * hidden);
        let ffn_in: &[f32] = if self.at.ram.is_some() { &buf.ram_out } else { &buf.normed };
        self.linear_backward(grads, &self.at.ffn2, Some((&mut buf.d_hidden, false)), &buf.d_out, &buf.gelu, batch);
        dense::gelu_backward(&mut buf.d_hidden, &buf.hidden, &buf.cdf);
        resize(&mut buf.d_in, batch * ffn_in_width);
        self.linear_backward(grads, &self.at.ffn1, Some((&mut buf.d_in, false)), &buf.d_hidden, ffn_in, batch);
        if let Some(ram) = &self.at.ram {
            // clamp(-1, 1) passes the gradient inside, none outside, half at the bounds (as
            // candle's maximum and minimum split a tie).
            for (d, &v) in buf.d_in.iter_mut().zip(&buf.ram) {
                *d *= clamp_slope(v);
            }
            resize(&mut buf.d_ram, batch * w);
            self.linear_backward(grads, ram, Some((&mut buf.d_ram, false)), &buf.d_in, &buf.clamped, batch);
            for (d, &v) in buf.d_ram.iter_mut().zip(&buf.normed) {
                *d *= clamp_slope(v);
            }
            std::mem::swap(&mut buf.d_in, &mut buf.d_ram);
        }
        let gamma = self.v(&self.at.angle_ln.w);
        let (dg, db) = split_norm_grads(grads, &self.at.angle_ln);
        dense::layer_norm_backward(d_last, false, dg, db, &buf.d_in, last, &buf.stats, gamma);
    }

    fn classes_backward(
        &self,
        at: &ClassesAt,
        buf: &mut HeadBuffers,
        last: &[f32],
        grads: &mut [f32],
        d_last: &mut [f32],
        batch: usize,
    ) {
        let w = self.config.width;
        let hidden = at.ffn1.b.len();
        resize(&mut buf.d_hidden, batch * hidden);
        self.linear_backward(grads, &at.ffn2, Some((&mut buf.d_hidden, false)), &buf.d_out, &buf.gelu, batch);
        dense::gelu_backward(&mut buf.d_hidden, &buf.hidden, &buf.cdf);
        resize(&mut buf.d_in, batch * w);
        self.linear_backward(grads, &at.ffn1, Some((&mut buf.d_in, false)), &buf.d_hidden, &buf.normed, batch);
        let gamma = self.v(&at.ln.w);
        let (dg, db) = split_norm_grads(grads, &at.ln);
        dense::layer_norm_backward(d_last, true, dg, db, &buf.d_in, last, &buf.stats, gamma);
    }

    fn layer_backward(&self, at: &LayerAt, buf: &LayerBuffers, batch: usize, grads: &mut [f32], s: WorkBuffers<'_>) {
        let c = &self.config;
        let (w, t, heads, f) = (c.width, c.tokens(), c.heads, c.ffn);
        let head_dim = w / heads;
        let query_tokens = buf.query_tokens;
        let rows = batch * t;
        let query_rows = batch * query_tokens;
        let values = &self.values;

        // FFN: output = mid + mask * (gelu(up(ln2(mid))) W_down + b).
        resize(s.d_mid, query_rows * w);
        s.d_mid.copy_from_slice(&s.d_rows[..query_rows * w]);
        mask_query_rows(&mut s.d_rows[..query_rows * w], &buf.ffn_mask, query_tokens, t, w);
        resize(s.d_ffn, query_rows * f);
        self.linear_backward(
            grads,
            &at.down,
            Some((s.d_ffn, false)),
            &s.d_rows[..query_rows * w],
            &buf.gelu,
            query_rows,
        );
        dense::gelu_backward(s.d_ffn, &buf.up, &buf.cdf);
        resize(s.d_h, rows * w);
        self.linear_backward(grads, &at.up, Some((&mut s.d_h[..query_rows * w], false)), s.d_ffn, &buf.h2, query_rows);
        {
            let (dg, db) = split_norm_grads(grads, &at.ln2);
            dense::layer_norm_backward(
                s.d_mid,
                true,
                dg,
                db,
                &s.d_h[..query_rows * w],
                &buf.mid,
                &buf.stats2,
                &values[at.ln2.w.clone()],
            );
        }

        // Attention: mid = input + mask * (ctx W_out + b).
        let d_o = &mut s.d_rows[..query_rows * w];
        d_o.copy_from_slice(s.d_mid);
        mask_query_rows(d_o, &buf.out_mask, query_tokens, t, w);
        resize(s.d_ctx, query_rows * w);
        self.linear_backward(grads, &at.out, Some((s.d_ctx, false)), &s.d_rows[..query_rows * w], &buf.ctx, query_rows);
        resize(s.d_q, query_rows * w);
        resize(s.d_kv, rows * 2 * w);
        let scale = 1.0 / (head_dim as f32).sqrt();
        let (d_ctx, q, kv, probs, mask) = (&*s.d_ctx, &buf.q, &buf.kv, &buf.probs, &buf.probs_mask);
        s.d_q.par_chunks_mut(query_tokens * w).zip(s.d_kv.par_chunks_mut(t * 2 * w)).enumerate().for_each(
            |(b, (d_q, d_kv))| {
                d_kv.fill(0.0);
                let mut d_p = vec![0f32; t];
                for h in 0..heads {
                    for i in 0..query_tokens {
                        let token = t - query_tokens + i;
                        let p = &probs[((b * heads + h) * query_tokens + i) * t..][..t];
                        let drop = &mask[((b * heads + h) * t + token) * t..][..t];
                        let dc = &d_ctx[(b * query_tokens + i) * w + h * head_dim..][..head_dim];
                        let mut weighted = 0f32;
                        for j in 0..=token {
                            let value = &kv[(b * t + j) * 2 * w + w + h * head_dim..][..head_dim];
                            let d_pd: f32 = dc.iter().zip(value).map(|(a, v)| a * v).sum();
                            let d_value = &mut d_kv[j * 2 * w + w + h * head_dim..][..head_dim];
                            let pd = p[j] * drop[j];
                            for (dv, a) in d_value.iter_mut().zip(dc) {
                                *dv += pd * a;
                            }
                            d_p[j] = d_pd * drop[j];
                            weighted += p[j] * d_p[j];
                        }
                        let query = &q[(b * query_tokens + i) * w + h * head_dim..][..head_dim];
                        let d_query = &mut d_q[i * w + h * head_dim..][..head_dim];
                        d_query.fill(0.0);
                        for j in 0..=token {
                            let d_s = p[j] * (d_p[j] - weighted) * scale;
                            let key = &kv[(b * t + j) * 2 * w + h * head_dim..][..head_dim];
                            for (dq, k) in d_query.iter_mut().zip(key) {
                                *dq += d_s * k;
                            }
                            let d_key = &mut d_kv[j * 2 * w + h * head_dim..][..head_dim];
                            for (dk, a) in d_key.iter_mut().zip(query) {
                                *dk += d_s * a;
                            }
                        }
                    }
                }
            },
        );
        // qkv = ln1(input) W_qkv^T + b, queries of the query rows only.
        let qkv_w = at.qkv.w.clone();
        let (start, stride) = query_view(query_tokens, t, w);
        {
            let (dw, db) = split_grads(grads, &at.qkv);
            let (dw_q, dw_kv) = dw.split_at_mut(w * w);
            let (db_q, db_kv) = db.split_at_mut(w);
            dense::matmul(
                ViewMut::new(dw_q, w, w),
                View::new(s.d_q, query_rows, w).t(),
                View::strided(&buf.h1[start..], query_rows, w, stride),
                false,
            );
            dense::column_sums(db_q, s.d_q, query_rows);
            dense::linear_backward(
                dense::LinearGrad { dw: dw_kv, dbias: db_kv },
                Some((s.d_h, false)),
                s.d_kv,
                &buf.h1,
                &values[qkv_w.start + w * w..qkv_w.end],
                rows,
            );
        }
        dense::matmul(
            ViewMut::strided(&mut s.d_h[start..], query_rows, w, stride),
            View::new(s.d_q, query_rows, w),
            View::new(&values[qkv_w.start..qkv_w.start + w * w], w, w),
            true,
        );
        // d input = residual (d_mid on the query rows) + ln1's backward.
        let d_input = &mut s.d_rows[..rows * w];
        {
            let (dg, db) = split_norm_grads(grads, &at.ln1);
            dense::layer_norm_backward(
                d_input,
                false,
                dg,
                db,
                s.d_h,
                &buf.input,
                &buf.stats1,
                &values[at.ln1.w.clone()],
            );
        }
        let d_mid = &*s.d_mid;
        d_input.par_chunks_mut(t * w).enumerate().for_each(|(b, d)| {
            for i in 0..query_tokens {
                let token = t - query_tokens + i;
                for (d, m) in d[token * w..(token + 1) * w].iter_mut().zip(&d_mid[(b * query_tokens + i) * w..][..w]) {
                    *d += m;
                }
            }
        });
    }

    /// From the gradient at the first layer's input (in `ws.d_rows`) to the positions, the token
    /// layer, the displacement and image projections.
    fn embedding_backward(&self, ws: &mut Workspace, input: &Input<'_>, grads: &mut [f32]) {
        let c = &self.config;
        let (w, t, d) = (c.width, c.tokens(), c.feature_dim);
        let (batch, frames) = (ws.batch, ws.frames);
        let rows = batch * t;
        let dx0 = &mut ws.d_rows[..rows * w];
        for (v, m) in dx0.iter_mut().zip(&ws.mask0) {
            *v *= m;
        }
        let dx0 = &*dx0;
        // Positions: a sum over windows; the token bias: over every row.
        {
            let dp = &mut grads[self.at.positions.clone()];
            for b in 0..batch {
                for (g, v) in dp.iter_mut().zip(&dx0[b * t * w..(b + 1) * t * w]) {
                    *g += v;
                }
            }
        }
        let mut g_sum = vec![0f32; w];
        dense::column_sums(&mut g_sum, dx0, rows);
        grads[self.at.token.b.clone()].copy_from_slice(&g_sum);
        let token_w = self.v(&self.at.token.w);
        let token_in = token_w.len() / w;
        if let Some(disp) = &self.at.displacement {
            // G = sum_r dx0[r] d[r]^T (width x 2), in fixed blocks of rows.
            let mut g_moves = vec![0f32; 2 * w];
            let blocks: Vec<Vec<f32>> = dx0
                .par_chunks(64 * w)
                .enumerate()
                .map(|(k, block)| {
                    let mut g = vec![0f32; 2 * w];
                    for (i, row) in block.chunks_exact(w).enumerate() {
                        let r = k * 64 + i;
                        let (d0, d1) = (input.displacements[2 * r], input.displacements[2 * r + 1]);
                        for j in 0..w {
                            g[2 * j] += row[j] * d0;
                            g[2 * j + 1] += row[j] * d1;
                        }
                    }
                    g
                })
                .collect();
            for block in blocks {
                for (a, b) in g_moves.iter_mut().zip(block) {
                    *a += b;
                }
            }
            let (dw, db) = (self.v(&disp.w).to_vec(), self.v(&disp.b).to_vec());
            // token2 gradient: G W_d^T + g b_d^T.
            {
                let token_grad = &mut grads[self.at.token.w.clone()];
                for j in 0..w {
                    let row = &mut token_grad[j * token_in + w..(j + 1) * token_in];
                    for cc in 0..w {
                        row[cc] = g_moves[2 * j] * dw[2 * cc] + g_moves[2 * j + 1] * dw[2 * cc + 1] + g_sum[j] * db[cc];
                    }
                }
            }
            // W_d gradient: token2^T G; b_d: token2^T g.
            let (mut gw, mut gb) = (vec![0f32; 2 * w], vec![0f32; w]);
            for j in 0..w {
                let row = &token_w[j * token_in + w..(j + 1) * token_in];
                for cc in 0..w {
                    gw[2 * cc] += row[cc] * g_moves[2 * j];
                    gw[2 * cc + 1] += row[cc] * g_moves[2 * j + 1];
                    gb[cc] += row[cc] * g_sum[j];
                }
            }
            grads[disp.w.clone()].copy_from_slice(&gw);
            grads[disp.b.clone()].copy_from_slice(&gb);
        }
        // The image side: each frame's gradient summed over the tokens that show it, in order.
        resize(&mut ws.d_token_image, frames * w);
        ws.d_token_image.fill(0.0);
        for (r, &slot) in input.slots.iter().enumerate() {
            let slot = slot as usize;
            for (a, b) in ws.d_token_image[slot * w..(slot + 1) * w].iter_mut().zip(&dx0[r * w..(r + 1) * w]) {
                *a += b;
            }
        }
        {
            let token_grad = &mut grads[self.at.token.w.clone()];
            dense::matmul(
                ViewMut::strided(token_grad, w, w, token_in),
                View::new(&ws.d_token_image, frames, w).t(),
                View::new(&ws.image, frames, w),
                false,
            );
        }
        resize(&mut ws.d_image, frames * w);
        dense::matmul(
            ViewMut::new(&mut ws.d_image, frames, w),
            View::new(&ws.d_token_image, frames, w),
            View::strided(token_w, w, w, token_in),
            false,
        );
        self.linear_backward(grads, &self.at.image, None, &ws.d_image, &ws.standard, frames);
        debug_assert_eq!(ws.standard.len(), frames * d);
    }
}

/// Scratch of one layer's backward pass.
struct WorkBuffers<'a> {
    d_rows: &'a mut Vec<f32>,
    d_mid: &'a mut Vec<f32>,
    d_h: &'a mut Vec<f32>,
    d_ffn: &'a mut Vec<f32>,
    d_ctx: &'a mut Vec<f32>,
    d_q: &'a mut Vec<f32>,
    d_kv: &'a mut Vec<f32>,
}

/// Multiplies each query row of `d` (`query_tokens` per window of `tokens`) by the dropout
/// mask of its token's row.
fn mask_query_rows(d: &mut [f32], mask: &[f32], query_tokens: usize, tokens: usize, width: usize) {
    d.par_chunks_mut(width).enumerate().for_each(|(r, d)| {
        let row = token_row(r / query_tokens, r % query_tokens, query_tokens, tokens);
        for (d, m) in d.iter_mut().zip(&mask[row * width..(row + 1) * width]) {
            *d *= m;
        }
    });
}

/// Where the query rows start in a `rows x width` buffer and how far apart they are.
fn query_view(query_tokens: usize, tokens: usize, width: usize) -> (usize, usize) {
    if query_tokens == tokens {
        (0, width)
    } else {
        ((tokens - 1) * width, tokens * width)
    }
}

fn clamp_slope(v: f32) -> f32 {
    if v > -1.0 && v < 1.0 {
        1.0
    } else if v == -1.0 || v == 1.0 {
        0.5
    } else {
        0.0
    }
}

fn grads_at(grads: &mut [f32], w: Range<usize>, b: Range<usize>) -> (&mut [f32], &mut [f32]) {
    // Weights and bias are distinct variables; either may come first in the packing.
    if w.start < b.start {
        let (low, high) = grads.split_at_mut(b.start);
        (&mut low[w], &mut high[..b.len()])
    } else {
        let (low, high) = grads.split_at_mut(w.start);
        (&mut high[..w.len()], &mut low[b])
    }
}

fn split_grads<'a>(grads: &'a mut [f32], at: &LinearAt) -> (&'a mut [f32], &'a mut [f32]) {
    grads_at(grads, at.w.clone(), at.b.clone())
}

fn split_norm_grads<'a>(grads: &'a mut [f32], at: &NormAt) -> (&'a mut [f32], &'a mut [f32]) {
    grads_at(grads, at.w.clone(), at.b.clone())
}

impl Workspace {
    /// `windows x 2`: the angle head's (sin, cos) of the last forward pass.
    pub fn angle(&self) -> &[f32] {
        &self.angle_out
    }

    /// `windows x classes`: the current-position logits of the last forward pass (empty without
    /// that head).
    pub fn current_logits(&self) -> &[f32] {
        &self.current_logits
    }
}

impl Offsets {
    fn new(config: &Config, variables: &[(String, Vec<usize>, Range<usize>)]) -> Result<Offsets, HeadError> {
        let find = |name: &str, want: usize| -> Result<Range<usize>, HeadError> {
            let (_, _, range) =
                variables.iter().find(|(n, _, _)| n == name).ok_or_else(|| HeadError::Missing(name.into()))?;
            if range.len() != want {
                return Err(HeadError::Size { name: name.into(), found: range.len(), want });
            }
            Ok(range.clone())
        };
        let has = |name: &str| variables.iter().any(|(n, _, _)| n == name);
        let linear = |name: &str, inputs: usize, outputs: usize| -> Result<LinearAt, HeadError> {
            Ok(LinearAt {
                w: find(&format!("{name}.weight"), inputs * outputs)?,
                b: find(&format!("{name}.bias"), outputs)?,
            })
        };
        let norm = |name: &str| -> Result<NormAt, HeadError> {
            Ok(NormAt {
                w: find(&format!("{name}.weight"), config.width)?,
                b: find(&format!("{name}.bias"), config.width)?,
            })
        };
        let w = config.width;
        let displacement =
            if has("displacement_proj.weight") { Some(linear("displacement_proj", 2, w)?) } else { None };
        let token_in = if displacement.is_some() { 2 * w } else { w };
        let layers = (0..config.depth)
            .map(|i| {
                let p = format!("layers.{i}");
                Ok(LayerAt {
                    ln1: norm(&format!("{p}.ln1"))?,
                    qkv: linear(&format!("{p}.qkv"), w, 3 * w)?,
                    out: linear(&format!("{p}.out"), w, w)?,
                    ln2: norm(&format!("{p}.ln2"))?,
                    up: linear(&format!("{p}.up"), w, config.ffn)?,
                    down: linear(&format!("{p}.down"), config.ffn, w)?,
                })
            })
            .collect::<Result<Vec<_>, HeadError>>()?;
        let ram = if has("angle.ram.weight") { Some(linear("angle.ram", w, 256)?) } else { None };
        let ffn_in = if ram.is_some() { 256 } else { w };
        let classes = |name: &str| -> Result<Option<ClassesAt>, HeadError> {
            if !has(&format!("{name}.ln.weight")) {
                return Ok(None);
            }
            Ok(Some(ClassesAt {
                ln: norm(&format!("{name}.ln"))?,
                ffn1: linear(&format!("{name}.ffn1"), w, w)?,
                ffn2: linear(&format!("{name}.ffn2"), w, config.classes)?,
            }))
        };
        Ok(Offsets {
            image: linear("image_proj", config.feature_dim, w)?,
            displacement,
            token: linear("token", token_in, w)?,
            positions: find("positions", config.tokens() * w)?,
            layers,
            angle_ln: norm("angle.ln")?,
            ram,
            ffn1: linear("angle.ffn1", ffn_in, 256)?,
            ffn2: linear("angle.ffn2", 256, 2)?,
            current: classes("current")?,
            next: classes("next")?,
            log_vars: find("log_vars", 3)?,
        })
    }
}

/// A linear layer on weights packed for [`kernels::linear_rows`].
#[derive(Debug, Clone)]
struct FlyingLinear {
    weight: PackedWeight,
    bias: Vec<f32>,
}

impl FlyingLinear {
    /// From weights as PyTorch stores them (`outputs x inputs`, rows `stride` apart).
    fn new(w: &[f32], bias: &[f32], inputs: usize, stride: usize) -> FlyingLinear {
        let outputs = bias.len();
        let mut transposed = vec![0f32; inputs * outputs];
        for j in 0..outputs {
            for p in 0..inputs {
                transposed[p * outputs + j] = w[j * stride + p];
            }
        }
        FlyingLinear { weight: PackedWeight::new(&transposed, inputs, outputs), bias: bias.to_vec() }
    }

    fn apply(&self, x: &[f32], rows: usize) -> Vec<f32> {
        kernels::linear_rows(x, rows, &self.weight, &self.bias)
    }
}

#[derive(Debug, Clone)]
struct FlyingLayer {
    ln1: (Vec<f32>, Vec<f32>),
    q: FlyingLinear,
    kv: FlyingLinear,
    out: FlyingLinear,
    ln2: (Vec<f32>, Vec<f32>),
    up: FlyingLinear,
    down: FlyingLinear,
}

/// The navigator for flights: the packed head's weights packed once more for
/// [`crate::nn::kernels`]' products, whose every output value is one fixed chain of
/// multiply-adds. A window's heading therefore has the same bytes whichever other windows share
/// its call (the steps of other flights) and at any thread count. A flight keeps each frame's
/// share of the first layer's tokens ([`FlyingHead::frame_parts`]), so a step projects its new
/// frame alone.
#[derive(Debug, Clone)]
pub struct FlyingHead {
    pub config: Config,
    input_mean: Vec<f32>,
    input_scale: Vec<f32>,
    image: FlyingLinear,
    token_image: FlyingLinear,
    fold: Option<Vec<f32>>,
    offset: Vec<f32>,
    positions: Vec<f32>,
    layers: Vec<FlyingLayer>,
    angle_ln: (Vec<f32>, Vec<f32>),
    ram: Option<FlyingLinear>,
    ffn1: FlyingLinear,
    ffn2: FlyingLinear,
}

impl PackedHead {
    /// The same weights for flights.
    pub fn flying(&self) -> FlyingHead {
        let c = &self.config;
        let w = c.width;
        let linear = |at: &LinearAt| {
            let bias = self.v(&at.b);
            let inputs = self.v(&at.w).len() / bias.len();
            FlyingLinear::new(self.v(&at.w), bias, inputs, inputs)
        };
        let norm = |at: &NormAt| (self.v(&at.w).to_vec(), self.v(&at.b).to_vec());
        let token_in = self.v(&self.at.token.w).len() / w;
        let (fold, offset) = self.displacement_fold();
        FlyingHead {
            config: c.clone(),
            input_mean: self.input_mean.clone(),
            input_scale: self.input_scale.clone(),
            image: linear(&self.at.image),
            token_image: FlyingLinear::new(self.v(&self.at.token.w), &vec![0.0; w], w, token_in),
            fold,
            offset,
            positions: self.v(&self.at.positions).to_vec(),
            layers: self
                .at
                .layers
                .iter()
                .map(|at| {
                    let (qkv_w, qkv_b) = (self.v(&at.qkv.w), self.v(&at.qkv.b));
                    FlyingLayer {
                        ln1: norm(&at.ln1),
                        q: FlyingLinear::new(&qkv_w[..w * w], &qkv_b[..w], w, w),
                        kv: FlyingLinear::new(&qkv_w[w * w..], &qkv_b[w..], w, w),
                        out: linear(&at.out),
                        ln2: norm(&at.ln2),
                        up: linear(&at.up),
                        down: linear(&at.down),
                    }
                })
                .collect(),
            angle_ln: norm(&self.at.angle_ln),
            ram: self.at.ram.as_ref().map(linear),
            ffn1: linear(&self.at.ffn1),
            ffn2: linear(&self.at.ffn2),
        }
    }
}

impl FlyingHead {
    /// Each frame's share of the first layer's tokens: its features (`frames x feature_dim`)
    /// standardised, projected, and through the image half of the token layer
    /// (`frames x width`).
    pub fn frame_parts(&self, features: &[f32]) -> Vec<f32> {
        let d = self.config.feature_dim;
        let frames = features.len() / d.max(1);
        let standard: Vec<f32> = features
            .chunks_exact(d)
            .flat_map(|f| f.iter().zip(&self.input_mean).zip(&self.input_scale).map(|((f, m), k)| (f - m) * k))
            .collect();
        let image = self.image.apply(&standard, frames);
        self.token_image.apply(&image, frames)
    }

    /// The (sin, cos) the angle head gives each window (`windows x 2`): `parts` holds each
    /// token's frame part (`windows x tokens x width`: the K frames oldest first, then the end
    /// frame), `displacements` its guidance (`windows x tokens x 2`).
    ///
    /// # Panics
    /// Inputs of other sizes than the configuration's: a caller's bug.
    pub fn angles(&self, parts: &[f32], displacements: &[f32]) -> Vec<f32> {
        let c = &self.config;
        let (w, t, heads) = (c.width, c.tokens(), c.heads);
        let rows = parts.len() / w;
        let windows = rows / t;
        assert!(rows == windows * t && displacements.len() == rows * 2, "flying head: input sizes");
        let head_dim = w / heads;
        let scale = 1.0 / (head_dim as f32).sqrt();
        let mut x: Vec<f32> = parts.to_vec();
        for (r, row) in x.chunks_exact_mut(w).enumerate() {
            let position = &self.positions[(r % t) * w..(r % t + 1) * w];
            let (d0, d1) = (displacements[2 * r], displacements[2 * r + 1]);
            for j in 0..w {
                let moved = self.fold.as_ref().map_or(0.0, |m| m[2 * j] * d0 + m[2 * j + 1] * d1);
                row[j] += moved + self.offset[j] + position[j];
            }
        }
        for (l, layer) in self.layers.iter().enumerate() {
            let query_tokens = if l + 1 == self.layers.len() { 1 } else { t };
            let query_rows = windows * query_tokens;
            let mut h1 = vec![0f32; rows * w];
            let mut stats = vec![[0f32; 2]; rows];
            dense::layer_norm(&mut h1, &mut stats, &x, &layer.ln1.0, &layer.ln1.1);
            let kv = layer.kv.apply(&h1, rows);
            let query_of = |r: usize| token_row(r / query_tokens, r % query_tokens, query_tokens, t);
            let h1_query: Vec<f32> =
                (0..query_rows).flat_map(|r| h1[query_of(r) * w..(query_of(r) + 1) * w].to_vec()).collect();
            let q = layer.q.apply(&h1_query, query_rows);
            let mut ctx = vec![0f32; query_rows * w];
            ctx.par_chunks_mut(query_tokens * w).enumerate().for_each(|(b, ctx)| {
                let mut p = vec![0f32; t];
                for h in 0..heads {
                    for i in 0..query_tokens {
                        let token = t - query_tokens + i;
                        let query = &q[(b * query_tokens + i) * w + h * head_dim..][..head_dim];
                        let mut max = f32::NEG_INFINITY;
                        for (j, p) in p.iter_mut().enumerate().take(token + 1) {
                            let key = &kv[(b * t + j) * 2 * w + h * head_dim..][..head_dim];
                            *p = query.iter().zip(key).map(|(a, k)| a * k).sum::<f32>() * scale;
                            max = max.max(*p);
                        }
                        let mut sum = 0f32;
                        for p in p[..=token].iter_mut() {
                            *p = (*p - max).exp();
                            sum += *p;
                        }
                        let out = &mut ctx[i * w + h * head_dim..][..head_dim];
                        for (j, p) in p[..=token].iter().enumerate() {
                            let weight = p / sum;
                            let value = &kv[(b * t + j) * 2 * w + w + h * head_dim..][..head_dim];
                            for (o, v) in out.iter_mut().zip(value) {
                                *o += weight * v;
                            }
                        }
                    }
                }
            });
            let mut mid = layer.out.apply(&ctx, query_rows);
            for (r, row) in mid.chunks_exact_mut(w).enumerate() {
                for (m, v) in row.iter_mut().zip(&x[query_of(r) * w..(query_of(r) + 1) * w]) {
                    *m += v;
                }
            }
            let mut h2 = vec![0f32; query_rows * w];
            let mut stats2 = vec![[0f32; 2]; query_rows];
            dense::layer_norm(&mut h2, &mut stats2, &mid, &layer.ln2.0, &layer.ln2.1);
            let up = layer.up.apply(&h2, query_rows);
            let (mut activated, mut cdf) = (vec![0f32; up.len()], vec![0f32; up.len()]);
            dense::gelu(&mut activated, &mut cdf, &up);
            let mut next = layer.down.apply(&activated, query_rows);
            for (n, m) in next.iter_mut().zip(&mid) {
                *n += m;
            }
            x = next;
        }
        if self.layers.is_empty() {
            x = (0..windows).flat_map(|b| x[(b * t + t - 1) * w..(b * t + t) * w].to_vec()).collect();
        }
        let mut a = vec![0f32; windows * w];
        let mut stats = vec![[0f32; 2]; windows];
        dense::layer_norm(&mut a, &mut stats, &x, &self.angle_ln.0, &self.angle_ln.1);
        if let Some(ram) = &self.ram {
            let clamped: Vec<f32> = a.iter().map(|v| v.clamp(-1.0, 1.0)).collect();
            a = ram.apply(&clamped, windows).into_iter().map(|v| v.clamp(-1.0, 1.0)).collect();
        }
        let hidden = self.ffn1.apply(&a, windows);
        let (mut activated, mut cdf) = (vec![0f32; hidden.len()], vec![0f32; hidden.len()]);
        dense::gelu(&mut activated, &mut cdf, &hidden);
        self.ffn2.apply(&activated, windows)
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};
    use rand::SeedableRng;

    use super::super::angle_robust::{fresh, trainable, Variant};
    use super::*;

    fn config(variant: Variant) -> Config {
        Config { variant, frames: 3, feature_dim: 12, width: 16, depth: 2, heads: 4, ffn: 24, dropout: 0.2, classes: 5 }
    }

    /// Values in [-1, 1) from a seed.
    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
    }

    struct Case {
        features: Vec<f32>,
        slots: Vec<u32>,
        displacements: Vec<f32>,
        angle: Vec<f32>,
        current: Vec<u32>,
        next: Vec<u32>,
    }

    /// Five windows over seven frames: frames shared between windows, as in a batch of
    /// consecutive windows of one route.
    fn case(c: &Config) -> Case {
        let (batch, t) = (5, c.tokens());
        let slots: Vec<u32> =
            (0..batch).flat_map(|b| (0..t).map(move |j| if j + 1 == t { 6 } else { ((b + j) % 6) as u32 })).collect();
        Case {
            features: values(7 * c.feature_dim, 1).iter().map(|v| 3.0 * v + 1.0).collect(),
            slots,
            displacements: values(batch * t * 2, 2),
            angle: values(batch * 2, 3),
            current: vec![0, 4, 2, 2, 1],
            next: vec![1, 0, 3, 4, 4],
        }
    }

    /// Runs both implementations on one batch with dropout drawn from the same seed; returns the
    /// largest gradient difference of each variable relative to its largest candle gradient.
    fn compare(variant: Variant) -> Vec<(String, f32)> {
        let c = config(variant);
        let (model, varmap) = fresh(c.clone(), 7).unwrap();
        // Input statistics that are not the identity, so that they are exercised.
        let data = varmap.data().lock().unwrap();
        data[INPUT_MEAN]
            .set(&Tensor::from_vec(values(c.feature_dim, 8), c.feature_dim, &Device::Cpu).unwrap())
            .unwrap();
        let scale: Vec<f32> = values(c.feature_dim, 9).iter().map(|v| 1.0 + 0.5 * v).collect();
        data[INPUT_SCALE].set(&Tensor::from_vec(scale, c.feature_dim, &Device::Cpu).unwrap()).unwrap();
        drop(data);
        let k = case(&c);
        let (batch, t, d) = (k.current.len(), c.tokens(), c.feature_dim);
        let gathered: Vec<f32> =
            k.slots.iter().flat_map(|&s| k.features[s as usize * d..(s as usize + 1) * d].to_vec()).collect();
        let dev = &Device::Cpu;
        let features = Tensor::from_vec(gathered, (batch, t, d), dev).unwrap();
        let moves = Tensor::from_vec(k.displacements.clone(), (batch, t, 2), dev).unwrap();
        let mut rng_candle = ChaCha8Rng::seed_from_u64(11);
        let out = model.forward(&features, &moves, Some(&mut rng_candle)).unwrap();
        let angle = Tensor::from_vec(k.angle.clone(), (batch, 2), dev).unwrap();
        let current = Tensor::from_vec(k.current.clone(), batch, dev).unwrap();
        let next = Tensor::from_vec(k.next.clone(), batch, dev).unwrap();
        let (loss, angle_loss) = model.loss(&out, &angle, &current, &next).unwrap();
        let grads = loss.backward().unwrap();

        let head = PackedHead::from_varmap(&c, &varmap).unwrap();
        let mut ws = Workspace::default();
        let input = Input { features: &k.features, slots: &k.slots, displacements: &k.displacements };
        let mut rng_ours = ChaCha8Rng::seed_from_u64(11);
        head.forward(&mut ws, &input, Some(&mut rng_ours));
        assert_eq!(rng_ours.get_word_pos(), rng_candle.get_word_pos(), "{variant:?}: dropout draws");
        let want_angle: Vec<f32> = out.angle.flatten_all().unwrap().to_vec1().unwrap();
        for (a, b) in ws.angle().iter().zip(&want_angle) {
            assert!((a - b).abs() < 1e-4, "{variant:?}: angle output {a} against {b}");
        }
        let mut g = vec![0f32; head.values.len()];
        let targets = Targets { angle: &k.angle, current: &k.current, next: &k.next };
        let losses = head.backward(&mut ws, &input, &targets, &mut g);
        let total = loss.to_scalar::<f32>().unwrap();
        assert!(
            (losses.total - total).abs() < 1e-4 * total.abs().max(1.0),
            "{variant:?}: loss {} against {total}",
            losses.total
        );
        assert!((losses.angle - angle_loss.to_scalar::<f32>().unwrap()).abs() < 1e-4);

        let vars = trainable(&varmap).unwrap();
        assert_eq!(vars.len(), head.lengths().len());
        head.variables()
            .zip(&vars)
            .map(|((name, range), var)| {
                let want: Vec<f32> = grads.get(var).unwrap().flatten_all().unwrap().to_vec1().unwrap();
                let scale = want.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
                let worst = g[range].iter().zip(&want).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
                (name.to_string(), worst / scale)
            })
            .collect()
    }

    #[test]
    fn every_gradient_equals_candles_autograd_of_the_model_with_dropout_on() {
        for variant in Variant::ALL {
            let differences = compare(variant);
            assert!(!differences.is_empty());
            for (name, relative) in differences {
                assert!(relative < 2e-3, "{variant:?}: {name} differs from autograd by {relative} of its scale");
            }
        }
    }

    #[test]
    fn packing_round_trips_through_the_variable_map() {
        let c = config(Variant::AngleRobust);
        let (_, varmap) = fresh(c.clone(), 3).unwrap();
        let mut head = PackedHead::from_varmap(&c, &varmap).unwrap();
        let before = head.values.clone();
        head.values.iter_mut().for_each(|v| *v += 1.0);
        head.write_to(&varmap).unwrap();
        let again = PackedHead::from_varmap(&c, &varmap).unwrap();
        assert_eq!(again.values, head.values);
        assert_ne!(again.values, before);
        // A map of another configuration is refused by name.
        let err = PackedHead::from_varmap(&Config { width: 8, ..c }, &varmap).err().unwrap().to_string();
        assert!(err.contains("displacement_proj.weight has 32 values, the configuration needs 16"), "{err}");
    }

    #[test]
    fn the_same_gradient_bits_at_one_and_two_threads() {
        // Sizes at which the products split across threads.
        let c = Config {
            frames: 5,
            feature_dim: 96,
            width: 64,
            depth: 2,
            heads: 4,
            ffn: 128,
            ..config(Variant::AngleRobust)
        };
        let (_, varmap) = fresh(c.clone(), 5).unwrap();
        let head = PackedHead::from_varmap(&c, &varmap).unwrap();
        let (batch, t) = (40, c.tokens());
        let slots: Vec<u32> = (0..batch * t).map(|i| (i % 150) as u32).collect();
        let features = values(150 * c.feature_dim, 4);
        let displacements = values(batch * t * 2, 5);
        let angle = values(batch * 2, 6);
        let classes: Vec<u32> = (0..batch as u32).map(|i| i % 5).collect();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let (mut ws, mut g) = (Workspace::default(), vec![0f32; head.values.len()]);
                let input = Input { features: &features, slots: &slots, displacements: &displacements };
                head.forward(&mut ws, &input, Some(&mut ChaCha8Rng::seed_from_u64(3)));
                let targets = Targets { angle: &angle, current: &classes, next: &classes };
                let loss = head.backward(&mut ws, &input, &targets, &mut g);
                (loss.total.to_bits(), g.iter().map(|v| v.to_bits()).collect::<Vec<_>>())
            })
        };
        let (one, two) = (run(1), run(2));
        assert_eq!(one.0, two.0);
        assert!(one.1 == two.1, "gradients differ between 1 and 2 threads");
        assert!(one.1.iter().any(|&b| b != 0));
    }

    #[test]
    fn the_flying_head_gives_the_packed_heads_angles_whatever_shares_its_call() {
        for variant in Variant::ALL {
            let c = Config { dropout: 0.0, ..config(variant) };
            let (_, varmap) = fresh(c.clone(), 9).unwrap();
            let head = PackedHead::from_varmap(&c, &varmap).unwrap();
            let flying = head.flying();
            let k = case(&c);
            let (batch, t, w) = (k.current.len(), c.tokens(), c.width);
            let mut ws = Workspace::default();
            head.forward(
                &mut ws,
                &Input { features: &k.features, slots: &k.slots, displacements: &k.displacements },
                None,
            );
            let parts = flying.frame_parts(&k.features);
            let tokens: Vec<f32> =
                k.slots.iter().flat_map(|&s| parts[s as usize * w..(s as usize + 1) * w].to_vec()).collect();
            let together = flying.angles(&tokens, &k.displacements);
            for (a, b) in together.iter().zip(ws.angle()) {
                assert!((a - b).abs() < 1e-4, "{variant:?}: {a} against {b}");
            }
            // Each window alone: the same bytes as in the batch.
            for b in 0..batch {
                let alone =
                    flying.angles(&tokens[b * t * w..(b + 1) * t * w], &k.displacements[b * t * 2..(b + 1) * t * 2]);
                assert_eq!(alone, together[2 * b..2 * b + 2].to_vec(), "{variant:?}: window {b}");
            }
        }
    }
}

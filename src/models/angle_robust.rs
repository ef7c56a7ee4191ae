//! The angle-robust navigator of "Angle Robustness UAV Navigation in GNSS-Denied Scenarios"
//! (AAAI 2024), sizes as PAPER.md gives them: K = 5 frames plus the end frame as 6 tokens;
//! each token a linear map of the frame's backbone features concatenated with its projected
//! displacement guidance; a 4-layer decoder-only transformer (width 512, 8 heads, FFN 1024,
//! dropout 0.1, learnable positions, causal mask) whose last token feeds an angle head with the
//! Robust Activation Module (HardTanh -> Linear 512->256 -> HardTanh -> FFN -> (sin, cos)) and
//! current / next position heads over the dataset's classes, trained with task-uncertainty
//! weighting (Kendall et al., CVPR 2018).
//!
//! Ablations by name: `backbone` (no displacement guidance), `backbone-fc` (no RAM), `no-cph`,
//! `no-nph`, `no-heads` (neither position head).
//!
//! Dropout draws its masks from a seeded stream, not candle's unseeded generator, so training
//! is reproducible.

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{Linear, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Which parts of the model are on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    AngleRobust,
    Backbone,
    BackboneFc,
    NoCph,
    NoNph,
    NoHeads,
}

impl Variant {
    pub const ALL: [Variant; 6] = [
        Variant::AngleRobust,
        Variant::Backbone,
        Variant::BackboneFc,
        Variant::NoCph,
        Variant::NoNph,
        Variant::NoHeads,
    ];

    pub fn name(&self) -> &'static str {
        match self {
            Variant::AngleRobust => "angle-robust",
            Variant::Backbone => "backbone",
            Variant::BackboneFc => "backbone-fc",
            Variant::NoCph => "no-cph",
            Variant::NoNph => "no-nph",
            Variant::NoHeads => "no-heads",
        }
    }

    pub fn parse(name: &str) -> Option<Variant> {
        Variant::ALL.into_iter().find(|v| v.name() == name)
    }

    fn displacement(&self) -> bool {
        *self != Variant::Backbone
    }
    fn ram(&self) -> bool {
        *self != Variant::BackboneFc
    }
    fn current_head(&self) -> bool {
        !matches!(self, Variant::NoCph | Variant::NoHeads)
    }
    fn next_head(&self) -> bool {
        !matches!(self, Variant::NoNph | Variant::NoHeads)
    }
}

/// Sizes of the navigator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub variant: Variant,
    /// Frames per window (the paper's K); the end frame makes K + 1 tokens.
    pub frames: usize,
    /// Backbone feature width (1280 for MobileNetV2, 576 for MobileNetV3-Small).
    pub feature_dim: usize,
    pub width: usize,
    pub depth: usize,
    pub heads: usize,
    pub ffn: usize,
    pub dropout: f64,
    pub classes: usize,
}

impl Config {
    /// The paper's navigator on MobileNetV2 features.
    pub fn paper(variant: Variant, classes: usize) -> Config {
        Config {
            variant,
            frames: 5,
            feature_dim: 1280,
            width: 512,
            depth: 4,
            heads: 8,
            ffn: 1024,
            dropout: 0.1,
            classes,
        }
    }

    /// The paper's navigator on MobileNetV3-Small features (576-d), as the paper built it.
    pub fn paper_mobilenet_v3_small(variant: Variant, classes: usize) -> Config {
        Config { feature_dim: 576, ..Config::paper(variant, classes) }
    }

    pub fn tokens(&self) -> usize {
        self.frames + 1
    }
}

/// Seeded dropout; identity when not training or `p == 0`.
pub struct Dropout {
    p: f64,
}

impl Dropout {
    fn forward(&self, x: &Tensor, rng: Option<&mut ChaCha8Rng>) -> candle_core::Result<Tensor> {
        let Some(rng) = rng else { return Ok(x.clone()) };
        if self.p <= 0.0 {
            return Ok(x.clone());
        }
        let keep = 1.0 - self.p;
        let mask: Vec<f32> =
            (0..x.elem_count()).map(|_| if rng.random::<f64>() < keep { (1.0 / keep) as f32 } else { 0.0 }).collect();
        x * Tensor::from_vec(mask, x.shape(), x.device())?
    }
}

struct Layer {
    ln1: LayerNorm,
    qkv: Linear,
    out: Linear,
    ln2: LayerNorm,
    up: Linear,
    down: Linear,
}

/// The navigator's outputs for a batch.
pub struct Outputs {
    /// `[batch, 2]`: (sin, cos) of the heading.
    pub angle: Tensor,
    pub current: Option<Tensor>,
    pub next: Option<Tensor>,
}

/// The navigator.
pub struct AngleRobust {
    pub config: Config,
    /// Per-dimension statistics of the train features (not trained): the backbone's pooled
    /// activations are standardised before the first projection, which trains several times
    /// faster than raw ReLU6 outputs.
    input_mean: Tensor,
    input_scale: Tensor,
    image_proj: Linear,
    displacement_proj: Option<Linear>,
    token: Linear,
    positions: Tensor,
    layers: Vec<Layer>,
    dropout: Dropout,
    angle_ln: LayerNorm,
    angle_ram: Option<Linear>,
    angle_ffn: (Linear, Linear),
    current: Option<(LayerNorm, Linear, Linear)>,
    next: Option<(LayerNorm, Linear, Linear)>,
    /// Log variances of the three task losses (task-uncertainty weighting).
    pub log_vars: Tensor,
}

/// Layer norm over the last dimension, built from differentiable tensor ops.
///
/// candle-nn's `LayerNorm` runs a fused kernel registered without a backward pass
/// (`apply_op3_no_bwd`), so gradients stop at every norm: in a pre-norm transformer nothing
/// below the heads would ever train. This one costs a few more ops and keeps the graph whole.
struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        candle_nn::ops::layer_norm_slow(x, &self.weight, &self.bias, 1e-5)
    }
}

fn layer_norm(size: usize, vb: VarBuilder) -> candle_core::Result<LayerNorm> {
    Ok(LayerNorm { weight: vb.get(size, "weight")?, bias: vb.get(size, "bias")? })
}

impl AngleRobust {
    /// Builds the model's variables under `vb`.
    ///
    /// # Errors
    /// Candle errors (shape mismatches with loaded weights).
    pub fn new(config: Config, vb: VarBuilder) -> candle_core::Result<AngleRobust> {
        let w = config.width;
        let input_mean = vb.get(config.feature_dim, INPUT_MEAN)?;
        let input_scale = vb.get(config.feature_dim, INPUT_SCALE)?;
        let image_proj = candle_nn::linear(config.feature_dim, w, vb.pp("image_proj"))?;
        let displacement_proj = if config.variant.displacement() {
            Some(candle_nn::linear(2, w, vb.pp("displacement_proj"))?)
        } else {
            None
        };
        let token_in = if config.variant.displacement() { 2 * w } else { w };
        let token = candle_nn::linear(token_in, w, vb.pp("token"))?;
        let positions = vb.get((config.tokens(), w), "positions")?;
        let layers = (0..config.depth)
            .map(|i| {
                let vb = vb.pp(format!("layers.{i}"));
                Ok(Layer {
                    ln1: layer_norm(w, vb.pp("ln1"))?,
                    qkv: candle_nn::linear(w, 3 * w, vb.pp("qkv"))?,
                    out: candle_nn::linear(w, w, vb.pp("out"))?,
                    ln2: layer_norm(w, vb.pp("ln2"))?,
                    up: candle_nn::linear(w, config.ffn, vb.pp("up"))?,
                    down: candle_nn::linear(config.ffn, w, vb.pp("down"))?,
                })
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let angle_ln = layer_norm(w, vb.pp("angle.ln"))?;
        let (angle_ram, ffn_in) =
            if config.variant.ram() { (Some(candle_nn::linear(w, 256, vb.pp("angle.ram"))?), 256) } else { (None, w) };
        let angle_ffn =
            (candle_nn::linear(ffn_in, 256, vb.pp("angle.ffn1"))?, candle_nn::linear(256, 2, vb.pp("angle.ffn2"))?);
        let head = |name: &str| -> candle_core::Result<(LayerNorm, Linear, Linear)> {
            Ok((
                layer_norm(w, vb.pp(format!("{name}.ln")))?,
                candle_nn::linear(w, w, vb.pp(format!("{name}.ffn1")))?,
                candle_nn::linear(w, config.classes, vb.pp(format!("{name}.ffn2")))?,
            ))
        };
        let current = if config.variant.current_head() { Some(head("current")?) } else { None };
        let next = if config.variant.next_head() { Some(head("next")?) } else { None };
        let log_vars = vb.get(3, "log_vars")?;
        Ok(AngleRobust {
            dropout: Dropout { p: config.dropout },
            config,
            input_mean,
            input_scale,
            image_proj,
            displacement_proj,
            token,
            positions,
            layers,
            angle_ln,
            angle_ram,
            angle_ffn,
            current,
            next,
            log_vars,
        })
    }

    /// Runs a batch: `features` `[batch, K+1, feature_dim]` (the K frames oldest first, then the
    /// end frame), `displacements` `[batch, K+1, 2]` (the running sums of the unit moves). With
    /// `rng`, dropout is on (training).
    ///
    /// # Errors
    /// Candle errors (wrong shapes).
    pub fn forward(
        &self,
        features: &Tensor,
        displacements: &Tensor,
        mut rng: Option<&mut ChaCha8Rng>,
    ) -> candle_core::Result<Outputs> {
        let (batch, tokens, _) = features.dims3()?;
        let w = self.config.width;
        let standard = features.broadcast_sub(&self.input_mean)?.broadcast_mul(&self.input_scale)?;
        let image = self.image_proj.forward(&standard)?;
        let joined = match &self.displacement_proj {
            Some(proj) => Tensor::cat(&[&image, &proj.forward(displacements)?], D::Minus1)?,
            None => image,
        };
        let mut x = self.token.forward(&joined)?.broadcast_add(&self.positions)?;
        x = self.dropout.forward(&x, rng.as_deref_mut())?;
        let heads = self.config.heads;
        let head_dim = w / heads;
        let mask: Vec<f32> =
            (0..tokens).flat_map(|i| (0..tokens).map(move |j| if j > i { f32::NEG_INFINITY } else { 0.0 })).collect();
        let mask = Tensor::from_vec(mask, (tokens, tokens), features.device())?;
        for layer in &self.layers {
            let h = layer.ln1.forward(&x)?;
            let qkv = layer.qkv.forward(&h)?.reshape((batch, tokens, 3, heads, head_dim))?.permute((2, 0, 3, 1, 4))?;
            let (q, k, v) = (qkv.get(0)?.contiguous()?, qkv.get(1)?.contiguous()?, qkv.get(2)?.contiguous()?);
            let scores = (q.matmul(&k.t()?)? / (head_dim as f64).sqrt())?.broadcast_add(&mask)?;
            // candle-nn's fused `softmax_last_dim` has no backward pass (`apply_op1_no_bwd`), so
            // with it queries and keys never trained; this softmax is built from
            // differentiable ops.
            let attention = candle_nn::ops::softmax(&scores, D::Minus1)?;
            let attention = self.dropout.forward(&attention, rng.as_deref_mut())?;
            let mixed = attention.matmul(&v)?.permute((0, 2, 1, 3))?.reshape((batch, tokens, w))?;
            let mixed = self.dropout.forward(&layer.out.forward(&mixed)?, rng.as_deref_mut())?;
            x = (x + mixed)?;
            let h = layer.ln2.forward(&x)?;
            let h = layer.down.forward(&layer.up.forward(&h)?.gelu_erf()?)?;
            x = (x + self.dropout.forward(&h, rng.as_deref_mut())?)?;
        }
        let last = x.narrow(1, tokens - 1, 1)?.squeeze(1)?;
        let mut a = self.angle_ln.forward(&last)?;
        if let Some(ram) = &self.angle_ram {
            a = ram.forward(&a.clamp(-1f32, 1f32)?)?.clamp(-1f32, 1f32)?;
        }
        let angle = self.angle_ffn.1.forward(&self.angle_ffn.0.forward(&a)?.gelu_erf()?)?;
        let head = |h: &Option<(LayerNorm, Linear, Linear)>| -> candle_core::Result<Option<Tensor>> {
            match h {
                Some((ln, f1, f2)) => Ok(Some(f2.forward(&f1.forward(&ln.forward(&last)?)?.gelu_erf()?)?)),
                None => Ok(None),
            }
        };
        Ok(Outputs { angle, current: head(&self.current)?, next: head(&self.next)? })
    }

    /// Task-uncertainty loss: `sum_i exp(-s_i) L_i + s_i` over the angle (mean squared error of
    /// (sin, cos)) and the position heads present (cross-entropy). Returns the total and the
    /// angle loss.
    ///
    /// # Errors
    /// Candle errors.
    pub fn loss(
        &self,
        outputs: &Outputs,
        angle: &Tensor,
        current: &Tensor,
        next: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let angle_loss = (&outputs.angle - angle)?.sqr()?.sum(1)?.mean(0)?;
        let mut terms = vec![angle_loss.clone()];
        terms.push(match &outputs.current {
            Some(logits) => candle_nn::loss::cross_entropy(logits, current)?,
            None => Tensor::new(0f32, angle.device())?,
        });
        terms.push(match &outputs.next {
            Some(logits) => candle_nn::loss::cross_entropy(logits, next)?,
            None => Tensor::new(0f32, angle.device())?,
        });
        let present = [true, outputs.current.is_some(), outputs.next.is_some()];
        let mut total = Tensor::new(0f32, angle.device())?;
        for (i, term) in terms.iter().enumerate() {
            if present[i] {
                let s = self.log_vars.get(i)?;
                total = (total + ((s.neg()?.exp()? * term)? + s)?)?;
            }
        }
        Ok((total, angle_loss))
    }
}

type Variables<'a> = std::sync::MutexGuard<'a, std::collections::HashMap<String, candle_core::Var>>;

/// The named variables of `varmap`, locked.
fn variables(varmap: &VarMap) -> candle_core::Result<Variables<'_>> {
    varmap.data().lock().map_err(|_| candle_core::Error::Msg("variable map lock poisoned".into()))
}

/// Puts seeded starting values into every variable of `varmap` (sorted by name): zero biases,
/// unit layer-norm gains, N(0, 0.02) positions, zero log variances, and weights uniform in
/// +-1/sqrt(fan_in), PyTorch's linear default.
///
/// # Errors
/// Candle errors.
pub fn initialise(varmap: &VarMap, seed: u64) -> candle_core::Result<()> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let data = variables(varmap)?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let shape = var.shape().clone();
        let n = shape.elem_count();
        let values: Vec<f32> = if name.ends_with("log_vars") || name.ends_with(".bias") || name == INPUT_MEAN {
            vec![0.0; n]
        } else if name == INPUT_SCALE || (name.contains("ln") && name.ends_with(".weight")) {
            vec![1.0; n]
        } else if name.ends_with("positions") {
            (0..n).map(|_| 0.02 * normal(&mut rng)).collect()
        } else {
            let fan_in = shape.dims().last().copied().unwrap_or(1).max(1) as f32;
            let bound = 1.0 / fan_in.sqrt();
            (0..n).map(|_| rng.random_range(-bound..bound)).collect()
        };
        var.set(&Tensor::from_vec(values, shape, &Device::Cpu)?)?;
    }
    Ok(())
}

pub(crate) fn normal(rng: &mut ChaCha8Rng) -> f32 {
    let (u1, u2): (f32, f32) = (rng.random_range(f32::EPSILON..1.0), rng.random());
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// A fresh model with seeded weights, and the map that holds them.
///
/// # Errors
/// Candle errors.
pub fn fresh(config: Config, seed: u64) -> candle_core::Result<(AngleRobust, VarMap)> {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let model = AngleRobust::new(config, vb)?;
    initialise(&varmap, seed)?;
    Ok((model, varmap))
}

/// Number of trainable values of the navigator.
pub fn parameter_count(varmap: &VarMap) -> usize {
    trainable(varmap).map_or(0, |vars| vars.iter().map(|v| v.elem_count()).sum())
}

/// Names of the input statistics, which are set from the data, not trained.
pub const INPUT_MEAN: &str = "input.mean";
pub const INPUT_SCALE: &str = "input.scale";

/// The variables the optimiser updates: all but the input statistics.
///
/// # Errors
/// A poisoned variable map.
pub fn trainable(varmap: &VarMap) -> candle_core::Result<Vec<candle_core::Var>> {
    let data = variables(varmap)?;
    let mut named: Vec<(&String, &candle_core::Var)> =
        data.iter().filter(|(name, _)| name.as_str() != INPUT_MEAN && name.as_str() != INPUT_SCALE).collect();
    named.sort_by(|a, b| a.0.cmp(b.0));
    Ok(named.into_iter().map(|(_, v)| v.clone()).collect())
}

/// Sets the input statistics: per-dimension mean and 1/std over `rows` (each `dim` long),
/// accumulated in f64 in row order, so the result does not depend on thread count.
///
/// # Errors
/// No rows, a row of another length, or a model without those variables.
pub fn set_input_statistics<'a>(
    varmap: &VarMap,
    rows: impl Iterator<Item = &'a [f32]>,
    dim: usize,
) -> candle_core::Result<()> {
    let (mut sum, mut squares) = (vec![0f64; dim], vec![0f64; dim]);
    let mut count = 0usize;
    for row in rows {
        if row.len() != dim {
            return Err(candle_core::Error::Msg(format!("input statistics: a row of {} values, not {dim}", row.len())));
        }
        count += 1;
        for (j, &v) in row.iter().enumerate() {
            sum[j] += v as f64;
            squares[j] += (v as f64) * (v as f64);
        }
    }
    if count == 0 {
        return Err(candle_core::Error::Msg("input statistics: no rows".into()));
    }
    let n = count as f64;
    let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
    let scale: Vec<f32> = sum
        .iter()
        .zip(&squares)
        .map(|(s, q)| {
            let var = (q / n - (s / n) * (s / n)).max(0.0);
            (1.0 / (var.sqrt() + 1e-3)) as f32
        })
        .collect();
    let data = variables(varmap)?;
    for (name, values) in [(INPUT_MEAN, mean), (INPUT_SCALE, scale)] {
        let var = data.get(name).ok_or_else(|| candle_core::Error::Msg(format!("the model has no {name}")))?;
        var.set(&Tensor::from_vec(values, dim, &Device::Cpu)?)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_ablations_and_a_causal_mask() {
        let config = Config {
            frames: 3,
            feature_dim: 16,
            width: 32,
            depth: 2,
            heads: 4,
            ffn: 64,
            dropout: 0.1,
            classes: 7,
            variant: Variant::AngleRobust,
        };
        for variant in Variant::ALL {
            let (model, varmap) = fresh(Config { variant, ..config.clone() }, 1).unwrap();
            let features = Tensor::ones((2, 4, 16), DType::F32, &Device::Cpu).unwrap();
            let moves = Tensor::zeros((2, 4, 2), DType::F32, &Device::Cpu).unwrap();
            let out = model.forward(&features, &moves, None).unwrap();
            assert_eq!(out.angle.dims(), &[2, 2]);
            assert_eq!(out.current.is_some(), variant.current_head(), "{variant:?}");
            assert_eq!(out.next.is_some(), variant.next_head(), "{variant:?}");
            assert!(parameter_count(&varmap) > 0);
        }
        // The end token sees everything: changing the first frame changes the output.
        let (model, _) = fresh(config, 2).unwrap();
        let base = Tensor::ones((1, 4, 16), DType::F32, &Device::Cpu).unwrap();
        let moves = Tensor::zeros((1, 4, 2), DType::F32, &Device::Cpu).unwrap();
        let a = model.forward(&base, &moves, None).unwrap().angle.to_vec2::<f32>().unwrap();
        let changed = base
            .slice_assign(&[0..1, 0..1, 0..16], &Tensor::zeros((1, 1, 16), DType::F32, &Device::Cpu).unwrap())
            .unwrap();
        let b = model.forward(&changed, &moves, None).unwrap().angle.to_vec2::<f32>().unwrap();
        assert_ne!(a, b);
    }

    #[test]
    fn the_loss_reaches_every_weight() {
        // A norm without a backward pass would leave everything below the heads untrained.
        let config = Config {
            frames: 2,
            feature_dim: 8,
            width: 16,
            depth: 2,
            heads: 2,
            ffn: 32,
            dropout: 0.0,
            classes: 3,
            variant: Variant::AngleRobust,
        };
        let (model, varmap) = fresh(config, 3).unwrap();
        let device = Device::Cpu;
        let features = Tensor::rand(0f32, 1f32, (4, 3, 8), &device).unwrap();
        let moves = Tensor::rand(-1f32, 1f32, (4, 3, 2), &device).unwrap();
        let out = model.forward(&features, &moves, None).unwrap();
        let angle = Tensor::new(&[[0f32, 1.0], [1.0, 0.0], [0.0, -1.0], [-1.0, 0.0]], &device).unwrap();
        let classes = Tensor::new(&[0u32, 1, 2, 1], &device).unwrap();
        let (loss, _) = model.loss(&out, &angle, &classes, &classes).unwrap();
        let grads = loss.backward().unwrap();
        let data = varmap.data().lock().unwrap();
        // The queries' and keys' rows of qkv: their gradient passes through the softmax.
        let qkv = grads.get(data["layers.0.qkv.weight"].as_tensor()).unwrap().narrow(0, 0, 32).unwrap();
        assert!(
            qkv.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0,
            "no gradient through attention"
        );
        for name in [
            "image_proj.weight",
            "displacement_proj.weight",
            "token.weight",
            "positions",
            "layers.0.qkv.weight",
            "layers.0.ln1.weight",
            "layers.1.down.weight",
            "angle.ln.weight",
            "current.ffn1.weight",
        ] {
            let g = grads.get(data[name].as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}"));
            let norm = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(norm > 0.0, "zero gradient for {name}");
        }
    }

    #[test]
    fn seeded_initialisation_is_reproducible() {
        let config = Config {
            frames: 2,
            feature_dim: 8,
            width: 16,
            depth: 1,
            heads: 2,
            ffn: 32,
            dropout: 0.0,
            classes: 3,
            variant: Variant::AngleRobust,
        };
        let run = |seed| {
            let (model, _) = fresh(config.clone(), seed).unwrap();
            let x = Tensor::ones((1, 3, 8), DType::F32, &Device::Cpu).unwrap();
            let m = Tensor::zeros((1, 3, 2), DType::F32, &Device::Cpu).unwrap();
            model.forward(&x, &m, None).unwrap().angle.to_vec2::<f32>().unwrap()
        };
        assert_eq!(run(5), run(5));
        assert_ne!(run(5), run(6));
    }

    #[test]
    fn the_papers_size_with_mobilenet_v3_small_features() {
        let (_, varmap) = fresh(Config::paper_mobilenet_v3_small(Variant::AngleRobust, 100), 0).unwrap();
        // The navigator alone (counted by hand from the layer sizes); MobileNetV3-Small's
        // features add about 0.93 M, near the paper's 10.7 M in all.
        assert_eq!(parameter_count(&varmap), 10_064_589);
    }
}

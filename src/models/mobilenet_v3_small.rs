//! MobileNetV3-Small (Howard et al., "Searching for MobileNetV3", ICCV 2019), as torchvision's
//! `mobilenet_v3_small().features`: the paper's backbone, 576-d after global average pooling.
//!
//! No ImageNet weights for it ship in any package reachable here (DATA.md), so it is built to
//! train from scratch or to load user-supplied safetensors whose names follow torchvision's
//! (`features.{i}.block.{j}...`). Its convolutions are [`crate::nn::conv`]'s, built from tensor
//! ops so that training through it is practical on CPU; batch-norm is candle's (torchvision's
//! eps 1e-3 and momentum 0.01).

use candle_core::{ModuleT, Tensor};
use candle_nn::{BatchNorm, VarBuilder};

use crate::nn::conv::{conv2d, pointwise};

/// Width of the features after the last layer.
pub const FEATURES: usize = 576;

/// Non-linearity of a block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Act {
    Relu,
    Hardswish,
}

/// (kernel, expanded channels, out channels, squeeze-excite, activation, stride), torchvision's
/// table for the small model.
const BLOCKS: [(usize, usize, usize, bool, Act, usize); 11] = [
    (3, 16, 16, true, Act::Relu, 2),
    (3, 72, 24, false, Act::Relu, 2),
    (3, 88, 24, false, Act::Relu, 1),
    (5, 96, 40, true, Act::Hardswish, 2),
    (5, 240, 40, true, Act::Hardswish, 1),
    (5, 240, 40, true, Act::Hardswish, 1),
    (5, 120, 48, true, Act::Hardswish, 1),
    (5, 144, 48, true, Act::Hardswish, 1),
    (5, 288, 96, true, Act::Hardswish, 2),
    (5, 576, 96, true, Act::Hardswish, 1),
    (5, 576, 96, true, Act::Hardswish, 1),
];

/// The nearest multiple of 8 not below 90 % of `v` (torchvision's `_make_divisible`).
fn make_divisible(v: usize) -> usize {
    let rounded = ((v + 4) / 8 * 8).max(8);
    if (rounded as f64) < 0.9 * v as f64 {
        rounded + 8
    } else {
        rounded
    }
}

fn hardswish(x: &Tensor) -> candle_core::Result<Tensor> {
    x * ((x + 3.0)?.clamp(0f32, 6f32)? / 6.0)?
}

fn hardsigmoid(x: &Tensor) -> candle_core::Result<Tensor> {
    (x + 3.0)?.clamp(0f32, 6f32)? / 6.0
}

struct ConvBn {
    /// `[cout, cin / groups, k, k]`.
    weight: Tensor,
    stride: usize,
    groups: usize,
    bn: BatchNorm,
    act: Option<Act>,
}

impl ConvBn {
    #[allow(clippy::too_many_arguments)]
    fn new(
        vb: VarBuilder,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        groups: usize,
        act: Option<Act>,
    ) -> candle_core::Result<ConvBn> {
        let weight = vb.pp("0").get((cout, cin / groups, k, k), "weight")?;
        let bn = candle_nn::batch_norm(
            cout,
            candle_nn::BatchNormConfig { eps: 1e-3, momentum: 0.01, ..Default::default() },
            vb.pp("1"),
        )?;
        Ok(ConvBn { weight, stride, groups, bn, act })
    }

    fn forward(&self, x: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        let y = conv2d(x, &self.weight, self.stride, self.groups)?;
        let y = if train {
            crate::nn::norm::batch_norm_train(&y, &self.bn, false)?
        } else {
            self.bn.forward_t(&y, false)?
        };
        match self.act {
            Some(Act::Relu) => y.relu(),
            Some(Act::Hardswish) => hardswish(&y),
            None => Ok(y),
        }
    }
}

/// Two 1x1 convolutions with biases over the pooled map.
struct SqueezeExcite {
    fc1: (Tensor, Tensor),
    fc2: (Tensor, Tensor),
}

fn pointwise_with_bias(x: &Tensor, (weight, bias): &(Tensor, Tensor)) -> candle_core::Result<Tensor> {
    pointwise(x, weight)?.broadcast_add(&bias.reshape((1, (), 1, 1))?)
}

fn squeeze_layer(vb: VarBuilder, cin: usize, cout: usize) -> candle_core::Result<(Tensor, Tensor)> {
    Ok((vb.get((cout, cin, 1, 1), "weight")?, vb.get(cout, "bias")?))
}

struct Block {
    expand: Option<ConvBn>,
    depthwise: ConvBn,
    squeeze: Option<SqueezeExcite>,
    project: ConvBn,
    residual: bool,
}

/// MobileNetV3-Small features.
pub struct MobileNetV3Small {
    stem: ConvBn,
    blocks: Vec<Block>,
    head: ConvBn,
}

impl MobileNetV3Small {
    /// Builds (or loads, from a `VarBuilder` over user weights) the network.
    ///
    /// # Errors
    /// Candle errors, e.g. a weight file whose names or shapes are not torchvision's.
    pub fn new(vb: VarBuilder) -> candle_core::Result<MobileNetV3Small> {
        let vb = vb.pp("features");
        let stem = ConvBn::new(vb.pp("0"), 3, 16, 3, 2, 1, Some(Act::Hardswish))?;
        let mut blocks = Vec::with_capacity(BLOCKS.len());
        let mut cin = 16;
        for (i, (k, exp, cout, se, act, stride)) in BLOCKS.into_iter().enumerate() {
            let b = vb.pp(format!("{}", i + 1)).pp("block");
            let mut j = 0;
            let expand = if exp != cin {
                j += 1;
                Some(ConvBn::new(b.pp("0"), cin, exp, 1, 1, 1, Some(act))?)
            } else {
                None
            };
            let depthwise = ConvBn::new(b.pp(j.to_string()), exp, exp, k, stride, exp, Some(act))?;
            j += 1;
            let squeeze = if se {
                let squeezed = make_divisible(exp / 4);
                let sb = b.pp(j.to_string());
                j += 1;
                Some(SqueezeExcite {
                    fc1: squeeze_layer(sb.pp("fc1"), exp, squeezed)?,
                    fc2: squeeze_layer(sb.pp("fc2"), squeezed, exp)?,
                })
            } else {
                None
            };
            let project = ConvBn::new(b.pp(j.to_string()), exp, cout, 1, 1, 1, None)?;
            blocks.push(Block { expand, depthwise, squeeze, project, residual: stride == 1 && cin == cout });
            cin = cout;
        }
        let head = ConvBn::new(vb.pp("12"), 96, FEATURES, 1, 1, 1, Some(Act::Hardswish))?;
        Ok(MobileNetV3Small { stem, blocks, head })
    }

    /// Pooled features `[batch, 576]` of an ImageNet-normalised NCHW batch.
    ///
    /// # Errors
    /// Candle errors (wrong shapes).
    pub fn forward(&self, x: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        let mut x = self.stem.forward(x, train)?;
        for block in &self.blocks {
            let mut y = match &block.expand {
                Some(e) => e.forward(&x, train)?,
                None => x.clone(),
            };
            y = block.depthwise.forward(&y, train)?;
            if let Some(se) = &block.squeeze {
                let s = y.mean_keepdim(3)?.mean_keepdim(2)?;
                let s = hardsigmoid(&pointwise_with_bias(&pointwise_with_bias(&s, &se.fc1)?.relu()?, &se.fc2)?)?;
                y = y.broadcast_mul(&s)?;
            }
            y = block.project.forward(&y, train)?;
            x = if block.residual { (y + &x)? } else { y };
        }
        self.head.forward(&x, train)?.mean(3)?.mean(2)
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    use super::*;

    #[test]
    fn parameter_count_is_torchvisions() {
        let varmap = VarMap::new();
        let model = MobileNetV3Small::new(VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu)).unwrap();
        let data = varmap.data().lock().unwrap();
        let trainable: usize = data
            .iter()
            .filter(|(name, _)| !name.ends_with("running_mean") && !name.ends_with("running_var"))
            .map(|(_, v)| v.elem_count())
            .sum();
        drop(data);
        // torchvision.models.mobilenet_v3_small().features: 927,008 parameters.
        assert_eq!(trainable, 927_008);
        let x = Tensor::zeros((1, 3, 64, 64), DType::F32, &Device::Cpu).unwrap();
        assert_eq!(model.forward(&x, false).unwrap().dims(), &[1, FEATURES]);
    }
}

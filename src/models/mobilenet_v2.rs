//! MobileNetV2 (Sandler et al., "MobileNetV2: Inverted Residuals and Linear Bottlenecks",
//! CVPR 2018), width 1.0, as torchvision's `mobilenet_v2().features`: the 1280-d ImageNet
//! backbone of the angle-robust navigator.
//!
//! Two builds of the same weights:
//! - [`MobileNetV2`]: batch-norm folded into the convolutions and run on the kernels of
//!   [`crate::nn::kernels`] (channels last);
//! - [`CandleMobileNetV2`]: stock candle (`candle_nn::Conv2d` with groups, `BatchNorm`), the
//!   baseline the benchmark compares against.
//!
//! Weights come from a state dict whose tensors follow torchvision's order (the names may
//! differ; DATA.md): they are consumed in that order, shapes checked.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{BatchNorm, Conv2d, Conv2dConfig, ModuleT, VarBuilder};

use crate::nn::kernels::{conv3x3, depthwise3x3, pointwise, Activation, FeatureMap, PackedWeight};
use crate::nn::torch_legacy::{read_state_dict, NamedTensor};

/// Errors of building the network.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error(transparent)]
    Torch(#[from] crate::nn::torch_legacy::TorchError),
    #[error("weights: {0}")]
    Weights(String),
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("input image is {width}x{height}, the network takes RGB images of at least 32x32")]
    Input { width: u32, height: u32 },
}

/// ImageNet normalisation of the pretrained weights.
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];
/// Batch-norm epsilon of torchvision's MobileNetV2.
const BN_EPS: f32 = 1e-5;
/// Width of the features after the last layer.
pub const FEATURES: usize = 1280;

/// The inverted-residual settings (expansion t, channels c, repeats n, first stride s).
const SETTINGS: [(usize, usize, usize, usize); 7] =
    [(1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1), (6, 160, 3, 2), (6, 320, 1, 1)];

/// The layers of torchvision's `features`, as names and shapes in state-dict order.
fn layout() -> Vec<(String, Vec<usize>)> {
    let mut out = Vec::new();
    let mut conv_bn = |prefix: &str, bn: &str, shape: Vec<usize>| {
        let c = shape[0];
        out.push((format!("{prefix}.weight"), shape));
        for field in ["weight", "bias", "running_mean", "running_var"] {
            out.push((format!("{bn}.{field}"), vec![c]));
        }
        out.push((format!("{bn}.num_batches_tracked"), vec![]));
    };
    conv_bn("features.0.0", "features.0.1", vec![32, 3, 3, 3]);
    let mut index = 1;
    let mut inp = 32;
    for (t, c, n, _) in SETTINGS {
        for _ in 0..n {
            let hidden = inp * t;
            let p = format!("features.{index}.conv");
            let mut layer = 0;
            if t != 1 {
                conv_bn(&format!("{p}.0.0"), &format!("{p}.0.1"), vec![hidden, inp, 1, 1]);
                layer = 1;
            }
            conv_bn(&format!("{p}.{layer}.0"), &format!("{p}.{layer}.1"), vec![hidden, 1, 3, 3]);
            conv_bn(&format!("{p}.{}", layer + 1), &format!("{p}.{}", layer + 2), vec![c, hidden, 1, 1]);
            inp = c;
            index += 1;
        }
    }
    conv_bn("features.18.0", "features.18.1", vec![FEATURES, 320, 1, 1]);
    out
}

/// The checkpoint's tensors renamed to torchvision's names, after checking count and shapes.
fn canonical(tensors: Vec<NamedTensor>) -> Result<Vec<NamedTensor>, ModelError> {
    let expected = layout();
    if tensors.len() != expected.len() {
        return Err(ModelError::Weights(format!(
            "{} tensors, MobileNetV2 features have {}",
            tensors.len(),
            expected.len()
        )));
    }
    tensors
        .into_iter()
        .zip(expected)
        .map(|(t, (name, shape))| {
            if t.shape != shape {
                return Err(ModelError::Weights(format!("{} has shape {:?}, {name} needs {shape:?}", t.name, t.shape)));
            }
            Ok(NamedTensor { name, ..t })
        })
        .collect()
}

struct Folded {
    weight: Vec<f32>,
    bias: Vec<f32>,
}

/// A folded 1x1 or dense 3x3 convolution, its `[inputs][outputs]` weight packed for the
/// kernels' product.
struct Dense {
    weight: PackedWeight,
    bias: Vec<f32>,
}

impl From<Folded> for Dense {
    fn from(folded: Folded) -> Dense {
        let n = folded.bias.len();
        let weight = PackedWeight::new(&folded.weight, folded.weight.len() / n.max(1), n);
        Dense { weight, bias: folded.bias }
    }
}

/// Folds the batch-norm after a convolution: `w * gamma / sqrt(var + eps)`, bias
/// `beta - mean * gamma / sqrt(var + eps)`; `reorder` maps (out, rest) to the kernel layout.
fn fold(conv: &NamedTensor, bn: &[&NamedTensor], reorder: impl Fn(&[f32], usize, usize) -> Vec<f32>) -> Folded {
    let (gamma, beta, mean, var) = (&bn[0].data, &bn[1].data, &bn[2].data, &bn[3].data);
    let cout = conv.shape[0];
    let per_out = conv.data.len() / cout;
    let scale: Vec<f32> = (0..cout).map(|c| gamma[c] / (var[c] + BN_EPS).sqrt()).collect();
    let scaled: Vec<f32> = conv.data.iter().enumerate().map(|(i, w)| w * scale[i / per_out]).collect();
    Folded { weight: reorder(&scaled, cout, per_out), bias: (0..cout).map(|c| beta[c] - mean[c] * scale[c]).collect() }
}

/// `[cout][cin]` -> `[cin][cout]`.
fn pointwise_layout(w: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    let mut out = vec![0.0; w.len()];
    for co in 0..cout {
        for ci in 0..cin {
            out[ci * cout + co] = w[co * cin + ci];
        }
    }
    out
}

/// `[c][9]` -> `[9][c]`.
fn depthwise_layout(w: &[f32], c: usize, _taps: usize) -> Vec<f32> {
    let mut out = vec![0.0; w.len()];
    for ch in 0..c {
        for t in 0..9 {
            out[t * c + ch] = w[ch * 9 + t];
        }
    }
    out
}

/// `[cout][cin][3][3]` -> `[(ky*3+kx)*cin + ci][cout]`.
fn dense_layout(w: &[f32], cout: usize, per_out: usize) -> Vec<f32> {
    let cin = per_out / 9;
    let mut out = vec![0.0; w.len()];
    for co in 0..cout {
        for ci in 0..cin {
            for t in 0..9 {
                out[(t * cin + ci) * cout + co] = w[(co * cin + ci) * 9 + t];
            }
        }
    }
    out
}

struct Block {
    expand: Option<Dense>,
    depthwise: Folded,
    stride: usize,
    project: Dense,
    residual: bool,
}

/// MobileNetV2 features on the fast kernels.
pub struct MobileNetV2 {
    stem: Dense,
    blocks: Vec<Block>,
    head: Dense,
}

impl MobileNetV2 {
    /// Loads a legacy PyTorch checkpoint (DATA.md's ImageNet weights).
    ///
    /// # Errors
    /// Unreadable checkpoint; tensors that are not MobileNetV2's.
    pub fn from_checkpoint(path: &Path) -> Result<MobileNetV2, ModelError> {
        MobileNetV2::from_tensors(read_state_dict(path)?)
    }

    /// Builds the network from state-dict tensors in torchvision's order.
    ///
    /// # Errors
    /// Wrong tensor count or shapes.
    pub fn from_tensors(tensors: Vec<NamedTensor>) -> Result<MobileNetV2, ModelError> {
        let tensors = canonical(tensors)?;
        let mut at = 0;
        let mut next = |reorder: fn(&[f32], usize, usize) -> Vec<f32>| {
            let conv = &tensors[at];
            let bn: Vec<&NamedTensor> = tensors[at + 1..at + 5].iter().collect();
            at += 6;
            fold(conv, &bn, reorder)
        };
        let stem = next(dense_layout).into();
        let mut blocks = Vec::new();
        let mut inp = 32;
        for (t, c, n, s) in SETTINGS {
            for i in 0..n {
                let stride = if i == 0 { s } else { 1 };
                let expand = (t != 1).then(|| next(pointwise_layout).into());
                let depthwise = next(depthwise_layout);
                let project = next(pointwise_layout).into();
                blocks.push(Block { expand, depthwise, stride, project, residual: stride == 1 && inp == c });
                inp = c;
            }
        }
        let head = next(pointwise_layout).into();
        Ok(MobileNetV2 { stem, blocks, head })
    }

    /// The feature map of a normalised NHWC input.
    pub fn forward_map(&self, input: &FeatureMap) -> FeatureMap {
        let mut x = conv3x3(input, &self.stem.weight, &self.stem.bias, 2, Activation::Relu6);
        for block in &self.blocks {
            let hidden = match &block.expand {
                Some(e) => pointwise(&x, &e.weight, &e.bias, Activation::Relu6, None),
                None => x.clone(),
            };
            let d = &block.depthwise;
            let hidden = depthwise3x3(&hidden, &d.weight, &d.bias, block.stride, Activation::Relu6);
            let p = &block.project;
            x = pointwise(&hidden, &p.weight, &p.bias, Activation::Linear, block.residual.then_some(&x));
        }
        pointwise(&x, &self.head.weight, &self.head.bias, Activation::Relu6, None)
    }

    /// The 1280-d features (global average) of an RGB image, normalised as ImageNet.
    ///
    /// # Errors
    /// An image smaller than 32x32.
    pub fn features(&self, image: &image::RgbImage) -> Result<Vec<f32>, ModelError> {
        let input = normalise(image)?;
        // The layers run from inside the thread pool: called from outside it, each of the 52
        // parallel layers would put this thread to sleep and wake it again. Lower medians in
        // 11 of 16 alternated runs here, about a tenth.
        Ok(rayon::scope(|_| self.forward_map(&input)).global_average())
    }
}

/// An RGB image as the network's NHWC input: `/255`, minus mean, over std.
///
/// # Errors
/// An image smaller than 32x32.
pub fn normalise(image: &image::RgbImage) -> Result<FeatureMap, ModelError> {
    let (width, height) = image.dimensions();
    if width < 32 || height < 32 {
        return Err(ModelError::Input { width, height });
    }
    let data = image
        .as_raw()
        .chunks_exact(3)
        .flat_map(|px| (0..3).map(move |c| (px[c] as f32 / 255.0 - MEAN[c]) / STD[c]))
        .collect();
    Ok(FeatureMap { height: height as usize, width: width as usize, channels: 3, data })
}

/// MobileNetV2 features in candle (NCHW): on stock candle's convolutions, the baseline the
/// benchmark compares against, or (for training) on [`crate::nn::conv`]'s.
pub struct CandleMobileNetV2 {
    layers: Vec<CandleLayer>,
}

enum CandleLayer {
    ConvBn { conv: CandleConv, bn: BatchNorm, relu6: bool },
    Residual(Vec<CandleLayer>),
    Sequence(Vec<CandleLayer>),
}

enum CandleConv {
    Stock(Conv2d),
    Taps { weight: Tensor, stride: usize, groups: usize },
}

impl CandleConv {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            CandleConv::Stock(conv) => conv.forward(x),
            CandleConv::Taps { weight, stride, groups } => crate::nn::conv::conv2d(x, weight, *stride, *groups),
        }
    }
}

impl CandleLayer {
    fn forward(&self, x: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        match self {
            CandleLayer::ConvBn { conv, bn, relu6 } if train => {
                crate::nn::norm::batch_norm_train(&conv.forward(x)?, bn, *relu6)
            }
            CandleLayer::ConvBn { conv, bn, relu6 } => {
                let y = bn.forward_t(&conv.forward(x)?, false)?;
                if *relu6 {
                    y.clamp(0f32, 6f32)
                } else {
                    Ok(y)
                }
            }
            CandleLayer::Residual(layers) => {
                let mut y = x.clone();
                for l in layers {
                    y = l.forward(&y, train)?;
                }
                y + x
            }
            CandleLayer::Sequence(layers) => {
                let mut y = x.clone();
                for l in layers {
                    y = l.forward(&y, train)?;
                }
                Ok(y)
            }
        }
    }
}

impl CandleMobileNetV2 {
    /// Builds the stock-candle network from the same checkpoint.
    ///
    /// # Errors
    /// As [`MobileNetV2::from_checkpoint`], plus candle errors.
    pub fn from_checkpoint(path: &Path) -> Result<CandleMobileNetV2, ModelError> {
        let vb = VarBuilder::from_tensors(checkpoint_tensors(path)?, DType::F32, &Device::Cpu);
        CandleMobileNetV2::new(vb)
    }

    /// Builds the network on `vb`, whose names are torchvision's (`features.0.0.weight`, ...):
    /// constant tensors of a checkpoint, or the variables of a map when it is to be trained.
    ///
    /// # Errors
    /// Candle errors: missing names or wrong shapes.
    pub fn new(vb: VarBuilder) -> Result<CandleMobileNetV2, ModelError> {
        CandleMobileNetV2::build(vb, false)
    }

    /// As [`CandleMobileNetV2::new`], on [`crate::nn::conv`]'s convolutions, whose backward pass
    /// is practical on CPU (for training the backbone).
    ///
    /// # Errors
    /// Candle errors: missing names or wrong shapes.
    pub fn trainable(vb: VarBuilder) -> Result<CandleMobileNetV2, ModelError> {
        CandleMobileNetV2::build(vb, true)
    }

    fn build(vb: VarBuilder, taps: bool) -> Result<CandleMobileNetV2, ModelError> {
        let conv_bn = |conv: &str,
                       bn: &str,
                       cin: usize,
                       cout: usize,
                       k: usize,
                       stride: usize,
                       groups: usize,
                       relu6: bool|
         -> Result<CandleLayer, ModelError> {
            let config = Conv2dConfig { padding: k / 2, stride, groups, ..Default::default() };
            let conv = if taps {
                let weight = vb.pp(conv).get((cout, cin / groups, k, k), "weight")?;
                CandleConv::Taps { weight, stride, groups }
            } else {
                CandleConv::Stock(candle_nn::conv2d_no_bias(cin, cout, k, config, vb.pp(conv))?)
            };
            let bn = candle_nn::batch_norm(
                cout,
                candle_nn::BatchNormConfig { eps: BN_EPS as f64, ..Default::default() },
                vb.pp(bn),
            )?;
            Ok(CandleLayer::ConvBn { conv, bn, relu6 })
        };
        let mut layers = vec![conv_bn("features.0.0", "features.0.1", 3, 32, 3, 2, 1, true)?];
        let mut index = 1;
        let mut inp = 32;
        for (t, c, n, s) in SETTINGS {
            for i in 0..n {
                let stride = if i == 0 { s } else { 1 };
                let hidden = inp * t;
                let p = format!("features.{index}.conv");
                let mut block = Vec::new();
                let mut layer = 0;
                if t != 1 {
                    block.push(conv_bn(&format!("{p}.0.0"), &format!("{p}.0.1"), inp, hidden, 1, 1, 1, true)?);
                    layer = 1;
                }
                block.push(conv_bn(
                    &format!("{p}.{layer}.0"),
                    &format!("{p}.{layer}.1"),
                    hidden,
                    hidden,
                    3,
                    stride,
                    hidden,
                    true,
                )?);
                block.push(conv_bn(
                    &format!("{p}.{}", layer + 1),
                    &format!("{p}.{}", layer + 2),
                    hidden,
                    c,
                    1,
                    1,
                    1,
                    false,
                )?);
                layers.push(if stride == 1 && inp == c {
                    CandleLayer::Residual(block)
                } else {
                    CandleLayer::Sequence(block)
                });
                inp = c;
                index += 1;
            }
        }
        layers.push(conv_bn("features.18.0", "features.18.1", 320, FEATURES, 1, 1, 1, true)?);
        Ok(CandleMobileNetV2 { layers })
    }

    /// The 1280-d features of an RGB image, normalised as ImageNet.
    ///
    /// # Errors
    /// An image smaller than 32x32; candle errors.
    pub fn features(&self, image: &image::RgbImage) -> Result<Vec<f32>, ModelError> {
        let map = normalise(image)?;
        let (h, w) = (map.height, map.width);
        let x = Tensor::from_vec(map.data, (1, h, w, 3), &Device::Cpu)?.permute((0, 3, 1, 2))?.contiguous()?;
        Ok(self.forward_t(&x, false)?.flatten_all()?.to_vec1::<f32>()?)
    }

    /// Pooled features `[batch, 1280]` of an ImageNet-normalised NCHW batch; with `train`,
    /// batch-norm uses (and updates) the batch statistics.
    ///
    /// # Errors
    /// Candle errors (wrong shapes).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        let mut y = x.clone();
        for layer in &self.layers {
            y = layer.forward(&y, train)?;
        }
        y.mean((2, 3))
    }
}

/// A checkpoint's tensors under torchvision's names (the step counters left out).
///
/// # Errors
/// As [`MobileNetV2::from_checkpoint`].
pub fn checkpoint_tensors(path: &Path) -> Result<HashMap<String, Tensor>, ModelError> {
    let mut map = HashMap::new();
    for t in canonical(read_state_dict(path)?)? {
        if t.shape.is_empty() {
            continue;
        }
        let tensor = Tensor::from_vec(t.data, t.shape.as_slice(), &Device::Cpu)?;
        map.insert(t.name, tensor);
    }
    Ok(map)
}

impl MobileNetV2 {
    /// Builds the fast network from tensors under torchvision's names (a fine-tuned backbone's
    /// safetensors), folding its batch-norms.
    ///
    /// # Errors
    /// A missing tensor or a wrong shape.
    pub fn from_named(tensors: &HashMap<String, Tensor>) -> Result<MobileNetV2, ModelError> {
        let mut ordered = Vec::new();
        for (name, shape) in layout() {
            if shape.is_empty() {
                // num_batches_tracked: not used by inference.
                ordered.push(NamedTensor { name, shape, data: vec![0.0] });
                continue;
            }
            let tensor = tensors.get(&name).ok_or_else(|| ModelError::Weights(format!("no tensor {name}")))?;
            let data = tensor.flatten_all()?.to_vec1::<f32>()?;
            ordered.push(NamedTensor { name, shape: tensor.dims().to_vec(), data });
        }
        MobileNetV2::from_tensors(ordered)
    }
}

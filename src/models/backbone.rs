//! The navigator's backbone: which network turns a frame into its token, and with which
//! weights. Frozen, a backbone only extracts features (MobileNetV2 on the fast kernels,
//! MobileNetV3-Small in candle on [`crate::nn::conv`]) and they are cached; trained with the
//! navigator (`uavnav train --fine-tune`), it runs in candle on [`crate::nn::conv`]'s
//! convolutions so gradients reach its weights, which live in a variable map of their own
//! under torchvision's names.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::angle_robust::normal;
use super::mobilenet_v2::{checkpoint_tensors, normalise, CandleMobileNetV2, MobileNetV2, ModelError};
use super::mobilenet_v3_small::MobileNetV3Small;

/// The backbones the navigator can be built on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BackboneKind {
    /// 1280-d features; ImageNet weights from DATA.md.
    #[default]
    MobilenetV2,
    /// 576-d features, the paper's backbone; no pretrained weights ship here.
    MobilenetV3Small,
}

impl BackboneKind {
    pub const ALL: [BackboneKind; 2] = [BackboneKind::MobilenetV2, BackboneKind::MobilenetV3Small];

    /// The name on the command line (`mobilenet-v2`).
    pub fn name(self) -> &'static str {
        match self {
            BackboneKind::MobilenetV2 => "mobilenet-v2",
            BackboneKind::MobilenetV3Small => "mobilenet-v3-small",
        }
    }

    /// Accepts the command-line name or the stored one (`mobilenet_v2`).
    pub fn parse(name: &str) -> Option<BackboneKind> {
        let name = name.replace('_', "-");
        BackboneKind::ALL.into_iter().find(|k| k.name() == name)
    }

    /// Width of the pooled features.
    pub fn width(self) -> usize {
        match self {
            BackboneKind::MobilenetV2 => super::mobilenet_v2::FEATURES,
            BackboneKind::MobilenetV3Small => super::mobilenet_v3_small::FEATURES,
        }
    }

    /// Human name, for summaries.
    pub fn title(self) -> &'static str {
        match self {
            BackboneKind::MobilenetV2 => "MobileNetV2",
            BackboneKind::MobilenetV3Small => "MobileNetV3-Small",
        }
    }
}

/// Tensors of a weight file: PyTorch's legacy format (MobileNetV2's ImageNet weights) or
/// safetensors (a trained backbone, or user-supplied MobileNetV3-Small weights), under
/// torchvision's names.
///
/// # Errors
/// An unreadable or malformed file, named.
pub fn weight_tensors(kind: BackboneKind, path: &Path) -> Result<HashMap<String, Tensor>, ModelError> {
    let named = |e: &dyn std::fmt::Display| ModelError::Weights(format!("{}: {e}", path.display()));
    if path.extension().is_some_and(|e| e == "safetensors") {
        return candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| named(&e));
    }
    match kind {
        BackboneKind::MobilenetV2 => checkpoint_tensors(path).map_err(|e| named(&e)),
        BackboneKind::MobilenetV3Small => Err(named(&"MobileNetV3-Small weights must be a .safetensors file")),
    }
}

/// A backbone that only extracts features.
pub enum Frozen {
    MobilenetV2(MobileNetV2),
    MobilenetV3Small(MobileNetV3Small),
}

impl Frozen {
    /// Loads a backbone from a weight file (see [`weight_tensors`]).
    ///
    /// # Errors
    /// An unreadable file, or tensors that are not the network's, with the file named.
    pub fn open(kind: BackboneKind, path: &Path) -> Result<Frozen, ModelError> {
        let named = |e: ModelError| ModelError::Weights(format!("{}: {e}", path.display()));
        if kind == BackboneKind::MobilenetV2 && path.extension().is_none_or(|e| e != "safetensors") {
            // The legacy checkpoint is matched by order and shape, whatever its names.
            return MobileNetV2::from_checkpoint(path).map(Frozen::MobilenetV2).map_err(named);
        }
        Frozen::from_tensors(kind, weight_tensors(kind, path)?).map_err(named)
    }

    /// Builds a backbone from tensors under torchvision's names.
    ///
    /// # Errors
    /// A missing tensor or a wrong shape.
    pub fn from_tensors(kind: BackboneKind, tensors: HashMap<String, Tensor>) -> Result<Frozen, ModelError> {
        Ok(match kind {
            BackboneKind::MobilenetV2 => Frozen::MobilenetV2(MobileNetV2::from_named(&tensors)?),
            BackboneKind::MobilenetV3Small => Frozen::MobilenetV3Small(MobileNetV3Small::new(
                VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu),
            )?),
        })
    }

    pub fn kind(&self) -> BackboneKind {
        match self {
            Frozen::MobilenetV2(_) => BackboneKind::MobilenetV2,
            Frozen::MobilenetV3Small(_) => BackboneKind::MobilenetV3Small,
        }
    }

    pub fn width(&self) -> usize {
        self.kind().width()
    }

    /// The pooled features of an RGB image, normalised as ImageNet.
    ///
    /// # Errors
    /// An image smaller than 32x32; candle errors.
    pub fn features(&self, image: &image::RgbImage) -> Result<Vec<f32>, ModelError> {
        match self {
            Frozen::MobilenetV2(net) => net.features(image),
            Frozen::MobilenetV3Small(net) => {
                let x = input_batch(std::slice::from_ref(image))?;
                Ok(net.forward(&x, false)?.flatten_all()?.to_vec1::<f32>()?)
            }
        }
    }
}

/// Images as an ImageNet-normalised NCHW batch; all must have the first one's size.
///
/// # Errors
/// An empty list, an image under 32x32, or images of different sizes.
pub fn input_batch(images: &[image::RgbImage]) -> Result<Tensor, ModelError> {
    let first = images.first().ok_or_else(|| ModelError::Weights("an empty batch of images".into()))?;
    let (width, height) = first.dimensions();
    let mut data = Vec::with_capacity(images.len() * (width * height * 3) as usize);
    for image in images {
        if image.dimensions() != (width, height) {
            let (w, h) = image.dimensions();
            return Err(ModelError::Weights(format!("a {w}x{h} image in a batch of {width}x{height} images")));
        }
        data.extend(normalise(image)?.data);
    }
    let nhwc = Tensor::from_vec(data, (images.len(), height as usize, width as usize, 3), &Device::Cpu)?;
    Ok(nhwc.permute((0, 3, 1, 2))?.contiguous()?)
}

enum Net {
    MobilenetV2(CandleMobileNetV2),
    MobilenetV3Small(Box<MobileNetV3Small>),
}

/// A backbone trained with the navigator: candle on [`crate::nn::conv`], its weights in `varmap`.
pub struct Trainable {
    kind: BackboneKind,
    varmap: VarMap,
    net: Net,
}

/// Makes mimalloc, the allocator of the `uavnav` binary and of the Python module, keep the
/// memory this process frees for its next allocations, for fine-tuning. A training step
/// allocates and frees activation buffers of tens of megabytes at every layer; by default
/// mimalloc hands freed memory back to the kernel 10 ms later (its purge delay), so the next
/// buffer comes back as fresh pages that the kernel zeroes on first touch. Measured on
/// MobileNetV2 (`benchmark/backbone.sh`), that costs about a third of the backward pass. The
/// price is memory that stays with the process until it exits. Call it before other threads
/// allocate: mimalloc's option setter is not thread-safe. In a process that allocates through
/// another allocator it changes nothing.
pub fn keep_freed_memory() {
    /// `mi_option_purge_delay` in mimalloc.h, the same in its v2 and v3 (the crate builds v3).
    const PURGE_DELAY: std::ffi::c_int = 15;
    extern "C" {
        // From the static mimalloc that libmimalloc-sys builds and links into this crate.
        fn mi_option_set(option: std::ffi::c_int, value: std::ffi::c_long);
    }
    // SAFETY: mi_option_set only stores an option value (-1: never purge); the signature is
    // mimalloc.h's `void mi_option_set(mi_option_t option, long value)`, with the enum passed as
    // an int.
    unsafe { mi_option_set(PURGE_DELAY, -1) }
}

fn is_running_statistic(name: &str) -> bool {
    name.ends_with("running_mean") || name.ends_with("running_var")
}

impl Trainable {
    /// A backbone with seeded starting weights (torchvision's scheme: Kaiming-normal
    /// convolutions over fan-out, unit batch-norm gains, zero biases), then, when `weights` is
    /// given, every tensor loaded from that file.
    ///
    /// # Errors
    /// An unreadable weight file, or one that lacks a tensor or has a wrong shape (named).
    pub fn new(kind: BackboneKind, weights: Option<&Path>, seed: u64) -> Result<Trainable, ModelError> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let net = match kind {
            BackboneKind::MobilenetV2 => Net::MobilenetV2(CandleMobileNetV2::trainable(vb)?),
            BackboneKind::MobilenetV3Small => Net::MobilenetV3Small(Box::new(MobileNetV3Small::new(vb)?)),
        };
        let mut backbone = Trainable { kind, varmap, net };
        backbone.initialise(seed)?;
        if let Some(path) = weights {
            backbone
                .load(&weight_tensors(kind, path)?)
                .map_err(|e| ModelError::Weights(format!("{}: {e}", path.display())))?;
        }
        Ok(backbone)
    }

    fn variables(&self) -> Result<Vec<(String, Var)>, ModelError> {
        let data = self.varmap.data().lock().map_err(|_| ModelError::Weights("variable map lock poisoned".into()))?;
        let mut named: Vec<(String, Var)> = data.iter().map(|(n, v)| (n.clone(), v.clone())).collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(named)
    }

    fn initialise(&mut self, seed: u64) -> Result<(), ModelError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for (name, var) in self.variables()? {
            let dims = var.dims().to_vec();
            let n: usize = dims.iter().product();
            let values: Vec<f32> = if dims.len() == 4 {
                // Convolution weights [out, in / groups, kh, kw]: N(0, 2 / fan_out).
                let fan_out = (dims[0] * dims[2] * dims[3]).max(1) as f32;
                let std = (2.0 / fan_out).sqrt();
                (0..n).map(|_| std * normal(&mut rng)).collect()
            } else if name.ends_with("running_var") || name.ends_with(".weight") {
                vec![1.0; n]
            } else {
                vec![0.0; n]
            };
            var.set(&Tensor::from_vec(values, dims.as_slice(), &Device::Cpu)?)?;
        }
        Ok(())
    }

    /// Sets every variable from `tensors`.
    ///
    /// # Errors
    /// A variable with no tensor of its name, or a tensor of another shape.
    pub fn load(&mut self, tensors: &HashMap<String, Tensor>) -> Result<(), ModelError> {
        for (name, var) in self.variables()? {
            let tensor = tensors.get(&name).ok_or_else(|| ModelError::Weights(format!("no tensor {name}")))?;
            if tensor.dims() != var.dims() {
                return Err(ModelError::Weights(format!(
                    "{name} has shape {:?}, the network needs {:?}",
                    tensor.dims(),
                    var.dims()
                )));
            }
            var.set(&tensor.to_dtype(DType::F32)?)?;
        }
        Ok(())
    }

    pub fn kind(&self) -> BackboneKind {
        self.kind
    }

    /// Pooled features `[batch, width]` of an ImageNet-normalised NCHW batch; with `train`,
    /// batch-norm uses and updates the batch statistics.
    ///
    /// # Errors
    /// Candle errors.
    pub fn forward(&self, x: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        match &self.net {
            Net::MobilenetV2(net) => net.forward_t(x, train),
            Net::MobilenetV3Small(net) => net.forward(x, train),
        }
    }

    /// The variables the optimiser updates (sorted by name): all but the batch-norms' running
    /// statistics, which the forward pass keeps.
    ///
    /// # Errors
    /// A poisoned variable map.
    pub fn trainable(&self) -> Result<Vec<Var>, ModelError> {
        Ok(self.variables()?.into_iter().filter(|(n, _)| !is_running_statistic(n)).map(|(_, v)| v).collect())
    }

    /// Number of trained values.
    ///
    /// # Errors
    /// A poisoned variable map.
    pub fn parameter_count(&self) -> Result<usize, ModelError> {
        Ok(self.trainable()?.iter().map(|v| v.elem_count()).sum())
    }

    /// The current weights under torchvision's names.
    ///
    /// # Errors
    /// A poisoned variable map.
    pub fn tensors(&self) -> Result<HashMap<String, Tensor>, ModelError> {
        Ok(self
            .variables()?
            .into_iter()
            .map(|(n, v)| v.as_tensor().copy().map(|t| (n, t)))
            .collect::<Result<_, _>>()?)
    }

    /// Writes the weights as safetensors (torchvision's names), through a temporary file.
    ///
    /// # Errors
    /// Candle or I/O errors.
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        let partial = path.with_extension("partial.safetensors");
        self.varmap.save(&partial)?;
        std::fs::rename(&partial, path).map_err(|e| ModelError::Weights(format!("{}: {e}", path.display())))
    }

    /// A frozen copy of the current weights, for evaluation and inference (MobileNetV2 on the
    /// fast kernels).
    ///
    /// # Errors
    /// Candle errors.
    pub fn frozen(&self) -> Result<Frozen, ModelError> {
        Frozen::from_tensors(self.kind, self.tensors()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn images(n: usize, seed: u8) -> Vec<image::RgbImage> {
        (0..n)
            .map(|i| {
                image::RgbImage::from_fn(64, 48, |x, y| {
                    let v = (x * 7 + y * 13 + i as u32 * 31 + seed as u32) as u8;
                    image::Rgb([v, v.wrapping_mul(3), 255 - v])
                })
            })
            .collect()
    }

    #[test]
    fn names_round_trip() {
        for kind in BackboneKind::ALL {
            assert_eq!(BackboneKind::parse(kind.name()), Some(kind));
            let stored = serde_json::to_string(&kind).unwrap();
            assert_eq!(BackboneKind::parse(stored.trim_matches('"')), Some(kind));
        }
        assert_eq!(BackboneKind::parse("resnet"), None);
    }

    #[test]
    fn training_reaches_the_backbone_weights_but_not_the_running_statistics() {
        let backbone = Trainable::new(BackboneKind::MobilenetV3Small, None, 3).unwrap();
        let trainable = backbone.trainable().unwrap();
        assert_eq!(backbone.parameter_count().unwrap(), 927_008);
        // 64x48: at the last stride-2 layer the map is 3 high and 4 wide, where candle's own
        // convolution backward pass fails.
        let x = input_batch(&images(2, 0)).unwrap();
        let before = backbone.tensors().unwrap();
        let features = backbone.forward(&x, true).unwrap();
        assert_eq!(features.dims(), &[2, 576]);
        let grads = features.sqr().unwrap().mean_all().unwrap().backward().unwrap();
        let reached = trainable.iter().filter(|v| grads.get(v.as_tensor()).is_some()).count();
        assert_eq!(reached, trainable.len(), "every trained variable gets a gradient");
        // A training pass moved the running statistics, and only through the forward pass.
        let after = backbone.tensors().unwrap();
        let moved = |name: &str| {
            let d = (&before[name] - &after[name]).unwrap().abs().unwrap().sum_all().unwrap();
            d.to_scalar::<f32>().unwrap() > 0.0
        };
        assert!(moved("features.0.1.running_mean"));
        assert!(!moved("features.0.0.weight"));
    }

    #[test]
    fn a_training_step_is_byte_identical_at_one_and_two_threads() {
        // Forward in training mode, backward, and the running statistics it moves: every
        // byte must not depend on how many threads split the planes and the matrix products.
        let step = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let backbone = Trainable::new(BackboneKind::MobilenetV3Small, None, 5).unwrap();
                let x = input_batch(&images(3, 4)).unwrap();
                let loss = backbone.forward(&x, true).unwrap().sqr().unwrap().mean_all().unwrap();
                let grads = loss.backward().unwrap();
                let mut bytes = Vec::new();
                for var in backbone.trainable().unwrap() {
                    let g = grads.get(var.as_tensor()).unwrap().flatten_all().unwrap();
                    bytes.extend(g.to_vec1::<f32>().unwrap().iter().flat_map(|v| v.to_le_bytes()));
                }
                let stats = backbone.tensors().unwrap();
                let mean = stats["features.0.1.running_mean"].to_vec1::<f32>().unwrap();
                bytes.extend(mean.iter().flat_map(|v| v.to_le_bytes()));
                bytes
            })
        };
        let one = step(1);
        assert!(!one.is_empty());
        assert!(one == step(2), "gradients differ between 1 and 2 threads");
    }

    #[test]
    fn seeded_start_and_saved_weights_reload_as_the_frozen_network() {
        let dir = tempfile::tempdir().unwrap();
        let a = Trainable::new(BackboneKind::MobilenetV3Small, None, 7).unwrap();
        let b = Trainable::new(BackboneKind::MobilenetV3Small, None, 7).unwrap();
        let x = input_batch(&images(1, 9)).unwrap();
        let fa = a.forward(&x, false).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let fb = b.forward(&x, false).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(fa, fb, "same seed, same weights");
        let path = dir.path().join("backbone.safetensors");
        a.save(&path).unwrap();
        let frozen = Frozen::open(BackboneKind::MobilenetV3Small, &path).unwrap();
        assert_eq!(frozen.width(), 576);
        let ff = frozen.features(&images(1, 9)[0]).unwrap();
        let max = fa.iter().zip(&ff).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max);
        assert!(max < 1e-5, "max abs difference {max}");

        // Weights of the wrong network are refused with the file and the tensor named.
        let err = Trainable::new(BackboneKind::MobilenetV2, Some(&path), 0).err().unwrap().to_string();
        assert!(err.contains("backbone.safetensors") && err.contains("features."), "{err}");
        let err = Frozen::open(BackboneKind::MobilenetV3Small, &dir.path().join("missing.safetensors"));
        assert!(err.err().unwrap().to_string().contains("missing.safetensors"));
    }
}

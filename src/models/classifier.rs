//! The classification reference model: the paper's classification baselines (MobileNetV3,
//! ResNet18, ViT-B/16 put the current frame into one of the dataset's position classes; the
//! class centroid is the position estimate) on the one ImageNet backbone available here, the
//! frozen MobileNetV2: standardised features -> Linear(width, hidden) -> ReLU ->
//! Linear(hidden, classes). Saved as `config.json` ([`ClassifierSaved`], with the class
//! centroids it was trained on, so it flies without the dataset's tables) and
//! `model.safetensors`.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::{Linear, Module, VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use super::angle_robust::{INPUT_MEAN, INPUT_SCALE};
use super::saved::{ConfigFile, SavedError};

/// The format tag of a saved classifier's `config.json`.
pub const CLASSIFIER_FORMAT: &str = "uavnav-classifier/1";

/// The head's sizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClassifierConfig {
    pub feature_dim: usize,
    pub hidden: usize,
    pub classes: usize,
}

impl ClassifierConfig {
    /// A 512-wide hidden layer over MobileNetV2's 1280 features.
    pub fn mobilenet_v2(classes: usize) -> ClassifierConfig {
        ClassifierConfig { feature_dim: 1280, hidden: 512, classes }
    }
}

/// How the classifier was trained.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClassifierOptions {
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub seed: u64,
    pub backbone_weights: String,
}

/// `config.json` of a saved classifier.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClassifierSaved {
    pub format: String,
    pub config: ClassifierConfig,
    pub options: ClassifierOptions,
    /// sha256 of the frozen backbone's weights.
    pub backbone_sha256: String,
    /// Class centroids, map metres (class i is centroid i).
    pub centroids: Vec<[f64; 2]>,
    pub dataset: String,
    pub dataset_manifest_sha256: String,
    pub epochs_done: usize,
    pub parameters: usize,
}

/// The head.
pub struct Classifier {
    pub config: ClassifierConfig,
    input_mean: Tensor,
    input_scale: Tensor,
    hidden: Linear,
    logits: Linear,
}

impl Classifier {
    /// # Errors
    /// Missing or misshapen variables.
    pub fn new(config: ClassifierConfig, vb: VarBuilder) -> candle_core::Result<Classifier> {
        Ok(Classifier {
            config,
            input_mean: vb.get(config.feature_dim, INPUT_MEAN)?,
            input_scale: vb.get(config.feature_dim, INPUT_SCALE)?,
            hidden: candle_nn::linear(config.feature_dim, config.hidden, vb.pp("hidden"))?,
            logits: candle_nn::linear(config.hidden, config.classes, vb.pp("logits"))?,
        })
    }

    /// Class logits `[batch, classes]` of features `[batch, feature_dim]`.
    ///
    /// # Errors
    /// Candle errors (a shape mismatch).
    pub fn forward(&self, features: &Tensor) -> candle_core::Result<Tensor> {
        let x = features.broadcast_sub(&self.input_mean)?.broadcast_mul(&self.input_scale)?;
        self.logits.forward(&self.hidden.forward(&x)?.relu()?)
    }
}

/// A fresh classifier with seeded weights (the navigator's initialisation), and its variables.
///
/// # Errors
/// Candle errors.
pub fn fresh(config: ClassifierConfig, seed: u64) -> candle_core::Result<(Classifier, VarMap)> {
    let varmap = VarMap::new();
    let model = Classifier::new(config, VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu))?;
    super::angle_robust::initialise(&varmap, seed)?;
    Ok((model, varmap))
}

/// Loads a saved classifier whose `config.json` has been read, reading its weights once; with
/// the sha256 of `config.json` and `model.safetensors` by file name.
///
/// # Errors
/// A malformed config, missing or malformed weights, or another model's directory.
pub fn load(
    dir: &std::path::Path,
    file: &ConfigFile,
) -> Result<(Classifier, ClassifierSaved, BTreeMap<String, String>), SavedError> {
    let saved: ClassifierSaved = file.parse(CLASSIFIER_FORMAT)?;
    if saved.centroids.len() != saved.config.classes {
        return Err(SavedError::Invalid(format!(
            "{}: {} centroids for {} classes",
            file.path().display(),
            saved.centroids.len(),
            saved.config.classes
        )));
    }
    let (model, files, _) = file.build_with_weights(dir, |vb| Classifier::new(saved.config, vb))?;
    Ok((model, saved, files))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn logits_have_one_column_per_class_and_the_seed_fixes_the_weights() {
        let config = ClassifierConfig { feature_dim: 8, hidden: 4, classes: 3 };
        let (a, _) = fresh(config, 5).unwrap();
        let (b, _) = fresh(config, 5).unwrap();
        let x = Tensor::from_vec((0..16).map(|i| i as f32 / 7.0).collect::<Vec<_>>(), (2, 8), &Device::Cpu).unwrap();
        let (la, lb) = (a.forward(&x).unwrap(), b.forward(&x).unwrap());
        assert_eq!(la.dims(), &[2, 3]);
        assert_eq!(la.to_vec2::<f32>().unwrap(), lb.to_vec2::<f32>().unwrap());
    }
}

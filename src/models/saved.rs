//! The saved form of a trained navigator, as `uavnav train` writes it and `candle:DIR` flies
//! it: `config.json` ([`ModelConfig`]: the network's [`Config`], the recipe that trained it,
//! the backbone and the dataset it came from), `model.safetensors`, and `backbone.safetensors`
//! when the backbone was trained too. Also the displacement guidance both training and flight
//! compute from positions, so the two cannot drift apart.

use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::angle_robust::{AngleRobust, Config, Variant};
use super::backbone::BackboneKind;
use super::head::{FlyingHead, PackedHead};

pub const CONFIG_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "model.safetensors";
/// The weights of a backbone trained with the navigator (torchvision's names).
pub const BACKBONE_FILE: &str = "backbone.safetensors";
/// Format 2: the layer norms pass gradients and the inputs are standardised. Format-1 models
/// were trained with their transformer frozen at its initial weights (only the heads
/// learned), so they are refused rather than silently flown.
pub const MODEL_FORMAT: &str = "uavnav-navigator/2";

/// Errors of reading a saved navigator.
#[derive(Debug, thiserror::Error)]
pub enum SavedError {
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("{path}: {reason}")]
    Io { path: PathBuf, reason: String },
    #[error("{0}")]
    Invalid(String),
}

/// What to train and how.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainOptions {
    pub variant: Variant,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    /// Cosine warm restarts: first period and its growth factor, in epochs.
    pub t0: usize,
    pub t_mult: usize,
    pub seed: u64,
    /// The backbone network.
    #[serde(default)]
    pub backbone: BackboneKind,
    /// Its weights (legacy PyTorch or safetensors); `None` only when it trains from scratch.
    pub backbone_weights: Option<String>,
    /// Train the backbone with the navigator instead of freezing it.
    #[serde(default)]
    pub fine_tune: bool,
    /// Largest random turn of a training window's displacement guidance, degrees (0: none).
    #[serde(default)]
    pub displacement_noise_deg: f64,
    /// Noisy-expert rollouts over the train routes, rendered by the simulator (none by default).
    #[serde(default)]
    pub rollouts: RolloutOptions,
    /// A trained navigator of the same configuration whose weights training starts from
    /// (instead of a seeded initialisation), as a DAgger iteration continues the last model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<String>,
}

/// How the expert flies.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RolloutOptions {
    /// Rollouts per train route (0: none).
    pub per_route: usize,
    /// Standard deviation of the heading noise, degrees; the noise is AR(1) with
    /// coefficient 0.8, so the expert wanders off the route and has to come back.
    pub heading_noise_deg: f64,
    /// Largest wind per step, metres (random or one-way per rollout, as the benchmark's sets).
    pub wind_m_per_step: f64,
    /// Largest relative altitude change per step.
    pub altitude_fraction: f64,
    /// Share of rollouts flown under one random image effect.
    pub effect_share: f64,
    pub step_m: f64,
    pub start_jitter_m: f64,
    pub max_steps: u32,
    /// The orthophoto, when the dataset's recorded map path does not resolve from here.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map: Option<String>,
    /// Views beyond the end: a flight that reaches the end keeps its heading for a uniform
    /// draw of 1 to this many steps before it turns back (0: it stops there).
    #[serde(default)]
    pub overshoot_steps: u32,
    /// DAgger: trained navigators (model directories) flown over the train routes, their own
    /// headings steering, every visited view labelled with the oracle's heading.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub dagger: Vec<String>,
    /// Flights per train route of each DAgger navigator.
    #[serde(default = "one")]
    pub dagger_per_route: usize,
    /// Share of a DAgger flight's steps on which the oracle's heading is flown instead of the
    /// navigator's (DAgger's beta; 0: the navigator alone).
    #[serde(default)]
    pub dagger_beta: f64,
    /// A DAgger flight ends once it is this far from the planned route (past the end: from the
    /// end), where a label toward the route would teach little.
    #[serde(default = "corridor")]
    pub dagger_corridor_m: f64,
}

fn corridor() -> f64 {
    300.0
}

fn one() -> usize {
    1
}

impl Default for RolloutOptions {
    fn default() -> Self {
        RolloutOptions {
            per_route: 0,
            heading_noise_deg: 25.0,
            wind_m_per_step: 5.0,
            altitude_fraction: 0.3,
            effect_share: 0.5,
            step_m: 30.0,
            start_jitter_m: 25.0,
            max_steps: 250,
            map: None,
            overshoot_steps: 0,
            dagger: Vec::new(),
            dagger_per_route: 1,
            dagger_beta: 0.0,
            dagger_corridor_m: corridor(),
        }
    }
}

/// The JSON beside the weights: everything needed to rebuild and to resume.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    pub format: String,
    pub config: Config,
    pub options: TrainOptions,
    pub backbone: String,
    /// sha256 of the weights the backbone started from (empty when trained from scratch).
    pub backbone_sha256: String,
    /// The backbone was trained too: its weights are in [`BACKBONE_FILE`].
    #[serde(default)]
    pub backbone_trained: bool,
    #[serde(default)]
    pub backbone_parameters: usize,
    pub dataset: String,
    pub dataset_manifest_sha256: String,
    /// Epochs completed.
    pub epochs_done: usize,
    pub parameters: usize,
    /// Frames of expert rollouts trained on beside the dataset's.
    #[serde(default)]
    pub rollout_frames: usize,
}

/// Running sums of the unit moves between consecutive window frames; the last frame and the
/// end token get no move of their own (PAPER.md's displacement guidance).
pub fn displacement_guidance(positions: &[(f64, f64)]) -> Vec<[f32; 2]> {
    let k = positions.len();
    let mut out = vec![[0.0f32; 2]; k + 1];
    let mut sum = [0.0f32; 2];
    for i in 0..k {
        if i + 1 < k {
            let (dx, dy) = (positions[i + 1].0 - positions[i].0, positions[i + 1].1 - positions[i].1);
            let n = dx.hypot(dy);
            if n > 1e-9 {
                sum[0] += (dx / n) as f32;
                sum[1] += (dy / n) as f32;
            }
        }
        out[i] = sum;
    }
    out[k] = sum;
    out
}

/// The last K frames a navigator has seen in flight (features and dead-reckoned positions,
/// oldest first), turned into its inputs for one step exactly as training builds a window: a
/// short history padded with its first frame, then the end frame's token.
#[derive(Debug, Clone, Default)]
pub struct StepWindow {
    frames: std::collections::VecDeque<(Vec<f32>, (f64, f64))>,
}

impl StepWindow {
    pub fn clear(&mut self) {
        self.frames.clear();
    }

    /// Adds the step's frame, dropping frames older than the last `k`.
    pub fn push(&mut self, features: Vec<f32>, position: (f64, f64), k: usize) {
        self.frames.push_back((features, position));
        while self.frames.len() > k.max(1) {
            self.frames.pop_front();
        }
    }

    /// The heading (degrees, clockwise from north) `head` commands for this window and `end`;
    /// the window holds each frame's part ([`FlyingHead::frame_parts`]), `end` the end frame's.
    ///
    /// # Errors
    /// An empty window, or parts of another width than the navigator's.
    pub fn heading(&self, head: &FlyingHead, end: &[f32]) -> Result<f64, String> {
        let (parts, moves) = self.tokens(head, end)?;
        Ok(heading_deg(&head.angles(&parts, &moves)))
    }

    /// The window's tokens as [`FlyingHead::angles`] reads them: each token's frame part (a
    /// short history repeats its first frame), then the end's, and their displacement guidance.
    ///
    /// # Errors
    /// As [`StepWindow::heading`].
    pub fn tokens(&self, head: &FlyingHead, end: &[f32]) -> Result<(Vec<f32>, Vec<f32>), String> {
        if self.frames.is_empty() {
            return Err("a step window without frames".into());
        }
        let k = head.config.frames;
        let width = head.config.width;
        if end.len() != width || self.frames.iter().any(|(f, _)| f.len() != width) {
            return Err(format!("frame parts of another width than the navigator's {width}"));
        }
        let n = self.frames.len();
        let window: Vec<&(Vec<f32>, (f64, f64))> = (0..k).map(|j| &self.frames[(j + n).saturating_sub(k)]).collect();
        let mut parts = Vec::with_capacity((k + 1) * width);
        for (f, _) in &window {
            parts.extend_from_slice(f);
        }
        parts.extend_from_slice(end);
        let positions: Vec<(f64, f64)> = window.iter().map(|(_, p)| *p).collect();
        Ok((parts, displacement_guidance(&positions).into_iter().flatten().collect()))
    }
}

/// The heading (degrees, clockwise from north) of one window's (sin, cos).
pub fn heading_deg(angle: &[f32]) -> f64 {
    (angle[0] as f64).atan2(angle[1] as f64).to_degrees()
}

/// The largest model file read (a navigator's weights are 42 MB, MobileNetV2's 14 MB).
pub const MAX_MODEL_FILE_BYTES: u64 = 2 << 30;

/// Reads a model file whole, at most [`MAX_MODEL_FILE_BYTES`], with the sha256 of those bytes:
/// what a run or a training records as the model it read is what it loaded.
///
/// # Errors
/// A file that cannot be read, or one larger than the bound.
pub fn read_bounded(path: &Path) -> Result<(Vec<u8>, String), SavedError> {
    read_at_most(path, MAX_MODEL_FILE_BYTES)
}

fn read_at_most(path: &Path, limit: u64) -> Result<(Vec<u8>, String), SavedError> {
    let io = |e: std::io::Error| SavedError::Io { path: path.to_path_buf(), reason: e.to_string() };
    let mut bytes = Vec::new();
    std::fs::File::open(path).map_err(io)?.take(limit + 1).read_to_end(&mut bytes).map_err(io)?;
    if bytes.len() as u64 > limit {
        return Err(SavedError::Io {
            path: path.to_path_buf(),
            reason: format!("larger than the {limit} bytes a model file may have"),
        });
    }
    let sha256 = crate::dataset::manifest::hex(&Sha256::digest(&bytes));
    Ok((bytes, sha256))
}

/// The tensors of a safetensors weights file, read once, and the file's sha256.
///
/// # Errors
/// As [`read_bounded`], or bytes that are not safetensors.
pub fn read_weights(path: &Path) -> Result<(HashMap<String, Tensor>, String), SavedError> {
    let (bytes, sha256) = read_bounded(path)?;
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
        .map_err(|e| SavedError::Invalid(format!("{}: {e}", path.display())))?;
    Ok((tensors, sha256))
}

/// Sets every variable of `varmap` from the tensor of its name in `tensors` (others are
/// ignored), as `VarMap::load` does from a file.
///
/// # Errors
/// A variable with no tensor, or with one of another shape or type: the reason.
pub fn assign(varmap: &VarMap, tensors: &HashMap<String, Tensor>) -> Result<(), String> {
    let data = varmap.data().lock().map_err(|_| "variable map lock poisoned".to_string())?;
    for (name, var) in data.iter() {
        let tensor = tensors.get(name).ok_or_else(|| format!("no variable {name}"))?;
        if tensor.dims() != var.dims() {
            return Err(format!("{name} has shape {:?}, the network's is {:?}", tensor.dims(), var.dims()));
        }
        var.set(tensor).map_err(|e| format!("{name}: {e}"))?;
    }
    Ok(())
}

/// A model directory's `config.json`, read once within the bound: its bytes, their sha256,
/// and the format tag they carry (which kind of model the directory holds).
pub struct ConfigFile {
    path: PathBuf,
    bytes: Vec<u8>,
    pub sha256: String,
    pub format: String,
}

impl ConfigFile {
    /// # Errors
    /// A missing or unreadable file, one larger than the bound, or one without a format tag.
    pub fn read(dir: &Path) -> Result<ConfigFile, SavedError> {
        #[derive(Deserialize)]
        struct Tagged {
            format: String,
        }
        let path = dir.join(CONFIG_FILE);
        let (bytes, sha256) = read_bounded(&path)?;
        let format = serde_json::from_slice::<Tagged>(&bytes)
            .map_err(|e| SavedError::Invalid(format!("{}: no format tag: {e}", path.display())))?
            .format;
        Ok(ConfigFile { path, bytes, sha256, format })
    }

    /// Where the config was read from, for errors about its contents.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The config, once it is known to be of format `expected`.
    ///
    /// # Errors
    /// Another format (a model of another kind or version), or malformed JSON.
    pub fn parse<T: serde::de::DeserializeOwned>(&self, expected: &str) -> Result<T, SavedError> {
        if self.format != expected {
            return Err(SavedError::Invalid(format!(
                "{}: format {:?}, expected {expected:?} (retrain the model with this version)",
                self.path.display(),
                self.format
            )));
        }
        serde_json::from_slice(&self.bytes).map_err(|e| SavedError::Invalid(format!("{}: {e}", self.path.display())))
    }

    /// Builds a network with `build` and sets its variables from the directory's
    /// `model.safetensors`, read once; with the sha256 of this config and of those weights, by
    /// file name.
    ///
    /// # Errors
    /// Unreadable weights, or weights that do not fit the network.
    pub fn build_with_weights<T>(
        &self,
        dir: &Path,
        build: impl FnOnce(VarBuilder) -> candle_core::Result<T>,
    ) -> Result<(T, BTreeMap<String, String>, VarMap), SavedError> {
        let path = dir.join(WEIGHTS_FILE);
        let (tensors, weights_sha256) = read_weights(&path)?;
        let varmap = VarMap::new();
        let model = build(VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu))?;
        assign(&varmap, &tensors).map_err(|reason| SavedError::Invalid(format!("{}: {reason}", path.display())))?;
        let files = BTreeMap::from([
            (CONFIG_FILE.to_string(), self.sha256.clone()),
            (WEIGHTS_FILE.to_string(), weights_sha256),
        ]);
        Ok((model, files, varmap))
    }
}

/// A navigator's `config.json`, checked to be of this version's format, and its sha256.
///
/// # Errors
/// Missing, unreadable, malformed, or of another format.
pub fn read_config(dir: &Path) -> Result<(ModelConfig, String), SavedError> {
    let file = ConfigFile::read(dir)?;
    Ok((file.parse(MODEL_FORMAT)?, file.sha256))
}

/// A trained navigator as loaded from its directory.
pub struct Loaded {
    pub model: AngleRobust,
    /// The same weights packed for flights.
    pub flying: FlyingHead,
    pub config: ModelConfig,
    /// The sha256 of `config.json` and `model.safetensors`, of the bytes the model was built
    /// from, by file name.
    pub files: BTreeMap<String, String>,
}

/// Loads a trained navigator from its directory, reading each file once.
///
/// # Errors
/// Missing or malformed config or weights.
pub fn load(dir: &Path) -> Result<Loaded, SavedError> {
    load_config_file(dir, &ConfigFile::read(dir)?)
}

/// As [`load`], with the directory's `config.json` already read.
///
/// # Errors
/// As [`load`].
pub fn load_config_file(dir: &Path, file: &ConfigFile) -> Result<Loaded, SavedError> {
    let config: ModelConfig = file.parse(MODEL_FORMAT)?;
    let (model, files, varmap) = file.build_with_weights(dir, |vb| AngleRobust::new(config.config.clone(), vb))?;
    let flying = PackedHead::from_varmap(&config.config, &varmap)
        .map_err(|e| SavedError::Invalid(format!("{}: {e}", dir.join(WEIGHTS_FILE).display())))?
        .flying();
    Ok(Loaded { model, flying, config, files })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_model_file_is_read_once_within_its_bound_and_hashed_as_read() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w");
        std::fs::write(&path, b"0123456789").unwrap();
        let (bytes, sha256) = read_at_most(&path, 10).unwrap();
        assert_eq!(bytes, b"0123456789");
        assert_eq!(sha256, crate::dataset::manifest::sha256_file(&path).unwrap().0);
        let err = read_at_most(&path, 9).err().unwrap().to_string();
        assert!(err.contains("larger than the 9 bytes") && err.contains(&path.display().to_string()), "{err}");
        assert!(read_weights(&path).err().unwrap().to_string().contains(&path.display().to_string()));
    }

    #[test]
    fn assign_names_a_missing_or_misshapen_variable() {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        vb.get_with_hints(3, "x", candle_nn::Init::Const(0.0)).unwrap();
        let ones = |n: usize| Tensor::ones(n, DType::F32, &Device::Cpu).unwrap();
        assert_eq!(assign(&varmap, &HashMap::new()).unwrap_err(), "no variable x");
        let err = assign(&varmap, &HashMap::from([("x".to_string(), ones(2))])).unwrap_err();
        assert!(err.contains("x has shape [2], the network's is [3]"), "{err}");
        assign(&varmap, &HashMap::from([("x".to_string(), ones(3)), ("y".to_string(), ones(1))])).unwrap();
        let x = varmap.data().lock().unwrap()["x"].as_tensor().to_vec1::<f32>().unwrap();
        assert_eq!(x, vec![1.0; 3]);
    }

    #[test]
    fn a_config_says_its_kind_and_one_of_another_kind_or_version_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let config = dir.path().join(CONFIG_FILE);
        std::fs::write(&config, br#"{"format": "uavnav-navigator/1", "config": {}}"#).unwrap();
        let file = ConfigFile::read(dir.path()).unwrap();
        assert_eq!(file.format, "uavnav-navigator/1");
        assert_eq!(file.sha256, crate::dataset::manifest::sha256_file(&config).unwrap().0);
        let err = load_config_file(dir.path(), &file).err().unwrap().to_string();
        assert!(err.contains(r#"format "uavnav-navigator/1", expected "uavnav-navigator/2""#), "{err}");
        assert!(err.contains(&config.display().to_string()), "{err}");
        std::fs::write(&config, br#"{"config": {}}"#).unwrap();
        let err = ConfigFile::read(dir.path()).err().unwrap().to_string();
        assert!(err.contains("no format tag") && err.contains(&config.display().to_string()), "{err}");
        std::fs::write(&config, br#"{"format": "uavnav-navigator/2", "config": 3}"#).unwrap();
        let err = load(dir.path()).err().unwrap().to_string();
        assert!(err.contains(&config.display().to_string()) && err.contains("invalid type"), "{err}");
    }

    #[test]
    fn displacement_guidance_is_a_running_sum_of_unit_moves() {
        let d = displacement_guidance(&[(0.0, 0.0), (30.0, 0.0), (30.0, 10.0)]);
        assert_eq!(d, vec![[1.0, 0.0], [1.0, 1.0], [1.0, 1.0], [1.0, 1.0]]);
        // Padding (repeated first frame) adds nothing.
        let d = displacement_guidance(&[(5.0, 5.0), (5.0, 5.0), (35.0, 5.0)]);
        assert_eq!(d[0], [0.0, 0.0]);
        assert_eq!(d[1], [1.0, 0.0]);
    }

    #[test]
    fn a_step_window_steers_as_the_candle_model_does_on_the_same_tokens() {
        use crate::models::angle_robust::fresh;
        let config = Config {
            frames: 4,
            feature_dim: 10,
            width: 16,
            depth: 2,
            heads: 2,
            ffn: 32,
            dropout: 0.1,
            classes: 3,
            ..Config::paper(Variant::AngleRobust, 3)
        };
        let (model, varmap) = fresh(config.clone(), 4).unwrap();
        let flying = PackedHead::from_varmap(&config, &varmap).unwrap().flying();
        let feature = |i: usize| (0..10).map(|j| ((i * 7 + j * 3) % 11) as f32 / 5.0).collect::<Vec<f32>>();
        let end = feature(99);
        let (mut features, mut window) = (Vec::new(), StepWindow::default());
        // Two frames (a short history, padded with the first), then six (the window slides).
        for n in 1..=6 {
            let position = (3.0 * n as f64, -2.0 * (n * n) as f64);
            features.push((feature(n), position));
            window.push(flying.frame_parts(&feature(n)), position, config.frames);
            if n != 2 && n != 6 {
                continue;
            }
            let k = config.frames;
            let rows: Vec<&(Vec<f32>, (f64, f64))> =
                (0..k).map(|j| &features[(j + features.len()).saturating_sub(k)]).collect();
            let tokens: Vec<f32> = rows.iter().flat_map(|(f, _)| f.clone()).chain(end.clone()).collect();
            let moves: Vec<f32> = displacement_guidance(&rows.iter().map(|(_, p)| *p).collect::<Vec<_>>())
                .into_iter()
                .flatten()
                .collect();
            let x = Tensor::from_vec(tokens, (1, k + 1, 10), &Device::Cpu).unwrap();
            let d = Tensor::from_vec(moves, (1, k + 1, 2), &Device::Cpu).unwrap();
            let a = model.forward(&x, &d, None).unwrap().angle.to_vec2::<f32>().unwrap();
            let want = (a[0][0] as f64).atan2(a[0][1] as f64).to_degrees();
            let got = window.heading(&flying, &flying.frame_parts(&end)).unwrap();
            assert!((got - want).abs() < 1e-3, "after {n} frames: {got} against {want}");
        }
        assert!(window.heading(&flying, &end[..9]).unwrap_err().contains("width"));
    }
}

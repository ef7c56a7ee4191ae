//! The `candle:DIR` backend: a model trained by `uavnav train` behind the adapter, either the
//! navigator (each step costs one backbone pass: the features of the last K frames are kept
//! between steps, and the end frame's are computed once per flight) or the classification
//! reference model (the frame's predicted class's centroid is the position estimate). The
//! directory's `config.json` says which.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{Device, Tensor};

use super::{
    class_centroids, Answer, BatchPolicy, Briefing, Needs, Observation, Policy, PolicyError, PolicyFactory, Ranked,
};
use crate::dataset::manifest::sha256_file;
use crate::geo::MapPoint;
use crate::models::backbone::{BackboneKind, Frozen};
use crate::models::classifier::{self, Classifier, CLASSIFIER_FORMAT};
use crate::models::head::FlyingHead;
use crate::models::saved::{
    heading_deg, load_config_file, read_weights, ConfigFile, Loaded, ModelConfig, SavedError, StepWindow, BACKBONE_FILE,
};

struct Shared {
    name: String,
    files: BTreeMap<String, String>,
    backbone: Frozen,
    head: FlyingHead,
    config: ModelConfig,
}

impl Shared {
    /// A frame's share of the navigator's first-layer tokens: its backbone pass, then
    /// [`FlyingHead::frame_parts`].
    fn part_of(&self, image: &image::RgbImage) -> Result<Vec<f32>, PolicyError> {
        let features = self.backbone.features(image).map_err(model_error)?;
        Ok(self.head.frame_parts(&features))
    }
}

/// Opens a model directory of `uavnav train`, whichever model it holds.
///
/// # Errors
/// As [`NavigatorFactory::open`] or [`ClassifierFactory::open`].
pub fn open(dir: &Path, backbone_override: Option<&Path>) -> Result<Box<dyn PolicyFactory>, PolicyError> {
    // Read once (within the bound a submitted file gets): its format says which model it is.
    let config = ConfigFile::read(dir).map_err(|e| PolicyError::Start(e.to_string()))?;
    if config.format == CLASSIFIER_FORMAT {
        Ok(Box::new(ClassifierFactory::open(dir, &config, backbone_override)?))
    } else {
        Ok(Box::new(NavigatorFactory::open(dir, &config, backbone_override)?))
    }
}

/// Opens backbone weights and checks they are the ones a model was trained with.
fn verified_backbone(kind: BackboneKind, weights: &Path, sha256: &str, dir: &Path) -> Result<Frozen, PolicyError> {
    let (sha, _) = sha256_file(weights).map_err(|e| PolicyError::Start(format!("backbone weights: {e}")))?;
    if sha != sha256 {
        return Err(PolicyError::Start(format!(
            "{}: not the backbone {} was trained with",
            weights.display(),
            dir.display()
        )));
    }
    Frozen::open(kind, weights).map_err(|e| PolicyError::Start(e.to_string()))
}

fn leaf_name(dir: &Path) -> String {
    dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
}

/// Loads a model directory once; every worker's policy shares it.
pub struct NavigatorFactory {
    shared: Arc<Shared>,
}

impl NavigatorFactory {
    /// # Errors
    /// A model directory that cannot be loaded, or backbone weights that are missing or not
    /// the ones it was trained with.
    pub fn open(
        dir: &Path,
        file: &ConfigFile,
        backbone_override: Option<&Path>,
    ) -> Result<NavigatorFactory, PolicyError> {
        let start = |e: SavedError| PolicyError::Start(e.to_string());
        let Loaded { flying: head, config, mut files, .. } = load_config_file(dir, file).map_err(start)?;
        let kind = BackboneKind::parse(&config.backbone)
            .ok_or_else(|| PolicyError::Start(format!("{}: unknown backbone {:?}", dir.display(), config.backbone)))?;
        if config.backbone_trained {
            // Trained with the navigator: its weights are the model's own, read once within
            // the bound and hashed as read, as the navigator's are.
            let path = dir.join(BACKBONE_FILE);
            let (tensors, sha256) = read_weights(&path).map_err(start)?;
            let backbone = Frozen::from_tensors(kind, tensors)
                .map_err(|e| PolicyError::Start(format!("{}: {e}", path.display())))?;
            files.insert(BACKBONE_FILE.to_string(), sha256);
            return NavigatorFactory::with_backbone(dir, head, config, files, backbone);
        }
        let weights = backbone_override
            .map(Path::to_path_buf)
            .or_else(|| config.options.backbone_weights.as_ref().map(PathBuf::from))
            .ok_or_else(|| PolicyError::Start(format!("{}: the model names no backbone weights", dir.display())))?;
        let backbone = verified_backbone(kind, &weights, &config.backbone_sha256, dir)?;
        NavigatorFactory::with_backbone(dir, head, config, files, backbone)
    }

    fn with_backbone(
        dir: &Path,
        head: FlyingHead,
        config: ModelConfig,
        files: BTreeMap<String, String>,
        backbone: Frozen,
    ) -> Result<NavigatorFactory, PolicyError> {
        if backbone.width() != config.config.feature_dim {
            return Err(PolicyError::Start(format!(
                "{}: a {}-d backbone for a navigator of {}-d tokens",
                dir.display(),
                backbone.width(),
                config.config.feature_dim
            )));
        }
        let name = format!("candle:{}", leaf_name(dir));
        // `files` holds the digests of the bytes the model's own files were loaded from.
        // Frozen backbone weights outside the directory are covered by `config.json`, which
        // holds their sha256 (checked above).
        Ok(NavigatorFactory { shared: Arc::new(Shared { name, files, backbone, head, config }) })
    }
}

impl PolicyFactory for NavigatorFactory {
    fn name(&self) -> String {
        self.shared.name.clone()
    }
    fn needs(&self) -> Needs {
        Needs::default()
    }
    fn model_files(&self) -> BTreeMap<String, String> {
        self.shared.files.clone()
    }
    fn create_batch(&self, slots: usize) -> Option<Result<Box<dyn BatchPolicy>, PolicyError>> {
        let flights = (0..slots).map(|_| (StepWindow::default(), Vec::new())).collect();
        Some(Ok(Box::new(Navigators { shared: self.shared.clone(), flights })))
    }
    fn create(&self) -> Result<Box<dyn Policy>, PolicyError> {
        Ok(Box::new(Navigator { shared: self.shared.clone(), frames: StepWindow::default(), end: Vec::new() }))
    }
}

struct Navigator {
    shared: Arc<Shared>,
    /// Features and dead-reckoned positions of the last K frames.
    frames: StepWindow,
    /// The end frame's part of the first layer's tokens.
    end: Vec<f32>,
}

fn model_error(e: impl std::fmt::Display) -> PolicyError {
    PolicyError::Io(format!("model: {e}"))
}

impl Policy for Navigator {
    fn reset(&mut self, briefing: &Briefing) -> Result<(), PolicyError> {
        self.frames.clear();
        self.end = self.shared.part_of(&briefing.end_frame)?;
        Ok(())
    }

    fn step(&mut self, observation: &Observation) -> Result<Answer, PolicyError> {
        let current = observation.current().ok_or_else(|| PolicyError::Io("no frame".into()))?;
        let p = current.position_dr;
        self.frames.push(self.shared.part_of(&current.image)?, (p.x_m, p.y_m), self.shared.config.config.frames);
        let heading_deg = self.frames.heading(&self.shared.head, &self.end).map_err(model_error)?;
        Ok(Answer::Heading { heading_deg })
    }
}

/// The navigator for flights stepped together: each slot's window and end frame part; a step
/// runs the new frames' backbone passes in parallel, then one pass of the head over every
/// window ([`FlyingHead::angles`], whose rows do not depend on each other).
struct Navigators {
    shared: Arc<Shared>,
    flights: Vec<(StepWindow, Vec<f32>)>,
}

impl BatchPolicy for Navigators {
    fn reset(&mut self, slot: usize, briefing: &Briefing) -> Result<(), PolicyError> {
        let (window, end) =
            self.flights.get_mut(slot).ok_or_else(|| PolicyError::Io(format!("no flight slot {slot}")))?;
        window.clear();
        *end = self.shared.part_of(&briefing.end_frame)?;
        Ok(())
    }

    fn step(&mut self, steps: &[(usize, Observation<'_>)]) -> Vec<Result<Answer, PolicyError>> {
        use rayon::prelude::*;
        let shared = &self.shared;
        // Each flight's new frame part and its dead-reckoned position.
        let frames: Vec<Result<_, PolicyError>> = steps
            .par_iter()
            .map(|(_, observation)| {
                let current = observation.current().ok_or_else(|| PolicyError::Io("no frame".into()))?;
                Ok((shared.part_of(&current.image)?, (current.position_dr.x_m, current.position_dr.y_m)))
            })
            .collect();
        let k = shared.config.config.frames;
        let mut answers: Vec<Result<Answer, PolicyError>> = Vec::with_capacity(steps.len());
        let (mut parts, mut moves, mut asked) = (Vec::new(), Vec::new(), Vec::new());
        for ((slot, _), frame) in steps.iter().zip(frames) {
            let tokens = frame.and_then(|(part, position)| {
                let (window, end) =
                    self.flights.get_mut(*slot).ok_or_else(|| PolicyError::Io(format!("no flight slot {slot}")))?;
                window.push(part, position, k);
                window.tokens(&shared.head, end).map_err(model_error)
            });
            match tokens {
                Ok((p, m)) => {
                    parts.extend(p);
                    moves.extend(m);
                    asked.push(answers.len());
                    answers.push(Ok(Answer::Heading { heading_deg: f64::NAN }));
                }
                Err(e) => answers.push(Err(e)),
            }
        }
        if !asked.is_empty() {
            let angles = shared.head.angles(&parts, &moves);
            for (&at, angle) in asked.iter().zip(angles.chunks_exact(2)) {
                answers[at] = Ok(Answer::Heading { heading_deg: heading_deg(angle) });
            }
        }
        answers
    }
}

struct ClassifierShared {
    name: String,
    files: BTreeMap<String, String>,
    backbone: Frozen,
    model: Classifier,
    centroids: Vec<MapPoint>,
}

/// The classification reference model of `uavnav train --model classifier`.
pub struct ClassifierFactory {
    shared: Arc<ClassifierShared>,
}

impl ClassifierFactory {
    /// # Errors
    /// A directory that cannot be loaded, or backbone weights that are missing or not the
    /// ones it was trained with.
    pub fn open(
        dir: &Path,
        file: &ConfigFile,
        backbone_override: Option<&Path>,
    ) -> Result<ClassifierFactory, PolicyError> {
        let (model, saved, files) = classifier::load(dir, file).map_err(|e| PolicyError::Start(e.to_string()))?;
        let weights =
            backbone_override.map_or_else(|| PathBuf::from(&saved.options.backbone_weights), Path::to_path_buf);
        let backbone = verified_backbone(BackboneKind::MobilenetV2, &weights, &saved.backbone_sha256, dir)?;
        if backbone.width() != saved.config.feature_dim {
            return Err(PolicyError::Start(format!(
                "{}: a {}-d backbone for a classifier of {}-d features",
                dir.display(),
                backbone.width(),
                saved.config.feature_dim
            )));
        }
        let centroids = saved.centroids.iter().map(|c| MapPoint::new(c[0], c[1])).collect();
        let name = format!("candle:{}", leaf_name(dir));
        Ok(ClassifierFactory { shared: Arc::new(ClassifierShared { name, files, backbone, model, centroids }) })
    }
}

impl PolicyFactory for ClassifierFactory {
    fn name(&self) -> String {
        self.shared.name.clone()
    }
    fn needs(&self) -> Needs {
        Needs::default()
    }
    fn model_files(&self) -> BTreeMap<String, String> {
        self.shared.files.clone()
    }
    fn create(&self) -> Result<Box<dyn Policy>, PolicyError> {
        Ok(Box::new(ClassifierPolicy { shared: self.shared.clone() }))
    }
}

struct ClassifierPolicy {
    shared: Arc<ClassifierShared>,
}

impl Policy for ClassifierPolicy {
    fn reset(&mut self, _briefing: &Briefing) -> Result<(), PolicyError> {
        Ok(())
    }

    fn step(&mut self, observation: &Observation) -> Result<Answer, PolicyError> {
        Ok(self.step_ranked(observation, 1)?.answer)
    }

    fn step_ranked(&mut self, observation: &Observation, k: usize) -> Result<Ranked, PolicyError> {
        let current = observation.current().ok_or_else(|| PolicyError::Io("no frame".into()))?;
        let features = self.shared.backbone.features(&current.image).map_err(model_error)?;
        let x = Tensor::from_vec(features, (1, self.shared.backbone.width()), &Device::Cpu).map_err(model_error)?;
        let logits =
            self.shared.model.forward(&x).and_then(|l| l.flatten_all()?.to_vec1::<f32>()).map_err(model_error)?;
        let positions = class_centroids(&logits, &self.shared.centroids, k)?;
        Ok(Ranked { answer: Answer::Position { position: positions[0] }, positions })
    }
}

//! The `candle:DIR` backend: a trained navigator (see `uavnav train`) behind the adapter. Each
//! step costs one backbone pass: the features of the last K frames are kept between steps, and
//! the end frame's are computed once per flight.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{Device, Tensor};

use super::{Answer, Briefing, Needs, Observation, Policy, PolicyError, PolicyFactory};
use crate::dataset::manifest::sha256_file;
use crate::geo::MapPoint;
use crate::models::angle_robust::AngleRobust;
use crate::models::backbone::{BackboneKind, Frozen};
use crate::models::saved::{displacement_guidance, load, ModelConfig, BACKBONE_FILE};

struct Shared {
    name: String,
    backbone: Frozen,
    model: AngleRobust,
    config: ModelConfig,
}

/// Loads a model directory once; every worker's policy shares it.
pub struct NavigatorFactory {
    shared: Arc<Shared>,
}

impl NavigatorFactory {
    /// # Errors
    /// A model directory that cannot be loaded, or backbone weights that are missing or not
    /// the ones it was trained with.
    pub fn open(dir: &Path, backbone_override: Option<&Path>) -> Result<NavigatorFactory, PolicyError> {
        let (model, config) = load(dir).map_err(|e| PolicyError::Start(e.to_string()))?;
        let kind = BackboneKind::parse(&config.backbone)
            .ok_or_else(|| PolicyError::Start(format!("{}: unknown backbone {:?}", dir.display(), config.backbone)))?;
        let backbone = if config.backbone_trained {
            // Trained with the navigator: its weights are the model's own.
            Frozen::open(kind, &dir.join(BACKBONE_FILE))
        } else {
            let weights = backbone_override
                .map(Path::to_path_buf)
                .or_else(|| config.options.backbone_weights.as_ref().map(PathBuf::from))
                .ok_or_else(|| PolicyError::Start(format!("{}: the model names no backbone weights", dir.display())))?;
            let (sha, _) = sha256_file(&weights).map_err(|e| PolicyError::Start(format!("backbone weights: {e}")))?;
            if sha != config.backbone_sha256 {
                return Err(PolicyError::Start(format!(
                    "{}: not the backbone the model was trained with",
                    weights.display()
                )));
            }
            Frozen::open(kind, &weights)
        }
        .map_err(|e| PolicyError::Start(e.to_string()))?;
        if backbone.width() != config.config.feature_dim {
            return Err(PolicyError::Start(format!(
                "{}: a {}-d backbone for a navigator of {}-d tokens",
                dir.display(),
                backbone.width(),
                config.config.feature_dim
            )));
        }
        let leaf = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        Ok(NavigatorFactory { shared: Arc::new(Shared { name: format!("candle:{leaf}"), backbone, model, config }) })
    }
}

impl PolicyFactory for NavigatorFactory {
    fn name(&self) -> String {
        self.shared.name.clone()
    }
    fn needs(&self) -> Needs {
        Needs::default()
    }
    fn create(&self) -> Result<Box<dyn Policy>, PolicyError> {
        Ok(Box::new(Navigator { shared: self.shared.clone(), frames: VecDeque::new(), end: Vec::new() }))
    }
}

struct Navigator {
    shared: Arc<Shared>,
    /// Features and dead-reckoned positions of the last K frames, oldest first.
    frames: VecDeque<(Vec<f32>, MapPoint)>,
    end: Vec<f32>,
}

fn model_error(e: impl std::fmt::Display) -> PolicyError {
    PolicyError::Io(format!("model: {e}"))
}

impl Policy for Navigator {
    fn reset(&mut self, briefing: &Briefing) -> Result<(), PolicyError> {
        self.frames.clear();
        self.end = self.shared.backbone.features(&briefing.end_frame).map_err(model_error)?;
        Ok(())
    }

    fn step(&mut self, observation: &Observation) -> Result<Answer, PolicyError> {
        let current = observation.current().ok_or_else(|| PolicyError::Io("no frame".into()))?;
        let k = self.shared.config.config.frames;
        let features = self.shared.backbone.features(&current.image).map_err(model_error)?;
        self.frames.push_back((features, current.position_dr));
        while self.frames.len() > k {
            self.frames.pop_front();
        }
        // Pad a short history with its first frame, as training pads route starts.
        let window: Vec<&(Vec<f32>, MapPoint)> =
            (0..k).map(|j| &self.frames[(j + self.frames.len()).saturating_sub(k)]).collect();
        let width = self.shared.backbone.width();
        let mut tokens = Vec::with_capacity((k + 1) * width);
        for (f, _) in &window {
            tokens.extend_from_slice(f);
        }
        tokens.extend_from_slice(&self.end);
        let positions: Vec<(f64, f64)> = window.iter().map(|(_, p)| (p.x_m, p.y_m)).collect();
        let moves: Vec<f32> = displacement_guidance(&positions).into_iter().flatten().collect();
        let device = Device::Cpu;
        let x = Tensor::from_vec(tokens, (1, k + 1, width), &device).map_err(model_error)?;
        let d = Tensor::from_vec(moves, (1, k + 1, 2), &device).map_err(model_error)?;
        let out = self.shared.model.forward(&x, &d, None).map_err(model_error)?;
        let angle = out.angle.to_vec2::<f32>().map_err(model_error)?;
        let (sin, cos) = (angle[0][0] as f64, angle[0][1] as f64);
        Ok(Answer::Heading { heading_deg: sin.atan2(cos).to_degrees() })
    }
}

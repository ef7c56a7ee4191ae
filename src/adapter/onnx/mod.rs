//! The `onnx:FILE` backend: a participant's model file behind the adapter, with no config file
//! beside it. [`contract`] reads the family off the graph's tensor names; [`engine`] runs it
//! with tract or ONNX Runtime; the policies here turn frames into its inputs and its output
//! into an answer:
//! - `class_logits`: the arg-max class's centroid (the dataset's `classes.parquet`) is the
//!   position estimate;
//! - `embedding`: the current frame and the step's candidates are embedded, and the candidate
//!   nearest by cosine similarity gives the position (a route step's candidate embeddings are
//!   computed once per run, whatever the number of flights over it);
//! - `heading`: (sin, cos) is the heading to fly; `position`: the position estimate.

pub mod contract;
pub mod engine;
pub mod proto;
#[cfg(feature = "tract")]
pub mod tract;

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use image::RgbImage;
use sha2::{Digest, Sha256};

use self::contract::{Contract, ContractError, Input, Output, PixelConvention};
use self::engine::{tract_factory, Engine, EngineError, EngineFactory, InputTensor, OrtFactory, RuntimeKind};
use super::matching::{normalised, CandidateEmbeddings};
use super::{class_centroids, Answer, Briefing, Needs, Observation, Policy, PolicyError, PolicyFactory, Ranked};
use crate::geo::MapPoint;
use crate::models::saved::displacement_guidance;

/// Why an ONNX submission cannot be scored.
#[derive(Debug, thiserror::Error)]
pub enum OnnxError {
    #[error(transparent)]
    Contract(#[from] ContractError),
    #[error(transparent)]
    Engine(#[from] EngineError),
    #[error("{path}: a matching model (output embedding) needs --candidates N")]
    NeedsCandidates { path: PathBuf },
    #[error("{path}: --candidates is for matching models; this one outputs {output}")]
    UnwantedCandidates { path: PathBuf, output: &'static str },
}

/// How to open a submission.
#[derive(Debug, Clone)]
pub struct OnnxOptions {
    pub runtime: RuntimeKind,
    /// The ONNX Runtime library for [`RuntimeKind::Ort`].
    pub ort_library: PathBuf,
    /// Threads a model run may use.
    pub threads: usize,
    /// The dataset's class centroids (class i is centroid i).
    pub class_centroids: Vec<MapPoint>,
    /// The camera's frame size (width, height), for models that leave H and W open.
    pub frame_size: (usize, usize),
    pub candidates: Option<usize>,
}

struct Shared {
    name: String,
    contract: Contract,
    engines: Box<dyn EngineFactory>,
    centroids: Vec<MapPoint>,
    candidate_embeddings: CandidateEmbeddings,
}

/// Opens a model file once; every worker's policy shares the checked contract and the loaded
/// model (tract's plan, or ONNX Runtime's bytes).
pub struct OnnxFactory {
    shared: Arc<Shared>,
    runtime: RuntimeKind,
    candidates: Option<usize>,
    /// The file's name and the sha256 of the bytes read and loaded.
    files: BTreeMap<String, String>,
}

impl OnnxFactory {
    /// Reads (bounded), checks and loads a model file.
    ///
    /// # Errors
    /// A file that breaks the contract, a runtime that cannot load it, or candidates asked for
    /// (or not) against the model's family.
    pub fn open(path: &Path, options: &OnnxOptions) -> Result<OnnxFactory, OnnxError> {
        let bytes = contract::read_model_bytes(path)?;
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let files = BTreeMap::from([(name, crate::dataset::manifest::hex(&Sha256::digest(&bytes)))]);
        let model = contract::decode(path, &bytes)?;
        let contract = contract::inspect(path, &model, options.class_centroids.len(), options.frame_size)?;
        match (contract.output, options.candidates) {
            (Output::Embedding { .. }, None) => return Err(OnnxError::NeedsCandidates { path: path.to_path_buf() }),
            (Output::Embedding { .. }, Some(_)) | (_, None) => {}
            (output, Some(_)) => {
                return Err(OnnxError::UnwantedCandidates { path: path.to_path_buf(), output: output.tensor_name() })
            }
        }
        let engines: Box<dyn EngineFactory> = match options.runtime {
            RuntimeKind::Tract => tract_factory(&contract, &bytes, options.threads)?,
            RuntimeKind::Ort => Box::new(OrtFactory::new(&contract, bytes, &options.ort_library, options.threads)?),
        };
        let stem = path.file_stem().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        Ok(OnnxFactory {
            shared: Arc::new(Shared {
                name: format!("onnx:{stem}"),
                contract,
                engines,
                centroids: options.class_centroids.clone(),
                candidate_embeddings: CandidateEmbeddings::default(),
            }),
            runtime: options.runtime,
            candidates: options.candidates,
            files,
        })
    }

    pub fn contract(&self) -> &Contract {
        &self.shared.contract
    }
}

impl PolicyFactory for OnnxFactory {
    fn name(&self) -> String {
        self.shared.name.clone()
    }
    fn needs(&self) -> Needs {
        Needs { candidates: self.candidates, ..Needs::default() }
    }
    fn runtime(&self) -> Option<String> {
        Some(self.runtime.describe())
    }
    fn model_files(&self) -> BTreeMap<String, String> {
        self.files.clone()
    }
    fn create(&self) -> Result<Box<dyn Policy>, PolicyError> {
        let engine = self.shared.engines.create().map_err(|e| PolicyError::Start(e.to_string()))?;
        Ok(Box::new(OnnxPolicy {
            shared: self.shared.clone(),
            engine,
            history: VecDeque::new(),
            end_frame: Vec::new(),
        }))
    }
}

/// A frame as the model wants it: resized to its H x W when they differ, then CHW float32
/// under its pixel convention.
pub fn frame_tensor(image: &RgbImage, width: usize, height: usize, pixels: &PixelConvention) -> Vec<f32> {
    let resized;
    let image = if (image.width() as usize, image.height() as usize) == (width, height) {
        image
    } else {
        resized = image::imageops::resize(image, width as u32, height as u32, image::imageops::FilterType::Triangle);
        &resized
    };
    let plane = width * height;
    let mut out = vec![0.0f32; 3 * plane];
    for (i, pixel) in image.pixels().enumerate() {
        for c in 0..3 {
            out[c * plane + i] = (f32::from(pixel.0[c]) * pixels.scale - pixels.mean[c]) / pixels.std[c];
        }
    }
    out
}

fn run_error(e: EngineError) -> PolicyError {
    PolicyError::Io(format!("model: {e}"))
}

fn finite(values: Vec<f32>, expected: usize, output: &str) -> Result<Vec<f32>, PolicyError> {
    if values.len() != expected {
        return Err(PolicyError::Io(format!("model: {output} has {} values, expected {expected}", values.len())));
    }
    if values.iter().any(|v| !v.is_finite()) {
        return Err(PolicyError::Io(format!("model: {output} is not finite")));
    }
    Ok(values)
}

struct OnnxPolicy {
    shared: Arc<Shared>,
    engine: Box<dyn Engine>,
    /// Input tensors and dead-reckoned positions of the last K frames (sequence models).
    history: VecDeque<(Arc<Vec<f32>>, MapPoint)>,
    end_frame: Vec<f32>,
}

impl OnnxPolicy {
    fn tensor(&self, image: &RgbImage) -> Vec<f32> {
        let c = &self.shared.contract;
        frame_tensor(image, c.width, c.height, &c.pixels)
    }

    fn embed(&mut self, image: &RgbImage, width: usize) -> Result<Vec<f32>, PolicyError> {
        let c = &self.shared.contract;
        let data = self.tensor(image);
        let shape = [1, 3, c.height, c.width];
        let out = self
            .engine
            .run(&[InputTensor { name: "image", shape: &shape, data: &data }], "embedding")
            .map_err(run_error)?;
        finite(out, width, "embedding")
    }

    /// The positions of the `k` step candidates most like the current frame, best first.
    fn nearest_candidates(
        &mut self,
        observation: &Observation,
        width: usize,
        k: usize,
    ) -> Result<Vec<MapPoint>, PolicyError> {
        let current = observation.current().ok_or_else(|| PolicyError::Io("no frame".into()))?;
        let set = observation.candidates.ok_or_else(|| PolicyError::Io("no candidate set".into()))?;
        // Candidate rows are normalised as they are cached; the query here.
        let query = normalised(self.embed(&current.image, width)?);
        let shared = self.shared.clone();
        shared.candidate_embeddings.ranked(set, &query, k, |image| self.embed(image, width))
    }

    fn run_model(&mut self, observation: &Observation) -> Result<Vec<f32>, PolicyError> {
        let current = observation.current().ok_or_else(|| PolicyError::Io("no frame".into()))?;
        let c = &self.shared.contract;
        let (h, w) = (c.height, c.width);
        let name = c.output.tensor_name();
        match c.input {
            Input::Image => {
                let data = self.tensor(&current.image);
                let shape = [1, 3, h, w];
                self.engine.run(&[InputTensor { name: "image", shape: &shape, data: &data }], name).map_err(run_error)
            }
            Input::Sequence { history } => {
                let tensor = Arc::new(self.tensor(&current.image));
                self.history.push_back((tensor, current.position_dr));
                while self.history.len() > history {
                    self.history.pop_front();
                }
                // Pad a short history with its first frame, as the navigator's training does.
                let n = self.history.len();
                let window: Vec<&(Arc<Vec<f32>>, MapPoint)> =
                    (0..history).map(|j| &self.history[(j + n).saturating_sub(history)]).collect();
                let mut frames = Vec::with_capacity(history * 3 * h * w);
                for (t, _) in &window {
                    frames.extend_from_slice(t);
                }
                let positions: Vec<(f64, f64)> = window.iter().map(|(_, p)| (p.x_m, p.y_m)).collect();
                let moves: Vec<f32> = displacement_guidance(&positions).into_iter().take(history).flatten().collect();
                let (frames_shape, end_shape, moves_shape) = ([1, history, 3, h, w], [1, 3, h, w], [1, history, 2]);
                let inputs = [
                    InputTensor { name: "frames", shape: &frames_shape, data: &frames },
                    InputTensor { name: "end_frame", shape: &end_shape, data: &self.end_frame },
                    InputTensor { name: "displacement", shape: &moves_shape, data: &moves },
                ];
                self.engine.run(&inputs, name).map_err(run_error)
            }
        }
    }
}

impl Policy for OnnxPolicy {
    fn reset(&mut self, briefing: &Briefing) -> Result<(), PolicyError> {
        self.history.clear();
        if matches!(self.shared.contract.input, Input::Sequence { .. }) {
            self.end_frame = self.tensor(&briefing.end_frame);
        }
        Ok(())
    }

    fn step(&mut self, observation: &Observation) -> Result<Answer, PolicyError> {
        Ok(self.step_ranked(observation, 1)?.answer)
    }

    fn step_ranked(&mut self, observation: &Observation, k: usize) -> Result<Ranked, PolicyError> {
        let ranked =
            |positions: Vec<MapPoint>| Ranked { answer: Answer::Position { position: positions[0] }, positions };
        let answer = match self.shared.contract.output {
            Output::Embedding { width } => return Ok(ranked(self.nearest_candidates(observation, width, k)?)),
            Output::ClassLogits { classes } => {
                let logits = finite(self.run_model(observation)?, classes, "class_logits")?;
                return Ok(ranked(class_centroids(&logits, &self.shared.centroids, k)?));
            }
            Output::Heading => {
                let v = finite(self.run_model(observation)?, 2, "heading")?;
                if v[0] == 0.0 && v[1] == 0.0 {
                    return Err(PolicyError::Io("model: heading (0, 0) has no direction".into()));
                }
                Answer::Heading { heading_deg: f64::from(v[0]).atan2(f64::from(v[1])).to_degrees() }
            }
            Output::Position => {
                let v = finite(self.run_model(observation)?, 2, "position")?;
                Answer::Position { position: MapPoint::new(f64::from(v[0]), f64::from(v[1])) }
            }
        };
        Ok(Ranked::single(answer))
    }
}

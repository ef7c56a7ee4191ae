//! The exact resume point of a training, `resume.safetensors` in the model's directory.
//!
//! `model.safetensors` and `config.json` are the last finished epoch's model, the files a
//! benchmark flies. This file holds everything else a batch depends on: the navigator's
//! variables as they stand (input statistics included), a fine-tuned backbone's, the AdamW
//! moments and step count, and where the epoch was: how many batches are done, the position of
//! the epoch's random stream (which shuffled the windows and feeds the displacement noise and
//! dropout), and the loss summed so far. A training continued from it takes the same steps as
//! one never stopped, so its weights are the same bytes. It is written through a temporary name
//! every few minutes and at the end of every epoch, and it carries the recipe and the digests
//! of the inputs it was trained on, so that a resume with another recipe or other data is
//! refused instead of mixing two trainings into one model.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use super::{TrainError, TrainOptions};
use crate::models::backbone::Trainable;

pub const RESUME_FILE: &str = "resume.safetensors";
/// Version 2: the navigator trains on the packed head (`models::head`), whose steps are not the
/// bits of version 1's candle graph, so a version-1 point cannot be continued exactly.
const FORMAT: &str = "uavnav-train-resume/2";
/// The tensor holding [`State`] as JSON bytes.
const STATE_TENSOR: &str = "state";
const MODEL: &str = "model.";
const BACKBONE: &str = "backbone.";
const OPTIMISER: &str = "adamw.";

/// Where a training stands, beside the tensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct State {
    pub format: String,
    /// The recipe; a resume may ask for more or fewer epochs, nothing else may change.
    pub options: TrainOptions,
    /// sha256 of each input file the batches depend on, by role.
    pub inputs: BTreeMap<String, String>,
    /// The epoch under way, counted from 0 (`epochs` once all are done).
    pub epoch: usize,
    /// Batches of that epoch already taken.
    pub batches_done: usize,
    /// Word position of the epoch's random stream, in decimal (a u128).
    pub rng_word_pos: String,
    /// The epoch's loss sum so far, as f64 bits (JSON would round it).
    pub loss_sum_bits: u64,
    pub optimiser_steps: usize,
    /// Seconds spent on this epoch before the checkpoint.
    pub epoch_seconds: f64,
}

/// How far a training has gone: what a resume point records besides the recipe and inputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    /// The epoch under way, counted from 0.
    pub epoch: usize,
    /// Batches of that epoch already taken.
    pub batches_done: usize,
    /// Word position of the epoch's random stream.
    pub rng_word_pos: u128,
    /// The epoch's loss sum so far.
    pub loss_sum: f64,
    pub optimiser_steps: usize,
    /// Seconds spent on this epoch so far.
    pub epoch_seconds: f64,
}

impl State {
    pub fn new(options: &TrainOptions, inputs: &BTreeMap<String, String>, progress: Progress) -> State {
        State {
            format: FORMAT.into(),
            options: options.clone(),
            inputs: inputs.clone(),
            epoch: progress.epoch,
            batches_done: progress.batches_done,
            rng_word_pos: progress.rng_word_pos.to_string(),
            loss_sum_bits: progress.loss_sum.to_bits(),
            optimiser_steps: progress.optimiser_steps,
            epoch_seconds: progress.epoch_seconds,
        }
    }

    pub fn loss_sum(&self) -> f64 {
        f64::from_bits(self.loss_sum_bits)
    }

    /// The stream position.
    ///
    /// # Errors
    /// A value that is not a decimal u128.
    pub fn word_pos(&self) -> Result<u128, TrainError> {
        self.rng_word_pos.parse().map_err(|_| {
            TrainError::Invalid(format!("{RESUME_FILE}: rng_word_pos {:?} is not a number", self.rng_word_pos))
        })
    }

    /// Refuses to continue this state with another recipe or inputs, naming what differs.
    ///
    /// # Errors
    /// The differences.
    pub fn check(&self, options: &TrainOptions, inputs: &BTreeMap<String, String>) -> Result<(), TrainError> {
        let recipe = |o: &TrainOptions| {
            let mut o = o.clone();
            o.epochs = 0;
            serde_json::to_value(o).map_err(|e| TrainError::Invalid(e.to_string()))
        };
        let (saved, asked) = (recipe(&self.options)?, recipe(options)?);
        let shown =
            |v: Option<&serde_json::Value>| v.filter(|v| !v.is_null()).map_or("none".into(), ToString::to_string);
        let mut differences: Vec<String> = crate::sim::journal::json_differences(&saved, &asked, usize::MAX)
            .into_iter()
            .map(|d| format!("{} {} (the checkpoint's: {})", d.path, shown(d.new), shown(d.old)))
            .collect();
        let roles: std::collections::BTreeSet<&String> = self.inputs.keys().chain(inputs.keys()).collect();
        for role in roles {
            match (self.inputs.get(role), inputs.get(role)) {
                (Some(a), Some(b)) if a == b => {}
                (Some(_), Some(_)) => differences.push(format!("{role} has other bytes than the checkpoint's")),
                (None, _) => differences.push(format!("{role} is not among the checkpoint's inputs")),
                (_, None) => differences.push(format!("the checkpoint's {role} is not among this training's inputs")),
            }
        }
        if differences.is_empty() {
            Ok(())
        } else {
            Err(TrainError::Invalid(format!(
                "{RESUME_FILE} was written by another training: {}; train into another --out, or delete {RESUME_FILE} \
                 to start afresh",
                differences.join("; ")
            )))
        }
    }
}

/// A read checkpoint: its state and its tensors, by part.
pub struct Checkpoint {
    pub state: State,
    pub model: HashMap<String, Tensor>,
    pub backbone: HashMap<String, Tensor>,
    pub optimiser: HashMap<String, Tensor>,
}

/// Writes the checkpoint of `state` with the tensors as they stand, through a temporary name.
///
/// # Errors
/// Candle or I/O errors.
pub fn write(
    out: &Path,
    state: &State,
    varmap: &VarMap,
    backbone: Option<&Trainable>,
    optimiser: &HashMap<String, Tensor>,
) -> Result<(), TrainError> {
    let mut tensors: HashMap<String, Tensor> = HashMap::new();
    {
        let data = varmap.data().lock().map_err(|_| TrainError::Invalid("variable map lock poisoned".into()))?;
        for (name, var) in data.iter() {
            tensors.insert(format!("{MODEL}{name}"), var.as_tensor().copy()?);
        }
    }
    if let Some(backbone) = backbone {
        for (name, tensor) in backbone.tensors()? {
            tensors.insert(format!("{BACKBONE}{name}"), tensor);
        }
    }
    for (name, tensor) in optimiser {
        tensors.insert(format!("{OPTIMISER}{name}"), tensor.clone());
    }
    let json = serde_json::to_vec(state).map_err(|e| TrainError::Invalid(e.to_string()))?;
    let len = json.len();
    tensors.insert(STATE_TENSOR.into(), Tensor::from_vec(json, len, &Device::Cpu)?);
    let path = out.join(RESUME_FILE);
    let partial = out.join("resume.partial.safetensors");
    candle_core::safetensors::save(&tensors, &partial)?;
    std::fs::rename(&partial, &path).map_err(super::io(&path))
}

/// The checkpoint in `out`, if there is one.
///
/// # Errors
/// A file that is not a readable checkpoint, named with the reason.
pub fn read(out: &Path) -> Result<Option<Checkpoint>, TrainError> {
    let path = out.join(RESUME_FILE);
    if !path.exists() {
        return Ok(None);
    }
    let unreadable = |reason: String| {
        TrainError::Invalid(format!(
            "{}: not a readable resume checkpoint ({reason}); delete it to start the training afresh",
            path.display()
        ))
    };
    let tensors = candle_core::safetensors::load(&path, &Device::Cpu).map_err(|e| unreadable(e.to_string()))?;
    let state = tensors.get(STATE_TENSOR).ok_or_else(|| unreadable("no state".into()))?;
    if state.dtype() != DType::U8 || state.rank() != 1 {
        return Err(unreadable("the state is not a byte string".into()));
    }
    let bytes = state.to_vec1::<u8>().map_err(|e| unreadable(e.to_string()))?;
    let state: State = serde_json::from_slice(&bytes).map_err(|e| unreadable(format!("state: {e}")))?;
    if state.format != FORMAT {
        return Err(unreadable(format!("format {:?}, this build reads {FORMAT:?}", state.format)));
    }
    let mut checkpoint =
        Checkpoint { state, model: HashMap::new(), backbone: HashMap::new(), optimiser: HashMap::new() };
    for (name, tensor) in tensors {
        if let Some(rest) = name.strip_prefix(MODEL) {
            checkpoint.model.insert(rest.into(), tensor);
        } else if let Some(rest) = name.strip_prefix(BACKBONE) {
            checkpoint.backbone.insert(rest.into(), tensor);
        } else if let Some(rest) = name.strip_prefix(OPTIMISER) {
            checkpoint.optimiser.insert(rest.into(), tensor);
        }
    }
    Ok(Some(checkpoint))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::angle_robust::Variant;
    use crate::models::backbone::BackboneKind;
    use crate::models::saved::RolloutOptions;

    fn options() -> TrainOptions {
        TrainOptions {
            variant: Variant::AngleRobust,
            epochs: 3,
            batch: 64,
            lr: 1e-3,
            weight_decay: 0.1,
            t0: 3,
            t_mult: 2,
            seed: 2,
            backbone: BackboneKind::MobilenetV2,
            backbone_weights: Some("w.pt".into()),
            fine_tune: false,
            displacement_noise_deg: 0.0,
            rollouts: RolloutOptions::default(),
            init: None,
        }
    }

    #[test]
    fn only_the_epoch_count_may_change_on_resume() {
        let inputs = BTreeMap::from([("dataset manifest".to_string(), "aa".to_string())]);
        let progress = Progress {
            epoch: 1,
            batches_done: 7,
            rng_word_pos: 1 << 70,
            loss_sum: 0.1 + 0.2,
            optimiser_steps: 9,
            epoch_seconds: 3.5,
        };
        let state = State::new(&options(), &inputs, progress);
        assert_eq!(state.word_pos().unwrap(), 1 << 70);
        assert_eq!(state.loss_sum(), 0.1 + 0.2, "the sum comes back to the bit");
        let mut more = options();
        more.epochs = 5;
        state.check(&more, &inputs).unwrap();

        let mut other = options();
        other.seed = 3;
        other.rollouts.dagger = vec!["i0".into()];
        let err = state.check(&other, &inputs).err().unwrap().to_string();
        assert!(
            err.contains("seed 3 (the checkpoint's: 2)")
                && err.contains(r#"rollouts.dagger ["i0"] (the checkpoint's: none)"#),
            "{err}"
        );
        let mut changed = inputs.clone();
        changed.insert("dataset manifest".into(), "bb".into());
        changed.insert("--init weights".into(), "cc".into());
        let err = state.check(&options(), &changed).err().unwrap().to_string();
        assert!(
            err.contains("dataset manifest has other bytes")
                && err.contains("--init weights is not among the checkpoint's inputs"),
            "{err}"
        );
    }

    #[test]
    fn a_damaged_or_foreign_file_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        assert!(read(dir.path()).unwrap().is_none(), "no file, no checkpoint");
        std::fs::write(dir.path().join(RESUME_FILE), b"not safetensors").unwrap();
        let err = read(dir.path()).err().unwrap().to_string();
        assert!(err.contains(RESUME_FILE) && err.contains("not a readable resume checkpoint"), "{err}");
        let weights = HashMap::from([("x".to_string(), Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap())]);
        candle_core::safetensors::save(&weights, dir.path().join(RESUME_FILE)).unwrap();
        assert!(read(dir.path()).err().unwrap().to_string().contains("(no state)"));
    }
}

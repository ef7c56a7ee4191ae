//! Training the classification reference model ([`crate::models::classifier`]): the frozen
//! backbone's cached features of every train-split frame (augmented copies included), each
//! labelled with its position class; cross-entropy, AdamW with a cosine decay over the run,
//! a seeded shuffle per epoch. A line per epoch (loss, test-split class accuracy and the
//! median distance from a test frame to its predicted class's centroid), `log.csv`, and the
//! model saved after every epoch through temporary files.

use std::path::Path;
use std::time::Instant;

use candle_core::{Device, Tensor};
use candle_nn::{Optimizer, ParamsAdamW};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::features::{dataset_features, DatasetFeatures, FeatureCache};
use super::{io, save_checkpoint, write_atomic, TrainError, LOG_FILE};
use crate::dataset::manifest::{sha256_file, Manifest};
use crate::dataset::{tables, Split, CLASSES_FILE, MANIFEST_FILE};
use crate::models::angle_robust::{set_input_statistics, trainable};
use crate::models::backbone::{BackboneKind, Frozen};
use crate::models::classifier::{
    fresh, Classifier, ClassifierConfig, ClassifierOptions, ClassifierSaved, CLASSIFIER_FORMAT,
};

/// One epoch's figures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClassifierEpoch {
    pub epoch: usize,
    pub lr: f64,
    pub loss: f64,
    pub test_accuracy: f64,
    /// Median distance from a test frame to the centroid of its predicted class, metres.
    pub test_median_error_m: f64,
    pub seconds: f64,
}

fn rows_of(data: &DatasetFeatures, split: Split) -> Vec<usize> {
    (0..data.records.len()).filter(|&i| data.records[i].split == split).collect()
}

fn features_of(data: &DatasetFeatures, rows: &[usize]) -> Result<Tensor, TrainError> {
    let mut values = Vec::with_capacity(rows.len() * data.width);
    for &i in rows {
        values.extend_from_slice(data.row(i));
    }
    Ok(Tensor::from_vec(values, (rows.len(), data.width), &Device::Cpu)?)
}

fn evaluate(
    model: &Classifier,
    data: &DatasetFeatures,
    rows: &[usize],
    centroids: &[[f64; 2]],
) -> Result<(f64, f64), TrainError> {
    let (mut correct, mut errors) = (0usize, Vec::with_capacity(rows.len()));
    for chunk in rows.chunks(512) {
        let predicted = model.forward(&features_of(data, chunk)?)?.argmax(1)?.to_vec1::<u32>()?;
        for (&i, &class) in chunk.iter().zip(&predicted) {
            let record = &data.records[i];
            correct += usize::from(class as i32 == record.class_id);
            let c = centroids.get(class as usize).copied().unwrap_or([f64::NAN; 2]);
            errors.push((c[0] - record.position.x_m).hypot(c[1] - record.position.y_m));
        }
    }
    errors.sort_by(f64::total_cmp);
    let median = errors.get(errors.len() / 2).copied().unwrap_or(f64::NAN);
    Ok((correct as f64 / rows.len().max(1) as f64, median))
}

/// Trains a classifier into `out` (a fresh directory), calling `on_epoch` after each epoch.
///
/// # Errors
/// Unreadable dataset or weights, no train frames, I/O failure.
pub fn train_classifier(
    dataset: &Path,
    out: &Path,
    options: &ClassifierOptions,
    cache_dir: &Path,
    progress: &indicatif::ProgressBar,
    on_epoch: &mut dyn FnMut(&ClassifierEpoch),
) -> Result<ClassifierSaved, TrainError> {
    if options.batch == 0 || options.epochs == 0 {
        return Err(TrainError::Invalid("epochs and batch must be at least 1".into()));
    }
    let manifest = Manifest::read(dataset)?;
    let classes = tables::read_classes(&dataset.join(CLASSES_FILE))?;
    let centroids: Vec<[f64; 2]> = classes.iter().map(|c| [c.centroid.x_m, c.centroid.y_m]).collect();
    if centroids.len() as u64 != manifest.counts.classes || centroids.len() < 2 {
        return Err(TrainError::Invalid(format!(
            "{}: {} classes in {CLASSES_FILE}, the manifest says {}",
            dataset.display(),
            centroids.len(),
            manifest.counts.classes
        )));
    }
    let weights = Path::new(&options.backbone_weights);
    let (backbone_sha256, _) = sha256_file(weights)?;
    let backbone = Frozen::open(BackboneKind::MobilenetV2, weights)?;
    let cache = FeatureCache::open(cache_dir, backbone.width(), &backbone_sha256)?;
    let data = dataset_features(dataset, &backbone, &cache, progress)?;
    progress.finish_and_clear();
    let (train_rows, test_rows) = (rows_of(&data, Split::Train), rows_of(&data, Split::Test));
    if train_rows.is_empty() {
        return Err(TrainError::Invalid(format!("{}: no train-split frames", dataset.display())));
    }
    if let Some(bad) =
        train_rows.iter().map(|&i| &data.records[i]).find(|r| r.class_id < 0 || r.class_id as usize >= centroids.len())
    {
        return Err(TrainError::Invalid(format!("frame {}: class {} out of range", bad.frame_id, bad.class_id)));
    }

    std::fs::create_dir_all(out).map_err(io(out))?;
    let config = ClassifierConfig { feature_dim: backbone.width(), ..ClassifierConfig::mobilenet_v2(centroids.len()) };
    let (model, varmap) = fresh(config, options.seed)?;
    set_input_statistics(&varmap, train_rows.iter().map(|&i| data.row(i)), data.width)?;
    let variables = trainable(&varmap)?;
    let parameters = variables.iter().map(|v| v.elem_count()).sum();
    let mut optimiser = candle_nn::AdamW::new(
        variables,
        ParamsAdamW { lr: options.lr, weight_decay: options.weight_decay, ..Default::default() },
    )?;
    let (manifest_sha256, _) = sha256_file(&dataset.join(MANIFEST_FILE))?;
    let mut saved = ClassifierSaved {
        format: CLASSIFIER_FORMAT.into(),
        config,
        options: options.clone(),
        backbone_sha256,
        centroids,
        dataset: dataset.display().to_string(),
        dataset_manifest_sha256: manifest_sha256,
        epochs_done: 0,
        parameters,
    };
    let log_path = out.join(LOG_FILE);
    write_atomic(&log_path, b"epoch,lr,loss,test_accuracy,test_median_error_m,seconds\n")?;
    let batches = train_rows.len().div_ceil(options.batch);
    for epoch in 0..options.epochs {
        let started = Instant::now();
        let mut order = train_rows.clone();
        let mut rng = ChaCha8Rng::seed_from_u64(options.seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        order.shuffle(&mut rng);
        let (mut loss_sum, mut lr) = (0.0, options.lr);
        progress.reset();
        progress.set_length(batches as u64);
        progress.set_message(format!("epoch {}/{}", epoch + 1, options.epochs));
        for (b, chunk) in order.chunks(options.batch).enumerate() {
            let t = (epoch * batches + b) as f64 / (options.epochs * batches) as f64;
            lr = 0.5 * options.lr * (1.0 + (std::f64::consts::PI * t).cos());
            optimiser.set_learning_rate(lr);
            let labels: Vec<u32> = chunk.iter().map(|&i| data.records[i].class_id as u32).collect();
            let labels = Tensor::from_vec(labels, chunk.len(), &Device::Cpu)?;
            let loss = candle_nn::loss::cross_entropy(&model.forward(&features_of(&data, chunk)?)?, &labels)?;
            optimiser.backward_step(&loss)?;
            loss_sum += f64::from(loss.to_scalar::<f32>()?);
            progress.inc(1);
        }
        progress.finish_and_clear();
        let (test_accuracy, test_median_error_m) = if test_rows.is_empty() {
            (f64::NAN, f64::NAN)
        } else {
            evaluate(&model, &data, &test_rows, &saved.centroids)?
        };
        let report = ClassifierEpoch {
            epoch: epoch + 1,
            lr,
            loss: loss_sum / batches as f64,
            test_accuracy,
            test_median_error_m,
            seconds: started.elapsed().as_secs_f64(),
        };
        saved.epochs_done = epoch + 1;
        let line = format!(
            "{},{:.6e},{:.6},{:.4},{:.1},{:.2}",
            report.epoch, report.lr, report.loss, report.test_accuracy, report.test_median_error_m, report.seconds
        );
        save_checkpoint(out, &varmap, &saved, epoch + 1, &line)?;
        on_epoch(&report);
    }
    Ok(saved)
}

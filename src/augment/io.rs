//! Augmenting image files: one image, or a folder of images over a seed range written as
//! `OUT/<kind>/<input-stem>__<seed>.png` (the layout `augment_stats.py` reads). Every output
//! is written to a temporary name and renamed, so an interrupted batch leaves no torn file.

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use image::RgbImage;
use indicatif::ProgressBar;
use rayon::prelude::*;

use super::Effect;
use crate::seeding::{stream, Purpose};

/// Errors of reading or writing images for augmentation.
#[derive(Debug, thiserror::Error)]
pub enum AugmentIoError {
    #[error("{path}: {reason}")]
    Read { path: PathBuf, reason: String },
    #[error("{path}: {reason}")]
    Write { path: PathBuf, reason: String },
    #[error("{path}: not an RGB image ({color:?}); convert it to 8-bit RGB first")]
    NotRgb { path: PathBuf, color: image::ColorType },
    #[error("{path}: {source}")]
    Effect { path: PathBuf, source: super::AugmentError },
    #[error("seed range `{0}`: expected START..END with START < END")]
    SeedRange(String),
    #[error("{path}: no PNG or JPEG images in the folder")]
    NoInputs { path: PathBuf },
}

/// Parses `START..END` (END excluded).
///
/// # Errors
/// Malformed or empty range.
pub fn parse_seed_range(text: &str) -> Result<Range<u64>, AugmentIoError> {
    let bad = || AugmentIoError::SeedRange(text.to_string());
    let (a, b) = text.split_once("..").ok_or_else(bad)?;
    let (start, end): (u64, u64) = (a.trim().parse().map_err(|_| bad())?, b.trim().parse().map_err(|_| bad())?);
    if start >= end {
        return Err(bad());
    }
    Ok(start..end)
}

/// Reads an 8-bit RGB image; RGBA, grey and 16-bit images are refused rather than guessed at.
///
/// # Errors
/// Unreadable, undecodable or non-RGB image.
pub fn read_rgb(path: &Path) -> Result<RgbImage, AugmentIoError> {
    let image =
        image::open(path).map_err(|e| AugmentIoError::Read { path: path.to_path_buf(), reason: e.to_string() })?;
    match image {
        image::DynamicImage::ImageRgb8(rgb) => Ok(rgb),
        other => Err(AugmentIoError::NotRgb { path: path.to_path_buf(), color: other.color() }),
    }
}

fn write_png(image: &RgbImage, path: &Path) -> Result<(), AugmentIoError> {
    let err = |reason: String| AugmentIoError::Write { path: path.to_path_buf(), reason };
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| err(e.to_string()))?;
    }
    let tmp = path.with_extension("png.tmp");
    image.save_with_format(&tmp, image::ImageFormat::Png).map_err(|e| err(e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| err(e.to_string()))
}

/// The random stream of an augmentation with `seed`.
pub fn seeded(seed: u64) -> rand_chacha::ChaCha8Rng {
    stream(seed, Purpose::Augment, 0)
}

/// Augments one file.
///
/// # Errors
/// Unreadable input, effect failure, unwritable output.
pub fn augment_file(effect: &Effect, input: &Path, output: &Path, seed: u64) -> Result<(), AugmentIoError> {
    let mut image = read_rgb(input)?;
    effect
        .apply(&mut image, &mut seeded(seed))
        .map_err(|source| AugmentIoError::Effect { path: input.to_path_buf(), source })?;
    write_png(&image, output)
}

/// What a batch did.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchSummary {
    pub inputs: usize,
    pub images: usize,
    /// Effect time per image, per thread (reading and writing excluded).
    pub cpu_ms_per_image: f64,
}

/// Augments every PNG/JPEG of `inputs` with every effect at every seed.
///
/// # Errors
/// No inputs, an unreadable input, an unwritable output.
pub fn augment_batch(
    effects: &[Effect],
    inputs: &Path,
    seeds: &Range<u64>,
    out: &Path,
    progress: &ProgressBar,
) -> Result<BatchSummary, AugmentIoError> {
    let entries = std::fs::read_dir(inputs)
        .map_err(|e| AugmentIoError::Read { path: inputs.to_path_buf(), reason: e.to_string() })?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(AugmentIoError::NoInputs { path: inputs.to_path_buf() });
    }
    let images: Vec<(String, RgbImage)> = files
        .iter()
        .map(|p| Ok((p.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default(), read_rgb(p)?)))
        .collect::<Result<_, AugmentIoError>>()?;
    let jobs: Vec<(usize, usize, u64)> = (0..effects.len())
        .flat_map(|e| (0..images.len()).flat_map(move |i| seeds.clone().map(move |s| (e, i, s))))
        .collect();
    progress.set_length(jobs.len() as u64);
    let effect_ns = AtomicU64::new(0);
    jobs.par_iter().try_for_each(|&(e, i, seed)| {
        let (stem, input) = &images[i];
        let mut image = input.clone();
        let started = Instant::now();
        effects[e]
            .apply(&mut image, &mut seeded(seed))
            .map_err(|source| AugmentIoError::Effect { path: files[i].clone(), source })?;
        effect_ns.fetch_add(started.elapsed().as_nanos() as u64, Ordering::Relaxed);
        let path = out.join(effects[e].tag().as_str()).join(format!("{stem}__{seed}.png"));
        write_png(&image, &path)?;
        progress.inc(1);
        Ok(())
    })?;
    Ok(BatchSummary {
        inputs: images.len(),
        images: jobs.len(),
        cpu_ms_per_image: effect_ns.into_inner() as f64 * 1e-6 / jobs.len() as f64,
    })
}

//! Fog: imgaug 0.4.0's `CloudLayer` with `Fog()` defaults. A bright intensity map (a coarse
//! 8x8 field plus fine power-law noise) is blended over the image through a smooth alpha mask
//! made from very low-frequency noise.

use image::RgbImage;
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::filters::{frequency_noise, resize_cubic, Plane};
use super::{check_range, AugmentError, Range};

/// Parameters of fog (imgaug `Fog()` defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FogParams {
    /// Mean brightness of the cloud, 0-255.
    pub intensity_mean: Range,
    /// Spectral exponent of the fine intensity noise (more negative = smoother).
    pub intensity_freq_exponent: Range,
    /// Standard deviation of the coarse 8x8 intensity field.
    pub intensity_coarse_scale: f64,
    pub alpha_min: Range,
    pub alpha_multiplier: f64,
    /// Resolution of the alpha noise on its long side, pixels (integers, inclusive).
    pub alpha_size_px_max: (u32, u32),
    pub alpha_freq_exponent: Range,
    pub sparsity: f64,
    pub density_multiplier: Range,
}

impl Default for FogParams {
    fn default() -> Self {
        FogParams {
            intensity_mean: Range::new(220.0, 255.0),
            intensity_freq_exponent: Range::new(-2.0, -1.5),
            intensity_coarse_scale: 2.0,
            alpha_min: Range::new(0.7, 0.9),
            alpha_multiplier: 0.3,
            alpha_size_px_max: (2, 8),
            alpha_freq_exponent: Range::new(-4.0, -2.0),
            sparsity: 0.9,
            density_multiplier: Range::new(0.4, 0.9),
        }
    }
}

impl FogParams {
    /// # Errors
    /// A parameter out of range.
    pub fn validate(&self) -> Result<(), AugmentError> {
        let bad =
            |name: &str, reason: String| Err(AugmentError::Parameter { kind: "fog".into(), name: name.into(), reason });
        check_range(&self.intensity_mean, "fog", "intensity_mean", 0.0, 255.0)?;
        check_range(&self.intensity_freq_exponent, "fog", "intensity_freq_exponent", -10.0, 0.0)?;
        check_range(&self.alpha_min, "fog", "alpha_min", 0.0, 1.0)?;
        check_range(&self.alpha_freq_exponent, "fog", "alpha_freq_exponent", -10.0, 0.0)?;
        check_range(&self.density_multiplier, "fog", "density_multiplier", 0.0, 1.0)?;
        if !(self.intensity_coarse_scale.is_finite() && self.intensity_coarse_scale >= 0.0) {
            return bad("intensity_coarse_scale", format!("{} must be >= 0", self.intensity_coarse_scale));
        }
        if !(self.alpha_multiplier.is_finite() && (0.0..=1.0).contains(&self.alpha_multiplier)) {
            return bad("alpha_multiplier", format!("{} must be in [0, 1]", self.alpha_multiplier));
        }
        if !(self.sparsity.is_finite() && self.sparsity > 0.0) {
            return bad("sparsity", format!("{} must be > 0", self.sparsity));
        }
        let (lo, hi) = self.alpha_size_px_max;
        if lo < 1 || hi < lo {
            return bad("alpha_size_px_max", format!("{:?}", self.alpha_size_px_max));
        }
        Ok(())
    }
}

/// A standard normal draw (Box-Muller).
fn normal(rng: &mut impl Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Applies fog in place.
pub fn fog(image: &mut RgbImage, params: &FogParams, rng: &mut impl Rng) {
    let (w, h) = (image.width() as usize, image.height() as usize);
    let intensity_mean = params.intensity_mean.sample(rng) as f32;
    let alpha_min = params.alpha_min.sample(rng) as f32;
    let density = params.density_multiplier.sample(rng) as f32;

    let coarse = Plane {
        width: 8,
        height: 8,
        data: (0..64).map(|_| intensity_mean + (params.intensity_coarse_scale * normal(rng)) as f32).collect(),
    };
    let intensity_coarse = resize_cubic(&coarse, w, h);
    let fine = frequency_noise(w, h, params.intensity_freq_exponent.sample(rng) as f32, w.max(h), rng);

    let alpha_size = rng.random_range(params.alpha_size_px_max.0..=params.alpha_size_px_max.1) as usize;
    let alpha_local = frequency_noise(w, h, params.alpha_freq_exponent.sample(rng) as f32, alpha_size, rng);
    let multiplier = params.alpha_multiplier as f32;
    // base^sparsity for base in [0, 2), tabulated finely (the alpha base is 0.7-1.2 by default).
    let steps = 4096.0f32;
    let power: Vec<f32> = (0..=4096 * 2).map(|i| (i as f64 / steps as f64).powf(params.sparsity) as f32).collect();
    let pow = |base: f32| {
        let x = (base.max(0.0) * steps).min((power.len() - 2) as f32);
        let i = x as usize;
        power[i] + (x - i as f32) * (power[i + 1] - power[i])
    };

    for (i, px) in image.pixels_mut().enumerate() {
        let intensity =
            (intensity_coarse.data[i] + intensity_mean * ((2.0 * fine.data[i] - 1.0) / 5.0)).clamp(0.0, 255.0);
        let base = alpha_min + multiplier * alpha_local.data[i];
        let alpha = (pow(base) * density).clamp(0.0, 1.0);
        for c in px.0.iter_mut() {
            *c = ((1.0 - alpha) * *c as f32 + alpha * intensity).clamp(0.0, 255.0) as u8;
        }
    }
}

//! Fog: imgaug 0.4.0's `CloudLayer` with `Fog()` defaults. A bright intensity map (a coarse
//! 8x8 field plus fine power-law noise) is blended over the image through a smooth alpha mask
//! made from very low-frequency noise.

use image::RgbImage;
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::filters::{exp2, frequency_noise, log2, resize_cubic, truncate_u8, Plane};
use super::{check_range, AugmentError, Range};
use crate::seeding::standard_normal;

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

/// One image's cloud: its intensity fields and alpha noise at the image's size, and the shade.
#[derive(Debug, Clone)]
pub struct FogDraw {
    shade: Shade,
    coarse: Plane,
    fine: Plane,
    alpha_local: Plane,
}

pub fn draw(width: u32, height: u32, params: &FogParams, rng: &mut impl Rng) -> FogDraw {
    let (w, h) = (width as usize, height as usize);
    let intensity_mean = params.intensity_mean.sample(rng) as f32;
    let alpha_min = params.alpha_min.sample(rng) as f32;
    let density = params.density_multiplier.sample(rng) as f32;

    let coarse = Plane {
        width: 8,
        height: 8,
        data: (0..64).map(|_| intensity_mean + (params.intensity_coarse_scale * standard_normal(rng)) as f32).collect(),
    };
    let intensity_coarse = resize_cubic(&coarse, w, h);
    let fine = frequency_noise(w, h, params.intensity_freq_exponent.sample(rng) as f32, w.max(h), rng);

    let alpha_size = rng.random_range(params.alpha_size_px_max.0..=params.alpha_size_px_max.1) as usize;
    let alpha_local = frequency_noise(w, h, params.alpha_freq_exponent.sample(rng) as f32, alpha_size, rng);
    let shade = Shade {
        intensity_mean,
        alpha_min,
        multiplier: params.alpha_multiplier as f32,
        sparsity: params.sparsity as f32,
        density,
    };
    FogDraw { shade, coarse: intensity_coarse, fine, alpha_local }
}

impl FogDraw {
    /// Blends the cloud over the image in place.
    pub fn apply(&self, image: &mut RgbImage) {
        self.shade.apply(image, &self.coarse.data, &self.fine.data, &self.alpha_local.data);
    }
}

/// The per-pixel part of fog: the cloud's intensity and alpha, and the blend.
#[derive(Debug, Clone)]
struct Shade {
    intensity_mean: f32,
    alpha_min: f32,
    multiplier: f32,
    sparsity: f32,
    density: f32,
}

/// Pixels this many at a time are shaded on the stack, their alpha and intensity spread to
/// the three channels, so every step runs as a straight loop the compiler vectorises.
const BLOCK: usize = 64;

impl Shade {
    fn apply(&self, image: &mut RgbImage, coarse: &[f32], fine: &[f32], alpha_local: &[f32]) {
        #[cfg(target_arch = "x86_64")]
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            // SAFETY: the CPU was checked for AVX2 and FMA just above.
            unsafe { self.apply_avx2(image, coarse, fine, alpha_local) };
            return;
        }
        self.apply_portable(image, coarse, fine, alpha_local);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn apply_avx2(&self, image: &mut RgbImage, coarse: &[f32], fine: &[f32], alpha_local: &[f32]) {
        self.apply_portable(image, coarse, fine, alpha_local);
    }

    /// intensity = coarse + mean (2 fine - 1) / 5, in 0-255; alpha = (alpha_min + multiplier
    /// local)^sparsity x density, in 0-1; then `c = (1 - alpha) c + alpha intensity`,
    /// truncated (the result stays in 0-255 up to rounding, which truncation absorbs).
    #[inline(always)]
    fn apply_portable(&self, image: &mut RgbImage, coarse: &[f32], fine: &[f32], alpha_local: &[f32]) {
        let raw: &mut [u8] = image;
        let (mut a, mut i) = ([0.0f32; BLOCK], [0.0f32; BLOCK]);
        let (mut a3, mut i3) = ([0.0f32; 3 * BLOCK], [0.0f32; 3 * BLOCK]);
        for (((bytes, coarse), fine), local) in
            raw.chunks_mut(3 * BLOCK).zip(coarse.chunks(BLOCK)).zip(fine.chunks(BLOCK)).zip(alpha_local.chunks(BLOCK))
        {
            let n = coarse.len();
            for (((i, a), (c, f)), l) in i.iter_mut().zip(a.iter_mut()).zip(coarse.iter().zip(fine)).zip(local) {
                *i = clamp(c + self.intensity_mean * ((2.0 * f - 1.0) / 5.0), 0.0, 255.0);
                let base = self.alpha_min + self.multiplier * l;
                // base^sparsity, 0 for a base at or below 0 (a select, not a branch).
                let power = exp2(self.sparsity * log2(base.max(1e-30)));
                *a = clamp(if base > 0.0 { power } else { 0.0 } * self.density, 0.0, 1.0);
            }
            for k in 0..n {
                a3[3 * k..3 * k + 3].fill(a[k]);
                i3[3 * k..3 * k + 3].fill(i[k]);
            }
            for ((c, a), i) in bytes.iter_mut().zip(&a3).zip(&i3) {
                *c = truncate_u8((1.0 - a) * *c as f32 + a * i) as u8;
            }
        }
    }
}

/// `clamp` by comparisons, which vectorise (`f32::clamp` also checks its bounds and NaN).
#[inline(always)]
fn clamp(v: f32, lo: f32, hi: f32) -> f32 {
    if v < lo {
        lo
    } else if v > hi {
        hi
    } else {
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::seeding::{stream, Purpose};

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn vector_shading_matches_the_portable_one_bit_for_bit() {
        if !(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")) {
            return; // nothing to compare on this CPU
        }
        let mut rng = stream(9, Purpose::Augment, 0);
        let (w, h) = (37u32, 23u32);
        let n = (w * h) as usize;
        let mut plane =
            |scale: f32, offset: f32| -> Vec<f32> { (0..n).map(|_| rng.random::<f32>() * scale + offset).collect() };
        let (coarse, fine, local) = (plane(40.0, 215.0), plane(1.0, 0.0), plane(1.2, -0.1));
        let image = RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7) as u8, (y * 11) as u8, ((x + y) * 5) as u8]));
        let shade = Shade { intensity_mean: 240.0, alpha_min: 0.8, multiplier: 0.3, sparsity: 0.9, density: 0.6 };
        let (mut a, mut b) = (image.clone(), image);
        // SAFETY: the CPU was checked for AVX2 and FMA above.
        unsafe { shade.apply_avx2(&mut a, &coarse, &fine, &local) };
        shade.apply_portable(&mut b, &coarse, &fine, &local);
        assert_eq!(a, b);
    }
}

//! Rain and snow: imgaug 0.4.0's particle layers (`RainLayer`, `SnowflakesLayer`), 1-3 per image.
//!
//! A layer salts a black plane at a reduced resolution, gates it with coarse Beta noise,
//! resizes it bicubically to the image, blurs it (snow: a little Gaussian blur first), smears
//! it along the fall direction, and blends it over the image. Rain blends each drop towards a
//! light grey. Snow adds a faint glow, then takes the maximum with the brightened flakes.

use image::RgbImage;
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::filters::{gaussian_blur, motion_blur, resize_cubic, truncate_u8, Plane};
use super::{check_range, AugmentError, Range};

/// Rain drops' alpha gain (imgaug: "increases the visibility of drops a bit").
const DROP_VISIBILITY: f32 = 1.3;

/// The coarse resolution of the gate that thins particles out region by region, pixels.
const GATE_SIZE_PX: usize = 8;

/// Parameters of rain (imgaug `Rain()` defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RainParams {
    /// Layers per image, drawn uniformly (inclusive).
    pub layers: (u32, u32),
    /// Share of salted pixels per layer.
    pub density: Range,
    /// 1 = particles everywhere, 0 = strongly patchy.
    pub density_uniformity: Range,
    /// Drop size as a fraction of the image: the noise is drawn at `1 - drop_size` resolution.
    pub drop_size: Range,
    /// Unused by rain's blend (kept for imgaug parity of the parameter set).
    pub drop_size_uniformity: Range,
    /// Fall direction, degrees from vertical.
    pub angle_deg: Range,
    /// Streak length as a fraction of the long side of the image.
    pub speed: Range,
    /// Draw every layer afresh. imgaug 0.4.0 (`false`, the default) gives its three layer
    /// augmenters one copied random state, so an image with n layers gets one layer n times.
    pub distinct_layers: bool,
}

impl Default for RainParams {
    fn default() -> Self {
        RainParams {
            layers: (1, 3),
            density: Range::new(0.03, 0.14),
            density_uniformity: Range::new(0.8, 1.0),
            drop_size: Range::new(0.01, 0.02),
            drop_size_uniformity: Range::new(0.2, 0.5),
            angle_deg: Range::new(-15.0, 15.0),
            speed: Range::new(0.04, 0.20),
            distinct_layers: false,
        }
    }
}

/// Parameters of snow (imgaug `Snowflakes()` defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SnowParams {
    pub layers: (u32, u32),
    pub density: Range,
    pub density_uniformity: Range,
    pub flake_size: Range,
    pub flake_size_uniformity: Range,
    pub angle_deg: Range,
    pub speed: Range,
    /// Gaussian blur sigma as a fraction of the long side, clamped to `blur_sigma_limits`.
    pub blur_sigma_fraction: Range,
    pub blur_sigma_limits: (f64, f64),
    /// Draw every layer afresh; see [`RainParams::distinct_layers`].
    pub distinct_layers: bool,
}

impl Default for SnowParams {
    fn default() -> Self {
        SnowParams {
            layers: (1, 3),
            density: Range::new(0.005, 0.075),
            density_uniformity: Range::new(0.3, 0.9),
            flake_size: Range::new(0.2, 0.7),
            flake_size_uniformity: Range::new(0.4, 0.8),
            angle_deg: Range::new(-30.0, 30.0),
            speed: Range::new(0.007, 0.03),
            blur_sigma_fraction: Range::new(0.0001, 0.001),
            blur_sigma_limits: (0.5, 3.75),
            distinct_layers: false,
        }
    }
}

fn check_layers(kind: &str, layers: (u32, u32)) -> Result<(), AugmentError> {
    if layers.0 == 0 || layers.1 < layers.0 || layers.1 > 10 {
        return Err(AugmentError::Parameter {
            kind: kind.into(),
            name: "layers".into(),
            reason: format!("{layers:?} must be 1 <= min <= max <= 10"),
        });
    }
    Ok(())
}

impl RainParams {
    /// # Errors
    /// A parameter out of range.
    pub fn validate(&self) -> Result<(), AugmentError> {
        check_layers("rain", self.layers)?;
        check_range(&self.density, "rain", "density", 0.0, 1.0)?;
        check_range(&self.density_uniformity, "rain", "density_uniformity", 0.0, 1.0)?;
        check_range(&self.drop_size, "rain", "drop_size", 0.0, 0.999)?;
        check_range(&self.drop_size_uniformity, "rain", "drop_size_uniformity", 0.0, 1.0)?;
        check_range(&self.angle_deg, "rain", "angle_deg", -90.0, 90.0)?;
        check_range(&self.speed, "rain", "speed", 0.0, 1.0)
    }
}

impl SnowParams {
    /// # Errors
    /// A parameter out of range.
    pub fn validate(&self) -> Result<(), AugmentError> {
        check_layers("snow", self.layers)?;
        check_range(&self.density, "snow", "density", 0.0, 1.0)?;
        check_range(&self.density_uniformity, "snow", "density_uniformity", 0.0, 1.0)?;
        check_range(&self.flake_size, "snow", "flake_size", 0.0, 0.999)?;
        check_range(&self.flake_size_uniformity, "snow", "flake_size_uniformity", 0.0, 1.0)?;
        check_range(&self.angle_deg, "snow", "angle_deg", -90.0, 90.0)?;
        check_range(&self.speed, "snow", "speed", 0.0, 1.0)?;
        check_range(&self.blur_sigma_fraction, "snow", "blur_sigma_fraction", 0.0, 1.0)?;
        let (lo, hi) = self.blur_sigma_limits;
        if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && hi >= lo) {
            return Err(AugmentError::Parameter {
                kind: "snow".into(),
                name: "blur_sigma_limits".into(),
                reason: format!("{:?}", self.blur_sigma_limits),
            });
        }
        Ok(())
    }
}

/// A salted plane: each pixel with probability `p` gets imgaug's salt value, 255 times
/// `0.5 + |Beta(0.5, 0.5) - 0.5|` (U-shaped over 128-255), else 0. Gaps between salted pixels
/// are drawn from the geometric distribution, so the cost follows the salted count.
fn salt(width: usize, height: usize, p: f64, rng: &mut impl Rng) -> Plane {
    let mut plane = Plane::new(width, height);
    if p <= 0.0 {
        return plane;
    }
    let n = plane.data.len();
    let log_q = (1.0 - p.min(1.0 - 1e-12)).ln();
    let mut i = 0usize;
    loop {
        let u: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
        // Both logs are negative, so the ratio is >= 0 and truncation is the floor.
        let gap = if p >= 1.0 { 0 } else { (u.ln() / log_q) as usize };
        i = i.saturating_add(gap);
        if i >= n {
            break;
        }
        let v: f64 = rng.random();
        // Beta(0.5, 0.5) = sin^2(pi v / 2); folded onto the upper half.
        let value01 = 0.5 + 0.5 * (std::f64::consts::PI * v).cos().abs();
        plane.data[i] = (value01 * 255.0) as u32 as f32;
        i += 1;
    }
    plane
}

/// Thins a salted plane with Beta(1, 1 - uniformity) gates drawn on an 8x8 grid and resized
/// bicubically (clipped to 0-1), so particles thin out smoothly region by region.
fn gate(plane: &mut Plane, uniformity: f64, rng: &mut impl Rng) {
    let b = (1.0 - uniformity).max(1e-3);
    let coarse = Plane {
        width: GATE_SIZE_PX,
        height: GATE_SIZE_PX,
        // Beta(1, b) by inversion: 1 - (1 - U)^(1/b).
        data: (0..GATE_SIZE_PX * GATE_SIZE_PX)
            .map(|_| (1.0 - (1.0 - rng.random::<f64>()).powf(1.0 / b)) as f32)
            .collect(),
    };
    let gates = resize_cubic(&coarse, plane.width, plane.height);
    for (v, g) in plane.data.iter_mut().zip(&gates.data) {
        *v = truncate_u8(*v * g.clamp(0.0, 1.0)) as f32;
    }
}

/// The smeared particle plane of one layer, at the image's size, in 0-255.
struct LayerDraw {
    density: f64,
    density_uniformity: f64,
    size: f64,
    angle_deg: f64,
    speed: f64,
}

fn particle_plane(
    draw: &LayerDraw,
    width: usize,
    height: usize,
    gaussian_sigma: Option<f32>,
    rng: &mut impl Rng,
) -> Plane {
    let factor = (1.0 - draw.size).clamp(0.001, 1.0);
    let (wd, hd) = (((width as f64 * factor) as usize).max(1), ((height as f64 * factor) as usize).max(1));
    let mut noise = salt(wd, hd, draw.density, rng);
    gate(&mut noise, draw.density_uniformity, rng);
    let mut noise = resize_cubic(&noise, width, height);
    noise.quantize_u8();
    if let Some(sigma) = gaussian_sigma {
        noise = gaussian_blur(&noise, sigma);
        noise.quantize_u8();
    }
    let k = (draw.speed * width.max(height) as f64) as usize;
    if k > 1 {
        noise = motion_blur(&noise, k.max(3), draw.angle_deg as f32);
        noise.quantize_u8();
    }
    noise
}

fn layer_count(layers: (u32, u32), rng: &mut impl Rng) -> u32 {
    rng.random_range(layers.0..=layers.1)
}

/// One image's particle layers, each its plane and its blend, blended in order. No draw
/// depends on the image, so they are all made before the image is.
#[derive(Debug, Clone)]
pub struct ParticleDraw {
    layers: Vec<(Plane, Lut)>,
}

impl ParticleDraw {
    /// Blends the layers over the image in place.
    pub fn apply(&self, image: &mut RgbImage) {
        for (noise, table) in &self.layers {
            table.apply(image, noise);
        }
    }
}

/// Rain's layers for an image of `width` x `height` px.
pub fn draw_rain(width: u32, height: u32, params: &RainParams, rng: &mut impl Rng) -> ParticleDraw {
    let (w, h) = (width as usize, height as usize);
    let layers = layer_count(params.layers, rng);
    let draws = if params.distinct_layers { layers } else { 1 };
    let layers = (0..draws)
        .map(|_| {
            let (noise, colour) = rain_layer(params, w, h, rng);
            // Each channel value moves towards the drop grey by the drop's alpha and is
            // truncated, as imgaug's float-to-uint8 cast does: with whole noise values, a
            // table per noise value.
            let table = Lut::new(|n, c| {
                let a = (DROP_VISIBILITY * n as f32 / 255.0).min(1.0);
                truncate_u8((1.0 - a) * c as f32 + a * colour) as u8
            });
            let repeats = if params.distinct_layers { 1 } else { layers };
            (noise, table.repeated(repeats))
        })
        .collect();
    ParticleDraw { layers }
}

/// A blend of one particle layer as a table: `out = table[noise][channel value]`, for noise
/// planes of whole values 0-255.
#[derive(Clone)]
struct Lut(Vec<u8>);

impl std::fmt::Debug for Lut {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Lut({} entries)", self.0.len())
    }
}

impl Lut {
    fn new(f: impl Fn(usize, usize) -> u8) -> Lut {
        Lut((0..256 * 256).map(|i| f(i >> 8, i & 255)).collect())
    }

    /// The same blend applied `times` times in a row (imgaug's repeated layers).
    fn repeated(self, times: u32) -> Lut {
        if times <= 1 {
            return self;
        }
        let mut out = self.0.clone();
        for _ in 1..times {
            for (row_out, row) in out.chunks_exact_mut(256).zip(self.0.chunks_exact(256)) {
                for v in row_out.iter_mut() {
                    *v = row[*v as usize];
                }
            }
        }
        Lut(out)
    }

    fn apply(&self, image: &mut RgbImage, noise: &Plane) {
        let raw: &mut [u8] = image;
        for (px, &n) in raw.chunks_exact_mut(3).zip(&noise.data) {
            let n = n as usize;
            if n == 0 {
                continue; // no particle here: every blend leaves the pixel as it is
            }
            let row = &self.0[(n << 8)..(n << 8) + 256];
            for c in px.iter_mut() {
                *c = row[*c as usize];
            }
        }
    }
}

/// One rain layer: its smeared drop plane and the drops' grey.
fn rain_layer(params: &RainParams, w: usize, h: usize, rng: &mut impl Rng) -> (Plane, f32) {
    let draw = LayerDraw {
        size: params.drop_size.sample(rng),
        angle_deg: params.angle_deg.sample(rng),
        speed: params.speed.sample(rng),
        density: params.density.sample(rng),
        density_uniformity: params.density_uniformity.sample(rng),
    };
    let _ = params.drop_size_uniformity.sample(rng);
    let noise = particle_plane(&draw, w, h, None, rng);
    // imgaug picks the drop grey from the noise itself: 110 + 130 mod the sum of the first
    // 1000 values of the noise tiled to three channels (333 whole pixels and one more value).
    let head: f32 =
        noise.data.iter().take(333).map(|v| 3.0 * v).sum::<f32>() + noise.data.get(333).copied().unwrap_or(0.0);
    let noise_sum = if head > 0.0 { head } else { 1.0 };
    (noise, 110.0 + (130.0 % noise_sum))
}

/// One snow layer's blend as a table over its noise: a faint glow added, then the maximum
/// with the flake itself.
fn snow_layer(params: &SnowParams, w: usize, h: usize, rng: &mut impl Rng) -> (Plane, Lut) {
    let flake_size = params.flake_size.sample(rng);
    let uniformity = params.flake_size_uniformity.sample(rng);
    let draw = LayerDraw {
        size: flake_size,
        angle_deg: params.angle_deg.sample(rng),
        speed: params.speed.sample(rng),
        density: params.density.sample(rng),
        density_uniformity: params.density_uniformity.sample(rng),
    };
    let sigma_fraction = params.blur_sigma_fraction.sample(rng);
    let (lo, hi) = params.blur_sigma_limits;
    let sigma = (w.max(h) as f64 * sigma_fraction).clamp(lo, hi) as f32;
    let noise = particle_plane(&draw, w, h, Some(sigma), rng);
    // Gamma contrast makes flake sizes less uniform; the gain makes them visible again.
    // With the noise in whole values 0-255, both blends become tables: the glow adds
    // floor(glow x flake) to a channel, then the flake itself is the floor of the maximum.
    let gamma = 1.0 + 2.0 * (1.0 - uniformity);
    let gain = 1.0 + 5.0 * (1.0 - uniformity);
    let glow = 0.1 + 20.0 * draw.speed;
    let main = 1.0 + 20.0 * draw.speed;
    // imgaug's gamma table truncates (f32 arithmetic, then a cast to uint8).
    let flake = |v: usize| ((255.0 * (v as f32 / 255.0).powf(gamma as f32)).clamp(0.0, 255.0) as u8) as f64 * gain;
    let glow_add: Vec<u8> = (0..256).map(|v| (glow * flake(v)).clamp(0.0, 255.0) as u8).collect();
    let peak: Vec<u8> = (0..256).map(|v| (main * flake(v)).clamp(0.0, 255.0) as u8).collect();
    (noise, Lut::new(|n, c| (c as u8).saturating_add(glow_add[n]).max(peak[n])))
}

/// Snow's layers for an image of `width` x `height` px.
pub fn draw_snow(width: u32, height: u32, params: &SnowParams, rng: &mut impl Rng) -> ParticleDraw {
    let (w, h) = (width as usize, height as usize);
    let layers = layer_count(params.layers, rng);
    let draws = if params.distinct_layers { layers } else { 1 };
    let layers = (0..draws)
        .map(|_| {
            let (noise, table) = snow_layer(params, w, h, rng);
            let repeats = if params.distinct_layers { 1 } else { layers };
            (noise, table.repeated(repeats))
        })
        .collect();
    ParticleDraw { layers }
}

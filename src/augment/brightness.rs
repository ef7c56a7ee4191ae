//! Brightness: imgaug's `imgcorruptlike.Brightness()` (from the ImageNet-C corruptions): the
//! HSV value of every pixel raised by `c = (0.1, 0.2, 0.3, 0.4, 0.5)[severity - 1]`, clipped at 1.
//!
//! With hue and saturation fixed, RGB is proportional to V, so the HSV round trip reduces to
//! scaling each pixel by `min(V + c, 1) / V` (a black pixel becomes grey `c`): exact, and two
//! orders of magnitude cheaper than converting.

use image::RgbImage;
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::AugmentError;

/// Value added per severity level 1-5.
const SHIFT: [f64; 5] = [0.1, 0.2, 0.3, 0.4, 0.5];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BrightParams {
    /// Severity drawn uniformly from this inclusive range of 1-5.
    pub severity: (u8, u8),
}

impl Default for BrightParams {
    fn default() -> Self {
        BrightParams { severity: (1, 5) }
    }
}

impl BrightParams {
    /// # Errors
    /// A severity outside 1-5.
    pub fn validate(&self) -> Result<(), AugmentError> {
        let (lo, hi) = self.severity;
        if lo < 1 || hi > 5 || hi < lo {
            return Err(AugmentError::Parameter {
                kind: "bright".into(),
                name: "severity".into(),
                reason: format!("{:?} must be within 1-5, min <= max", self.severity),
            });
        }
        Ok(())
    }
}

/// One image's severity, as the scale of a pixel per its largest channel value and the grey
/// of a black pixel.
#[derive(Debug, Clone)]
pub struct BrightDraw {
    scale: Vec<f64>,
    grey: u8,
}

pub fn draw(params: &BrightParams, rng: &mut impl Rng) -> BrightDraw {
    let severity = rng.random_range(params.severity.0..=params.severity.1);
    let shift = SHIFT[severity as usize - 1];
    // The result depends only on (channel, max channel): tabulate the scale per max value.
    let scale: Vec<f64> = (0..256)
        .map(|v| {
            let v = v as f64 / 255.0;
            if v > 0.0 {
                (v + shift).min(1.0) / v
            } else {
                0.0
            }
        })
        .collect();
    BrightDraw { scale, grey: (shift * 255.0) as u8 }
}

impl BrightDraw {
    /// Brightens the image in place.
    pub fn apply(&self, image: &mut RgbImage) {
        for px in image.pixels_mut() {
            let max = px.0[0].max(px.0[1]).max(px.0[2]);
            if max == 0 {
                px.0 = [self.grey; 3];
                continue;
            }
            let s = self.scale[max as usize];
            for c in px.0.iter_mut() {
                *c = (*c as f64 * s).min(255.0) as u8;
            }
        }
    }
}

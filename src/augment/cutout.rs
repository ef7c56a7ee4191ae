//! Cutout: one square of constant grey (imgaug `Cutout(size=0.2)`: side 0.2 of the shorter image
//! side, centre uniform over the image, the part inside the image filled with 128).

use image::RgbImage;
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::{check_range, AugmentError, Range};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CutoutParams {
    /// Side of the square as a fraction of the shorter image side.
    pub size: Range,
    /// Fill value for every channel.
    pub fill: u8,
}

impl Default for CutoutParams {
    fn default() -> Self {
        CutoutParams { size: Range::new(0.2, 0.2), fill: 128 }
    }
}

impl CutoutParams {
    /// # Errors
    /// A size outside (0, 1].
    pub fn validate(&self) -> Result<(), AugmentError> {
        check_range(&self.size, "cutout", "size", 1e-6, 1.0)
    }
}

/// The square of one image of `width` x `height` px: the part of it inside the image.
#[derive(Debug, Clone)]
pub struct CutoutDraw {
    x: (u32, u32),
    y: (u32, u32),
    fill: u8,
}

pub fn draw(width: u32, height: u32, params: &CutoutParams, rng: &mut impl Rng) -> CutoutDraw {
    let (w, h) = (width as f64, height as f64);
    let side = params.size.sample(rng) * w.min(h);
    let (cx, cy) = (rng.random::<f64>() * w, rng.random::<f64>() * h);
    let x0 = (cx - side / 2.0).round().max(0.0) as u32;
    let y0 = (cy - side / 2.0).round().max(0.0) as u32;
    let x1 = ((cx + side / 2.0).round().min(w)) as u32;
    let y1 = ((cy + side / 2.0).round().min(h)) as u32;
    CutoutDraw { x: (x0, x1), y: (y0, y1), fill: params.fill }
}

impl CutoutDraw {
    /// Fills the square in place.
    pub fn apply(&self, image: &mut RgbImage) {
        for y in self.y.0..self.y.1 {
            for x in self.x.0..self.x.1 {
                image.put_pixel(x, y, image::Rgb([self.fill; 3]));
            }
        }
    }
}

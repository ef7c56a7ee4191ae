//! `routes.png`: the planned routes and class centroids drawn over a reduced orthophoto, for a
//! person to check a dataset at a glance. It does not depend on the split, so `uavnav split`
//! keeps it as it is.

use std::path::Path;

use image::{Rgb, RgbImage};

use super::DatasetError;
use crate::geo::{GeoError, Georef, MapPoint, Orthophoto};

/// Longest side of the preview, pixels.
const PREVIEW_SIDE: usize = 1024;

/// A raster canvas in map coordinates.
pub struct MapCanvas<'a> {
    georef: &'a Georef,
    factor: f64,
    pub image: RgbImage,
}

impl<'a> MapCanvas<'a> {
    /// The map reduced to at most `PREVIEW_SIDE` pixels on its long side, darkened so that
    /// lines drawn over it stand out.
    ///
    /// # Errors
    /// A map read by windows that cannot be read.
    pub fn new(map: &'a Orthophoto) -> Result<MapCanvas<'a>, GeoError> {
        let (w, h) = (map.width_px(), map.height_px());
        let step = w.max(h).div_ceil(PREVIEW_SIDE).max(1);
        let (cw, ch) = ((w / step).max(1), (h / step).max(1));
        let mut rgb = map.pixels().sample_grid(step, cw, ch)?;
        for value in &mut rgb {
            *value = *value / 10 * 7;
        }
        let image = RgbImage::from_raw(cw as u32, ch as u32, rgb).unwrap_or_default();
        Ok(MapCanvas { georef: &map.georef, factor: 1.0 / step as f64, image })
    }

    /// The map reduced as in [`MapCanvas::new`], in light grey quantised to 6 levels: coloured
    /// lines stand out, and the PNG stays several times smaller than the colour canvas.
    ///
    /// # Errors
    /// As [`MapCanvas::new`].
    pub fn muted(map: &'a Orthophoto) -> Result<MapCanvas<'a>, GeoError> {
        let mut canvas = MapCanvas::new(map)?;
        for px in canvas.image.pixels_mut() {
            let [r, g, b] = px.0;
            // Undo the darkening of `new` roughly, then grey, quantise and lift.
            let grey = (r as u32 * 77 + g as u32 * 150 + b as u32 * 29) >> 8;
            let level = (grey * 10 / 7).min(255) * 6 / 256;
            let value = (120 + level * 20) as u8;
            *px = Rgb([value, value, value]);
        }
        Ok(canvas)
    }

    fn to_canvas(&self, p: MapPoint) -> (f64, f64) {
        let (c, r) = self.georef.to_pixel(p);
        (c * self.factor, r * self.factor)
    }

    fn put(&mut self, x: i64, y: i64, colour: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as u32) < self.image.width() && (y as u32) < self.image.height() {
            self.image.put_pixel(x as u32, y as u32, Rgb(colour));
        }
    }

    /// A line of width `width` pixels through map points.
    pub fn polyline(&mut self, points: &[MapPoint], colour: [u8; 3], width: i64) {
        for pair in points.windows(2) {
            let (a, b) = (self.to_canvas(pair[0]), self.to_canvas(pair[1]));
            let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
            for s in 0..=steps {
                let t = s as f64 / steps as f64;
                let (x, y) = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
                for dy in 0..width {
                    for dx in 0..width {
                        self.put(x as i64 + dx - width / 2, y as i64 + dy - width / 2, colour);
                    }
                }
            }
        }
    }

    /// A filled disc of radius `radius` pixels at a map point.
    pub fn dot(&mut self, p: MapPoint, colour: [u8; 3], radius: i64) {
        let (x, y) = self.to_canvas(p);
        for dy in -radius..=radius {
            for dx in -radius..=radius {
                if dx * dx + dy * dy <= radius * radius {
                    self.put(x as i64 + dx, y as i64 + dy, colour);
                }
            }
        }
    }

    /// Writes the canvas as PNG.
    ///
    /// # Errors
    /// I/O or encoding failure.
    pub fn save(&self, path: &Path) -> Result<(), DatasetError> {
        self.image
            .save_with_format(path, image::ImageFormat::Png)
            .map_err(|e| DatasetError::Invalid { path: path.to_path_buf(), reason: format!("writing PNG: {e}") })
    }
}

/// Draws route plans (yellow), their starts (green) and ends (red) and the class centroids
/// (white) over the map.
///
/// # Errors
/// I/O or encoding failure.
pub fn write_preview(
    path: &Path,
    map: &Orthophoto,
    plans: &[Vec<MapPoint>],
    centroids: &[MapPoint],
) -> Result<(), DatasetError> {
    let mut canvas = MapCanvas::new(map)?;
    for plan in plans {
        canvas.polyline(plan, [250, 210, 40], 1);
    }
    for c in centroids {
        canvas.dot(*c, [255, 255, 255], 2);
    }
    for plan in plans {
        if let (Some(first), Some(last)) = (plan.first(), plan.last()) {
            canvas.dot(*first, [40, 220, 60], 4);
            canvas.dot(*last, [230, 40, 40], 4);
        }
    }
    canvas.save(path)
}

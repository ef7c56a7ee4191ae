//! Downward pinhole camera: a pose over the orthophoto and the heading-up view it sees.
//!
//! A view is rendered by inverse mapping: every output pixel is traced to the ground and
//! sampled bilinearly, so a rotated view has no black corners as long as its footprint lies on
//! the map (the reference harness rotated after cropping, which left them). When the view is
//! coarser than the map by a factor of two or more, sampling happens on a box-filtered level of
//! a mip pyramid, so sub-metre maps do not alias. Pixels whose ground point is off the map get
//! the fill colour and are counted; a view whose centre is off the map is an error.
//!
//! A map held in memory gets its whole pyramid up front; a map read by windows gets it tile by
//! tile, through a bounded cache (`tiles.rs`), and each view is sampled from the window of the
//! level its footprint covers. Both give the same bytes.

use std::borrow::Cow;

use serde::{Deserialize, Serialize};

use crate::geo::{Affine, Georef, MapPoint, Orthophoto, Pixels, Window};

pub mod registration;
mod tiles;

/// Errors of rendering a view.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RenderError {
    #[error("view centre ({x_m:.1}, {y_m:.1}) m is outside the map")]
    CentreOutsideMap { x_m: f64, y_m: f64 },
    #[error("invalid pose: {reason}")]
    InvalidPose { reason: String },
    #[error("output buffer holds {got} bytes, a {width}x{height} RGB view needs {need}")]
    BufferSize { got: usize, need: usize, width: u32, height: u32 },
    #[error("reading the map failed: {reason}")]
    Read { reason: String },
}

/// A pinhole camera looking straight down.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Camera {
    /// Horizontal field of view, degrees.
    pub hfov_deg: f64,
    pub width_px: u32,
    pub height_px: u32,
}

impl Camera {
    /// The paper's camera: 320x180 frames, 134 m wide at 80 m altitude (79.9 deg).
    pub fn paper() -> Camera {
        Camera { hfov_deg: 2.0 * (67.0f64 / 80.0).atan().to_degrees(), width_px: 320, height_px: 180 }
    }

    /// Ground footprint (width, height) in metres at an altitude.
    pub fn footprint_m(&self, altitude_m: f64) -> (f64, f64) {
        let width = 2.0 * altitude_m * (self.hfov_deg.to_radians() / 2.0).tan();
        (width, width * self.height_px as f64 / self.width_px as f64)
    }

    /// Ground sampling distance of the view, metres per output pixel.
    pub fn metres_per_pixel(&self, altitude_m: f64) -> f64 {
        self.footprint_m(altitude_m).0 / self.width_px as f64
    }

    /// Radius of the circle that holds the footprint at any heading, metres.
    pub fn footprint_radius_m(&self, altitude_m: f64) -> f64 {
        let (w, h) = self.footprint_m(altitude_m);
        0.5 * w.hypot(h)
    }

    pub fn buffer_len(&self) -> usize {
        self.width_px as usize * self.height_px as usize * 3
    }
}

/// Where the camera is: map position, altitude above ground, heading.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: MapPoint,
    pub altitude_m: f64,
    /// Direction the top of the image faces, degrees counter-clockwise from east.
    pub heading_deg: f64,
}

/// What a render did besides writing pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RenderStats {
    /// Output pixels whose ground point fell off the map (given the fill colour).
    pub outside_pixels: u32,
}

/// The size and georeferencing of one pyramid level.
#[derive(Debug, Clone, Copy)]
struct LevelGeom {
    width: usize,
    height: usize,
    /// Map metres -> this level's pixel coordinates.
    pixel_from_map: Affine,
}

/// The levels of a map's pyramid: the map, then halves while both sides are at least 128 px.
fn pyramid_geometry(georef: &Georef) -> Vec<LevelGeom> {
    let mut levels =
        vec![LevelGeom { width: georef.width_px, height: georef.height_px, pixel_from_map: georef.pixel_from_map }];
    // Level pixel = source pixel / 2 (the box covers source pixels 2c and 2c+1).
    let half = Affine([0.0, 0.5, 0.0, 0.0, 0.0, 0.5]);
    while let Some(last) = levels.last().copied() {
        if last.width < 128 || last.height < 128 {
            break;
        }
        levels.push(LevelGeom {
            width: last.width / 2,
            height: last.height / 2,
            pixel_from_map: half.compose(&last.pixel_from_map),
        });
    }
    levels
}

/// Where the levels' pixels are.
enum Levels {
    /// Every level, packed as `0x00BBGGRR` (bilinear weights apply to two channels per
    /// multiply), row-major.
    Memory(Vec<Vec<u32>>),
    /// Tiles made on demand from a map read by windows.
    Tiled(tiles::Pyramid),
}

/// The pixels a view samples: a window of one level, `col0`/`row0` its top-left level pixel.
struct Samples<'a> {
    pixels: Cow<'a, [u32]>,
    stride: usize,
    col0: usize,
    row0: usize,
}

const LANES: u32 = 0x00FF_00FF;

fn pack(rgb: &[u8]) -> u32 {
    rgb[0] as u32 | (rgb[1] as u32) << 8 | (rgb[2] as u32) << 16
}

/// Bilinear blend of four packed pixels with 8-bit fractional offsets `wx`, `wy` (0-255).
/// The four weights sum to exactly 256, so two channels share one multiply without carry.
#[inline(always)]
fn bilinear(p00: u32, p01: u32, p10: u32, p11: u32, wx: u32, wy: u32) -> u32 {
    let w11 = (wx * wy + 128) >> 8;
    let (w01, w10) = (wx - w11, wy - w11);
    let w00 = 256 + w11 - wx - wy;
    let rb = ((p00 & LANES) * w00 + (p01 & LANES) * w01 + (p10 & LANES) * w10 + (p11 & LANES) * w11 + 0x0080_0080) >> 8;
    let g = (((p00 >> 8) & LANES) * w00
        + ((p01 >> 8) & LANES) * w01
        + ((p10 >> 8) & LANES) * w10
        + ((p11 >> 8) & LANES) * w11
        + 0x0080_0080)
        >> 8;
    (rb & LANES) | ((g & LANES) << 8)
}

#[inline(always)]
fn put(px: &mut [u8], packed: u32) {
    px[0] = packed as u8;
    px[1] = (packed >> 8) as u8;
    px[2] = (packed >> 16) as u8;
}

/// Fixed-point scale of sampling coordinates (16 fractional bits).
const FIX: f64 = 65536.0;

/// Renders views of one orthophoto. Cheap to share between threads.
pub struct Renderer {
    georef: Georef,
    geometry: Vec<LevelGeom>,
    levels: Levels,
    fill: [u8; 3],
}

impl Renderer {
    /// A renderer over a map: for a map in memory the whole mip pyramid is built now (about a
    /// third more memory than the map itself); for a map read by windows it is made tile by tile
    /// as views need it.
    pub fn new(map: &Orthophoto) -> Renderer {
        match map.pixels() {
            Pixels::Memory { rgb, .. } => {
                let geometry = pyramid_geometry(&map.georef);
                let mut levels: Vec<Vec<u32>> = vec![rgb.chunks_exact(3).map(pack).collect()];
                for pair in geometry.windows(2) {
                    let (below, level) = (&pair[0], &pair[1]);
                    let pixels = downsample_pixels(&levels[levels.len() - 1], below.width, level.width, level.height);
                    levels.push(pixels);
                }
                Renderer { georef: map.georef.clone(), geometry, levels: Levels::Memory(levels), fill: [0, 0, 0] }
            }
            Pixels::Windows(_) => Renderer::windowed(map),
        }
    }

    /// A renderer that makes its pyramid tile by tile whatever way the map is held, as
    /// [`Renderer::new`] does for a map read by windows.
    pub fn windowed(map: &Orthophoto) -> Renderer {
        let geometry = pyramid_geometry(&map.georef);
        let pyramid = tiles::Pyramid::new(map.pixels().clone(), geometry.clone());
        Renderer { georef: map.georef.clone(), geometry, levels: Levels::Tiled(pyramid), fill: [0, 0, 0] }
    }

    /// Colour of pixels whose ground point is off the map.
    pub fn with_fill(mut self, fill: [u8; 3]) -> Renderer {
        self.fill = fill;
        self
    }

    pub fn georef(&self) -> &Georef {
        &self.georef
    }

    /// Renders the view of `pose` into `out` (RGB, row-major, `camera.buffer_len()` bytes).
    ///
    /// # Errors
    /// [`RenderError::CentreOutsideMap`] when the pose is off the map; invalid poses (non-finite
    /// or non-positive altitude); a buffer of the wrong size.
    pub fn render_into(&self, camera: &Camera, pose: &Pose, out: &mut [u8]) -> Result<RenderStats, RenderError> {
        let need = camera.buffer_len();
        if out.len() != need {
            return Err(RenderError::BufferSize {
                got: out.len(),
                need,
                width: camera.width_px,
                height: camera.height_px,
            });
        }
        let view = self.prepare(camera, pose)?;
        Ok(RenderStats { outside_pixels: view.rows(0, out) })
    }

    /// Everything of the view of `pose` but its pixels, which [`View::rows`] then renders a
    /// band of rows at a time (on as many threads as there are bands; each row comes out the
    /// same whichever band renders it). [`Renderer::render_into`] is this and one band.
    ///
    /// # Errors
    /// As [`Renderer::render_into`], but for the buffer.
    pub fn prepare(&self, camera: &Camera, pose: &Pose) -> Result<View<'_>, RenderError> {
        if !pose.position.is_finite() || !pose.heading_deg.is_finite() {
            return Err(RenderError::InvalidPose { reason: format!("non-finite pose {pose:?}") });
        }
        if !(pose.altitude_m.is_finite() && pose.altitude_m > 0.0) {
            return Err(RenderError::InvalidPose { reason: format!("altitude {} m", pose.altitude_m) });
        }
        if !self.georef.contains(pose.position) {
            return Err(RenderError::CentreOutsideMap { x_m: pose.position.x_m, y_m: pose.position.y_m });
        }
        let ground_per_px = camera.metres_per_pixel(pose.altitude_m);
        let level_index = self.level_for(ground_per_px);
        let level = self.geometry[level_index];

        // Output pixel (u, v) centre -> map point: p0 + u * step_u + v * step_v.
        let heading = pose.heading_deg.to_radians();
        let forward = (heading.cos(), heading.sin());
        let right = (heading.sin(), -heading.cos());
        let (w, h) = (camera.width_px as f64, camera.height_px as f64);
        let (du, dv) = (0.5 - w / 2.0, h / 2.0 - 0.5);
        let p0 = (
            pose.position.x_m + ground_per_px * (du * right.0 + dv * forward.0),
            pose.position.y_m + ground_per_px * (du * right.1 + dv * forward.1),
        );
        let step_u = (ground_per_px * right.0, ground_per_px * right.1);
        let step_v = (-ground_per_px * forward.0, -ground_per_px * forward.1);
        // ... and into level pixels, shifted by half a pixel so integer coordinates are centres.
        let t = &level.pixel_from_map.0;
        let origin = level.pixel_from_map.apply(p0.0, p0.1);
        let origin = (origin.0 - 0.5, origin.1 - 0.5);
        let col_u = t[1] * step_u.0 + t[2] * step_u.1;
        let row_u = t[4] * step_u.0 + t[5] * step_u.1;
        let col_v = t[1] * step_v.0 + t[2] * step_v.1;
        let row_v = t[4] * step_v.0 + t[5] * step_v.1;

        let width = camera.width_px as usize;
        let height = camera.height_px as usize;
        let samples = match &self.levels {
            Levels::Memory(levels) => {
                Samples { pixels: Cow::Borrowed(&levels[level_index]), stride: level.width, col0: 0, row0: 0 }
            }
            Levels::Tiled(pyramid) => {
                let rect = footprint_window(&level, origin, (col_u, row_u), (col_v, row_v), width, height);
                let pixels = pyramid.window(level_index, rect)?;
                Samples { pixels: Cow::Owned(pixels), stride: rect.width, col0: rect.col, row0: rect.row }
            }
        };
        Ok(View { level, origin, col_u, row_u, col_v, row_v, width, height, samples, fill: self.fill })
    }
}

/// A view about to be rendered ([`Renderer::prepare`]): where each output pixel samples the
/// map, and the map pixels it samples.
pub struct View<'a> {
    level: LevelGeom,
    origin: (f64, f64),
    col_u: f64,
    row_u: f64,
    col_v: f64,
    row_v: f64,
    width: usize,
    height: usize,
    samples: Samples<'a>,
    fill: [u8; 3],
}

impl View<'_> {
    /// Output rows, of `width * 3` bytes each.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Renders output rows `first..` into `out` (whole rows, at most to the last); returns
    /// how many of their pixels fell off the map.
    pub fn rows(&self, first: usize, out: &mut [u8]) -> u32 {
        let View { level, origin, col_u, row_u, col_v, row_v, width, ref samples, .. } = *self;
        let (src, stride) = (&samples.pixels[..], samples.stride);
        let (base_c, base_r) = ((samples.col0 as i64) << 16, (samples.row0 as i64) << 16);

        let mut outside = 0u32;
        let (lw, lh) = (level.width as f64, level.height as f64);
        let last = self.height.saturating_sub(first);
        for (v, row_out) in out.chunks_exact_mut(width * 3).take(last).enumerate() {
            let vf = (first + v) as f64;
            let c_start = origin.0 + vf * col_v;
            let r_start = origin.1 + vf * row_v;
            let c_end = c_start + (width - 1) as f64 * col_u;
            let r_end = r_start + (width - 1) as f64 * row_u;
            // The row is a straight segment: inside the interior if both ends are. The float
            // test bounds the values; the fixed-point walk, whose rounded step drifts from the
            // exact one, is then checked at its own ends, so every sample square is on the map.
            let interior = c_start.min(c_end) >= 0.0
                && r_start.min(r_end) >= 0.0
                && c_start.max(c_end) < lw - 1.0
                && r_start.max(r_end) < lh - 1.0;
            let (c0, r0) = ((c_start * FIX).round() as i64, (r_start * FIX).round() as i64);
            let (dc, dr) = ((col_u * FIX).round() as i64, (row_u * FIX).round() as i64);
            let steps = (width - 1) as i64;
            let (c1, r1) = (c0 + steps * dc, r0 + steps * dr);
            let (last_c, last_r) = (((level.width - 1) as i64) << 16, ((level.height - 1) as i64) << 16);
            if interior && c0.min(c1) >= 0 && r0.min(r1) >= 0 && c0.max(c1) < last_c && r0.max(r1) < last_r {
                // Window-relative from here on: the window holds every sample square.
                let (mut c, mut r) = (c0 - base_c, r0 - base_r);
                for px in row_out.chunks_exact_mut(3) {
                    let i = (r >> 16) as usize * stride + (c >> 16) as usize;
                    let (wx, wy) = (((c >> 8) & 0xFF) as u32, ((r >> 8) & 0xFF) as u32);
                    put(px, bilinear(src[i], src[i + 1], src[i + stride], src[i + stride + 1], wx, wy));
                    c += dc;
                    r += dr;
                }
                continue;
            }
            for (u, px) in row_out.chunks_exact_mut(3).enumerate() {
                let c = c_start + u as f64 * col_u;
                let r = r_start + u as f64 * row_u;
                // On the map when the point lies within the raster's outer edge.
                if !(c >= -0.5 && r >= -0.5 && c <= lw - 0.5 && r <= lh - 0.5) {
                    put(px, pack(&self.fill));
                    outside += 1;
                    continue;
                }
                // Within half a pixel of the edge the edge pixel is replicated.
                let c = c.clamp(0.0, lw - 1.0);
                let r = r.clamp(0.0, lh - 1.0);
                let (c0, r0) = (c.floor() as usize, r.floor() as usize);
                let (c1, r1) = ((c0 + 1).min(level.width - 1), (r0 + 1).min(level.height - 1));
                let wx = ((c - c0 as f64) * 256.0) as u32;
                let wy = ((r - r0 as f64) * 256.0) as u32;
                let at = |row: usize, col: usize| src[(row - samples.row0) * stride + col - samples.col0];
                put(px, bilinear(at(r0, c0), at(r0, c1), at(r1, c0), at(r1, c1), wx.min(255), wy.min(255)));
            }
        }
        outside
    }
}

impl Renderer {
    /// Renders the view of `pose` as a new image.
    ///
    /// # Errors
    /// As [`Renderer::render_into`].
    pub fn render(&self, camera: &Camera, pose: &Pose) -> Result<(image::RgbImage, RenderStats), RenderError> {
        let mut buffer = vec![0u8; camera.buffer_len()];
        let stats = self.render_into(camera, pose, &mut buffer)?;
        let image =
            image::RgbImage::from_raw(camera.width_px, camera.height_px, buffer).ok_or(RenderError::BufferSize {
                got: 0,
                need: camera.buffer_len(),
                width: camera.width_px,
                height: camera.height_px,
            })?;
        Ok((image, stats))
    }

    /// The pyramid level whose pixels are no larger than the view's (2^k source pixels each).
    fn level_for(&self, ground_per_px: f64) -> usize {
        let ratio = ground_per_px / self.georef.metres_per_pixel();
        if ratio < 2.0 {
            return 0;
        }
        (ratio.log2().floor() as usize).min(self.geometry.len() - 1)
    }
}

/// The window of a level that holds every sample square of a view: the bounds of its four
/// corner samples (sample positions are affine in the output pixel), widened by a pixel for the
/// bilinear neighbour and the fixed-point walk's drift, and clipped to the level.
fn footprint_window(
    level: &LevelGeom,
    origin: (f64, f64),
    step_u: (f64, f64),
    step_v: (f64, f64),
    width: usize,
    height: usize,
) -> Window {
    let (last_u, last_v) = ((width - 1) as f64, (height - 1) as f64);
    let corners = [(0.0, 0.0), (last_u, 0.0), (0.0, last_v), (last_u, last_v)]
        .map(|(u, v)| (origin.0 + u * step_u.0 + v * step_v.0, origin.1 + u * step_u.1 + v * step_v.1));
    let span = |values: [f64; 4], size: usize| {
        let lo = values.iter().copied().fold(f64::INFINITY, f64::min).floor() - 1.0;
        let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max).floor() + 2.0;
        let last = (size - 1) as f64;
        let (lo, hi) = (lo.clamp(0.0, last) as usize, hi.clamp(0.0, last) as usize);
        (lo, hi - lo + 1)
    };
    let (col, cols) = span(corners.map(|p| p.0), level.width);
    let (row, rows) = span(corners.map(|p| p.1), level.height);
    Window { col, row, width: cols, height: rows }
}

/// Halves `width * 2` x `height * 2` (or more) packed pixels of stride `stride` with a 2x2 box
/// filter into `width` x `height`.
fn downsample_pixels(src: &[u32], stride: usize, width: usize, height: usize) -> Vec<u32> {
    let mut pixels = vec![0u32; width * height];
    for r in 0..height {
        for c in 0..width {
            let i = 2 * r * stride + 2 * c;
            let quad = [src[i], src[i + 1], src[i + stride], src[i + stride + 1]];
            let rb: u32 = quad.iter().map(|p| p & LANES).sum();
            let g: u32 = quad.iter().map(|p| (p >> 8) & LANES).sum();
            pixels[r * width + c] = ((rb + 0x0002_0002) >> 2) & LANES | ((((g + 0x0002_0002) >> 2) & LANES) << 8);
        }
    }
    pixels
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 64x64 map at 1 m/px whose red channel is the column and green the row.
    fn gradient_map() -> Orthophoto {
        let (w, h) = (64usize, 64usize);
        let mut rgb = vec![0u8; w * h * 3];
        for r in 0..h {
            for c in 0..w {
                rgb[(r * w + c) * 3] = (c * 4) as u8;
                rgb[(r * w + c) * 3 + 1] = (r * 4) as u8;
                rgb[(r * w + c) * 3 + 2] = 100;
            }
        }
        let map_from_pixel = Affine([1000.0, 1.0, 0.0, 2064.0, 0.0, -1.0]);
        Orthophoto::synthetic("gradient", map_from_pixel, w, h, rgb).unwrap()
    }

    fn small_camera() -> Camera {
        // 16x8 px, 16 m wide at 10 m altitude: 1 m per output pixel.
        Camera { hfov_deg: 2.0 * (0.8f64).atan().to_degrees(), width_px: 16, height_px: 8 }
    }

    #[test]
    fn heading_up_view_faces_the_heading() {
        let map = gradient_map();
        let renderer = Renderer::new(&map);
        let camera = small_camera();
        let centre = MapPoint::new(1032.0, 2032.0);
        // Heading north (90 deg): image up is north, so the top rows have smaller map rows.
        let (img, stats) =
            renderer.render(&camera, &Pose { position: centre, altitude_m: 10.0, heading_deg: 90.0 }).unwrap();
        assert_eq!(stats.outside_pixels, 0);
        assert!(img.get_pixel(8, 0)[1] < img.get_pixel(8, 7)[1]);
        assert!(img.get_pixel(0, 4)[0] < img.get_pixel(15, 4)[0], "east is to the right");
        // Heading east (0 deg): image up is east, so the top has larger columns; right is south.
        let (img, _) =
            renderer.render(&camera, &Pose { position: centre, altitude_m: 10.0, heading_deg: 0.0 }).unwrap();
        assert!(img.get_pixel(8, 0)[0] > img.get_pixel(8, 7)[0]);
        assert!(img.get_pixel(0, 4)[1] < img.get_pixel(15, 4)[1], "south is to the right");
    }

    #[test]
    fn bilinear_sampling_reproduces_a_linear_ramp() {
        let map = gradient_map();
        let renderer = Renderer::new(&map);
        let camera = small_camera();
        let pose = Pose { position: MapPoint::new(1032.0, 2032.0), altitude_m: 10.0, heading_deg: 90.0 };
        let (img, _) = renderer.render(&camera, &pose).unwrap();
        // Output pixel u centre is at map x = 1032 - 8 + u + 0.5, i.e. column 24.5 + u; the
        // ramp value at column c (centre convention, c - 0.5) is 4 * (c - 0.5).
        for u in 0..16u32 {
            let want = 4.0 * (24.5 + u as f64 - 0.5);
            assert!((img.get_pixel(u, 3)[0] as f64 - want).abs() <= 1.0, "u {u}");
        }
    }

    #[test]
    fn off_map_pixels_are_filled_and_counted() {
        let map = gradient_map();
        let renderer = Renderer::new(&map).with_fill([7, 7, 7]);
        let camera = small_camera();
        // Centre 2 m inside the western edge: the left 6 columns are off the map.
        let pose = Pose { position: MapPoint::new(1002.0, 2032.0), altitude_m: 10.0, heading_deg: 90.0 };
        let (img, stats) = renderer.render(&camera, &pose).unwrap();
        assert_eq!(stats.outside_pixels, 6 * 8);
        assert_eq!(img.get_pixel(0, 0).0, [7, 7, 7]);
        assert_ne!(img.get_pixel(15, 0).0, [7, 7, 7]);
    }

    #[test]
    fn a_view_rendered_in_bands_is_the_view_rendered_whole() {
        let map = gradient_map();
        let camera = small_camera();
        // Rotated and part off the map, from memory and from tiles.
        let pose = Pose { position: MapPoint::new(1003.0, 2030.0), altitude_m: 10.0, heading_deg: 33.0 };
        for renderer in [Renderer::new(&map).with_fill([7, 7, 7]), Renderer::windowed(&map).with_fill([7, 7, 7])] {
            let (whole, stats) = renderer.render(&camera, &pose).unwrap();
            assert!(stats.outside_pixels > 0);
            let view = renderer.prepare(&camera, &pose).unwrap();
            let mut banded = vec![0u8; camera.buffer_len()];
            let row = camera.width_px as usize * 3;
            let mut outside = 0;
            // Bands of 3, 3 and 2 rows.
            for (i, band) in banded.chunks_mut(3 * row).enumerate() {
                outside += view.rows(3 * i, band);
            }
            assert_eq!(banded, whole.into_raw());
            assert_eq!(outside, stats.outside_pixels);
        }
    }

    #[test]
    fn a_row_ending_a_hair_inside_the_last_map_row_stays_on_the_map() {
        // Heading east, each output row walks down the map's rows: r(u) = r0 + u * g. With g a
        // shade over 1 px the fixed-point step rounds up, so 15 steps drift about 1e-4 px
        // further than the exact end, which is placed 5e-5 px before the last row. A bench on
        // `generalize` read past the raster's end there.
        let map = gradient_map();
        let renderer = Renderer::new(&map);
        let camera = small_camera();
        let g = 1.0 + 0.6 / FIX;
        let y = 2000.5 + 7.5 * g + 5e-5;
        let pose = Pose { position: MapPoint::new(1032.0, y), altitude_m: 10.0 * g, heading_deg: 0.0 };
        let (img, stats) = renderer.render(&camera, &pose).unwrap();
        assert_eq!(stats.outside_pixels, 0);
        // The last sample sits on the last map row: green 4 * 63 = 252, within rounding.
        assert!(img.get_pixel(15, 4)[1] >= 250, "{:?}", img.get_pixel(15, 4));
    }

    #[test]
    fn centre_off_the_map_is_an_error() {
        let map = gradient_map();
        let renderer = Renderer::new(&map);
        let pose = Pose { position: MapPoint::new(990.0, 2032.0), altitude_m: 10.0, heading_deg: 0.0 };
        let err = renderer.render(&small_camera(), &pose).unwrap_err();
        assert!(matches!(err, RenderError::CentreOutsideMap { .. }));
        let bad = Pose { altitude_m: f64::NAN, ..pose };
        assert!(matches!(renderer.render(&small_camera(), &bad).unwrap_err(), RenderError::InvalidPose { .. }));
    }

    #[test]
    fn paper_camera_matches_the_paper_footprint() {
        let (w, h) = Camera::paper().footprint_m(80.0);
        assert!((w - 134.0).abs() < 1e-9 && (h - 75.375).abs() < 1e-9);
        assert!((Camera::paper().hfov_deg - 79.9).abs() < 0.05);
    }

    /// A 1100x700 px map at 1 m/px of seeded noise: several tiles across, four pyramid levels.
    fn noise_map() -> Orthophoto {
        use rand::Rng;
        let (w, h) = (1100usize, 700usize);
        let mut rng = crate::seeding::stream(3, crate::seeding::Purpose::Split, 0);
        let rgb: Vec<u8> = (0..w * h * 3).map(|_| rng.random()).collect();
        let map_from_pixel = Affine([5000.0, 1.0, 0.0, 9000.0, 0.0, -1.0]);
        Orthophoto::synthetic("noise", map_from_pixel, w, h, rgb).unwrap()
    }

    #[test]
    fn a_map_rendered_tile_by_tile_gives_the_bytes_of_the_whole_pyramid() {
        use rand::Rng;
        let map = noise_map();
        let (whole, tiled) = (Renderer::new(&map), Renderer::windowed(&map));
        assert!(matches!(whole.levels, Levels::Memory(_)) && matches!(tiled.levels, Levels::Tiled(_)));
        assert_eq!(whole.geometry.len(), 4);
        let camera = Camera::paper();
        let mut rng = crate::seeding::stream(4, crate::seeding::Purpose::Split, 1);
        let (mut seen_levels, mut outside) = (std::collections::BTreeSet::new(), 0);
        for _ in 0..300 {
            // Anywhere on the map (edges and corners included), at any heading, from views finer
            // than the map to views coarser than its top level.
            let pose = Pose {
                position: MapPoint::new(5000.0 + rng.random_range(0.0..1100.0), 9000.0 - rng.random_range(0.0..700.0)),
                altitude_m: 10f64.powf(rng.random_range(1.0..3.3)),
                heading_deg: rng.random_range(-180.0..180.0),
            };
            seen_levels.insert(whole.level_for(camera.metres_per_pixel(pose.altitude_m)));
            let (a, stats_a) = whole.render(&camera, &pose).unwrap();
            let (b, stats_b) = tiled.render(&camera, &pose).unwrap();
            assert_eq!(stats_a, stats_b, "{pose:?}");
            assert!(a.as_raw() == b.as_raw(), "{pose:?}");
            outside += stats_a.outside_pixels;
        }
        assert_eq!(seen_levels.len(), 4, "every level rendered: {seen_levels:?}");
        assert!(outside > 0, "some views leave the map");
    }

    #[test]
    fn the_tile_cache_evicts_the_least_recently_used_tile_first() {
        let mut cache = tiles::TileCache::default();
        let tile = |v: u32| std::sync::Arc::new(vec![v; 1024]);
        let budget = 3 * 4096;
        for i in 0..3 {
            cache.insert((99, 0, i, 0), tile(i as u32), budget);
        }
        assert!(cache.get(&(99, 0, 0, 0)).is_some());
        cache.insert((99, 0, 3, 0), tile(3), budget);
        assert_eq!(cache.bytes, budget);
        assert!(cache.get(&(99, 0, 1, 0)).is_none(), "the least recently used went first");
        assert!(cache.get(&(99, 0, 0, 0)).is_some() && cache.get(&(99, 0, 3, 0)).is_some());
        // A tile larger than the whole budget is still kept while it is the newest.
        cache.insert((99, 1, 0, 0), std::sync::Arc::new(vec![0; 8192]), budget);
        assert!(cache.get(&(99, 1, 0, 0)).is_some());
        cache.forget(99);
        assert_eq!((cache.bytes, cache.entries.len(), cache.order.len()), (0, 0, 0));
    }
}

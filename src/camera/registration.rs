//! Terminal homing on the end frame: where the end point lies relative to the current view,
//! found by registering the two views on the ground plane.
//!
//! Both views are resampled into north-up grids of `cell_m` metres around their centres (the
//! camera's heading is known: it faces the commanded heading; the end frame faces the route's
//! last leg). The grids are high-passed, so fog's low-frequency veil and brightness shifts
//! drop out, and compared by masked normalised cross-correlation over every shift at once
//! (Padfield's formulation, six correlations computed as three packed inverse FFTs). The
//! flight altitude is unknown to the UAV under the altitude disturbance, so the current view is
//! tried at several assumed altitudes and the best-scoring one is kept.
//!
//! The answer is the end point's offset from the view centre in map metres, with the NCC
//! score of the peak and how distinct it is from the best shift away from it.

use std::sync::Arc;

use image::RgbImage;
use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};

/// Grid cells per footprint width the homing policy and V011 use: the grid then holds the
/// footprint at any heading and a cell spans about three pixels.
pub const CELLS_PER_WIDTH: f64 = 112.0;

/// How the views are compared.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HomingConfig {
    /// Ground size of a grid cell, metres (about a 112th of the footprint's width works well:
    /// the grid then holds the footprint at any heading and a cell spans about three pixels).
    pub cell_m: f64,
    /// Grid side, cells.
    pub cells: usize,
    /// Side of the local mean removed by the high pass, cells (odd).
    pub highpass_cells: usize,
    /// Least overlap of the two footprints at a shift, as a share of the smaller footprint.
    pub min_overlap: f64,
    /// Least NCC score of a fix.
    pub min_score: f64,
    /// Least margin of the peak over the best score at least `exclusion_cells` away.
    pub min_margin: f64,
    pub exclusion_cells: usize,
    /// Assumed altitudes of the current view, as factors of the nominal altitude, in the order
    /// tried. The first one that gives a fix scoring `accept_score` or more ends the search.
    pub altitude_factors: &'static [f64],
    pub accept_score: f64,
}

impl Default for HomingConfig {
    fn default() -> HomingConfig {
        HomingConfig {
            cell_m: 6.0,
            cells: 128,
            highpass_cells: 9,
            min_overlap: 0.25,
            min_score: 0.30,
            min_margin: 0.08,
            exclusion_cells: 4,
            altitude_factors: &[1.0, 0.89, 1.13, 0.78, 1.28, 0.68, 1.45, 0.58, 0.52],
            accept_score: 0.55,
        }
    }
}

/// A registered view: where the end point is, seen from the view centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fix {
    /// End point minus view centre, map metres (x east, y north).
    pub offset: (f64, f64),
    /// NCC at the peak, -1..1.
    pub score: f64,
    /// Peak score minus the best score away from the peak.
    pub margin: f64,
    /// The altitude factor the fix was found at.
    pub altitude_factor: f64,
}

impl Fix {
    pub fn distance_m(&self) -> f64 {
        self.offset.0.hypot(self.offset.1)
    }
}

/// A view resampled onto the ground grid: high-passed values and the footprint mask.
struct Grid {
    values: Vec<f32>,
    mask: Vec<f32>,
    area: f64,
}

/// The end frame, prepared once per flight: its grid's spectra at the padded size.
pub struct EndTarget {
    config: HomingConfig,
    fft: Arc<dyn Fft<f32>>,
    ifft: Arc<dyn Fft<f32>>,
    /// conj of the spectra of m1, f1*m1, f1^2*m1.
    m1: Vec<Complex<f32>>,
    f1: Vec<Complex<f32>>,
    q1: Vec<Complex<f32>>,
    area: f64,
}

/// Grey levels of a view, box-smoothed 3x3 (the grid cells are a few pixels wide).
struct Grey {
    values: Vec<f32>,
    width: usize,
    height: usize,
}

fn smoothed_grey(image: &RgbImage) -> Grey {
    let (w, h) = (image.width() as usize, image.height() as usize);
    let raw = image.as_raw();
    let grey: Vec<f32> =
        raw.chunks_exact(3).map(|p| (f32::from(p[0]) + f32::from(p[1]) + f32::from(p[2])) / 3.0).collect();
    let mut rows = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let (a, b) = (x.saturating_sub(1), (x + 1).min(w - 1));
            rows[y * w + x] = (grey[y * w + a] + grey[y * w + x] + grey[y * w + b]) / 3.0;
        }
    }
    let mut out = vec![0.0f32; w * h];
    for y in 0..h {
        let (a, b) = (y.saturating_sub(1), (y + 1).min(h - 1));
        for x in 0..w {
            out[y * w + x] = (rows[a * w + x] + rows[y * w + x] + rows[b * w + x]) / 3.0;
        }
    }
    Grey { values: out, width: w, height: h }
}

/// Resamples a view (camera top facing `heading_deg`, `metres_per_pixel` on the ground) onto a
/// north-up grid centred on the view centre, then removes the masked local mean and scales the
/// footprint to zero mean and unit variance.
fn ground_grid(view: &Grey, heading_deg: f64, metres_per_pixel: f64, config: &HomingConfig) -> Grid {
    let n = config.cells;
    let empty = || Grid { values: vec![0.0; n * n], mask: vec![0.0; n * n], area: 0.0 };
    let (grey, w, h) = (&view.values, view.width, view.height);
    if w < 4 || h < 4 || !(metres_per_pixel.is_finite() && metres_per_pixel > 0.0) {
        return empty();
    }
    let heading = heading_deg.to_radians();
    let (fwd, right) = ((heading.cos(), heading.sin()), (heading.sin(), -heading.cos()));
    let mut values = vec![0.0f32; n * n];
    let mut mask = vec![0.0f32; n * n];
    let half = n as f64 / 2.0;
    for i in 0..n {
        let dy = (half - 0.5 - i as f64) * config.cell_m;
        for j in 0..n {
            let dx = (j as f64 - half + 0.5) * config.cell_m;
            let u = (dx * right.0 + dy * right.1) / metres_per_pixel + w as f64 / 2.0 - 0.5;
            let v = h as f64 / 2.0 - 0.5 - (dx * fwd.0 + dy * fwd.1) / metres_per_pixel;
            // Stay a pixel inside the frame so the bilinear taps and the smoothing are real.
            if !(u >= 1.0 && v >= 1.0 && u <= (w - 2) as f64 && v <= (h - 2) as f64) {
                continue;
            }
            let (u0, v0) = (u.floor() as usize, v.floor() as usize);
            let (fu, fv) = ((u - u0 as f64) as f32, (v - v0 as f64) as f32);
            let at = |y: usize, x: usize| grey[y * w + x];
            let top = at(v0, u0) * (1.0 - fu) + at(v0, u0 + 1) * fu;
            let bottom = at(v0 + 1, u0) * (1.0 - fu) + at(v0 + 1, u0 + 1) * fu;
            values[i * n + j] = top * (1.0 - fv) + bottom * fv;
            mask[i * n + j] = 1.0;
        }
    }
    highpass(&mut values, &mask, n, config.highpass_cells);
    let area: f64 = mask.iter().map(|&m| f64::from(m)).sum();
    if area > 1.0 {
        let mean = values.iter().zip(&mask).map(|(&v, &m)| f64::from(v * m)).sum::<f64>() / area;
        let var =
            values.iter().zip(&mask).map(|(&v, &m)| f64::from(m) * (f64::from(v) - mean).powi(2)).sum::<f64>() / area;
        let scale = if var > 1e-12 { 1.0 / var.sqrt() } else { 0.0 };
        for (v, &m) in values.iter_mut().zip(&mask) {
            *v = if m > 0.0 { ((f64::from(*v) - mean) * scale) as f32 } else { 0.0 };
        }
    }
    Grid { values, mask, area }
}

/// Subtracts the mean over the footprint cells of a `side` x `side` window, from summed-area
/// tables of the masked values and of the mask.
fn highpass(values: &mut [f32], mask: &[f32], n: usize, side: usize) {
    let r = side / 2;
    let stride = n + 1;
    let mut sv = vec![0.0f64; stride * stride];
    let mut sm = vec![0.0f64; stride * stride];
    for i in 0..n {
        for j in 0..n {
            let k = (i + 1) * stride + j + 1;
            let m = f64::from(mask[i * n + j]);
            sv[k] = f64::from(values[i * n + j]) * m + sv[k - 1] + sv[k - stride] - sv[k - stride - 1];
            sm[k] = m + sm[k - 1] + sm[k - stride] - sm[k - stride - 1];
        }
    }
    let rect = |t: &[f64], i0: usize, j0: usize, i1: usize, j1: usize| {
        t[i1 * stride + j1] - t[i0 * stride + j1] - t[i1 * stride + j0] + t[i0 * stride + j0]
    };
    for i in 0..n {
        let (i0, i1) = (i.saturating_sub(r), (i + r + 1).min(n));
        for j in 0..n {
            if mask[i * n + j] == 0.0 {
                continue;
            }
            let (j0, j1) = (j.saturating_sub(r), (j + r + 1).min(n));
            let count = rect(&sm, i0, j0, i1, j1);
            let mean = rect(&sv, i0, j0, i1, j1) / count.max(1.0);
            values[i * n + j] = (f64::from(values[i * n + j]) - mean) as f32;
        }
    }
}

/// 2-D FFT of a `side` x `side` row-major array, in place (rows, then columns).
fn fft2(data: &mut [Complex<f32>], side: usize, fft: &dyn Fft<f32>, column: &mut Vec<Complex<f32>>) {
    let mut scratch = vec![Complex::new(0.0, 0.0); fft.get_inplace_scratch_len()];
    fft.process_with_scratch(data, &mut scratch);
    column.resize(side, Complex::new(0.0, 0.0));
    for x in 0..side {
        for y in 0..side {
            column[y] = data[y * side + x];
        }
        fft.process_with_scratch(column, &mut scratch);
        for y in 0..side {
            data[y * side + x] = column[y];
        }
    }
}

/// Spectra of two real arrays from one complex FFT of `a + i b`.
fn split_spectra(z: &[Complex<f32>], side: usize) -> (Vec<Complex<f32>>, Vec<Complex<f32>>) {
    let mut a = vec![Complex::new(0.0, 0.0); z.len()];
    let mut b = vec![Complex::new(0.0, 0.0); z.len()];
    for y in 0..side {
        let my = (side - y) % side;
        for x in 0..side {
            let mx = (side - x) % side;
            let zk = z[y * side + x];
            let zm = z[my * side + mx].conj();
            a[y * side + x] = (zk + zm) * 0.5;
            // (zk - zm) / 2i
            let d = (zk - zm) * 0.5;
            b[y * side + x] = Complex::new(d.im, -d.re);
        }
    }
    (a, b)
}

/// A grid's spectra at the padded size (twice the grid's side): of `m + i f m` packed in one
/// transform, and of `f^2 m`.
fn spectra(grid: &Grid, n: usize, fft: &dyn Fft<f32>) -> (Vec<Complex<f32>>, Vec<Complex<f32>>) {
    let side = 2 * n;
    let mut column = Vec::new();
    let mut z = vec![Complex::new(0.0, 0.0); side * side];
    let mut q = vec![Complex::new(0.0, 0.0); side * side];
    for i in 0..n {
        for j in 0..n {
            let (f, m) = (grid.values[i * n + j], grid.mask[i * n + j]);
            z[i * side + j] = Complex::new(m, f * m);
            q[i * side + j] = Complex::new(f * f * m, 0.0);
        }
    }
    fft2(&mut z, side, fft, &mut column);
    fft2(&mut q, side, fft, &mut column);
    (z, q)
}

impl EndTarget {
    /// Prepares the end frame, seen facing `heading_deg` at `metres_per_pixel`.
    pub fn new(end_frame: &RgbImage, heading_deg: f64, metres_per_pixel: f64, config: HomingConfig) -> EndTarget {
        let side = 2 * config.cells;
        let mut planner = FftPlanner::<f32>::new();
        let fft = planner.plan_fft_forward(side);
        let ifft = planner.plan_fft_inverse(side);
        let grid = ground_grid(&smoothed_grey(end_frame), heading_deg, metres_per_pixel, &config);
        let (z, q) = spectra(&grid, config.cells, fft.as_ref());
        let (m1, f1) = split_spectra(&z, side);
        let conj = |v: Vec<Complex<f32>>| v.into_iter().map(|c| c.conj()).collect::<Vec<_>>();
        EndTarget { config, fft, ifft, m1: conj(m1), f1: conj(f1), q1: conj(q), area: grid.area }
    }

    /// Registers the current view (facing `heading_deg`, at nominal `metres_per_pixel`) against
    /// the end frame, trying the configured altitude factors; `None` when no shift is a
    /// confident match.
    pub fn locate(&self, view: &RgbImage, heading_deg: f64, metres_per_pixel: f64) -> Option<Fix> {
        // The grey image is the same at every assumed altitude; only the resampling differs.
        let grey = smoothed_grey(view);
        let mut best: Option<Fix> = None;
        for &factor in self.config.altitude_factors {
            if let Some(fix) = self.locate_at(&grey, heading_deg, metres_per_pixel * factor, factor) {
                let better = best.is_none_or(|b| fix.score > b.score);
                if better {
                    best = Some(fix);
                }
                if fix.score >= self.config.accept_score {
                    break;
                }
            }
        }
        best
    }

    fn locate_at(&self, view: &Grey, heading_deg: f64, metres_per_pixel: f64, factor: f64) -> Option<Fix> {
        let surface = self.surface_of(view, heading_deg, metres_per_pixel)?;
        let (offset, score, margin) = surface.peak(self.config.exclusion_cells)?;
        if score < self.config.min_score || margin < self.config.min_margin {
            return None;
        }
        Some(Fix { offset, score, margin, altitude_factor: factor })
    }

    /// The NCC of the current view (facing `heading_deg`, at `metres_per_pixel`) against the
    /// end frame at every shift of the ground grid, before any threshold: what
    /// [`EndTarget::locate`] finds its peak in, for callers that pool several views' evidence.
    /// `None` when either view covers too little of the grid.
    pub fn surface(&self, view: &RgbImage, heading_deg: f64, metres_per_pixel: f64) -> Option<Surface> {
        self.surface_of(&smoothed_grey(view), heading_deg, metres_per_pixel)
    }

    fn surface_of(&self, view: &Grey, heading_deg: f64, metres_per_pixel: f64) -> Option<Surface> {
        let config = &self.config;
        let (n, side) = (config.cells, 2 * config.cells);
        let grid = ground_grid(view, heading_deg, metres_per_pixel, config);
        if grid.area < 16.0 || self.area < 16.0 {
            return None;
        }
        let mut column = Vec::new();
        let (z, q2) = spectra(&grid, n, self.fft.as_ref());
        let (m2, f2) = split_spectra(&z, side);
        let i = Complex::new(0.0f32, 1.0);
        // Correlations C[a, b](s) = sum_x a(x) b(x + s) = IFFT(conj(A) B), two per transform.
        let mut nm: Vec<Complex<f32>> = (0..side * side).map(|k| self.m1[k] * m2[k] + i * self.f1[k] * m2[k]).collect();
        let mut s2q: Vec<Complex<f32>> =
            (0..side * side).map(|k| self.m1[k] * f2[k] + i * self.q1[k] * m2[k]).collect();
        let mut s22: Vec<Complex<f32>> =
            (0..side * side).map(|k| self.m1[k] * q2[k] + i * self.f1[k] * f2[k]).collect();
        for data in [&mut nm, &mut s2q, &mut s22] {
            fft2(data, side, self.ifft.as_ref(), &mut column);
        }
        let norm = 1.0 / (side * side) as f64;
        let min_overlap = config.min_overlap * self.area.min(grid.area);
        // NCC at every shift with enough overlap; shifts are stored cyclically.
        let mut ncc = vec![f64::NEG_INFINITY; side * side];
        for k in 0..side * side {
            let overlap = f64::from(nm[k].re) * norm;
            if overlap < min_overlap {
                continue;
            }
            let s1 = f64::from(nm[k].im) * norm;
            let s2 = f64::from(s2q[k].re) * norm;
            let s11 = f64::from(s2q[k].im) * norm;
            let s22v = f64::from(s22[k].re) * norm;
            let s12 = f64::from(s22[k].im) * norm;
            let var1 = s11 - s1 * s1 / overlap;
            let var2 = s22v - s2 * s2 / overlap;
            if var1 <= 1e-6 * overlap || var2 <= 1e-6 * overlap {
                continue;
            }
            ncc[k] = (s12 - s1 * s2 / overlap) / (var1 * var2).sqrt();
        }
        Some(Surface { ncc, side, cell_m: config.cell_m })
    }
}

/// NCC at every shift of a ground grid (stored cyclically, `-inf` where the views overlap too
/// little), or the mean of several views' surfaces.
#[derive(Debug, Clone, PartialEq)]
pub struct Surface {
    ncc: Vec<f64>,
    side: usize,
    cell_m: f64,
}

impl Surface {
    /// The mean of `surfaces` (all of one grid) at every shift where at least `least` of them
    /// are defined; `None` when there are none, or they are of different grids.
    pub fn mean(surfaces: &[Surface], least: usize) -> Option<Surface> {
        let first = surfaces.first()?;
        if surfaces.iter().any(|s| s.side != first.side || s.cell_m != first.cell_m) {
            return None;
        }
        let (mut sum, mut count) = (vec![0.0f64; first.ncc.len()], vec![0usize; first.ncc.len()]);
        for surface in surfaces {
            for (k, v) in surface.ncc.iter().enumerate().filter(|(_, v)| v.is_finite()) {
                sum[k] += v;
                count[k] += 1;
            }
        }
        let ncc = sum
            .iter()
            .zip(&count)
            .map(|(s, &c)| if c >= least.max(1) { s / c as f64 } else { f64::NEG_INFINITY })
            .collect();
        Some(Surface { ncc, side: first.side, cell_m: first.cell_m })
    }

    /// The NCC at no shift, when defined.
    pub fn at_zero(&self) -> Option<f64> {
        Some(self.ncc[0]).filter(|v| v.is_finite())
    }

    /// The peak: the end point's offset from the view centre (map metres, x east, y north,
    /// refined to a fraction of a cell), its NCC, and its margin over the best shift more than
    /// `exclusion_cells` away; `None` when no shift is defined.
    pub fn peak(&self, exclusion_cells: usize) -> Option<((f64, f64), f64, f64)> {
        let (side, n) = (self.side, self.side / 2);
        let ncc = &self.ncc;
        let mut peak = (f64::NEG_INFINITY, 0usize);
        for (k, &value) in ncc.iter().enumerate() {
            if value > peak.0 {
                peak = (value, k);
            }
        }
        if !peak.0.is_finite() {
            return None;
        }
        let signed = |c: usize| if c >= n { c as i64 - side as i64 } else { c as i64 };
        let (py, px) = (peak.1 / side, peak.1 % side);
        let (sy, sx) = (signed(py), signed(px));
        let ex = exclusion_cells as i64;
        let mut second = f64::NEG_INFINITY;
        for (k, &v) in ncc.iter().enumerate() {
            let (y, x) = (signed(k / side), signed(k % side));
            if (y - sy).abs() > ex || (x - sx).abs() > ex {
                second = second.max(v);
            }
        }
        let margin = if second.is_finite() { peak.0 - second } else { peak.0 };
        // Sub-cell peak: a parabola through the neighbours along each axis.
        let at = |y: i64, x: i64| {
            let (y, x) = (y.rem_euclid(side as i64) as usize, x.rem_euclid(side as i64) as usize);
            ncc[y * side + x]
        };
        let refine = |minus: f64, centre: f64, plus: f64| {
            let denom = minus - 2.0 * centre + plus;
            if minus.is_finite() && plus.is_finite() && denom < 0.0 {
                (0.5 * (minus - plus) / denom).clamp(-0.5, 0.5)
            } else {
                0.0
            }
        };
        let fy = sy as f64 + refine(at(sy - 1, sx), peak.0, at(sy + 1, sx));
        let fx = sx as f64 + refine(at(sy, sx - 1), peak.0, at(sy, sx + 1));
        // G_view(x + s) matches G_end(x): s = (end - centre) / cell, rows counting south.
        Some(((fx * self.cell_m, -fy * self.cell_m), peak.0, margin))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::camera::{Camera, Pose, Renderer};
    use crate::geo::{Affine, MapPoint, Orthophoto};

    /// A 2 km square map at 2 m/px of seeded value noise (white noise, box-smoothed over
    /// 5 px, at two scales), so any view is distinctive.
    pub(crate) fn texture_map() -> Orthophoto {
        use rand::Rng;
        let side = 1000usize;
        let mut rng = crate::seeding::stream(7, crate::seeding::Purpose::Split, 0);
        let noise = |rng: &mut rand_chacha::ChaCha8Rng, cell: usize| {
            let cells = side / cell + 2;
            let raw: Vec<f64> = (0..cells * cells).map(|_| rng.random_range(-1.0..1.0)).collect();
            let mut out = vec![0.0; side * side];
            for r in 0..side {
                for c in 0..side {
                    let (fr, fc) = (r as f64 / cell as f64, c as f64 / cell as f64);
                    let (r0, c0) = (fr as usize, fc as usize);
                    let (wr, wc) = (fr - r0 as f64, fc - c0 as f64);
                    let at = |y: usize, x: usize| raw[y * cells + x];
                    out[r * side + c] = (at(r0, c0) * (1.0 - wc) + at(r0, c0 + 1) * wc) * (1.0 - wr)
                        + (at(r0 + 1, c0) * (1.0 - wc) + at(r0 + 1, c0 + 1) * wc) * wr;
                }
            }
            out
        };
        let fine = noise(&mut rng, 6);
        let coarse = noise(&mut rng, 40);
        let mut pixels = vec![0u8; side * side * 3];
        for k in 0..side * side {
            let g = (128.0 + 60.0 * fine[k] + 50.0 * coarse[k]).clamp(0.0, 255.0) as u8;
            pixels[3 * k] = g;
            pixels[3 * k + 1] = g.saturating_add(10);
            pixels[3 * k + 2] = g.saturating_sub(10);
        }
        let map_from_pixel = Affine([0.0, 2.0, 0.0, 2000.0, 0.0, -2.0]);
        Orthophoto::synthetic("texture", map_from_pixel, side, side, pixels).unwrap()
    }

    /// The texture map's renderer and the paper's camera.
    fn scene() -> (Renderer, Camera) {
        (Renderer::new(&texture_map()), Camera::paper())
    }

    fn view(renderer: &Renderer, camera: &Camera, x: f64, y: f64, altitude: f64, heading: f64) -> RgbImage {
        let pose = Pose { position: MapPoint::new(x, y), altitude_m: altitude, heading_deg: heading };
        renderer.render(camera, &pose).map(|(image, _)| image).unwrap()
    }

    #[test]
    fn finds_the_end_from_a_rotated_shifted_view() {
        let (renderer, camera) = scene();
        let altitude = 150.0;
        let gpp = camera.metres_per_pixel(altitude);
        let config = HomingConfig { cell_m: 3.0, ..HomingConfig::default() };
        let end = view(&renderer, &camera, 1000.0, 1000.0, altitude, 30.0);
        let target = EndTarget::new(&end, 30.0, gpp, config);
        for (dx, dy, heading) in [(0.0, 0.0, 30.0), (60.0, -25.0, 75.0), (-40.0, 50.0, -120.0), (90.0, 10.0, 170.0)] {
            let current = view(&renderer, &camera, 1000.0 - dx, 1000.0 - dy, altitude, heading);
            let fix = target.locate(&current, heading, gpp).unwrap();
            let error = (fix.offset.0 - dx).hypot(fix.offset.1 - dy);
            assert!(error < 3.0, "offset ({dx}, {dy}) at {heading} deg: got {:?}", fix);
            assert!(fix.score > 0.6, "{fix:?}");
        }
    }

    #[test]
    fn finds_the_end_at_an_unknown_altitude() {
        let (renderer, camera) = scene();
        let nominal = 150.0;
        let gpp = camera.metres_per_pixel(nominal);
        let config = HomingConfig { cell_m: 3.0, ..HomingConfig::default() };
        let end = view(&renderer, &camera, 1000.0, 1000.0, nominal, 0.0);
        let target = EndTarget::new(&end, 0.0, gpp, config);
        let current = view(&renderer, &camera, 1000.0 - 30.0, 1000.0 + 20.0, nominal * 1.3, 90.0);
        let fix = target.locate(&current, 90.0, gpp).unwrap();
        assert!((fix.offset.0 - 30.0).hypot(fix.offset.1 + 20.0) < 6.0, "{fix:?}");
        assert!((fix.altitude_factor - 1.3).abs() < 0.1, "{fix:?}");
    }

    #[test]
    fn degenerate_views_give_no_fix() {
        let config = HomingConfig::default();
        let target = EndTarget::new(&RgbImage::new(1, 1), 0.0, 2.0, config);
        assert!(target.locate(&RgbImage::new(320, 180), 0.0, 2.0).is_none());
        let target = EndTarget::new(&RgbImage::new(320, 180), 0.0, 2.0, config);
        assert!(target.locate(&RgbImage::new(2, 2), 0.0, 2.0).is_none());
        assert!(target.locate(&RgbImage::new(320, 180), 0.0, f64::NAN).is_none());
    }

    #[test]
    fn refuses_a_view_of_somewhere_else() {
        let (renderer, camera) = scene();
        let altitude = 150.0;
        let gpp = camera.metres_per_pixel(altitude);
        // 700 m away: no overlap at any shift the grid holds. (At other assumed altitudes a
        // look-alike can score; the homing policy refuses those by their distance from dead
        // reckoning.)
        let config = HomingConfig { cell_m: 3.0, altitude_factors: &[1.0], ..HomingConfig::default() };
        let end = view(&renderer, &camera, 500.0, 500.0, altitude, 0.0);
        let target = EndTarget::new(&end, 0.0, gpp, config);
        let current = view(&renderer, &camera, 1200.0, 1300.0, altitude, 0.0);
        let fix = target.locate(&current, 0.0, gpp);
        assert!(fix.is_none(), "{fix:?}");
    }
}

//! Single-channel image primitives the weather effects are built from, with the semantics of
//! the OpenCV calls imgaug makes: bicubic resize (a = -0.75, half-pixel centres, replicated
//! border), Gaussian blur, a one-sided motion-blur line, and power-law frequency noise.

use rand::Rng;
use rustfft::num_complex::Complex;
use rustfft::FftPlanner;

/// A single-channel float plane, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Plane {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl Plane {
    pub fn new(width: usize, height: usize) -> Plane {
        Plane { width, height, data: vec![0.0; width * height] }
    }

    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// Rounds and saturates every value to 0-255, as an OpenCV call on a uint8 image does.
    pub fn quantize_u8(&mut self) {
        for v in &mut self.data {
            // Clamp first, then round half up by truncation: no libm call in the loop.
            // (signed conversion: SSE2 has a vector instruction for it, not for unsigned)
            *v = ((*v).clamp(0.0, 255.0) + 0.5) as i32 as f32;
        }
    }
}

fn cubic_weights(t: f32) -> [f32; 4] {
    const A: f32 = -0.75;
    let w0 = ((A * (t + 1.0) - 5.0 * A) * (t + 1.0) + 8.0 * A) * (t + 1.0) - 4.0 * A;
    let w1 = ((A + 2.0) * t - (A + 3.0)) * t * t + 1.0;
    let w2 = ((A + 2.0) * (1.0 - t) - (A + 3.0)) * (1.0 - t) * (1.0 - t) + 1.0;
    [w0, w1, w2, 1.0 - w0 - w1 - w2]
}

/// Source taps (indices and weights) of every output index of a 1-D bicubic resize.
fn cubic_taps(source: usize, target: usize) -> Vec<([usize; 4], [f32; 4])> {
    let scale = source as f32 / target as f32;
    (0..target)
        .map(|d| {
            let f = (d as f32 + 0.5) * scale - 0.5;
            let s = f.floor();
            let w = cubic_weights(f - s);
            let s = s as isize;
            let idx = [s - 1, s, s + 1, s + 2].map(|i| i.clamp(0, source as isize - 1) as usize);
            (idx, w)
        })
        .collect()
}

/// Bicubic resize (OpenCV `INTER_CUBIC`): values may overshoot, as they do in OpenCV on floats.
pub fn resize_cubic(plane: &Plane, width: usize, height: usize) -> Plane {
    let columns = cubic_taps(plane.width, width);
    let rows = cubic_taps(plane.height, height);
    let mut horizontal = Plane::new(width, plane.height);
    for y in 0..plane.height {
        let src = &plane.data[y * plane.width..(y + 1) * plane.width];
        let dst = &mut horizontal.data[y * width..(y + 1) * width];
        for (out, (idx, w)) in dst.iter_mut().zip(&columns) {
            *out = src[idx[0]] * w[0] + src[idx[1]] * w[1] + src[idx[2]] * w[2] + src[idx[3]] * w[3];
        }
    }
    let mut out = Plane::new(width, height);
    for (y, (idx, w)) in rows.iter().enumerate() {
        let dst = &mut out.data[y * width..(y + 1) * width];
        let r = [0, 1, 2, 3].map(|k| &horizontal.data[idx[k] * width..(idx[k] + 1) * width]);
        for (x, v) in dst.iter_mut().enumerate() {
            *v = r[0][x] * w[0] + r[1][x] * w[1] + r[2][x] * w[2] + r[3][x] * w[3];
        }
    }
    out
}

fn reflect101(i: isize, n: usize) -> usize {
    let n = n as isize;
    if n == 1 {
        return 0;
    }
    let period = 2 * (n - 1);
    let m = i.rem_euclid(period);
    (if m < n { m } else { period - m }) as usize
}

/// `plane` with `margin` extra pixels on every side, filled by reflection (OpenCV's
/// `BORDER_REFLECT_101`), so filters can read neighbours without bounds logic.
fn padded(plane: &Plane, margin: usize) -> Plane {
    let (w, h) = (plane.width + 2 * margin, plane.height + 2 * margin);
    let mut out = Plane::new(w, h);
    for y in 0..h {
        let sy = reflect101(y as isize - margin as isize, plane.height);
        let src = &plane.data[sy * plane.width..(sy + 1) * plane.width];
        let dst = &mut out.data[y * w..(y + 1) * w];
        dst[margin..margin + plane.width].copy_from_slice(src);
        for x in 0..margin {
            dst[x] = src[reflect101(x as isize - margin as isize, plane.width)];
            dst[margin + plane.width + x] = src[reflect101((plane.width + x) as isize, plane.width)];
        }
    }
    out
}

/// Separable Gaussian blur with OpenCV's kernel size for a sigma (odd, at least 5 wide) and
/// reflected borders.
pub fn gaussian_blur(plane: &Plane, sigma: f32) -> Plane {
    let size = (((sigma * 3.3) as usize).max(5)) | 1;
    let radius = size / 2;
    let mut kernel: Vec<f32> =
        (0..size).map(|i| (-((i as f32 - radius as f32).powi(2)) / (2.0 * sigma * sigma)).exp()).collect();
    let sum: f32 = kernel.iter().sum();
    kernel.iter_mut().for_each(|k| *k /= sum);
    let (w, h) = (plane.width, plane.height);
    let source = padded(plane, radius);
    let pw = source.width;
    // Horizontal pass over the padded rows (keeping the vertical margin), then vertical.
    let mut horizontal = Plane::new(w, source.height);
    for y in 0..source.height {
        let src = &source.data[y * pw..(y + 1) * pw];
        let dst = &mut horizontal.data[y * w..(y + 1) * w];
        for (k, kv) in kernel.iter().enumerate() {
            for (d, s) in dst.iter_mut().zip(&src[k..k + w]) {
                *d += kv * s;
            }
        }
    }
    let mut out = Plane::new(w, h);
    for y in 0..h {
        let dst = &mut out.data[y * w..(y + 1) * w];
        for (k, kv) in kernel.iter().enumerate() {
            let src = &horizontal.data[(y + k) * w..(y + k + 1) * w];
            for (d, s) in dst.iter_mut().zip(src) {
                *d += kv * s;
            }
        }
    }
    out
}

/// Motion blur along a line of `length` pixels at `angle_deg` from the vertical, weighted
/// linearly from 1 at the leading end to 0 at the trailing end (imgaug's `MotionBlur` with
/// direction 1.0), normalised to sum 1.
///
/// The rotated line kernel is rasterised bilinearly into (row offset, column offset, weight)
/// taps, which are merged per offset; every output row then accumulates its taps from a
/// padded copy of the plane, all within cache. Only the taps of the line are visited, not the
/// whole k x k kernel.
pub fn motion_blur(plane: &Plane, length: usize, angle_deg: f32) -> Plane {
    let (w, h) = (plane.width, plane.height);
    if length <= 1 {
        return plane.clone();
    }
    let k = length | 1; // OpenCV kernels are odd
    let (sin, cos) = angle_deg.to_radians().sin_cos();
    let half = (k / 2) as f32;
    let mut taps: std::collections::BTreeMap<(isize, isize), f32> = std::collections::BTreeMap::new();
    let mut total = 0.0f32;
    for i in 0..k {
        let weight = 1.0 - i as f32 / (k - 1) as f32;
        if weight <= 0.0 {
            continue;
        }
        let along = i as f32 - half;
        let (dx, dy) = (along * sin, along * cos);
        let (x0, y0) = (dx.floor(), dy.floor());
        let (fx, fy) = (dx - x0, dy - y0);
        for (cx, cy, cw) in
            [(0, 0, (1.0 - fx) * (1.0 - fy)), (1, 0, fx * (1.0 - fy)), (0, 1, (1.0 - fx) * fy), (1, 1, fx * fy)]
        {
            if cw > 1e-6 {
                *taps.entry((y0 as isize + cy, x0 as isize + cx)).or_default() += weight * cw;
                total += weight * cw;
            }
        }
    }
    let margin = taps.keys().map(|(r, c)| r.unsigned_abs().max(c.unsigned_abs())).max().unwrap_or(0);
    let source = padded(plane, margin);
    let pw = source.width;
    let taps: Vec<(isize, isize, f32)> = taps.into_iter().map(|((r, c), v)| (r, c, v / total)).collect();
    let mut out = Plane::new(w, h);
    let mut starts = vec![0usize; taps.len()];
    for y in 0..h {
        for (start, &(dr, dc, _)) in starts.iter_mut().zip(&taps) {
            let row = (y as isize + dr + margin as isize) as usize;
            *start = row * pw + (dc + margin as isize) as usize;
        }
        let dst = &mut out.data[y * w..(y + 1) * w];
        // Blocks of LANES output pixels accumulate every tap in registers, stored once.
        let mut x0 = 0;
        while x0 < w {
            let n = LANES.min(w - x0);
            let mut acc = [0.0f32; LANES];
            for (start, &(_, _, weight)) in starts.iter().zip(&taps) {
                let src = &source.data[start + x0..start + x0 + n];
                for (a, s) in acc.iter_mut().zip(src) {
                    *a += weight * s;
                }
            }
            dst[x0..x0 + n].copy_from_slice(&acc[..n]);
            x0 += n;
        }
    }
    out
}

/// Output pixels per register block of the motion blur.
const LANES: usize = 16;

/// Random phases are drawn from 2^12 steps of a turn: indistinguishable from continuous
/// phases for noise, and a table lookup instead of a `sin_cos` per frequency bin.
const PHASE_BITS: u32 = 12;

thread_local! {
    static PHASES: Vec<(f32, f32)> = (0..1u32 << PHASE_BITS)
        .map(|i| (i as f32 / (1u32 << PHASE_BITS) as f32 * std::f32::consts::TAU).sin_cos())
        .collect();
}

/// Power-law noise in 0-1 (imgaug's `FrequencyNoise`): random complex amplitudes shaped by
/// `distance^exponent` in the frequency plane, inverse-FFT'd at a resolution of at most
/// `size_px_max` on the long side (at least 4), min-max normalised and resized bicubically.
pub fn frequency_noise(width: usize, height: usize, exponent: f32, size_px_max: usize, rng: &mut impl Rng) -> Plane {
    let long = width.max(height);
    let (mut ws, mut hs) = (width, height);
    if long > size_px_max {
        let factor = size_px_max as f64 / long as f64;
        ws = (width as f64 * factor) as usize;
        hs = (height as f64 * factor) as usize;
    }
    let (ws, hs) = (ws.max(4), hs.max(4));
    let magnitude = (ws.max(hs) * ws.max(hs)) as f32;
    // distance^exponent depends only on the folded frequencies (fy, fx): a quarter table.
    let (qh, qw) = (hs / 2 + 1, ws / 2 + 1);
    let mut scale_table = vec![0.0f32; qh * qw];
    for fy in 0..qh {
        for fx in 0..qw {
            let distance = ((fy * fy + fx * fx) as f32).sqrt();
            scale_table[fy * qw + fx] = if fy + fx == 0 { 0.0 } else { distance.powf(exponent) };
        }
    }
    let mut spectrum: Vec<Complex<f32>> = (0..ws * hs)
        .map(|i| {
            let (y, x) = (i / ws, i % ws);
            let scale = scale_table[y.min(hs - y) * qw + x.min(ws - x)];
            let r: f32 = rng.random::<f32>() * magnitude;
            let (sin, cos) = PHASES.with(|t| t[(rng.random::<u32>() >> (32 - PHASE_BITS)) as usize]);
            // imgaug overwrites the radius before taking the imaginary part; so do we.
            let re = r * cos;
            let im = re * sin;
            Complex::new(re * scale, im * scale)
        })
        .collect();
    let mut planner = FftPlanner::<f32>::new();
    let row_fft = planner.plan_fft_inverse(ws);
    for row in spectrum.chunks_exact_mut(ws) {
        row_fft.process(row);
    }
    let column_fft = planner.plan_fft_inverse(hs);
    let mut column = vec![Complex::new(0.0, 0.0); hs];
    for x in 0..ws {
        for y in 0..hs {
            column[y] = spectrum[y * ws + x];
        }
        column_fft.process(&mut column);
        for y in 0..hs {
            spectrum[y * ws + x] = column[y];
        }
    }
    let (lo, hi) = spectrum.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), c| (lo.min(c.re), hi.max(c.re)));
    let span = if hi > lo { hi - lo } else { 1.0 };
    let small = Plane { width: ws, height: hs, data: spectrum.iter().map(|c| (c.re - lo) / span).collect() };
    if ws == width && hs == height {
        small
    } else {
        resize_cubic(&small, width, height)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::seeding::{stream, Purpose};

    #[test]
    fn cubic_resize_keeps_constants_and_interpolates_ramps() {
        let flat = Plane { width: 8, height: 8, data: vec![5.0; 64] };
        let big = resize_cubic(&flat, 40, 24);
        assert!(big.data.iter().all(|v| (v - 5.0).abs() < 1e-4));
        let ramp = Plane { width: 4, height: 1, data: vec![0.0, 1.0, 2.0, 3.0] };
        let same = resize_cubic(&ramp, 4, 1);
        assert_eq!(same.data, ramp.data);
    }

    #[test]
    fn motion_blur_preserves_mass_and_draws_a_vertical_streak() {
        let mut dot = Plane::new(41, 41);
        dot.data[20 * 41 + 20] = 100.0;
        let streak = motion_blur(&dot, 11, 0.0);
        let total: f32 = streak.data.iter().sum();
        assert!((total - 100.0).abs() < 1e-3, "{total}");
        for y in 0..41 {
            for x in 0..41 {
                if x != 20 {
                    assert!(streak.at(x, y).abs() < 1e-6, "vertical line only, got ({x},{y})");
                }
            }
        }
        // Taps 0..9 of 11 (the last has weight 0) read rows 5 above to 4 below: a dot at row 20
        // lands on rows 16-25, strongest where the weight-1 tap reads it (row 25).
        assert!(streak.at(20, 15) == 0.0 && streak.at(20, 26) == 0.0);
        assert!(
            streak.at(20, 25) > streak.at(20, 20) && streak.at(20, 20) > streak.at(20, 16) && streak.at(20, 16) > 0.0
        );
    }

    #[test]
    fn frequency_noise_spans_zero_to_one() {
        let mut rng = stream(1, Purpose::Augment, 0);
        let n = frequency_noise(64, 36, -2.0, 64, &mut rng);
        let (lo, hi) = n.data.iter().fold((f32::MAX, f32::MIN), |(a, b), v| (a.min(*v), b.max(*v)));
        assert!(lo.abs() < 1e-6 && (hi - 1.0).abs() < 1e-6);
        let small = frequency_noise(320, 180, -3.0, 8, &mut rng);
        assert_eq!((small.width, small.height), (320, 180));
    }

    #[test]
    fn gaussian_blur_keeps_constants() {
        let flat = Plane { width: 9, height: 7, data: vec![3.0; 63] };
        assert!(gaussian_blur(&flat, 0.5).data.iter().all(|v| (v - 3.0).abs() < 1e-5));
    }
}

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
        #[cfg(target_arch = "x86_64")]
        if is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU was checked for AVX2 just above.
            unsafe { quantize_avx2(&mut self.data) };
            return;
        }
        quantize(&mut self.data);
    }
}

#[inline(always)]
fn quantize(data: &mut [f32]) {
    for v in data {
        // Round half up by truncation: no libm call, and one vector instruction.
        *v = truncate_u8(*v + 0.5) as f32;
    }
}

/// `v` saturated to 0-255 and truncated towards zero, as a float-to-uint8 cast in NumPy or
/// OpenCV does. NaN gives 0.
#[inline(always)]
#[allow(clippy::manual_clamp, reason = "max/min pass NaN through as a bound; clamp would keep it")]
pub fn truncate_u8(v: f32) -> i32 {
    // `max` and `min` return their non-NaN operand, so the value is a number in 0-255.
    let v = v.max(0.0).min(255.0);
    // SAFETY: a finite value in 0-255 truncates exactly to an i32.
    unsafe { v.to_int_unchecked::<i32>() }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn quantize_avx2(data: &mut [f32]) {
    quantize(data);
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
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU was checked for AVX2 just above.
        return unsafe { resize_cubic_avx2(plane, width, height) };
    }
    resize_cubic_portable(plane, width, height)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn resize_cubic_avx2(plane: &Plane, width: usize, height: usize) -> Plane {
    resize_cubic_portable(plane, width, height)
}

#[inline(always)]
fn resize_cubic_portable(plane: &Plane, width: usize, height: usize) -> Plane {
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
        for ((((v, a), b), c), d) in dst.iter_mut().zip(r[0]).zip(r[1]).zip(r[2]).zip(r[3]) {
            *v = a * w[0] + b * w[1] + c * w[2] + d * w[3];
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
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU was checked for AVX2 just above.
        return unsafe { gaussian_blur_avx2(plane, sigma) };
    }
    gaussian_blur_portable(plane, sigma)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn gaussian_blur_avx2(plane: &Plane, sigma: f32) -> Plane {
    gaussian_blur_portable(plane, sigma)
}

#[inline(always)]
fn gaussian_blur_portable(plane: &Plane, sigma: f32) -> Plane {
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
/// linearly from 1 at the leading end to 0 at the trailing end, with imgaug's `MotionBlur`
/// kernel (direction 1.0): a k x k matrix whose centre column holds the weights as uint8,
/// rotated bilinearly about its centre pixel (positive angles turn the top to the right),
/// re-quantised to uint8 and normalised to sum 1.
///
/// The kernel's non-zero entries become (row offset, column offset, weight) taps; every
/// output row then accumulates its taps from a padded copy of the plane, all within cache,
/// so only the taps of the line are visited, not the whole k x k kernel.
pub fn motion_blur(plane: &Plane, length: usize, angle_deg: f32) -> Plane {
    let (w, h) = (plane.width, plane.height);
    if length <= 1 {
        return plane.clone();
    }
    let k = length | 1; // OpenCV kernels are odd
    let column: Vec<f32> = (0..k).map(|i| ((1.0 - i as f64 / (k - 1) as f64) as f32 * 255.0) as u8 as f32).collect();
    let source_at = |x: isize, y: isize| -> f32 {
        if x == (k / 2) as isize && (0..k as isize).contains(&y) {
            column[y as usize]
        } else {
            0.0
        }
    };
    let (sin, cos) = (angle_deg as f64).to_radians().sin_cos();
    let centre = (k / 2) as f64;
    let mut taps: Vec<(isize, isize, f32)> = Vec::new();
    let mut total = 0.0f32;
    for y in 0..k {
        for x in 0..k {
            // Inverse rotation: where in the upright kernel this entry comes from.
            let (ox, oy) = (x as f64 - centre, y as f64 - centre);
            let sx = cos * ox + sin * oy + centre;
            let sy = -sin * ox + cos * oy + centre;
            let (x0, y0) = (sx.floor(), sy.floor());
            let (fx, fy) = ((sx - x0) as f32, (sy - y0) as f32);
            let (x0, y0) = (x0 as isize, y0 as isize);
            let v = source_at(x0, y0) * (1.0 - fx) * (1.0 - fy)
                + source_at(x0 + 1, y0) * fx * (1.0 - fy)
                + source_at(x0, y0 + 1) * (1.0 - fx) * fy
                + source_at(x0 + 1, y0 + 1) * fx * fy;
            let v = (v + 0.5).floor().min(255.0);
            if v > 0.0 {
                taps.push((y as isize - centre as isize, x as isize - centre as isize, v));
                total += v;
            }
        }
    }
    if total <= 0.0 {
        return plane.clone();
    }
    let margin = taps.iter().map(|(r, c, _)| r.unsigned_abs().max(c.unsigned_abs())).max().unwrap_or(0);
    let source = padded(plane, margin);
    let pw = source.width;
    let taps: Vec<(isize, isize, f32)> = taps.into_iter().map(|(r, c, v)| (r, c, v / total)).collect();
    let weights: Vec<f32> = taps.iter().map(|t| t.2).collect();
    let mut out = Plane::new(w, h);
    let mut starts = vec![0usize; taps.len()];
    #[cfg(target_arch = "x86_64")]
    let fast = is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma");
    for y in 0..h {
        for (start, &(dr, dc, _)) in starts.iter_mut().zip(&taps) {
            let row = (y as isize + dr + margin as isize) as usize;
            *start = row * pw + (dc + margin as isize) as usize;
        }
        let dst = &mut out.data[y * w..(y + 1) * w];
        #[cfg(target_arch = "x86_64")]
        if fast {
            // SAFETY: the CPU was checked for AVX2 and FMA just above.
            unsafe { taps_row_avx2(&source.data, &starts, &weights, dst) };
            continue;
        }
        taps_row(&source.data, &starts, &weights, dst);
    }
    out
}

/// One output row of a sparse filter: `dst[x] = sum_t weights[t] * source[starts[t] + x]`,
/// accumulated tap by tap with fused multiply-adds (the same rounding on every CPU: the
/// portable build calls `mul_add` too).
#[inline(always)]
fn taps_row(source: &[f32], starts: &[usize], weights: &[f32], dst: &mut [f32]) {
    let w = dst.len();
    let mut x0 = 0;
    while x0 < w {
        let n = LANES.min(w - x0);
        let mut acc = [0.0f32; LANES];
        if n == LANES {
            // Blocks of LANES output pixels accumulate every tap in registers, stored once.
            for (&start, &weight) in starts.iter().zip(weights) {
                let src = &source[start + x0..start + x0 + LANES];
                for (a, s) in acc.iter_mut().zip(src) {
                    *a = weight.mul_add(*s, *a);
                }
            }
        } else {
            for (&start, &weight) in starts.iter().zip(weights) {
                let src = &source[start + x0..start + x0 + n];
                for (a, s) in acc.iter_mut().zip(src) {
                    *a = weight.mul_add(*s, *a);
                }
            }
        }
        dst[x0..x0 + n].copy_from_slice(&acc[..n]);
        x0 += n;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn taps_row_avx2(source: &[f32], starts: &[usize], weights: &[f32], dst: &mut [f32]) {
    taps_row(source, starts, weights, dst);
}

/// Output pixels per register block of the motion blur.
const LANES: usize = 32;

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
///
/// imgaug keeps the real part of a complex inverse FFT. That real part is the inverse FFT of
/// the spectrum's Hermitian part, `H(k) = (Z(k) + conj Z(-k)) / 2`, so this builds `H` on the
/// half plane the real transform needs and runs complex column FFTs on it, then real row FFTs:
/// half the work, the same values up to float rounding.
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
    // distance^exponent depends only on the folded frequencies (fy, fx): a quarter table,
    // 2^(exponent log2 distance) with log2 distance tabulated per grid size.
    let (qh, qw) = (hs / 2 + 1, ws / 2 + 1);
    let scale_table: Vec<f32> = LOG2_DISTANCE.with(|cache| {
        let mut cache = cache.borrow_mut();
        if cache.len() > 16 {
            cache.clear(); // parameter sweeps: keep the cache small
        }
        let logs = cache.entry((qh, qw)).or_insert_with(|| {
            (0..qh * qw)
                .map(|i| {
                    let (fy, fx) = (i / qw, i % qw);
                    0.5 * ((fy * fy + fx * fx) as f32).log2()
                })
                .collect()
        });
        logs.iter().enumerate().map(|(i, l)| if i == 0 { 0.0 } else { exp2(exponent * l) }).collect()
    });
    let scale = |y: usize, x: usize| scale_table[y.min(hs - y) * qw + x.min(ws - x)];
    // The bins' amplitudes are i.i.d.: a fast generator seeded from the caller's stream draws
    // them, one 64-bit value per bin (24 bits of radius, 12 of phase).
    let mut bins = SplitMix64(rng.next_u64());
    let mut draw = || amplitude(bins.next(), magnitude);
    // The Hermitian part H(k) = (Z(k) + conj Z(-k)) / 2 on columns 0..=ws/2, column-major for
    // the column FFTs. A bin whose mirror also lies in the half plane (columns 0 and ws/2)
    // is drawn with it, once per pair.
    let half = ws / 2 + 1;
    let mut columns = vec![Complex::new(0.0f32, 0.0); half * hs];
    for x in 0..half {
        let mx = (ws - x) % ws;
        let mirrored_column = mx < half;
        for y in 0..hs {
            let my = (hs - y) % hs;
            if mirrored_column && (mx, my) < (x, y) {
                continue; // filled with its mirror
            }
            let (z, m) = (draw(), draw());
            let mut h = Complex::new(0.5 * (z.re + m.re), 0.5 * (z.im - m.im)) * scale(y, x);
            if mirrored_column {
                if (mx, my) == (x, y) {
                    h.im = 0.0; // a self-conjugate bin is real
                }
                columns[mx * hs + my] = h.conj();
            }
            columns[x * hs + y] = h;
        }
    }
    let mut planner = FftPlanner::<f32>::new();
    let column_fft = planner.plan_fft_inverse(hs);
    let mut scratch = vec![Complex::new(0.0, 0.0); column_fft.get_inplace_scratch_len()];
    column_fft.process_with_scratch(&mut columns, &mut scratch);
    let row_fft = realfft::RealFftPlanner::<f32>::new().plan_fft_inverse(ws);
    let mut row_in = row_fft.make_input_vec();
    let mut row_scratch = row_fft.make_scratch_vec();
    let mut out = Plane::new(ws, hs);
    for (y, row_out) in out.data.chunks_exact_mut(ws).enumerate() {
        for (x, v) in row_in.iter_mut().enumerate() {
            *v = columns[x * hs + y];
        }
        // The DC and Nyquist bins of a Hermitian row are real; rounding may leave a trace.
        row_in[0].im = 0.0;
        if ws % 2 == 0 {
            row_in[half - 1].im = 0.0;
        }
        if row_fft.process_with_scratch(&mut row_in, row_out, &mut row_scratch).is_err() {
            // Lengths come from the plan itself; this cannot fail.
            row_out.fill(0.0);
        }
    }
    let (lo, hi) = min_max(&out.data);
    let span = if hi > lo { hi - lo } else { 1.0 };
    let inv = 1.0 / span;
    for v in &mut out.data {
        *v = (*v - lo) * inv;
    }
    if ws == width && hs == height {
        out
    } else {
        resize_cubic(&out, width, height)
    }
}

/// One bin's unscaled amplitude from a 64-bit draw: a radius uniform in [0, magnitude) from
/// the top 24 bits, a phase from the low 12.
#[inline(always)]
fn amplitude(u: u64, magnitude: f32) -> Complex<f32> {
    let r = (u >> 40) as f32 * (1.0 / (1u32 << 24) as f32) * magnitude;
    let (sin, cos) = PHASES.with(|phases| phases[(u & ((1 << PHASE_BITS) - 1)) as usize]);
    // imgaug overwrites the radius before taking the imaginary part; so do we.
    let re = r * cos;
    Complex::new(re, re * sin)
}

thread_local! {
    /// log2 of the frequency distance over the quarter plane, per grid size.
    static LOG2_DISTANCE: std::cell::RefCell<std::collections::HashMap<(usize, usize), Vec<f32>>> =
        std::cell::RefCell::new(std::collections::HashMap::new());
}

/// SplitMix64 (Steele, Lea and Flood 2014): a tiny, fast, statistically sound generator for
/// bulk noise, seeded from the caller's stream so every draw still follows from the seed.
struct SplitMix64(u64);

impl SplitMix64 {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

/// 2^x for the spectral scales: exponent bits times a degree-6 Taylor polynomial of the
/// fraction in [-0.5, 0.5], relative error below 3e-7 (tested), with no libm call.
#[inline(always)]
#[allow(clippy::manual_clamp, reason = "max/min pass NaN through as a bound; clamp would keep it")]
pub fn exp2(x: f32) -> f32 {
    // `max`/`min` return their non-NaN operand: x is a number in [-126, 126].
    let x = x.max(-126.0).min(126.0);
    // Round to nearest by truncating a positive shift.
    // SAFETY: x + 256.5 lies in [130.5, 382.5], well inside i32, so truncation is exact.
    let k = unsafe { (x + 256.5).to_int_unchecked::<i32>() } - 256;
    let f = x - k as f32;
    // Taylor coefficients of 2^f = e^(f ln 2), Horner form.
    const L: f32 = std::f32::consts::LN_2;
    let p = 1.0
        + f * (L + f
            * (L * L / 2.0
                + f * (L * L * L / 6.0
                    + f * (L * L * L * L / 24.0
                        + f * (L * L * L * L * L / 120.0 + f * (L * L * L * L * L * L / 720.0))))));
    p * f32::from_bits(((k + 127) as u32) << 23)
}

/// log2 of a positive normal float: exponent bits plus the series of ln m = 2 atanh t,
/// t = (m - 1) / (m + 1), with the mantissa m folded into [0.707, 1.414) (|t| < 0.172);
/// absolute error below 1e-6 (tested). Branch-free, so loops over it vectorise.
#[inline(always)]
pub fn log2(x: f32) -> f32 {
    let bits = x.to_bits();
    let mut e = ((bits >> 23) & 0xFF) as i32 - 127;
    let mut m = f32::from_bits((bits & 0x007F_FFFF) | 0x3F80_0000);
    let big = m > std::f32::consts::SQRT_2;
    m = if big { 0.5 * m } else { m };
    e += big as i32;
    let t = (m - 1.0) / (m + 1.0);
    let t2 = t * t;
    let ln = t * (2.0 + t2 * (2.0 / 3.0 + t2 * (2.0 / 5.0 + t2 * (2.0 / 7.0 + t2 * (2.0 / 9.0)))));
    e as f32 + ln * std::f32::consts::LOG2_E
}

/// Smallest and largest value, in lanes the compiler can vectorise.
fn min_max(values: &[f32]) -> (f32, f32) {
    let mut lo = [f32::INFINITY; 8];
    let mut hi = [f32::NEG_INFINITY; 8];
    let mut chunks = values.chunks_exact(8);
    for chunk in &mut chunks {
        for k in 0..8 {
            lo[k] = if chunk[k] < lo[k] { chunk[k] } else { lo[k] };
            hi[k] = if chunk[k] > hi[k] { chunk[k] } else { hi[k] };
        }
    }
    let (mut l, mut h) = (f32::INFINITY, f32::NEG_INFINITY);
    for &v in lo.iter().chain(chunks.remainder()) {
        l = l.min(v);
    }
    for &v in hi.iter().chain(chunks.remainder()) {
        h = h.max(v);
    }
    (l, h)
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

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn vector_builds_match_the_portable_ones_bit_for_bit() {
        if !(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")) {
            return; // nothing to compare on this CPU
        }
        let mut rng = stream(5, Purpose::Augment, 0);
        let plane =
            Plane { width: 53, height: 31, data: (0..53 * 31).map(|_| rng.random::<f32>() * 300.0 - 20.0).collect() };
        // SAFETY (all three): the CPU was checked for AVX2 and FMA above.
        let fast = unsafe { resize_cubic_avx2(&plane, 97, 45) };
        assert_eq!(fast.data, resize_cubic_portable(&plane, 97, 45).data);
        let fast = unsafe { gaussian_blur_avx2(&plane, 1.3) };
        assert_eq!(fast.data, gaussian_blur_portable(&plane, 1.3).data);
        let starts: Vec<usize> = vec![0, 3, 60, 61, 200];
        let weights = [0.3f32, 0.1, 0.25, 0.2, 0.15];
        let (mut a, mut b) = (vec![0.0f32; 70], vec![0.0f32; 70]);
        unsafe { taps_row_avx2(&plane.data, &starts, &weights, &mut a) };
        taps_row(&plane.data, &starts, &weights, &mut b);
        assert_eq!(a, b);
        let (mut a, mut b) = (plane.data.clone(), plane.data.clone());
        unsafe { quantize_avx2(&mut a) };
        quantize(&mut b);
        assert_eq!(a, b);
    }

    #[test]
    fn log2_is_close_to_libm() {
        let mut worst = 0.0f64;
        for k in 1..=40_000 {
            let x = k as f32 * 1e-4;
            worst = worst.max((log2(x) as f64 - (x as f64).log2()).abs());
        }
        assert!(worst < 1e-6, "absolute error {worst}");
    }

    #[test]
    fn exp2_is_close_to_libm() {
        let mut worst = 0.0f64;
        for k in -20_000..=2_000 {
            let x = k as f32 * 1e-3;
            let exact = 2f64.powf(x as f64);
            worst = worst.max(((exp2(x) as f64 - exact) / exact).abs());
        }
        assert!(worst < 3e-7, "relative error {worst}");
    }

    #[test]
    fn frequency_noise_is_the_real_part_of_a_full_complex_inverse_fft() {
        // The same bins through the half-plane real transform and through a full complex
        // inverse FFT (imgaug's way, real part kept) give the same field.
        for (w, h) in [(12usize, 8usize), (9, 7), (16, 5)] {
            let mut rng = stream(3, Purpose::Augment, 0);
            let fast = frequency_noise(w, h, -2.0, w.max(h), &mut rng);
            let mut rng = stream(3, Purpose::Augment, 0);
            let slow = frequency_noise_reference(w, h, -2.0, &mut rng);
            let worst = fast.data.iter().zip(&slow.data).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            assert!(worst < 1e-4, "{w}x{h}: {worst}");
        }
    }

    /// Full-spectrum reference: Z(k) drawn for every bin in the order the fast path draws the
    /// pairs, then a complex 2-D inverse FFT whose real part is normalised.
    fn frequency_noise_reference(ws: usize, hs: usize, exponent: f32, rng: &mut impl Rng) -> Plane {
        let magnitude = (ws.max(hs) * ws.max(hs)) as f32;
        let mut bins = SplitMix64(rng.next_u64());
        let mut z = vec![Complex::new(0.0f32, 0.0); ws * hs];
        let half = ws / 2 + 1;
        let mut draw = || amplitude(bins.next(), magnitude);
        // Z(k) and Z(-k) for each pair, as the fast path consumes them.
        for x in 0..half {
            let mx = (ws - x) % ws;
            for y in 0..hs {
                let my = (hs - y) % hs;
                if mx < half && (mx, my) < (x, y) {
                    continue;
                }
                let (a, b) = (draw(), draw());
                z[y * ws + x] = a;
                if (mx, my) != (x, y) {
                    z[my * ws + mx] = b;
                } else {
                    // A self-conjugate bin: H = (a + conj b) / 2 with a, b both drawn; keep the
                    // fast path's real part by storing the mean of the two real parts.
                    z[y * ws + x] = Complex::new(0.5 * (a.re + b.re), 0.0);
                }
            }
        }
        for y in 0..hs {
            for x in 0..ws {
                let (fy, fx) = (y.min(hs - y), x.min(ws - x));
                let d = ((fy * fy + fx * fx) as f32).sqrt();
                z[y * ws + x] *= if fy + fx == 0 { 0.0 } else { d.powf(exponent) };
            }
        }
        let mut planner = FftPlanner::<f32>::new();
        let rows = planner.plan_fft_inverse(ws);
        for row in z.chunks_exact_mut(ws) {
            rows.process(row);
        }
        let cols = planner.plan_fft_inverse(hs);
        for x in 0..ws {
            let mut c: Vec<Complex<f32>> = (0..hs).map(|y| z[y * ws + x]).collect();
            cols.process(&mut c);
            for y in 0..hs {
                z[y * ws + x] = c[y];
            }
        }
        let re: Vec<f32> = z.iter().map(|c| c.re).collect();
        let (lo, hi) = re.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), v| (l.min(*v), h.max(*v)));
        Plane { width: ws, height: hs, data: re.iter().map(|v| (v - lo) / (hi - lo)).collect() }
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

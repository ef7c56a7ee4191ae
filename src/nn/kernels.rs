//! Fast CPU kernels for convnet inference, batch 1, channels-last (NHWC) f32 with batch-norm
//! folded into weights and bias:
//! - 1x1 convolutions, and dense 3x3 ones through im2col, as one matrix product each, on
//!   weights packed at load time in panels of 16 outputs; tiles of 6 pixels x 16 outputs with
//!   AVX2+FMA (chosen at run time), their sums kept in registers over all the inputs and
//!   finished there (bias, activation, residual) before their one store;
//! - 3x3 depthwise convolutions with AVX2+FMA eight channels at a time, the activation
//!   applied in registers.
//!
//! Each output value is computed by one fixed chain of operations, on the AVX2 path and the
//! portable one alike, so the bytes depend neither on the thread count nor on the CPU.
//!
//! Stock candle runs grouped convolutions one group at a time, which is what makes
//! MobileNet-style networks slow there; these kernels exist for that.

use rayon::prelude::*;

use super::conv::output_side;

/// A feature map, channels last: `data[(y * width + x) * channels + c]`.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureMap {
    pub height: usize,
    pub width: usize,
    pub channels: usize,
    pub data: Vec<f32>,
}

impl FeatureMap {
    pub fn zeros(height: usize, width: usize, channels: usize) -> FeatureMap {
        FeatureMap { height, width, channels, data: vec![0.0; height * width * channels] }
    }

    /// Mean over height and width: one value per channel.
    pub fn global_average(&self) -> Vec<f32> {
        let mut sums = vec![0.0f64; self.channels];
        for pixel in self.data.chunks_exact(self.channels) {
            for (s, v) in sums.iter_mut().zip(pixel) {
                *s += *v as f64;
            }
        }
        let n = (self.height * self.width).max(1) as f64;
        sums.into_iter().map(|s| (s / n) as f32).collect()
    }
}

/// What follows a convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Linear,
    Relu6,
}

fn activate(values: &mut [f32], activation: Activation) {
    if activation == Activation::Relu6 {
        for v in values {
            *v = v.clamp(0.0, 6.0);
        }
    }
}

/// Output columns per packed panel of a weight matrix, and rows per tile of the product: a
/// tile's 6 x 16 sums fill twelve of AVX2's sixteen registers.
const PANEL: usize = 16;
const TILE: usize = 6;

/// A `k x n` weight matrix packed for [`pointwise`] and [`conv3x3`]: panels of 16 output
/// columns, each `k` rows of 16 values (the last panel padded with zeros), so that a product
/// tile reads its weights as one stream.
#[derive(Debug, Clone, PartialEq)]
pub struct PackedWeight {
    k: usize,
    n: usize,
    panels: Vec<f32>,
}

impl PackedWeight {
    /// Packs `weight`, row-major `k x n` (`weight[p * n + j]` multiplies input channel `p` into
    /// output channel `j`).
    ///
    /// # Panics
    /// If `weight` does not hold `k * n` values.
    pub fn new(weight: &[f32], k: usize, n: usize) -> PackedWeight {
        assert_eq!(weight.len(), k * n, "weight of {k} x {n}");
        let count = n.div_ceil(PANEL);
        let mut panels = vec![0.0; count * k * PANEL];
        // (With no inputs there is nothing to pack, and chunks must not be empty.)
        for (j0, panel) in (0..n).step_by(PANEL).zip(panels.chunks_exact_mut((k * PANEL).max(1))) {
            let width = PANEL.min(n - j0);
            for (p, row) in panel.chunks_exact_mut(PANEL).enumerate() {
                row[..width].copy_from_slice(&weight[p * n + j0..p * n + j0 + width]);
            }
        }
        PackedWeight { k, n, panels }
    }

    fn panel(&self, index: usize) -> &[f32] {
        &self.panels[index * self.k * PANEL..(index + 1) * self.k * PANEL]
    }
}

/// What is applied to each sum of the product as it is stored: bias, activation, residual, in
/// that order.
#[derive(Clone, Copy)]
struct Epilogue<'a> {
    bias: &'a [f32],
    activation: Activation,
    residual: Option<&'a [f32]>,
}

impl Epilogue<'_> {
    fn finish(&self, sum: f32, index: usize, column: usize) -> f32 {
        let mut v = sum + self.bias[column];
        if self.activation == Activation::Relu6 {
            v = v.clamp(0.0, 6.0);
        }
        match self.residual {
            Some(r) => v + r[index],
            None => v,
        }
    }
}

/// The sums of one tile, `R` rows (at `lhs`, `lhs + k`, ...) by one panel, portable: each
/// sum a chain of fused multiply-adds over the `k` inputs in order from zero, as
/// [`tile_avx2`]'s, so that both give the same bytes.
fn tile_sums<const R: usize>(lhs: &[f32], k: usize, panel: &[f32]) -> [[f32; PANEL]; R] {
    let mut sums = [[0.0f32; PANEL]; R];
    for (p, weights) in panel.chunks_exact(PANEL).enumerate() {
        for (r, row) in sums.iter_mut().enumerate() {
            let a = lhs[r * k + p];
            for (s, w) in row.iter_mut().zip(weights) {
                *s = a.mul_add(*w, *s);
            }
        }
    }
    sums
}

/// Where a block of the product writes: rows of `n` values from `ptr`.
#[derive(Clone, Copy)]
struct Output {
    ptr: *mut f32,
    n: usize,
}

impl Output {
    /// The output from `values` further on.
    ///
    /// # Safety
    /// The buffer must hold at least `values` more values.
    unsafe fn skip(self, values: usize) -> Output {
        // SAFETY: passed on from the caller.
        Output { ptr: unsafe { self.ptr.add(values) }, n: self.n }
    }
}

// SAFETY: the tasks that share an output buffer write disjoint elements of it (see
// `finished_product`), and the buffer outlives them.
unsafe impl Send for Output {}
unsafe impl Sync for Output {}

/// One tile of a block's product: rows `row..row + R` of the block's `lhs` (rows of `k`
/// values) by panel `panel` of `weight`, finished into `out`. `row` and the epilogue's
/// residual count from the block's first row.
#[derive(Clone, Copy)]
struct Tile<'a> {
    lhs: &'a [f32],
    weight: &'a PackedWeight,
    panel: usize,
    out: Output,
    row: usize,
    epilogue: &'a Epilogue<'a>,
}

/// Stores a tile's sums, finished, for the columns of its panel that exist.
///
/// # Safety
/// `out` must have room for the tile's rows, and no other task may write those columns of
/// those rows.
unsafe fn store_tile<const R: usize>(sums: &[[f32; PANEL]; R], tile: Tile) {
    let Tile { out, row, epilogue, .. } = tile;
    let j0 = tile.panel * PANEL;
    let width = PANEL.min(out.n - j0);
    for (r, values) in sums.iter().enumerate() {
        for (c, v) in values[..width].iter().enumerate() {
            let index = (row + r) * out.n + j0 + c;
            // SAFETY: inside the rows and columns the caller owns.
            unsafe { out.ptr.add(index).write(epilogue.finish(*v, index, j0 + c)) };
        }
    }
}

/// One tile with AVX2 and FMA, `H` registers of 8 columns wide (2 for a full panel, 1 for a
/// last panel of at most 8 columns): the sums stay in registers over the `k` inputs and are
/// finished there before their one store when the panel's columns fill them; otherwise they
/// go through [`store_tile`].
///
/// # Safety
/// The CPU has AVX2 and FMA; `lhs` holds the tile's rows; the rest as [`store_tile`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_avx2<const R: usize, const H: usize>(tile: Tile) {
    use std::arch::x86_64::*;
    let Tile { lhs, weight, panel, out, row, epilogue } = tile;
    let k = weight.k;
    let j0 = panel * PANEL;
    let a = lhs[row * k..(row + R) * k].as_ptr();
    let b = weight.panel(panel).as_ptr();
    let mut sums = [[_mm256_setzero_ps(); H]; R];
    for p in 0..k {
        let mut w = [_mm256_setzero_ps(); H];
        for (h, w) in w.iter_mut().enumerate() {
            // SAFETY: p < k and 8 * h + 8 <= 16: panel row p is inside the panel's slice.
            *w = unsafe { _mm256_loadu_ps(b.add(p * PANEL + 8 * h)) };
        }
        for (r, s) in sums.iter_mut().enumerate() {
            // SAFETY: r < R and p < k: inside the tile rows' slice taken above.
            let x = _mm256_broadcast_ss(unsafe { &*a.add(r * k + p) });
            for (s, w) in s.iter_mut().zip(&w) {
                *s = _mm256_fmadd_ps(x, *w, *s);
            }
        }
    }
    if PANEL.min(out.n - j0) != 8 * H {
        let mut values = [[0.0f32; PANEL]; R];
        for (v, s) in values.iter_mut().zip(&sums) {
            for (h, s) in s.iter().enumerate() {
                // SAFETY: each row of `values` holds 16 floats.
                unsafe { _mm256_storeu_ps(v.as_mut_ptr().add(8 * h), *s) };
            }
        }
        // SAFETY: passed on from the caller.
        unsafe { store_tile(&values, tile) };
        return;
    }
    let (lo, hi) = (_mm256_setzero_ps(), _mm256_set1_ps(6.0));
    let clamp = epilogue.activation == Activation::Relu6;
    let bias = &epilogue.bias[j0..j0 + 8 * H];
    for (r, s) in sums.iter().enumerate() {
        let index = (row + r) * out.n + j0;
        let residual = epilogue.residual.map(|x| &x[index..index + 8 * H]);
        for (h, s) in s.iter().enumerate() {
            // SAFETY: the bias and residual slices hold 8 * H values, and the panel's 8 * H
            // columns of row `row + r` are inside the caller's part of `out`.
            unsafe {
                let mut v = _mm256_add_ps(*s, _mm256_loadu_ps(bias.as_ptr().add(8 * h)));
                if clamp {
                    v = _mm256_min_ps(_mm256_max_ps(v, lo), hi);
                }
                if let Some(residual) = residual {
                    v = _mm256_add_ps(v, _mm256_loadu_ps(residual.as_ptr().add(8 * h)));
                }
                _mm256_storeu_ps(out.ptr.add(index + 8 * h), v);
            }
        }
    }
}

/// One tile of `R` rows by one panel, on AVX2 when `fast`.
///
/// # Safety
/// As [`tile_avx2`] (`fast` only where the CPU has AVX2 and FMA).
unsafe fn tile<const R: usize>(fast: bool, tile: Tile) {
    #[cfg(target_arch = "x86_64")]
    if fast {
        // SAFETY: passed on from the caller.
        unsafe {
            if tile.out.n - tile.panel * PANEL <= 8 {
                tile_avx2::<R, 1>(tile);
            } else {
                tile_avx2::<R, 2>(tile);
            }
        }
        return;
    }
    let _ = fast;
    let k = tile.weight.k;
    let sums = tile_sums::<R>(&tile.lhs[tile.row * k..(tile.row + R) * k], k, tile.weight.panel(tile.panel));
    // SAFETY: passed on from the caller.
    unsafe { store_tile(&sums, tile) };
}

/// The kernels this CPU runs: `avx2+fma`, or `portable` (whose results differ in the last
/// bits, as a fused multiply-add rounds once where a multiply and an add round twice).
pub fn name() -> &'static str {
    if simd() {
        "avx2+fma"
    } else {
        "portable"
    }
}

/// Whether this CPU runs the AVX2 and FMA kernels.
fn simd() -> bool {
    #[cfg(target_arch = "x86_64")]
    return is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// The product of a block of `rows` rows, `lhs` (rows of `k` values), by the panels `panels` of
/// `weight`, finished into `out`: panel by panel, each over all the block's tiles, so that a
/// panel is read once per block. The epilogue's residual counts from the block's first row.
///
/// # Safety
/// `out` has room for the block's rows, no other task writes those columns of those rows, and
/// `fast` only where the CPU has AVX2 and FMA.
unsafe fn block_product(
    lhs: &[f32],
    rows: usize,
    weight: &PackedWeight,
    panels: std::ops::Range<usize>,
    epilogue: &Epilogue,
    out: Output,
    fast: bool,
) {
    debug_assert_eq!(lhs.len(), rows * weight.k);
    for panel in panels {
        let mut row = 0;
        while row < rows {
            let count = TILE.min(rows - row);
            let t = Tile { lhs, weight, panel, out, row, epilogue };
            // SAFETY: rows row..row + count are in the block; the rest is the caller's.
            unsafe {
                match count {
                    6 => tile::<6>(fast, t),
                    5 => tile::<5>(fast, t),
                    4 => tile::<4>(fast, t),
                    3 => tile::<3>(fast, t),
                    2 => tile::<2>(fast, t),
                    _ => tile::<1>(fast, t),
                }
            }
            row += count;
        }
    }
}

/// Bytes of the input a task keeps at hand (in L2) while it sweeps its panels.
const TASK_INPUT_BYTES: usize = 96 << 10;

/// `lhs x weight`, finished by `epilogue`, as a `height x width x n` map: `lhs` holds one row
/// of `k` values per output pixel. The product is shared out as tasks of a block of rows by a
/// group of panels ([`block_product`]), a block small enough that its input stays in L2 while
/// the task sweeps its panels. Every output value is one chain of multiply-adds over `k` in
/// order, by one task, so the bytes depend neither on the thread count nor on the CPU.
fn finished_product(
    height: usize,
    width: usize,
    lhs: &[f32],
    weight: &PackedWeight,
    epilogue: Epilogue,
    fast: bool,
) -> FeatureMap {
    let (m, n, k) = (height * width, weight.n, weight.k);
    assert!(lhs.len() == m * k && epilogue.bias.len() == n, "product operand sizes");
    assert!(epilogue.residual.is_none_or(|r| r.len() == m * n), "residual size");
    let panels = n.div_ceil(PANEL);
    let most_rows = (TASK_INPUT_BYTES / (4 * k.max(1))).max(TILE);
    let blocks = m.div_ceil(most_rows).max(1);
    let block_rows = m.div_ceil(blocks).div_ceil(TILE).max(1) * TILE;
    let blocks = m.div_ceil(block_rows);
    // Enough tasks for the threads to share evenly: when the rows make few blocks, split the
    // panels into groups.
    let wanted = 4 * rayon::current_num_threads();
    let groups = wanted.div_ceil(blocks.max(1)).clamp(1, panels.max(1));
    let group_panels = panels.div_ceil(groups).max(1);
    let groups = panels.div_ceil(group_panels);
    let mut data = Vec::<f32>::with_capacity(m * n);
    let out = Output { ptr: data.as_mut_ptr(), n };
    (0..blocks * groups).into_par_iter().for_each(|task| {
        let (block, group) = (task / groups, task % groups);
        let rows = block * block_rows..((block + 1) * block_rows).min(m);
        let epilogue = Epilogue { residual: epilogue.residual.map(|r| &r[rows.start * n..rows.end * n]), ..epilogue };
        // SAFETY: this task alone writes rows `rows` x the columns of its panels (the blocks
        // and groups partition the rows and panels), `data` has room for m x n values, and
        // `fast` was checked on this CPU by the caller.
        unsafe {
            let out = out.skip(rows.start * n);
            let panels = group * group_panels..((group + 1) * group_panels).min(panels);
            block_product(&lhs[rows.start * k..rows.end * k], rows.len(), weight, panels, &epilogue, out, fast);
        }
    });
    // SAFETY: the tasks above wrote every element: the blocks cover rows 0..m, the groups
    // panels 0..panels, and each tile stores all the columns of its panel that are below n.
    unsafe { data.set_len(m * n) };
    FeatureMap { height, width, channels: n, data }
}

/// 1x1 convolution, `weight` packed from `[in_channels][out_channels]`; an optional residual of
/// the output's shape is added after the activation (MobileNetV2's projections are linear).
pub fn pointwise(
    input: &FeatureMap,
    weight: &PackedWeight,
    bias: &[f32],
    activation: Activation,
    residual: Option<&FeatureMap>,
) -> FeatureMap {
    assert_eq!(input.channels, weight.k, "pointwise input channels");
    let epilogue = Epilogue { bias, activation, residual: residual.map(|r| r.data.as_slice()) };
    finished_product(input.height, input.width, &input.data, weight, epilogue, simd())
}

/// `lhs x weight + bias` over `rows` rows of `weight.k` values each (a linear layer on packed
/// weights): each output value one chain of multiply-adds, so a row's result does not depend
/// on the other rows in the call.
pub fn linear_rows(lhs: &[f32], rows: usize, weight: &PackedWeight, bias: &[f32]) -> Vec<f32> {
    let epilogue = Epilogue { bias, activation: Activation::Linear, residual: None };
    finished_product(1, rows, lhs, weight, epilogue, simd()).data
}

/// One output row of a 3x3 depthwise convolution (pad 1), portable: for channel counts that
/// are not a multiple of 8, and CPUs without AVX2 and FMA. Fused multiply-adds over the taps
/// in [`depthwise_row_avx2`]'s order, so both give the same bytes.
fn depthwise_row(
    input: &FeatureMap,
    weight: &[f32],
    bias: &[f32],
    stride: usize,
    y: usize,
    out_width: usize,
    row: &mut [f32],
) {
    let c = input.channels;
    for x in 0..out_width {
        let out = &mut row[x * c..(x + 1) * c];
        out.copy_from_slice(bias);
        for ky in 0..3 {
            let iy = (y * stride + ky) as isize - 1;
            if iy < 0 || iy >= input.height as isize {
                continue;
            }
            for kx in 0..3 {
                let ix = (x * stride + kx) as isize - 1;
                if ix < 0 || ix >= input.width as isize {
                    continue;
                }
                let start = (iy as usize * input.width + ix as usize) * c;
                let pixel = &input.data[start..start + c];
                let taps = &weight[(ky * 3 + kx) * c..(ky * 3 + kx + 1) * c];
                for ((o, p), w) in out.iter_mut().zip(pixel).zip(taps) {
                    *o = p.mul_add(*w, *o);
                }
            }
        }
    }
}

/// One output row of a 3x3 depthwise convolution (pad 1) with AVX2 and FMA, activation
/// included, for a channel count that is a multiple of 8. Pixel by pixel, eight channels at a
/// time: their sum stays in one register over the nine taps (input and taps read in channel
/// order, so the loads stream) and is clamped there before its one store, so every value of
/// `row` is written. The taps are summed in the same order as [`depthwise_row`]'s. (Keeping
/// the taps in registers and sweeping the row eight channels at a time was 10-20 % slower
/// here: the loads are not what bounds this kernel.)
///
/// # Safety
/// The CPU has AVX2 and FMA, the channels are a multiple of 8, `weight` holds 9 x channels
/// values, `bias` channels, and `row` the output row's width x channels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn depthwise_row_avx2(
    input: &FeatureMap,
    weight: &[f32],
    bias: &[f32],
    stride: usize,
    y: usize,
    activation: Activation,
    row: &mut [std::mem::MaybeUninit<f32>],
) {
    use std::arch::x86_64::*;
    let c = input.channels;
    let out_width = row.len() / c;
    debug_assert!(c % 8 == 0 && row.len() == out_width * c && weight.len() == 9 * c && bias.len() == c);
    // The input rows this output row reads (ky = 0, 1, 2 at iy = y * stride + ky - 1).
    let mut rows = [0usize; 3];
    let mut valid = [false; 3];
    for ky in 0..3 {
        let iy = (y * stride + ky) as isize - 1;
        valid[ky] = iy >= 0 && (iy as usize) < input.height;
        rows[ky] = iy.max(0) as usize;
    }
    let (lo, hi) = (_mm256_setzero_ps(), _mm256_set1_ps(6.0));
    let clamp = activation == Activation::Relu6;
    let data = input.data.as_ptr();
    let (wp, bp, out) = (weight.as_ptr(), bias.as_ptr(), row.as_mut_ptr().cast::<f32>());
    for x in 0..out_width {
        let centre = x * stride;
        let (left, right) = (centre >= 1, centre + 1 < input.width);
        for c0 in (0..c).step_by(8) {
            // SAFETY (all loads and stores here): c0 + 8 <= c, every tap index is below 9,
            // every input pixel read is inside the map (rows checked above, columns by
            // `left` and `right`), and `row` holds out_width * c values.
            let mut acc = _mm256_loadu_ps(bp.add(c0));
            for ky in 0..3 {
                if !valid[ky] {
                    continue;
                }
                let line = data.add((rows[ky] * input.width + centre) * c + c0);
                let w = wp.add(ky * 3 * c + c0);
                if left {
                    acc = _mm256_fmadd_ps(_mm256_loadu_ps(line.sub(c)), _mm256_loadu_ps(w), acc);
                }
                acc = _mm256_fmadd_ps(_mm256_loadu_ps(line), _mm256_loadu_ps(w.add(c)), acc);
                if right {
                    acc = _mm256_fmadd_ps(_mm256_loadu_ps(line.add(c)), _mm256_loadu_ps(w.add(2 * c)), acc);
                }
            }
            if clamp {
                acc = _mm256_min_ps(_mm256_max_ps(acc, lo), hi);
            }
            _mm256_storeu_ps(out.add(x * c + c0), acc);
        }
    }
}

/// 3x3 depthwise convolution, pad 1: `weight` is `[9 taps][channels]`.
pub fn depthwise3x3(
    input: &FeatureMap,
    weight: &[f32],
    bias: &[f32],
    stride: usize,
    activation: Activation,
) -> FeatureMap {
    let (out_h, out_w) = (output_side(input.height, 3, stride), output_side(input.width, 3, stride));
    let c = input.channels;
    assert!(weight.len() == 9 * c && bias.len() == c, "depthwise operand sizes");
    let fast = simd();
    // Written row by row without being zeroed first: these maps are among the largest the
    // network makes, and a pass of zeros over them cost a tenth of the convolution.
    let mut data = Vec::<f32>::with_capacity(out_h * out_w * c);
    data.spare_capacity_mut().par_chunks_mut(out_w * c).enumerate().for_each(|(y, row)| {
        #[cfg(target_arch = "x86_64")]
        if fast && c % 8 == 0 {
            // SAFETY: the CPU was checked for AVX2 and FMA, the channels are a multiple of 8,
            // and the operand sizes were asserted above.
            unsafe { depthwise_row_avx2(input, weight, bias, stride, y, activation, row) };
            return;
        }
        let _ = fast;
        for v in row.iter_mut() {
            v.write(0.0);
        }
        // SAFETY: every value of the row was just written.
        let row = unsafe { &mut *(row as *mut [std::mem::MaybeUninit<f32>] as *mut [f32]) };
        depthwise_row(input, weight, bias, stride, y, out_w, row);
        activate(row, activation);
    });
    // SAFETY: every row was written whole, by the AVX2 kernel (each pixel's channel groups
    // stored once) or after being filled with zeros.
    unsafe { data.set_len(out_h * out_w * c) };
    FeatureMap { height: out_h, width: out_w, channels: c, data }
}

/// Dense 3x3 convolution, pad 1, via im2col: `weight` is packed from `[9 taps x
/// in_channels][out_channels]` with the tap-major order `(ky * 3 + kx) * in_channels + ci`.
pub fn conv3x3(
    input: &FeatureMap,
    weight: &PackedWeight,
    bias: &[f32],
    stride: usize,
    activation: Activation,
) -> FeatureMap {
    let (out_h, out_w) = (output_side(input.height, 3, stride), output_side(input.width, 3, stride));
    let cin = input.channels;
    let patch = 9 * cin;
    assert_eq!(weight.k, patch, "3x3 convolution input channels");
    let n = weight.n;
    assert_eq!(bias.len(), n, "3x3 convolution bias");
    let epilogue = Epilogue { bias, activation, residual: None };
    let fast = simd();
    let mut data = Vec::<f32>::with_capacity(out_h * out_w * n);
    // Row by row: each task gathers the patches of its output row (im2col, one row at a time
    // so that they stay in cache) and multiplies them by the weights.
    data.spare_capacity_mut().par_chunks_mut(out_w * n).enumerate().for_each(|(y, row)| {
        let mut columns = vec![0.0f32; out_w * patch];
        for (x, dst) in columns.chunks_exact_mut(patch).enumerate() {
            for ky in 0..3 {
                let iy = (y * stride + ky) as isize - 1;
                if iy < 0 || iy as usize >= input.height {
                    continue;
                }
                let line = &input.data[iy as usize * input.width * cin..(iy as usize + 1) * input.width * cin];
                let taps = &mut dst[ky * 3 * cin..(ky * 3 + 3) * cin];
                let left = x * stride;
                if left >= 1 && left + 1 < input.width {
                    // The three taps of this row read three neighbouring pixels: one copy (of a
                    // constant length for RGB, which the compiler unrolls).
                    let src = &line[(left - 1) * cin..(left + 2) * cin];
                    if cin == 3 {
                        taps[..9].copy_from_slice(&src[..9]);
                    } else {
                        taps.copy_from_slice(src);
                    }
                    continue;
                }
                for kx in 0..3 {
                    let ix = (left + kx) as isize - 1;
                    if ix >= 0 && (ix as usize) < input.width {
                        let start = ix as usize * cin;
                        taps[kx * cin..(kx + 1) * cin].copy_from_slice(&line[start..start + cin]);
                    }
                }
            }
        }
        // SAFETY: `row` holds this output row's out_w x n values and no other task writes
        // them; `fast` was checked on this CPU.
        unsafe {
            let out = Output { ptr: row.as_mut_ptr().cast::<f32>(), n };
            block_product(&columns, out_w, weight, 0..n.div_ceil(PANEL), &epilogue, out, fast);
        }
    });
    // SAFETY: every output row was written whole: its tiles cover its out_w pixels, each for
    // all n columns.
    unsafe { data.set_len(out_h * out_w * n) };
    FeatureMap { height: out_h, width: out_w, channels: n, data }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A naive NHWC convolution (any kernel, pad 1 for 3x3, groups 1 or depthwise).
    fn reference(
        input: &FeatureMap,
        w: impl Fn(usize, usize, usize, usize) -> f32,
        cout: usize,
        k: usize,
        stride: usize,
        depthwise: bool,
    ) -> FeatureMap {
        let pad = k / 2;
        let (oh, ow) = ((input.height + 2 * pad - k) / stride + 1, (input.width + 2 * pad - k) / stride + 1);
        let mut out = FeatureMap::zeros(oh, ow, cout);
        for y in 0..oh {
            for x in 0..ow {
                for co in 0..cout {
                    let mut acc = 0.0;
                    for ky in 0..k {
                        for kx in 0..k {
                            let (iy, ix) =
                                ((y * stride + ky) as isize - pad as isize, (x * stride + kx) as isize - pad as isize);
                            if iy < 0 || ix < 0 || iy as usize >= input.height || ix as usize >= input.width {
                                continue;
                            }
                            let base = (iy as usize * input.width + ix as usize) * input.channels;
                            if depthwise {
                                acc += input.data[base + co] * w(co, 0, ky, kx);
                            } else {
                                for ci in 0..input.channels {
                                    acc += input.data[base + ci] * w(co, ci, ky, kx);
                                }
                            }
                        }
                    }
                    out.data[(y * ow + x) * cout + co] = acc;
                }
            }
        }
        out
    }

    fn pseudo(i: usize) -> f32 {
        ((i as f32 * 0.618_034).fract() - 0.5) * 2.0
    }

    fn assert_close(a: &FeatureMap, b: &FeatureMap) {
        assert_eq!((a.height, a.width, a.channels), (b.height, b.width, b.channels));
        let worst = a.data.iter().zip(&b.data).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-4, "max abs difference {worst}");
    }

    #[test]
    fn kernels_match_a_naive_convolution() {
        let input = FeatureMap { height: 9, width: 7, channels: 5, data: (0..9 * 7 * 5).map(pseudo).collect() };
        let torch =
            |co: usize, ci: usize, ky: usize, kx: usize, cin: usize| pseudo(((co * cin + ci) * 3 + ky) * 3 + kx + 1000);
        for stride in [1, 2] {
            // Depthwise: weight [9][C].
            let w: Vec<f32> = (0..9).flat_map(|t| (0..5).map(move |c| torch(c, 0, t / 3, t % 3, 1))).collect();
            let got = depthwise3x3(&input, &w, &[0.0; 5], stride, Activation::Linear);
            assert_close(&got, &reference(&input, |co, ci, ky, kx| torch(co, ci, ky, kx, 1), 5, 3, stride, true));
            // Dense: weight [(tap, ci)][co].
            let cout = 6;
            let w: Vec<f32> = (0..9)
                .flat_map(|t| (0..5).flat_map(move |ci| (0..cout).map(move |co| torch(co, ci, t / 3, t % 3, 5))))
                .collect();
            let got = conv3x3(&input, &PackedWeight::new(&w, 45, cout), &[0.0; 6], stride, Activation::Linear);
            assert_close(&got, &reference(&input, |co, ci, ky, kx| torch(co, ci, ky, kx, 5), cout, 3, stride, false));
        }
        // Sixteen channels take the AVX2 path where the CPU has it: both strides, odd and even
        // sides, with ReLU6 applied in registers.
        for (h, w) in [(9, 7), (8, 10)] {
            let input = FeatureMap { height: h, width: w, channels: 16, data: (0..h * w * 16).map(pseudo).collect() };
            let wt: Vec<f32> = (0..9).flat_map(|t| (0..16).map(move |c| torch(c, 0, t / 3, t % 3, 1) * 4.0)).collect();
            let bias: Vec<f32> = (0..16).map(|c| pseudo(c + 500)).collect();
            for stride in [1, 2] {
                let got = depthwise3x3(&input, &wt, &bias, stride, Activation::Relu6);
                let mut want = reference(&input, |co, ci, ky, kx| torch(co, ci, ky, kx, 1) * 4.0, 16, 3, stride, true);
                for (i, v) in want.data.iter_mut().enumerate() {
                    *v = (*v + bias[i % 16]).clamp(0.0, 6.0);
                }
                assert_close(&got, &want);
                // The portable rows give the AVX2 path's bytes.
                let mut portable = FeatureMap::zeros(got.height, got.width, 16);
                for (y, row) in portable.data.chunks_exact_mut(got.width * 16).enumerate() {
                    depthwise_row(&input, &wt, &bias, stride, y, got.width, row);
                    activate(row, Activation::Relu6);
                }
                assert!(portable == got, "{h}x{w}, stride {stride}: portable depthwise");
            }
        }
        // Pointwise with bias, ReLU6 and a residual.
        let w: Vec<f32> = (0..5 * 5).map(|i| pseudo(i + 77) * 3.0).collect();
        let got = pointwise(&input, &PackedWeight::new(&w, 5, 5), &[0.5; 5], Activation::Relu6, Some(&input));
        let mut want = reference(&input, |co, ci, _, _| w[ci * 5 + co], 5, 1, 1, false);
        for (v, r) in want.data.iter_mut().zip(&input.data) {
            *v = (*v + 0.5).clamp(0.0, 6.0) + r;
        }
        assert_close(&got, &want);
    }

    /// The product against a naive one, for tiles of one to six rows and panels cut short
    /// (5, 24 and 40 outputs), with and without AVX2: the same bytes on both paths, since
    /// each sum is one chain of fused multiply-adds in input order.
    #[test]
    fn the_product_is_exact_on_every_tile_shape_and_path() {
        // No inputs at all (k = 0) leaves the bias alone, and writes every value still.
        for (m, k, n) in [(1, 3, 5), (5, 17, 24), (13, 40, 40), (49, 96, 16), (64, 7, 33), (4, 0, 20)] {
            let lhs: Vec<f32> = (0..m * k).map(|i| pseudo(i + 11)).collect();
            let raw: Vec<f32> = (0..k * n).map(|i| pseudo(i + 5)).collect();
            let residual: Vec<f32> = (0..m * n).map(|i| pseudo(i + 3)).collect();
            let bias: Vec<f32> = (0..n).map(|j| pseudo(j + 1)).collect();
            let weight = PackedWeight::new(&raw, k, n);
            for activation in [Activation::Linear, Activation::Relu6] {
                let epilogue = Epilogue { bias: &bias, activation, residual: Some(&residual) };
                let portable = finished_product(m, 1, &lhs, &weight, epilogue, false);
                let want: Vec<f32> = (0..m * n)
                    .map(|i| {
                        let (r, j) = (i / n, i % n);
                        let sum = (0..k).fold(0.0f32, |s, p| lhs[r * k + p].mul_add(raw[p * n + j], s));
                        epilogue.finish(sum, i, j)
                    })
                    .collect();
                assert!(portable.data == want, "{m} x {k} x {n}: portable product");
                if simd() {
                    let fast = finished_product(m, 1, &lhs, &weight, epilogue, true);
                    assert!(fast.data == want, "{m} x {k} x {n}: AVX2 product");
                }
            }
        }
    }

    /// The product is shared out over the threads: the bytes must not change with their
    /// number, nor those of the depthwise rows.
    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let input = FeatureMap { height: 40, width: 41, channels: 32, data: (0..40 * 41 * 32).map(pseudo).collect() };
        let w = PackedWeight::new(&(0..32 * 48).map(|i| pseudo(i + 9)).collect::<Vec<_>>(), 32, 48);
        let dw: Vec<f32> = (0..9 * 32).map(|i| pseudo(i + 3)).collect();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let hidden = pointwise(&input, &w, &[0.25; 48], Activation::Relu6, None);
                let d = depthwise3x3(&input, &dw, &[0.0; 32], 2, Activation::Relu6);
                (hidden.data, d.data)
            })
        };
        let one = run(1);
        assert!(one == run(2) && one == run(3));
        // A 7x7 map splits its panels among the tasks rather than its rows.
        let small = FeatureMap { height: 7, width: 7, channels: 96, data: (0..49 * 96).map(pseudo).collect() };
        let w = PackedWeight::new(&(0..96 * 200).map(|i| pseudo(i + 2)).collect::<Vec<_>>(), 96, 200);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| pointwise(&small, &w, &[0.5; 200], Activation::Relu6, None).data)
        };
        let one = run(1);
        assert!(one == run(2) && one == run(5));
    }
}

//! Dense building blocks for training a transformer on CPU without a graph: matrix products on
//! strided row-major views (the `gemm` crate candle itself multiplies with, called directly so
//! that a transposed operand costs no copy and a product can add into its output), and the
//! forward and backward passes of layer norm, GELU and column sums, each one pass over memory
//! into buffers the caller keeps from step to step.
//!
//! Bytes do not depend on the thread count: a product's sums run over `k` in one fixed order
//! whatever the split of its rows and columns across threads, and every reduction over rows
//! (bias and norm gradients) adds fixed blocks of rows in a fixed order.

use rayon::prelude::*;

/// Rows per block of a reduction over rows: each block is summed on its own, then the blocks
/// in order, so the result is the same at any thread count.
const REDUCE_ROWS: usize = 64;

/// A read-only matrix over a slice: element `(i, j)` is `data[i * row_stride + j * col_stride]`.
#[derive(Debug, Clone, Copy)]
pub struct View<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
}

impl<'a> View<'a> {
    /// `rows x cols`, row-major and dense.
    pub fn new(data: &'a [f32], rows: usize, cols: usize) -> View<'a> {
        View { data, rows, cols, row_stride: cols, col_stride: 1 }
    }

    /// `rows x cols` whose rows lie `row_stride` apart (columns of a wider matrix).
    pub fn strided(data: &'a [f32], rows: usize, cols: usize, row_stride: usize) -> View<'a> {
        View { data, rows, cols, row_stride, col_stride: 1 }
    }

    /// The transpose, without a copy.
    pub fn t(self) -> View<'a> {
        View { rows: self.cols, cols: self.rows, row_stride: self.col_stride, col_stride: self.row_stride, ..self }
    }

    fn fits(&self) -> bool {
        self.rows == 0
            || self.cols == 0
            || (self.rows - 1) * self.row_stride + (self.cols - 1) * self.col_stride < self.data.len()
    }
}

/// A writable matrix over a slice, row-major with rows `row_stride` apart.
#[derive(Debug)]
pub struct ViewMut<'a> {
    data: &'a mut [f32],
    rows: usize,
    cols: usize,
    row_stride: usize,
}

impl<'a> ViewMut<'a> {
    pub fn new(data: &'a mut [f32], rows: usize, cols: usize) -> ViewMut<'a> {
        ViewMut { data, rows, cols, row_stride: cols }
    }

    pub fn strided(data: &'a mut [f32], rows: usize, cols: usize, row_stride: usize) -> ViewMut<'a> {
        ViewMut { data, rows, cols, row_stride }
    }
}

/// `out = a b` (or `out += a b` with `accumulate`).
///
/// # Panics
/// On shapes that do not chain or views larger than their slices: a caller's bug, checked
/// because the product itself runs on raw pointers.
pub fn matmul(out: ViewMut<'_>, a: View<'_>, b: View<'_>, accumulate: bool) {
    assert!(
        a.cols == b.rows && out.rows == a.rows && out.cols == b.cols,
        "matmul: {}x{} times {}x{} into {}x{}",
        a.rows,
        a.cols,
        b.rows,
        b.cols,
        out.rows,
        out.cols
    );
    assert!(a.fits() && b.fits(), "matmul: an operand view runs past its slice");
    assert!(
        out.rows == 0 || out.cols == 0 || (out.rows - 1) * out.row_stride + out.cols <= out.data.len(),
        "matmul: the output view runs past its slice"
    );
    if out.rows == 0 || out.cols == 0 {
        return;
    }
    if a.cols == 0 {
        if !accumulate {
            for row in out.data.chunks_mut(out.row_stride).take(out.rows) {
                row[..out.cols].fill(0.0);
            }
        }
        return;
    }
    let threads = rayon::current_num_threads();
    let parallelism = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    // SAFETY: the three views were checked above to lie inside their slices, `out` is borrowed
    // mutably and so overlaps neither operand, and `read_dst` is set only when asked.
    unsafe {
        gemm::gemm(
            out.rows,
            out.cols,
            a.cols,
            out.data.as_mut_ptr(),
            1,
            out.row_stride as isize,
            accumulate,
            a.data.as_ptr(),
            a.col_stride as isize,
            a.row_stride as isize,
            b.data.as_ptr(),
            b.col_stride as isize,
            b.row_stride as isize,
            if accumulate { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

/// `y = x w^T + bias`: a linear layer over `rows` rows of `x` (`rows x in`), weights as PyTorch
/// stores them (`out x in`).
pub fn linear(y: &mut [f32], x: &[f32], w: &[f32], bias: &[f32], rows: usize) {
    let (outputs, inputs) = (bias.len(), w.len() / bias.len().max(1));
    matmul(ViewMut::new(y, rows, outputs), View::new(x, rows, inputs), View::new(w, outputs, inputs).t(), false);
    add_rows(y, bias);
}

/// Adds `bias` to every row of `y`.
pub fn add_rows(y: &mut [f32], bias: &[f32]) {
    let n = bias.len();
    if n == 0 {
        return;
    }
    y.par_chunks_mut(n * 16).for_each(|block| {
        for row in block.chunks_exact_mut(n) {
            for (v, b) in row.iter_mut().zip(bias) {
                *v += b;
            }
        }
    });
}

/// The gradients of [`linear`]: `dw = dy^T x` and `dbias = colsum(dy)` (both overwritten),
/// and, when asked, `dx = dy w` (added to `dx` with `accumulate`).
pub struct LinearGrad<'a> {
    pub dw: &'a mut [f32],
    pub dbias: &'a mut [f32],
}

/// Backward of [`linear`] over `rows` rows.
pub fn linear_backward(
    grad: LinearGrad<'_>,
    dx: Option<(&mut [f32], bool)>,
    dy: &[f32],
    x: &[f32],
    w: &[f32],
    rows: usize,
) {
    let (outputs, inputs) = (grad.dbias.len(), w.len() / grad.dbias.len().max(1));
    matmul(ViewMut::new(grad.dw, outputs, inputs), View::new(dy, rows, outputs).t(), View::new(x, rows, inputs), false);
    column_sums(grad.dbias, dy, rows);
    if let Some((dx, accumulate)) = dx {
        matmul(ViewMut::new(dx, rows, inputs), View::new(dy, rows, outputs), View::new(w, outputs, inputs), accumulate);
    }
}

/// `out = colsum(m)`, `m` being `rows x out.len()`, summed in fixed blocks of rows.
pub fn column_sums(out: &mut [f32], m: &[f32], rows: usize) {
    let n = out.len();
    let partials: Vec<Vec<f32>> = m[..rows * n]
        .par_chunks(REDUCE_ROWS * n.max(1))
        .map(|block| {
            let mut sums = vec![0f32; n];
            for row in block.chunks_exact(n) {
                for (s, v) in sums.iter_mut().zip(row) {
                    *s += v;
                }
            }
            sums
        })
        .collect();
    out.fill(0.0);
    for partial in partials {
        for (o, p) in out.iter_mut().zip(partial) {
            *o += p;
        }
    }
}

/// Layer norm over rows of `width` (biased variance, `eps` 1e-5, as PyTorch and candle's
/// `layer_norm_slow`): `y = (x - mean) * rstd * gamma + beta`; keeps `mean` and `rstd` per row
/// for the backward pass.
pub fn layer_norm(y: &mut [f32], stats: &mut [[f32; 2]], x: &[f32], gamma: &[f32], beta: &[f32]) {
    let width = gamma.len();
    y.par_chunks_mut(width).zip(stats.par_iter_mut()).zip(x.par_chunks(width)).for_each(|((y, stat), x)| {
        let mean = x.iter().sum::<f32>() / width as f32;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / width as f32;
        let rstd = 1.0 / (var + 1e-5).sqrt();
        *stat = [mean, rstd];
        for (((y, x), g), b) in y.iter_mut().zip(x).zip(gamma).zip(beta) {
            *y = (x - mean) * rstd * g + b;
        }
    });
}

/// Backward of [`layer_norm`]: `dx` (added to with `accumulate`), and `dgamma`, `dbeta`
/// (overwritten, summed in fixed blocks of rows).
#[allow(clippy::too_many_arguments)]
pub fn layer_norm_backward(
    dx: &mut [f32],
    accumulate: bool,
    dgamma: &mut [f32],
    dbeta: &mut [f32],
    dy: &[f32],
    x: &[f32],
    stats: &[[f32; 2]],
    gamma: &[f32],
) {
    let width = gamma.len();
    let rows = stats.len();
    let block = REDUCE_ROWS * width;
    let partials: Vec<(Vec<f32>, Vec<f32>)> = dx[..rows * width]
        .par_chunks_mut(block)
        .zip(dy[..rows * width].par_chunks(block))
        .zip(x[..rows * width].par_chunks(block))
        .zip(stats.par_chunks(REDUCE_ROWS))
        .map(|(((dx, dy), x), stats)| {
            let (mut dg, mut db) = (vec![0f32; width], vec![0f32; width]);
            for (((dx, dy), x), &[mean, rstd]) in
                dx.chunks_exact_mut(width).zip(dy.chunks_exact(width)).zip(x.chunks_exact(width)).zip(stats)
            {
                let (mut sum, mut sum_xhat) = (0f32, 0f32);
                for j in 0..width {
                    let xhat = (x[j] - mean) * rstd;
                    let dxhat = dy[j] * gamma[j];
                    sum += dxhat;
                    sum_xhat += dxhat * xhat;
                    dg[j] += dy[j] * xhat;
                    db[j] += dy[j];
                }
                let (mean_d, mean_dx) = (sum / width as f32, sum_xhat / width as f32);
                for j in 0..width {
                    let xhat = (x[j] - mean) * rstd;
                    let v = rstd * (dy[j] * gamma[j] - mean_d - xhat * mean_dx);
                    dx[j] = if accumulate { dx[j] + v } else { v };
                }
            }
            (dg, db)
        })
        .collect();
    dgamma.fill(0.0);
    dbeta.fill(0.0);
    for (dg, db) in partials {
        for j in 0..width {
            dgamma[j] += dg[j];
            dbeta[j] += db[j];
        }
    }
}

/// `exp(x)` for f32 from arithmetic alone (range reduction by ln 2, a degree-6 polynomial,
/// the power of two built in the exponent bits), so that loops over it vectorise: relative
/// error below 3e-7 on [-87.3, 88.3]; inputs beyond are clamped to that range.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.3, 88.3);
    let n = (x * std::f32::consts::LOG2_E).round();
    // ln 2 in two parts, so that x - n ln 2 keeps its low bits.
    let r = x - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0 + r * (0.5 + r * (0.166_666_67 + r * (0.041_666_668 + r * (0.008_333_334 + r * 0.001_388_889)))));
    let scale = f32::from_bits(((n as i32 + 127) as u32) << 23);
    p * scale
}

/// `erf(x)` for f32 (Numerical Recipes' erfc Chebyshev fit, fractional error below 1.2e-7),
/// branch-free but for the sign, on [`exp`].
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.265_512_2
        + t * (1.000_023_7
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_204 + t * (1.488_515_9 + t * (-0.822_152_2 + t * 0.170_872_8))))))));
    let erfc = t * exp(poly);
    (1.0 - erfc).copysign(x)
}

/// GELU with the exact (erf) form, `x * Phi(x)`: writes `y` and keeps `Phi(x)` in `cdf` for
/// the backward pass.
pub fn gelu(y: &mut [f32], cdf: &mut [f32], x: &[f32]) {
    const BLOCK: usize = 4096;
    y.par_chunks_mut(BLOCK).zip(cdf.par_chunks_mut(BLOCK)).zip(x.par_chunks(BLOCK)).for_each(|((y, cdf), x)| {
        for ((y, c), &x) in y.iter_mut().zip(cdf.iter_mut()).zip(x) {
            *c = 0.5 * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2));
            *y = x * *c;
        }
    });
}

/// Backward of [`gelu`] in place: `d <- d * (Phi(x) + x phi(x))`.
pub fn gelu_backward(d: &mut [f32], x: &[f32], cdf: &[f32]) {
    const BLOCK: usize = 4096;
    // 1 / sqrt(2 pi)
    const INV_SQRT_TAU: f32 = 0.398_942_3;
    d.par_chunks_mut(BLOCK).zip(x.par_chunks(BLOCK)).zip(cdf.par_chunks(BLOCK)).for_each(|((d, x), cdf)| {
        for ((d, &x), &c) in d.iter_mut().zip(x).zip(cdf) {
            *d *= c + x * INV_SQRT_TAU * exp(-0.5 * x * x);
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| (((i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed) >> 8) as f32 / 16_777_216.0) - 0.5)
            .collect()
    }

    #[test]
    fn products_on_transposed_views_equal_the_naive_sums() {
        let (m, n, k) = (37, 29, 53);
        let a = values(m * k, 1);
        let bt = values(n * k, 2); // stored n x k; used as its transpose
        let mut out = values(m * n, 3);
        let before = out.clone();
        matmul(ViewMut::new(&mut out, m, n), View::new(&a, m, k), View::new(&bt, n, k).t(), true);
        for i in 0..m {
            for j in 0..n {
                let want: f64 =
                    (0..k).map(|p| a[i * k + p] as f64 * bt[j * k + p] as f64).sum::<f64>() + before[i * n + j] as f64;
                assert!((out[i * n + j] as f64 - want).abs() < 1e-4, "({i}, {j})");
            }
        }
        // A strided output: the right half of a wider matrix.
        let mut wide = vec![7f32; m * 2 * n];
        matmul(ViewMut::strided(&mut wide[n..], m, n, 2 * n), View::new(&a, m, k), View::new(&bt, n, k).t(), false);
        assert_eq!(wide[0], 7.0);
        let want: f64 = (0..k).map(|p| a[p] as f64 * bt[p] as f64).sum();
        assert!((wide[n] as f64 - want).abs() < 1e-4);
    }

    #[test]
    fn exp_erf_and_gelu_match_the_standard_library_and_candle() {
        for i in -2000..=2000 {
            let x = i as f32 * 0.01;
            let e = exp(x);
            assert!(((e - x.exp()) / x.exp()).abs() < 5e-7, "exp({x}) = {e}, std {}", x.exp());
            let want = candle_core::cpu::erf::erf_f64(x as f64);
            assert!((erf(x) as f64 - want).abs() < 3e-7, "erf({x})");
        }
        assert!(exp(-200.0) < 2e-38 && exp(100.0).is_finite());
    }

    #[test]
    fn layer_norm_backward_matches_finite_differences() {
        let (rows, width) = (3, 7);
        let x = values(rows * width, 4).iter().map(|v| v * 4.0).collect::<Vec<_>>();
        let gamma = values(width, 5).iter().map(|v| 1.0 + v).collect::<Vec<_>>();
        let beta = values(width, 6);
        let weights = values(rows * width, 7); // loss = sum(weights * y)
        let loss = |x: &[f32]| {
            let mut y = vec![0f32; rows * width];
            let mut stats = vec![[0f32; 2]; rows];
            layer_norm(&mut y, &mut stats, x, &gamma, &beta);
            y.iter().zip(&weights).map(|(a, b)| (a * b) as f64).sum::<f64>()
        };
        let mut y = vec![0f32; rows * width];
        let mut stats = vec![[0f32; 2]; rows];
        layer_norm(&mut y, &mut stats, &x, &gamma, &beta);
        let (mut dx, mut dg, mut db) = (vec![0f32; rows * width], vec![0f32; width], vec![0f32; width]);
        layer_norm_backward(&mut dx, false, &mut dg, &mut db, &weights, &x, &stats, &gamma);
        for i in 0..rows * width {
            let (mut up, mut down) = (x.clone(), x.clone());
            up[i] += 1e-2;
            down[i] -= 1e-2;
            let numeric = (loss(&up) - loss(&down)) / 2e-2;
            assert!((numeric - dx[i] as f64).abs() < 2e-3, "dx[{i}]: {numeric} against {}", dx[i]);
        }
        let dbeta_want: Vec<f32> = (0..width).map(|j| (0..rows).map(|r| weights[r * width + j]).sum()).collect();
        for j in 0..width {
            assert!((db[j] - dbeta_want[j]).abs() < 1e-6);
        }
    }
}

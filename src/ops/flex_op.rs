//! What ccl's own flex operations share ([`super::norm`]'s fused BatchNorm,
//! [`super::pointwise`]'s 1×1 convolution, [`super::sparse::fused`]'s sparse convolution and
//! NetVLAD's [`super::channel_softmax`] and [`super::weighted_sum`]):
//! the switch that sends them back to Burn's composition, the test of whether a tensor may
//! take them, raw f32 buffers, and a strided GEMM whose kernel is chosen at run time (`gemm`'s
//! AVX-512 kernels where the CPU has them, `matrixmultiply`'s elsewhere), also into fresh
//! buffers that are not zeroed first.

use burn::backend::flex::{FlexTensor, Layout};
use burn::backend::{Bytes, DispatchDevice};
use burn::tensor::{DType, Shape, Tensor};
use rayon::prelude::*;
use std::mem::MaybeUninit;
use std::sync::atomic::{AtomicBool, Ordering};

/// Whether the fused operations are on (by default; `ccl bench --unfused` turns them off to
/// time Burn's composition in the same build).
static FUSED: AtomicBool = AtomicBool::new(true);

/// Turns the fused operations on or off for the whole process.
pub fn set_fused(enabled: bool) {
    FUSED.store(enabled, Ordering::Relaxed);
}

/// Whether the fused operations are on.
pub fn fused() -> bool {
    FUSED.load(Ordering::Relaxed)
}

/// Whether a fused operation serves `x`: the switch is on and `x` is a non-empty f32 tensor
/// on the flex backend (with or without autodiff).
pub fn serves<const D: usize>(x: &Tensor<D>) -> bool {
    fused()
        && x.shape().num_elements() > 0
        && x.dtype() == DType::F32
        && matches!(
            x.device().as_dispatch().clone().inner(),
            DispatchDevice::Flex(_)
        )
}

/// A contiguous tensor owning `values`. (`FlexTensor::empty` and `from_data` copy their bytes
/// again to enforce an alignment f32 does not need.)
pub fn owned(values: Vec<f32>, shape: Shape) -> FlexTensor {
    FlexTensor::new(
        Bytes::from_elems(values),
        Layout::contiguous(shape),
        DType::F32,
    )
}

/// `tensor`, made contiguous if it is not.
pub fn contiguous(tensor: FlexTensor) -> FlexTensor {
    if tensor.is_contiguous() {
        tensor
    } else {
        tensor.to_contiguous()
    }
}

/// `tensor` itself when a result may be written over it (nothing else holds it, and it is the
/// whole of its contiguous buffer), else a contiguous copy of it.
pub fn writable(tensor: FlexTensor) -> FlexTensor {
    let n = tensor.layout().num_elements();
    if tensor.is_unique()
        && tensor.layout().contiguous_offsets() == Some((0, n))
        && tensor.storage::<f32>().len() == n
    {
        tensor
    } else {
        let shape = tensor.layout().shape().clone();
        owned(values(&contiguous(tensor)).to_vec(), shape)
    }
}

/// The values of a contiguous f32 tensor.
pub fn values(tensor: &FlexTensor) -> &[f32] {
    let (start, end) = tensor
        .layout()
        .contiguous_offsets()
        .expect("a contiguous tensor");
    &tensor.storage::<f32>()[start..end]
}

/// The dimensions of a tensor.
pub fn dims(tensor: &FlexTensor) -> Vec<usize> {
    tensor.layout().shape().iter().copied().collect()
}

/// [B, C, N] of a batch of per-point features, the layout of ccl's PointNet-style operations.
pub fn clouds(t: &FlexTensor) -> [usize; 3] {
    match dims(t)[..] {
        [b, c, n] => [b, c, n],
        ref other => unreachable!("a batch of per-point features is [B, C, N], got {other:?}"),
    }
}

/// A matrix in memory: element (r, c) at `data[r · rows + c · columns]`.
#[derive(Clone, Copy)]
pub struct Matrix<'a> {
    pub data: &'a [f32],
    pub rows: isize,
    pub columns: isize,
}

impl<'a> Matrix<'a> {
    /// `data` as a row-major matrix of `width` columns.
    pub fn row_major(data: &'a [f32], width: usize) -> Matrix<'a> {
        Matrix {
            data,
            rows: width as isize,
            columns: 1,
        }
    }

    /// The same elements read as the transpose.
    pub fn t(self) -> Matrix<'a> {
        Matrix {
            rows: self.columns,
            columns: self.rows,
            ..self
        }
    }

    /// Whether a [rows, columns] matrix read this way stays inside `data`.
    pub fn holds(&self, rows: usize, columns: usize) -> bool {
        rows == 0
            || columns == 0
            || ((rows - 1) as isize * self.rows + (columns - 1) as isize * self.columns)
                < self.data.len() as isize
    }
}

/// c = a · b, or c += a · b when `accumulate`; a: [m, k], b: [k, n], c: [m, n] row-major.
pub fn gemm(
    a: Matrix,
    b: Matrix,
    c: &mut [f32],
    (m, k, n): (usize, usize, usize),
    accumulate: bool,
) {
    let beta = if accumulate { 1.0 } else { 0.0 };
    // SAFETY: `c` holds `c.len()` initialised values.
    unsafe { sgemm(a, b, (c.as_mut_ptr(), c.len()), (m, k, n), beta) }
}

/// c = a · b into `c`'s m · n values, which need not be initialised: both kernels write
/// every value of C and read none when β = 0.
fn gemm_fresh(a: Matrix, b: Matrix, c: &mut [MaybeUninit<f32>], (m, k, n): (usize, usize, usize)) {
    // SAFETY: `c` has room for `c.len()` values, and β = 0 reads none of them.
    unsafe { sgemm(a, b, (c.as_mut_ptr().cast(), c.len()), (m, k, n), 0.0) }
}

/// C ← a · b + β C, C the `c.1` values from `c.0`: through `gemm`'s AVX-512 kernels where the
/// CPU has them, else through `matrixmultiply`. On the blocks ccl's convolutions multiply (128
/// rows, 20–256 wide) `gemm` ran 1.2–1.9× faster than `matrixmultiply` (itself on its AVX-512
/// kernels) on an AVX-512 core; whether its AVX2 kernels beat `matrixmultiply`'s is not
/// measured, so CPUs without AVX-512 keep `matrixmultiply`.
///
/// # Safety
/// `c` addresses `c.1` values, initialised unless β = 0.
unsafe fn sgemm(
    a: Matrix,
    b: Matrix,
    c: (*mut f32, usize),
    shape: (usize, usize, usize),
    beta: f32,
) {
    let (m, k, n) = shape;
    assert!(a.holds(m, k) && b.holds(k, n) && c.1 >= m * n);
    // SAFETY: the assert bounds every element the three matrices address; the caller's
    // promise for C.
    unsafe {
        if avx512() {
            by_gemm(a, b, c.0, shape, beta)
        } else {
            by_matrixmultiply(a, b, c.0, shape, beta)
        }
    }
}

/// [`sgemm`] through `gemm` (which scales C by its `alpha` and the product by its `beta`).
///
/// # Safety
/// As [`sgemm`], its bounds checked.
unsafe fn by_gemm(a: Matrix, b: Matrix, c: *mut f32, (m, k, n): (usize, usize, usize), beta: f32) {
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c,
            1,
            n as isize,
            beta != 0.0,
            a.data.as_ptr(),
            a.columns,
            a.rows,
            b.data.as_ptr(),
            b.columns,
            b.rows,
            beta,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// [`sgemm`] through `matrixmultiply`.
///
/// # Safety
/// As [`sgemm`], its bounds checked.
unsafe fn by_matrixmultiply(
    a: Matrix,
    b: Matrix,
    c: *mut f32,
    (m, k, n): (usize, usize, usize),
    beta: f32,
) {
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.data.as_ptr(),
            a.rows,
            a.columns,
            b.data.as_ptr(),
            b.rows,
            b.columns,
            beta,
            c,
            n as isize,
            1,
        )
    }
}

/// Whether this CPU runs AVX-512 (`gemm`'s fastest kernels).
fn avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Products into a fresh [rows, n] buffer that is not zeroed first (a pass over tens of MB
/// in a full model's step), in blocks of `block` rows, blocks in parallel: `product(i, m)`
/// gives block i's two matrices, [m, k] · [k, n], m = `block` but for a shorter last block.
/// Each product writes its block's m · n values.
fn fresh_products<'s>(
    rows: usize,
    (block, k, n): (usize, usize, usize),
    product: impl Fn(usize, usize) -> (Matrix<'s>, Matrix<'s>) + Sync,
) -> Vec<f32> {
    let fill = |i, c: &mut [MaybeUninit<f32>]| {
        let m = c.len() / n;
        let (lhs, rhs) = product(i, m);
        gemm_fresh(lhs, rhs, c, (m, k, n));
    };
    // SAFETY: each product writes its whole block.
    unsafe { fresh_values(rows * n, block * n, fill) }
}

/// A fresh buffer of `len` values that is not zeroed first, filled in chunks of `chunk`
/// values, chunks in parallel: `fill(i, values)` is given chunk i.
///
/// # Safety
/// `fill` writes every value of every chunk it is given.
pub unsafe fn fresh_values(
    len: usize,
    chunk: usize,
    fill: impl Fn(usize, &mut [MaybeUninit<f32>]) + Sync,
) -> Vec<f32> {
    let mut out = Vec::with_capacity(len);
    if len == 0 {
        return out;
    }
    out.spare_capacity_mut()[..len]
        .par_chunks_mut(chunk)
        .enumerate()
        .for_each(|(i, c)| fill(i, c));
    // SAFETY: the chunks cover all `len` values, and the caller's `fill` wrote each of them.
    unsafe { out.set_len(len) };
    out
}

/// Writes `values` as rows of one repeated value each, `row_values[r]` all along row r, and
/// gives them back initialised.
pub fn constant_rows<'v>(values: &'v mut [MaybeUninit<f32>], row_values: &[f32]) -> &'v mut [f32] {
    assert!(!row_values.is_empty() && values.len().is_multiple_of(row_values.len()));
    let n = values.len() / row_values.len();
    for (row, &v) in values.chunks_exact_mut(n).zip(row_values) {
        row.iter_mut().for_each(|x| {
            x.write(v);
        });
    }
    // SAFETY: the rows cover `values`, and every one of them was written above.
    unsafe { &mut *(values as *mut [MaybeUninit<f32>] as *mut [f32]) }
}

/// One product per cloud, `out_b = lhs_b · rhs_b` ([m, k] · [k, n]) for b in 0..clouds, into
/// a fresh [clouds, m, n] buffer, clouds in parallel; `product(b)` gives the two matrices.
pub fn products_per_cloud<'s>(
    clouds: usize,
    (m, k, n): (usize, usize, usize),
    product: impl Fn(usize) -> (Matrix<'s>, Matrix<'s>) + Sync,
) -> Vec<f32> {
    fresh_products(clouds * m, (m, k, n), |b, _| product(b))
}

/// `m` [n, d] row-major as [d, n]: each column's values contiguous.
pub fn transposed(m: &[f32], n: usize, d: usize) -> Vec<f32> {
    let mut t = vec![0.0; n * d];
    for (j, row) in m[..n * d].chunks_exact(d).enumerate() {
        for (c, &x) in row.iter().enumerate() {
            t[c * n + j] = x;
        }
    }
    t
}

/// `a · b` for a row-major `a` of [rows, k], into a fresh [rows, n] buffer, blocks of rows in
/// parallel.
pub fn products_by_rows(a: &[f32], b: Matrix, (rows, k, n): (usize, usize, usize)) -> Vec<f32> {
    /// Rows per block: blocks for both cores, each long enough to amortise packing `b`.
    const ROWS: usize = 1024;
    assert!(a.len() >= rows * k);
    fresh_products(rows, (ROWS, k, n), |i, m| {
        let start = i * ROWS * k;
        (Matrix::row_major(&a[start..start + m * k], k), b)
    })
}

/// Seeded tensors for the fused operations' tests, which compare them with Burn's composition.
#[cfg(test)]
mod tests {
    use super::*;

    /// Both kernels against a triple loop: row-major and transposed operands, C overwritten
    /// and accumulated, block shapes of the convolutions and odd ones.
    #[test]
    fn both_kernels_compute_the_product_of_strided_matrices() {
        let value =
            |i: usize, salt: usize| ((i * 7919 + salt * 104_729) % 1000) as f32 / 500.0 - 1.0;
        for (m, k, n) in [
            (128, 32, 32),
            (128, 64, 256),
            (37, 1, 20),
            (5, 81, 3),
            (300, 20, 61),
        ] {
            for (transposed, accumulate) in
                [(false, false), (true, false), (false, true), (true, true)]
            {
                let a: Vec<f32> = (0..m * k).map(|i| value(i, 1)).collect();
                let b: Vec<f32> = (0..k * n).map(|i| value(i, 2)).collect();
                let start: Vec<f32> = (0..m * n).map(|i| value(i, 3)).collect();
                // a as [m, k]: row-major, or the transpose of a row-major [k, m].
                let lhs = match transposed {
                    false => Matrix::row_major(&a, k),
                    true => Matrix::row_major(&a, m).t(),
                };
                let at = |r: usize, j: usize| match transposed {
                    false => a[r * k + j],
                    true => a[j * m + r],
                };
                let rhs = Matrix::row_major(&b, n);
                let beta = if accumulate { 1.0 } else { 0.0 };
                let expected: Vec<f64> = (0..m * n)
                    .map(|i| {
                        let (r, col) = (i / n, i % n);
                        let dot: f64 = (0..k)
                            .map(|j| at(r, j) as f64 * b[j * n + col] as f64)
                            .sum();
                        dot + beta as f64 * start[i] as f64
                    })
                    .collect();
                for (name, kernel) in [
                    ("gemm", by_gemm as unsafe fn(_, _, _, _, _)),
                    ("matrixmultiply", by_matrixmultiply),
                ] {
                    let mut c = start.clone();
                    // SAFETY: the operands hold [m, k], [k, n] and [m, n] values.
                    unsafe { kernel(lhs, rhs, c.as_mut_ptr(), (m, k, n), beta) };
                    for (got, want) in c.iter().zip(&expected) {
                        assert!(
                            (*got as f64 - want).abs() <= 1e-4 * (1.0 + want.abs()),
                            "{name} {m}×{k}×{n} transposed {transposed} accumulate {accumulate}: {got} against {want}"
                        );
                    }
                }
            }
        }
    }
}

#[cfg(test)]
pub mod test_tensors {
    use burn::tensor::{Device, Tensor, TensorData};
    use rand::{Rng, SeedableRng};

    /// A tensor of uniform values in [−1, 1) drawn from `seed`.
    pub fn random<const D: usize>(shape: [usize; D], seed: u64, device: &Device) -> Tensor<D> {
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n = shape.iter().product();
        let values: Vec<f32> = (0..n).map(|_| r.gen_range(-1.0..1.0)).collect();
        Tensor::from_data(TensorData::new(values, shape), device)
    }

    pub fn vector<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    /// [`assert_fused_equals_composed`] for each of several results (output, gradients),
    /// `names[i]` naming result i in the message after `what`.
    pub fn assert_all_fused_equal(
        names: &[&str],
        fused: &[Vec<f32>],
        composed: &[Vec<f32>],
        what: &str,
    ) {
        assert_eq!(fused.len(), composed.len(), "{what}");
        assert!(
            names.len() >= fused.len(),
            "{what}: a result without a name"
        );
        for (name, (a, b)) in names.iter().zip(fused.iter().zip(composed)) {
            assert_fused_equals_composed(a, b, &format!("{what} {name}"));
        }
    }

    /// Asserts that the fused operation's values equal the composition's within 1e-4
    /// (relative above 1), `what` naming the case.
    pub fn assert_fused_equals_composed(fused: &[f32], composed: &[f32], what: &str) {
        assert_eq!(fused.len(), composed.len(), "{what}");
        for (i, (x, y)) in fused.iter().zip(composed).enumerate() {
            assert!(
                (x - y).abs() <= 1e-4 * (1.0 + y.abs()),
                "{what}[{i}]: fused {x}, composed {y}"
            );
        }
    }
}

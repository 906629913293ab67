//! What ccl's own flex operations share ([`super::norm`]'s fused BatchNorm,
//! [`super::pointwise`]'s 1×1 convolution, [`super::sparse::fused`]'s sparse convolution and
//! NetVLAD's [`super::channel_softmax`] and [`super::weighted_sum`]):
//! the switch that sends them back to Burn's composition, the test of whether a tensor may
//! take them, raw f32 buffers, and a strided GEMM (`matrixmultiply`, whose kernel is chosen at
//! run time: AVX-512 where the CPU has it, which flex's own matmul does not use by default),
//! also into fresh buffers that are not zeroed first.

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

/// c = a · b into `c`'s m · n values, which need not be initialised: matrixmultiply writes
/// every value of C and reads none when β = 0.
fn gemm_fresh(a: Matrix, b: Matrix, c: &mut [MaybeUninit<f32>], (m, k, n): (usize, usize, usize)) {
    // SAFETY: `c` has room for `c.len()` values, and β = 0 reads none of them.
    unsafe { sgemm(a, b, (c.as_mut_ptr().cast(), c.len()), (m, k, n), 0.0) }
}

/// C ← a · b + β C through matrixmultiply, C the `c_len` values from `c`.
///
/// # Safety
/// `c` addresses `c_len` values, initialised unless β = 0.
unsafe fn sgemm(
    a: Matrix,
    b: Matrix,
    (c, c_len): (*mut f32, usize),
    (m, k, n): (usize, usize, usize),
    beta: f32,
) {
    assert!(a.holds(m, k) && b.holds(k, n) && c_len >= m * n);
    // SAFETY: the assert bounds every element the three matrices address.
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
        );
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

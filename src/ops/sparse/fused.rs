//! The sparse convolution as one flex operation, forward and backward.
//!
//! Composed from Burn's ops ([`super::conv`]), a convolution gathers every pair's input row
//! into one large tensor, multiplies, and index-adds the products into a copy of the output;
//! its backward allocates a gradient the size of the whole gather. Here the pairs of one
//! offset are cut into blocks that stay in cache, and each block's products go straight into
//! the output rows: read from the rows where they lie when the offset's weight fits in L1
//! ([`super::pair_products`]), else gathered into a buffer and multiplied there. The output
//! rows are cut into parts ([`super::row_parts`]) and one task per part runs every offset for
//! its own rows, so tasks write disjoint rows without locks and each row sums its offsets in
//! offset order. The backward runs the same loop with input and output swapped (input
//! gradient) and sums gathered products per offset (weight gradient). The centre offset of a
//! stride-1 map pairs every row with itself: its products are plain matmuls, with no gather or
//! scatter. Other backends and dtypes take the composition; both give the same numbers (tests
//! below and the dense-convolution oracle in `tests/sparse.rs`).

use super::kernel_map::Pairs;
use super::pair_products::{add_pair_products, padded, padded_width};
use crate::ops::flex_op::{self, contiguous, dims, gemm, owned, transposed, values, Matrix};
use crate::profile;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Autodiff, Backend, Flex};
use burn::tensor::{Shape, Tensor};
use rayon::prelude::*;
use std::sync::Arc;

/// Pairs per block: a block's gathered rows and products stay in the core's caches (128
/// trained minkloc3d-small 1.14× and logg3d-small 1.06× faster than 256, whose blocks of
/// 64-wide rows spill out of L1; 1024 was slower still).
const BLOCK: usize = 128;

/// Whether the fused convolution serves these features (f32 on flex, and the switch on).
pub fn serves(features: &Tensor<2>) -> bool {
    flex_op::serves(features)
}

/// out[o] = Σ_δ features[o + δ] · weight[δ] over `pairs`; `weight`: [k³, C_in, C_out].
pub fn convolve(features: Tensor<2>, weight: Tensor<3>, pairs: &Arc<Pairs>) -> Tensor<2> {
    Tensor::from_dispatch(<burn::backend::Dispatch as SparseConvOps>::sparse_convolve(
        features.into_dispatch(),
        weight.into_dispatch(),
        pairs.clone(),
    ))
}

/// The fused convolution. Only flex implements it (and autodiff over flex); other backends
/// take the composition in [`super::conv`].
#[backend_extension(Flex, Autodiff)]
pub trait SparseConvOps: Backend {
    /// Output rows [M_out, C_out] from features [M_in, C_in] and weight [k³, C_in, C_out].
    fn sparse_convolve(
        features: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        pairs: Arc<Pairs>,
    ) -> FloatTensor<Self>;

    /// The gradient of the features, [M_in, C_in], from the output's `grad`.
    fn sparse_convolve_features_grad(
        weight: FloatTensor<Self>,
        pairs: Arc<Pairs>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self>;

    /// The gradient of the weight, [k³, C_in, C_out], from the output's `grad`.
    fn sparse_convolve_weight_grad(
        features: FloatTensor<Self>,
        pairs: Arc<Pairs>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
}

/// Rows of a buffer that parallel blocks write, each block rows no other block touches.
#[derive(Clone, Copy)]
struct SharedRows(*mut f32);

// SAFETY: tasks write disjoint rows (see `add_products`).
unsafe impl Send for SharedRows {}
unsafe impl Sync for SharedRows {}

impl SharedRows {
    /// Row `r` of `width` values.
    ///
    /// # Safety
    /// The row lies inside the buffer, which outlives `'a`, and no one else reads or writes
    /// it meanwhile.
    unsafe fn row<'a>(self, r: usize, width: usize) -> &'a mut [f32] {
        std::slice::from_raw_parts_mut(self.0.add(r * width), width)
    }
}

/// Rows ahead of the copy whose cache lines [`gather`] asks for: a row's address is known
/// long before the copy needs it, where the hardware prefetcher cannot guess an indirect one.
const GATHER_AHEAD: usize = 8;

/// Gathers `rows` of `src` ([_, width], row-major) into `buffer`.
fn gather(src: &[f32], width: usize, rows: &[i64], buffer: &mut Vec<f32>) {
    buffer.clear();
    buffer.reserve(rows.len() * width);
    for (j, &r) in rows.iter().enumerate() {
        if let Some(&ahead) = rows.get(j + GATHER_AHEAD) {
            prefetch_row(
                src.as_ptr().wrapping_add(ahead as usize * width),
                width,
                Level::L1,
            );
        }
        let start = r as usize * width;
        buffer.extend_from_slice(&src[start..start + width]);
    }
}

/// The cache a [`prefetch_row`] fills.
#[derive(Clone, Copy)]
enum Level {
    L1,
    L2,
}

/// Asks the CPU to bring the `width` values from `row` on into the cache `level`: a hint
/// that reads and changes no value, faults on no address, and does nothing off x86-64.
#[inline(always)]
fn prefetch_row(row: *const f32, width: usize, level: Level) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0, _MM_HINT_T1};
        /// f32 values per 64-byte cache line.
        const LINE: usize = 16;
        // Every line the row touches: one per LINE values, and the line of its last value,
        // which an unaligned row reaches past the last step.
        let lines = (0..width).step_by(LINE).chain(width.checked_sub(1));
        for at in lines {
            let address = row.wrapping_add(at).cast::<i8>();
            // SAFETY: a prefetch dereferences nothing.
            unsafe {
                match level {
                    Level::L1 => _mm_prefetch::<_MM_HINT_T0>(address),
                    Level::L2 => _mm_prefetch::<_MM_HINT_T1>(address),
                }
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (row, width, level);
}

/// Values of an offset's padded weight that [`add_pair_products`] takes: up to 16 KB, which
/// stays in a core's L1 cache beside the rows the pairs read (64 × 64, but not LoGG3D-Net's
/// 163 × 163 or MinkLoc3D's 64 × 256, which the product's own blocking serves better).
const DIRECT_WEIGHT: usize = 4096;

/// How an offset's products are made.
#[derive(Clone, Copy)]
enum Products<'w> {
    /// Each pair's rows read where they lie ([`add_pair_products`]), from the weight as
    /// [`padded`] gives it.
    Direct(&'w [f32]),
    /// Each block's rows gathered into a buffer, multiplied by the weight and added from a
    /// second buffer.
    Gathered(Matrix<'w>),
}

/// What [`add_products`] reuses from block to block on one thread.
#[derive(Default)]
struct Buffers<'a> {
    gathered: Vec<f32>,
    products: Vec<f32>,
    rows: Vec<&'a mut [f32]>,
}

/// dst[to[j]] += src[from[j]] · W for every j, W [src width, dst width], in blocks of
/// [`BLOCK`] pairs on the calling thread.
///
/// # Safety
/// Every row of `to` lies inside `dst`, no row appears twice in `to`, and no other thread
/// reads or writes those rows meanwhile.
unsafe fn add_products<'a>(
    (src, src_width): (&[f32], usize),
    (dst, dst_width): (SharedRows, usize),
    (from, to): (&[i64], &[i64]),
    weight: Products,
    buffers: &mut Buffers<'a>,
) {
    for (from, to) in from.chunks(BLOCK).zip(to.chunks(BLOCK)) {
        // The destination rows arrive in the L2 cache while the products before them run
        // (scattered rows, each a cache miss when first touched).
        for &r in to {
            prefetch_row(
                dst.0.wrapping_add(r as usize * dst_width),
                dst_width,
                Level::L2,
            );
        }
        match weight {
            Products::Direct(w) => {
                for &r in from {
                    let row = src.as_ptr().wrapping_add(r as usize * src_width);
                    prefetch_row(row, src_width, Level::L2);
                }
                let rows = &mut buffers.rows;
                // SAFETY: the caller's promise for the rows of `to`, each taken once, and
                // let go of before the next block takes its own.
                rows.extend(
                    to.iter()
                        .map(|&r| unsafe { dst.row(r as usize, dst_width) }),
                );
                add_pair_products(src, src_width, from, w, dst_width, rows);
                rows.clear();
            }
            Products::Gathered(matrix) => {
                let (gathered, products) = (&mut buffers.gathered, &mut buffers.products);
                gather(src, src_width, from, gathered);
                products.resize(from.len() * dst_width, 0.0);
                let a = Matrix::row_major(gathered, src_width);
                let shape = (from.len(), src_width, dst_width);
                gemm(a, matrix, products, shape, false);
                for (&r, p) in to.iter().zip(products.chunks_exact(dst_width)) {
                    // SAFETY: the caller's promise for the rows of `to`.
                    let row = unsafe { dst.row(r as usize, dst_width) };
                    row.iter_mut().zip(p).for_each(|(d, &v)| *d += v);
                }
            }
        }
    }
}

/// Rows per part of [`whole_rows_product`]: parts for both cores in a 1×1 convolution's
/// gradient, each long enough to amortise packing.
const PART_ROWS: usize = 2048;

/// out = xᵀ · g over all rows ([C_in, M] · [M, C_out]), the rows cut into parts of
/// [`PART_ROWS`] whose products run in parallel and are summed in part order, so that the sum
/// does not depend on how threads split the work. As one product it ran on one thread: all of
/// a 1×1 convolution's weight gradient, most of a stride-1 convolution's.
fn whole_rows_product((xs, cin): (&[f32], usize), (gs, cout): (&[f32], usize), out: &mut [f32]) {
    let parts: Vec<Vec<f32>> = xs
        .par_chunks(PART_ROWS * cin)
        .zip(gs.par_chunks(PART_ROWS * cout))
        .map(|(x, g)| {
            let mut part = vec![0.0; cin * cout];
            let (a, b) = (Matrix::row_major(x, cin).t(), Matrix::row_major(g, cout));
            gemm(a, b, &mut part, (cin, x.len() / cin, cout), false);
            part
        })
        .collect();
    out.fill(0.0);
    for part in &parts {
        out.iter_mut().zip(part).for_each(|(o, &v)| *o += v);
    }
}

/// The weight of offset `k` as [C_in, C_out], or as its transpose [C_out, C_in].
fn offset_matrix(
    weight: &[f32],
    k: usize,
    (cin, cout): (usize, usize),
    transposed: bool,
) -> Matrix<'_> {
    let matrix = Matrix::row_major(&weight[k * cin * cout..(k + 1) * cin * cout], cout);
    if transposed {
        matrix.t()
    } else {
        matrix
    }
}

/// Every offset's products added into fresh rows: forward, out[o] += x[i] · W_δ over the
/// pairs (i, o); backward (the features' gradient), dx[i] += g[o] · W_δᵀ.
fn add_all_offsets(
    src: FlexTensor,
    weight: FlexTensor,
    pairs: &Pairs,
    backward: bool,
) -> FlexTensor {
    let (src, w) = (contiguous(src), contiguous(weight));
    let [_, cin, cout] = dims(&w)[..] else {
        unreachable!("a convolution weight is [k³, C_in, C_out]")
    };
    let (rows, src_width, dst_width) = if backward {
        (pairs.in_len, cout, cin)
    } else {
        (pairs.out_len, cin, cout)
    };
    let matrix = |k| offset_matrix(values(&w), k, (cin, cout), backward);
    // Each offset's weight as [src width, dst width] (the backward's transposed), padded,
    // where the direct products take it.
    let direct = src_width * padded_width(dst_width) <= DIRECT_WEIGHT;
    let weights: Vec<f32> = match direct {
        false => vec![],
        true => values(&w)
            .chunks_exact(cin * cout)
            .flat_map(|wk| match backward {
                false => padded(wk, cout),
                true => padded(&transposed(wk, cin, cout), cin),
            })
            .collect(),
    };
    let per_offset = weights.len() / pairs.offsets.len().max(1);
    let products = |k: usize| match direct {
        true => Products::Direct(&weights[k * per_offset..(k + 1) * per_offset]),
        false => Products::Gathered(matrix(k)),
    };
    // The identity offset writes every row first, so the buffer needs no zeroing.
    let mut dst = match pairs.identity {
        Some(k) => flex_op::products_by_rows(values(&src), matrix(k), (rows, src_width, dst_width)),
        None => vec![0.0; rows * dst_width],
    };
    // One task per part of the destination rows, each running every other offset for its
    // own rows, offsets in order.
    let parts = pairs.row_parts(backward);
    let rows_of = SharedRows(dst.as_mut_ptr());
    (0..parts.parts)
        .into_par_iter()
        .for_each_init(Buffers::default, |buffers, p| {
            for (k, grouped) in parts.offsets.iter().enumerate() {
                let (from, to) = grouped.part(p);
                // SAFETY: `RowParts` checked that every row of `to` lies below `rows`, and part
                // p's rows belong to part p alone; an offset pairs each row once.
                unsafe {
                    add_products(
                        (values(&src), src_width),
                        (rows_of, dst_width),
                        (from, to),
                        products(k),
                        buffers,
                    )
                };
            }
        });
    owned(dst, Shape::new([rows, dst_width]))
}

impl SparseConvOps for Flex {
    fn sparse_convolve(features: FlexTensor, weight: FlexTensor, pairs: Arc<Pairs>) -> FlexTensor {
        add_all_offsets(features, weight, &pairs, false)
    }

    fn sparse_convolve_features_grad(
        weight: FlexTensor,
        pairs: Arc<Pairs>,
        grad: FlexTensor,
    ) -> FlexTensor {
        let [_, cin, cout] = dims(&weight)[..] else {
            unreachable!("a convolution's weight is [k³, C_in, C_out]")
        };
        profile::product(pairs.count(), cout, cin);
        add_all_offsets(grad, weight, &pairs, true)
    }

    fn sparse_convolve_weight_grad(
        features: FlexTensor,
        pairs: Arc<Pairs>,
        grad: FlexTensor,
    ) -> FlexTensor {
        let (x, g) = (contiguous(features), contiguous(grad));
        let (cin, cout) = (dims(&x)[1], dims(&g)[1]);
        profile::product(cin, pairs.count(), cout);
        let (xs, gs) = (values(&x), values(&g));
        let mut weight_grad = vec![0.0; pairs.offsets.len() * cin * cout];
        weight_grad
            .par_chunks_mut(cin * cout)
            .zip(&pairs.offsets)
            .enumerate()
            .for_each(|(k, (w_grad, (input, output)))| {
                if pairs.identity == Some(k) {
                    // Every row pairs with itself: w_grad = xᵀ · g over the whole buffers.
                    whole_rows_product((xs, cin), (gs, cout), w_grad);
                    return;
                }
                let (mut gathered, mut gathered_grad) = (Vec::new(), Vec::new());
                for (input, output) in input.chunks(8 * BLOCK).zip(output.chunks(8 * BLOCK)) {
                    gather(xs, cin, input, &mut gathered);
                    gather(gs, cout, output, &mut gathered_grad);
                    // w_grad += gatheredᵀ · gathered_grad: [C_in, n] · [n, C_out].
                    let a = Matrix::row_major(&gathered, cin).t();
                    let b = Matrix::row_major(&gathered_grad, cout);
                    gemm(a, b, w_grad, (cin, input.len(), cout), true);
                }
            });
        owned(weight_grad, Shape::new([pairs.offsets.len(), cin, cout]))
    }
}

#[derive(Debug)]
struct SparseConvBackward;

impl<B: SparseConvOps> Backward<B, 2> for SparseConvBackward {
    /// Features, weight, pairs.
    type State = (FloatTensor<B>, FloatTensor<B>, Arc<Pairs>);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_features, node_weight] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (features, weight, pairs) = ops.state;
        let [_, input_gradient, weight_gradient] = pairs.names();
        if let Some(node) = node_weight {
            let value = profile::operation(weight_gradient, || {
                B::sparse_convolve_weight_grad(features, pairs.clone(), grad.clone())
            });
            grads.register::<B>(node.id, value);
        }
        if let Some(node) = node_features {
            let value = profile::operation(input_gradient, || {
                B::sparse_convolve_features_grad(weight, pairs, grad)
            });
            grads.register::<B>(node.id, value);
        }
    }
}

impl<B: SparseConvOps, C: CheckpointStrategy> SparseConvOps for Autodiff<B, C> {
    fn sparse_convolve(
        features: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        pairs: Arc<Pairs>,
    ) -> FloatTensor<Self> {
        let (pf, pw) = (features.primitive().clone(), weight.primitive().clone());
        let out = B::sparse_convolve(pf.clone(), pw.clone(), pairs.clone());
        match SparseConvBackward
            .prepare::<C>([features.node(), weight.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => prep.finish((pf, pw, pairs), out),
            OpsKind::UnTracked(prep) => prep.finish(out),
        }
    }

    fn sparse_convolve_features_grad(
        _weight: FloatTensor<Self>,
        _pairs: Arc<Pairs>,
        _grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        unreachable!("the backward of the fused sparse convolution is not differentiated again")
    }

    fn sparse_convolve_weight_grad(
        _features: FloatTensor<Self>,
        _pairs: Arc<Pairs>,
        _grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        unreachable!("the backward of the fused sparse convolution is not differentiated again")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::flex_op::test_tensors::{assert_all_fused_equal, random, vector};
    use crate::ops::sparse::conv::composed;
    use crate::ops::sparse::kernel_map::MapKind;
    use crate::ops::sparse::{from_coords, Coord};
    use burn::tensor::Device;
    use rand::{Rng, SeedableRng};

    /// Two clouds of random voxels in a 24³ grid: some 8,000 voxels, so an offset's pairs
    /// fill several blocks.
    fn coords(seed: u64) -> Vec<Coord> {
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut out = vec![];
        for b in 0..2 {
            for x in 0..24 {
                for y in 0..24 {
                    for z in 0..24 {
                        if r.gen_bool(0.3) {
                            out.push([b, x, y, z]);
                        }
                    }
                }
            }
        }
        out
    }

    /// Output, feature gradient and weight gradient of Σ conv(x, w) · r through the map of
    /// (`kernel`, `kind`) between `widths` (in, out), by the fused operation or the
    /// composition; a gradient not asked for (`want`: features, weight) comes back empty.
    fn run(
        (kernel, kind): (usize, MapKind),
        (cin, cout): (usize, usize),
        fuse: bool,
        want: (bool, bool),
    ) -> [Vec<f32>; 3] {
        let train = Device::flex().autodiff();
        let coords = coords(kernel as u64);
        let probe = from_coords(coords.clone(), 2, Tensor::zeros([coords.len(), 1], &train));
        let (map, rows) = match kind {
            MapKind::Up => {
                let map = probe.context.map(2, kernel, MapKind::Up);
                let rows = probe.context.level(2).len();
                (map, rows)
            }
            _ => (probe.context.map(1, kernel, kind), coords.len()),
        };
        // Stride-1 maps take the identity offset's path (no gather, no scatter), the others
        // gather every offset.
        assert_eq!(map.pairs.identity.is_some(), kind == MapKind::Same);
        let x = random([rows, cin], 1, &train);
        let x = if want.0 { x.require_grad() } else { x };
        let w = random([kernel.pow(3), cin, cout], 2, &train);
        let w = if want.1 { w.require_grad() } else { w };
        let out = if fuse {
            convolve(x.clone(), w.clone(), &map.pairs)
        } else {
            composed(x.clone(), w.clone(), &map)
        };
        let r = random(out.dims(), 3, &train);
        let grads = (out.clone() * r).sum().backward();
        [
            vector(out.inner()),
            x.grad(&grads).map(vector).unwrap_or_default(),
            w.grad(&grads).map(vector).unwrap_or_default(),
        ]
    }

    const MAPS: [(usize, MapKind); 5] = [
        (3, MapKind::Same),
        (2, MapKind::Same),
        (2, MapKind::Down),
        (3, MapKind::Down),
        (2, MapKind::Up),
    ];

    /// Widths whose weights take the direct products, and wider ones, gathered.
    const WIDTHS: [(usize, usize); 2] = [(5, 7), (70, 66)];

    #[test]
    fn fused_convolution_equals_the_composition_forward_and_backward() {
        let ([narrow, wide], all) = (WIDTHS, (true, true));
        let weight = |(cin, cout): (usize, usize)| cin * padded_width(cout);
        assert!(weight(narrow) <= DIRECT_WEIGHT && weight(wide) > DIRECT_WEIGHT);
        let cases = [(true, false), (false, true), all].map(|want| (narrow, want));
        for map @ (kernel, kind) in MAPS {
            for (widths, want) in cases.into_iter().chain([(wide, all)]) {
                let fused = run(map, widths, true, want);
                let composed = run(map, widths, false, want);
                // Output rows enough for several blocks per offset.
                assert!(
                    fused[0].len() / widths.1 > 8 * BLOCK,
                    "{kind:?} k={kernel}: too small"
                );
                assert_eq!(fused[1].is_empty(), !want.0);
                assert_eq!(fused[2].is_empty(), !want.1);
                let names = ["output", "features grad", "weight grad"];
                let what = format!("{kind:?} k={kernel} {widths:?} {want:?}");
                assert_all_fused_equal(&names, &fused, &composed, &what);
            }
        }
    }

    #[test]
    fn fused_gradients_are_the_same_in_every_run() {
        // Blocks of pairs run on whichever thread is free; the numbers must not depend on
        // which, or a resumed run would not retrace an uninterrupted one.
        for map in MAPS {
            for widths in WIDTHS {
                let first = run(map, widths, true, (true, true));
                for _ in 0..3 {
                    let again = run(map, widths, true, (true, true));
                    assert!(first == again, "{map:?} {widths:?}");
                }
            }
        }
    }

    #[test]
    fn only_f32_flex_features_take_the_fused_convolution() {
        assert!(serves(&Tensor::<2>::zeros([3, 2], &Device::flex())));
        assert!(serves(&Tensor::<2>::zeros(
            [3, 2],
            &Device::flex().autodiff()
        )));
        #[allow(deprecated)]
        let ndarray = Device::ndarray();
        assert!(!serves(&Tensor::<2>::zeros([3, 2], &ndarray)));
    }
}

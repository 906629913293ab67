//! Kernel maps: for each output row and kernel offset δ, the input row whose coordinate is
//! the output's + δ. Built on the CPU, in parallel over the k² columns of offsets that differ
//! in z alone: adding an offset to every output coordinate keeps their keys in order, and a
//! voxel's neighbours along z are neighbours in key order, so one merge of the two sorted key
//! lists finds a whole column's pairs: O(M·k²) sequential reads, never a scan of the dense
//! grid. (A hash lookup per (output, offset) cost about twice as much; the tests keep it as
//! the reference.)

use super::coords::{key_shift, CoordSet};
use super::row_parts::RowParts;
use burn::tensor::{Device, Int, Tensor, TensorData};
use rayon::prelude::*;
use std::sync::{Arc, OnceLock};

/// Which coordinate sets a map connects.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum MapKind {
    /// Stride 1: the output set is the input set (submanifold convolution).
    Same,
    /// Stride 2: outputs at unique(floor(c / 2s) · 2s).
    Down,
    /// Transposed stride 2: the downsampling map with inputs and outputs swapped.
    Up,
}

/// Offsets of a kernel of size `kernel` at tensor stride `stride`, x-major: odd sizes are
/// centred, {−(k−1)/2 … (k−1)/2}·s; even sizes start at zero, {0 … k−1}·s.
pub fn offsets(kernel: usize, stride: i32) -> Vec<[i32; 3]> {
    let k = kernel as i32;
    let start = if kernel % 2 == 1 { -(k - 1) / 2 } else { 0 };
    let axis: Vec<i32> = (start..start + k).map(|v| v * stride).collect();
    let mut out = Vec::with_capacity(kernel.pow(3));
    for &x in &axis {
        for &y in &axis {
            for &z in &axis {
                out.push([x, y, z]);
            }
        }
    }
    out
}

/// The pairs (input row, output row) of a column of offsets that differ in z alone, `zs`
/// (ascending, multiples of the stride): input key = output key + `shift` + z. One merge
/// serves the whole column, since a voxel's neighbours along z lie next to each other in key
/// order. Pairs come in the order of the output keys.
fn merge_column(
    input: &[(u64, u32)],
    output: &[(u64, u32)],
    shift: i64,
    zs: &[i32],
) -> Vec<(Vec<i64>, Vec<i64>)> {
    let mut pairs = vec![(vec![], vec![]); zs.len()];
    let (low, high) = (zs[0] as i64, zs[zs.len() - 1] as i64);
    let mut at = 0;
    for &(k, row) in output {
        let base = k.wrapping_add_signed(shift);
        let first = base.wrapping_add_signed(low);
        while at < input.len() && input[at].0 < first {
            at += 1;
        }
        if at == input.len() {
            break;
        }
        for &(found, hit) in input[at..]
            .iter()
            .take_while(|(found, _)| found.wrapping_sub(base) as i64 <= high)
        {
            if let Ok(z) = zs.binary_search(&((found.wrapping_sub(base) as i64) as i32)) {
                pairs[z].0.push(hit as i64);
                pairs[z].1.push(row as i64);
            }
        }
    }
    pairs
}

/// A convolution's name in `ccl bench --profile`, then its input's gradient's and its
/// weight's.
macro_rules! names {
    ($forward:literal) => {
        [
            $forward,
            concat!($forward, ": input gradient"),
            concat!($forward, ": weight gradient"),
        ]
    };
}

/// [`Pairs::names`] of a product of every row with one matrix (a 1×1 convolution, a linear
/// layer).
pub const ROW_PRODUCT: [&str; 3] = [
    "row product (1×1 convolution, linear)",
    "row product: input gradient",
    "row product: weight gradient",
];

/// Offsets whose pair counts are close, padded to a common length so that one batched
/// matmul serves them all.
pub struct Bucket {
    /// Offset indices, [n].
    pub offsets: Tensor<1, Int>,
    /// Pairs per offset after padding.
    pub rows: usize,
    /// Input rows, [n · rows], offset-major; padding points at `in_len` (a zero row).
    pub input: Tensor<1, Int>,
    /// Output rows aligned with `input`; padding points at `out_len` (a row thrown away).
    pub output: Tensor<1, Int>,
}

/// Every offset's pairs on the host, as the fused flex convolution reads them.
#[derive(Debug)]
pub struct Pairs {
    pub in_len: usize,
    pub out_len: usize,
    /// (input rows, output rows) per offset, aligned. Within one offset no input row and no
    /// output row repeats: a voxel's neighbour at offset δ is one voxel (checked when built).
    pub offsets: Vec<(Vec<i64>, Vec<i64>)>,
    /// The offset that pairs every row with itself, if one does: the centre of a stride-1
    /// map. Its products are one matmul of the whole buffers, with no gather or scatter.
    pub identity: Option<usize>,
    /// The other offsets' pairs grouped by part of the output rows (the forward) and of the
    /// input rows (the features' gradient), each built on first use.
    by_output: OnceLock<RowParts>,
    by_input: OnceLock<RowParts>,
}

impl Pairs {
    /// # Panics
    /// When a row lies outside its side or repeats within one offset.
    pub fn new(in_len: usize, out_len: usize, offsets: Vec<(Vec<i64>, Vec<i64>)>) -> Pairs {
        assert!(
            one_to_one(&offsets, 0, in_len) && one_to_one(&offsets, 1, out_len),
            "a kernel map repeats a row within one offset"
        );
        let identity = offsets
            .iter()
            .position(|(i, o)| in_len == out_len && i.len() == in_len && i == o);
        Pairs {
            in_len,
            out_len,
            offsets,
            identity,
            by_output: OnceLock::new(),
            by_input: OnceLock::new(),
        }
    }

    /// What `ccl bench --profile` calls this map's convolution, its input's gradient and its
    /// weight's, from the map's shape: the kernel's volume, and whether rows are lost
    /// (stride 2) or gained (transposed).
    pub fn names(&self) -> [&'static str; 3] {
        match (self.offsets.len(), self.in_len.cmp(&self.out_len)) {
            (1, _) => ROW_PRODUCT,
            (8, std::cmp::Ordering::Less) => names!("sparse transposed convolution 2³"),
            (8, _) => names!("sparse convolution 2³ stride 2"),
            (27, _) => names!("sparse convolution 3³"),
            (125, _) => names!("sparse convolution 5³"),
            _ => names!("sparse convolution"),
        }
    }

    /// Number of (input, output, offset) pairs: the rows of the convolution's products.
    pub fn count(&self) -> usize {
        self.offsets.iter().map(|(i, _)| i.len()).sum()
    }

    /// The map of a 1×1 convolution over `len` rows: one offset, every row paired with itself.
    pub fn identity(len: usize) -> Pairs {
        let rows: Vec<i64> = (0..len as i64).collect();
        Pairs {
            in_len: len,
            out_len: len,
            offsets: vec![(rows.clone(), rows)],
            identity: Some(0),
            by_output: OnceLock::new(),
            by_input: OnceLock::new(),
        }
    }

    /// The pairs of every offset but the identity grouped by part of the rows they write:
    /// the input rows when `into_input` (the features' gradient), else the output rows.
    pub fn row_parts(&self, into_input: bool) -> &RowParts {
        let (cell, rows) = match into_input {
            true => (&self.by_input, self.in_len),
            false => (&self.by_output, self.out_len),
        };
        cell.get_or_init(|| {
            let pairs: Vec<(&[i64], &[i64])> = self
                .offsets
                .iter()
                .map(|(i, o)| match into_input {
                    true => (&o[..], &i[..]),
                    false => (&i[..], &o[..]),
                })
                .collect();
            RowParts::new(&pairs, rows, |k| self.identity == Some(k))
        })
    }
}

/// Whether every row of every offset's `side` lies below `len` and appears once.
fn one_to_one(offsets: &[(Vec<i64>, Vec<i64>)], side: usize, len: usize) -> bool {
    let mut seen = vec![usize::MAX; len];
    offsets.iter().enumerate().all(|(k, pair)| {
        let rows = if side == 0 { &pair.0 } else { &pair.1 };
        rows.iter().all(|&r| {
            let fresh = (r as usize) < len && seen[r as usize] != k;
            if fresh {
                seen[r as usize] = k;
            }
            fresh
        })
    })
}

/// The pairs (input row, output row) of every kernel offset δ, input coordinate = output
/// coordinate + δ, grouped into [`Bucket`]s.
pub struct KernelMap {
    pub kernel: usize,
    /// The pairs, with the input and output row counts.
    pub pairs: Arc<Pairs>,
    device: Device,
    buckets: OnceLock<Vec<Bucket>>,
}

/// An offset joins the open bucket while its pair count is at least this share of the
/// bucket's largest, so padding wastes at most a third of a bucket.
const BUCKET_SHARE: f64 = 2.0 / 3.0;

impl KernelMap {
    /// The map from `input` to `output` coordinates for a kernel of size `kernel` at the
    /// input's stride.
    ///
    /// A set's map to itself with a centred (odd) kernel is symmetric: offset −δ pairs the
    /// rows that δ pairs, inputs and outputs swapped. Only the columns up to the centre are
    /// merged; the others are those mirrored, already in order of their output keys (a
    /// constant shift keeps keys in order).
    pub fn build(input: &CoordSet, output: &CoordSet, kernel: usize, device: &Device) -> KernelMap {
        // Offsets are x-major: each run of `kernel` shares (x, y) and steps through z, and
        // offset K − 1 − k of a centred kernel is offset k negated.
        let all = offsets(kernel, input.stride);
        let zs: Vec<i32> = all[..kernel].iter().map(|d| d[2]).collect();
        let symmetric = std::ptr::eq(input, output) && kernel % 2 == 1;
        let columns = match symmetric {
            true => kernel * kernel / 2 + 1,
            false => kernel * kernel,
        };
        let mut host: Vec<_> = all[..columns * kernel]
            .par_chunks(kernel)
            .flat_map_iter(|column| {
                let shift = key_shift([column[0][0], column[0][1], 0]);
                merge_column(&input.sorted, &output.sorted, shift, &zs)
            })
            .collect();
        let mirrored: Vec<_> = host[..all.len() - host.len()]
            .iter()
            .rev()
            .map(|(i, o)| (o.clone(), i.clone()))
            .collect();
        host.extend(mirrored);
        KernelMap::from_pairs(kernel, input.len(), output.len(), host, device)
    }

    /// The map of a 2³ stride-2 convolution from `input` to `output = input.downsample()`,
    /// without a merge: each input row lies in one output cell, at the offset its position in
    /// the cell gives. Walking the inputs in key order leaves each offset's pairs in the order
    /// of their output keys, as [`KernelMap::build`] leaves them.
    pub fn down(input: &CoordSet, output: &CoordSet, device: &Device) -> KernelMap {
        assert_eq!(
            output.cell_of_finer.len(),
            input.len(),
            "the output is the input's downsampling"
        );
        let s = input.stride;
        let mut host = vec![(vec![], vec![]); 8];
        for &(_, row) in &input.sorted {
            let (c, cell) = (
                input.coords[row as usize],
                output.cell_of_finer[row as usize],
            );
            let o = output.coords[cell as usize];
            // Offsets are x-major over {0, s}: (x, y, z) → 4x + 2y + z.
            let k = (1..4).fold(0, |k, a| 2 * k + ((c[a] - o[a]) / s) as usize);
            host[k].0.push(row as i64);
            host[k].1.push(cell as i64);
        }
        KernelMap::from_pairs(2, input.len(), output.len(), host, device)
    }

    fn from_pairs(
        kernel: usize,
        in_len: usize,
        out_len: usize,
        host: Vec<(Vec<i64>, Vec<i64>)>,
        device: &Device,
    ) -> KernelMap {
        KernelMap::new(kernel, Arc::new(Pairs::new(in_len, out_len, host)), device)
    }

    /// A map of `kernel` over `pairs` on `device` (its buckets built there when asked for).
    pub fn new(kernel: usize, pairs: Arc<Pairs>, device: &Device) -> KernelMap {
        KernelMap {
            kernel,
            pairs,
            device: device.clone(),
            buckets: OnceLock::new(),
        }
    }

    /// The buckets, built on first use (the fused flex convolution reads [`Pairs`] instead).
    pub fn buckets(&self) -> &[Bucket] {
        self.buckets.get_or_init(|| self.build_buckets())
    }

    fn build_buckets(&self) -> Vec<Bucket> {
        let Pairs {
            in_len,
            out_len,
            offsets: host,
            ..
        } = &*self.pairs;
        let (in_len, out_len) = (*in_len, *out_len);
        let mut order: Vec<usize> = (0..host.len()).filter(|&k| !host[k].0.is_empty()).collect();
        order.sort_by_key(|&k| std::cmp::Reverse(host[k].0.len()));
        let ints = |v: Vec<i64>| {
            let n = v.len();
            Tensor::<1, Int>::from_data(TensorData::new(v, [n]), &self.device)
        };
        let mut buckets = vec![];
        let mut rest = order.as_slice();
        while let Some(&first) = rest.first() {
            let rows = host[first].0.len();
            let n = rest
                .iter()
                .take_while(|&&k| host[k].0.len() as f64 >= BUCKET_SHARE * rows as f64)
                .count();
            let (members, tail) = rest.split_at(n);
            let (mut input, mut output) = (vec![], vec![]);
            for &k in members {
                let (i, o) = &host[k];
                input.extend(
                    i.iter()
                        .copied()
                        .chain(std::iter::repeat(in_len as i64))
                        .take(rows),
                );
                output.extend(
                    o.iter()
                        .copied()
                        .chain(std::iter::repeat(out_len as i64))
                        .take(rows),
                );
            }
            buckets.push(Bucket {
                offsets: ints(members.iter().map(|&k| k as i64).collect()),
                rows,
                input: ints(input),
                output: ints(output),
            });
            rest = tail;
        }
        buckets
    }

    /// The same pairs with inputs and outputs swapped (for the transposed convolution).
    pub fn transposed(&self) -> KernelMap {
        let host = self
            .pairs
            .offsets
            .iter()
            .map(|(i, o)| (o.clone(), i.clone()))
            .collect();
        let Pairs {
            in_len, out_len, ..
        } = *self.pairs;
        KernelMap::from_pairs(self.kernel, out_len, in_len, host, &self.device)
    }

    /// Number of (input, output, offset) pairs.
    pub fn pairs(&self) -> usize {
        self.pairs.count()
    }

    /// Rows the buckets hold, padding included.
    pub fn padded_pairs(&self) -> usize {
        self.buckets()
            .iter()
            .map(|b| b.rows * b.offsets.dims()[0])
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::sparse::coords::{key, Coord};
    use rand::{Rng, SeedableRng};
    use std::collections::{HashMap, HashSet};

    /// Random voxels of two clouds, negative coordinates included, at multiples of `stride`.
    fn coord_set(stride: i32, seed: u64) -> CoordSet {
        let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut seen = HashSet::new();
        let coords: Vec<Coord> = (0..3000)
            .map(|_| {
                let b = r.gen_range(0..2);
                let mut axis = || r.gen_range(-12..12) * stride;
                [b, axis(), axis(), axis()]
            })
            .filter(|c| seen.insert(*c))
            .collect();
        CoordSet::new(stride, coords)
    }

    /// The pairs by a hash lookup per (output, offset), as a set per offset.
    fn looked_up(input: &CoordSet, output: &CoordSet, kernel: usize) -> Vec<HashSet<(i64, i64)>> {
        let index: HashMap<u64, usize> = input
            .coords
            .iter()
            .enumerate()
            .map(|(i, &c)| (key(c), i))
            .collect();
        offsets(kernel, input.stride)
            .into_iter()
            .map(|d| {
                output
                    .coords
                    .iter()
                    .enumerate()
                    .filter_map(|(o, c)| {
                        let k = key([c[0], c[1] + d[0], c[2] + d[1], c[3] + d[2]]);
                        index.get(&k).map(|&i| (i as i64, o as i64))
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn merged_maps_equal_a_lookup_per_output_and_offset() {
        for (stride, kernel, down) in [
            (1, 3, false),
            (2, 2, false),
            (4, 5, false),
            (1, 2, true),
            (2, 3, true),
        ] {
            let input = coord_set(stride, stride as u64 + kernel as u64);
            let output = if down {
                input.downsample()
            } else {
                coord_set(stride, 7)
            };
            let device = burn::tensor::Device::flex();
            let map = KernelMap::build(&input, &output, kernel, &device);
            if down && kernel == 2 {
                // The direct map of a stride-2 kernel is the merged one, pair for pair.
                let direct = KernelMap::down(&input, &output, &device);
                assert_eq!(direct.pairs.offsets, map.pairs.offsets, "stride {stride}");
            }
            let expected = looked_up(&input, &output, kernel);
            assert!(expected.iter().map(HashSet::len).sum::<usize>() > 1000);
            for (k, ((i, o), want)) in map.pairs.offsets.iter().zip(&expected).enumerate() {
                let got: HashSet<(i64, i64)> = i.iter().copied().zip(o.iter().copied()).collect();
                assert_eq!(got.len(), i.len(), "offset {k}: a repeated pair");
                assert_eq!(&got, want, "stride {stride}, kernel {kernel}, offset {k}");
            }
        }
    }

    #[test]
    fn a_sets_map_to_itself_mirrors_its_first_half_exactly() {
        for (stride, kernel) in [(1, 3), (2, 3), (1, 5)] {
            let input = coord_set(stride, 11 + kernel as u64);
            // An equal set that is not the same one is merged column by column.
            let copy = CoordSet::new(stride, input.coords.clone());
            let device = burn::tensor::Device::flex();
            let mirrored = KernelMap::build(&input, &input, kernel, &device);
            let merged = KernelMap::build(&input, &copy, kernel, &device);
            assert_eq!(
                mirrored.pairs.offsets, merged.pairs.offsets,
                "kernel {kernel}"
            );
            assert!(mirrored.pairs() > 1000);
        }
    }

    #[test]
    fn the_identity_offset_is_the_centre_of_a_stride_1_map_and_only_that() {
        let input = coord_set(2, 3);
        let device = burn::tensor::Device::flex();
        let centre = offsets(3, 2).iter().position(|d| *d == [0, 0, 0]);
        assert_eq!(
            KernelMap::build(&input, &input, 3, &device).pairs.identity,
            centre
        );
        // Even kernels start at offset 0, which pairs every row with itself too.
        assert_eq!(
            KernelMap::build(&input, &input, 2, &device).pairs.identity,
            Some(0)
        );
        let down = input.downsample();
        assert_eq!(
            KernelMap::build(&input, &down, 2, &device).pairs.identity,
            None
        );
        assert_eq!(
            KernelMap::build(&input, &coord_set(2, 7), 3, &device)
                .pairs
                .identity,
            None
        );
        // Rows paired with themselves but not all of them: no identity.
        let partial = Pairs::new(3, 3, vec![(vec![0, 1], vec![0, 1])]);
        assert_eq!(partial.identity, None);
        let whole = Pairs::new(
            3,
            3,
            vec![(vec![0, 1], vec![1, 0]), (vec![2, 0, 1], vec![2, 0, 1])],
        );
        assert_eq!(whole.identity, Some(1));
    }

    #[test]
    #[should_panic(expected = "repeats a row")]
    fn a_map_that_repeats_a_row_within_an_offset_is_refused() {
        let pairs = vec![(vec![0, 0], vec![0, 1])];
        KernelMap::from_pairs(2, 2, 2, pairs, &burn::tensor::Device::flex());
    }
}

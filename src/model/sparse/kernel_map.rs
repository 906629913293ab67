//! Kernel maps: for each output row and kernel offset δ, the input row whose coordinate is
//! the output's + δ. Built on the CPU with a hash lookup per (output, offset), in parallel
//! over outputs: O(M·k³), never a scan of the dense grid.

use super::tensor::{key, CoordSet};
use burn::tensor::{Device, Int, Tensor, TensorData};
use rayon::prelude::*;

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

/// The pairs (input row, output row) of every kernel offset δ, input coordinate = output
/// coordinate + δ, grouped into [`Bucket`]s.
pub struct KernelMap {
    pub kernel: usize,
    pub in_len: usize,
    pub out_len: usize,
    pub buckets: Vec<Bucket>,
    /// (input rows, output rows) per offset, for the transpose.
    host: Vec<(Vec<i64>, Vec<i64>)>,
}

/// An offset joins the open bucket while its pair count is at least this share of the
/// bucket's largest, so padding wastes at most a third of a bucket.
const BUCKET_SHARE: f64 = 2.0 / 3.0;

impl KernelMap {
    /// The map from `input` to `output` coordinates for a kernel of size `kernel` at the
    /// input's stride.
    pub fn build(input: &CoordSet, output: &CoordSet, kernel: usize, device: &Device) -> KernelMap {
        let host = offsets(kernel, input.stride)
            .into_par_iter()
            .map(|d| {
                let (mut i, mut o) = (vec![], vec![]);
                for (row, c) in output.coords.iter().enumerate() {
                    if let Some(&hit) =
                        input
                            .index
                            .get(&key([c[0], c[1] + d[0], c[2] + d[1], c[3] + d[2]]))
                    {
                        i.push(hit as i64);
                        o.push(row as i64);
                    }
                }
                (i, o)
            })
            .collect();
        KernelMap::from_pairs(kernel, input.len(), output.len(), host, device)
    }

    fn from_pairs(
        kernel: usize,
        in_len: usize,
        out_len: usize,
        host: Vec<(Vec<i64>, Vec<i64>)>,
        device: &Device,
    ) -> KernelMap {
        let mut order: Vec<usize> = (0..host.len()).filter(|&k| !host[k].0.is_empty()).collect();
        order.sort_by_key(|&k| std::cmp::Reverse(host[k].0.len()));
        let ints = |v: Vec<i64>| {
            Tensor::<1, Int>::from_data(TensorData::new(v.clone(), [v.len()]), device)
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
        KernelMap {
            kernel,
            in_len,
            out_len,
            buckets,
            host,
        }
    }

    /// The same pairs with inputs and outputs swapped (for the transposed convolution).
    pub fn transposed(&self) -> KernelMap {
        let device = match self.buckets.first() {
            Some(b) => b.input.device(),
            None => {
                return KernelMap::from_pairs(
                    self.kernel,
                    self.out_len,
                    self.in_len,
                    vec![],
                    &Device::default(),
                )
            }
        };
        let host = self
            .host
            .iter()
            .map(|(i, o)| (o.clone(), i.clone()))
            .collect();
        KernelMap::from_pairs(self.kernel, self.out_len, self.in_len, host, &device)
    }

    /// Number of (input, output, offset) pairs.
    pub fn pairs(&self) -> usize {
        self.host.iter().map(|(i, _)| i.len()).sum()
    }

    /// Rows the buckets hold, padding included.
    pub fn padded_pairs(&self) -> usize {
        self.buckets
            .iter()
            .map(|b| b.rows * b.offsets.dims()[0])
            .sum()
    }
}

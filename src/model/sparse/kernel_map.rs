//! Kernel maps: for each kernel offset δ, the pairs (input row, output row) with
//! input coordinate = output coordinate + δ. Built on the CPU with a hash lookup per
//! (output, offset), in parallel over offsets: O(M·k³), never a scan of the dense grid.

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

pub struct KernelMap {
    pub kernel: usize,
    pub in_len: usize,
    pub out_len: usize,
    /// (offset index, pairs) for every offset with at least one pair, in offset order.
    pub offsets: Vec<(usize, usize)>,
    /// Input rows of every pair, offsets concatenated in the order of `offsets`.
    pub input: Tensor<1, Int>,
    /// Output rows, aligned with `input`.
    pub output: Tensor<1, Int>,
    host_input: Vec<i64>,
    host_output: Vec<i64>,
}

impl KernelMap {
    /// The map from `input` to `output` coordinates for a kernel of size `kernel` at the
    /// input's stride.
    pub fn build(input: &CoordSet, output: &CoordSet, kernel: usize, device: &Device) -> KernelMap {
        let per_offset: Vec<(Vec<i64>, Vec<i64>)> = offsets(kernel, input.stride)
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
        let mut used = vec![];
        let (mut host_input, mut host_output) = (vec![], vec![]);
        for (k, (i, o)) in per_offset.into_iter().enumerate() {
            if !i.is_empty() {
                used.push((k, i.len()));
                host_input.extend(i);
                host_output.extend(o);
            }
        }
        KernelMap::from_pairs(
            kernel,
            input.len(),
            output.len(),
            used,
            host_input,
            host_output,
            device,
        )
    }

    fn from_pairs(
        kernel: usize,
        in_len: usize,
        out_len: usize,
        offsets: Vec<(usize, usize)>,
        host_input: Vec<i64>,
        host_output: Vec<i64>,
        device: &Device,
    ) -> KernelMap {
        let tensor = |v: &Vec<i64>| {
            Tensor::<1, Int>::from_data(TensorData::new(v.clone(), [v.len()]), device)
        };
        KernelMap {
            kernel,
            in_len,
            out_len,
            offsets,
            input: tensor(&host_input),
            output: tensor(&host_output),
            host_input,
            host_output,
        }
    }

    /// The same pairs with inputs and outputs swapped (for the transposed convolution).
    pub fn transposed(&self) -> KernelMap {
        KernelMap::from_pairs(
            self.kernel,
            self.out_len,
            self.in_len,
            self.offsets.clone(),
            self.host_output.clone(),
            self.host_input.clone(),
            &self.input.device(),
        )
    }

    /// Number of (input, output, offset) pairs.
    pub fn pairs(&self) -> usize {
        self.host_input.len()
    }
}

//! Sparse-convolution kernels between ccl's layout and those of the engines the published
//! releases were trained with, as a burn-store adapter on import and export.
//!
//! ccl keeps a kernel as [k³, C_in, C_out] with its offsets x-major, z fastest
//! ([`crate::ops::sparse::kernel_map::offsets`]). MinkowskiEngine enumerates the offsets
//! x fastest for every size (`kernel_region.hpp`: index = x + k·y + k²·z); torchsparse x fastest
//! for odd sizes and z fastest for even ones (its `get_kernel_offsets`); both keep a 1×1×1
//! kernel as [C_in, C_out]. Exchanging x and z is its own inverse, so one permutation serves
//! both directions.

use burn::store::burn_pack::Tensor as PackTensor;
use burn::store::{bridge, ModuleAdapter, ModuleContext};
use burn::tensor::{Shape, TensorData};

/// The engine whose kernel layout a file has.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Engine {
    Minkowski,
    Torchsparse,
}

impl Engine {
    /// Where the engine keeps ccl's offset `i` of a kernel of size `k` (and, the map being an
    /// involution, where ccl keeps the engine's).
    pub fn index(self, k: usize, i: usize) -> usize {
        let x_fastest = match self {
            Engine::Minkowski => true,
            Engine::Torchsparse => k % 2 == 1,
        };
        if !x_fastest {
            return i;
        }
        let (x, y, z) = (i / (k * k), i / k % k, i % k);
        (z * k + y) * k + x
    }
}

/// Which way a file is read or written.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Direction {
    /// The file's layout to ccl's.
    Import,
    /// ccl's layout to the file's.
    Export,
}

/// Converts the weights of ccl's sparse convolutions between its layout and `engine`'s.
#[derive(Clone, Copy, Debug)]
pub struct KernelOrder {
    pub engine: Engine,
    pub direction: Direction,
}

const SPARSE: [&str; 2] = ["Struct:SparseConv3d", "Struct:SparseConvTranspose3d"];

impl ModuleAdapter for KernelOrder {
    fn adapt(&self, tensor: PackTensor, ctx: ModuleContext<'_>) -> PackTensor {
        let sparse = ctx.module_type().is_some_and(|t| SPARSE.contains(&t));
        if !sparse || !tensor.name.ends_with("weight") {
            return tensor;
        }
        let dims = tensor.shape.to_vec();
        let (name, dtype) = (tensor.name.clone(), tensor.dtype);
        match (self.direction, &dims[..]) {
            (Direction::Import, &[c_in, c_out]) => reshaped(tensor, [1, c_in, c_out].into()),
            (Direction::Export, &[1, c_in, c_out]) => reshaped(tensor, [c_in, c_out].into()),
            (_, &[volume, _, _]) => {
                let k = (1..=volume).find(|k| k * k * k >= volume).unwrap_or(1);
                if k * k * k != volume {
                    return tensor; // not a cube: the shape check names it
                }
                let engine = self.engine;
                bridge::map_data(tensor, name, dtype, Shape::from(dims), move |d| {
                    reorder(&d, k, engine)
                })
            }
            _ => tensor,
        }
    }

    fn clone_box(&self) -> Box<dyn ModuleAdapter> {
        Box::new(*self)
    }
}

/// `tensor`'s values under `shape` (of as many elements).
fn reshaped(tensor: PackTensor, shape: Shape) -> PackTensor {
    let (name, dtype) = (tensor.name.clone(), tensor.dtype);
    bridge::map_data(tensor, name, dtype, shape.clone(), move |d| {
        TensorData::from_bytes_vec(d.as_bytes().to_vec(), shape.clone(), d.dtype())
    })
}

/// `data` [k³, …] with its first axis permuted by [`Engine::index`].
fn reorder(data: &TensorData, k: usize, engine: Engine) -> TensorData {
    let bytes = data.as_bytes();
    let row = bytes.len() / (k * k * k);
    let mut out = vec![0u8; bytes.len()];
    for i in 0..k * k * k {
        let j = engine.index(k, i);
        out[i * row..(i + 1) * row].copy_from_slice(&bytes[j * row..(j + 1) * row]);
    }
    TensorData::from_bytes_vec(out, data.shape().clone(), data.dtype())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::sparse::kernel_map::offsets;

    /// The engines' enumerations, written out as their sources do.
    fn minkowski(k: i32) -> Vec<[i32; 3]> {
        let axis = |v: i32| if k % 2 == 1 { v - k / 2 } else { v };
        (0..k * k * k)
            .map(|i| [axis(i % k), axis(i / k % k), axis(i / (k * k))])
            .collect()
    }

    fn torchsparse(k: i32) -> Vec<[i32; 3]> {
        let axis: Vec<i32> = (-(k / 2) + if k % 2 == 0 { 1 } else { 0 }..)
            .take(k as usize)
            .collect();
        let mut out = vec![];
        for &a in &axis {
            for &b in &axis {
                for &c in &axis {
                    // Odd sizes: z outermost, x fastest; even sizes: x outermost, z fastest.
                    out.push(if k % 2 == 1 { [c, b, a] } else { [a, b, c] });
                }
            }
        }
        out
    }

    #[test]
    fn every_offset_lands_where_each_engine_keeps_it() {
        for k in [2usize, 3, 5] {
            let ours = offsets(k, 1);
            for (engine, theirs) in [
                (Engine::Minkowski, minkowski(k as i32)),
                (Engine::Torchsparse, torchsparse(k as i32)),
            ] {
                for (i, o) in ours.iter().enumerate() {
                    let j = engine.index(k, i);
                    // torchsparse's even kernels start at -(k/2) + 1 = 0 for k = 2.
                    assert_eq!(&theirs[j], o, "{engine:?} k={k} offset {o:?}");
                    assert_eq!(engine.index(k, j), i, "an involution");
                }
            }
        }
    }
}

//! Voxel coordinates: (batch, x, y, z) at a tensor stride, their packing into hash keys, and a
//! level's coordinate set with its hash index, from which kernel maps are built.

use rayon::prelude::*;
use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

/// (batch, x, y, z), in units of the finest voxel.
pub type Coord = [i32; 4];

/// The largest |voxel coordinate| accepted, so coordinates with strides and kernel offsets
/// pack into 16 bits per axis.
pub const MAX_VOXEL: i32 = 16_000;

/// A hasher for packed coordinate keys: FxHash's multiply-rotate, then a xor-shift finaliser.
/// SipHash would cost more than the lookups themselves; plain Fx would leave the low bits,
/// which pick the bucket, depending on the z coordinate alone.
#[derive(Default)]
pub struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        let h = self.0;
        (h ^ (h >> 29) ^ (h >> 47)).wrapping_mul(0x94_d0_49_bb_13_31_11_eb)
    }

    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(b as u64);
        }
    }

    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
}

pub type FxHashMap<K, V> = HashMap<K, V, BuildHasherDefault<KeyHasher>>;

/// Packs a coordinate into one key, 16 bits per axis: adding an offset to the coordinate adds
/// [`key_shift`] of it to the key, and keys order coordinates lexicographically.
pub fn key(c: Coord) -> u64 {
    let axis = |v: i32| (v + 32_768) as u64 & 0xFFFF;
    ((c[0] as u64) << 48) | (axis(c[1]) << 32) | (axis(c[2]) << 16) | axis(c[3])
}

/// What adding `d` to a coordinate adds to its key (exact while every axis stays within
/// ±[`MAX_VOXEL`] plus a kernel's reach, far inside the 16 bits).
pub fn key_shift(d: [i32; 3]) -> i64 {
    ((d[0] as i64) << 32) + ((d[1] as i64) << 16) + d[2] as i64
}

/// The coordinate set at one tensor stride, with its keys in ascending order.
pub struct CoordSet {
    pub stride: i32,
    pub coords: Vec<Coord>,
    /// (key, row) of every coordinate, ascending by key: kernel maps merge-join these.
    pub sorted: Vec<(u64, u32)>,
    /// For a set made by [`CoordSet::downsample`]: each row of the finer set's cell here
    /// (empty otherwise).
    pub cell_of_finer: Vec<u32>,
}

impl CoordSet {
    pub fn new(stride: i32, coords: Vec<Coord>) -> CoordSet {
        let mut sorted: Vec<(u64, u32)> = coords
            .iter()
            .enumerate()
            .map(|(i, &c)| (key(c), i as u32))
            .collect();
        sorted.par_sort_unstable();
        CoordSet {
            stride,
            coords,
            sorted,
            cell_of_finer: vec![],
        }
    }

    pub fn len(&self) -> usize {
        self.coords.len()
    }

    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }

    /// unique(floor(c / 2s) · 2s): the coordinates of a stride-2 convolution's output, in
    /// order of first appearance, with each of this set's rows' cell among them.
    pub fn downsample(&self) -> CoordSet {
        let s = 2 * self.stride;
        let mut seen = FxHashMap::default();
        let mut coords = vec![];
        let cell_of_finer = self
            .coords
            .iter()
            .map(|c| {
                let d = [
                    c[0],
                    c[1].div_euclid(s) * s,
                    c[2].div_euclid(s) * s,
                    c[3].div_euclid(s) * s,
                ];
                *seen.entry(key(d)).or_insert_with(|| {
                    coords.push(d);
                    coords.len() as u32 - 1
                })
            })
            .collect();
        CoordSet {
            cell_of_finer,
            ..CoordSet::new(s, coords)
        }
    }

    /// Row ranges of each cloud, if rows are grouped by batch (as quantisation writes them).
    pub fn batch_of_rows(&self) -> Vec<usize> {
        self.coords.iter().map(|c| c[0] as usize).collect()
    }
}

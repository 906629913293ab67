//! Voxel coordinates: (batch, x, y, z) at a tensor stride, their packing into hash keys, and a
//! level's coordinate set with its hash index, from which kernel maps are built.

use rayon::prelude::*;
use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};
use std::ops::Range;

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
        let sorted = match cloud_runs(&coords) {
            Some(runs) => runs
                .into_par_iter()
                .map(|rows| sorted_keys(&coords[rows.clone()], rows.start))
                .collect::<Vec<_>>()
                .concat(),
            None => {
                let mut all = keyed(&coords, 0);
                all.par_sort_unstable();
                all
            }
        };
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
    /// order of first appearance, with each of this set's rows' cell among them. Clouds in
    /// their own runs of rows (as quantisation writes them) are downsampled side by side.
    pub fn downsample(&self) -> CoordSet {
        let s = 2 * self.stride;
        let runs =
            cloud_runs(&self.coords).unwrap_or_else(|| std::iter::once(0..self.len()).collect());
        let parts: Vec<Downsampled> = runs
            .into_par_iter()
            .map(|rows| downsample_rows(&self.coords[rows], s))
            .collect();
        let cells = parts.iter().map(|p| p.coords.len()).sum();
        let mut set = CoordSet {
            stride: s,
            coords: Vec::with_capacity(cells),
            sorted: Vec::with_capacity(cells),
            cell_of_finer: Vec::with_capacity(self.len()),
        };
        for part in parts {
            let first = set.coords.len() as u32;
            set.cell_of_finer
                .extend(part.cell_of_finer.iter().map(|c| c + first));
            set.sorted
                .extend(part.sorted.iter().map(|&(k, c)| (k, c + first)));
            set.coords.extend(part.coords);
        }
        set
    }

    /// Each row's cloud (rows need not be grouped by cloud).
    pub fn batch_of_rows(&self) -> Vec<usize> {
        self.coords.iter().map(|c| c[0] as usize).collect()
    }
}

/// The rows of each cloud, if every cloud's rows are contiguous and clouds ascend: then no
/// cell of a coarser level and no stretch of the key order spans two runs. None otherwise,
/// and for cloud indices outside the key's 16 bits, whose keys do not order as they do.
fn cloud_runs(coords: &[Coord]) -> Option<Vec<Range<usize>>> {
    let mut runs: Vec<Range<usize>> = vec![];
    for (row, c) in coords.iter().enumerate() {
        if !(0..1 << 16).contains(&c[0]) {
            return None;
        }
        match runs.last_mut() {
            Some(run) if coords[run.start][0] == c[0] => run.end = row + 1,
            Some(run) if coords[run.start][0] > c[0] => return None,
            _ => runs.push(row..row + 1),
        }
    }
    Some(runs)
}

/// (key, row) of each coordinate, rows counted from `first`.
fn keyed(coords: &[Coord], first: usize) -> Vec<(u64, u32)> {
    coords
        .iter()
        .enumerate()
        .map(|(i, &c)| (key(c), (first + i) as u32))
        .collect()
}

/// [`keyed`], ascending by key.
fn sorted_keys(coords: &[Coord], first: usize) -> Vec<(u64, u32)> {
    let mut sorted = keyed(coords, first);
    sorted.sort_unstable();
    sorted
}

/// One run's downsampling, its cells counted from 0.
struct Downsampled {
    coords: Vec<Coord>,
    sorted: Vec<(u64, u32)>,
    cell_of_finer: Vec<u32>,
}

fn downsample_rows(finer: &[Coord], s: i32) -> Downsampled {
    let mut seen = FxHashMap::with_capacity_and_hasher(finer.len(), Default::default());
    let mut coords = vec![];
    let cell_of_finer = finer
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
    Downsampled {
        sorted: sorted_keys(&coords, 0),
        coords,
        cell_of_finer,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::collections::HashSet;

    /// The definition, by linear search: the cells in order of first appearance, each finer
    /// row's cell among them, their keys sorted.
    fn downsampled(finer: &CoordSet) -> CoordSet {
        let s = 2 * finer.stride;
        let floor = |v: i32| v.div_euclid(s) * s;
        let cell = |c: &Coord| [c[0], floor(c[1]), floor(c[2]), floor(c[3])];
        let mut coords: Vec<Coord> = vec![];
        for c in &finer.coords {
            if !coords.contains(&cell(c)) {
                coords.push(cell(c));
            }
        }
        let cell_of_finer = finer
            .coords
            .iter()
            .map(|c| coords.iter().position(|d| *d == cell(c)).unwrap() as u32)
            .collect();
        let mut sorted = keyed(&coords, 0);
        sorted.sort();
        CoordSet {
            stride: s,
            coords,
            sorted,
            cell_of_finer,
        }
    }

    fn assert_same(got: &CoordSet, want: &CoordSet) {
        assert_eq!(got.stride, want.stride);
        assert_eq!(got.coords, want.coords);
        assert_eq!(got.sorted, want.sorted);
        assert_eq!(got.cell_of_finer, want.cell_of_finer);
    }

    /// Distinct voxels of up to four clouds, negative coordinates included; `grouped` orders
    /// them by cloud, as quantisation does, else clouds interleave, numbered from −1.
    fn voxels(grouped: bool) -> impl Strategy<Value = Vec<Coord>> {
        let first = if grouped { 0 } else { -1 };
        prop::collection::vec((first..4i32, -40..40i32, -40..40i32, -9..9i32), 0..600).prop_map(
            move |v| {
                let mut seen = HashSet::new();
                let mut coords: Vec<Coord> = v
                    .into_iter()
                    .map(|(b, x, y, z)| [b, x, y, z])
                    .filter(|c| seen.insert(*c))
                    .collect();
                if grouped {
                    coords.sort_by_key(|c| c[0]);
                }
                coords
            },
        )
    }

    proptest! {
        #[test]
        fn sets_and_their_downsampling_are_the_definitions(
            grouped in voxels(true),
            interleaved in voxels(false),
        ) {
            for coords in [grouped, interleaved] {
                let mut set = CoordSet::new(1, coords.clone());
                let mut sorted = keyed(&coords, 0);
                sorted.sort();
                prop_assert_eq!(&set.sorted, &sorted);
                for _ in 0..3 {
                    let coarser = set.downsample();
                    assert_same(&coarser, &downsampled(&set));
                    set = coarser;
                }
            }
        }
    }

    #[test]
    fn clouds_out_of_order_are_one_run() {
        assert_eq!(
            cloud_runs(&[[0, 0, 0, 0], [0, 1, 0, 0], [2, 0, 0, 0]]),
            Some(vec![0..2, 2..3])
        );
        assert_eq!(
            cloud_runs(&[[0, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 0]]),
            None
        );
        assert_eq!(cloud_runs(&[[1, 0, 0, 0], [0, 0, 0, 0]]), None);
        assert_eq!(cloud_runs(&[]), Some(vec![]));
        assert_eq!(cloud_runs(&[[-1, 0, 0, 0], [0, 0, 0, 0]]), None);
        assert_eq!(cloud_runs(&[[0, 0, 0, 0], [1 << 16, 0, 0, 0]]), None);
        // Out of order, the set and its downsampling are still the definitions'.
        let set = CoordSet::new(
            2,
            vec![[1, 2, 0, 0], [0, 2, 2, 0], [1, 0, 0, 0], [0, 4, 0, 0]],
        );
        assert_eq!(
            set.sorted.iter().map(|&(_, r)| r).collect::<Vec<_>>(),
            [1, 3, 2, 0]
        );
        assert_same(&set.downsample(), &downsampled(&set));
    }
}

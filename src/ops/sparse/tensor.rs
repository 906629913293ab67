//! A sparse voxel tensor: integer coordinates (batch, x, y, z) at a tensor stride, and one
//! feature row per coordinate. Coordinates live on the CPU; features are a Burn tensor on any
//! device. Every tensor of one forward pass shares a [`Context`] that holds each stride's
//! coordinate set and caches the kernel maps built between them, so a stride-2 convolution
//! and the transposed convolution that undoes it share their map. Coordinates and maps are a
//! function of the clouds and the voxel size alone: passes over the same batch (a student,
//! its momentum copy, a teacher), on any device, share them ([`voxelize_prompted`]).

pub use super::coords::{key, key_shift, Coord, CoordSet, FxHashMap, KeyHasher, MAX_VOXEL};
use super::kernel_map::{KernelMap, MapKind, Pairs};
use crate::error::{Error, Result};
use crate::profile;
use burn::tensor::{Device, Int, Tensor, TensorData};
use rayon::prelude::*;
use std::cell::RefCell;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// Which map: the input's stride, the kernel's size, and how the sets relate.
type MapKey = (i32, usize, MapKind);

/// A batch's coordinate sets and the pairs of the kernel maps between them, built as passes
/// ask for them and shared by every pass over the same batch, on any device.
#[derive(Default)]
struct Geometry {
    levels: Mutex<HashMap<i32, Arc<CoordSet>>>,
    pairs: Mutex<HashMap<MapKey, Arc<Pairs>>>,
}

impl Geometry {
    fn new(finest: CoordSet) -> Geometry {
        let geometry = Geometry::default();
        geometry.levels.lock().unwrap().insert(1, Arc::new(finest));
        geometry
    }
}

/// Coordinate sets and kernel maps of one forward pass, on its device.
pub struct Context {
    pub batch: usize,
    pub device: Device,
    geometry: Arc<Geometry>,
    /// The geometry's pairs as maps on this pass's device.
    maps: Mutex<HashMap<MapKey, Arc<KernelMap>>>,
}

impl Context {
    fn new(geometry: Arc<Geometry>, batch: usize, device: Device) -> Context {
        Context {
            batch,
            device,
            geometry,
            maps: Mutex::new(HashMap::new()),
        }
    }

    pub fn level(&self, stride: i32) -> Arc<CoordSet> {
        let mut levels = self.geometry.levels.lock().unwrap();
        if let Some(l) = levels.get(&stride) {
            return l.clone();
        }
        assert!(stride > 1, "the finest level is made by quantisation");
        let finer = levels
            .get(&(stride / 2))
            .cloned()
            .expect("coarser levels are made from finer ones, one stride-2 step at a time");
        let l = Arc::new(finer.downsample());
        levels.insert(stride, l.clone());
        l
    }

    /// The kernel map of a convolution with `kernel` applied at input stride `stride`.
    pub fn map(&self, stride: i32, kernel: usize, kind: MapKind) -> Arc<KernelMap> {
        let k = (stride, kernel, kind);
        if let Some(m) = self.maps.lock().unwrap().get(&k) {
            return m.clone();
        }
        let shared = self.geometry.pairs.lock().unwrap().get(&k).cloned();
        let pairs = shared.unwrap_or_else(|| {
            let built = self.build(k).pairs;
            self.geometry.pairs.lock().unwrap().insert(k, built.clone());
            built
        });
        let map = Arc::new(KernelMap::new(kernel, pairs, &self.device));
        self.maps.lock().unwrap().insert(k, map.clone());
        map
    }

    fn build(&self, (stride, kernel, kind): MapKey) -> KernelMap {
        match kind {
            MapKind::Same => {
                let l = self.level(stride);
                KernelMap::build(&l, &l, kernel, &self.device)
            }
            MapKind::Down if kernel == 2 => {
                KernelMap::down(&self.level(stride), &self.level(2 * stride), &self.device)
            }
            MapKind::Down => KernelMap::build(
                &self.level(stride),
                &self.level(2 * stride),
                kernel,
                &self.device,
            ),
            MapKind::Up => self.map(stride / 2, kernel, MapKind::Down).transposed(),
        }
    }

    /// Whether this pass shares its coordinates and maps with `other`'s.
    pub fn shares_geometry_with(&self, other: &Context) -> bool {
        Arc::ptr_eq(&self.geometry, &other.geometry)
    }
}

#[derive(Clone)]
pub struct SparseTensor {
    /// [M, C], one row per coordinate of the level at `stride`.
    pub features: Tensor<2>,
    pub stride: i32,
    pub context: Arc<Context>,
}

impl SparseTensor {
    pub fn coords(&self) -> Arc<CoordSet> {
        self.context.level(self.stride)
    }

    /// The same coordinates with other features.
    pub fn with(&self, features: Tensor<2>) -> SparseTensor {
        SparseTensor {
            features,
            stride: self.stride,
            context: self.context.clone(),
        }
    }

    pub fn map_features(self, f: impl FnOnce(Tensor<2>) -> Tensor<2>) -> SparseTensor {
        let features = f(self.features);
        SparseTensor { features, ..self }
    }
}

/// Voxelises clouds of normalised coordinates at `voxel`: one coordinate per occupied voxel
/// (first occurrence order, clouds in batch order), feature 1. Clouds may hold different
/// numbers of points; an empty cloud, or a point beyond ±`MAX_VOXEL`·`voxel`, is an error.
pub fn quantize(clouds: &[&[[f32; 3]]], voxel: f32, device: &Device) -> Result<SparseTensor> {
    let (coords, _) = voxel_coords(clouds, voxel)?;
    let m = coords.len();
    let features = Tensor::from_data(TensorData::new(vec![1.0f32; m], [m, 1]), device);
    Ok(from_coords(coords, clouds.len(), features))
}

/// The occupied voxels' coordinates and, for each, the index of its first point in the batch
/// (clouds concatenated), the clouds quantised side by side.
fn voxel_coords(clouds: &[&[[f32; 3]]], voxel: f32) -> Result<(Vec<Coord>, Vec<usize>)> {
    if voxel.is_nan() || voxel <= 0.0 || voxel.is_infinite() {
        return Err(Error::Invalid(format!(
            "voxel size {voxel} must be positive"
        )));
    }
    let starts: Vec<usize> = clouds
        .iter()
        .scan(0, |start, cloud| {
            Some(std::mem::replace(start, *start + cloud.len()))
        })
        .collect();
    let per_cloud: Vec<_> = (0..clouds.len())
        .into_par_iter()
        .map(|b| cloud_voxels(b, clouds[b], starts[b], voxel))
        .collect();
    // The first bad cloud is the one named.
    let per_cloud = per_cloud.into_iter().collect::<Result<Vec<_>>>()?;
    let (coords, first): (Vec<_>, Vec<_>) = per_cloud.into_iter().unzip();
    Ok((coords.concat(), first.concat()))
}

/// Cloud `b`'s voxels and their first points, counted from `offset`.
fn cloud_voxels(
    b: usize,
    cloud: &[[f32; 3]],
    offset: usize,
    voxel: f32,
) -> Result<(Vec<Coord>, Vec<usize>)> {
    if cloud.is_empty() {
        return Err(Error::Invalid(format!("cloud {b} of the batch is empty")));
    }
    let mut seen = FxHashMap::with_capacity_and_hasher(cloud.len(), Default::default());
    let (mut coords, mut first) = (vec![], vec![]);
    for (i, p) in cloud.iter().enumerate() {
        let mut c = [b as i32, 0, 0, 0];
        for a in 0..3 {
            let q = (p[a] / voxel).floor();
            if q.is_nan() || q.abs() > MAX_VOXEL as f32 {
                return Err(Error::Invalid(format!(
                    "cloud {b}: point {p:?} lies outside the quantisation range ±{} (voxel {voxel}); \
                     clouds must be normalised",
                    MAX_VOXEL as f32 * voxel
                )));
            }
            c[a + 1] = q as i32;
        }
        seen.entry(key(c)).or_insert_with(|| {
            coords.push(c);
            first.push(offset + i);
        });
    }
    Ok((coords, first))
}

/// A sparse tensor at stride 1 from explicit coordinates and features [M, C].
pub fn from_coords(coords: Vec<Coord>, batch: usize, features: Tensor<2>) -> SparseTensor {
    let geometry = Arc::new(Geometry::new(CoordSet::new(1, coords)));
    with_geometry(geometry, batch, features)
}

fn with_geometry(geometry: Arc<Geometry>, batch: usize, features: Tensor<2>) -> SparseTensor {
    let device = features.device();
    SparseTensor {
        features,
        stride: 1,
        context: Arc::new(Context::new(geometry, batch, device)),
    }
}

/// The last batch [`voxelize_prompted`] quantised: its (clamped) points and voxel size, each
/// voxel's first point, and its geometry. A student, its momentum copy and a teacher often
/// voxelise the same batch one after another; comparing the points costs far less than the
/// coordinate sets and kernel maps that the later passes then share.
struct LastBatch {
    voxel: f32,
    batch: usize,
    points: Vec<[f32; 3]>,
    first: Vec<usize>,
    geometry: Arc<Geometry>,
}

thread_local! {
    /// Per thread: the passes over one batch run on the thread that trains.
    static LAST_BATCH: RefCell<Option<LastBatch>> = const { RefCell::new(None) };
}

/// The geometry of `points` (`batch` clouds of equal size) at `voxel`, and each voxel's first
/// point: the last batch's when these are its points, else made and kept as the last batch.
fn batch_geometry(points: Vec<[f32; 3]>, batch: usize, voxel: f32) -> (Arc<Geometry>, Vec<usize>) {
    LAST_BATCH.with_borrow_mut(|last| {
        if let Some(l) = last.as_ref() {
            if l.voxel == voxel && l.batch == batch && l.points == points {
                return (l.geometry.clone(), l.first.clone());
            }
        }
        // The last batch's maps go before this one's are built.
        *last = None;
        let n = points.len() / batch;
        let per_cloud: Vec<&[[f32; 3]]> = (0..batch).map(|i| &points[i * n..(i + 1) * n]).collect();
        let (coords, first) =
            voxel_coords(&per_cloud, voxel).expect("clamped, non-empty clouds quantise");
        let geometry = Arc::new(Geometry::new(CoordSet::new(1, coords)));
        *last = Some(LastBatch {
            voxel,
            batch,
            points,
            first: first.clone(),
            geometry: geometry.clone(),
        });
        (geometry, first)
    })
}

/// Host-side quantisation of a batch of clouds [B, N, 3] into a sparse tensor on their device.
/// The loaders normalise clouds into [−1, 1]³, far inside the quantisation range; a point that
/// is not (a non-finite or far-away coordinate) is clamped onto the range's boundary (NaN onto
/// 0) rather than failing a forward pass. Use [`quantize`] directly for checked input.
pub fn voxelize(clouds: Tensor<3>, voxel: f32) -> SparseTensor {
    voxelize_prompted(clouds, voxel, None)
}

/// [`voxelize`] with a backbone's input seam: each voxel's feature is 1 + the prompt [B, N, 1]
/// of its first point (LifelongPR quantises the prompt with the points), so the prompt's
/// gradient reaches it through the features.
pub fn voxelize_prompted(clouds: Tensor<3>, voxel: f32, prompt: Option<Tensor<3>>) -> SparseTensor {
    profile::operation("voxelisation", || {
        let [b, n, _] = clouds.dims();
        assert!(n > 0, "a batch of clouds with no points");
        let device = clouds.device();
        let limit = MAX_VOXEL as f32 * voxel;
        let flat: Vec<f32> = clouds
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .expect("float clouds");
        let fix = |v: f32| {
            if v.is_nan() {
                0.0
            } else {
                v.clamp(-limit, limit)
            }
        };
        let points: Vec<[f32; 3]> = flat
            .chunks(3)
            .map(|p| [fix(p[0]), fix(p[1]), fix(p[2])])
            .collect();
        let (geometry, first) = batch_geometry(points, b, voxel);
        let m = first.len();
        let ones = Tensor::from_data(TensorData::new(vec![1.0f32; m], [m, 1]), &device);
        let features = match prompt {
            None => ones,
            Some(p) => {
                let first: Vec<i64> = first.into_iter().map(|i| i as i64).collect();
                let index = Tensor::<1, Int>::from_data(TensorData::new(first, [m]), &device);
                ones + p.reshape([b * n, 1]).select(0, index)
            }
        };
        with_geometry(geometry, b, features)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two clouds of 300 points in [−1, 1]³, a different batch for each `seed`.
    fn clouds(seed: usize, device: &Device) -> Tensor<3> {
        let values = (0..2 * 300 * 3)
            .map(|i| (((i * 7919 + seed * 104_729) % 2000) as f32 / 1000.0) - 1.0)
            .collect();
        Tensor::from_data(TensorData::new(values, [2, 300, 3]), device)
    }

    #[test]
    fn passes_over_one_batch_share_coordinates_and_maps_on_any_device() {
        let (plain, training) = (Device::flex(), Device::flex().autodiff());
        let a = voxelize(clouds(1, &plain), 0.1);
        let map = a.context.map(1, 3, MapKind::Same);
        let b = voxelize(clouds(1, &training), 0.1);
        assert!(b.context.shares_geometry_with(&a.context));
        let shared = b.context.map(1, 3, MapKind::Same);
        assert!(Arc::ptr_eq(&map.pairs, &shared.pairs));
        assert!(b.features.device().is_autodiff() && !a.features.device().is_autodiff());
        // Another batch, even at the same voxel size, has its own; so has the same batch at
        // another voxel size.
        let c = voxelize(clouds(2, &plain), 0.1);
        assert!(!c.context.shares_geometry_with(&a.context));
        let d = voxelize(clouds(2, &plain), 0.2);
        assert!(!d.context.shares_geometry_with(&c.context));
        // Shared or not, the coordinates are the batch's.
        let points = points_of(clouds(1, &plain));
        let fresh = quantize(&[&points[..300], &points[300..]], 0.1, &plain).unwrap();
        assert_eq!(b.coords().coords, fresh.coords().coords);
        assert!(!fresh.context.shares_geometry_with(&a.context));
    }

    fn points_of(clouds: Tensor<3>) -> Vec<[f32; 3]> {
        let flat: Vec<f32> = clouds.into_data().try_to_vec::<f32>().unwrap();
        flat.chunks(3).map(|p| [p[0], p[1], p[2]]).collect()
    }

    #[test]
    fn a_voxel_takes_one_plus_the_prompt_of_its_first_point() {
        let device = Device::flex();
        // Two points share the first voxel, the third has its own.
        let clouds = Tensor::<3>::from_data(
            TensorData::new(
                vec![0.01f32, 0.01, 0.01, 0.015, 0.01, 0.01, 0.5, 0.5, 0.5],
                [1, 3, 3],
            ),
            &device,
        );
        let prompt = Tensor::<3>::from_data(
            TensorData::new(vec![0.25f32, 9.0, -0.5], [1, 3, 1]),
            &device,
        );
        let x = voxelize_prompted(clouds, 0.1, Some(prompt));
        let f: Vec<f32> = x.features.into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(f, vec![1.25, 0.5]);
    }
}

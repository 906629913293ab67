//! A sparse voxel tensor: integer coordinates (batch, x, y, z) at a tensor stride, and one
//! feature row per coordinate. Coordinates live on the CPU; features are a Burn tensor on any
//! device. Every tensor of one forward pass shares a [`Context`] that holds each stride's
//! coordinate set and caches the kernel maps built between them, so a stride-2 convolution
//! and the transposed convolution that undoes it share their map.

pub use super::coords::{key, key_shift, Coord, CoordSet, FxHashMap, KeyHasher, MAX_VOXEL};
use super::kernel_map::{KernelMap, MapKind};
use crate::error::{Error, Result};
use crate::profile;
use burn::tensor::{Device, Int, Tensor, TensorData};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// Coordinate sets and kernel maps of one forward pass.
pub struct Context {
    pub batch: usize,
    pub device: Device,
    levels: Mutex<HashMap<i32, Arc<CoordSet>>>,
    maps: Mutex<HashMap<(i32, usize, MapKind), Arc<KernelMap>>>,
}

impl Context {
    pub fn level(&self, stride: i32) -> Arc<CoordSet> {
        let mut levels = self.levels.lock().unwrap();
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
        let map = Arc::new(match kind {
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
        });
        self.maps.lock().unwrap().insert(k, map.clone());
        map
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
/// (clouds concatenated).
fn voxel_coords(clouds: &[&[[f32; 3]]], voxel: f32) -> Result<(Vec<Coord>, Vec<usize>)> {
    if voxel.is_nan() || voxel <= 0.0 || voxel.is_infinite() {
        return Err(Error::Invalid(format!(
            "voxel size {voxel} must be positive"
        )));
    }
    let mut coords = vec![];
    let mut first = vec![];
    let mut offset = 0;
    for (b, cloud) in clouds.iter().enumerate() {
        if cloud.is_empty() {
            return Err(Error::Invalid(format!("cloud {b} of the batch is empty")));
        }
        let mut seen = FxHashMap::default();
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
        offset += cloud.len();
    }
    Ok((coords, first))
}

/// A sparse tensor at stride 1 from explicit coordinates and features [M, C].
pub fn from_coords(coords: Vec<Coord>, batch: usize, features: Tensor<2>) -> SparseTensor {
    let device = features.device();
    let mut levels = HashMap::new();
    levels.insert(1, Arc::new(CoordSet::new(1, coords)));
    SparseTensor {
        features,
        stride: 1,
        context: Arc::new(Context {
            batch,
            device,
            levels: Mutex::new(levels),
            maps: Mutex::new(HashMap::new()),
        }),
    }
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
        let per_cloud: Vec<&[[f32; 3]]> = (0..b).map(|i| &points[i * n..(i + 1) * n]).collect();
        let (coords, first) =
            voxel_coords(&per_cloud, voxel).expect("clamped, non-empty clouds quantise");
        let m = coords.len();
        let ones = Tensor::from_data(TensorData::new(vec![1.0f32; m], [m, 1]), &device);
        let features = match prompt {
            None => ones,
            Some(p) => {
                let first: Vec<i64> = first.into_iter().map(|i| i as i64).collect();
                let index = Tensor::<1, Int>::from_data(TensorData::new(first, [m]), &device);
                ones + p.reshape([b * n, 1]).select(0, index)
            }
        };
        from_coords(coords, b, features)
    })
}

#[cfg(test)]
mod prompt_seam_tests {
    use super::*;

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

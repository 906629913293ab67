//! Sparse convolution against Burn's dense convolutions on the same voxels (forward and
//! gradients), a numeric gradient check, the work `ccl bench` counts against a hand count, GeM
//! against the reference vector, quantisation's bad input, and the sparse backbones' sizes and
//! backend agreement.

mod common;

use burn::module::Module;
use burn::tensor::module::{conv3d, conv_transpose3d};
use burn::tensor::ops::{ConvOptions, ConvTransposeOptions};
use burn::tensor::{Device, IndexingUpdateOp, Int, Tensor, TensorData};
use ccl::backend::BackendKind;
use ccl::model::logg3d::Pooling;
use ccl::model::Network;
use ccl::model::{backbone, checkpoint, Backbone, DESCRIPTOR_DIM};
use ccl::ops::sparse::kernel_map::offsets;
use ccl::ops::sparse::{
    from_coords, quantize, sparse_conv, sparse_conv_transpose, Coord, Gem, SparseTensor,
};
use common::{backends, matrix, vector_case};
use rand::{Rng, SeedableRng};

const G: i32 = 6;
const CIN: usize = 3;
const COUT: usize = 4;

fn flex() -> Device {
    BackendKind::Flex.device().unwrap()
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec().unwrap()
}

fn random(n: usize, seed: u64) -> Vec<f32> {
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| r.gen_range(-1.0..1.0)).collect()
}

/// Two clouds of random voxels in a G³ grid.
fn grid_coords(seed: u64) -> Vec<Coord> {
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut out = vec![];
    for b in 0..2 {
        for x in 0..G {
            for y in 0..G {
                for z in 0..G {
                    if r.gen_bool(0.3) {
                        out.push([b, x, y, z]);
                    }
                }
            }
        }
    }
    out
}

/// Row of coordinate c (at `scale` voxels per dense cell) in a dense [B·g³, C] layout.
fn dense_row(c: Coord, g: i32, scale: i32) -> i64 {
    let (x, y, z) = (c[1] / scale, c[2] / scale, c[3] / scale);
    (((c[0] * g + x) * g + y) * g + z) as i64
}

fn ints(v: Vec<i64>, device: &Device) -> Tensor<1, Int> {
    let n = v.len();
    Tensor::from_data(TensorData::new(v, [n]), device)
}

/// Sparse rows scattered into a dense [B, C, g, g, g] grid (differentiably).
fn to_dense(features: Tensor<2>, coords: &[Coord], g: i32, scale: i32) -> Tensor<5> {
    let c = features.dims()[1];
    let device = features.device();
    let rows = ints(
        coords.iter().map(|&k| dense_row(k, g, scale)).collect(),
        &device,
    );
    let g = g as usize;
    Tensor::<2>::zeros([2 * g * g * g, c], &device)
        .select_assign(0, rows, features, IndexingUpdateOp::Add)
        .reshape([2, g, g, g, c])
        .permute([0, 4, 1, 2, 3])
}

/// Dense output [B, C, g, g, g] read at sparse coordinates: [M, C].
fn from_dense(dense: Tensor<5>, coords: &[Coord], scale: i32) -> Tensor<2> {
    let [b, c, g, _, _] = dense.dims();
    let device = dense.device();
    let rows = ints(
        coords
            .iter()
            .map(|&k| dense_row(k, g as i32, scale))
            .collect(),
        &device,
    );
    dense
        .permute([0, 2, 3, 4, 1])
        .reshape([b * g * g * g, c])
        .select(0, rows)
}

/// Sparse weight [k³, C_in, C_out] as a dense kernel [k, k, k, C_in, C_out].
fn dense_kernel(w: Tensor<3>, k: usize) -> Tensor<5> {
    let [_, cin, cout] = w.dims();
    w.reshape([k, k, k, cin, cout])
}

struct Compared {
    out: Vec<f32>,
    grad_features: Vec<f32>,
    grad_weight: Vec<f32>,
}

fn assert_close(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    let worst = common::max_abs_diff(a, b);
    assert!(worst < 1e-4, "{what}: differs by {worst}");
}

/// Runs `f(features, weight) -> output rows` and returns values and gradients of
/// Σ output · R for a fixed R.
fn run(
    features: &[f32],
    m: usize,
    weight: &[f32],
    k: usize,
    f: impl Fn(Tensor<2>, Tensor<3>) -> Tensor<2>,
) -> Compared {
    let device = flex().autodiff();
    let x = Tensor::<2>::from_data(TensorData::new(features.to_vec(), [m, CIN]), &device)
        .require_grad();
    let w = Tensor::<3>::from_data(
        TensorData::new(weight.to_vec(), [k * k * k, CIN, COUT]),
        &device,
    )
    .require_grad();
    let out = f(x.clone(), w.clone());
    let [rows, cols] = out.dims();
    let r = Tensor::<2>::from_data(
        TensorData::new(random(rows * cols, 99), [rows, cols]),
        &device,
    );
    let grads = (out.clone() * r).sum().backward();
    Compared {
        out: values(out),
        grad_features: values(x.grad(&grads).unwrap()),
        grad_weight: values(w.grad(&grads).unwrap()),
    }
}

fn check_conv(k: usize, stride: usize) {
    let coords = grid_coords(k as u64 * 10 + stride as u64);
    let m = coords.len();
    let feats = random(m * CIN, 1);
    let weight = random(k.pow(3) * CIN * COUT, 2);
    let sparse = run(&feats, m, &weight, k, |x, w| {
        sparse_conv(&from_coords(coords.clone(), 2, x), w, k, stride).features
    });
    let out_coords = if stride == 1 {
        coords.clone()
    } else {
        let t = from_coords(coords.clone(), 2, Tensor::<2>::zeros([m, 1], &flex()));
        t.context.level(2).coords.clone()
    };
    let dense = run(&feats, m, &weight, k, |x, w| {
        // Odd kernels are centred (symmetric padding); even ones reach forward from the output
        // voxel, so at stride 1 the grid gets k − 1 empty cells at its far end instead.
        let (grid, pad) = match (k % 2, stride) {
            (1, _) => (G, (k - 1) / 2),
            (_, 1) => (G + k as i32 - 1, 0),
            _ => (G, 0),
        };
        let input = to_dense(x, &coords, grid, 1);
        let kernel = dense_kernel(w, k).permute([4, 3, 0, 1, 2]); // [C_out, C_in, k, k, k]
        let out = conv3d(
            input,
            kernel,
            None,
            ConvOptions::new([stride; 3], [pad; 3], [1; 3], 1),
        );
        from_dense(out, &out_coords, stride as i32)
    });
    let what = format!("kernel {k}, stride {stride}");
    assert_close(&sparse.out, &dense.out, &format!("{what}: output"));
    assert_close(
        &sparse.grad_features,
        &dense.grad_features,
        &format!("{what}: d/dfeatures"),
    );
    assert_close(
        &sparse.grad_weight,
        &dense.grad_weight,
        &format!("{what}: d/dweight"),
    );
}

#[test]
fn sparse_convolution_equals_dense_convolution_on_the_same_voxels() {
    for k in [2, 3, 5] {
        for stride in [1, 2] {
            check_conv(k, stride);
        }
    }
}

#[test]
fn transposed_convolution_equals_dense_transposed_convolution() {
    let fine = grid_coords(7);
    let probe = from_coords(
        fine.clone(),
        2,
        Tensor::<2>::zeros([fine.len(), 1], &flex()),
    );
    let coarse = probe.context.level(2).coords.clone();
    let m = coarse.len();
    let feats = random(m * CIN, 3);
    let weight = random(8 * CIN * COUT, 4);
    let sparse = run(&feats, m, &weight, 2, |x, w| {
        let fine_tensor = from_coords(
            fine.clone(),
            2,
            Tensor::<2>::zeros([fine.len(), 1], &x.device()),
        );
        let coarse_tensor = SparseTensor {
            features: x,
            stride: 2,
            context: fine_tensor.context.clone(),
        };
        let out = sparse_conv_transpose(&coarse_tensor, w, 2);
        assert_eq!(out.stride, 1);
        out.features
    });
    let dense = run(&feats, m, &weight, 2, |x, w| {
        let input = to_dense(x, &coarse, G / 2, 2);
        let kernel = dense_kernel(w, 2).permute([3, 4, 0, 1, 2]); // [C_in, C_out, k, k, k]
        let out = conv_transpose3d(
            input,
            kernel,
            None,
            ConvTransposeOptions::new([2; 3], [0; 3], [0; 3], [1; 3], 1),
        );
        from_dense(out, &fine, 1)
    });
    assert_close(&sparse.out, &dense.out, "transposed: output");
    assert_close(
        &sparse.grad_features,
        &dense.grad_features,
        "transposed: d/dfeatures",
    );
    assert_close(
        &sparse.grad_weight,
        &dense.grad_weight,
        "transposed: d/dweight",
    );
}

#[test]
fn numeric_gradient_of_a_sparse_layer() {
    let coords = grid_coords(11);
    let m = coords.len();
    let feats = random(m * CIN, 5);
    let weight = random(27 * CIN * COUT, 6);
    // Σ out², which is not linear in the weights.
    let loss = |w: Tensor<3>, device: &Device| {
        let x = Tensor::<2>::from_data(TensorData::new(feats.clone(), [m, CIN]), device);
        let out = sparse_conv(&from_coords(coords.clone(), 2, x), w, 3, 1).features;
        (out.clone() * out).sum()
    };
    let weight_tensor = |w: &[f32], d: &Device| {
        Tensor::<3>::from_data(TensorData::new(w.to_vec(), [27, CIN, COUT]), d)
    };
    let device = flex().autodiff();
    let w = weight_tensor(&weight, &device).require_grad();
    let grads = loss(w.clone(), &device).backward();
    let g = values(w.grad(&grads).unwrap());
    let f = |w: &[f32]| loss(weight_tensor(w, &flex()), &flex()).into_scalar::<f32>() as f64;
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for _ in 0..12 {
        let i = r.gen_range(0..weight.len());
        let h = 1e-2f32;
        let (mut plus, mut minus) = (weight.clone(), weight.clone());
        plus[i] += h;
        minus[i] -= h;
        let numeric = (f(&plus) - f(&minus)) / (2.0 * h as f64);
        assert!(
            (numeric - g[i] as f64).abs() <= 2e-2 * numeric.abs().max(1.0),
            "weight {i}: numeric {numeric}, autodiff {}",
            g[i]
        );
    }
}

/// The multiply-adds counted for each layer of a small cloud equal a count by hand of its
/// kernel maps: three voxels in a row along x and one alone, 3 channels in, 4 out.
#[test]
fn counted_work_equals_a_hand_count_of_the_kernel_maps() {
    use ccl::ops::sparse::rows_times;
    use ccl::profile;
    let train = flex().autodiff();
    let coords = vec![[0, 0, 0, 0], [0, 1, 0, 0], [0, 2, 0, 0], [0, 5, 5, 5]];
    let x = Tensor::<2>::ones([4, CIN], &train).require_grad();
    let weight = |k: usize| Tensor::<3>::ones([k * k * k, CIN, COUT], &train).require_grad();
    // Pairs: 3³ at stride 1, every voxel with itself and the row's two neighbours both ways
    // (4 + 4); 2³ at stride 2, each voxel into its one cell (0 and 1 share one); the transpose
    // back, the same 4; the 1×1 product, every row once.
    let cases: [(&str, usize); 4] = [
        ("submanifold 3³", 8),
        ("stride 2, 2³", 4),
        ("transposed 2³", 4),
        ("1×1", 4),
    ];
    for (at, (what, pairs)) in cases.into_iter().enumerate() {
        profile::enable(true);
        let name: &'static str = ["work test 0", "work test 1", "work test 2", "work test 3"][at];
        let t = from_coords(coords.clone(), 1, x.clone());
        // The transpose's input, outside any phase (so not counted) and untracked.
        let down = sparse_conv(&t, weight(2).detach(), 2, 2);
        let down = down.with(Tensor::<2>::ones([down.features.dims()[0], CIN], &train));
        let out = profile::phase(name, || match at {
            0 => sparse_conv(&t, weight(3), 3, 1).features,
            1 => sparse_conv(&t, weight(2), 2, 2).features,
            2 => sparse_conv_transpose(&down, weight(2), 2).features,
            _ => rows_times(t.features.clone(), weight(1).reshape([CIN, COUT])),
        });
        let grads = profile::phase("work test backward", || out.sum().backward());
        let _ = x.grad(&grads);
        let measured = profile::take();
        profile::enable(false);
        let macs = |phase: &str| {
            measured
                .rows
                .iter()
                .find(|r| r.phase == phase && r.operation.is_none())
                .map(|r| r.macs)
        };
        let forward = (pairs * CIN * COUT) as u64;
        assert_eq!(macs(name), Some(forward), "{what}: forward");
        // The backward multiplies the output's gradient into both the weight's and the
        // input's; the transpose's input is untracked, so only into its weight's.
        let backward = if at == 2 { forward } else { 2 * forward };
        assert_eq!(
            macs("work test backward"),
            Some(backward),
            "{what}: backward"
        );
    }
}

#[test]
fn kernel_offsets_follow_the_engines_convention() {
    assert_eq!(offsets(3, 2)[0], [-2, -2, -2]);
    assert_eq!(offsets(3, 2)[13], [0, 0, 0]);
    assert_eq!(offsets(2, 4)[7], [4, 4, 4]);
    assert_eq!(offsets(5, 1).len(), 125);
}

#[test]
fn gem_matches_reference() {
    let case = vector_case("gem");
    let x = matrix(&case["inputs"]["x"]);
    let (m, c) = (x.len(), x[0].len());
    let device = flex();
    let feats: Vec<f32> = x.iter().flatten().map(|&v| v as f32).collect();
    let coords: Vec<Coord> = (0..m as i32).map(|i| [0, i, 0, 0]).collect();
    let t = from_coords(
        coords,
        1,
        Tensor::from_data(TensorData::new(feats, [m, c]), &device),
    );
    let gem = Gem::new(
        case["inputs"]["p"].as_f64().unwrap(),
        case["inputs"]["eps"].as_f64().unwrap(),
        &device,
    );
    let got = values(gem.forward(&t));
    let want: Vec<f64> = case["expected"]["pooled"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(
        got.len(),
        want.len(),
        "one pooled value per cloud and channel"
    );
    for (g, w) in got.iter().zip(&want) {
        assert!(
            (*g as f64 - w).abs() < 1e-4 * w.abs().max(1.0),
            "{got:?} vs {want:?}"
        );
    }
}

#[test]
fn quantisation_handles_bad_and_uneven_input() {
    let device = flex();
    let a: Vec<[f32; 3]> = vec![[0.0, 0.0, 0.0], [0.001, 0.002, 0.003], [0.5, -0.5, 0.25]];
    let b: Vec<[f32; 3]> = vec![[0.1, 0.1, 0.1]];
    // Clouds of different sizes: voxels per cloud, duplicates merged.
    let t = quantize(&[&a, &b], 0.01, &device).unwrap();
    assert_eq!(t.coords().batch_of_rows(), vec![0, 0, 1]);
    let empty: Vec<[f32; 3]> = vec![];
    let e = quantize(&[&a, &empty], 0.01, &device)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("cloud 1") && e.contains("empty"), "{e}");
    let far = vec![[1000.0f32, 0.0, 0.0]];
    let e = quantize(&[&far], 0.01, &device).err().unwrap().to_string();
    assert!(e.contains("outside the quantisation range"), "{e}");
    let nan = vec![[f32::NAN, 0.0, 0.0]];
    assert!(quantize(&[&nan], 0.01, &device).is_err());
}

#[test]
fn sparse_backbones_have_their_published_sizes() {
    // The published sizes, and the exact count of ccl's own configuration of each.
    for (name, published, exact) in [
        ("minkloc3d", 1.06e6, 1_056_801),
        ("minkloc3d-small", 1.06e6, 1_056_801),
        ("logg3d", 8.8e6, 8_792_166),
        ("logg3d-small", 8.8e6, 8_792_166),
        ("logg3d-small-l2", 8.8e6, 8_792_166),
        ("logg3d-small-sop", 8.8e6, 8_792_166 - (61 + 1) * (256 - 16)),
    ] {
        let entry = backbone(name).unwrap();
        let n = (entry.build)(&flex()).num_params();
        assert_eq!(n, exact, "{name}");
        assert!(
            (n as f64 - published).abs() / published < 0.02,
            "{name}: {n} parameters"
        );
    }
}

#[test]
fn logg3d_small_l2_is_logg3d_small_scaled_to_unit_descriptors() {
    let device = flex();
    let Backbone::LoGG3d(mut net) = (backbone("logg3d-small-l2").unwrap().build)(&device) else {
        panic!("logg3d-small-l2 is a LoGG3D-Net");
    };
    let clouds = lattice_clouds(net.voxel);
    let x = || Tensor::<3>::from_data(TensorData::new(clouds.clone(), [2, 512, 3]), &device);
    let unit = values(net.forward(x()));
    net.pooling = Pooling::Max;
    let plain = values(net.forward(x()));
    for (u, p) in unit
        .chunks(DESCRIPTOR_DIM)
        .zip(plain.chunks(DESCRIPTOR_DIM))
    {
        let norm = p.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!(
            norm > 1e-3 && (norm - 1.0).abs() > 1e-3,
            "plain norm {norm}"
        );
        let scaled: Vec<f32> = p.iter().map(|v| v / norm).collect();
        assert!(common::max_abs_diff(u, &scaled) < 1e-5);
    }
}

/// The tests of this file that run on wgpu, in one child process.
const ISOLATED: &[&str] = &[
    "backends_agree_on_a_minkloc3d_forward",
    "backends_agree_on_a_sparse_training_step",
];

/// Two clouds on lattices at `pitch` (8 × 8 × 8 and 16 × 8 × 4 voxels), so that every kernel
/// offset of every layer finds neighbours; uniform random points at a voxel's pitch almost
/// never do. [2 · 512 · 3] values.
fn lattice_clouds(pitch: f32) -> Vec<f32> {
    [[8, 8, 8], [16, 8, 4]]
        .iter()
        .flat_map(|&[nx, ny, nz]| {
            (0..nx).flat_map(move |i| {
                (0..ny).flat_map(move |j| {
                    (0..nz).flat_map(move |k| [i, j, k].map(|c| (c as f32 + 0.5 - 4.0) * pitch))
                })
            })
        })
        .collect()
}

/// A training step of minkloc3d-small and of logg3d-small from one checkpoint: the
/// training-mode forward (BatchNorm on the batch's statistics), the backward of Σ descriptors
/// · r, one SGD step, and the forward after it agree with flex's within 1e-4: minkloc3d-small
/// with ccl's fused operations on flex, against ndarray and wgpu; logg3d-small with Burn's
/// compositions on flex, against ndarray. LoGG3D-Net's 34 convolutions take minutes to
/// compile on wgpu's software driver; and on these clouds, whose voxels all carry the same
/// feature, its fused step after the SGD step differs from the composed one by up to 5e-3,
/// though each fused operation matches its composition on random input. The lattices lose a
/// quarter of their points at random, so that fewer voxels share a neighbourhood. The weights
/// are seeded: on such clouds a per-cloud maximum can be held by two rows equal to rounding,
/// and which one wins (and takes the gradient) may differ between backends, so that for some
/// initialisations the forward after the step differs by 1e-3 (logg3d-small, ndarray against
/// flex: 3 of seeds 1–12, by 3e-4–3e-3; the other nine within 3e-6).
#[test]
fn backends_agree_on_a_sparse_training_step() {
    use burn::optim::{GradientsParams, SgdConfig};
    common::isolated(ISOLATED, "backends_agree_on_a_sparse_training_step", || {
        for (name, kinds, fused) in [
            ("minkloc3d-small", backends(), true),
            (
                "logg3d-small",
                vec![BackendKind::Flex, BackendKind::Ndarray],
                false,
            ),
        ] {
            ccl::ops::flex_op::set_fused(fused);
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("m.bpk");
            let device = flex();
            device.seed(1);
            let net = (backbone(name).unwrap().build)(&device);
            let keep = random(2 * 512, 6);
            let clouds: Vec<f32> = lattice_clouds(net.voxel().unwrap())
                .chunks(3)
                .zip(&keep)
                .flat_map(|(p, &k)| {
                    if k < -0.5 {
                        [9.0; 3]
                    } else {
                        [p[0], p[1], p[2]]
                    }
                })
                .collect();
            checkpoint::save(&net, name, &path).unwrap();
            let mut outputs = vec![];
            for kind in kinds {
                let device = kind.device().unwrap().autodiff();
                let model = checkpoint::load(&path, name, &device).unwrap();
                let x = || {
                    Tensor::<3>::from_data(TensorData::new(clouds.clone(), [2, 512, 3]), &device)
                };
                let out = model.forward(x());
                let r = Tensor::<2>::from_data(
                    TensorData::new(random(out.dims().iter().product(), 5), out.dims()),
                    &device,
                );
                let grads = GradientsParams::from_grads((out.clone() * r).sum().backward(), &model);
                let stepped = SgdConfig::new().init().step(1e-3, model, grads);
                let after = stepped.valid().forward(x().inner());
                outputs.push((kind, [values(out.inner()), values(after)]));
            }
            for (kind, v) in &outputs[1..] {
                for (what, (a, b)) in ["training forward", "forward after the step"]
                    .iter()
                    .zip(v.iter().zip(&outputs[0].1))
                {
                    let worst = common::max_abs_diff(a, b);
                    assert!(
                        worst < 1e-4,
                        "{name} on {kind:?}: {what} differs from flex by {worst}"
                    );
                }
            }
        }
        ccl::ops::flex_op::set_fused(true);
    });
}

#[test]
fn backends_agree_on_a_minkloc3d_forward() {
    common::isolated(ISOLATED, "backends_agree_on_a_minkloc3d_forward", || {
        let kinds = backends();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.bpk");
        checkpoint::save(
            &(backbone("minkloc3d").unwrap().build)(&flex()),
            "minkloc3d",
            &path,
        )
        .unwrap();
        let pitch = (backbone("minkloc3d").unwrap().build)(&flex())
            .voxel()
            .unwrap();
        let clouds = lattice_clouds(pitch);
        assert_eq!(clouds.len(), 2 * 512 * 3);
        let mut outputs = vec![];
        for kind in kinds {
            let device = kind.device().unwrap();
            let model = checkpoint::load(&path, "minkloc3d", &device).unwrap();
            let x = Tensor::<3>::from_data(TensorData::new(clouds.clone(), [2, 512, 3]), &device);
            outputs.push((kind, values(model.valid().forward(x))));
        }
        for (kind, v) in &outputs[1..] {
            let worst = common::max_abs_diff(v, &outputs[0].1);
            assert!(worst < 1e-4, "{kind:?}: differs from flex by {worst}");
        }
    });
}

//! Backbones, losses and checkpoints: known answers, laws, and the same numbers on every
//! backend.

mod common;

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use ccl::backend::BackendKind;
use ccl::data::environment::ScanSet;
use ccl::data::tuples::Tuples;
use ccl::learn::config::TrainingConfig;
use ccl::learn::dataset::TrainingSet;
use ccl::learn::learner::{init_backbone, ContinualLearner, TrainLog};
use ccl::learn::strategy::Strategy;
use ccl::learn::triplet::batch_hard_triplet;
use ccl::model::encoder::Encoder;
use ccl::model::pointnet::TNet;
use ccl::model::pointnetvlad::PointNetVladConfig;
use ccl::model::{backbone, checkpoint, head::ProjectionHead, Backbone, Network};
use common::{backends, matrix, toy_scans, vector_case};
use rand::{Rng, SeedableRng};

fn flex() -> Device {
    BackendKind::Flex.device().unwrap()
}

fn random_clouds(b: usize, n: usize, seed: u64) -> Vec<f32> {
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..b * n * 3).map(|_| r.gen_range(-1.0..1.0)).collect()
}

fn tensor3(data: &[f32], b: usize, n: usize, device: &Device) -> Tensor<3> {
    Tensor::from_data(TensorData::new(data.to_vec(), [b, n, 3]), device)
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .unwrap()
}

fn small(device: &Device) -> Backbone {
    init_backbone(backbone("pointnetvlad-small").unwrap(), device, 3)
}

#[test]
fn batch_hard_triplet_matches_reference() {
    let case = vector_case("batch_hard_triplet");
    let i = &case["inputs"];
    let emb = matrix(&i["embeddings"]);
    let n = emb.len();
    let mask = |key: &str| -> Vec<bool> {
        i[key]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|r| r.as_array().unwrap().iter().map(|b| b.as_bool().unwrap()))
            .collect()
    };
    let (pos, neg_nn) = (mask("positives"), mask("non_negatives"));
    let neg: Vec<bool> = neg_nn.iter().map(|b| !b).collect();
    let margin = i["margin"].as_f64().unwrap() as f32;
    let device = flex();
    let x = Tensor::<2>::from_data(
        TensorData::new(
            emb.iter().flatten().map(|v| *v as f32).collect::<Vec<_>>(),
            [n, emb[0].len()],
        ),
        &device,
    );
    for (swap, key) in [(true, "loss_swap"), (false, "loss_no_swap")] {
        let (loss, stats) = batch_hard_triplet(x.clone(), &pos, &neg, margin, swap);
        let got = loss.into_scalar::<f32>() as f64;
        let want = case["expected"][key].as_f64().unwrap();
        assert!(
            (got - want).abs() < 1e-4 * want.abs().max(1.0),
            "{key}: {got} vs {want}"
        );
        assert_eq!(
            stats.anchors_used as u64,
            case["expected"]["anchors_used"].as_u64().unwrap()
        );
    }
}

#[test]
fn shapes_and_permutation_invariance() {
    let device = flex();
    let model = small(&device).valid();
    let (b, n) = (3, 1024);
    let data = random_clouds(b, n, 1);
    let out = model.forward(tensor3(&data, b, n, &device));
    assert_eq!(out.dims(), [3, 256]);
    let head = ProjectionHead::new(256, 128, &device).valid();
    assert_eq!(head.forward(out.clone()).dims(), [3, 128]);
    // Reverse the point order of every cloud: the descriptor must not change.
    let mut permuted = data.clone();
    for c in 0..b {
        for p in 0..n {
            for a in 0..3 {
                permuted[(c * n + p) * 3 + a] = data[(c * n + (n - 1 - p)) * 3 + a];
            }
        }
    }
    let again = model.forward(tensor3(&permuted, b, n, &device));
    for (x, y) in values(out).iter().zip(values(again)) {
        assert!((x - y).abs() < 1e-4, "{x} vs {y}");
    }
}

/// The network without T-Nets is the demo network with both T-Nets taken out, nothing else.
#[test]
fn the_network_without_t_nets_is_the_small_network_less_both_t_nets() {
    let device = flex();
    let config = PointNetVladConfig::small();
    let tnet = |k| TNet::new(k, &config.tnet_points, &config.tnet_fc, &device).num_params();
    let whole = small(&device).num_params();
    let probe =
        Backbone::PointNetVlad(PointNetVladConfig::small_without_transforms().init(&device));
    assert_eq!(probe.num_params(), whole - tnet(3) - tnet(config.mlp1[1]));
    let data = random_clouds(2, 1024, 4);
    let out = values(probe.valid().forward(tensor3(&data, 2, 1024, &device)));
    assert_eq!(out.len(), 2 * 256);
    assert!(out.iter().all(|v| v.is_finite()));
}

#[test]
fn paper_pointnetvlad_has_its_published_size() {
    let (code, stdout, stderr) = common::ccl(&["model", "summary", "pointnetvlad"]);
    assert_eq!(code, 0, "{stderr}");
    let n: f64 = stdout
        .lines()
        .find_map(|l| l.strip_prefix("parameters: "))
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    assert!((n - 19.8e6).abs() / 19.8e6 < 0.02, "{n} parameters");
    // And exactly ccl's own configuration of it (pointnetvlad-small's too).
    assert_eq!(n, 19_798_857.0);
    let small = (backbone("pointnetvlad-small").unwrap().build)(&flex()).num_params();
    assert_eq!(small, 1_257_177);
}

#[test]
fn checkpoint_round_trip_and_wrong_architecture() {
    let device = flex();
    let model = small(&device);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.bpk");
    checkpoint::save(&model, "pointnetvlad-small", &path).unwrap();
    let loaded = checkpoint::load(&path, "pointnetvlad-small", &device).unwrap();
    let data = random_clouds(2, 1024, 5);
    let a = values(model.valid().forward(tensor3(&data, 2, 1024, &device)));
    let b = values(loaded.valid().forward(tensor3(&data, 2, 1024, &device)));
    assert_eq!(a, b);
    assert_eq!(
        checkpoint::meta(&path).unwrap().backbone,
        "pointnetvlad-small"
    );
    let err = checkpoint::load(&path, "pointnetvlad", &device)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("m.bpk") && err.contains("does not fit backbone `pointnetvlad`"),
        "{err}"
    );
}

/// One fine-tuning step of `model` on `set`.
fn fine_tune(
    model: Backbone,
    device: &Device,
    set: &TrainingSet,
    cfg: &TrainingConfig,
    points: usize,
    seed: u64,
) -> TrainLog {
    let strategy = Strategy::default();
    let mut learner = ContinualLearner::new(
        Encoder::new(model, false, device),
        strategy,
        cfg.clone(),
        points,
        device,
    );
    learner.train_step(set, 0, seed, false).unwrap()
}

fn toy_config() -> TrainingConfig {
    toml::from_str(
        "epochs = 1\npairs_per_batch = 8\n[optimizer]\nkind = \"adam\"\nlearning_rate = 0.001\n",
    )
    .unwrap()
}

/// The tests that run in one child process (see [`common::isolated`]).
const ISOLATED: &[&str] = &[
    "same_seed_same_loss_sequence",
    "backends_agree_on_descriptors_and_a_training_step",
];

/// In a child process, one test at a time: the device's random generator is one per process, and a test
/// running beside this one would draw from it between the two runs.
#[test]
fn same_seed_same_loss_sequence() {
    common::isolated(ISOLATED, "same_seed_same_loss_sequence", || {
        let (set, tuples) = toy_set(40);
        let data = TrainingSet::single("toy", &set, &tuples);
        let device = flex().autodiff();
        let run = || fine_tune(small(&device), &device, &data, &toy_config(), 1024, 11).losses;
        let (a, b) = (run(), run());
        assert!(a.len() >= 4);
        assert_eq!(a, b);
        assert!(a.iter().all(|l| l.is_finite()));
    });
}

#[test]
fn backends_agree_on_descriptors_and_a_training_step() {
    common::isolated(
        ISOLATED,
        "backends_agree_on_descriptors_and_a_training_step",
        || {
            let reference = small(&flex());
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("ref.bpk");
            checkpoint::save(&reference, "pointnetvlad-small", &path).unwrap();
            let data = random_clouds(4, 1024, 2);
            // Eight places: exactly one batch of eight pairs, i.e. one training step.
            let (set, tuples) = toy_set(8);
            let step = TrainingSet::single("toy", &set, &tuples);
            let mut cfg = toy_config();
            cfg.augment = false;
            let mut outputs: Vec<(BackendKind, Vec<f32>, f64)> = vec![];
            for kind in backends() {
                let device = kind.device().unwrap();
                let model = checkpoint::load(&path, "pointnetvlad-small", &device).unwrap();
                let desc = values(model.valid().forward(tensor3(&data, 4, 1024, &device)));
                let train = device.clone().autodiff();
                let model = checkpoint::load(&path, "pointnetvlad-small", &train).unwrap();
                let log = fine_tune(model, &train, &step, &cfg, 256, 5);
                assert_eq!(log.losses.len(), 1);
                outputs.push((kind, desc, log.losses[0]));
            }
            let (_, d0, l0) = &outputs[0];
            for (kind, d, l) in &outputs[1..] {
                let worst = common::max_abs_diff(d0, d);
                assert!(worst < 1e-4, "{kind:?}: descriptors differ by {worst}");
                assert!(
                    (l0 - l).abs() < 1e-4 * l0.abs().max(1.0),
                    "{kind:?}: first loss {l} vs {l0}"
                );
            }
        },
    );
}

#[test]
fn unavailable_backends_and_unknown_names_are_clear_errors() {
    #[cfg(not(feature = "cuda"))]
    {
        let e = BackendKind::Cuda.device().err().unwrap().to_string();
        assert!(e.contains("cuda") && e.contains("--features cuda"), "{e}");
    }
    let e = backbone("pointnetvlda").err().unwrap().to_string();
    assert!(e.contains("pointnetvlad-small"), "{e}");
    // On the command line, a name the registry lacks is refused with the names it has.
    let (code, _, stderr) = common::ccl(&["model", "summary", "nope"]);
    assert_eq!(code, 2);
    assert!(
        stderr.contains("invalid value 'nope'") && stderr.contains("minkloc3d-small"),
        "{stderr}"
    );
}

/// A tiny training set: `places` places 30 m apart in a line, two scans each, random clouds.
fn toy_set(places: usize) -> (ScanSet, Tuples) {
    let set = toy_scans(places, 30.0, 1024, 0.2, 9);
    let tuples = Tuples::build(&set.positions(), 10.0, 50.0);
    (set, tuples)
}

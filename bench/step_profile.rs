//! Where a PointNetVLAD training step goes, stage by stage: forward + backward of each stage
//! (the time of the network cut after it, less the time of the network cut before it), with
//! ccl's fused flex operations (BatchNorm + ReLU, the 1×1 convolution, NetVLAD's softmax and
//! weighted sums) and with Burn's compositions, in one run.
//!
//! `cargo run --release --example step_profile -- [small|paper] [batch] [backend]`

use burn::tensor::{Device, Distribution, Tensor};
use ccl::backend::BackendKind;
use ccl::model::netvlad::NetVlad;
use ccl::model::pointnet::{SharedMlp, TNet};
use ccl::model::pointnetvlad::PointNetVladConfig;
use ccl::ops::flex_op::set_fused;
use std::time::Instant;

#[global_allocator]
static ALLOCATOR: ccl::allocator::MiMalloc = ccl::allocator::MiMalloc;

const REPEATS: usize = 7;

/// PointNetVLAD's forward (as `PointNetVlad::forward`), stopped after `stages` stages.
struct Stages {
    input_transform: TNet,
    mlp1: SharedMlp,
    feature_transform: TNet,
    mlp2: SharedMlp,
    vlad: NetVlad,
}

const NAMES: [&str; 7] = [
    "input T-Net",
    "input transform",
    "per-point MLP 1",
    "feature T-Net",
    "feature transform",
    "per-point MLP 2",
    "NetVLAD + gating",
];

impl Stages {
    fn new(c: &PointNetVladConfig, device: &Device) -> Stages {
        let f = c.mlp1[1];
        Stages {
            input_transform: TNet::new(3, &c.tnet_points, &c.tnet_fc, device),
            mlp1: SharedMlp::new(&[3, c.mlp1[0], c.mlp1[1]], device),
            feature_transform: TNet::new(f, &c.tnet_points, &c.tnet_fc, device),
            mlp2: SharedMlp::new(&[f, c.mlp2[0], c.mlp2[1], c.mlp2[2]], device),
            vlad: NetVlad::new(c.mlp2[2], c.clusters, c.output, device),
        }
    }

    /// The sum of the output after `stages` stages (a scalar to differentiate).
    fn run(&self, clouds: Tensor<3>, stages: usize) -> Tensor<1> {
        let x = clouds.swap_dims(1, 2);
        let t = self.input_transform.forward(x.clone());
        if stages == 1 {
            return t.sum();
        }
        let x = t.swap_dims(1, 2).matmul(x);
        if stages == 2 {
            return x.sum();
        }
        let x = self.mlp1.forward(x);
        if stages == 3 {
            return x.sum();
        }
        let t = self.feature_transform.forward(x.clone());
        if stages == 4 {
            return t.sum() + x.sum();
        }
        let x = t.swap_dims(1, 2).matmul(x);
        if stages == 5 {
            return x.sum();
        }
        let x = self.mlp2.forward(x);
        if stages == 6 {
            return x.sum();
        }
        self.vlad.forward(x).sum()
    }
}

/// The fastest of `REPEATS` forward + backward passes through the first `stages` stages, in ms.
fn time(model: &Stages, clouds: &Tensor<3>, stages: usize) -> f64 {
    let _ = model.run(clouds.clone(), stages).backward();
    (0..REPEATS)
        .map(|_| {
            let start = Instant::now();
            let grads = model.run(clouds.clone(), stages).backward();
            drop(grads);
            start.elapsed().as_secs_f64() * 1e3
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    ccl::allocator::keep_freed_memory();
    ccl::backend::gemm_on_calling_threads();
    let args: Vec<String> = std::env::args().collect();
    let config = match args.get(1).map(String::as_str) {
        Some("paper") => PointNetVladConfig::paper(),
        _ => PointNetVladConfig::small(),
    };
    let batch: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(32);
    let kind = match args.get(3).map(String::as_str) {
        Some("ndarray") => BackendKind::Ndarray,
        Some("wgpu") => BackendKind::Wgpu,
        _ => BackendKind::Flex,
    };
    let device = kind.device().unwrap().autodiff();
    let model = Stages::new(&config, &device);
    let clouds = Tensor::<3>::random(
        [batch, config.points, 3],
        Distribution::Uniform(-1.0, 1.0),
        &device,
    );
    let mut columns = Vec::new();
    for fused in [false, true] {
        set_fused(fused);
        let cumulative: Vec<f64> = (1..=NAMES.len())
            .map(|k| time(&model, &clouds, k))
            .collect();
        columns.push(cumulative);
    }
    println!(
        "{} × {} points, forward + backward per stage (ms, fastest of {REPEATS})",
        batch, config.points
    );
    println!("| stage | Burn's compositions | fused | ");
    println!("|---|---|---|");
    for (k, name) in NAMES.iter().enumerate() {
        let stage = |c: &Vec<f64>| c[k] - if k == 0 { 0.0 } else { c[k - 1] };
        println!(
            "| {name} | {:.1} | {:.1} |",
            stage(&columns[0]),
            stage(&columns[1])
        );
    }
    let last = NAMES.len() - 1;
    println!(
        "| whole network | {:.1} | {:.1} |",
        columns[0][last], columns[1][last]
    );
}

//! Where a MinkLoc3D pass spends its time: quantisation, kernel maps, and the forward and
//! backward of every sparse convolution, timed separately on a batch of LiDAR-like clouds
//! (the bench's scenes).
//!
//! `cargo run --release --example sparse_timing -- [flex|ndarray|wgpu] [batch] [points]`

use burn::module::Module;
use burn::tensor::{Device, Distribution, Tensor, TensorData};
use ccl::backend::BackendKind;
use ccl::model::Network;
use ccl::ops::sparse::kernel_map::MapKind;
use ccl::ops::sparse::{quantize, sparse_conv, sparse_conv_transpose, SparseTensor};
use ccl::rng::stream;
use std::time::Instant;

#[global_allocator]
static ALLOCATOR: ccl::allocator::MiMalloc = ccl::allocator::MiMalloc;

fn millis(start: Instant) -> f64 {
    start.elapsed().as_secs_f64() * 1000.0
}

fn sync(device: &Device, t: Tensor<2>) {
    let _ = t.into_data();
    let _ = device.sync();
}

fn main() {
    ccl::allocator::keep_freed_memory();
    ccl::backend::gemm_on_calling_threads();
    let args: Vec<String> = std::env::args().collect();
    let kind = match args.get(1).map(String::as_str) {
        Some("ndarray") => BackendKind::Ndarray,
        Some("wgpu") => BackendKind::Wgpu,
        _ => BackendKind::Flex,
    };
    let batch: usize = args.get(2).and_then(|v| v.parse().ok()).unwrap_or(8);
    let points: usize = args.get(3).and_then(|v| v.parse().ok()).unwrap_or(4096);
    let device = kind.device().unwrap();
    let mut rng = stream(7, &[1]);
    let clouds: Vec<Vec<[f32; 3]>> = (0..batch)
        .map(|_| ccl::bench::scene(points, &mut rng))
        .collect();
    let refs: Vec<&[[f32; 3]]> = clouds.iter().map(Vec::as_slice).collect();

    let train = device.clone().autodiff();
    let start = Instant::now();
    let x = quantize(&refs, 0.01, &train).unwrap();
    println!(
        "quantise {batch} × {points} points: {:.1} ms, {} voxels",
        millis(start),
        x.coords().len()
    );

    // MinkLoc3D's convolutions: (input stride, kernel, kind, C_in, C_out).
    let layers = [
        (1, 5, MapKind::Same, 1, 32),
        (1, 2, MapKind::Down, 32, 32),
        (2, 3, MapKind::Same, 32, 32),
        (2, 3, MapKind::Same, 32, 32),
        (2, 2, MapKind::Down, 32, 32),
        (4, 3, MapKind::Same, 32, 64),
        (4, 3, MapKind::Same, 64, 64),
        (4, 2, MapKind::Down, 64, 64),
        (8, 3, MapKind::Same, 64, 64),
        (8, 3, MapKind::Same, 64, 64),
        (8, 2, MapKind::Up, 256, 256),
    ];
    let build = |x: &SparseTensor| {
        layers
            .iter()
            .map(|&(s, k, kind, _, _)| x.context.map(s, k, kind))
            .collect::<Vec<_>>()
    };
    let start = Instant::now();
    let maps = build(&x);
    let first = millis(start);
    // Later batches: the first one also pays for the thread pool and fresh pages.
    let mut later = 0.0;
    for _ in 0..3 {
        let again = quantize(&refs, 0.01, &train).unwrap();
        let start = Instant::now();
        build(&again);
        later += millis(start) / 3.0;
    }
    println!("kernel maps (all levels): {later:.1} ms ({first:.1} ms for the first batch)");

    let (mut forward, mut backward) = (0.0, 0.0);
    for (&(s, k, kind, cin, cout), map) in layers.iter().zip(&maps) {
        let features = Tensor::<2>::random(
            [map.pairs.in_len, cin],
            Distribution::Normal(0.0, 1.0),
            &train,
        );
        let weight = Tensor::<3>::random(
            [k * k * k, cin, cout],
            Distribution::Normal(0.0, 1.0),
            &train,
        )
        .require_grad();
        let input = SparseTensor {
            features,
            stride: s,
            context: x.context.clone(),
        };
        let layer = || match kind {
            MapKind::Up => sparse_conv_transpose(&input, weight.clone(), k),
            MapKind::Same => sparse_conv(&input, weight.clone(), k, 1),
            MapKind::Down => sparse_conv(&input, weight.clone(), k, 2),
        };
        // One warm-up, then the mean of three timed repetitions.
        let (mut f, mut b) = (0.0, 0.0);
        for rep in 0..4 {
            let t = Instant::now();
            sync(&device, layer().features.without_autodiff());
            let f1 = millis(t);
            let t = Instant::now();
            let grads = layer().features.powi_scalar(2).sum().backward();
            let _ = weight.grad(&grads).map(|g| g.into_data());
            let b1 = millis(t) - f1;
            if rep > 0 {
                f += f1 / 3.0;
                b += b1 / 3.0;
            }
        }
        println!(
            "stride {s} kernel {k} {cin:>3}→{cout:<3}: {:>7} → {:>7} rows, {:>8} pairs ({:>8} padded, {} buckets): forward {f:6.1} ms, backward {b:6.1} ms",
            map.pairs.in_len,
            map.pairs.out_len,
            map.pairs(),
            map.padded_pairs(),
            map.buckets().len()
        );
        forward += f;
        backward += b;
    }
    println!("total: forward {forward:.1} ms, backward {backward:.1} ms");

    let model = (ccl::model::backbone("minkloc3d").unwrap().build)(&device).valid();
    let data: Vec<f32> = clouds.iter().flatten().flatten().copied().collect();
    let input =
        || Tensor::<3>::from_data(TensorData::new(data.clone(), [batch, points, 3]), &device);
    sync(&device, model.forward(input()));
    let t = Instant::now();
    sync(&device, model.forward(input()));
    println!(
        "whole MinkLoc3D forward (maps included): {:.1} ms",
        millis(t)
    );
}

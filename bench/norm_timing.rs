//! Times the fused BatchNorm + ReLU alone, forward and backward, in training and inference,
//! on the activations of pointnetvlad-small ([B, C, N]) and of the sparse backbones ([M, C]).
//!
//! `cargo run --release --example norm_timing`

use burn::nn::BatchNormConfig;
use burn::tensor::{Device, Distribution, Tensor};
use std::time::Instant;

#[global_allocator]
static ALLOCATOR: ccl::allocator::MiMalloc = ccl::allocator::MiMalloc;

/// Milliseconds per call of the forward and of the backward (training only), over 20 calls.
fn time<const D: usize>(shape: [usize; D], train: bool) -> (f64, f64) {
    let device = if train {
        Device::flex().autodiff()
    } else {
        Device::flex()
    };
    let bn = BatchNormConfig::new(shape[1]).init(&device);
    let x = Tensor::<D>::random(shape, Distribution::Normal(0.0, 1.0), &device);
    let (mut forward, mut backward) = (0.0, 0.0);
    for i in 0..21 {
        // A tensor of its own, which inference normalises in place.
        let x = x.clone().add_scalar(0.0);
        // Training keeps x for its gradient; inference hands it over, as a network does.
        let kept = train.then(|| x.clone().require_grad());
        let input = kept.clone().unwrap_or(x);
        let start = Instant::now();
        let y = ccl::ops::norm::batch_norm(&bn, input, true);
        let f = start.elapsed().as_secs_f64();
        let start = Instant::now();
        if let Some(x) = kept {
            let grads = y.sum().backward();
            let _ = x.grad(&grads);
        }
        if i > 0 {
            forward += f;
            backward += start.elapsed().as_secs_f64();
        }
    }
    (forward * 50.0, backward * 50.0)
}

fn main() {
    ccl::allocator::keep_freed_memory();
    ccl::backend::run_on_pool(|| {
        let report = |name: String| {
            move |[(infer, _), (train, back)]: [(f64, f64); 2]| {
                println!(
                    "{name:<16} inference {infer:>6.2} ms, training forward {train:>6.2} ms, backward {back:>6.2} ms"
                )
            }
        };
        for (rows, c) in [(16000, 64), (4000, 128)] {
            report(format!("[{rows}, {c}]"))([false, true].map(|t| time([rows, c], t)));
        }
        for c in [16, 64, 256] {
            report(format!("[32, {c}, 1024]"))([false, true].map(|t| time([32, c, 1024], t)));
        }
    });
}

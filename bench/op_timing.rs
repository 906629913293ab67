//! Times single tensor operations on a backend, to see where a training step goes.
//!
//! `cargo run --release --example op_timing -- flex`

use burn::tensor::{Distribution, Tensor};
use ccl::backend::BackendKind;
use std::time::Instant;

#[global_allocator]
static ALLOCATOR: ccl::allocator::MiMalloc = ccl::allocator::MiMalloc;

fn time(label: &str, device: &burn::tensor::Device, f: impl Fn() -> Tensor<2>) {
    let _ = f().into_data();
    let start = Instant::now();
    for _ in 0..5 {
        let _ = f().into_data();
    }
    let _ = device.sync();
    println!(
        "{label:<40} {:>8.2} ms",
        start.elapsed().as_secs_f64() * 200.0
    );
}

fn main() {
    ccl::allocator::keep_freed_memory();
    ccl::backend::gemm_on_calling_threads();
    let kind = match std::env::args().nth(1).as_deref() {
        Some("ndarray") => BackendKind::Ndarray,
        Some("wgpu") => BackendKind::Wgpu,
        _ => BackendKind::Flex,
    };
    let device = kind.device().unwrap();
    let (m, c) = (32768, 1024);
    let x = Tensor::<2>::random([m, c], Distribution::Normal(0.0, 1.0), &device);
    let w = Tensor::<2>::random([128, c], Distribution::Normal(0.0, 1.0), &device);
    let a = Tensor::<2>::random([m, 128], Distribution::Normal(0.0, 1.0), &device);
    let ones = Tensor::<2>::ones([1, m], &device);
    time("matmul [32768,128]x[128,1024]", &device, || {
        a.clone().matmul(w.clone())
    });
    time("sum_dim(0) [32768,1024]", &device, || x.clone().sum_dim(0));
    time("ones·x (sum over rows by matmul)", &device, || {
        ones.clone().matmul(x.clone())
    });
    time("sum_dim(1) [32768,1024]", &device, || x.clone().sum_dim(1));
    time("x + x", &device, || x.clone() + x.clone());
    time("x * 2 + 1", &device, || x.clone() * 2.0 + 1.0);
    time("relu", &device, || {
        burn::tensor::activation::relu(x.clone())
    });
    time("x - mean_row (broadcast)", &device, || {
        x.clone() - ones.clone().matmul(x.clone())
    });
    time("max_dim(1) of [8,4096,1024]", &device, || {
        x.clone().reshape([8, 4096, c]).max_dim(1).reshape([8, c])
    });
    time("powi_scalar(2)", &device, || x.clone().powi_scalar(2));
    let xt = x
        .clone()
        .reshape([8, 4096, c])
        .swap_dims(1, 2)
        .reshape([8 * c, 4096]);
    let _ = xt.clone().into_data();
    time("max_dim(1) of contiguous [8192,4096]", &device, || {
        xt.clone().max_dim(1)
    });
    time("swap_dims copy [8,4096,1024]", &device, || {
        x.clone()
            .reshape([8, 4096, c])
            .swap_dims(1, 2)
            .reshape([8 * c, 4096])
            * 1.0
    });
    time("halving max_pair tree", &device, || {
        let mut t = x.clone().reshape([8, 4096, c]);
        let mut n = 4096;
        while n > 1 {
            n /= 2;
            let a = t.clone().slice([0..8, 0..n, 0..c]);
            let b = t.slice([0..8, n..2 * n, 0..c]);
            t = a.max_pair(b);
        }
        t.reshape([8, c])
    });
}

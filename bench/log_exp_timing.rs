//! Times GeM's inner loop, x^p = 2^(p·log2 max(x, ε)) summed over rows, through
//! `ccl::ops::log2_exp2` and through simdeez's `log2_u35` / `exp2_u35`, side by side on one
//! thread, and measures both against f64 over the values GeM meets.
//!
//! `cargo run --release --example log_exp_timing`

use ccl::ops::log2_exp2::{exp2, log2};
use simdeez::math::SimdMathF32Core;
use simdeez::prelude::*;
use simdeez::simd_runtime_generate;
use std::time::Instant;

simd_runtime_generate!(
    /// Σ over rows of max(x, ε)^p per channel, into `sums`; `ours` picks the functions.
    fn power_sums(xs: &[f32], c: usize, p: f32, ours: bool, sums: &mut [f32]) {
        let (pv, eps) = (S::Vf32::set1(p), S::Vf32::set1(1e-6));
        for row in xs.chunks(c) {
            for at in (0..c).step_by(S::Vf32::WIDTH) {
                let x = S::Vf32::load_from_slice(&row[at..]).max(eps);
                let v = if ours {
                    exp2::<S>(log2::<S>(x) * pv)
                } else {
                    (x.log2_u35() * pv).exp2_u35()
                };
                (S::Vf32::load_from_slice(&sums[at..]) + v).copy_to_slice(&mut sums[at..]);
            }
        }
    }
);

fn main() {
    // minkloc3d-small's pooled rows at batch 32: 22,691 rows of 256 channels, a third zero
    // (after a ReLU), the rest up to 3.3.
    let (m, c) = (22_691, 256);
    let xs: Vec<f32> = (0..m * c)
        .map(|i| match i % 3 {
            0 => 0.0,
            _ => ((i * 7919) % 1000) as f32 / 300.0,
        })
        .collect();
    for round in 1..=3 {
        for (name, ours) in [("ccl::ops::log2_exp2", true), ("simdeez", false)] {
            let mut sums = vec![0.0; c];
            let start = Instant::now();
            for _ in 0..5 {
                power_sums(&xs, c, 3.0, ours, &mut sums);
            }
            let ns = start.elapsed().as_secs_f64() * 1e9 / (5 * m * c) as f64;
            println!("round {round}: {name:<20} {ns:.2} ns a value");
        }
    }
    // Accuracy of max(x, ε)^p against f64, x from ε to 1e4, p from 1 to 6.
    let probe: Vec<f32> = (0..16 * 625).map(|i| 1e-6 * 1.0023f32.powi(i)).collect();
    for (name, ours) in [("ccl::ops::log2_exp2", true), ("simdeez", false)] {
        let mut worst = 0.0f64;
        for p in [1.0f32, 2.0, 3.0, 4.5, 6.0] {
            for x in probe.chunks(16) {
                let mut v = vec![0.0; 16];
                power_sums(x, 16, p, ours, &mut v);
                for (&x, &v) in x.iter().zip(&v) {
                    let exact = (x as f64).powf(p as f64);
                    worst = worst.max((v as f64 - exact).abs() / exact);
                }
            }
        }
        println!("{name:<20} x^p, worst relative error {worst:.2e}");
    }
}

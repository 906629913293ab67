//! Times one offset's products of a sparse convolution both ways, on one thread with hot
//! caches: read where the rows lie (`ccl::ops::sparse::pair_products`), and gathered into a
//! block, multiplied by `matrixmultiply` and added back row by row; in GFLOP/s, for the
//! widths of minkloc3d-small and logg3d-small.
//!
//! `cargo run --release --example pair_products_timing`

use ccl::ops::sparse::pair_products::{add_pair_products, padded};
use std::time::Instant;

/// Pairs per call: the fused convolution's block.
const PAIRS: usize = 128;

fn main() {
    let rows = 30_000;
    for (cin, cout) in [
        (32, 32),
        (32, 64),
        (64, 64),
        (64, 256),
        (81, 81),
        (163, 163),
    ] {
        let src: Vec<f32> = (0..rows * cin).map(|i| (i % 17) as f32 * 0.1).collect();
        let w: Vec<f32> = (0..cin * cout).map(|i| (i % 13) as f32 * 0.01).collect();
        let padded_w = padded(&w, cout);
        let mut dst = vec![0.0f32; rows * cout];
        // Scattered rows, as a kernel map's pairs are.
        let from: Vec<i64> = (0..PAIRS).map(|j| ((j * 7919) % rows) as i64).collect();
        let to: Vec<usize> = (0..PAIRS).map(|j| (j * 104_729) % rows).collect();
        let reps = (400_000_000 / (PAIRS * cin * cout)).max(10);
        let gflops = |start: Instant| {
            (2 * PAIRS * cin * cout * reps) as f64 / start.elapsed().as_secs_f64() / 1e9
        };
        let mut line = format!("{cin:>3} -> {cout:<3}");
        for round in 1..=3 {
            let direct = {
                // Each pair's output row, taken out of the whole once (the rows are distinct).
                let mut taken: Vec<Option<&mut [f32]>> =
                    dst.chunks_exact_mut(cout).map(Some).collect();
                let mut out: Vec<&mut [f32]> = to
                    .iter()
                    .map(|&o| taken[o].take().expect("distinct rows"))
                    .collect();
                let start = Instant::now();
                for _ in 0..reps {
                    add_pair_products(&src, cin, &from, &padded_w, cout, &mut out);
                }
                gflops(start)
            };
            let (mut gathered, mut products) =
                (vec![0.0f32; PAIRS * cin], vec![0.0f32; PAIRS * cout]);
            let start = Instant::now();
            for _ in 0..reps {
                for (g, &r) in gathered.chunks_exact_mut(cin).zip(&from) {
                    g.copy_from_slice(&src[r as usize * cin..][..cin]);
                }
                // SAFETY: the three buffers hold [PAIRS, cin], [cin, cout] and [PAIRS, cout].
                unsafe {
                    matrixmultiply::sgemm(
                        PAIRS,
                        cin,
                        cout,
                        1.0,
                        gathered.as_ptr(),
                        cin as isize,
                        1,
                        w.as_ptr(),
                        cout as isize,
                        1,
                        0.0,
                        products.as_mut_ptr(),
                        cout as isize,
                        1,
                    );
                }
                for (p, &o) in products.chunks_exact(cout).zip(&to) {
                    dst[o * cout..][..cout]
                        .iter_mut()
                        .zip(p)
                        .for_each(|(d, &v)| *d += v);
                }
            }
            let gathered = gflops(start);
            line += &format!(" | round {round}: direct {direct:5.1}, gathered {gathered:5.1}");
        }
        println!("{line}");
    }
}

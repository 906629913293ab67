//! Times exact retrieval at the paper's scale: 3,000 queries against 25,000 database
//! descriptors of 256 dimensions, top 250 (1 %) each.
//!
//! `cargo run --release --example retrieval_speed`

use ccl::eval::knn::{top_n_scored, Descriptors};
use std::time::Instant;

fn main() {
    let (db, q, dim) = (25_000usize, 3_000usize, 256usize);
    let mut state = 1u64;
    let data: Vec<f32> = (0..(db + q) * dim)
        .map(|_| {
            state = ccl::rng::mix(state);
            (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        })
        .collect();
    let desc = Descriptors::new(dim, data);
    let database: Vec<usize> = (0..db).collect();
    let queries: Vec<usize> = (db..db + q).collect();
    let start = Instant::now();
    let top = top_n_scored(&desc, &database, &queries, db / 100, &|_, _| true);
    let s = start.elapsed().as_secs_f64();
    assert_eq!(top.len(), q);
    let gflop = 2.0 * (db * q * dim) as f64 / 1e9;
    println!(
        "{q} queries × {db} database × {dim} dims, top {}: {s:.2} s ({:.1} GFLOP/s in the distance products, {} threads)",
        db / 100,
        gflop / s,
        rayon::current_num_threads()
    );
}

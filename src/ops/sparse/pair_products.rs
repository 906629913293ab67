//! The inner loop of the fused sparse convolution: dst[to[j]] += src[from[j]] · W for one
//! offset's pairs, read from and added into the rows where they lie.
//!
//! Through a general matrix product the pairs' rows are first copied into a block, the block
//! and W are copied again into the product's packed layout, and the products are written to a
//! buffer and then added row by row. Here four pairs at a time keep their output columns in
//! registers, two vectors wide, while the input channels run: each step reads one row of W
//! and one value of each pair's input row, and the sums go straight into the output rows.
//! W's rows are padded to whole vectors, so a width such as LoGG3D-Net's 20 or 61 runs at the
//! vectors' speed to its last column. Every group reads all of W, so this pays where W stays
//! in L1 (the fused convolution sends larger weights through the matrix product).

use simdeez::prelude::*;
use simdeez::simd_runtime_generate;

/// Pairs whose output columns are held in registers at once.
const PAIRS: usize = 4;

/// The multiple of columns a weight row is padded to, with zeros (the widest vectors, AVX-512's
/// 16 lanes): the last columns of a row are a whole vector too.
pub const PAD: usize = 16;

/// The width of a padded row of `columns` values.
pub fn padded_width(columns: usize) -> usize {
    columns.div_ceil(PAD) * PAD
}

/// `w` [rows, cout] row-major, each row padded with zeros to a multiple of [`PAD`] columns.
pub fn padded(w: &[f32], cout: usize) -> Vec<f32> {
    let stride = padded_width(cout);
    let mut out = vec![0.0; w.len() / cout.max(1) * stride];
    for (o, w) in out.chunks_exact_mut(stride).zip(w.chunks_exact(cout)) {
        o[..cout].copy_from_slice(w);
    }
    out
}

simd_runtime_generate!(
    /// rows[j] += src[from[j]] · w for every j; `src` rows of `cin` values, `w` [cin, cout]
    /// as [`padded`] gives it, each of `rows` `cout` wide; at the widest vectors the CPU has.
    pub fn add_pair_products(
        src: &[f32],
        cin: usize,
        from: &[i64],
        w: &[f32],
        cout: usize,
        rows: &mut [&mut [f32]],
    ) {
        assert_eq!(from.len(), rows.len());
        let stride = padded_width(cout);
        assert_eq!(w.len(), cin * stride, "a padded [cin, cout] weight");
        let input = |r: i64| &src[r as usize * cin..][..cin];
        let mut groups = rows.chunks_exact_mut(PAIRS);
        let mut starts = from.chunks_exact(PAIRS);
        for (out, from) in (&mut groups).zip(&mut starts) {
            let x: [&[f32]; PAIRS] = std::array::from_fn(|r| input(from[r]));
            add_group::<S, PAIRS>(x, (w, stride), cout, out);
        }
        for (out, &from) in groups.into_remainder().iter_mut().zip(starts.remainder()) {
            add_group::<S, 1>([input(from)], (w, stride), cout, std::slice::from_mut(out));
        }
    }
);

/// out[r] += x[r] · w for the R rows of one group: columns two vectors at a time, then one;
/// the last vector may reach past `cout` into the padding, and only its first columns are added.
#[inline(always)]
fn add_group<S: Simd, const R: usize>(
    x: [&[f32]; R],
    w: (&[f32], usize),
    cout: usize,
    out: &mut [&mut [f32]],
) {
    let lanes = S::Vf32::WIDTH;
    let mut c0 = 0;
    while c0 + 2 * lanes <= cout {
        columns::<S, R, 2>(x, w, (c0, 2 * lanes), out);
        c0 += 2 * lanes;
    }
    while c0 < cout {
        columns::<S, R, 1>(x, w, (c0, lanes.min(cout - c0)), out);
        c0 += lanes;
    }
}

/// out[r][c0..c0 + n] += x[r] · w[.., c0..c0 + n] for the R rows of a group, from V vectors
/// of columns (n ≤ V vectors' lanes).
#[inline(always)]
fn columns<S: Simd, const R: usize, const V: usize>(
    x: [&[f32]; R],
    (w, stride): (&[f32], usize),
    (c0, n): (usize, usize),
    out: &mut [&mut [f32]],
) {
    let lanes = S::Vf32::WIDTH;
    let cin = x[0].len();
    let x = x.map(|row| &row[..cin]);
    let mut acc = [[S::Vf32::zeroes(); V]; R];
    for (ci, row) in w.chunks_exact(stride).take(cin).enumerate() {
        let row = &row[c0..c0 + V * lanes];
        let wv: [S::Vf32; V] = std::array::from_fn(|v| S::Vf32::load_from_slice(&row[v * lanes..]));
        for r in 0..R {
            let b = S::Vf32::set1(x[r][ci]);
            for v in 0..V {
                acc[r][v] = b.mul_add(wv[v], acc[r][v]);
            }
        }
    }
    for r in 0..R {
        let o = &mut out[r][c0..c0 + n];
        if n == V * lanes {
            for v in 0..V {
                let o = &mut o[v * lanes..];
                (S::Vf32::load_from_slice(o) + acc[r][v]).copy_to_slice(o);
            }
        } else {
            let mut sums = [0.0f32; PAD];
            acc[r][0].copy_to_slice(&mut sums[..lanes]);
            o.iter_mut().zip(sums).for_each(|(o, s)| *o += s);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against a triple loop, at the widest vectors this CPU has and one lane at a time: every
    /// path (groups of four pairs and the pairs after them; two vectors of columns, one, and a
    /// last vector only partly inside the row) for the widths of every vector size.
    #[test]
    fn every_path_adds_the_products_a_triple_loop_adds() {
        let value = |i: usize, salt: usize| ((i * 7919 + salt * 104_729) % 1000) as f32 / 500.0;
        for (cin, cout) in [(1, 32), (5, 7), (32, 32), (3, 27), (20, 51), (64, 81)] {
            for pairs in [0, 3, 4, 9] {
                let src: Vec<f32> = (0..40 * cin).map(|i| value(i, 1)).collect();
                let w: Vec<f32> = (0..cin * cout).map(|i| value(i, 2) - 1.0).collect();
                let padded_w = padded(&w, cout);
                let from: Vec<i64> = (0..pairs).map(|j| ((j * 17 + 3) % 40) as i64).collect();
                let start: Vec<f32> = (0..pairs * cout).map(|i| value(i, 3)).collect();
                let mut want = start.clone();
                for (j, &i) in from.iter().enumerate() {
                    for c in 0..cout {
                        let x = &src[i as usize * cin..][..cin];
                        want[j * cout + c] += (0..cin).map(|k| x[k] * w[k * cout + c]).sum::<f32>();
                    }
                }
                for wide in [true, false] {
                    let mut got = start.clone();
                    let mut rows: Vec<&mut [f32]> = got.chunks_exact_mut(cout).collect();
                    match wide {
                        true => add_pair_products(&src, cin, &from, &padded_w, cout, &mut rows),
                        false => {
                            add_pair_products_scalar(&src, cin, &from, &padded_w, cout, &mut rows)
                        }
                    }
                    for (g, e) in got.iter().zip(&want) {
                        assert!(
                            (g - e).abs() <= 1e-4 * (1.0 + e.abs()),
                            "{cin}x{cout}, {pairs} pairs"
                        );
                    }
                }
            }
        }
    }
}

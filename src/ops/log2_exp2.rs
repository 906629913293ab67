//! The base-2 logarithm and exponential of a vector of f32, for the fused operations whose time
//! they are: GeM's powers x^p = 2^(p·log2 x) and attention's softmax.
//!
//! simdeez's `log2_u35` and `exp2_u35` take about 3× as long on an AVX2 core, at no better
//! accuracy (`cargo run --release --example log_exp_timing` times the two side by side and
//! measures both against f64): they check every vector's lanes against their domains one by
//! one. These are the textbook reductions, with no branch, written so that the coefficients
//! say what they are: log2 x = e + 2·atanh((m − 1)/(m + 1))·log2 e for x = 2^e·m, m in
//! [√½, √2), by its series to t⁹; 2^y = 2^n·e^(f·ln 2) for y = n + f, |f| ≤ ½, by the
//! exponential's series to f⁷.

use simdeez::prelude::*;

/// log2 of each lane, for positive normal numbers (as GeM's max(x, ε) is): zero, negative and
/// subnormal lanes give meaningless values, +∞ gives 128.
#[inline(always)]
pub fn log2<S: Simd>(x: S::Vf32) -> S::Vf32 {
    let bits = x.bitcast_i32();
    let exponent = (bits.shr(23) - S::Vi32::set1(127)).cast_f32();
    let mantissa = ((bits & S::Vi32::set1(0x007f_ffff)) | S::Vi32::set1(0x3f80_0000)).bitcast_f32();
    let above = mantissa.cmp_gt(S::Vf32::set1(std::f32::consts::SQRT_2));
    let mantissa = above.blendv(mantissa, mantissa * S::Vf32::set1(0.5));
    let exponent = exponent + (above & S::Vf32::set1(1.0));
    let one = S::Vf32::set1(1.0);
    let t = (mantissa - one) / (mantissa + one);
    let t2 = t * t;
    let mut series = S::Vf32::set1(1.0 / 9.0);
    for k in [7.0, 5.0, 3.0, 1.0] {
        series = series.mul_add(t2, S::Vf32::set1(1.0 / k));
    }
    let log2_e = S::Vf32::set1(2.0 * std::f32::consts::LOG2_E);
    (series * t).mul_add(log2_e, exponent)
}

/// 2^f = e^(f·ln 2) = Σ (ln 2)ᵏ / k! · fᵏ: the coefficients, k = 0 to 7.
const EXP2_SERIES: [f32; 8] = [
    1.0,
    std::f32::consts::LN_2,
    0.240_226_5,
    0.055_504_11,
    0.009_618_129,
    0.001_333_355_8,
    0.000_154_035_3,
    0.000_015_252_734,
];

/// 2^y of each lane, for every y but NaN: under −149 it rounds to 0 (subnormals on the way, as
/// `f32::exp2` gives them), over 128 it is +∞.
#[inline(always)]
pub fn exp2<S: Simd>(y: S::Vf32) -> S::Vf32 {
    let y = y.max(S::Vf32::set1(-150.0)).min(S::Vf32::set1(128.0));
    let whole = y.round();
    let mut series = S::Vf32::set1(EXP2_SERIES[7]);
    for &c in EXP2_SERIES[..7].iter().rev() {
        series = series.mul_add(y - whole, S::Vf32::set1(c));
    }
    // 2^n as two normal powers 2^(n − h) · 2^h, h = ⌊n / 2⌋, each exponent in [−75, 64], so
    // that a result under 2^−126 is rounded once, by the last product, as a subnormal.
    let half = (whole * S::Vf32::set1(0.5)).floor();
    let power = |k: S::Vf32| (k.cast_i32() + S::Vi32::set1(127)).shl(23).bitcast_f32();
    series * power(whole - half) * power(half)
}

#[cfg(test)]
mod tests {
    use super::*;
    use simdeez::simd_runtime_generate;

    simd_runtime_generate!(
        /// `log2` (or `exp2`) of every value, a vector at a time; the length a multiple of 16.
        fn each(values: &[f32], logarithm: bool) -> Vec<f32> {
            let mut out = vec![0.0; values.len()];
            let lanes = S::Vf32::WIDTH;
            for (o, v) in out.chunks_mut(lanes).zip(values.chunks(lanes)) {
                let v = S::Vf32::load_from_slice(v);
                let y = if logarithm {
                    log2::<S>(v)
                } else {
                    exp2::<S>(v)
                };
                y.copy_to_slice(o);
            }
            out
        }
    );

    /// Both at the widest vectors this CPU has and one lane at a time.
    fn both_widths(values: &[f32], logarithm: bool) -> [Vec<f32>; 2] {
        [each(values, logarithm), each_scalar(values, logarithm)]
    }

    #[test]
    fn log2_is_within_two_ulp_of_the_exact_value() {
        let xs: Vec<f32> = (0..16 * 4000)
            .map(|i| f32::MIN_POSITIVE * 1.0014f32.powi(i))
            .collect();
        assert!(xs.last().is_some_and(|&x| x > 1e36));
        for out in both_widths(&xs, true) {
            for (&x, &y) in xs.iter().zip(&out) {
                let exact = (x as f64).log2();
                // An absolute bound near x = 1, where log2 x crosses zero.
                let bound = 2.0 * f32::EPSILON as f64 * exact.abs().max(1.0);
                assert!(
                    (y as f64 - exact).abs() <= bound,
                    "log2 {x} = {y}, not {exact}"
                );
            }
        }
    }

    #[test]
    fn exp2_is_within_two_ulp_of_the_exact_value() {
        let ys: Vec<f32> = (0..16 * 5000)
            .map(|i| -126.0 + i as f32 * 0.003_162)
            .collect();
        assert!(ys.last().is_some_and(|&y| y > 126.5 && y <= 127.0));
        for out in both_widths(&ys, false) {
            for (&y, &v) in ys.iter().zip(&out) {
                let exact = (y as f64).exp2();
                let error = (v as f64 - exact).abs() / exact;
                assert!(
                    error <= 2.0 * f32::EPSILON as f64,
                    "2^{y} = {v}, not {exact}"
                );
            }
        }
    }

    #[test]
    fn exp2_rounds_to_subnormals_zero_and_infinity_as_f32_does() {
        let ys = [
            -126.5,
            -140.25,
            -149.0,
            -149.7,
            -150.0,
            -200.0,
            f32::NEG_INFINITY,
            127.5,
            127.999,
            128.0,
            300.0,
            f32::INFINITY,
            -0.0,
            0.5,
            -0.5,
            1.0,
        ];
        for out in both_widths(&ys, false) {
            for (&y, &v) in ys.iter().zip(&out) {
                let want = y.exp2();
                let near = (v - want).abs() <= 2.0 * f32::EPSILON * want + f32::from_bits(1);
                assert!(v == want || near, "2^{y} = {v}, not {want}");
            }
        }
    }

    #[test]
    fn the_exponential_series_coefficients_are_ln2_to_the_k_over_k_factorial() {
        let mut want = 1.0f64;
        for (k, &c) in EXP2_SERIES.iter().enumerate() {
            assert_eq!(c, want as f32, "k = {k}");
            want *= std::f64::consts::LN_2 / (k + 1) as f64;
        }
    }

    #[test]
    fn log2_of_exact_powers_of_two_is_exact() {
        let xs: Vec<f32> = (0..16).map(|i| 2f32.powi(4 * i - 30)).collect();
        for out in both_widths(&xs, true) {
            for (i, &y) in out.iter().enumerate() {
                assert_eq!(y, (4 * i as i32 - 30) as f32);
            }
        }
    }
}

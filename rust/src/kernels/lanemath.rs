//! Lane versions of the trigonometry the kernels need, in f32, written in the [`Simd`] operations only
//! (so that every lane set gives the same bits).

use super::simd::Simd;
use crate::fastmath::ATAN_POLY_F32;
use std::f32::consts::{FRAC_PI_2, PI};

/// The angle of the vector `(x, y)` in `[0, 2 pi)` (`atan2(y, x)`, wrapped), from the polynomial
/// `atan` on the octant: absolute error below `1e-6` (`kernels::tree`'s tests bound it for its use).
/// The zero vector gives 0; NaN gives NaN.
#[inline(always)]
pub(crate) fn angle<S: Simd>(x: S::F, y: S::F) -> S::F {
    let (ax, ay) = (S::abs(x), S::abs(y));
    let (lo, hi) = (S::min(ax, ay), S::max(ax, ay));
    let a = S::div(lo, hi);
    let s = S::mul(a, a);
    let mut p = S::splat(ATAN_POLY_F32[7]);
    for &c in ATAN_POLY_F32[..7].iter().rev() {
        p = S::add(S::mul(p, s), S::splat(c));
    }
    let mut r = S::mul(a, p);
    r = S::select(S::lt(ax, ay), S::sub(S::splat(FRAC_PI_2), r), r);
    r = S::select(S::lt(x, S::splat(0.0)), S::sub(S::splat(PI), r), r);
    S::select(S::lt(y, S::splat(0.0)), S::sub(S::splat(2.0 * PI), r), r)
}

/// `pi/2` in two parts for the reduction: `HI` has 8 significant bits, so `k HI` is exact for `k <= 4`.
const PIO2_HI: f32 = 1.570_312_5;
const PIO2_LO: f32 = 4.838_268e-4;

/// `(sin x, cos x)` for `x` in `[0, 2 pi]`: reduction to `[-pi/4, pi/4]` and Taylor polynomials to
/// `x^9` and `x^8` (remainders below `2e-9` and `3e-8`); absolute error below `3e-7` (tested).
#[inline(always)]
pub(crate) fn sin_cos<S: Simd>(x: S::F) -> (S::F, S::F) {
    let k = S::floor(S::add(S::mul(x, S::splat(2.0 / PI)), S::splat(0.5)));
    let r = S::sub(S::sub(x, S::mul(k, S::splat(PIO2_HI))), S::mul(k, S::splat(PIO2_LO)));
    let r2 = S::mul(r, r);
    let sin = S::add(r, S::mul(S::mul(r, r2), horner::<S>(r2, &[-1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0, 1.0 / 362880.0])));
    let cos = horner::<S>(r2, &[1.0, -0.5, 1.0 / 24.0, -1.0 / 720.0, 1.0 / 40320.0]);
    // Quadrant q = k mod 4 (exact in f32): odd q swaps sine and cosine; q >= 2 negates the sine,
    // q in {1, 2} the cosine.
    let q = S::sub(k, S::mul(S::splat(4.0), S::floor(S::mul(k, S::splat(0.25)))));
    let d2 = S::abs(S::sub(q, S::splat(2.0)));
    let swap = S::and(S::ge(d2, S::splat(0.5)), S::lt(d2, S::splat(1.5)));
    let (s, c) = (S::select(swap, cos, sin), S::select(swap, sin, cos));
    let zero = S::splat(0.0);
    let s = S::select(S::ge(q, S::splat(2.0)), S::sub(zero, s), s);
    let c = S::select(S::lt(S::abs(S::sub(q, S::splat(1.5))), S::splat(1.0)), S::sub(zero, c), c);
    (s, c)
}

/// `sum cs[i] x^i` by Horner's rule. (Functions, not closures, throughout the kernels: a closure does
/// not inherit its caller's target features, and the intrinsics in it would not be inlined.)
#[inline(always)]
fn horner<S: Simd>(x: S::F, cs: &[f32]) -> S::F {
    let mut p = S::splat(cs[cs.len() - 1]);
    for &c in cs[..cs.len() - 1].iter().rev() {
        p = S::add(S::mul(p, x), S::splat(c));
    }
    p
}

#[cfg(test)]
mod tests {
    use super::super::simd::Portable;
    use super::*;

    #[test]
    fn sin_cos_and_angle_error_bounds() {
        let n = 1_000_000;
        let (mut es, mut ea): (f64, f64) = (0.0, 0.0);
        for k in (0..=n).step_by(8) {
            let xs: [f32; 8] = std::array::from_fn(|l| (2.0 * std::f64::consts::PI * (k + l).min(n) as f64 / n as f64) as f32);
            let (s, c) = sin_cos::<Portable>(xs);
            for l in 0..8 {
                let x = xs[l] as f64;
                es = es.max((s[l] as f64 - x.sin()).abs()).max((c[l] as f64 - x.cos()).abs());
            }
            // Angles of the points (cos x, sin x) at many radii.
            let scale = [1e-20f32, 1e-3, 1.0, 7.0, 1e20][k % 5];
            let (cx, cy): ([f32; 8], [f32; 8]) = (
                std::array::from_fn(|l| (xs[l] as f64).cos() as f32 * scale),
                std::array::from_fn(|l| (xs[l] as f64).sin() as f32 * scale),
            );
            let a = angle::<Portable>(cx, cy);
            for l in 0..8 {
                let exact = (cy[l] as f64).atan2(cx[l] as f64).rem_euclid(2.0 * std::f64::consts::PI);
                let mut d = a[l] as f64 - exact;
                d -= (d / (2.0 * std::f64::consts::PI)).round() * 2.0 * std::f64::consts::PI;
                ea = ea.max(d.abs());
            }
        }
        assert!(es < 3e-7, "sin/cos error {es:e}");
        assert!(ea < 1e-6, "angle error {ea:e}");
    }
}

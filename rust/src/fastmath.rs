//! Branch-free polynomial `sin`/`cos` (f64) and `atan` (f32) for the sampling kernels.
//!
//! libm's `sin_cos` costs about as much as a whole depth-8 tree walk, and it cannot be vectorised;
//! these can. Each states its domain and its error bound, and the tests check the bound.

use std::f64::consts::FRAC_PI_2;

/// `pi/2` split in two for Cody-Waite reduction: `HI` has 33 significant bits, so `k * HI` is exact
/// for the quadrant counts `k <= 4` used here.
const PIO2_HI: f64 = 1.570_796_326_734_125_6;
const PIO2_LO: f64 = 6.077_100_506_506_192e-11;

/// `1 / n!` for the Taylor series of `sin` and `cos` on `[-pi/4, pi/4]`: truncated after `x^15` and
/// `x^16`, the remainders are below `5e-17` and `3e-18`.
const INV_FACT: [f64; 17] = [
    1.0,
    1.0,
    1.0 / 2.0,
    1.0 / 6.0,
    1.0 / 24.0,
    1.0 / 120.0,
    1.0 / 720.0,
    1.0 / 5040.0,
    1.0 / 40320.0,
    1.0 / 362880.0,
    1.0 / 3628800.0,
    1.0 / 39916800.0,
    1.0 / 479001600.0,
    1.0 / 6227020800.0,
    1.0 / 87178291200.0,
    1.0 / 1307674368000.0,
    1.0 / 20922789888000.0,
];

/// `(sin x, cos x)` for `x` in `[0, 2 pi]` (and up to `2^52`, less accurately), absolute error below `4e-16`
/// (tested against libm). Outside that range the reduction loses accuracy; the kernels never go there.
#[inline(always)]
pub fn sin_cos(x: f64) -> (f64, f64) {
    // Truncation is floor for the non-negative argument (and, unlike `floor` without SSE4.1, no
    // libm call).
    let k = ((x * (1.0 / FRAC_PI_2) + 0.5) as i64) as f64;
    let r = (x - k * PIO2_HI) - k * PIO2_LO;
    let r2 = r * r;
    let s = r + r * r2 * sin_tail(r2);
    let c = cos_series(r2);
    // Quadrant k (mod 4): (sin, cos) of x are those of r swapped (odd k) and negated, done with
    // the sign bit so that no branch depends on the (random) quadrant.
    let q = (k as i64 as u64) & 3;
    // The swap as a mask on the bits: with `if`, LLVM branches on it.
    let swap = (q & 1).wrapping_neg();
    let (sb, cb) = (s.to_bits(), c.to_bits());
    let (a, b) = ((sb & !swap) | (cb & swap), (cb & !swap) | (sb & swap));
    let sin_neg = (q >> 1) << 63;
    let cos_neg = ((q ^ (q >> 1)) & 1) << 63;
    (f64::from_bits(a ^ sin_neg), f64::from_bits(b ^ cos_neg))
}

/// `(sin r - r) / r^3` from its series in `r2 = r^2`: `-1/3! + r2/5! - ...`, to `r^15`, in Estrin's
/// order (pairs, then pairs of pairs) so that the dependency chain is 3 multiply-adds deep, not 7.
#[inline(always)]
fn sin_tail(r2: f64) -> f64 {
    let r4 = r2 * r2;
    let a = -INV_FACT[3] + INV_FACT[5] * r2;
    let b = -INV_FACT[7] + INV_FACT[9] * r2;
    let c = -INV_FACT[11] + INV_FACT[13] * r2;
    let d = -INV_FACT[15];
    (a + b * r4) + (c + d * r4) * (r4 * r4)
}

/// `cos r` from its series in `r2 = r^2`, to `r^16`, in Estrin's order.
#[inline(always)]
fn cos_series(r2: f64) -> f64 {
    let r4 = r2 * r2;
    let r8 = r4 * r4;
    let a = 1.0 - INV_FACT[2] * r2;
    let b = INV_FACT[4] - INV_FACT[6] * r2;
    let c = INV_FACT[8] - INV_FACT[10] * r2;
    let d = INV_FACT[12] - INV_FACT[14] * r2;
    ((a + b * r4) + (c + d * r4) * r8) + INV_FACT[16] * (r8 * r8)
}

/// `atan(a) = a * P(a^2)` on `[0, 1]` in f32, weighted least squares: error of the polynomial below
/// `4e-8`, of its f32 evaluation below `1.3e-7` (tested).
pub const ATAN_POLY_F32: [f32; 8] = [
    0.999_999_34,
    -0.333_298_62,
    0.199_465_68,
    -0.139_086_34,
    0.096_422_03,
    -0.055_912_357,
    0.021_862_952,
    -0.004_054_560_3,
];

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn sin_cos_matches_libm_on_its_domain() {
        let mut worst: f64 = 0.0;
        let n = 2_000_000;
        for k in 0..=n {
            let x = 2.0 * PI * k as f64 / n as f64;
            for x in [x, x + 1e-13, (x - 1e-13).max(0.0)] {
                let (s, c) = sin_cos(x);
                let (s0, c0) = x.sin_cos();
                worst = worst.max((s - s0).abs()).max((c - c0).abs());
            }
        }
        // Quadrant edges, where the reduction switches.
        for k in 0..=4 {
            for dx in [0.0, 1e-15, -1e-15, 1e-9, -1e-9] {
                let x = (k as f64 * FRAC_PI_2 + dx).max(0.0);
                let (s, c) = sin_cos(x);
                let (s0, c0) = x.sin_cos();
                worst = worst.max((s - s0).abs()).max((c - c0).abs());
            }
        }
        assert!(worst < 4e-16, "{worst:e}");
    }

    #[test]
    fn atan_poly_f32_error_bound() {
        let mut worst: f64 = 0.0;
        for k in 0..=1_000_000 {
            let a = (k as f64 / 1e6) as f32;
            let s = a * a;
            let mut p = ATAN_POLY_F32[7];
            for &c in ATAN_POLY_F32[..7].iter().rev() {
                p = p * s + c;
            }
            worst = worst.max(((a * p) as f64 - (a as f64).atan()).abs());
        }
        assert!(worst < 1.3e-7, "{worst:e}");
    }
}

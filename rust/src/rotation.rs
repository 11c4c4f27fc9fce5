//! The rotation of SH coefficients from a lat-long map's own frame into the emitter frame.
//!
//! **What it computes.** The projection ([`crate::projection`]) integrates the map in its *map frame*,
//! whose +z is the map's pole (emitter-local +y): `d' = R d = (d.z, d.x, d.y)`. The contract's basis
//! has its polar axis along the emitter's +z, so the coefficients `c` of `f(d) = f'(R d)` are needed.
//! A rotation keeps each band `l`: `c_l = M^l c'_l`, with `M^l` a `(2l+1) x (2l+1)` orthogonal matrix.
//!
//! **How.** `R` is a rotation by `pi/2` about `y` after one by `pi/2` about `z`, and in this basis
//! `M^l = Z^l(-pi/2) Y^l`, where `Z^l(a)` turns each pair `(c_{l,m}, c_{l,-m})` by `m a` (entries
//! `0, +-1` here) and `Y^l` is the real form of Wigner's small `d^l(pi/2)`:
//!
//! * `Y_{00} = D_{00}`, `Y_{m0} = sqrt2 D_{m0}`, `Y_{0m'} = (1 + s) D_{0m'} / sqrt2`,
//! * `Y_{m m'} = (1 + s) D_{m m'}`, `Y_{-m,-m'} = (1 - s) D_{m m'}` (`m, m' > 0`),
//!
//! with `D_{m m'} = d^l_{m' m}(pi/2)` and `s = (-1)^(l + m + m')`; cosine and sine rows do not mix,
//! and half of each block is zero. (The signs are those of this crate's basis, Dr.Jit's; the tests tie
//! the formula to an exact quadrature of `f' o R`.)
//!
//! `d^l_{m m'}(pi/2)` runs up in `l` for each `(m, m')` by the three-term recurrence of Jacobi
//! polynomials (at `cos(beta) = 0`),
//! `(l-1) q_l(m) q_l(m') d^l = -(2l-1) m m' d^(l-1) - l q_(l-1)(m) q_(l-1)(m') d^(l-2)`,
//! `q_l(m) = sqrt(l^2 - m^2)`, from `d^(l0)` at `l0 = max(m, m')` in closed form. Like the Legendre
//! recurrence it is stable upwards (the tests reach order 128 at `1e-13` of the quadrature); the
//! general-rotation recurrence of Ivanic and Ruedenberg is not (its error reached 1e-5 at order 128).
//!
//! **Cost.** `O(order^3 / 3)` recurrence steps and as many multiply-adds, with `O(order^2)` memory
//! (nothing is stored per band): order 74 in about a millisecond, where the quadrature over the
//! emitter's Gauss grid cost `O(order^4 / 8)` (12 ms at order 74, 67-100 ms at 128, 2 threads).

use crate::basis::num_coeffs;
use rayon::prelude::*;
use std::f64::consts::SQRT_2;

/// The emitter-frame coefficients of order `order` of `f(d) = f'(d.z, d.x, d.y)` from those of `f'`
/// (`map_frame`, at least `num_coeffs(order)` of them).
pub fn map_frame_to_emitter(map_frame: &[f64], order: usize) -> Vec<f64> {
    assert!(map_frame.len() >= num_coeffs(order), "{} map-frame coefficients are fewer than order {order} needs", map_frame.len());
    let q = RecurrenceTable::new(order);
    // Row pair (+m, -m) of every band, one task per m: disjoint outputs, so the result does not
    // depend on the scheduling. rows[m][l] = (e_{l,+m}, e_{l,-m}), e = Y c'.
    let rows: Vec<Vec<(f64, f64)>> = (0..=order).into_par_iter().map(|m| y_rows(map_frame, order, m, &q)).collect();
    let mut out = vec![0.0; num_coeffs(order)];
    for (l, &(zonal, _)) in rows[0].iter().enumerate() {
        let base = l * (l + 1);
        out[base] = zonal;
        for m in 1..=l {
            let (plus, minus) = rows[m][l];
            // Z(-pi/2): the pair turns by -m pi/2.
            let (c, s) = [(1.0, 0.0), (0.0, -1.0), (-1.0, 0.0), (0.0, 1.0)][m % 4];
            out[base + m] = c * plus - s * minus;
            out[base - m] = c * minus + s * plus;
        }
    }
    out
}

/// `q_l(m) = sqrt(l^2 - m^2)` for `m <= l <= order`, and the starts `sqrt(C(2a, a+b)) / 2^a`
/// (`d^a_{a,b}(pi/2)` up to sign) for `b <= a <= order`.
struct RecurrenceTable {
    order: usize,
    q: Vec<f64>,
    start: Vec<f64>,
}

impl RecurrenceTable {
    fn new(order: usize) -> Self {
        let tri = |a: usize| a * (a + 1) / 2;
        let mut q = vec![0.0; tri(order + 1)];
        let mut start = vec![0.0; tri(order + 1)];
        for a in 0..=order {
            for m in 0..=a {
                q[tri(a) + m] = (((a - m) * (a + m)) as f64).sqrt();
            }
            // sqrt(C(2a, 2a)) / 2^a, then down in b: C(2a, a+b-1) = C(2a, a+b) (a+b) / (a-b+1).
            let mut s = 0.5f64.powi(a as i32);
            start[tri(a) + a] = s;
            for b in (1..=a).rev() {
                s *= (((a + b) as f64) / ((a - b + 1) as f64)).sqrt();
                start[tri(a) + b - 1] = s;
            }
        }
        RecurrenceTable { order, q, start }
    }

    #[inline]
    fn q(&self, l: usize, m: usize) -> f64 {
        self.q[l * (l + 1) / 2 + m]
    }

    #[inline]
    fn start(&self, a: usize, b: usize) -> f64 {
        self.start[a * (a + 1) / 2 + b]
    }
}

/// `(e_{l,+m}, e_{l,-m})` for `l = 0..=order` (zero below `m`), `e = Y c'`: the sums over `m'` of
/// `Y^l`'s rows `+m` and `-m` times the map-frame coefficients, `D_{m m'}` run up in `l` per `m'`.
fn y_rows(c: &[f64], order: usize, m: usize, t: &RecurrenceTable) -> Vec<(f64, f64)> {
    debug_assert!(t.order >= order);
    let mut rows = vec![(0.0, 0.0); order + 1];
    for mp in 0..=order {
        // D_{m m'} = d_{m' m}: at l0 = max(m, m'), d^{l0}_{a b} = (-1)^(a-b) sqrt(C(2 l0, l0 + b)) / 2^l0
        // for a = l0 >= b, and d_{b a} = (-1)^(a-b) d_{a b}.
        let (l0, mut d) = if mp >= m {
            (mp, if (mp - m).is_multiple_of(2) { 1.0 } else { -1.0 } * t.start(mp, m))
        } else {
            (m, t.start(m, mp))
        };
        let mut before = 0.0;
        for (l, row) in rows.iter_mut().enumerate().skip(l0) {
            if l > l0 {
                let next = if l == 1 {
                    0.0 // m = m' = 0: d^1_{00}(pi/2) = cos(pi/2)
                } else {
                    let lf = l as f64;
                    let down = (2.0 * lf - 1.0) * (m * mp) as f64 * d + lf * t.q(l - 1, m) * t.q(l - 1, mp) * before;
                    -down / ((lf - 1.0) * t.q(l, m) * t.q(l, mp))
                };
                (before, d) = (d, next);
            }
            let base = l * (l + 1);
            let even = (l + m + mp).is_multiple_of(2);
            match (m, mp) {
                (0, 0) => row.0 += d * c[base],
                (_, 0) => row.0 += SQRT_2 * d * c[base],
                (0, _) if even => row.0 += SQRT_2 * d * c[base + mp],
                (_, _) if even => row.0 += 2.0 * d * c[base + mp],
                (0, _) => {}
                (_, _) => row.1 += 2.0 * d * c[base - mp],
            }
        }
    }
    rows
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::basis::{from_z_phi, tri_index, BasisScratch, Legendre};
    use crate::quadrature::gauss_legendre;
    use std::f64::consts::PI;

    /// The oracle: `f' o R` evaluated point by point on the emitter frame's product quadrature (Gauss-
    /// Legendre in `z` times `2 order + 2` azimuths, exact for band-limited integrands of degree
    /// `2 order`) and projected. `O(order^4)`.
    fn rotate_by_quadrature(map_frame: &[f64], order: usize) -> Vec<f64> {
        let (nz, nphi) = (order + 1, 2 * order + 2);
        let (zs, ws) = gauss_legendre(nz);
        let mut scratch = BasisScratch::new(order);
        let leg = Legendre::new(order);
        let mut p = vec![0.0; crate::basis::tri_len(order)];
        let mut c = vec![0.0; num_coeffs(order)];
        for (&z, &wz) in zs.iter().zip(&ws) {
            let mut f = vec![0.0; 2 * order + 1];
            for j in 0..nphi {
                let phi = 2.0 * PI * j as f64 / nphi as f64;
                let d = from_z_phi(z, phi);
                let g = scratch.eval_sum(map_frame, [d[2], d[0], d[1]]) * 2.0 * PI / nphi as f64;
                f[order] += g;
                for m in 1..=order {
                    let (s, co) = (m as f64 * phi).sin_cos();
                    f[order + m] += g * SQRT_2 * co;
                    f[order - m] += g * SQRT_2 * s;
                }
            }
            leg.eval(z, ((1.0 - z) * (1.0 + z)).sqrt(), &mut p);
            for l in 0..=order {
                let base = l * (l + 1);
                c[base] += wz * p[tri_index(l, 0)] * f[order];
                for m in 1..=l {
                    let wp = wz * p[tri_index(l, m)];
                    c[base + m] += wp * f[order + m];
                    c[base - m] += wp * f[order - m];
                }
            }
        }
        c
    }

    fn test_coeffs(order: usize) -> Vec<f64> {
        (0..num_coeffs(order)).map(|i| ((i * 7919) % 13) as f64 / 13.0 - 0.5).collect()
    }

    #[test]
    fn matches_the_quadrature() {
        for order in [0usize, 1, 2, 3, 4, 5, 16, 17, 64, 127, 128] {
            let cp = test_coeffs(order);
            let a = map_frame_to_emitter(&cp, order);
            let b = rotate_by_quadrature(&cp, order);
            let scale = cp.iter().fold(0.0f64, |m, x| m.max(x.abs())) * (order as f64 + 1.0);
            assert!(a.iter().all(|x| x.is_finite()), "order {order}");
            let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
            assert!(worst <= 1e-13 * scale, "order {order}: {worst:e}");
        }
    }

    /// Each basis function of the map frame, rotated, is the basis function at the rotated direction:
    /// band by band, the columns of `M^l` (a one-hot input) reproduce `Y_{l m'}(R d)` pointwise.
    #[test]
    fn rotates_each_basis_function_pointwise() {
        let order = 9;
        let mut sc = BasisScratch::new(order);
        for i in 0..num_coeffs(order) {
            let mut cp = vec![0.0; num_coeffs(order)];
            cp[i] = 1.0;
            let c = map_frame_to_emitter(&cp, order);
            for k in 0..40 {
                let d = from_z_phi(-0.99 + 0.05 * k as f64, 0.61 * k as f64);
                let (a, b) = (sc.eval_sum(&c, d), sc.eval_sum(&cp, [d[2], d[0], d[1]]));
                assert!((a - b).abs() < 1e-13, "coefficient {i}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn is_orthogonal_at_high_order() {
        let order = 128;
        let cp = test_coeffs(order);
        let c = map_frame_to_emitter(&cp, order);
        for l in 0..=order {
            let band = l * l..(l + 1) * (l + 1);
            let (n0, n1): (f64, f64) = (cp[band.clone()].iter().map(|x| x * x).sum(), c[band].iter().map(|x| x * x).sum());
            assert!((n0 - n1).abs() <= 1e-13 * n0.max(1e-300) * (l as f64 + 1.0), "band {l}: {n0} vs {n1}");
        }
    }
}

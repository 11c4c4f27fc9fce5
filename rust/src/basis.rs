//! Real spherical-harmonic basis in Dr.Jit's convention.
//!
//! `Y_i(d)` with `i = l*(l+1) + m`, orthonormal over the unit sphere, polar axis +z:
//!
//! * `m = 0`: `Pbar_l^0(z)`
//! * `m > 0`: `sqrt(2) Pbar_l^m(z) cos(m phi)`
//! * `m < 0`: `sqrt(2) Pbar_l^|m|(z) sin(|m| phi)`
//!
//! where `Pbar_l^m = sqrt((2l+1)/(4 pi) (l-m)!/(l+m)!) P_l^m` is the fully normalised associated Legendre
//! function *with* the Condon-Shortley phase (SciPy's convention), `z = cos(theta) = d.z` and
//! `phi = atan2(d.y, d.x)`. This equals `dr.sh_eval` for every order it supports.
//!
//! The normalised functions are computed by the standard stable recurrences (diagonal, first off-diagonal,
//! then a three-term recurrence in `l`), which never form factorials and stay accurate to high order. The
//! factor `sin(theta)^m` is folded into the azimuthal terms as `Re/Im (x + i y)^m`, so that no division by
//! `sin(theta)` is needed and the poles need no special case.

use std::f64::consts::PI;

/// Largest SH order (maximum degree `l`) this crate accepts: at this bound a projection and a deep
/// warp take seconds, above it the cost and memory stop being sensible.
pub const MAX_ORDER: usize = 256;

/// Number of real SH coefficients up to and including degree `order`.
#[inline]
pub const fn num_coeffs(order: usize) -> usize {
    (order + 1) * (order + 1)
}

/// Flat index of `(l, m)` in Dr.Jit's layout.
#[inline]
pub const fn sh_index(l: usize, m: i64) -> usize {
    ((l * (l + 1)) as i64 + m) as usize
}

/// The order whose coefficient count is `n`, if `n` is a perfect square.
pub fn order_from_len(n: usize) -> Option<usize> {
    if n == 0 {
        return None;
    }
    let l = (n as f64).sqrt().round() as usize;
    (l * l == n).then(|| l - 1)
}

/// Index of `Pbar_l^m` (`0 <= m <= l`) in a triangular table.
#[inline]
pub const fn tri_index(l: usize, m: usize) -> usize {
    l * (l + 1) / 2 + m
}

/// Length of a triangular table up to `order`.
#[inline]
pub const fn tri_len(order: usize) -> usize {
    (order + 1) * (order + 2) / 2
}

/// Precomputed recurrence coefficients for the normalised associated Legendre functions up to `order`.
///
/// `eval_reduced(z, out)` fills `out[tri_index(l,m)] = Pbar_l^m(z) / sin(theta)^m`, a polynomial in `z`;
/// `eval(z, s, out)` multiplies the `sin(theta)^m = s^m` back in.
#[derive(Clone, Debug)]
pub struct Legendre {
    order: usize,
    /// `-sqrt((2m+1)/(2m))` for the diagonal `Pbar_m^m = diag[m] * s * Pbar_{m-1}^{m-1}`.
    diag: Vec<f64>,
    /// `(a_lm, b_lm)` of `Pbar_l^m = a_lm (z Pbar_{l-1}^m - b_lm Pbar_{l-2}^m)`, triangular layout.
    ab: Vec<(f64, f64)>,
}

impl Legendre {
    pub fn new(order: usize) -> Self {
        let mut diag = vec![0.0; order + 1];
        for (m, d) in diag.iter_mut().enumerate().skip(1) {
            let mf = m as f64;
            *d = -((2.0 * mf + 1.0) / (2.0 * mf)).sqrt();
        }
        let mut ab = vec![(0.0, 0.0); tri_len(order)];
        for l in 2..=order {
            for m in 0..l - 1 {
                let (lf, mf) = (l as f64, m as f64);
                let a = ((4.0 * lf * lf - 1.0) / (lf * lf - mf * mf)).sqrt();
                let lm1 = lf - 1.0;
                let b = ((lm1 * lm1 - mf * mf) / (4.0 * lm1 * lm1 - 1.0)).sqrt();
                ab[tri_index(l, m)] = (a, b);
            }
        }
        Self { order, diag, ab }
    }

    #[inline]
    pub fn order(&self) -> usize {
        self.order
    }

    /// `out[tri_index(l,m)] = Pbar_l^m(z) / s^m`, with `s = sin(theta)` left out.
    #[inline]
    pub fn eval_reduced(&self, z: f64, out: &mut [f64]) {
        let n = self.order;
        debug_assert!(out.len() >= tri_len(n));
        let mut pmm = 0.5 / PI.sqrt(); // Pbar_0^0 = 1/sqrt(4 pi)
        for m in 0..=n {
            if m > 0 {
                pmm *= self.diag[m];
            }
            out[tri_index(m, m)] = pmm;
            if m < n {
                let p1 = z * (2.0 * m as f64 + 3.0).sqrt() * pmm;
                out[tri_index(m + 1, m)] = p1;
                let (mut p_2, mut p_1) = (pmm, p1);
                for l in m + 2..=n {
                    let (a, b) = self.ab[tri_index(l, m)];
                    let p = a * (z * p_1 - b * p_2);
                    out[tri_index(l, m)] = p;
                    p_2 = p_1;
                    p_1 = p;
                }
            }
        }
    }

    /// `out[tri_index(l,m)][k] = Pbar_l^m(z[k])` for `N` points (`s[k] = sin(theta_k) >= 0`), their
    /// recurrences in lockstep as in [`Self::accumulate`].
    #[inline]
    pub fn eval_lanes<const N: usize>(&self, z: [f64; N], s: [f64; N], out: &mut [[f64; N]]) {
        debug_assert!(out.len() >= tri_len(self.order));
        self.lanes([1.0; N], z, s, |at, p, sm| out[at] = std::array::from_fn(|k| p[k] * sm[k]));
    }

    /// `out[tri_index(l,m)] += sum_k w[k] Pbar_l^m(z[k])` for `N` points `z[k] = cos(theta_k)`,
    /// `s[k] = sin(theta_k) >= 0`: the recurrences of the `N` points run in lockstep, so that the
    /// dependent multiply chain of each (the cost of one [`Self::eval`]) overlaps with the others'
    /// (a weight of 0 pads a group).
    #[inline]
    pub fn accumulate<const N: usize>(&self, z: [f64; N], s: [f64; N], w: [f64; N], out: &mut [f64]) {
        debug_assert!(out.len() >= tri_len(self.order));
        self.lanes(w, z, s, |at, p, wsm| out[at] += wsm.iter().zip(p).map(|(x, y)| x * y).sum::<f64>());
    }

    /// The recurrence of [`Self::eval_reduced`] for `N` points at once: `visit(tri_index(l, m), p, f)`
    /// for every `(l, m)` in the table's order, with `p[k]` the reduced `Pbar_l^m(z[k]) / s[k]^m` and
    /// `f[k] = f0[k] s[k]^m` the factor that makes it `f0[k] Pbar_l^m(z[k])`.
    #[inline(always)]
    fn lanes<const N: usize>(&self, f0: [f64; N], z: [f64; N], s: [f64; N], mut visit: impl FnMut(usize, &[f64; N], &[f64; N])) {
        let n = self.order;
        let mut pmm = [0.5 / PI.sqrt(); N];
        let mut f = f0;
        for m in 0..=n {
            if m > 0 {
                for k in 0..N {
                    pmm[k] *= self.diag[m];
                    f[k] *= s[k];
                }
            }
            visit(tri_index(m, m), &pmm, &f);
            if m < n {
                let c = (2.0 * m as f64 + 3.0).sqrt();
                let mut p_1: [f64; N] = std::array::from_fn(|k| z[k] * c * pmm[k]);
                visit(tri_index(m + 1, m), &p_1, &f);
                let mut p_2 = pmm;
                for l in m + 2..=n {
                    let (a, b) = self.ab[tri_index(l, m)];
                    let p: [f64; N] = std::array::from_fn(|k| a * (z[k] * p_1[k] - b * p_2[k]));
                    visit(tri_index(l, m), &p, &f);
                    p_2 = p_1;
                    p_1 = p;
                }
            }
        }
    }

    /// `out[tri_index(l,m)] = Pbar_l^m(z)` for `z = cos(theta)`, `s = sin(theta) >= 0`.
    #[inline]
    pub fn eval(&self, z: f64, s: f64, out: &mut [f64]) {
        self.eval_reduced(z, out);
        let mut sm = 1.0;
        for m in 1..=self.order {
            sm *= s;
            for l in m..=self.order {
                out[tri_index(l, m)] *= sm;
            }
        }
    }
}

/// `(Re, Im)` of `(x + i y)^m` for `m = 0..=order`: `s^m (cos(m phi), sin(m phi))`.
#[inline]
pub fn azimuthal_powers(x: f64, y: f64, order: usize, re: &mut [f64], im: &mut [f64]) {
    re[0] = 1.0;
    im[0] = 0.0;
    for m in 1..=order {
        re[m] = re[m - 1] * x - im[m - 1] * y;
        im[m] = re[m - 1] * y + im[m - 1] * x;
    }
}

/// Reusable scratch space for evaluating SH at many directions on one thread.
pub struct BasisScratch {
    legendre: Legendre,
    p: Vec<f64>,
    re: Vec<f64>,
    im: Vec<f64>,
}

impl BasisScratch {
    pub fn new(order: usize) -> Self {
        Self {
            legendre: Legendre::new(order),
            p: vec![0.0; tri_len(order)],
            re: vec![0.0; order + 1],
            im: vec![0.0; order + 1],
        }
    }

    #[inline]
    pub fn order(&self) -> usize {
        self.legendre.order()
    }

    /// All `(order+1)^2` basis values at the unit direction `d`, in Dr.Jit's layout.
    pub fn eval_basis(&mut self, d: [f64; 3], out: &mut [f64]) {
        let n = self.order();
        self.prepare(d);
        for l in 0..=n {
            out[sh_index(l, 0)] = self.p[tri_index(l, 0)];
            for m in 1..=l {
                let pm = std::f64::consts::SQRT_2 * self.p[tri_index(l, m)];
                out[l * (l + 1) + m] = pm * self.re[m];
                out[l * (l + 1) - m] = pm * self.im[m];
            }
        }
    }

    /// The reconstruction `sum_i c_i Y_i(d)` at the unit direction `d`.
    pub fn eval_sum(&mut self, coeffs: &[f64], d: [f64; 3]) -> f64 {
        let n = self.order();
        self.prepare(d);
        let mut zonal = 0.0;
        for l in 0..=n {
            zonal += coeffs[l * (l + 1)] * self.p[tri_index(l, 0)];
        }
        let mut rest = 0.0;
        for m in 1..=n {
            let (mut sc, mut ss) = (0.0, 0.0);
            for l in m..=n {
                let p = self.p[tri_index(l, m)];
                sc += coeffs[l * (l + 1) + m] * p;
                ss += coeffs[l * (l + 1) - m] * p;
            }
            rest += sc * self.re[m] + ss * self.im[m];
        }
        zonal + std::f64::consts::SQRT_2 * rest
    }

    #[inline]
    fn prepare(&mut self, d: [f64; 3]) {
        let n = self.order();
        self.legendre.eval_reduced(d[2], &mut self.p);
        azimuthal_powers(d[0], d[1], n, &mut self.re, &mut self.im);
    }
}

/// `(cos(theta), sin(theta), phi)` of a unit direction, `phi` in `[0, 2 pi)`.
#[inline]
pub fn to_spherical(d: [f64; 3]) -> (f64, f64, f64) {
    let z = d[2].clamp(-1.0, 1.0);
    let s = d[0].hypot(d[1]);
    let mut phi = d[1].atan2(d[0]);
    if phi < 0.0 {
        phi += 2.0 * PI;
    }
    if phi >= 2.0 * PI {
        phi = 0.0;
    }
    (z, s, phi)
}

/// Unit direction of `(z = cos(theta), phi)`; `sin(theta)` from `(1-z)(1+z)` keeps precision near the poles.
#[inline]
pub fn from_z_phi(z: f64, phi: f64) -> [f64; 3] {
    let s = ((1.0 - z) * (1.0 + z)).max(0.0).sqrt();
    let (sp, cp) = phi.sin_cos();
    [s * cp, s * sp, z]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quadrature::gauss_legendre;

    #[test]
    fn order_from_len_accepts_only_squares() {
        assert_eq!(order_from_len(1), Some(0));
        assert_eq!(order_from_len(16), Some(3));
        assert_eq!(order_from_len(0), None);
        assert_eq!(order_from_len(15), None);
        assert_eq!(order_from_len(17), None);
    }

    #[test]
    fn low_order_closed_forms() {
        // Closed forms of the first bands (with Condon-Shortley phase).
        let d = {
            let v = [0.3f64, -0.5, 0.7];
            let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            [v[0] / n, v[1] / n, v[2] / n]
        };
        let mut s = BasisScratch::new(2);
        let mut y = vec![0.0; 9];
        s.eval_basis(d, &mut y);
        let c0 = 0.5 / PI.sqrt();
        let c1 = (3.0 / (4.0 * PI)).sqrt();
        let expect = [
            c0,
            -c1 * d[1],
            c1 * d[2],
            -c1 * d[0],
            0.5 * (15.0 / PI).sqrt() * d[0] * d[1],
            -0.5 * (15.0 / PI).sqrt() * d[1] * d[2],
            0.25 * (5.0 / PI).sqrt() * (3.0 * d[2] * d[2] - 1.0),
            -0.5 * (15.0 / PI).sqrt() * d[0] * d[2],
            0.25 * (15.0 / PI).sqrt() * (d[0] * d[0] - d[1] * d[1]),
        ];
        for i in 0..9 {
            assert!((y[i] - expect[i]).abs() < 1e-15, "i={i}: {} vs {}", y[i], expect[i]);
        }
    }

    /// Orthonormality at order 128 on an exact product grid (Gauss-Legendre in z, uniform in phi). The
    /// azimuthal factors are exactly orthogonal on the uniform grid, so the Gram matrix is block
    /// diagonal in m; each block is checked in full, using the same Legendre values `eval_basis` uses.
    #[test]
    fn orthonormal_to_1e10_at_order_128() {
        let order = 128;
        let (zs, ws) = gauss_legendre(order + 1);
        let leg = Legendre::new(order);
        let mut tables = Vec::new();
        for &z in &zs {
            let mut p = vec![0.0; tri_len(order)];
            leg.eval(z, ((1.0 - z) * (1.0 + z)).sqrt(), &mut p);
            tables.push(p);
        }
        let mut worst: f64 = 0.0;
        for m in 0..=order {
            // Azimuthal norm of sqrt(2) cos(m phi) (or 1 for m = 0) over [0, 2pi) is 2 pi.
            let az = 2.0 * PI;
            for l1 in m..=order {
                for l2 in l1..=order {
                    let mut g = 0.0;
                    for (k, p) in tables.iter().enumerate() {
                        g += ws[k] * p[tri_index(l1, m)] * p[tri_index(l2, m)];
                    }
                    g *= az;
                    let e = if l1 == l2 { 1.0 } else { 0.0 };
                    worst = worst.max((g - e).abs());
                }
            }
        }
        assert!(worst < 1e-10, "worst Gram error {worst:e}");
        // And the full basis through eval_basis on the product grid, with every (i, j) pair, at order 24.
        let order = 24;
        let nphi = 2 * order + 2;
        let (zs, ws) = gauss_legendre(order + 1);
        let n = num_coeffs(order);
        let mut gram = vec![0.0; n * n];
        let mut sc = BasisScratch::new(order);
        let mut y = vec![0.0; n];
        for (k, &z) in zs.iter().enumerate() {
            for j in 0..nphi {
                let phi = 2.0 * PI * j as f64 / nphi as f64;
                sc.eval_basis(from_z_phi(z, phi), &mut y);
                let w = ws[k] * 2.0 * PI / nphi as f64;
                for a in 0..n {
                    for b in 0..n {
                        gram[a * n + b] += w * y[a] * y[b];
                    }
                }
            }
        }
        for a in 0..n {
            for b in 0..n {
                let e = if a == b { 1.0 } else { 0.0 };
                assert!((gram[a * n + b] - e).abs() < 1e-12, "({a},{b}) = {}", gram[a * n + b]);
            }
        }
    }

    #[test]
    fn no_overflow_at_max_order_near_poles() {
        let mut sc = BasisScratch::new(MAX_ORDER);
        let mut y = vec![0.0; num_coeffs(MAX_ORDER)];
        for z in [1.0, -1.0, 1.0 - 1e-15, 0.0, 0.999999] {
            sc.eval_basis(from_z_phi(z, 1.0), &mut y);
            assert!(y.iter().all(|v| v.is_finite()), "z = {z}");
            // |Y_l^0(pole)| = sqrt((2l+1)/(4pi)) is the largest any basis function gets.
            let bound = ((2 * MAX_ORDER + 1) as f64 / (4.0 * PI)).sqrt() * std::f64::consts::SQRT_2;
            assert!(y.iter().all(|v| v.abs() <= bound * (1.0 + 1e-12)));
        }
    }

    #[test]
    fn eval_sum_matches_basis_dot() {
        let order = 9;
        let n = num_coeffs(order);
        let coeffs: Vec<f64> = (0..n).map(|i| ((i * 37 % 11) as f64 - 5.0) / 7.0).collect();
        let mut sc = BasisScratch::new(order);
        let mut y = vec![0.0; n];
        for k in 0..20 {
            let d = from_z_phi(-1.0 + 0.1 * k as f64, 0.7 * k as f64);
            sc.eval_basis(d, &mut y);
            let dot: f64 = y.iter().zip(&coeffs).map(|(a, b)| a * b).sum();
            let s = sc.eval_sum(&coeffs, d);
            assert!((dot - s).abs() < 1e-13);
        }
    }
}

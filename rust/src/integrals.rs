//! Integrals of the SH reconstruction over rectangles of the area-preserving domain `(z, phi)`,
//! `z = cos(theta)` in [-1, 1], `phi` in [0, 2 pi), where `d(omega) = dz dphi`.
//!
//! The basis is separable there, so a rectangle's integral is
//! `sum_lm c_lm * Zint_l^|m|(z0, z1) * Phint_m(phi0, phi1)`. Both factors are computed directly over the
//! interval, never as differences of cumulative integrals, so deep (small) cells keep their relative
//! accuracy:
//!
//! * `Zint_l^m = int_{z0}^{z1} Pbar_l^m(z) dz`, substituted to `int Pbar_l^m(cos t) sin t dt` over the
//!   matching `theta` interval. The integrand is a trigonometric polynomial of degree `<= l+1` in `theta`
//!   (no square-root singularity at the poles, as there would be in `z` for odd `m`), integrated by a
//!   Gauss-Legendre rule sized by [`points_for_trig`] to double precision.
//! * `Phint_m` in closed form, `2 cos(m c) sin(m h) / m` (and its sine twin) with `c`, `h` the
//!   interval's centre and half-width, which has no cancellation for small intervals.

use crate::basis::{tri_index, tri_len, Legendre};
use crate::matmul::par_matmul;
use crate::quadrature::{points_for_trig, GaussCache};
use rayon::prelude::*;
use std::f64::consts::{PI, SQRT_2};

/// `out[tri_index(l,m)] = int Pbar_l^m(cos t) sin t dt` over `t` in `[t0, t1]` (`t0 <= t1`), i.e. the
/// integral over `z = cos t` from `cos(t1)` to `cos(t0)`.
pub fn legendre_integrals_theta(leg: &Legendre, t0: f64, t1: f64, cache: &mut GaussCache, out: &mut [f64]) {
    let order = leg.order();
    let len = tri_len(order);
    out[..len].fill(0.0);
    let width = t1 - t0;
    if width <= 0.0 {
        return;
    }
    let n = points_for_trig(order as f64 + 1.0, width);
    let (xs, ws) = cache.rule(n);
    let (c, h) = (0.5 * (t0 + t1), 0.5 * width);
    // The points in lockstep (Legendre::accumulate), in groups of up to LANES, the last padded with
    // weight 0 (measured at 2048x1024, order 128: four lanes 46 ms, six 27 ms, eight 44 ms).
    const LANES: usize = 6;
    for group in (0..n).step_by(LANES) {
        let (mut z, mut s, mut wt) = ([0.0; LANES], [0.0; LANES], [0.0; LANES]);
        for k in 0..LANES.min(n - group) {
            let t = c + h * xs[group + k];
            (s[k], z[k]) = t.sin_cos();
            wt[k] = ws[group + k] * h * s[k];
        }
        leg.accumulate(z, s, wt, &mut out[..len]);
    }
}

/// `out[tri_index(l,m)] = int_{z0}^{z1} Pbar_l^m(z) dz` for `-1 <= z0 <= z1 <= 1`.
pub fn legendre_integrals(leg: &Legendre, z0: f64, z1: f64, cache: &mut GaussCache, out: &mut [f64]) {
    let (t0, t1) = theta_interval(z0, z1);
    legendre_integrals_theta(leg, t0, t1, cache, out);
}

/// The `theta`-interval `[acos(z1), acos(z0)]` of the `z`-interval `[z0, z1]`.
#[inline]
fn theta_interval(z0: f64, z1: f64) -> (f64, f64) {
    (z1.clamp(-1.0, 1.0).acos(), z0.clamp(-1.0, 1.0).acos())
}

/// `out[order + m]` = integral over `[phi0, phi1]` of the azimuthal factor of `Y_l^m`:
/// `1` (m = 0), `sqrt(2) cos(m phi)` (m > 0), `sqrt(2) sin(|m| phi)` (m < 0).
pub fn azimuthal_integrals(order: usize, phi0: f64, phi1: f64, out: &mut [f64]) {
    let (c, h) = (0.5 * (phi0 + phi1), 0.5 * (phi1 - phi0));
    out[order] = phi1 - phi0;
    for m in 1..=order {
        let mf = m as f64;
        let k = 2.0 * SQRT_2 * (mf * h).sin() / mf;
        let (s, co) = (mf * c).sin_cos();
        out[order + m] = k * co;
        out[order - m] = k * s;
    }
}

/// [`azimuthal_integrals`] of `n` equal columns at once, `out[j * (2 order + 1) + order + m]`: column
/// `j` spans `phi` in `[2 pi j / n, 2 pi (j + 1) / n]`, or, `mirrored`, `phi' = pi - phi` over it
/// (`[pi - 2 pi (j + 1) / n, pi - 2 pi j / n]`, the projection's map-frame azimuth).
///
/// Every column has the half-width `h = pi / n`, so `sin(m h) / m` is shared; and `m` times a centre
/// `(2 j + 1) pi / n` is `2 pi q / (2 n)` for the integer `q = m (2 j + 1) mod 2 n`, so every
/// `cos(m c), sin(m c)` is one entry of a table of `2 n` correctly rounded values (no argument
/// `m c` rounded first): `O(n order)` multiplications and `O(n + order)` sines, instead of
/// `O(n order)` sines.
pub fn uniform_azimuthal_integrals(order: usize, n: usize, mirrored: bool) -> Vec<f64> {
    let nm = 2 * order + 1;
    let turn: Vec<(f64, f64)> = (0..2 * n).map(|q| (PI * q as f64 / n as f64).sin_cos()).collect();
    let h = PI / n as f64;
    let k: Vec<f64> = (0..=order).map(|m| if m == 0 { 0.0 } else { 2.0 * SQRT_2 * (m as f64 * h).sin() / m as f64 }).collect();
    let mut out = vec![0.0; n * nm];
    for (j, col) in out.chunks_mut(nm).enumerate() {
        col[order] = 2.0 * h;
        let step = 2 * j + 1;
        let mut q = 0;
        for m in 1..=order {
            q = (q + step) % (2 * n);
            let (s, c) = turn[q];
            // Mirrored: m (pi - c) gives cos -> (-1)^m cos, sin -> -(-1)^m sin.
            let (s, c) = if !mirrored {
                (s, c)
            } else if m % 2 == 0 {
                (-s, c)
            } else {
                (s, -c)
            };
            col[order + m] = k[m] * c;
            col[order - m] = k[m] * s;
        }
    }
    out
}

/// For every `m` in `-order..=order`: `sum_l c_{l,m} * zint[tri_index(l, |m|)]`, the coefficient of the
/// azimuthal factor once the z-interval is integrated out. `out[order + m]`.
#[inline]
pub fn contract_z(coeffs: &[f64], order: usize, zint: &[f64], out: &mut [f64]) {
    out[..2 * order + 1].fill(0.0);
    for l in 0..=order {
        let base = l * (l + 1);
        out[order] += coeffs[base] * zint[tri_index(l, 0)];
        for m in 1..=l {
            let zi = zint[tri_index(l, m)];
            out[order + m] += coeffs[base + m] * zi;
            out[order - m] += coeffs[base - m] * zi;
        }
    }
}

/// [`contract_z`] for a z-interval (`out`) and its mirror image about the equator (`mirror`), from the
/// first's Legendre integrals: the mirror's are `(-1)^(l+m)` times them, so the sums over even and odd
/// `l + m` apart give both.
#[inline]
fn contract_z_mirrored(coeffs: &[f64], order: usize, zint: &[f64], out: &mut [f64], mirror: &mut [f64]) {
    debug_assert!(out.len() > 2 * order && mirror.len() > 2 * order);
    for m in 0..=order {
        // l = m, m + 2, ... (l + m even) and l = m + 1, m + 3, ... (odd), for cos (+m) and sin (-m).
        let (mut even, mut odd) = ([0.0; 2], [0.0; 2]);
        let mut l = m;
        while l <= order {
            let (base, z) = (l * (l + 1), zint[tri_index(l, m)]);
            even[0] += coeffs[base + m] * z;
            even[1] += coeffs[base - m] * z;
            if l < order {
                let (base, z) = ((l + 1) * (l + 2), zint[tri_index(l + 1, m)]);
                odd[0] += coeffs[base + m] * z;
                odd[1] += coeffs[base - m] * z;
            }
            l += 2;
        }
        out[order + m] = even[0] + odd[0];
        mirror[order + m] = even[0] - odd[0];
        if m > 0 {
            out[order - m] = even[1] + odd[1];
            mirror[order - m] = even[1] - odd[1];
        }
    }
}

/// Integral of the reconstruction `sum_i c_i Y_i` over `[z0, z1] x [phi0, phi1]` (solid angle measure).
pub fn region_integral(coeffs: &[f64], order: usize, z: (f64, f64), phi: (f64, f64)) -> f64 {
    let leg = Legendre::new(order);
    let mut cache = GaussCache::default();
    let mut zint = vec![0.0; tri_len(order)];
    legendre_integrals(&leg, z.0, z.1, &mut cache, &mut zint);
    let mut a = vec![0.0; 2 * order + 1];
    contract_z(coeffs, order, &zint, &mut a);
    let mut ph = vec![0.0; 2 * order + 1];
    azimuthal_integrals(order, phi.0, phi.1, &mut ph);
    a.iter().zip(&ph).map(|(a, p)| a * p).sum()
}

/// The Legendre integrals `int Pbar_l^m` of a fixed set of rows (intervals of `theta`), kept. They
/// depend on the rows and the order only, not on a map's values or a warp's coefficients, so a map
/// whose data change (an optimiser's step) projects and builds its warp from the same table; computing
/// them is most of the work otherwise (the table costs `rows x (order + 1)(order + 2) / 2` f64).
#[derive(Clone, Debug)]
pub struct RowIntegrals {
    order: usize,
    len: usize,
    table: Vec<f64>,
}

impl RowIntegrals {
    /// The integrals over `theta` in `bounds(i) = (t0, t1)`, `t0 <= t1`, for rows `i = 0..rows`.
    pub fn new(order: usize, rows: usize, bounds: impl Fn(usize) -> (f64, f64) + Sync) -> Self {
        let leg = Legendre::new(order);
        let len = tri_len(order);
        let mut table = vec![0.0; rows * len];
        table.par_chunks_mut(len.max(1)).enumerate().for_each_init(GaussCache::default, |cache, (i, out)| {
            let (t0, t1) = bounds(i);
            legendre_integrals_theta(&leg, t0, t1, cache, out);
        });
        Self { order, len, table }
    }

    #[inline]
    pub fn order(&self) -> usize {
        self.order
    }

    /// Rows in the table.
    #[inline]
    pub fn rows(&self) -> usize {
        self.table.len() / self.len.max(1)
    }

    /// Row `i`'s integrals, `[tri_index(l, m)]`.
    #[inline]
    pub fn row(&self, i: usize) -> &[f64] {
        &self.table[i * self.len..(i + 1) * self.len]
    }

    pub fn bytes(&self) -> usize {
        Self::bytes_for(self.order, self.rows())
    }

    /// The bytes a table of `rows` rows at `order` takes (what [`Self::bytes`] will be), before making it.
    pub fn bytes_for(order: usize, rows: usize) -> usize {
        8 * rows * tri_len(order)
    }

    /// Row `i` of `kept`, or, without a table, the row `compute` writes into `scratch`.
    #[inline]
    pub fn row_or<'a>(kept: Option<&'a RowIntegrals>, i: usize, scratch: &'a mut [f64], compute: impl FnOnce(&mut [f64])) -> &'a [f64] {
        match kept {
            Some(r) => r.row(i),
            None => {
                compute(scratch);
                scratch
            }
        }
    }
}

/// The rows [`leaf_integrals`] integrates over at `depth`: the mirror pairs' first rows (`z` in
/// `[-1 + 2i / 2^depth, -1 + 2(i+1) / 2^depth]`, `i < 2^depth / 2`), or the whole sphere at depth 0.
pub fn leaf_rows(order: usize, depth: u32) -> RowIntegrals {
    let res = 1usize << depth;
    RowIntegrals::new(order, leaf_row_count(depth), |i| {
        let (z0, z1) = leaf_row_bounds(res, i);
        theta_interval(z0, z1)
    })
}

/// How many rows [`leaf_rows`] holds at `depth`.
pub fn leaf_row_count(depth: u32) -> usize {
    ((1usize << depth) / 2).max(1)
}

/// Row `i`'s `z`-interval of a `res`-row leaf grid (the whole sphere where `res == 1`).
#[inline]
fn leaf_row_bounds(res: usize, i: usize) -> (f64, f64) {
    if res == 1 {
        return (-1.0, 1.0);
    }
    (-1.0 + 2.0 * i as f64 / res as f64, -1.0 + 2.0 * (i + 1) as f64 / res as f64)
}

/// Integrals of the reconstruction over the `2^depth x 2^depth` leaves of the `(z, phi)` grid:
/// `out[i * 2^depth + j]` covers `z` in `[-1 + 2i/2^depth, -1 + 2(i+1)/2^depth]`,
/// `phi` in `[2 pi j/2^depth, 2 pi (j+1)/2^depth]`. Cost `O(4^depth * order)`, rows in parallel.
pub fn leaf_integrals(coeffs: &[f64], order: usize, depth: u32) -> Vec<f64> {
    leaf_integrals_using(coeffs, order, depth, None)
}

/// [`leaf_integrals`] with the rows' Legendre integrals from `rows` ([`leaf_rows`] of the same order
/// and depth): the same values, bit for bit, without computing them.
pub fn leaf_integrals_with(coeffs: &[f64], order: usize, depth: u32, rows: &RowIntegrals) -> Vec<f64> {
    let want = leaf_row_count(depth);
    assert!(rows.order() == order && rows.rows() == want, "row integrals of order {} for {} rows, not order {order} for {want}", rows.order(), rows.rows());
    leaf_integrals_using(coeffs, order, depth, Some(rows))
}

fn leaf_integrals_using(coeffs: &[f64], order: usize, depth: u32, rows: Option<&RowIntegrals>) -> Vec<f64> {
    let res = 1usize << depth;
    let nm = 2 * order + 1;
    // Azimuthal integrals per column, laid out [j][m] for a contiguous dot product per leaf.
    let phi_tab = uniform_azimuthal_integrals(order, res, false);
    let leg = Legendre::new(order);
    // The Legendre integrals of row i: kept, or computed into the scratch.
    let zint_of = |i: usize, cache: &mut GaussCache, scratch: &mut [f64]| {
        let (z0, z1) = leaf_row_bounds(res, i);
        legendre_integrals(&leg, z0, z1, cache, scratch);
    };
    let scratch_len = if rows.is_some() { 0 } else { tri_len(order) };
    // Per z-row, the coefficients contracted with the row's Legendre integrals: a (res x nm) matrix.
    // Rows i and res-1-i mirror each other about the equator (z -> -z), where
    // `Pbar_l^m(-z) = (-1)^(l+m) Pbar_l^m(z)`: one set of Legendre integrals serves both rows.
    let mut a_all = vec![0.0; res * nm];
    if res == 1 {
        let (mut cache, mut scratch) = (GaussCache::default(), vec![0.0; scratch_len]);
        let zint = RowIntegrals::row_or(rows, 0, &mut scratch, |z| zint_of(0, &mut cache, z));
        contract_z(coeffs, order, zint, &mut a_all);
    } else {
        let (south, north) = a_all.split_at_mut(res / 2 * nm);
        south.par_chunks_mut(nm).zip(north.par_chunks_mut(nm).rev()).enumerate().for_each_init(
            || (GaussCache::default(), vec![0.0; scratch_len]),
            |(cache, scratch), (i, (a, mirror))| {
                let zint = RowIntegrals::row_or(rows, i, scratch, |z| zint_of(i, cache, z));
                contract_z_mirrored(coeffs, order, zint, a, mirror);
            },
        );
    }
    // Every leaf's integral at once: (res x nm) times the column table's transpose (nm x res),
    // equal to the per-leaf dot products up to rounding.
    par_matmul(&a_all, res, nm, &phi_tab, 1, nm, res)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::basis::{from_z_phi, num_coeffs, BasisScratch};
    use crate::quadrature::gauss_legendre;

    fn test_coeffs(order: usize, seed: u64) -> Vec<f64> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        (0..num_coeffs(order)).map(|i| rng.gen_range(-1.0..1.0) / (1.0 + (i as f64).sqrt())).collect()
    }

    /// Independent reference: tensor Gauss-Legendre in (theta, phi) of the pointwise reconstruction.
    fn brute_region(coeffs: &[f64], order: usize, z: (f64, f64), phi: (f64, f64)) -> f64 {
        let (t0, t1) = (z.1.acos(), z.0.acos());
        // Half again the points the production rule would take, plus ten: an overkill rule.
        let size = |w: f64| 3 * crate::quadrature::points_for_trig(order as f64 + 1.0, w) / 2 + 10;
        let (xt, wt) = gauss_legendre(size(t1 - t0));
        let (xp, wp) = gauss_legendre(size(phi.1 - phi.0));
        let (tc, th) = (0.5 * (t0 + t1), 0.5 * (t1 - t0));
        let (pc, ph) = (0.5 * (phi.0 + phi.1), 0.5 * (phi.1 - phi.0));
        let mut sc = BasisScratch::new(order);
        let mut acc = 0.0;
        for (x, w) in xt.iter().zip(&wt) {
            let t = tc + th * x;
            let mut row = 0.0;
            for (y, v) in xp.iter().zip(&wp) {
                let d = from_z_phi(t.cos(), pc + ph * y);
                row += v * sc.eval_sum(coeffs, d);
            }
            acc += w * th * ph * t.sin() * row;
        }
        acc
    }

    /// Integral of |f^| over the sphere, by a fine product rule (only a scale for tolerances).
    fn abs_integral(coeffs: &[f64], order: usize) -> f64 {
        let (zs, ws) = gauss_legendre(2 * order + 8);
        let nphi = 4 * order + 16;
        let mut sc = BasisScratch::new(order);
        let mut acc = 0.0;
        for (z, w) in zs.iter().zip(&ws) {
            for j in 0..nphi {
                let d = from_z_phi(*z, 2.0 * PI * j as f64 / nphi as f64);
                acc += w * 2.0 * PI / nphi as f64 * sc.eval_sum(coeffs, d).abs();
            }
        }
        acc
    }

    #[test]
    fn whole_sphere_integral_is_c0_times_sqrt_4pi() {
        let order = 16;
        let c = test_coeffs(order, 1);
        let i = region_integral(&c, order, (-1.0, 1.0), (0.0, 2.0 * PI));
        assert!((i - c[0] * (4.0 * PI).sqrt()).abs() < 1e-13, "{i}");
    }

    /// Node rectangles from depth 0 to 12 (the warp's own cells, including the polar caps where the
    /// theta-width is largest) against brute-force quadrature, to 1e-12 of the integral of |f^|.
    #[test]
    fn node_integrals_accurate_to_depth_12() {
        for &(order, seed) in &[(6usize, 2u64), (32, 3), (96, 4)] {
            let c = test_coeffs(order, seed);
            let scale = abs_integral(&c, order);
            for depth in [0u32, 1, 3, 6, 9, 12] {
                let res = 1usize << depth;
                for &(i, j) in &[(0usize, 0usize), (res - 1, res / 3), (res / 2, res - 1), (res / 3, res / 2)] {
                    let z = (-1.0 + 2.0 * i as f64 / res as f64, -1.0 + 2.0 * (i + 1) as f64 / res as f64);
                    let phi = (2.0 * PI * j as f64 / res as f64, 2.0 * PI * (j + 1) as f64 / res as f64);
                    let fast = region_integral(&c, order, z, phi);
                    let slow = brute_region(&c, order, z, phi);
                    assert!(
                        (fast - slow).abs() <= 1e-12 * scale,
                        "order {order} depth {depth} cell ({i},{j}): {fast:e} vs {slow:e}, scale {scale:e}"
                    );
                }
            }
        }
    }

    #[test]
    fn uniform_azimuthal_tables_match_the_per_column_integrals() {
        for &(order, n) in &[(0usize, 1usize), (3, 2), (12, 7), (74, 512), (128, 256)] {
            let nm = 2 * order + 1;
            for mirrored in [false, true] {
                let tab = uniform_azimuthal_integrals(order, n, mirrored);
                let mut one = vec![0.0; nm];
                for j in 0..n {
                    let (a, b) = (2.0 * PI * j as f64 / n as f64, 2.0 * PI * (j + 1) as f64 / n as f64);
                    let (p0, p1) = if mirrored { (PI - b, PI - a) } else { (a, b) };
                    azimuthal_integrals(order, p0, p1, &mut one);
                    for (m, (x, y)) in tab[j * nm..(j + 1) * nm].iter().zip(&one).enumerate() {
                        // The per-column form rounds m c before its sine: up to order ulp(2 pi).
                        assert!((x - y).abs() <= 1e-15 * (1.0 + order as f64) * (2.0 * PI / n as f64).min(1.0) * 4.0,
                            "order {order} n {n} mirrored {mirrored} column {j} entry {m}: {x:e} vs {y:e}");
                    }
                }
            }
        }
    }

    #[test]
    fn leaf_grid_matches_region_integral_and_sums_to_total() {
        let order = 12;
        let c = test_coeffs(order, 5);
        let depth = 5;
        let leaves = leaf_integrals(&c, order, depth);
        let res = 1usize << depth;
        let total: f64 = leaves.iter().sum();
        assert!((total - c[0] * (4.0 * PI).sqrt()).abs() < 1e-12);
        for &(i, j) in &[(0usize, 0usize), (7, 30), (31, 31), (16, 3)] {
            let z = (-1.0 + 2.0 * i as f64 / res as f64, -1.0 + 2.0 * (i + 1) as f64 / res as f64);
            let phi = (2.0 * PI * j as f64 / res as f64, 2.0 * PI * (j + 1) as f64 / res as f64);
            let r = region_integral(&c, order, z, phi);
            assert!((r - leaves[i * res + j]).abs() < 1e-15, "{i},{j}");
        }
    }
}

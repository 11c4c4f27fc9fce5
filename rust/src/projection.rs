//! Exact SH projection of a piecewise-constant lat-long map.
//!
//! Texel `(i, j)` of an `H x W` map (row 0 at the top) covers `v` in `[i/H, (i+1)/H]`, `u` in
//! `[j/W, (j+1)/W]` of Mitsuba's `envmap` layout, i.e. `theta_e = v pi`, `phi_e = 2 pi u` about the map's
//! pole, local +y: `d = (sin phi_e sin theta_e, cos theta_e, -cos phi_e sin theta_e)`. Over its texel the
//! map is taken as constant and the basis is integrated exactly:
//!
//! 1. In the *map frame* `d' = (d.z, d.x, d.y)` (a proper rotation taking the map's pole to +z), the
//!    texel is the rectangle `cos theta_e` in `[cos theta_{i+1}, cos theta_i]`, `phi' = pi - phi_e`, on
//!    which the basis is separable: `c'_lm = sum_i Zint_l^|m|(row i) * sum_j L_ij Phint_m(column j)`.
//!    Cost `O(order * H * W + order^2 * H)`; the first term is one matrix product ([`par_matmul`]:
//!    results agree to rounding across machines, not bit for bit).
//! 2. The coefficients are rotated into the contract's basis (polar axis +z of the emitter frame),
//!    `f(d) = f'(R d)`, band by band ([`crate::rotation`], `O(order^3)`).

use crate::basis::{num_coeffs, tri_index, tri_len, Legendre};
use crate::integrals::{legendre_integrals_theta, uniform_azimuthal_integrals, RowIntegrals};
use crate::matmul::par_matmul;
use crate::rotation::map_frame_to_emitter;
use crate::quadrature::GaussCache;
use rayon::prelude::*;
use std::f64::consts::PI;

/// Mitsuba's luminance weights (sRGB primaries, `mi.luminance`).
pub const LUMINANCE_WEIGHTS: [f64; 3] = [0.212671, 0.715160, 0.072169];

/// SH coefficients (Dr.Jit layout, polar axis +z of the emitter frame) of the piecewise-constant map
/// `values` (`height x width`, row-major, one scalar per texel).
pub fn project_latlong(values: &[f64], height: usize, width: usize, order: usize) -> Vec<f64> {
    assert_eq!(values.len(), height * width, "map has {} values, expected {height} x {width}", values.len());
    let in_map_frame = project_in_map_frame(values, height, width, order);
    map_frame_to_emitter(&in_map_frame, order)
}

/// The energy `sum_m c_lm^2` of each band `l = 0..=order` of the map's projection. A rotation mixes
/// coefficients only within a band, orthogonally, so the energies are those of the map's own frame:
/// no rotation (what the automatic order needs at order 128).
pub fn band_energies(values: &[f64], height: usize, width: usize, order: usize) -> Vec<f64> {
    assert_eq!(values.len(), height * width, "map has {} values, expected {height} x {width}", values.len());
    let c = project_in_map_frame(values, height, width, order);
    (0..=order).map(|l| c[l * l..(l + 1) * (l + 1)].iter().map(|x| x * x).sum()).collect()
}

/// The map's coefficients up to `order` in its own frame (+z its pole), which [`rotate_to_emitter`]
/// takes to the emitter frame at any order up to that: one pass over the map serves both the band
/// energies that choose an order and the projection at that order (the coefficients of degree `l` do not
/// depend on the largest degree computed).
pub fn project_map_frame(values: &[f64], height: usize, width: usize, order: usize) -> Vec<f64> {
    assert_eq!(values.len(), height * width, "map has {} values, expected {height} x {width}", values.len());
    project_in_map_frame(values, height, width, order)
}

/// The emitter-frame coefficients of order `order` from map-frame ones of at least that order.
pub fn rotate_to_emitter(map_frame: &[f64], order: usize) -> Vec<f64> {
    assert!(map_frame.len() >= num_coeffs(order), "{} map-frame coefficients are fewer than order {order} needs", map_frame.len());
    map_frame_to_emitter(&map_frame[..num_coeffs(order)], order)
}

/// The Legendre integrals of a `height`-row map's rows that [`project_latlong_with`] reads: the mirror
/// pairs' first rows, `theta` in `[pi i / H, pi (i + 1) / H]` for `i < ceil(H / 2)`.
pub fn map_rows(order: usize, height: usize) -> RowIntegrals {
    RowIntegrals::new(order, map_row_count(height), |i| row_theta(height, i))
}

/// How many rows [`map_rows`] holds for a `height`-row map.
pub fn map_row_count(height: usize) -> usize {
    height.div_ceil(2)
}

/// [`project_latlong`] with the rows' Legendre integrals from `rows` ([`map_rows`] of the same order
/// and height): the same coefficients, bit for bit, without computing them.
pub fn project_latlong_with(values: &[f64], height: usize, width: usize, order: usize, rows: &RowIntegrals) -> Vec<f64> {
    assert_eq!(values.len(), height * width, "map has {} values, expected {height} x {width}", values.len());
    assert!(rows.order() == order && rows.rows() == map_row_count(height), "row integrals of order {} for {} rows, not order {order} for a {height}-row map", rows.order(), rows.rows());
    map_frame_to_emitter(&project_in_map_frame_using(values, height, width, order, Some(rows)), order)
}

/// Row `i` of an `H`-row map spans `theta_e` in `[pi i / H, pi (i + 1) / H]`, i.e. `theta' = theta_e` in
/// the map frame.
#[inline]
fn row_theta(height: usize, i: usize) -> (f64, f64) {
    (PI * i as f64 / height as f64, PI * (i + 1) as f64 / height as f64)
}

/// Step 1: coefficients of the map in the frame whose +z is the map's pole (emitter-local +y).
fn project_in_map_frame(values: &[f64], height: usize, width: usize, order: usize) -> Vec<f64> {
    project_in_map_frame_using(values, height, width, order, None)
}

/// Step 1, with the rows' Legendre integrals from `rows` where given.
fn project_in_map_frame_using(values: &[f64], height: usize, width: usize, order: usize, rows: Option<&RowIntegrals>) -> Vec<f64> {
    let nm = 2 * order + 1;
    // Azimuthal integrals per column, phi' = pi - phi_e over [pi - 2 pi (j+1)/W, pi - 2 pi j/W].
    let col_tab = uniform_azimuthal_integrals(order, width, true);
    // Per row, the azimuthal sums sum_j L_ij Phint_m(j): the product of the map (H x W) and the
    // column table (W x nm).
    let az_all = par_matmul(values, height, width, &col_tab, nm, 1, nm);
    let leg = Legendre::new(order);
    // Rows in pairs mirrored about the equator (row i and row H-1-i: z -> -z, where
    // Pbar_l^m(-z) = (-1)^(l+m) Pbar_l^m(z), so one set of Legendre integrals serves both), the pairs
    // in a fixed number of chunks, each summed in order and the chunks summed in order: the result does
    // not depend on thread scheduling, and no per-row coefficient vector is kept.
    sum_in_chunks(height.div_ceil(2), 32, num_coeffs(order), |pairs, c| {
        let (mut cache, mut scratch) = (GaussCache::default(), vec![0.0; if rows.is_some() { 0 } else { tri_len(order) }]);
        let zero = vec![0.0; nm];
        for i in pairs {
            let zint = RowIntegrals::row_or(rows, i, &mut scratch, |z| {
                let (t0, t1) = row_theta(height, i);
                legendre_integrals_theta(&leg, t0, t1, &mut cache, z);
            });
            let mirror = height - 1 - i;
            let az = &az_all[i * nm..(i + 1) * nm];
            let az_m = if mirror != i { &az_all[mirror * nm..(mirror + 1) * nm] } else { &zero[..] };
            for l in 0..=order {
                let base = l * (l + 1);
                // (-1)^(l+m): the mirrored row's sign, alternating in m.
                let mut sign = if l % 2 == 0 { 1.0 } else { -1.0 };
                c[base] += zint[tri_index(l, 0)] * (az[order] + sign * az_m[order]);
                for m in 1..=l {
                    sign = -sign;
                    let z = zint[tri_index(l, m)];
                    c[base + m] += z * (az[order + m] + sign * az_m[order + m]);
                    c[base - m] += z * (az[order - m] + sign * az_m[order - m]);
                }
            }
        }
    })
}

/// `body(range, acc)` over `0..count` split into at most `chunks` fixed ranges, each into its own
/// zeroed accumulator of `len`, in parallel; the accumulators summed in order. The result does not
/// depend on thread scheduling.
fn sum_in_chunks(count: usize, chunks: usize, len: usize, body: impl Fn(std::ops::Range<usize>, &mut [f64]) + Sync) -> Vec<f64> {
    let chunks = chunks.min(count).max(1);
    let per_chunk = count.div_ceil(chunks);
    let partial: Vec<Vec<f64>> = (0..chunks)
        .into_par_iter()
        .map(|k| {
            let mut acc = vec![0.0; len];
            body(k * per_chunk..((k + 1) * per_chunk).min(count), &mut acc);
            acc
        })
        .collect();
    let mut total = vec![0.0; len];
    for p in &partial {
        for (a, b) in total.iter_mut().zip(p) {
            *a += b;
        }
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::basis::{from_z_phi, BasisScratch};

    /// Emitter-frame direction of lat-long coordinates (u, v), Mitsuba's convention.
    fn latlong_dir(u: f64, v: f64) -> [f64; 3] {
        let (st, ct) = (v * PI).sin_cos();
        let (sp, cp) = (2.0 * PI * u).sin_cos();
        [sp * st, ct, -cp * st]
    }

    #[test]
    fn band_energies_are_those_of_the_rotated_coefficients() {
        let (h, w, order) = (24, 48, 12);
        let values: Vec<f64> = (0..h * w).map(|i| ((i * 7919) % 101) as f64 / 101.0 + if i % 53 == 0 { 5.0 } else { 0.0 }).collect();
        let c = project_latlong(&values, h, w, order);
        let e = band_energies(&values, h, w, order);
        for l in 0..=order {
            let direct: f64 = c[l * l..(l + 1) * (l + 1)].iter().map(|x| x * x).sum();
            assert!((direct - e[l]).abs() <= 1e-12 * e.iter().sum::<f64>(), "band {l}: {direct} vs {}", e[l]);
        }
    }

    /// Projecting once at a high order and rotating a truncation gives `project_latlong` at the lower
    /// order, to rounding.
    #[test]
    fn truncated_map_frame_projection_is_the_projection() {
        let (h, w) = (32, 64);
        let vals: Vec<f64> = (0..h * w).map(|k| 1.0 + ((k * 7919) % 101) as f64 / 50.0).collect();
        let high = project_map_frame(&vals, h, w, 20);
        for order in [0, 3, 11] {
            let a = rotate_to_emitter(&high, order);
            let b = project_latlong(&vals, h, w, order);
            let scale = b.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            assert!(a.iter().all(|x| x.is_finite()), "order {order}");
            let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
            assert!(worst <= 1e-13 * scale, "order {order}: {worst:e}");
        }
    }

    #[test]
    fn constant_map_gives_c0_only() {
        for &(h, w, order) in &[(1usize, 1usize, 4usize), (3, 7, 8), (64, 128, 32)] {
            let c = project_latlong(&vec![2.5; h * w], h, w, order);
            assert!((c[0] - 2.5 * (4.0 * PI).sqrt()).abs() < 1e-13, "c0 = {}", c[0]);
            let rest = c[1..].iter().fold(0.0f64, |a, b| a.max(b.abs()));
            assert!(rest < 1e-13, "{h}x{w} order {order}: largest other coefficient {rest:e}");
        }
    }

    /// The mirror-class rotation against the point-by-point one, to high order (and small orders,
    /// where the azimuth grid is too coarse for all eight mirror images to be distinct).
    /// The kept row integrals give the same coefficients and leaf integrals, bit for bit.
    #[test]
    fn kept_row_integrals_change_nothing() {
        use crate::integrals::{leaf_integrals, leaf_integrals_with, leaf_rows};
        for &(h, w, order, depth) in &[(1usize, 3usize, 2usize, 0u32), (5, 8, 4, 1), (24, 48, 12, 5), (31, 64, 20, 6)] {
            let values: Vec<f64> = (0..h * w).map(|i| ((i * 7919) % 101) as f64 / 101.0 - 0.2).collect();
            let rows = map_rows(order, h);
            let c = project_latlong(&values, h, w, order);
            assert_eq!(project_latlong_with(&values, h, w, order, &rows), c, "{h}x{w} order {order}");
            let leaves = leaf_rows(order, depth);
            assert_eq!(leaf_integrals_with(&c, order, depth, &leaves), leaf_integrals(&c, order, depth), "order {order} depth {depth}");
        }
    }

    #[test]
    fn rotation_is_exact() {
        let order = 20;
        let n = num_coeffs(order);
        let cp: Vec<f64> = (0..n).map(|i| ((i * 7919) % 13) as f64 / 13.0 - 0.5).collect();
        let c = map_frame_to_emitter(&cp, order);
        let mut sc = BasisScratch::new(order);
        for k in 0..50 {
            let d = from_z_phi(-0.98 + 0.04 * k as f64, 0.37 * k as f64);
            let a = sc.eval_sum(&c, d);
            let b = sc.eval_sum(&cp, [d[2], d[0], d[1]]);
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
        // Norm is preserved (rotation is orthogonal).
        let n0: f64 = cp.iter().map(|x| x * x).sum();
        let n1: f64 = c.iter().map(|x| x * x).sum();
        assert!((n0 - n1).abs() < 1e-12 * n0);
    }

    /// One basis function sampled at texel centres projects to (nearly) its unit vector; the error is
    /// the midpoint sampling's, O(texel size^2) for a smooth function (measured at 256x512, order 6:
    /// at most 2.2e-4, for l = 6).
    #[test]
    fn basis_function_projects_to_unit_vector() {
        let order = 6;
        let (h, w) = (256, 512);
        let mut sc = BasisScratch::new(order);
        let mut y = vec![0.0; num_coeffs(order)];
        for target in [0usize, 2, 5, 13, 24, 40, 48] {
            let mut img = vec![0.0; h * w];
            for i in 0..h {
                for j in 0..w {
                    sc.eval_basis(latlong_dir((j as f64 + 0.5) / w as f64, (i as f64 + 0.5) / h as f64), &mut y);
                    img[i * w + j] = y[target];
                }
            }
            let c = project_latlong(&img, h, w, order);
            let err = c
                .iter()
                .enumerate()
                .map(|(k, v)| (v - if k == target { 1.0 } else { 0.0 }).abs())
                .fold(0.0, f64::max);
            // Midpoint sampling of a degree-l function errs by about l(l+1) (texel size)^2 / 24.
            let l = (target as f64).sqrt().floor();
            let bound = 1.25 * l * (l + 1.0) * (PI / h as f64).powi(2) / 24.0 + 1e-12;
            assert!(err < bound, "basis {target}: max error {err:e} above {bound:e}");
        }
    }
}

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
//!    `f(d) = f'(R d)`, by projecting `f' o R` with a product quadrature that is exact for band-limited
//!    integrands of degree `2 * order` (Gauss-Legendre in z times a uniform azimuth grid). SH rotation
//!    keeps each band, so this is exact up to rounding. The points fall into classes of eight mirror
//!    images that share one set of Legendre values: cost `O(order^4 / 8)`, independent of the map size.
//!    (The `O(order^3)` recurrence of Ivanic and Ruedenberg was tried: in f64 its error grows from
//!    1e-16 at order 32 to 1e-8 at 96 and 1e-5 at 128, so it is not used.)

use crate::basis::{num_coeffs, tri_index, tri_len, Legendre};
use crate::integrals::{azimuthal_integrals, legendre_integrals_theta};
use crate::matmul::par_matmul;
use crate::quadrature::{gauss_legendre, GaussCache};
use rayon::prelude::*;
use std::f64::consts::{PI, SQRT_2};

/// Mitsuba's luminance weights (sRGB primaries, `mi.luminance`).
pub const LUMINANCE_WEIGHTS: [f64; 3] = [0.212671, 0.715160, 0.072169];

/// SH coefficients (Dr.Jit layout, polar axis +z of the emitter frame) of the piecewise-constant map
/// `values` (`height x width`, row-major, one scalar per texel).
pub fn project_latlong(values: &[f64], height: usize, width: usize, order: usize) -> Vec<f64> {
    assert_eq!(values.len(), height * width, "map has {} values, expected {height} x {width}", values.len());
    let in_map_frame = project_in_map_frame(values, height, width, order);
    rotate_map_frame_to_emitter(&in_map_frame, order)
}

/// The energy `sum_m c_lm^2` of each band `l = 0..=order` of the map's projection. A rotation mixes
/// coefficients only within a band, orthogonally, so the energies are those of the map's own frame:
/// no `O(order^4)` rotation (what the automatic order needs, at order 128, in a tenth of the time).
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
    rotate_map_frame_to_emitter(&map_frame[..num_coeffs(order)], order)
}

/// Step 1: coefficients of the map in the frame whose +z is the map's pole (emitter-local +y).
fn project_in_map_frame(values: &[f64], height: usize, width: usize, order: usize) -> Vec<f64> {
    let nm = 2 * order + 1;
    // Azimuthal integrals per column, phi' = pi - phi_e over [pi - 2 pi (j+1)/W, pi - 2 pi j/W].
    let mut col_tab = vec![0.0; width * nm];
    for j in 0..width {
        let p1 = PI - 2.0 * PI * j as f64 / width as f64;
        let p0 = PI - 2.0 * PI * (j + 1) as f64 / width as f64;
        azimuthal_integrals(order, p0, p1, &mut col_tab[j * nm..(j + 1) * nm]);
    }
    // Per row, the azimuthal sums sum_j L_ij Phint_m(j): the product of the map (H x W) and the
    // column table (W x nm).
    let az_all = par_matmul(values, height, width, &col_tab, nm, 1, nm);
    let leg = Legendre::new(order);
    // Rows in pairs mirrored about the equator (row i and row H-1-i: z -> -z, where
    // Pbar_l^m(-z) = (-1)^(l+m) Pbar_l^m(z), so one set of Legendre integrals serves both), the pairs
    // in a fixed number of chunks, each summed in order and the chunks summed in order: the result does
    // not depend on thread scheduling, and no per-row coefficient vector is kept.
    sum_in_chunks(height.div_ceil(2), 32, num_coeffs(order), |pairs, c| {
        let (mut cache, mut zint) = (GaussCache::default(), vec![0.0; tri_len(order)]);
        let zero = vec![0.0; nm];
        for i in pairs {
            // Row i spans theta_e in [pi i/H, pi (i+1)/H], i.e. theta' = theta_e in the map frame.
            let t0 = PI * i as f64 / height as f64;
            let t1 = PI * (i + 1) as f64 / height as f64;
            legendre_integrals_theta(&leg, t0, t1, &mut cache, &mut zint);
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

/// Step 2: coefficients of `f(d) = f'(d.z, d.x, d.y)` given those of `f'`, by the exact product
/// quadrature (Gauss-Legendre in `z` times `2 order + 2` azimuths) of the emitter frame.
///
/// `f'` is needed at every quadrature point. A point `(z, phi)` is the map-frame direction
/// `(z, r cos phi, r sin phi)`; its mirror images `z -> -z` and `phi -> -phi, pi - phi, pi + phi`
/// (all on the grid) have the same `|z'|`, so one set of Legendre values (split by the parity of
/// `l + m`, `Pbar_l^m(-z) = (-1)^(l+m) Pbar_l^m(z)`) serves eight points, each of which then costs
/// `O(order)`: `O(order^4 / 8)` in all (order 87: 0.03 s against 0.18 s point by point, 2 threads).
fn rotate_map_frame_to_emitter(map_frame: &[f64], order: usize) -> Vec<f64> {
    let nz = order + 1;
    let nphi = 2 * order + 2;
    let (zs, ws) = gauss_legendre(nz);
    let leg = Legendre::new(order);
    let phi_of = |j: usize| 2.0 * PI * j as f64 / nphi as f64;
    // Mirror classes: one representative per (row pair, azimuth in [0, pi/2]). Each class lists its
    // distinct grid points; every grid point lies in exactly one class.
    let reps: Vec<(usize, usize)> = (nz / 2..nz).flat_map(|k| (0..=nphi / 4).map(move |j| (k, j))).collect();
    // Four classes at a time, so that their Legendre recurrences run in lockstep.
    let class_values: Vec<Vec<(usize, f64)>> = reps
        .par_chunks(4)
        .map_init(
            || (vec![[0.0; 4]; tri_len(order)], vec![[0.0; 4]; order + 1], vec![0.0; order + 1], vec![0.0; order + 1]),
            |(p, sums, cm, sm), group| {
                // The representatives' |z'| and their Legendre values (unused lanes repeat the first).
                let zp: [f64; 4] = std::array::from_fn(|c| {
                    let (k, j) = group[c.min(group.len() - 1)];
                    let z = zs[k];
                    let r = ((1.0 - z) * (1.0 + z)).max(0.0).sqrt();
                    (r * phi_of(j).sin()).abs().min(1.0)
                });
                leg.eval_lanes(zp, zp.map(|z| ((1.0 - z) * (1.0 + z)).max(0.0).sqrt()), p);
                let mut values = Vec::with_capacity(8 * group.len());
                for (c, &(k, j)) in group.iter().enumerate() {
                    // The class's distinct grid points, each with the signs of its image (see below):
                    // x' flipped in the mirrored row, and per azimuth image whether y' = r cos phi is
                    // flipped and the sign of z' = r sin phi (the odd part). Where two images coincide
                    // (e.g. at phi = pi/2) the first listed is kept.
                    let half = nphi / 2;
                    let images = [(j, false, 1.0), ((half + nphi - j) % nphi, true, 1.0), ((nphi - j) % nphi, false, -1.0), ((j + half) % nphi, true, -1.0)];
                    let mut points: Vec<(usize, usize, bool, bool, f64)> = Vec::with_capacity(8);
                    for (kk, flip_x) in [(k, false), (nz - 1 - k, true)] {
                        for &(jj, flip_y, odd) in &images {
                            if !points.iter().any(|p| (p.0, p.1) == (kk, jj)) {
                                points.push((kk, jj, flip_x, flip_y, odd));
                            }
                        }
                    }
                    // Per m, the sums over l of the coefficients times Pbar_l^m(|z'|), even and odd
                    // l + m apart, for cos (m) and sin (-m).
                    for (m, acc) in sums.iter_mut().enumerate() {
                        // l = m, m + 2, ... (l + m even) and l = m + 1, m + 3, ... (odd), in registers.
                        let (mut even, mut odd) = ([0.0; 2], [0.0; 2]);
                        let mut l = m;
                        while l <= order {
                            let v = p[tri_index(l, m)][c];
                            even[0] += map_frame[l * (l + 1) + m] * v;
                            even[1] += map_frame[l * (l + 1) - m] * v;
                            if l < order {
                                let (l1, v1) = (l + 1, p[tri_index(l + 1, m)][c]);
                                odd[0] += map_frame[l1 * (l1 + 1) + m] * v1;
                                odd[1] += map_frame[l1 * (l1 + 1) - m] * v1;
                            }
                            l += 2;
                        }
                        // (For m = 0 the "sine" sums repeat the cosine ones; they are not read.)
                        *acc = [even[0], odd[0], even[1], odd[1]];
                    }
                    // The representative's map-frame point (x', y') = (z, r cos phi) has x', y' >= 0 and
                    // azimuth psi; its mirror images have (+-x', +-y'), so their cos(m psi), sin(m psi)
                    // are the representative's up to signs: (x', -y') gives -psi, (-x', y') pi - psi,
                    // (-x', -y') pi + psi. Sums over m of the coefficients times cos and sin, plain and
                    // with (-1)^m, even and odd l + m apart, serve all eight points.
                    let z = zs[k];
                    let r = ((1.0 - z) * (1.0 + z)).max(0.0).sqrt();
                    let (x1, y1) = (z, r * phi_of(j).cos());
                    let s1 = (x1 * x1 + y1 * y1).sqrt();
                    let (c1, s1n) = if s1 > 0.0 { (x1 / s1, y1 / s1) } else { (1.0, 0.0) };
                    cm[0] = 1.0;
                    sm[0] = 0.0;
                    for m in 1..=order {
                        cm[m] = cm[m - 1] * c1 - sm[m - 1] * s1n;
                        sm[m] = sm[m - 1] * c1 + cm[m - 1] * s1n;
                    }
                    // t[parity][alternating]: sum_m (+-1)^m sums[m][..] times cm (cos) and sm (sin).
                    let (mut tc, mut ts) = ([[0.0; 2]; 2], [[0.0; 2]; 2]);
                    for m in 1..=order {
                        let alt = if m % 2 == 0 { 1.0 } else { -1.0 };
                        for parity in 0..2 {
                            let (a, b) = (sums[m][parity] * cm[m], sums[m][2 + parity] * sm[m]);
                            tc[parity][0] += a;
                            tc[parity][1] += alt * a;
                            ts[parity][0] += b;
                            ts[parity][1] += alt * b;
                        }
                    }
                    values.extend(points.iter().map(|&(kk, jj, flip_x, flip_y, odd)| {
                        let alt = flip_x as usize;
                        let cos_sum = tc[0][alt] + odd * tc[1][alt];
                        // sin(m psi') = sy sx^(m+1) sin(m psi).
                        let sin_sign = if flip_y { -1.0 } else { 1.0 } * if flip_x { -1.0 } else { 1.0 };
                        let sin_sum = sin_sign * (ts[0][alt] + odd * ts[1][alt]);
                        let g = sums[0][0] + odd * sums[0][1] + SQRT_2 * (cos_sum + sin_sum);
                        (kk * nphi + jj, g)
                    }));
                }
                values
            },
        )
        .collect();
    let (mut values, mut seen) = (vec![0.0; nz * nphi], vec![false; nz * nphi]);
    for class in &class_values {
        for &(i, g) in class {
            values[i] = g;
            seen[i] = true;
        }
    }
    // The classes cover the grid whatever the coefficients (a non-finite one gives non-finite values,
    // which the callers report).
    assert!(seen.iter().all(|&v| v), "a quadrature point in no mirror class");
    project_grid(&values, order, &zs, &ws)
}

/// Emitter-frame coefficients of a function given by its `values` (`nz x nphi`, row-major) on the
/// product quadrature grid: per latitude row the azimuthal moments
/// `F[m + order] = (2 pi / nphi) sum_j g(z, phi_j) {1, sqrt2 cos(m phi_j), sqrt2 sin(|m| phi_j)}`
/// (from one table of the grid's cosines and sines), then the Gauss-Legendre sums over the rows.
fn project_grid(values: &[f64], order: usize, zs: &[f64], ws: &[f64]) -> Vec<f64> {
    let (nz, nphi) = (zs.len(), 2 * order + 2);
    let phi_of = |j: usize| 2.0 * PI * j as f64 / nphi as f64;
    let trig: Vec<(f64, f64)> = (0..nphi).flat_map(|j| (0..=order).map(move |m| (m as f64 * phi_of(j)).sin_cos())).collect();
    let leg = Legendre::new(order);
    sum_in_chunks(nz, 16, num_coeffs(order), |rows, c| {
        let mut p = vec![0.0; tri_len(order)];
        let mut f = vec![0.0; 2 * order + 1];
        for k in rows {
            let z = zs[k];
            f.fill(0.0);
            for j in 0..nphi {
                let w = values[k * nphi + j] * 2.0 * PI / nphi as f64;
                let t = &trig[j * (order + 1)..(j + 1) * (order + 1)];
                f[order] += w;
                for m in 1..=order {
                    let (s, co) = t[m];
                    f[order + m] += w * SQRT_2 * co;
                    f[order - m] += w * SQRT_2 * s;
                }
            }
            leg.eval(z, ((1.0 - z) * (1.0 + z)).sqrt(), &mut p);
            for l in 0..=order {
                let base = l * (l + 1);
                c[base] += ws[k] * p[tri_index(l, 0)] * f[order];
                for m in 1..=l {
                    let wp = ws[k] * p[tri_index(l, m)];
                    c[base + m] += wp * f[order + m];
                    c[base - m] += wp * f[order - m];
                }
            }
        }
    })
}

/// Step 2 with `f'` evaluated at each quadrature point by itself (`O(order^4)`): the tests' check of
/// [`rotate_map_frame_to_emitter`]'s mirror classes.
#[cfg(test)]
fn rotate_point_by_point(map_frame: &[f64], order: usize) -> Vec<f64> {
    use crate::basis::{from_z_phi, BasisScratch};
    let (nz, nphi) = (order + 1, 2 * order + 2);
    let (zs, ws) = gauss_legendre(nz);
    let mut scratch = BasisScratch::new(order);
    let values: Vec<f64> = (0..nz * nphi)
        .map(|i| {
            let d = from_z_phi(zs[i / nphi], 2.0 * PI * (i % nphi) as f64 / nphi as f64);
            scratch.eval_sum(map_frame, [d[2], d[0], d[1]])
        })
        .collect();
    project_grid(&values, order, &zs, &ws)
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
    #[test]
    fn rotation_matches_point_by_point() {
        for order in [0usize, 1, 2, 3, 4, 5, 16, 17, 64, 127, 128] {
            let n = num_coeffs(order);
            let cp: Vec<f64> = (0..n).map(|i| ((i * 7919) % 13) as f64 / 13.0 - 0.5).collect();
            let a = rotate_map_frame_to_emitter(&cp, order);
            let b = rotate_point_by_point(&cp, order);
            let scale = cp.iter().fold(0.0f64, |m, x| m.max(x.abs())) * (order as f64 + 1.0);
            assert!(a.iter().all(|x| x.is_finite()), "order {order}");
            let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
            assert!(worst <= 1e-13 * scale, "order {order}: {worst:e}");
        }
    }

    /// The rotation alone: a function given in the map frame comes back as itself composed with R.
    #[test]
    fn rotation_is_exact() {
        let order = 20;
        let n = num_coeffs(order);
        let cp: Vec<f64> = (0..n).map(|i| ((i * 7919) % 13) as f64 / 13.0 - 0.5).collect();
        let c = rotate_map_frame_to_emitter(&cp, order);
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

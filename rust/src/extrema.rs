//! The minimum of an SH reconstruction over the sphere: a dense separable grid search, then local
//! refinement (Nelder-Mead in a tangent plane, so the poles need no special case) from the best
//! grid points. Used by the `offset` baseline (Jarosz et al. 2009).

use crate::basis::{from_z_phi, tri_index, tri_len, BasisScratch, Legendre};
use rayon::prelude::*;
use std::f64::consts::{PI, SQRT_2};

/// Result of [`find_minimum`].
#[derive(Clone, Copy, Debug)]
pub struct Extrema {
    /// Smallest value found (an attained value, so never below the true minimum).
    pub min: f64,
    pub argmin: [f64; 3],
    /// Largest |f^| over the search grid, the scale of the tolerances.
    pub max_abs: f64,
}

/// Grid rows and columns used for an order: at least 8 points per shortest wavelength along the equator.
fn grid_size(order: usize) -> (usize, usize) {
    (4 * (order + 1) + 1, 8 * (order + 1))
}

pub fn find_minimum(coeffs: &[f64], order: usize) -> Extrema {
    let (nt, np) = grid_size(order);
    let leg = Legendre::new(order);
    // Values on the (theta, phi) grid, separably: per row the azimuthal coefficients, then a cosine sum.
    let rows: Vec<Vec<f64>> = (0..nt)
        .into_par_iter()
        .map_init(
            || (vec![0.0; tri_len(order)], vec![0.0; 2 * order + 1]),
            |(p, a), k| {
                let t = PI * k as f64 / (nt - 1) as f64;
                let (s, z) = t.sin_cos();
                leg.eval(z, s.max(0.0), p);
                a.fill(0.0);
                for l in 0..=order {
                    let base = l * (l + 1);
                    a[order] += coeffs[base] * p[tri_index(l, 0)];
                    for m in 1..=l {
                        a[order + m] += SQRT_2 * coeffs[base + m] * p[tri_index(l, m)];
                        a[order - m] += SQRT_2 * coeffs[base - m] * p[tri_index(l, m)];
                    }
                }
                (0..np)
                    .map(|j| {
                        let phi = 2.0 * PI * j as f64 / np as f64;
                        let mut v = a[order];
                        for m in 1..=order {
                            let (sm, cm) = (m as f64 * phi).sin_cos();
                            v += a[order + m] * cm + a[order - m] * sm;
                        }
                        v
                    })
                    .collect()
            },
        )
        .collect();
    let mut max_abs: f64 = 0.0;
    let mut candidates: Vec<(f64, usize, usize)> = Vec::new();
    for (k, row) in rows.iter().enumerate() {
        for (j, &v) in row.iter().enumerate() {
            max_abs = max_abs.max(v.abs());
            // Local minima of the grid (8-neighbourhood, azimuth wraps; pole rows compare along the row).
            let left = row[(j + np - 1) % np];
            let right = row[(j + 1) % np];
            let up = if k > 0 { rows[k - 1][j] } else { f64::INFINITY };
            let down = if k + 1 < nt { rows[k + 1][j] } else { f64::INFINITY };
            if v <= left && v <= right && v <= up && v <= down {
                candidates.push((v, k, j));
            }
        }
    }
    candidates.sort_by(|a, b| a.0.total_cmp(&b.0));
    candidates.truncate(16);
    let step = PI / (nt - 1) as f64;
    let refined: Vec<(f64, [f64; 3])> = candidates
        .par_iter()
        .map(|&(_, k, j)| {
            let t = PI * k as f64 / (nt - 1) as f64;
            let d0 = from_z_phi(t.cos(), 2.0 * PI * j as f64 / np as f64);
            refine(coeffs, order, d0, step)
        })
        .collect();
    let (min, argmin) = refined.into_iter().fold((f64::INFINITY, [0.0, 0.0, 1.0]), |a, b| if b.0 < a.0 { b } else { a });
    Extrema { min, argmin, max_abs: max_abs.max(min.abs()) }
}

/// Nelder-Mead on `f(normalize(d0 + a e1 + b e2))`, started with simplex size `step`.
fn refine(coeffs: &[f64], order: usize, d0: [f64; 3], step: f64) -> (f64, [f64; 3]) {
    let mut sc = BasisScratch::new(order);
    let (e1, e2) = tangent_frame(d0);
    let dir = |x: [f64; 2]| {
        let v = [
            d0[0] + x[0] * e1[0] + x[1] * e2[0],
            d0[1] + x[0] * e1[1] + x[1] * e2[1],
            d0[2] + x[0] * e1[2] + x[1] * e2[2],
        ];
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        [v[0] / n, v[1] / n, v[2] / n]
    };
    let mut f = |x: [f64; 2]| sc.eval_sum(coeffs, dir(x));
    let mut simplex = [[0.0, 0.0], [step, 0.0], [0.0, step]];
    let mut vals = [f(simplex[0]), f(simplex[1]), f(simplex[2])];
    for _ in 0..400 {
        let mut idx = [0usize, 1, 2];
        idx.sort_by(|&a, &b| vals[a].total_cmp(&vals[b]));
        let (b, m, w) = (idx[0], idx[1], idx[2]);
        let size = (simplex[w][0] - simplex[b][0]).abs().max((simplex[w][1] - simplex[b][1]).abs());
        if size < 1e-13 {
            break;
        }
        let c = [(simplex[b][0] + simplex[m][0]) * 0.5, (simplex[b][1] + simplex[m][1]) * 0.5];
        let lerp = |t: f64| [c[0] + t * (simplex[w][0] - c[0]), c[1] + t * (simplex[w][1] - c[1])];
        let xr = lerp(-1.0);
        let fr = f(xr);
        if fr < vals[b] {
            let xe = lerp(-2.0);
            let fe = f(xe);
            if fe < fr {
                simplex[w] = xe;
                vals[w] = fe;
            } else {
                simplex[w] = xr;
                vals[w] = fr;
            }
        } else if fr < vals[m] {
            simplex[w] = xr;
            vals[w] = fr;
        } else {
            let xc = if fr < vals[w] { lerp(-0.5) } else { lerp(0.5) };
            let fc = f(xc);
            if fc < vals[w].min(fr) {
                simplex[w] = xc;
                vals[w] = fc;
            } else {
                for k in [m, w] {
                    simplex[k] = [(simplex[k][0] + simplex[b][0]) * 0.5, (simplex[k][1] + simplex[b][1]) * 0.5];
                    vals[k] = f(simplex[k]);
                }
            }
        }
    }
    let best = (0..3).min_by(|&a, &b| vals[a].total_cmp(&vals[b])).unwrap_or(0);
    (vals[best], dir(simplex[best]))
}

/// Two unit vectors orthogonal to `d` and to each other.
fn tangent_frame(d: [f64; 3]) -> ([f64; 3], [f64; 3]) {
    let v = glam::DVec3::from_array(d);
    let (a, b) = v.any_orthonormal_pair();
    (a.to_array(), b.to_array())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::basis::num_coeffs;

    #[test]
    fn finds_known_minimum_of_a_zonal_function() {
        // f = Y_1^0 (times a constant) has minimum -sqrt(3/(4 pi)) at -z.
        let mut c = vec![0.0; num_coeffs(3)];
        c[2] = 1.0;
        let e = find_minimum(&c, 3);
        assert!((e.min + (3.0 / (4.0 * PI)).sqrt()).abs() < 1e-12, "{}", e.min);
        assert!((e.argmin[2] + 1.0).abs() < 1e-6);
    }

    #[test]
    fn agrees_with_a_much_denser_search() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        let order = 8;
        let c: Vec<f64> = (0..num_coeffs(order)).map(|_| rng.gen_range(-1.0..1.0)).collect();
        let e = find_minimum(&c, order);
        let mut sc = BasisScratch::new(order);
        let mut dense = f64::INFINITY;
        let (nt, np) = (600, 1200);
        for k in 0..=nt {
            for j in 0..np {
                let t = PI * k as f64 / nt as f64;
                dense = dense.min(sc.eval_sum(&c, from_z_phi(t.cos(), 2.0 * PI * j as f64 / np as f64)));
            }
        }
        assert!(e.min <= dense + 1e-12, "found {} but the dense grid has {}", e.min, dense);
        assert!(dense - e.min < 1e-3 * e.max_abs);
    }
}

//! The raw moments of light-sampling estimators of irradiance, on a quadrature of the sphere: what the
//! automatic epsilon compares across candidate warps (`mitsuba_plugin/plugins/variance.py`), in one
//! pass instead of a dozen numpy passes over `(points x normals)` arrays.
//!
//! For points `q` with solid angle `w_q`, radiance `L_q`, clamped cosine `c_qk` to normal `k` and PDF
//! `p_q`: `m1_k = sum_{p > 0} w L c` and `m2_k = sum_{p > 0} w (L c)^2 / p`, with `p` the light's PDF, or
//! with `mis` the balance-heuristic mixture `(p + c / pi) / 2` of the light and a cosine-sampling BSDF.

use rayon::prelude::*;
use std::f64::consts::FRAC_1_PI;

/// Points per task: fixed, and the tasks' sums added in order, so the result does not depend on the
/// number of threads.
const CHUNK: usize = 4096;

/// `(m1, m2)` per candidate PDF and normal, each `candidates x normals` row-major. `cos` is `points x
/// normals` and `pdfs` is `candidates x points`, row-major; the other inputs are per point. Every
/// candidate's sums are those it would get alone (the same terms added in the same order); computing
/// them together reads the points and cosines once.
pub fn irradiance_moments(weights: &[f64], radiance: &[f64], cos: &[f64], pdfs: &[f64], normals: usize, mis: bool) -> (Vec<f64>, Vec<f64>) {
    let q = weights.len();
    let candidates = pdfs.len().checked_div(q).unwrap_or(0);
    assert!(radiance.len() == q && pdfs.len() == candidates * q && cos.len() == q * normals, "irradiance_moments: mismatched lengths");
    let len = candidates * normals;
    let parts: Vec<(Vec<f64>, Vec<f64>)> = (0..q.div_ceil(CHUNK))
        .into_par_iter()
        .map(|t| {
            let (mut m1, mut m2) = (vec![0.0; len], vec![0.0; len]);
            for i in t * CHUNK..((t + 1) * CHUNK).min(q) {
                let (wl, l) = (weights[i] * radiance[i], radiance[i]);
                let c = &cos[i * normals..(i + 1) * normals];
                for j in 0..candidates {
                    let light = pdfs[j * q + i];
                    let (m1, m2) = (&mut m1[j * normals..(j + 1) * normals], &mut m2[j * normals..(j + 1) * normals]);
                    for k in 0..normals {
                        // (c / pi as a product: one division per term, not two.)
                        let p = if mis { 0.5 * (light + c[k] * FRAC_1_PI) } else { light };
                        // Adding +0 where p <= 0 leaves a sum as it is, and keeps the loop free of
                        // branches (the quotient there is discarded).
                        let keep = p > 0.0;
                        m1[k] += if keep { wl * c[k] } else { 0.0 };
                        m2[k] += if keep { wl * c[k] * (l * c[k]) / p } else { 0.0 };
                    }
                }
            }
            (m1, m2)
        })
        .collect();
    let (mut m1, mut m2) = (vec![0.0; len], vec![0.0; len]);
    for (a, b) in &parts {
        for k in 0..len {
            m1[k] += a[k];
            m2[k] += b[k];
        }
    }
    (m1, m2)
}

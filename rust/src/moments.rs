//! The raw moments of light-sampling estimators of irradiance, on a quadrature of the sphere: what the
//! automatic epsilon compares across candidate warps (`mitsuba_plugin/plugins/variance.py`), in one
//! pass instead of a dozen numpy passes over `(points x normals)` arrays.
//!
//! For points `q` with solid angle `w_q`, radiance `L_q`, clamped cosine `c_qk` to normal `k` and PDF
//! `p_q`: `m1_k = sum_{p > 0} w L c` and `m2_k = sum_{p > 0} w (L c)^2 / p`, with `p` the light's PDF, or
//! with `mis` the balance-heuristic mixture `(p + c / pi) / 2` of the light and a cosine-sampling BSDF.

use rayon::prelude::*;
use std::f64::consts::PI;

/// Points per task: fixed, and the tasks' sums added in order, so the result does not depend on the
/// number of threads.
const CHUNK: usize = 4096;

/// `(m1, m2)` per normal. `cos` is `points x normals`, row-major; the other inputs are per point.
pub fn irradiance_moments(weights: &[f64], radiance: &[f64], cos: &[f64], pdf: &[f64], normals: usize, mis: bool) -> (Vec<f64>, Vec<f64>) {
    let q = weights.len();
    assert!(radiance.len() == q && pdf.len() == q && cos.len() == q * normals, "irradiance_moments: mismatched lengths");
    let parts: Vec<(Vec<f64>, Vec<f64>)> = (0..q.div_ceil(CHUNK))
        .into_par_iter()
        .map(|t| {
            let (mut m1, mut m2) = (vec![0.0; normals], vec![0.0; normals]);
            for i in t * CHUNK..((t + 1) * CHUNK).min(q) {
                let (wl, l, light) = (weights[i] * radiance[i], radiance[i], pdf[i]);
                for k in 0..normals {
                    let c = cos[i * normals + k];
                    let p = if mis { 0.5 * (light + c / PI) } else { light };
                    if p > 0.0 {
                        m1[k] += wl * c;
                        m2[k] += wl * c * (l * c) / p;
                    }
                }
            }
            (m1, m2)
        })
        .collect();
    let (mut m1, mut m2) = (vec![0.0; normals], vec![0.0; normals]);
    for (a, b) in &parts {
        for k in 0..normals {
            m1[k] += a[k];
            m2[k] += b[k];
        }
    }
    (m1, m2)
}

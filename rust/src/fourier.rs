//! The azimuthal halves of the projection and of the leaf integrals as FFTs, where they were dense
//! matrix products with tables of `azimuthal_integrals` (`O(W order)` per row against `O(W log W)`).
//!
//! Over a column `[c - h, c + h]` of a uniform grid the azimuthal factors integrate in closed form,
//! `int {1, sqrt2 cos(m phi), sqrt2 sin(m phi)} = {2h, k_m cos(m c), k_m sin(m c)}` with
//! `k_m = 2 sqrt2 sin(m h) / m` ([`crate::integrals::azimuthal_integrals`]), and the column centres are
//! `c_j = c_0 + 2 h j`: sums over columns of `cos(m c_j)`, `sin(m c_j)` are one DFT of the row, and sums
//! over frequencies at every column one inverse DFT (frequencies folded modulo the length, so that any
//! order and any width are exact).

use rayon::prelude::*;
use rustfft::num_complex::Complex;
use rustfft::FftPlanner;
use std::f64::consts::SQRT_2;

/// `k_m`: the integral of `sqrt2 cos(m phi)` over a column of half-width `h` is `k_m cos(m c)`
/// (`k_0 = 2h`, the column's width, for the constant).
fn column_factors(order: usize, h: f64) -> Vec<f64> {
    (0..=order).map(|m| if m == 0 { 2.0 * h } else { 2.0 * SQRT_2 * (m as f64 * h).sin() / m as f64 }).collect()
}

/// For each row of `values` (`height x width`, the columns of half-width `h = pi / width` centred at
/// `c_j = c0 - 2 h j`, i.e. azimuth decreasing with `j`, as the map frame has it): `out[row * nm + order
/// + m] = sum_j L_j int_j {1, sqrt2 cos(m phi)}` and `out[... + order - m] = sum_j L_j int_j sqrt2
/// sin(m phi)`, `nm = 2 order + 1`: the product of the map with the table of `azimuthal_integrals` per
/// column, through one FFT per row.
pub fn column_sums_descending(values: &[f64], height: usize, width: usize, order: usize, c0: f64) -> Vec<f64> {
    let nm = 2 * order + 1;
    let mut out = vec![0.0; height * nm];
    if width == 0 {
        return out;
    }
    let h = std::f64::consts::PI / width as f64;
    let k = column_factors(order, h);
    // sum_j L_j e^{i m c_j} = e^{i m c0} sum_j L_j e^{-2 pi i m j / W} = e^{i m c0} F_m (forward DFT).
    let phase: Vec<(f64, f64)> = (0..=order).map(|m| (m as f64 * c0).sin_cos()).collect();
    let fft = FftPlanner::<f64>::new().plan_fft_forward(width);
    out.par_chunks_mut(nm).enumerate().for_each_init(
        || (vec![Complex::new(0.0, 0.0); width], vec![Complex::new(0.0, 0.0); fft.get_inplace_scratch_len()]),
        |(buf, scratch), (i, o)| {
            for (b, &v) in buf.iter_mut().zip(&values[i * width..(i + 1) * width]) {
                *b = Complex::new(v, 0.0);
            }
            fft.process_with_scratch(buf, scratch);
            o[order] = k[0] * buf[0].re;
            for m in 1..=order {
                let f = buf[m % width];
                let (s, c) = phase[m];
                // (c + i s) f: the sums of cos(m c_j) and sin(m c_j).
                o[order + m] = k[m] * (c * f.re - s * f.im);
                o[order - m] = k[m] * (s * f.re + c * f.im);
            }
        },
    );
    out
}

/// For each row `a` of `coeffs` (`rows x nm`, `a[order + m]` the weight of `sqrt2 cos(m phi)`, `a[order
/// - m]` of `sqrt2 sin(m phi)`, `a[order]` of 1): its integral over each of `res` columns `[2 pi j / res,
/// 2 pi (j + 1) / res]`, `out[row * res + j]`: the product with the transposed table of
/// `azimuthal_integrals`, through one inverse FFT per row.
pub fn column_integrals(coeffs: &[f64], rows: usize, order: usize, res: usize) -> Vec<f64> {
    let nm = 2 * order + 1;
    let mut out = vec![0.0; rows * res];
    if res == 0 {
        return out;
    }
    let h = std::f64::consts::PI / res as f64;
    let k = column_factors(order, h);
    // c_j = h + 2 h j: sum_m k_m (A_m cos(m c_j) + B_m sin(m c_j)) = Re sum_m X_m e^{2 pi i m j / res},
    // X_m = k_m (A_m - i B_m) e^{i m h}.
    let phase: Vec<(f64, f64)> = (0..=order).map(|m| (m as f64 * h).sin_cos()).collect();
    let fft = FftPlanner::<f64>::new().plan_fft_inverse(res);
    out.par_chunks_mut(res).enumerate().for_each_init(
        || (vec![Complex::new(0.0, 0.0); res], vec![Complex::new(0.0, 0.0); fft.get_inplace_scratch_len()]),
        |(buf, scratch), (i, o)| {
            let a = &coeffs[i * nm..(i + 1) * nm];
            buf.iter_mut().for_each(|b| *b = Complex::new(0.0, 0.0));
            buf[0].re += k[0] * a[order];
            for m in 1..=order {
                let (s, c) = phase[m];
                let (re, im) = (k[m] * a[order + m], -k[m] * a[order - m]);
                buf[m % res] += Complex::new(re * c - im * s, re * s + im * c);
            }
            fft.process_with_scratch(buf, scratch);
            for (o, b) in o.iter_mut().zip(buf.iter()) {
                *o = b.re;
            }
        },
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::integrals::azimuthal_integrals;
    use std::f64::consts::PI;

    /// Both transforms against the dense products with the closed-form column table they replace, for
    /// widths that are powers of two, odd and prime, and orders below and above the width.
    #[test]
    fn ffts_match_the_dense_products() {
        for (width, order) in [(16usize, 5usize), (17, 9), (13, 20), (64, 31), (6, 2), (1, 3)] {
            let nm = 2 * order + 1;
            let rows = 3;
            let values: Vec<f64> = (0..rows * width).map(|t| ((t * 7919) % 101) as f64 / 101.0 - 0.3).collect();
            // Descending columns from c0 = pi - h (the map frame's).
            let c0 = PI - PI / width as f64;
            let fast = column_sums_descending(&values, rows, width, order, c0);
            let mut tab = vec![0.0; nm];
            for i in 0..rows {
                let mut want = vec![0.0; nm];
                for j in 0..width {
                    let (p1, p0) = (PI - 2.0 * PI * j as f64 / width as f64, PI - 2.0 * PI * (j + 1) as f64 / width as f64);
                    azimuthal_integrals(order, p0, p1, &mut tab);
                    for (w, t) in want.iter_mut().zip(&tab) {
                        *w += values[i * width + j] * t;
                    }
                }
                for (a, b) in fast[i * nm..(i + 1) * nm].iter().zip(&want) {
                    assert!((a - b).abs() < 1e-13 * width as f64, "sums W {width} order {order}: {a} vs {b}");
                }
            }
            // Integrals over `width` ascending columns of `rows` coefficient rows.
            let coeffs: Vec<f64> = (0..rows * nm).map(|t| ((t * 104729) % 97) as f64 / 97.0 - 0.5).collect();
            let fast = column_integrals(&coeffs, rows, order, width);
            for i in 0..rows {
                for j in 0..width {
                    azimuthal_integrals(order, 2.0 * PI * j as f64 / width as f64, 2.0 * PI * (j + 1) as f64 / width as f64, &mut tab);
                    let want: f64 = coeffs[i * nm..(i + 1) * nm].iter().zip(&tab).map(|(a, t)| a * t).sum();
                    let got = fast[i * width + j];
                    assert!((got - want).abs() < 1e-13 * nm as f64, "integrals W {width} order {order}: {got} vs {want}");
                }
            }
        }
    }
}

//! Gauss-Legendre quadrature: nodes and weights on [-1, 1], and the point count that integrates a
//! trigonometric polynomial over an interval to double precision.

use std::f64::consts::PI;

/// Nodes (ascending) and weights of the `n`-point Gauss-Legendre rule on [-1, 1]; exact for polynomials
/// of degree `2n - 1`. Newton's iteration on the three-term recurrence from Tricomi's initial guesses.
pub fn gauss_legendre(n: usize) -> (Vec<f64>, Vec<f64>) {
    assert!(n > 0, "gauss_legendre needs at least one node");
    let mut x = vec![0.0; n];
    let mut w = vec![0.0; n];
    let nf = n as f64;
    for i in 0..n.div_ceil(2) {
        // i-th largest root.
        let theta = PI * (i as f64 + 0.75) / (nf + 0.5);
        let mut t = (1.0 - (nf - 1.0) / (8.0 * nf * nf * nf)) * theta.cos();
        let mut dp = 1.0;
        for _ in 0..100 {
            let (p, d) = legendre_and_derivative(n, t);
            dp = d;
            let dt = p / d;
            t -= dt;
            if dt.abs() <= 1e-16 * t.abs().max(1e-300) {
                break;
            }
        }
        let (_, d) = legendre_and_derivative(n, t);
        dp = if d.is_finite() { d } else { dp };
        let wi = 2.0 / ((1.0 - t * t) * dp * dp);
        x[n - 1 - i] = t;
        x[i] = -t;
        w[n - 1 - i] = wi;
        w[i] = wi;
    }
    if n % 2 == 1 {
        x[n / 2] = 0.0;
    }
    (x, w)
}

/// `(P_n(t), P_n'(t))` by the three-term recurrence.
#[inline]
fn legendre_and_derivative(n: usize, t: f64) -> (f64, f64) {
    let (mut p0, mut p1) = (1.0, t);
    for k in 2..=n {
        let kf = k as f64;
        let p2 = ((2.0 * kf - 1.0) * t * p1 - (kf - 1.0) * p0) / kf;
        p0 = p1;
        p1 = p2;
    }
    if n == 0 {
        return (1.0, 0.0);
    }
    let nf = n as f64;
    (p1, nf * (t * p1 - p0) / (t * t - 1.0))
}

/// Number of Gauss-Legendre points that integrates `cos(k t + c)`, `k <= max_freq`, over an interval of
/// length `width` to about 1e-17 relative to its amplitude.
///
/// For an entire integrand the `n`-point error behaves like `(e*omega/(4n))^(2n)` with `omega` the
/// half-width times the frequency; the smallest `n` with that below `e^-40` is returned (at least 3).
pub fn points_for_trig(max_freq: f64, width: f64) -> usize {
    let omega = 0.5 * max_freq * width.abs();
    let mut n = 3usize;
    while (2.0 * n as f64) * (4.0 * n as f64 / (std::f64::consts::E * omega)).ln() < 40.0 {
        n += 1;
    }
    n
}

/// Gauss-Legendre rules cached by point count.
#[derive(Default)]
pub struct GaussCache {
    rules: Vec<Option<(Vec<f64>, Vec<f64>)>>,
}

impl GaussCache {
    pub fn rule(&mut self, n: usize) -> (&[f64], &[f64]) {
        if self.rules.len() <= n {
            self.rules.resize_with(n + 1, || None);
        }
        let r = self.rules[n].get_or_insert_with(|| gauss_legendre(n));
        (&r.0, &r.1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_for_polynomials() {
        for n in [1usize, 2, 5, 16, 64, 257] {
            let (x, w) = gauss_legendre(n);
            assert!((w.iter().sum::<f64>() - 2.0).abs() < 1e-13, "n={n}");
            for deg in 0..(2 * n).min(40) {
                let q: f64 = x.iter().zip(&w).map(|(x, w)| w * x.powi(deg as i32)).sum();
                let exact = if deg % 2 == 1 { 0.0 } else { 2.0 / (deg as f64 + 1.0) };
                assert!((q - exact).abs() < 1e-13, "n={n} deg={deg}: {q} vs {exact}");
            }
            assert!(x.windows(2).all(|p| p[0] < p[1]));
        }
    }

    #[test]
    fn trig_rule_reaches_double_precision() {
        for &(k, width) in &[(1.0, 0.1), (33.0, PI), (129.0, PI), (257.0, 0.3), (5.0, 1e-4)] {
            let n = points_for_trig(k, width);
            let (x, w) = gauss_legendre(n);
            // cos(k t) over [c - h, c + h], c = 0.3.
            let (h, c) = (0.5 * width, 0.3);
            let q: f64 = x.iter().zip(&w).map(|(x, w)| w * h * (k * (c + h * x)).cos()).sum();
            let exact_shift = ((k * (c + h)).sin() - (k * (c - h)).sin()) / k;
            assert!((q - exact_shift).abs() < 1e-15 * width.max(1.0), "k={k} w={width} n={n}: {}", q - exact_shift);
        }
    }
}

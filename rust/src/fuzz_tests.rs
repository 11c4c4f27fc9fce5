//! Property-based fuzzing of the basis, the projection and the warp (issue 5, the stability campaign).
//!
//! Random coefficient vectors (smooth, wild magnitudes, sparse, a sun-like delta that rings everywhere,
//! all zero, negative mean), random small maps with hot texels, orders, depths, epsilons and methods;
//! every warp must satisfy:
//!
//! * every leaf PDF finite and positive (`clamp`: non-negative), and for `robust` at least
//!   `eps^(2K) 4^K / (4 pi)`;
//! * the leaves' probabilities sum to 1 (to 1e-12);
//! * `sample(u)` gives a finite unit direction and a finite PDF equal to `pdf(direction)` bit for bit and
//!   to the table entry of the leaf the tree walk chose, whose cell the direction lies in; for samples
//!   at 0, at the largest f64 and f32 below 1, on the root's splits and just below them;
//! * `pdf` at the poles, on the phi seam and on the deepest level's cell corners is finite and positive.
//!
//! Fast by default (`cargo test`: a fixed seed, [`DEFAULT_CASES`] cases per property). The long run:
//! `SH_FUZZ_CASES=100000 cargo test --release fuzz_ -- --nocapture`, with `SH_FUZZ_SEED=<u64>` for a
//! chosen seed (otherwise a random one when `SH_FUZZ_CASES` is set) and `SH_FUZZ_BIG=1` for larger orders
//! and depths.

use crate::basis::{from_z_phi, num_coeffs, BasisScratch, MAX_ORDER};
use crate::projection::project_latlong;
use crate::warp::{Method, ShWarp};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};
use std::f64::consts::PI;

/// Cases per property in `cargo test`.
const DEFAULT_CASES: u32 = 256;
const ONE_MINUS_EPS: f64 = 1.0 - f64::EPSILON / 2.0;
/// Largest float32 below 1, as an f64.
const ONE_MINUS_EPS32: f64 = 1.0 - f32::EPSILON as f64 / 2.0;

fn env_u64(name: &str) -> Option<u64> {
    std::env::var(name).ok().and_then(|v| v.trim().parse().ok())
}

fn long_run() -> bool {
    env_u64("SH_FUZZ_CASES").is_some()
}

fn big() -> bool {
    env_u64("SH_FUZZ_BIG").unwrap_or(0) != 0
}

fn config(default_cases: u32) -> Config {
    let cases = env_u64("SH_FUZZ_CASES").map(|c| c as u32).unwrap_or(default_cases);
    let rng_seed = match env_u64("SH_FUZZ_SEED") {
        Some(s) => RngSeed::Fixed(s),
        None if long_run() => RngSeed::Random,
        None => RngSeed::Fixed(0x5eed_0005),
    };
    Config { cases, rng_seed, failure_persistence: None, max_shrink_iters: 2000, ..Config::default() }
}

/// Largest order and the leaf-work budget `4^depth * (2 order + 1)` of one case.
fn limits() -> (usize, u32, f64) {
    if big() {
        (MAX_ORDER, 12, 4e8)
    } else if long_run() {
        (128, 11, 6e7)
    } else {
        (40, 9, 3e6)
    }
}

/// How a coefficient vector is made from raw values in [-1, 1].
#[derive(Clone, Copy, Debug)]
enum Shape {
    /// `raw / (1 + l)^alpha`: smooth to rough.
    Decaying(f64),
    /// Magnitudes spread over 16 decades, random signs.
    Wild,
    /// Most coefficients zero.
    Sparse,
    /// A scaled delta at a direction (a sun: rings everywhere) over a small constant sky.
    Sun { z: f64, phi: f64, sky: f64 },
    Zero,
    /// `c_0 <= 0`: a reconstruction negative on average.
    NegativeMean,
}

fn shape() -> impl Strategy<Value = Shape> {
    prop_oneof![
        4 => (0.0..3.0f64).prop_map(Shape::Decaying),
        2 => Just(Shape::Wild),
        1 => Just(Shape::Sparse),
        3 => (-1.0..=1.0f64, 0.0..(2.0 * PI), prop_oneof![Just(0.0), 1e-7..1e-2f64])
            .prop_map(|(z, phi, sky)| Shape::Sun { z, phi, sky }),
        1 => Just(Shape::Zero),
        1 => Just(Shape::NegativeMean),
    ]
}

fn make_coeffs(order: usize, shape: Shape, raw: &[f64], scale: f64) -> Vec<f64> {
    let n = num_coeffs(order);
    let mut c: Vec<f64> = match shape {
        Shape::Decaying(alpha) => (0..n).map(|i| raw[i] / (1.0 + (i as f64).sqrt().floor()).powf(alpha)).collect(),
        Shape::Wild => raw.iter().map(|r| r.signum() * 10f64.powf(16.0 * r.abs() - 8.0)).collect(),
        Shape::Sparse => raw.iter().map(|&r| if r.abs() > 0.8 { r } else { 0.0 }).collect(),
        Shape::Sun { z, phi, sky } => {
            let mut y = vec![0.0; n];
            BasisScratch::new(order).eval_basis(from_z_phi(z, phi), &mut y);
            y[0] += sky * (4.0 * PI).sqrt();
            y
        }
        Shape::Zero => vec![0.0; n],
        Shape::NegativeMean => {
            let mut c: Vec<f64> = raw.to_vec();
            c[0] = -c[0].abs();
            c
        }
    };
    c.iter_mut().for_each(|v| *v *= scale);
    c
}

#[derive(Clone, Debug)]
struct Coeffs {
    order: usize,
    shape: Shape,
    c: Vec<f64>,
}

fn coeffs(max_order: usize) -> impl Strategy<Value = Coeffs> {
    // Scales from subnormal to near overflow (the Wild shape's 1e8 then overflows: invalid input).
    let scale_exp = prop_oneof![4 => -30.0..30.0f64, 1 => -318.0..308.0f64];
    (0..=max_order, shape(), scale_exp).prop_flat_map(|(order, shape, scale_exp)| {
        prop::collection::vec(-1.0..=1.0f64, num_coeffs(order)).prop_map(move |raw| {
            let scale = 10f64.powf(scale_exp);
            Coeffs { order, shape, c: make_coeffs(order, shape, &raw, scale) }
        })
    })
}

fn method() -> impl Strategy<Value = Method> {
    prop_oneof![6 => Just(Method::Robust), 2 => Just(Method::Offset), 1 => Just(Method::Clamp), 1 => Just(Method::Uniform)]
}

/// A fraction in [0, 1] of the log-range of admissible epsilons (1 gives exactly 1/2, 0 the smallest
/// one the depth admits).
fn eps_fraction() -> impl Strategy<Value = f64> {
    prop_oneof![6 => 0.0..=1.0f64, 1 => Just(0.0), 1 => Just(1.0)]
}

/// The epsilon at `frac` of `[eps_min(depth), 1/2]` on a log scale, `eps_min` the smallest that the
/// warp accepts at this depth (just above `10^(-300 / (2 depth))`; 1e-12 at depth 0).
fn epsilon_at(depth: u32, frac: f64) -> f64 {
    if frac >= 1.0 {
        return 0.5;
    }
    let lo = if depth == 0 { 1e-12 } else { 10f64.powf(-300.0 / (2.0 * depth as f64)) * (1.0 + 1e-12) };
    (lo.ln() + frac * (0.5f64.ln() - lo.ln())).exp().min(0.5)
}

fn unit_sample() -> impl Strategy<Value = f64> {
    prop_oneof![
        8 => 0.0..1.0f64,
        1 => Just(0.0),
        1 => Just(ONE_MINUS_EPS),
        1 => Just(ONE_MINUS_EPS32),
        1 => Just(f64::MIN_POSITIVE),
        1 => Just(0.5),
    ]
}

fn samples() -> impl Strategy<Value = Vec<[f64; 2]>> {
    prop::collection::vec((unit_sample(), unit_sample()).prop_map(|(a, b)| [a, b]), 1..48)
}

/// Neumaier-compensated sum.
fn sum(values: impl Iterator<Item = f64>) -> f64 {
    let (mut s, mut comp) = (0.0f64, 0.0f64);
    for v in values {
        let t = s + v;
        comp += if s.abs() >= v.abs() { (s - t) + v } else { (v - t) + s };
        s = t;
    }
    s + comp
}

fn next_down(x: f64) -> f64 {
    if x > 0.0 {
        f64::from_bits(x.to_bits() - 1)
    } else {
        x
    }
}

/// All invariants of one warp; `Err` describes the first violation.
/// `may_overflow`: the warped function's integral can exceed f64::MAX (see [`integral_may_overflow`]), so
/// that the reported root integral (not used for sampling) may be inf.
fn check_warp(w: &ShWarp, method: Method, eps: f64, us: &[[f64; 2]], may_overflow: bool) -> Result<(), TestCaseError> {
    let depth = w.depth();
    let res = 1usize << depth;
    let leaves = w.leaf_pdf();
    let cell = 4.0 * PI / (res * res) as f64;
    prop_assert!(w.root_integral().is_finite() || may_overflow, "root integral {}", w.root_integral());
    if let Some((k, p)) = leaves.iter().enumerate().find(|(_, p)| !p.is_finite() || **p < 0.0) {
        return Err(TestCaseError::fail(format!("leaf {k} has pdf {p:e}")));
    }
    if method != Method::Clamp {
        if let Some((k, p)) = leaves.iter().enumerate().find(|(_, p)| **p <= 0.0) {
            return Err(TestCaseError::fail(format!("leaf {k} has pdf {p:e}")));
        }
    }
    if method == Method::Robust {
        let bound = eps.powi(2 * depth as i32) * (res * res) as f64 / (4.0 * PI);
        let min = leaves.iter().cloned().fold(f64::INFINITY, f64::min);
        prop_assert!(min >= bound * (1.0 - 1e-9), "smallest leaf pdf {min:e} below eps^(2K) bound {bound:e}");
    }
    let total = sum(leaves.iter().map(|p| p * cell));
    prop_assert!((total - 1.0).abs() <= 1e-12, "leaf probabilities sum to 1 + {:e}", total - 1.0);

    // Samples: the given ones, the root's split points and just below them.
    let mut all: Vec<[f64; 2]> = us.to_vec();
    if depth > 0 {
        let (pz, pp) = (w.split_z()[0], w.split_phi()[0]);
        all.extend([[pz, pp], [next_down(pz), next_down(pp)], [pz, 0.0], [0.0, pp]]);
    }
    for u in all {
        let (d, p) = w.sample(u);
        let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        prop_assert!(d.iter().all(|x| x.is_finite()) && (norm - 1.0).abs() <= 1e-15, "u {u:?}: direction {d:?}, norm {norm}");
        prop_assert!(p.is_finite() && (p > 0.0 || method == Method::Clamp), "u {u:?}: pdf {p:e}");
        prop_assert_eq!(p.to_bits(), w.pdf(d).to_bits(), "u {:?}: sample pdf {:e} vs pdf(d) {:e}", u, p, w.pdf(d));
        let (i, j, fz, fp) = w.sample_leaf(u);
        prop_assert!((0.0..1.0).contains(&fz) && (0.0..1.0).contains(&fp), "u {u:?}: leaf position ({fz}, {fp})");
        prop_assert_eq!(w.leaf_of(d), (i, j), "u {:?}: direction outside the sampled leaf", u);
        prop_assert_eq!(p.to_bits(), leaves[(i << depth) + j].to_bits());
    }

    // Directions at the poles, on the seam, and on corners of the deepest cells.
    let mut dirs = vec![[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [1.0, -0.0, 0.0], [1.0, -1e-300, 0.0]];
    for &(i, j) in &[(0usize, 0usize), (res / 2, res / 2), (res - 1, res - 1), (res / 3, 2 * res / 3), (1, res - 1)] {
        dirs.push(from_z_phi(-1.0 + 2.0 * i as f64 / res as f64, 2.0 * PI * j as f64 / res as f64));
    }
    for d in dirs {
        let p = w.pdf(d);
        prop_assert!(p.is_finite() && (p > 0.0 || method == Method::Clamp), "pdf {p:e} at {d:?}");
    }
    Ok(())
}

/// Whether the integral of |f^| + offset can exceed f64::MAX: its bound `sqrt(4 pi) |c|_2 + 4 pi offset`,
/// computed without overflowing on the way, is at least f64::MAX / 2. (Found by the long fuzz: order 5,
/// one coefficient -3.1e307, offset: the shifted function's integral is 3.9e308 and the root integral inf.)
fn integral_may_overflow(c: &[f64], offset: f64) -> bool {
    let max = c.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let norm = if max == 0.0 { 0.0 } else { max * c.iter().map(|v| (v / max) * (v / max)).sum::<f64>().sqrt() };
    let bound = (4.0 * PI).sqrt() * norm + 4.0 * PI * offset.abs();
    !(bound < f64::MAX / 2.0)
}

/// The deepest depth within the leaf-work budget at this order.
fn capped_depth(depth: u32, order: usize, budget: f64) -> u32 {
    let mut d = depth;
    while d > 0 && 4f64.powi(d as i32) * (2 * order + 1) as f64 > budget {
        d -= 1;
    }
    d
}

#[test]
fn fuzz_warp_on_random_coefficients() {
    let (max_order, max_depth, budget) = limits();
    let strategy = (coeffs(max_order), 0..=max_depth, eps_fraction(), method(), samples());
    proptest!(config(DEFAULT_CASES), |((c, depth, frac, method, us) in strategy)| {
        let depth = capped_depth(depth, c.order, budget);
        let eps = epsilon_at(depth, frac);
        if c.c.iter().any(|v| !v.is_finite()) {
            let e = ShWarp::new(&c.c, depth, eps, method).err();
            prop_assert_eq!(e.map(|e| e.argument), Some("coeffs"), "non-finite coefficients accepted");
            return Ok(());
        }
        let w = ShWarp::new(&c.c, depth, eps, method)
            .map_err(|e| TestCaseError::fail(format!("valid input rejected: {e}")))?;
        check_warp(&w, method, eps, &us, integral_may_overflow(&c.c, w.offset()))?;
        if matches!(c.shape, Shape::Zero | Shape::NegativeMean) && method == Method::Robust && c.c[0] <= 0.0 {
            // c_0 <= 0: the integral over the sphere is not positive, so the warp is uniform.
            prop_assert!(w.leaf_pdf().iter().all(|&p| p == 1.0 / (4.0 * PI)), "c_0 {} <= 0 but not uniform", c.c[0]);
        }
    });
}

/// A small map: a background (possibly black) with hot texels (a sun 1e8 brighter, a single lit texel),
/// occasionally a negative texel.
#[derive(Clone, Debug)]
struct Map {
    h: usize,
    w: usize,
    values: Vec<f64>,
}

fn map() -> impl Strategy<Value = Map> {
    (1usize..=24, 1usize..=48).prop_flat_map(|(h, w)| {
        let background = prop_oneof![Just(0.0), 1e-6..1.0f64];
        let hot = prop::collection::vec((0..h, 0..w, 1e-3..1e8f64), 0..4);
        let negative = prop::option::weighted(0.1, (0..h, 0..w, 1e-3..1.0f64));
        (background, hot, negative).prop_map(move |(b, hot, neg)| {
            let mut values = vec![b; h * w];
            for (i, j, v) in hot {
                values[i * w + j] = v;
            }
            if let Some((i, j, v)) = neg {
                values[i * w + j] = -v;
            }
            Map { h, w, values }
        })
    })
}

#[test]
fn fuzz_projection_and_warp_on_random_maps() {
    let (max_order, max_depth, budget) = limits();
    let strategy = (map(), 0..=max_order.min(64), 0..=max_depth, eps_fraction(), samples());
    proptest!(config(DEFAULT_CASES / 2), |((m, order, depth, frac, us) in strategy)| {
        let c = project_latlong(&m.values, m.h, m.w, order);
        prop_assert!(c.iter().all(|v| v.is_finite()), "non-finite coefficient");
        // c_0 is the map's integral over the sphere, over sqrt(4 pi).
        let rows: Vec<f64> = (0..m.h).map(|i| (PI * i as f64 / m.h as f64).cos() - (PI * (i + 1) as f64 / m.h as f64).cos()).collect();
        let integral = sum((0..m.h * m.w).map(|k| m.values[k] * rows[k / m.w] * 2.0 * PI / m.w as f64));
        let scale = sum(m.values.iter().map(|v| v.abs())) * 4.0 * PI;
        prop_assert!((c[0] * (4.0 * PI).sqrt() - integral).abs() <= 1e-12 * scale, "c_0 {} vs integral {}", c[0], integral);
        let depth = capped_depth(depth, order, budget);
        let eps = epsilon_at(depth, frac);
        let w = ShWarp::new(&c, depth, eps, Method::Robust)
            .map_err(|e| TestCaseError::fail(format!("valid input rejected: {e}")))?;
        check_warp(&w, Method::Robust, eps, &us, integral_may_overflow(&c, 0.0))?;
    });
}

/// The basis at random orders up to the maximum and random directions (poles included): finite, and
/// each band bounded by the addition theorem, `sum_m Y_lm^2 = (2l + 1) / (4 pi)`.
#[test]
fn fuzz_basis_addition_theorem() {
    let dir = prop_oneof![
        6 => (-1.0..=1.0f64, 0.0..(2.0 * PI)).prop_map(|(z, phi)| from_z_phi(z, phi)),
        1 => Just([0.0, 0.0, 1.0]),
        1 => Just([0.0, 0.0, -1.0]),
        1 => (0.0..(2.0 * PI)).prop_map(|phi| from_z_phi(1.0 - 1e-15, phi)),
    ];
    proptest!(config(DEFAULT_CASES), |((order, d) in (0..=MAX_ORDER, dir))| {
        let mut y = vec![0.0; num_coeffs(order)];
        BasisScratch::new(order).eval_basis(d, &mut y);
        for l in 0..=order {
            let band = sum(y[l * l..(l + 1) * (l + 1)].iter().map(|v| v * v));
            let expect = (2 * l + 1) as f64 / (4.0 * PI);
            prop_assert!((band - expect).abs() <= 1e-11 * expect, "order {order} l {l} at {d:?}: {band} vs {expect}");
        }
    });
}

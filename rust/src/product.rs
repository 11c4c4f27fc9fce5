//! Product sampling: environment x clamped cosine at a shading normal, warped on the fly per sample.
//!
//! **Domain.** `u` in `[0,1)^2` maps to a unit direction of the *map's* frame (Mitsuba's `envmap`
//! frame: `d = (sin phi sin theta, cos theta, -cos phi sin theta)`) through the area-preserving rectangle
//! `(Z, phi)` in `[-1,1] x [0, 2 pi)` with `Z = cos theta = d.y` and `phi` the map's azimuth `2 pi u`. The
//! tree is laid in the map's own coordinates so that its cells' integrals of the map's texels are exact
//! and separable (a texel row is a `Z` band, a texel column a `phi` band). In tree coordinates a direction
//! is `t = (sqrt(1-Z^2) cos phi, sqrt(1-Z^2) sin phi, Z) = (-d.z, d.x, d.y)`. **Measure.** Solid angle.
//!
//! **Lobe.** The clamped cosine `max(0, n.w)` truncated to SH order 2 is the zonal harmonic rotated to
//! `n`; as a function it is the quadratic `g(n.w)` with `g(t) = 3/32 + t/2 + 15/32 t^2` (from the bands
//! `pi, 2 pi/3, pi/4` of the clamped cosine: 99.2 % of its energy). It is negative for `n.w` in about
//! `(-0.86, -0.21)`, behind the surface: there the seed's robust rules take over.
//!
//! **Tree.** Depth `D` (leaves `2^D x 2^D`), split like [`crate::warp`] (z first, then phi in the chosen
//! half, `u` rescaled). The first `K` levels (`product_levels`) split by the *exact* integrals
//! `W(cell) = integral over cell of L(w) g(n.w) dw = g0 M0 + g1 n.M1 + g2 n^T M2 n` from the cell's
//! moments `M0 = int L`, `M1 = int L t`, `M2 = int L t t^T` of the map's luminance `L` (piecewise constant
//! on texels, the function the projection sees), tabulated per cell. Below level `K` the cosine varies
//! little within a cell and the splits follow the environment alone (`int L` per cell, tabulated
//! splits). Every split obeys the seed's rules as `crate::warp` states them: a node whose product
//! integral `W(T)` is not positive (at most `TAU` of `|W(lower)| + |W(upper)|`) stops, and everything
//! below it is uniform; otherwise `p_z = clamp(W(lower) / W(T), eps, 1-eps)`, and in the chosen half `H`
//! `p_phi = clamp(W(left) / W(H), eps, 1-eps)` if `W(H) > TAU (|W(left)| + |W(right)|)`, else 1/2. So
//! every direction has positive density and the estimator is unbiased for any integrand.
//!
//! **Cost.** A walk reads two moment rows per product level (20 values): the lower half's and the left
//! quadrant's of the chosen half; the node's own integral is carried down from its parent, and each
//! complement is a difference (`W(upper) = W(T) - W(lower)`), computed the same way by `sample` and
//! `pdf`. Reading both halves' rows instead (30 values, no carried integral) brings the float32 walk
//! 10x closer to this f64 one (99.9th percentile of PDF error 1e-4 instead of 1.3e-3 around a sun) but
//! cost 25 % of `pdf_direction`'s speed and dropped the main scene's efficiency gain from 1.35x to
//! 1.23x; the float32 error changes no expectation (sample and PDF use the same float32 values).
//!
//! **PDF.** `pdf = 4^D / (4 pi) * prod_{levels} p_z p_phi` along the leaf's path: the first `K` factors
//! computed from `n` (the same arithmetic in `sample` and `pdf`), the rest one table entry per leaf.
//! **Inverse.** Not provided: `u` depends on `n`, and no caller needs it.

use crate::error::{ArgError, Result};
use crate::warp::{build_tables, level_offset, phi_sector, EDGE_GUARD, MAX_DEPTH};
use rayon::prelude::*;
use std::f64::consts::PI;

/// Coefficients `(g0, g1, g2)` of the order-2 clamped-cosine lobe `g(t) = g0 + g1 t + g2 t^2`.
pub const LOBE: [f64; 3] = [3.0 / 32.0, 0.5, 15.0 / 32.0];

/// `LOBE` plus the smallest constant that makes it non-negative (`-min g = 19/480` at `t = -8/15`):
/// the offset baseline of Jarosz et al. applied to the lobe.
pub const LOBE_OFFSET: [f64; 3] = [3.0 / 32.0 + 19.0 / 480.0, 0.5, 15.0 / 32.0];

/// A product node stops when its integral is at most this fraction of its children's absolute sum:
/// below it, float32 rounding of the tables could flip its sign.
pub const TAU: f64 = 1e-5;

/// Deepest `product_levels`: the moment tables hold `40 * (4^K - 1) / 3` values.
pub const MAX_PRODUCT_LEVELS: u32 = 8;

/// Moments per cell, in this order (tree coordinates `t = (x, y, z)`):
/// `1, x, y, z, xx, yy, zz, xy, xz, yz`.
pub const MOMENTS: usize = 10;

/// Largest `u` below 1 in f64.
const ONE_MINUS_EPS: f64 = 1.0 - f64::EPSILON / 2.0;

/// Which antiderivative in `Z` and in `phi` each moment factors into.
/// Z parts: `1, z, z^2, s, z s, s^2` with `s = sqrt(1 - z^2)`; phi parts: `1, cos, sin, cos^2, sin^2, sin cos`.
const FACTORS: [(usize, usize); MOMENTS] = [(0, 0), (3, 1), (3, 2), (1, 0), (5, 3), (5, 4), (2, 0), (5, 5), (4, 1), (4, 2)];

#[inline]
fn z_antiderivatives(z: f64) -> [f64; 6] {
    let s = ((1.0 - z) * (1.0 + z)).max(0.0).sqrt();
    [z, 0.5 * z * z, z * z * z / 3.0, 0.5 * (z * s + z.clamp(-1.0, 1.0).asin()), -s * s * s / 3.0, z - z * z * z / 3.0]
}

#[inline]
fn phi_antiderivatives(p: f64) -> [f64; 6] {
    let (s, c) = p.sin_cos();
    let (s2, _) = (2.0 * p).sin_cos();
    [p, s, -c, 0.5 * p + 0.25 * s2, 0.5 * p - 0.25 * s2, 0.5 * s * s]
}

/// Integrals of the six factors over the overlaps of `bands` (edges, increasing) with the `res` equal
/// cells of `[lo, hi)`: for each band, the list of `(cell, integrals)`.
fn overlaps(edges: &[f64], lo: f64, hi: f64, res: usize, f: fn(f64) -> [f64; 6]) -> Vec<Vec<(usize, [f64; 6])>> {
    let step = (hi - lo) / res as f64;
    edges
        .windows(2)
        .map(|w| {
            let (a, b) = (w[0].min(w[1]), w[0].max(w[1]));
            let first = (((a - lo) / step).floor().max(0.0) as usize).min(res - 1);
            let last = ((((b - lo) / step).ceil() as usize).max(first + 1)).min(res);
            (first..last)
                .filter_map(|cell| {
                    let (c0, c1) = (lo + cell as f64 * step, lo + (cell + 1) as f64 * step);
                    let (x0, x1) = (a.max(c0), b.min(c1));
                    (x1 > x0).then(|| {
                        let (f0, f1) = (f(x0), f(x1));
                        (cell, std::array::from_fn(|q| f1[q] - f0[q]))
                    })
                })
                .collect()
        })
        .collect()
}

/// Moments of the luminance over the `2^level x 2^level` cells of the tree, row `a` along `Z`: for
/// each cell the `MOMENTS` values (only those listed in `which`, the others 0), row-major `(a, b, q)`.
/// Texel `(r, c)` of an `h x w` map covers `theta in [r, r+1) pi/h`, `phi in [c, c+1) 2 pi/w`.
pub fn cell_moments(lum: &[f64], h: usize, w: usize, level: u32, which: &[usize]) -> Vec<f64> {
    let res = 1usize << level;
    let z_edges: Vec<f64> = (0..=h).map(|r| (r as f64 * PI / h as f64).cos()).collect();
    let p_edges: Vec<f64> = (0..=w).map(|c| c as f64 * 2.0 * PI / w as f64).collect();
    let zo = overlaps(&z_edges, -1.0, 1.0, res, z_antiderivatives);
    let po = overlaps(&p_edges, 0.0, 2.0 * PI, res, phi_antiderivatives);
    let zparts: Vec<usize> = {
        let mut v: Vec<usize> = which.iter().map(|&q| FACTORS[q].0).collect();
        v.sort_unstable();
        v.dedup();
        v
    };
    // rows[a][zpart][c]: the luminance integrated over Z within leaf row a, per texel column.
    let rows: Vec<Vec<Vec<f64>>> = (0..res)
        .into_par_iter()
        .map(|a| {
            let mut acc = vec![vec![0.0; w]; 6];
            for (r, cells) in zo.iter().enumerate() {
                for (cell, ints) in cells {
                    if *cell != a {
                        continue;
                    }
                    let texels = &lum[r * w..(r + 1) * w];
                    for &zp in &zparts {
                        let f = ints[zp];
                        acc[zp].iter_mut().zip(texels).for_each(|(o, &l)| *o += f * l);
                    }
                }
            }
            acc
        })
        .collect();
    let mut out = vec![0.0; res * res * MOMENTS];
    out.par_chunks_mut(res * MOMENTS).enumerate().for_each(|(a, row)| {
        for (c, cells) in po.iter().enumerate() {
            for (b, ints) in cells {
                for &q in which {
                    let (zp, pp) = FACTORS[q];
                    row[b * MOMENTS + q] += rows[a][zp][c] * ints[pp];
                }
            }
        }
    });
    out
}

/// The ten weights `w_q` with `W(cell) = sum_q w_q M_q(cell)` for the normal `n` (tree coordinates).
#[inline]
pub fn lobe_weights(lobe: [f64; 3], n: [f64; 3]) -> [f64; MOMENTS] {
    let [g0, g1, g2] = lobe;
    let [x, y, z] = n;
    [g0, g1 * x, g1 * y, g1 * z, g2 * x * x, g2 * y * y, g2 * z * z, 2.0 * g2 * x * y, 2.0 * g2 * x * z, 2.0 * g2 * y * z]
}

/// The z-split of a product node from its integral `node` and its lower half's `lower`:
/// `(p_z, stop)`.
#[inline]
pub fn z_split(node: f64, lower: f64, eps: f64) -> (f64, bool) {
    let upper = node - lower;
    if !(node > TAU * (lower.abs() + upper.abs())) {
        return (0.5, true);
    }
    ((lower / node).clamp(eps, 1.0 - eps), false)
}

/// The phi-split inside a half of integral `half` whose left quadrant has `left`.
#[inline]
pub fn phi_split(half: f64, left: f64, eps: f64) -> f64 {
    let right = half - left;
    if half > TAU * (left.abs() + right.abs()) {
        (left / half).clamp(eps, 1.0 - eps)
    } else {
        0.5
    }
}

/// Moment rows per product node: lower half, lower-left quadrant, upper-left quadrant.
pub const ROWS: usize = 3;

/// The product warp of one environment map.
#[derive(Clone, Debug)]
pub struct ProductWarp {
    depth: u32,
    product_levels: u32,
    epsilon: f64,
    lobe: [f64; 3],
    /// Per node `(k, i, j)` of levels `0..K`, at `level_offset(k) + i 2^k + j`: three rows of
    /// `MOMENTS`, those of its lower z-half, its lower-left and its upper-left quadrant; normalised so
    /// that the whole sphere's `M0` is 1.
    moments: Vec<f64>,
    /// The whole sphere's moments (same normalisation).
    root: [f64; MOMENTS],
    /// The environment-only splits, laid out as [`crate::ShWarp`]'s (only levels `K..D` are read).
    split_z: Vec<f64>,
    split_phi: Vec<f64>,
    /// Per leaf: its probability given its level-`K` ancestor, times `4^(D-K)` (1 where uniform).
    leaf_cond: Vec<f64>,
}

impl ProductWarp {
    /// Builds the warp of the `h x w` luminance `lum` (row-major, Mitsuba's lat-long layout).
    /// `lobe`: `(g0, g1, g2)` of `g(t)`, normally [`LOBE`] (or [`LOBE_OFFSET`]).
    pub fn new(lum: &[f64], h: usize, w: usize, depth: u32, product_levels: u32, epsilon: f64, lobe: [f64; 3]) -> Result<Self> {
        if let Some(v) = lobe.iter().find(|v| !v.is_finite()) {
            return Err(ArgError::new("lobe", format!("{lobe:?} has the non-finite coefficient {v}")));
        }
        if h == 0 || w == 0 || lum.len() != h * w {
            return Err(ArgError::new("luminance", format!("{} values do not form a non-empty {h} x {w} image", lum.len())));
        }
        if let Some((i, v)) = lum.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(ArgError::new("luminance", format!("texel {} (row {}, column {}) is {v}; all must be finite", i, i / w, i % w)));
        }
        if depth > MAX_DEPTH {
            return Err(ArgError::new("depth", format!("{depth} is outside the supported range 0..={MAX_DEPTH}")));
        }
        if product_levels > depth.min(MAX_PRODUCT_LEVELS) {
            return Err(ArgError::new(
                "product_levels",
                format!("{product_levels} is outside 0..={} (at most depth {depth} and {MAX_PRODUCT_LEVELS})", depth.min(MAX_PRODUCT_LEVELS)),
            ));
        }
        if !(epsilon >= 1e-6 && epsilon <= 0.5) {
            return Err(ArgError::new("epsilon", format!("{epsilon:?} is outside [1e-6, 1/2]")));
        }
        // Scale-free: normalise by the largest texel so sums neither overflow nor underflow.
        let peak = lum.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let scaled: Vec<f64> = if peak > 0.0 { lum.iter().map(|v| v / peak).collect() } else { lum.to_vec() };
        let k = product_levels;
        let all: Vec<usize> = (0..MOMENTS).collect();
        // Moments of levels 1..=K, then grouped per parent node.
        let mut moments = vec![0.0; level_offset(k) * ROWS * MOMENTS];
        let mut root = [0.0; MOMENTS];
        if k > 0 {
            let mut level = cell_moments(&scaled, h, w, k, &all);
            for lk in (1..=k).rev() {
                let cres = 1usize << lk;
                let res = cres / 2;
                let mut parent = vec![0.0; res * res * MOMENTS];
                for i in 0..res {
                    for j in 0..res {
                        let cell = |a: usize, b: usize| &level[((2 * i + a) * cres + 2 * j + b) * MOMENTS..][..MOMENTS];
                        let row = (level_offset(lk - 1) + i * res + j) * ROWS * MOMENTS;
                        for q in 0..MOMENTS {
                            let (ll, lr, ul, ur) = (cell(0, 0)[q], cell(0, 1)[q], cell(1, 0)[q], cell(1, 1)[q]);
                            moments[row + q] = ll + lr;
                            moments[row + MOMENTS + q] = ll;
                            moments[row + 2 * MOMENTS + q] = ul;
                            parent[(i * res + j) * MOMENTS + q] = (ll + lr) + (ul + ur);
                        }
                    }
                }
                level = parent;
            }
            root.copy_from_slice(&level[..MOMENTS]);
        } else {
            root.copy_from_slice(&cell_moments(&scaled, h, w, 0, &all)[..MOMENTS]);
        }
        let total = root[0];
        if total > 0.0 {
            moments.iter_mut().for_each(|m| *m /= total);
            root.iter_mut().for_each(|m| *m /= total);
        }
        // The environment alone, leaf by leaf, through the robust rules (the luminance is >= 0 in any
        // real map; where it is not, the rules still give a valid warp).
        let leaves: Vec<f64> = cell_moments(&scaled, h, w, depth, &[0]).chunks(MOMENTS).map(|m| m[0]).collect();
        let (split_z, split_phi, leaf_pdf, _) = build_tables(leaves, depth, epsilon);
        // leaf_pdf * 4pi / 4^D is the leaf's probability; divided by its level-K ancestor's, times
        // 4^(D-K): the conditional density factor.
        let (res, kres) = (1usize << depth, 1usize << k);
        let shift = depth - k;
        let mut ancestor = vec![0.0; kres * kres];
        for i in 0..res {
            for j in 0..res {
                ancestor[(i >> shift) * kres + (j >> shift)] += leaf_pdf[i * res + j];
            }
        }
        let leaf_cond = (0..res * res)
            .map(|n| {
                let (i, j) = (n / res, n % res);
                let a = ancestor[(i >> shift) * kres + (j >> shift)];
                if a > 0.0 { leaf_pdf[n] / a * (1usize << (2 * shift)) as f64 } else { 1.0 }
            })
            .collect();
        Ok(Self { depth, product_levels: k, epsilon, lobe, moments, root, split_z, split_phi, leaf_cond })
    }

    #[inline]
    pub fn depth(&self) -> u32 {
        self.depth
    }
    #[inline]
    pub fn product_levels(&self) -> u32 {
        self.product_levels
    }
    #[inline]
    pub fn epsilon(&self) -> f64 {
        self.epsilon
    }
    #[inline]
    pub fn lobe(&self) -> [f64; 3] {
        self.lobe
    }
    pub fn moments(&self) -> &[f64] {
        &self.moments
    }
    pub fn root_moments(&self) -> [f64; MOMENTS] {
        self.root
    }
    pub fn split_z(&self) -> &[f64] {
        &self.split_z
    }
    pub fn split_phi(&self) -> &[f64] {
        &self.split_phi
    }
    pub fn leaf_cond(&self) -> &[f64] {
        &self.leaf_cond
    }
    pub fn table_bytes(&self) -> usize {
        8 * (self.moments.len() + self.split_z.len() + self.split_phi.len() + self.leaf_cond.len())
    }

    /// Product integral of moment row `row` (0 lower half, 1 lower-left, 2 upper-left) of product
    /// node `(k, i, j)` for lobe weights `lw`.
    #[inline]
    fn row(&self, k: u32, i: usize, j: usize, row: usize, lw: &[f64; MOMENTS]) -> f64 {
        let node = level_offset(k) + (i << k) + j;
        dot(&self.moments[(node * ROWS + row) * MOMENTS..][..MOMENTS], lw)
    }

    /// One product level at node `(k, i, j)` of integral `w`: with `choose_upper` deciding the z-half
    /// from `p_z`, and `choose_right` the phi-half from `p_phi`, the chosen quadrant's probability
    /// factor `4 p_z p_phi`, its integral, the two choices and whether the node stops.
    #[inline]
    fn level(
        &self,
        k: u32,
        i: usize,
        j: usize,
        w: f64,
        lw: &[f64; MOMENTS],
        choose_upper: impl FnOnce(f64) -> bool,
        choose_right: impl FnOnce(f64) -> bool,
    ) -> (f64, f64, bool, bool, bool) {
        let lower = self.row(k, i, j, 0, lw);
        let (pz, stop) = z_split(w, lower, self.epsilon);
        if stop {
            let (u, r) = (choose_upper(0.5), choose_right(0.5));
            return (1.0, 0.0, u, r, true);
        }
        let upper = choose_upper(pz);
        let (half, left) = if upper { (w - lower, self.row(k, i, j, 2, lw)) } else { (lower, self.row(k, i, j, 1, lw)) };
        let pp = phi_split(half, left, self.epsilon);
        let right = choose_right(pp);
        let factor = 4.0 * if upper { 1.0 - pz } else { pz } * if right { 1.0 - pp } else { pp };
        (factor, if right { half - left } else { left }, upper, right, false)
    }

    /// A direction (map frame) for normal `n` (map frame, unit; zero for "no normal": the lobe is then
    /// constant) and `u`, and its PDF.
    pub fn sample(&self, n: [f64; 3], u: [f64; 2]) -> ([f64; 3], f64) {
        let lw = lobe_weights(self.lobe, to_tree(n));
        let mut uz = u[0].clamp(0.0, ONE_MINUS_EPS);
        let mut up = u[1].clamp(0.0, ONE_MINUS_EPS);
        let (mut i, mut j) = (0usize, 0usize);
        let mut prob = 1.0;
        let mut stopped = false;
        let mut w = dot(&self.root, &lw);
        // Rescales the used coordinate into the chosen half: `(u - p) / (1 - p)` or `u / p`.
        let descend = |v: &mut f64, p: f64| -> bool {
            let hi = *v >= p;
            *v = if hi { (*v - p) / (1.0 - p) } else { *v / p }.min(ONE_MINUS_EPS);
            hi
        };
        for k in 0..self.depth {
            let (upper, right) = if !stopped && k < self.product_levels {
                let (factor, wq, upper, right, stop) =
                    self.level(k, i, j, w, &lw, |p| descend(&mut uz, p), |p| descend(&mut up, p));
                stopped = stop;
                prob *= factor;
                w = wq;
                (upper, right)
            } else {
                let node = level_offset(k) + (i << k) + j;
                let pz = if stopped { 0.5 } else { self.split_z[node] };
                let upper = descend(&mut uz, pz);
                let pp = if stopped { 0.5 } else { self.split_phi[2 * node + upper as usize] };
                (upper, descend(&mut up, pp))
            };
            i = 2 * i + upper as usize;
            j = 2 * j + right as usize;
        }
        let mut d = self.leaf_point(i, j, uz, up);
        if self.leaf_of(d) != (i, j) {
            d = self.leaf_point(i, j, uz.clamp(EDGE_GUARD, 1.0 - EDGE_GUARD), up.clamp(EDGE_GUARD, 1.0 - EDGE_GUARD));
        }
        (d, self.finish(prob, stopped, i, j))
    }

    /// Density per unit solid angle at the unit direction `d` (map frame) for normal `n`.
    pub fn pdf(&self, n: [f64; 3], d: [f64; 3]) -> f64 {
        let lw = lobe_weights(self.lobe, to_tree(n));
        let (li, lj) = self.leaf_of(d);
        let mut prob = 1.0;
        let mut w = dot(&self.root, &lw);
        for k in 0..self.product_levels {
            let shift = self.depth - k;
            let (upper, right) = ((li >> (shift - 1)) & 1 == 1, (lj >> (shift - 1)) & 1 == 1);
            let (factor, wq, _, _, stop) = self.level(k, li >> shift, lj >> shift, w, &lw, |_| upper, |_| right);
            if stop {
                return self.finish(prob, true, li, lj);
            }
            prob *= factor;
            w = wq;
        }
        self.finish(prob, false, li, lj)
    }

    #[inline]
    fn finish(&self, prob: f64, stopped: bool, i: usize, j: usize) -> f64 {
        let cond = if stopped { 1.0 } else { self.leaf_cond[(i << self.depth) + j] };
        prob * cond / (4.0 * PI)
    }

    #[inline]
    fn leaf_point(&self, i: usize, j: usize, fz: f64, fp: f64) -> [f64; 3] {
        let res = (1usize << self.depth) as f64;
        let z = (-1.0 + 2.0 * (i as f64 + fz) / res).clamp(-1.0, 1.0);
        let phi = 2.0 * PI * (j as f64 + fp) / res;
        let s = ((1.0 - z) * (1.0 + z)).max(0.0).sqrt();
        let (sp, cp) = phi.sin_cos();
        from_tree([s * cp, s * sp, z])
    }

    /// Leaf `(i, j)` containing the unit direction `d` (map frame).
    #[inline]
    pub fn leaf_of(&self, d: [f64; 3]) -> (usize, usize) {
        let res = 1usize << self.depth;
        let t = to_tree(d);
        let i = (((t[2].clamp(-1.0, 1.0) + 1.0) * 0.5 * res as f64) as usize).min(res - 1);
        (i, phi_sector(t[0], t[1], res))
    }
}

#[inline]
fn dot(m: &[f64], lw: &[f64; MOMENTS]) -> f64 {
    m.iter().zip(lw).map(|(a, b)| a * b).sum()
}

/// Tree coordinates of a map-frame vector: `(-d.z, d.x, d.y)`.
#[inline]
pub fn to_tree(d: [f64; 3]) -> [f64; 3] {
    [-d[2], d[0], d[1]]
}

/// Map-frame vector of tree coordinates `t`: `(t.y, t.z, -t.x)`.
#[inline]
pub fn from_tree(t: [f64; 3]) -> [f64; 3] {
    [t[1], t[2], -t[0]]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::basis::from_z_phi;

    fn test_map(h: usize, w: usize) -> Vec<f64> {
        // A dim sky, a bright sun and a black lower band: zeros, a peak and smooth parts.
        (0..h * w)
            .map(|n| {
                let (r, c) = (n / w, n % w);
                let (v, u) = ((r as f64 + 0.5) / h as f64, (c as f64 + 0.5) / w as f64);
                if v > 0.8 {
                    0.0
                } else if (v - 0.3).abs() < 0.03 && (u - 0.6).abs() < 0.02 {
                    500.0
                } else {
                    0.2 + v
                }
            })
            .collect()
    }

    /// Moments over the cell `z x p` by a 24 x 24 midpoint rule inside each texel's overlap with it
    /// (where the integrand is smooth): independent of the closed forms of `cell_moments`.
    fn brute_moments(lum: &[f64], h: usize, w: usize, z: (f64, f64), p: (f64, f64)) -> [f64; MOMENTS] {
        let n = 24;
        let mut out = [0.0; MOMENTS];
        for r in 0..h {
            let (tz0, tz1) = (((r + 1) as f64 * PI / h as f64).cos(), (r as f64 * PI / h as f64).cos());
            let (z0, z1) = (tz0.max(z.0), tz1.min(z.1));
            if z1 <= z0 {
                continue;
            }
            for c in 0..w {
                let (p0, p1) = ((c as f64 * 2.0 * PI / w as f64).max(p.0), ((c + 1) as f64 * 2.0 * PI / w as f64).min(p.1));
                if p1 <= p0 {
                    continue;
                }
                let cell = lum[r * w + c] * (z1 - z0) * (p1 - p0) / (n * n) as f64;
                for a in 0..n {
                    for b in 0..n {
                        let t = from_z_phi(z0 + (a as f64 + 0.5) * (z1 - z0) / n as f64, p0 + (b as f64 + 0.5) * (p1 - p0) / n as f64);
                        let v = [1.0, t[0], t[1], t[2], t[0] * t[0], t[1] * t[1], t[2] * t[2], t[0] * t[1], t[0] * t[2], t[1] * t[2]];
                        for q in 0..MOMENTS {
                            out[q] += cell * v[q];
                        }
                    }
                }
            }
        }
        out
    }

    #[test]
    fn cell_moments_match_brute_force() {
        let (h, w) = (16, 32);
        let lum = test_map(h, w);
        let all: Vec<usize> = (0..MOMENTS).collect();
        let m = cell_moments(&lum, h, w, 2, &all);
        for (a, b) in [(0, 0), (1, 3), (2, 1), (3, 2)] {
            let z = (-1.0 + a as f64 * 0.5, -1.0 + (a + 1) as f64 * 0.5);
            let p = (b as f64 * PI / 2.0, (b + 1) as f64 * PI / 2.0);
            let bf = brute_moments(&lum, h, w, z, p);
            for q in 0..MOMENTS {
                let got = m[(a * 4 + b) * MOMENTS + q];
                // Midpoint error of a smooth integrand over a 24 x 24 grid per texel: ~1e-4 of the mass.
                assert!((got - bf[q]).abs() < 1e-4 * bf[0].abs(), "cell ({a},{b}) moment {q}: {got} vs {bf:?}");
            }
        }
        // The whole sphere's M0 is the texels' solid-angle integral.
        let m0 = cell_moments(&lum, h, w, 0, &[0])[0];
        let exact: f64 = (0..h * w)
            .map(|n| {
                let r = n / w;
                lum[n] * ((r as f64 * PI / h as f64).cos() - ((r + 1) as f64 * PI / h as f64).cos()) * 2.0 * PI / w as f64
            })
            .sum();
        assert!((m0 - exact).abs() < 1e-12 * exact, "{m0} vs {exact}");
    }

    #[test]
    fn product_integrals_equal_the_lobe_integrated_against_the_map() {
        // W(root children) for a normal equals the brute-force integral of L g(n.t).
        let (h, w) = (16, 32);
        let lum = test_map(h, w);
        let warp = ProductWarp::new(&lum, h, w, 4, 2, 0.01, LOBE).unwrap();
        let n = {
            let v = [0.3, -0.5, 0.81];
            let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2] as f64).sqrt();
            [v[0] / l, v[1] / l, v[2] / l]
        };
        let lw = lobe_weights(LOBE, n);
        let (lower, ll, ul) = (warp.row(0, 0, 0, 0, &lw), warp.row(0, 0, 0, 1, &lw), warp.row(0, 0, 0, 2, &lw));
        let root = dot(&warp.root, &lw);
        let wc = [ll, lower - ll, ul, root - lower - ul];
        let total0 = cell_moments(&lum.iter().map(|v| v / 500.0).collect::<Vec<_>>(), h, w, 0, &[0])[0];
        for (c, (a, b)) in [(0, 0), (0, 1), (1, 0), (1, 1)].into_iter().enumerate() {
            let z = (-1.0 + a as f64, a as f64);
            let p = (b as f64 * PI, (b + 1) as f64 * PI);
            let m = brute_moments(&lum, h, w, z, p);
            let lw = lobe_weights(LOBE, n);
            let want: f64 = (0..MOMENTS).map(|q| m[q] * lw[q]).sum::<f64>() / 500.0 / total0;
            // The lobe's terms cancel in the lower half: the scale is the sum of their magnitudes.
            let scale: f64 = (0..MOMENTS).map(|q| (m[q] * lw[q]).abs()).sum::<f64>() / 500.0 / total0;
            assert!((wc[c] - want).abs() < 1e-4 * scale, "child {c}: {} vs {want}", wc[c]);
        }
    }

    fn unit(v: [f64; 3]) -> [f64; 3] {
        let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        [v[0] / l, v[1] / l, v[2] / l]
    }

    #[test]
    fn pdf_integrates_to_one_and_matches_sampling() {
        let (h, w) = (32, 64);
        let lum = test_map(h, w);
        for (eps, k) in [(0.01, 4), (0.1, 2), (0.5, 3), (0.001, 5)] {
            let warp = ProductWarp::new(&lum, h, w, 6, k, eps, LOBE).unwrap();
            for n in [[0.0, 1.0, 0.0], unit([0.4, -0.2, 0.7]), unit([0.0, -1.0, 0.1]), [0.0, 0.0, 0.0]] {
                // Sum over leaves (PDF constant per leaf; leaf area 4 pi / 4^D).
                let res = 1usize << 6;
                let mut total = 0.0;
                for i in 0..res {
                    for j in 0..res {
                        let z = -1.0 + 2.0 * (i as f64 + 0.5) / res as f64;
                        let p = 2.0 * PI * (j as f64 + 0.5) / res as f64;
                        let t = from_z_phi(z, p);
                        let pdf = warp.pdf(n, from_tree(t));
                        assert!(pdf > 0.0, "pdf 0 at leaf ({i},{j}) for n {n:?}, eps {eps}");
                        total += pdf * 4.0 * PI / (res * res) as f64;
                    }
                }
                assert!((total - 1.0).abs() < 1e-12, "eps {eps} k {k} n {n:?}: sum {total}");
                // Sample PDF is pdf(direction) exactly.
                let mut rng = 12345u64;
                for _ in 0..2000 {
                    let mut next = || {
                        rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                        (rng >> 11) as f64 / (1u64 << 53) as f64
                    };
                    let u = [next(), next()];
                    let (d, p) = warp.sample(n, u);
                    assert_eq!(p, warp.pdf(n, d), "u {u:?}");
                    assert!(((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) - 1.0).abs() < 1e-12);
                }
            }
        }
    }

    #[test]
    fn epsilon_one_half_is_uniform_and_bad_arguments_are_named() {
        let lum = test_map(8, 16);
        let warp = ProductWarp::new(&lum, 8, 16, 5, 3, 0.5, LOBE).unwrap();
        let p = warp.pdf(unit([0.2, 0.9, 0.1]), unit([0.5, -0.5, 0.3]));
        assert!((p - 1.0 / (4.0 * PI)).abs() < 1e-15);
        let err = |r: Result<ProductWarp>| r.unwrap_err().to_string();
        assert!(err(ProductWarp::new(&lum, 8, 16, 5, 6, 0.1, LOBE)).contains("product_levels"));
        assert!(err(ProductWarp::new(&lum, 8, 16, 13, 3, 0.1, LOBE)).contains("depth"));
        assert!(err(ProductWarp::new(&lum, 8, 16, 5, 3, 0.0, LOBE)).contains("epsilon"));
        assert!(err(ProductWarp::new(&lum[..100], 8, 16, 5, 3, 0.1, LOBE)).contains("luminance"));
        let mut bad = lum.clone();
        bad[17] = f64::NAN;
        assert!(err(ProductWarp::new(&bad, 8, 16, 5, 3, 0.1, LOBE)).contains("row 1, column 1"));
    }

    #[test]
    fn black_map_is_uniform() {
        let lum = vec![0.0; 8 * 16];
        let warp = ProductWarp::new(&lum, 8, 16, 4, 2, 0.01, LOBE).unwrap();
        let (_, p) = warp.sample(unit([0.0, 1.0, 0.0]), [0.3, 0.7]);
        assert!((p - 1.0 / (4.0 * PI)).abs() < 1e-15);
    }
}

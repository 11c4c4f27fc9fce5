//! The robust hierarchical SH warp (seed paper, section 3) and its baselines.
//!
//! **Domain.** `u = (u_z, u_phi)` in `[0,1)^2` maps to a unit direction of the coefficients' frame
//! through the area-preserving rectangle `(z, phi)` in `[-1,1] x [0, 2 pi)`, `d = (sqrt(1-z^2) cos phi,
//! sqrt(1-z^2) sin phi, z)`, on which `d(omega) = dz dphi`. **Measure.** Every PDF is per unit solid angle.
//! **Inverse.** [`ShWarp::invert`] maps a direction back to the `u` that [`ShWarp::sample`] sends to it.
//!
//! **Tree.** A quadtree of depth `K`: a node at level `k` is a `2^-k x 2^-k` block of the domain. At each
//! level the node is split along `z` (driven by `u_z`), then the chosen half along `phi` (driven by
//! `u_phi`), and the used coordinate of `u` is rescaled into the chosen half (Jarosz et al. 2009), which
//! keeps the stratification of `u`. After `K` levels the remaining `u` places the direction uniformly in
//! the leaf. The probability of a leaf is the product of the split probabilities along its path, so
//!
//! `pdf = 4^K / (4 pi) * prod_{k=1..K} p_z p_phi`   (seed eq. 7),
//!
//! tabulated once per leaf: sampling and `pdf` read the same table, so they agree bit for bit. A sampled
//! point that rounding puts on a neighbouring leaf is moved [`EDGE_GUARD`] inside its own leaf, so the
//! direction always lies in the leaf whose PDF is returned.
//!
//! **Split rules.** With `I(.)` the integral of the (method's) function over a region, computed as the sum
//! of its leaf integrals, and `tau = 1e-13 * sum |leaf integrals|` the level below which rounding decides
//! an integral's sign:
//!
//! 1. A node with `I(T) <= tau` stops: all splits below it are 1/2, so samples are uniform in it.
//!    (`I(root) <= tau`, e.g. all-zero coefficients or `c_0 <= 0` with nothing positive enough, gives the
//!    uniform distribution `1/(4 pi)`.)
//! 2. Otherwise the lower z-half gets `p_z = clamp(I(lower)/I(T), eps, 1-eps)`.
//! 3. The phi-split inside a z-half `H` is `clamp(I(left)/I(H), eps, 1-eps)` if `I(H) > tau`, else 1/2
//!    (the seed is silent here; 1/2 is the only choice that uses no information the half does not have,
//!    and its two quadrants are still judged by rule 1 at the next level).
//!
//! Every split probability lies in `[eps, 1-eps]`, so every leaf has probability at least `eps^(2K)` and
//! no region is left unsampled; the constructor rejects `eps` whose `eps^(2K)` would underflow.
//!
//! **Methods.** `Robust`: the above on `f^`. `Offset`: `f^ + c`, `c = max(0, -min f^) + delta` with the
//! minimum found by [`crate::extrema::find_minimum`] and `delta = 1e-7 max|f^|`, warped with plain
//! probabilities (`eps = 0`). `Clamp`: leaf integrals clamped to `>= 0` (negative parts removed at leaf
//! resolution), plain probabilities: biased, for comparison only. `Uniform`: every split 1/2.

use crate::basis::{from_z_phi, order_from_len, to_spherical};
use crate::error::{ArgError, Result};
use crate::extrema::find_minimum;
use crate::integrals::leaf_integrals;
use rayon::prelude::*;
use std::f64::consts::PI;

/// Deepest quadtree the warp builds: `4^12` leaves, about 270 MB of f64 tables.
pub const MAX_DEPTH: u32 = 12;

/// Integrals at or below this fraction of `sum |leaf integrals|` are treated as not positive.
pub const NOISE_FLOOR: f64 = 1e-13;

/// Safety margin of the `offset` baseline, relative to `max |f^|`.
pub const OFFSET_MARGIN: f64 = 1e-7;

/// How far inside its leaf a sampled point is moved when rounding put it on a neighbour.
pub const EDGE_GUARD: f64 = 1.0 / 64.0;

/// Fraction of a leaf from its edges beyond which a sampled point is known to lie in its leaf.
const INTERIOR: f64 = 1e-6;

/// Samples per rayon task in the batch calls.
pub const BATCH_CHUNK: usize = 16384;

/// Walks run in lockstep by the batch sampler.
pub const LANES: usize = 8;

/// Largest `u` below 1 in f64.
const ONE_MINUS_EPS: f64 = 1.0 - f64::EPSILON / 2.0;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    Robust,
    Offset,
    Clamp,
    Uniform,
}

impl Method {
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "robust" => Ok(Self::Robust),
            "offset" => Ok(Self::Offset),
            "clamp" => Ok(Self::Clamp),
            "uniform" => Ok(Self::Uniform),
            other => Err(ArgError::new(
                "method",
                format!("unknown method {other:?}; expected one of \"robust\", \"offset\", \"clamp\", \"uniform\""),
            )),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Robust => "robust",
            Self::Offset => "offset",
            Self::Clamp => "clamp",
            Self::Uniform => "uniform",
        }
    }
}

/// The finished warp: split probabilities per internal node and the PDF per leaf.
#[derive(Clone, Debug)]
pub struct ShWarp {
    depth: u32,
    method: Method,
    epsilon: f64,
    offset: f64,
    root_integral: f64,
    /// Level `k` node `(i, j)` (`i` along z, `j` along phi) at `level_offset(k) + i * 2^k + j`:
    /// probability of its lower z-half.
    split_z: Vec<f64>,
    /// Same indexing times two, `+0` for the lower z-half, `+1` for the upper: probability of the lower
    /// phi-half inside that z-half.
    split_phi: Vec<f64>,
    /// `2^K x 2^K` leaves, row `i` along z: PDF per unit solid angle.
    leaf_pdf: Vec<f64>,
    /// The splits in f32 for the batch kernels (`crate::kernels::tree`), where they fit its walk; made
    /// at the first kernel call (a warp that only Dr.Jit reads, `sh_envmap`'s in JIT variants, never
    /// needs them: 1.4 MiB and 1-2 ms at depth 9).
    kernel_nodes: std::sync::OnceLock<Option<crate::kernels::tree::NodeTable>>,
}

/// Index of the first node of level `k` in the per-node tables: `(4^k - 1) / 3`.
#[inline]
pub const fn level_offset(k: u32) -> usize {
    ((1usize << (2 * k)) - 1) / 3
}

/// `epsilon` of the robust method, checked: in `(0, 1/2]`, and large enough that the smallest leaf
/// probability `epsilon^(2 depth)` stays in double precision.
fn check_robust_epsilon(epsilon: f64, depth: u32) -> Result<f64> {
    if !(epsilon > 0.0 && epsilon <= 0.5) {
        return Err(ArgError::new("epsilon", format!("{epsilon:?} is outside (0, 1/2]")));
    }
    if depth > 0 && (2.0 * depth as f64) * epsilon.log10() < -300.0 {
        return Err(ArgError::new(
            "epsilon",
            format!(
                "{epsilon:?} is too small for depth {depth}: the smallest leaf probability \
                 epsilon^(2*depth) would underflow double precision (need epsilon >= {:.3e})",
                10f64.powf(-300.0 / (2.0 * depth as f64))
            ),
        ));
    }
    Ok(epsilon)
}

impl ShWarp {
    /// Builds the warp of the reconstruction with coefficients `coeffs` (Dr.Jit layout).
    pub fn new(coeffs: &[f64], depth: u32, epsilon: f64, method: Method) -> Result<Self> {
        let order = order_from_len(coeffs.len()).ok_or_else(|| {
            ArgError::new("coeffs", format!("length {} is not a perfect square (order+1)^2", coeffs.len()))
        })?;
        if order > crate::basis::MAX_ORDER {
            return Err(ArgError::new(
                "coeffs",
                format!("order {order} exceeds the supported maximum {}", crate::basis::MAX_ORDER),
            ));
        }
        if let Some((i, v)) = coeffs.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(ArgError::new("coeffs", format!("coefficient {i} is {v}; all must be finite")));
        }
        if depth > MAX_DEPTH {
            return Err(ArgError::new("depth", format!("{depth} is outside the supported range 0..={MAX_DEPTH}")));
        }
        let eps = match method {
            Method::Robust => check_robust_epsilon(epsilon, depth)?,
            Method::Offset | Method::Clamp => 0.0,
            Method::Uniform => 0.5,
        };

        // The warp does not depend on the coefficients' scale: build it from them scaled by a power of
        // two (exactly) to a largest magnitude in [1, 2), so that the leaf integrals and their sums
        // neither overflow (coefficients near f64::MAX) nor sink into subnormals (near f64::MIN_POSITIVE).
        let (scaled, exponent) = scale_to_unit(coeffs);
        let coeffs = &scaled[..];
        let mut offset = 0.0;
        let leaves = match method {
            Method::Uniform => vec![1.0; 1usize << (2 * depth)],
            Method::Robust => leaf_integrals(coeffs, order, depth),
            Method::Clamp => leaf_integrals(coeffs, order, depth).into_iter().map(|v| v.max(0.0)).collect(),
            Method::Offset => {
                let ext = find_minimum(coeffs, order);
                offset = (-ext.min).max(0.0) + OFFSET_MARGIN * ext.max_abs;
                let mut shifted = coeffs.to_vec();
                shifted[0] += offset * (4.0 * PI).sqrt();
                leaf_integrals(&shifted, order, depth)
            }
        };
        let (split_z, split_phi, leaf_pdf, root_integral) = build_tables(leaves, depth, eps);
        let (offset, root_integral) = (times_pow2(offset, exponent), times_pow2(root_integral, exponent));
        Ok(Self { depth, method, epsilon: eps, offset, root_integral, split_z, split_phi, leaf_pdf, kernel_nodes: Default::default() })
    }

    /// The robust warp from the leaf integrals of its coefficients at `depth`
    /// ([`crate::integrals::leaf_integrals`]), computed before: what [`Self::new`] with
    /// [`Method::Robust`] builds, without computing them again.
    pub fn robust_from_leaves(leaves: Vec<f64>, depth: u32, epsilon: f64) -> Result<Self> {
        if depth > MAX_DEPTH {
            return Err(ArgError::new("depth", format!("{depth} is outside the supported range 0..={MAX_DEPTH}")));
        }
        check_leaves(&leaves, depth)?;
        let eps = check_robust_epsilon(epsilon, depth)?;
        let (split_z, split_phi, leaf_pdf, root_integral) = build_tables(leaves, depth, eps);
        Ok(Self { depth, method: Method::Robust, epsilon: eps, offset: 0.0, root_integral, split_z, split_phi, leaf_pdf, kernel_nodes: Default::default() })
    }

    #[inline]
    pub fn depth(&self) -> u32 {
        self.depth
    }
    #[inline]
    pub fn method(&self) -> Method {
        self.method
    }
    /// The clamping bound in effect (0 for `offset`/`clamp`, 1/2 for `uniform`).
    #[inline]
    pub fn epsilon(&self) -> f64 {
        self.epsilon
    }
    /// The constant added by the `offset` baseline (0 otherwise).
    #[inline]
    pub fn offset(&self) -> f64 {
        self.offset
    }
    /// Integral of the warped function over the sphere (sum of leaf integrals).
    #[inline]
    pub fn root_integral(&self) -> f64 {
        self.root_integral
    }
    #[inline]
    pub fn split_z(&self) -> &[f64] {
        &self.split_z
    }
    #[inline]
    pub fn split_phi(&self) -> &[f64] {
        &self.split_phi
    }
    #[inline]
    pub fn leaf_pdf(&self) -> &[f64] {
        &self.leaf_pdf
    }
    /// The batch kernels' f32 splits (4 per node), or `None` where a split is too close to 0 or 1 for
    /// them (see [`crate::kernels::KERNEL_MIN_SPLIT`]) and the kernels run this reference instead.
    #[inline]
    pub fn kernel_nodes(&self) -> Option<&[f32]> {
        self.node_table().map(|t| t.as_slice())
    }
    #[inline]
    pub(crate) fn kernel_angles(&self) -> &[[f64; 2]] {
        self.node_table().map_or(&[], |t| t.angles())
    }
    #[inline]
    fn node_table(&self) -> Option<&crate::kernels::tree::NodeTable> {
        self.kernel_nodes.get_or_init(|| crate::kernels::tree::node_table(&self.split_z, &self.split_phi, self.depth)).as_ref()
    }
    /// Bytes held by the tables: the reference's, and the kernels' once a kernel has run.
    pub fn table_bytes(&self) -> usize {
        8 * (self.split_z.len() + self.split_phi.len() + self.leaf_pdf.len()) + self.kernel_nodes.get().and_then(|t| t.as_ref()).map_or(0, |t| t.bytes())
    }

    /// Walks the tree for `u`: the leaf `(i, j)` and the position `(fz, fphi)` in `[0,1)^2` inside it.
    #[inline]
    pub fn sample_leaf(&self, u: [f64; 2]) -> (usize, usize, f64, f64) {
        self.walk::<1>([u])[0]
    }

    /// [`Self::sample_leaf`] for `N` samples in lockstep: each level's loads and divisions of the `N`
    /// independent walks overlap, where one walk alone waits on them. Every lane performs exactly the
    /// operations of a single walk, so the results are bit for bit those of `sample_leaf`.
    #[inline(always)]
    fn walk<const N: usize>(&self, u: [[f64; 2]; N]) -> [(usize, usize, f64, f64); N] {
        let mut uz = [0.0; N];
        let mut up = [0.0; N];
        let mut i = [0usize; N];
        let mut j = [0usize; N];
        for l in 0..N {
            uz[l] = u[l][0].clamp(0.0, ONE_MINUS_EPS);
            up[l] = u[l][1].clamp(0.0, ONE_MINUS_EPS);
        }
        for k in 0..self.depth {
            let base = level_offset(k);
            for l in 0..N {
                let node = base + (i[l] << k) + j[l];
                // Both phi-splits of the node are loaded with its z-split (they share a cache line),
                // so the choice between them waits on no load. Branch-free (the split is a coin flip
                // for the predictor), one division per coordinate: `(u - 0) / p` is exactly `u / p`,
                // so this is bit for bit `u < p ? u / p : (u - p) / (1 - p)`.
                let pz = self.split_z[node];
                let (pl, pu) = (self.split_phi[2 * node], self.split_phi[2 * node + 1]);
                let upper = uz[l] >= pz;
                let m = upper as u8 as f64;
                uz[l] = ((uz[l] - m * pz) / select(m, 1.0 - pz, pz)).min(ONE_MINUS_EPS);
                let pp = select(m, pu, pl);
                let right = up[l] >= pp;
                let m = right as u8 as f64;
                up[l] = ((up[l] - m * pp) / select(m, 1.0 - pp, pp)).min(ONE_MINUS_EPS);
                i[l] = 2 * i[l] + upper as usize;
                j[l] = 2 * j[l] + right as usize;
            }
        }
        std::array::from_fn(|l| (i[l], j[l], uz[l], up[l]))
    }

    /// A direction distributed with density [`Self::pdf`], and that density.
    #[inline]
    pub fn sample(&self, u: [f64; 2]) -> ([f64; 3], f64) {
        let (i, j, fz, fp) = self.sample_leaf(u);
        self.finish(i, j, fz, fp)
    }

    /// The direction of leaf `(i, j)` at `(fz, fp)`, guarded, and the leaf's PDF.
    #[inline(always)]
    fn finish(&self, i: usize, j: usize, fz: f64, fp: f64) -> ([f64; 3], f64) {
        self.guarded(i, j, fz, fp, |i, j, fz, fp| self.leaf_point(i, j, fz, fp))
    }

    /// The direction `point(i, j, fz, fp)` makes in leaf `(i, j)`, guarded into the leaf, and the
    /// leaf's PDF: the reference's finish, and the batch kernels' with their own `point` (which must be
    /// as accurate, a few ulp).
    #[inline(always)]
    pub(crate) fn guarded(&self, i: usize, j: usize, fz: f64, fp: f64, point: impl Fn(usize, usize, f64, f64) -> [f64; 3]) -> ([f64; 3], f64) {
        let mut d = point(i, j, fz, fp);
        // `leaf_of(d)` can differ from `(i, j)` only within rounding of the leaf's edges: the point is
        // computed to a few ulp, i.e. to `res * 1e-15` of a leaf (`< 5e-12` at depth 12), so away from
        // the edges by `INTERIOR` (1e-6 of a leaf) the check is known to pass and is skipped.
        let inside = |f: f64| (INTERIOR..=1.0 - INTERIOR).contains(&f);
        if !(inside(fz) && inside(fp)) && self.leaf_of(d) != (i, j) {
            // Rounding put the point on a neighbouring leaf (u within rounding of a leaf edge). Move it
            // 1/64 of a leaf inside, so that direction, sampled leaf and `pdf(d)` agree; the moved set
            // of u has measure of the order of the rounding error.
            d = point(i, j, fz.clamp(EDGE_GUARD, 1.0 - EDGE_GUARD), fp.clamp(EDGE_GUARD, 1.0 - EDGE_GUARD));
        }
        (d, self.leaf_pdf[(i << self.depth) + j])
    }

    /// The direction at fractional position `(fz, fphi)` of leaf `(i, j)`.
    #[inline(always)]
    fn leaf_point(&self, i: usize, j: usize, fz: f64, fp: f64) -> [f64; 3] {
        let res = (1usize << self.depth) as f64;
        let z = (-1.0 + 2.0 * (i as f64 + fz) / res).clamp(-1.0, 1.0);
        let phi = 2.0 * PI * (j as f64 + fp) / res;
        from_z_phi(z, phi)
    }

    /// Leaf `(i, j)` containing the unit direction `d`.
    #[inline(always)]
    pub fn leaf_of(&self, d: [f64; 3]) -> (usize, usize) {
        let res = 1usize << self.depth;
        let z = d[2].clamp(-1.0, 1.0);
        let i = (((z + 1.0) * 0.5 * res as f64) as usize).min(res - 1);
        (i, phi_sector(d[0], d[1], res))
    }

    /// Density per unit solid angle at the unit direction `d`: one table lookup.
    #[inline(always)]
    pub fn pdf(&self, d: [f64; 3]) -> f64 {
        let (i, j) = self.leaf_of(d);
        self.leaf_pdf[(i << self.depth) + j]
    }

    /// The `u` that [`Self::sample`] maps to `d` (up to rounding): the warp's inverse.
    pub fn invert(&self, d: [f64; 3]) -> [f64; 2] {
        let res = (1usize << self.depth) as f64;
        let (i, j) = self.leaf_of(d);
        let (z, _, phi) = to_spherical(d);
        let mut uz = ((z + 1.0) * 0.5 * res - i as f64).clamp(0.0, ONE_MINUS_EPS);
        let mut up = (phi * (0.5 / PI) * res - j as f64).clamp(0.0, ONE_MINUS_EPS);
        for k in (0..self.depth).rev() {
            let shift = self.depth - k;
            let (ni, nj) = (i >> shift, j >> shift);
            let upper = (i >> (shift - 1)) & 1 == 1;
            let right = (j >> (shift - 1)) & 1 == 1;
            let node = level_offset(k) + (ni << k) + nj;
            let pp = self.split_phi[2 * node + upper as usize];
            up = if right { pp + (1.0 - pp) * up } else { pp * up };
            let pz = self.split_z[node];
            uz = if upper { pz + (1.0 - pz) * uz } else { pz * uz };
        }
        [uz, up]
    }

    /// Batch [`Self::sample`] over all cores: `u` is `n x 2`, results `n x 3` and `n`. Bit for bit
    /// `sample` per row (the walks run [`LANES`] at a time).
    pub fn sample_batch(&self, u: &[f64], dirs: &mut [f64], pdf: &mut [f64]) {
        dirs.par_chunks_mut(3 * BATCH_CHUNK)
            .zip(pdf.par_chunks_mut(BATCH_CHUNK))
            .zip(u.par_chunks(2 * BATCH_CHUNK))
            .for_each(|((d, p), u)| self.sample_chunk(u, d, p));
    }

    /// [`Self::sample`] over one chunk on the calling thread, [`LANES`] walks at a time (the f64
    /// reference; the batch calls of the bindings use [`crate::kernels::tree`]).
    pub fn sample_chunk(&self, u: &[f64], dirs: &mut [f64], pdf: &mut [f64]) {
        self.sample_chunk_portable(u, dirs, pdf)
    }

    #[inline(always)]
    fn sample_chunk_portable(&self, u: &[f64], dirs: &mut [f64], pdf: &mut [f64]) {
        let n = pdf.len();
        let full = n - n % LANES;
        for k in (0..full).step_by(LANES) {
            let lanes: [[f64; 2]; LANES] = std::array::from_fn(|l| [u[2 * (k + l)], u[2 * (k + l) + 1]]);
            let leaves = self.walk::<LANES>(lanes);
            for (l, &(i, j, fz, fp)) in leaves.iter().enumerate() {
                let (dir, pd) = self.finish(i, j, fz, fp);
                dirs[3 * (k + l)..3 * (k + l) + 3].copy_from_slice(&dir);
                pdf[k + l] = pd;
            }
        }
        for k in full..n {
            let (dir, pd) = self.sample([u[2 * k], u[2 * k + 1]]);
            dirs[3 * k..3 * k + 3].copy_from_slice(&dir);
            pdf[k] = pd;
        }
    }

    /// [`Self::pdf`] of `v / |v|` for each row `v` of `dirs` (`n x 3`) into `out`, on the calling
    /// thread; false if some row is zero-length or not finite (its output is then meaningless).
    pub fn pdf_chunk_normalised(&self, dirs: &[f64], out: &mut [f64]) -> bool {
        self.pdf_chunk_portable(dirs, out)
    }

    #[inline(always)]
    fn pdf_chunk_portable(&self, dirs: &[f64], out: &mut [f64]) -> bool {
        let mut ok = true;
        for (p, v) in out.iter_mut().zip(dirs.chunks_exact(3)) {
            let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            ok &= n.is_finite() && n > 0.0;
            *p = self.pdf([v[0] / n, v[1] / n, v[2] / n]);
        }
        ok
    }

    /// Batch [`Self::pdf`] over all cores: `dirs` is `n x 3` of unit vectors.
    pub fn pdf_batch(&self, dirs: &[f64], pdf: &mut [f64]) {
        pdf.par_chunks_mut(BATCH_CHUNK).zip(dirs.par_chunks(3 * BATCH_CHUNK)).for_each(|(p, d)| {
            for k in 0..p.len() {
                p[k] = self.pdf([d[3 * k], d[3 * k + 1], d[3 * k + 2]]);
            }
        });
    }
}

/// `m == 1 ? x : y` for `m` in `{0, 1}` and finite `x, y >= 0`, by arithmetic that is exact there
/// (`x * 1 + y * 0`), so that the compiler emits no branch for it (it may not turn a float product
/// into a select without fast-math, while it turns bit-mask selects back into branches, and a branch
/// on a split is a coin flip for the predictor).
#[inline(always)]
fn select(m: f64, x: f64, y: f64) -> f64 {
    m * x + (1.0 - m) * y
}

/// `atan(a) = a * P(a^2)` on `[0, 1]`, least squares on Chebyshev nodes: error below 2.5e-11.
const ATAN_POLY: [f64; 12] = [
    0.9999999995497407,
    -0.3333332776390592,
    0.1999980787187868,
    -0.14282689309485694,
    0.11084431362866573,
    -0.08943731470734508,
    0.07148925896474412,
    -0.05260135179555443,
    0.032317168114897016,
    -0.014773298849486931,
    0.004312001501428951,
    -0.000590521016020875,
];

/// The azimuth sector `floor(phi / (2 pi) * res)` (clamped to `res - 1`) of `(x, y)`, with `phi` in
/// `[0, 2 pi)` exactly as [`to_spherical`] computes it (libm `atan2`, wrapped). A polynomial `atan2`
/// (error < 1e-10 rad) answers whenever the sector is certain from it, i.e. its value lies more than
/// `1e-8` of the circle from every sector edge; otherwise (about `2e-8 * res` of directions, the poles,
/// zeros, NaN) the exact libm path decides. The result is therefore bit for bit the libm one.
#[inline(always)]
pub fn phi_sector(x: f64, y: f64, res: usize) -> usize {
    let (ax, ay) = (x.abs(), y.abs());
    let a = ax.min(ay) / ax.max(ay);
    let s = a * a;
    let mut p = ATAN_POLY[11];
    for &c in ATAN_POLY[..11].iter().rev() {
        p = p * s + c;
    }
    let mut r = a * p;
    if ay > ax {
        r = 0.5 * PI - r;
    }
    if x < 0.0 {
        r = PI - r;
    }
    if y < 0.0 {
        r = 2.0 * PI - r;
    }
    let t = r * (0.5 / PI) * res as f64;
    // 1e-8 of the whole circle (6e-8 rad), 250 times the polynomial's error.
    let margin = 1e-8 * res as f64;
    // Truncation is floor here: both ends are checked non-negative first (and NaN fails that check).
    let (lo, hi) = (t - margin, t + margin);
    if lo >= 0.0 && hi < res as f64 && lo as usize == hi as usize {
        lo as usize
    } else {
        phi_sector_exact(x, y, res)
    }
}

/// [`phi_sector`] through libm's `atan2`.
#[cold]
#[inline(never)]
pub fn phi_sector_exact(x: f64, y: f64, res: usize) -> usize {
    let (_, _, phi) = to_spherical([x, y, 0.0]);
    ((phi * (0.5 / PI) * res as f64) as usize).min(res - 1)
}

/// Leaf PDFs of the robust warp with `epsilon` over given leaf integrals (`4^depth` of them, laid out
/// as [`crate::integrals::leaf_integrals`] returns them): what `ShWarp::new(.., Method::Robust)` tabulates,
/// without recomputing the integrals (for choosing epsilon among candidates).
pub fn robust_leaf_pdf(leaves: Vec<f64>, depth: u32, epsilon: f64) -> Result<Vec<f64>> {
    check_leaves(&leaves, depth)?;
    check_robust_epsilon(epsilon, depth)?;
    let (scaled, _) = scale_to_unit(&leaves);
    Ok(build_tables(scaled, depth, epsilon).2)
}

/// [`robust_leaf_pdf`] for each of `epsilons`, read at the leaves `cells` (`epsilons.len() x
/// cells.len()`, row-major), each bit for bit what it gives alone. One after another: built in
/// parallel, the candidates' transients stay in the worker threads' malloc arenas (measured: +13 MiB
/// resident after a 2048x1024 load, which the memory target cannot spare).
pub fn robust_leaf_pdfs(leaves: Vec<f64>, depth: u32, epsilons: &[f64], cells: &[usize]) -> Result<Vec<f64>> {
    check_leaves(&leaves, depth)?;
    for &e in epsilons {
        check_robust_epsilon(e, depth)?;
    }
    if let Some(&bad) = cells.iter().find(|&&c| c >= leaves.len()) {
        return Err(ArgError::new("cells", format!("leaf {bad} is beyond the {} leaves", leaves.len())));
    }
    let (scaled, _) = scale_to_unit(&leaves);
    let mut out = Vec::with_capacity(epsilons.len() * cells.len());
    for &e in epsilons {
        let pdf = build_tables(scaled.clone(), depth, e).2;
        out.extend(cells.iter().map(|&c| pdf[c]));
    }
    Ok(out)
}

/// The depth whose `4^depth` leaves a table of `len` leaf values would have (rounded; [`check_leaves`]
/// then rejects a length that is not a power of four).
pub fn depth_of_leaves(len: usize) -> u32 {
    ((len.max(1) as f64).log2() / 2.0).round() as u32
}

/// Leaf values for a tree of `depth`: `4^depth` of them, all finite.
fn check_leaves(leaves: &[f64], depth: u32) -> Result<()> {
    if depth > MAX_DEPTH || leaves.len() != 1usize << (2 * depth) {
        return Err(ArgError::new("leaves", format!("length {} is not 4^depth for a depth in 0..={MAX_DEPTH}", leaves.len())));
    }
    if let Some((i, v)) = leaves.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(ArgError::new("leaves", format!("leaf integral {i} is {v}; all must be finite")));
    }
    Ok(())
}

/// `x * 2^e` without overflowing the intermediate power of two (`|e|` up to about 2100).
fn times_pow2(x: f64, e: i32) -> f64 {
    let a = e / 2;
    x * 2f64.powi(a) * 2f64.powi(e - a)
}

/// The coefficients times `2^-e`, with `e` the binary exponent of the largest magnitude, and `e`.
fn scale_to_unit(coeffs: &[f64]) -> (Vec<f64>, i32) {
    let max = coeffs.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if max == 0.0 {
        return (coeffs.to_vec(), 0);
    }
    let e = max.log2().floor() as i32;
    (coeffs.iter().map(|&v| times_pow2(v, -e)).collect(), e)
}

/// Pyramid of node integrals, then split probabilities top-down and leaf PDFs.
///
/// Each level's integrals are overwritten by the nodes' probability masses once their parents' splits
/// are known (a stopped node carries its mass with the sign bit set), and the leaves' buffer becomes the
/// leaf PDFs: no level is allocated twice, which at depth 9-10 spared more page faults than the
/// arithmetic costs. Rows of a level run in parallel; every value is computed as it would be in order.
pub(crate) fn build_tables(leaves: Vec<f64>, depth: u32, eps: f64) -> (Vec<f64>, Vec<f64>, Vec<f64>, f64) {
    let noise = NOISE_FLOOR * leaves.iter().map(|v| v.abs()).sum::<f64>();
    // levels[k] holds the 4^k node integrals of level k; the lower z-half of node (i,j) is the sum of
    // its children (2i, 2j) and (2i, 2j+1), so a node is always exactly (lower + upper).
    let mut levels: Vec<Vec<f64>> = vec![Vec::new(); depth as usize + 1];
    levels[depth as usize] = leaves;
    for k in (0..depth).rev() {
        let child = &levels[k as usize + 1];
        let (cres, res) = (1usize << (k + 1), 1usize << k);
        let mut v = vec![0.0; res * res];
        rows_maybe_parallel(&mut v, res, |i, row| {
            for (j, out) in row.iter_mut().enumerate() {
                let lower = child[2 * i * cres + 2 * j] + child[2 * i * cres + 2 * j + 1];
                let upper = child[(2 * i + 1) * cres + 2 * j] + child[(2 * i + 1) * cres + 2 * j + 1];
                *out = lower + upper;
            }
        });
        levels[k as usize] = v;
    }
    let root_integral = levels[0][0];
    let clamp = |p: f64| p.clamp(eps, 1.0 - eps);
    let nodes = level_offset(depth);
    let mut split_z = vec![0.5; nodes];
    let mut split_phi = vec![0.5; 2 * nodes];
    // The root's mass; a node's mass replaces its integral once its parent is split.
    levels[0][0] = 1.0;
    for k in 0..depth {
        let (res, cres) = (1usize << k, 1usize << (k + 1));
        let (upper_levels, lower_levels) = levels.split_at_mut(k as usize + 1);
        let mass = &upper_levels[k as usize];
        let child = &mut lower_levels[0];
        let (sz, sp) = (
            &mut split_z[level_offset(k)..level_offset(k + 1)],
            &mut split_phi[2 * level_offset(k)..2 * level_offset(k + 1)],
        );
        let split_row = |i: usize, (children, (sz, sp)): (&mut [f64], (&mut [f64], &mut [f64]))| {
            let (first, second) = children.split_at_mut(cres);
            for j in 0..res {
                let (a, b) = (first[2 * j], first[2 * j + 1]);
                let (c, d) = (second[2 * j], second[2 * j + 1]);
                let (lower, upper) = (a + b, c + d);
                let held = mass[i * res + j];
                let stop = held.is_sign_negative() || lower + upper <= noise;
                let (pz, pl, pu) = if stop {
                    (0.5, 0.5, 0.5)
                } else {
                    let half = |left: f64, whole: f64| if whole > noise { clamp(left / whole) } else { 0.5 };
                    (clamp(lower / (lower + upper)), half(a, lower), half(c, upper))
                };
                sz[j] = pz;
                sp[2 * j] = pl;
                sp[2 * j + 1] = pu;
                let m = held.abs();
                // The complement of a split is at least eps: below f64::EPSILON / 2, `1 - eps` rounds
                // to 1, a split clamped there has `1 - p == 0`, and its other half would get PDF 0.
                let rest = |p: f64| (1.0 - p).max(eps);
                let (ml, mu) = (m * pz, m * rest(pz));
                let mark = |v: f64| if stop { -v } else { v };
                first[2 * j] = mark(ml * pl);
                first[2 * j + 1] = mark(ml * rest(pl));
                second[2 * j] = mark(mu * pu);
                second[2 * j + 1] = mark(mu * rest(pu));
            }
        };
        if res >= PARALLEL_ROWS {
            let rows = child.par_chunks_mut(2 * cres).zip(sz.par_chunks_mut(res).zip(sp.par_chunks_mut(2 * res)));
            rows.enumerate().for_each(|(i, r)| split_row(i, r));
        } else {
            let rows = child.chunks_mut(2 * cres).zip(sz.chunks_mut(res).zip(sp.chunks_mut(2 * res)));
            rows.enumerate().for_each(|(i, r)| split_row(i, r));
        }
        levels[k as usize] = Vec::new();
    }
    let scale = (1usize << (2 * depth)) as f64 / (4.0 * PI);
    let mut leaf_pdf = std::mem::take(&mut levels[depth as usize]);
    for p in leaf_pdf.iter_mut() {
        *p = p.abs() * scale;
    }
    (split_z, split_phi, leaf_pdf, root_integral)
}

/// Levels with at least this many rows are worked in parallel, a row per task.
const PARALLEL_ROWS: usize = 64;

/// `body(i, row)` for each row `i` of the `res`-wide `v`, in parallel where the level is large.
fn rows_maybe_parallel(v: &mut [f64], res: usize, body: impl Fn(usize, &mut [f64]) + Sync) {
    if res >= PARALLEL_ROWS {
        v.par_chunks_mut(res).enumerate().for_each(|(i, row)| body(i, row));
    } else {
        v.chunks_mut(res).enumerate().for_each(|(i, row)| body(i, row));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::basis::BasisScratch;
    use crate::projection::project_latlong;

    /// The seed's test function: blocky, discontinuous, zero on large areas.
    fn blocky_coeffs(order: usize) -> Vec<f64> {
        let (h, w) = (64, 128);
        let mut img = vec![0.0; h * w];
        for i in 0..h {
            for j in 0..w {
                let (bi, bj) = (i * 4 / h, j * 8 / w);
                img[i * w + j] = match (bi + 2 * bj) % 5 {
                    0 => 4.0,
                    1 => 0.0,
                    2 => 1.0,
                    3 => 0.0,
                    _ => 0.2,
                };
            }
        }
        project_latlong(&img, h, w, order)
    }

    fn has_negative_parts(c: &[f64], order: usize) -> bool {
        find_minimum(c, order).min < -0.05
    }

    #[test]
    fn leaves_sum_to_one_and_are_positive() {
        let c = blocky_coeffs(6);
        assert!(has_negative_parts(&c, 6));
        for &(depth, eps) in &[(0u32, 0.01), (1, 0.01), (6, 0.01), (8, 0.001), (10, 0.1), (12, 1e-12)] {
            let w = ShWarp::new(&c, depth, eps, Method::Robust).unwrap();
            let cell = 4.0 * PI / (1usize << (2 * depth)) as f64;
            let total: f64 = w.leaf_pdf().iter().map(|p| p * cell).sum();
            assert!((total - 1.0).abs() < 1e-12, "depth {depth}: total {total}");
            let min = w.leaf_pdf().iter().cloned().fold(f64::INFINITY, f64::min);
            let bound = eps.powi(2 * depth as i32) / (4.0 * PI) * (1usize << (2 * depth)) as f64;
            assert!(min > 0.0 && min >= bound * (1.0 - 1e-9), "depth {depth}: min pdf {min:e} < {bound:e}");
        }
    }

    #[test]
    fn sample_and_pdf_agree_and_invert_roundtrips() {
        use rand::{Rng, SeedableRng};
        let c = blocky_coeffs(6);
        let w = ShWarp::new(&c, 8, 0.01, Method::Robust).unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        for _ in 0..20000 {
            let u = [rng.gen::<f64>(), rng.gen::<f64>()];
            let (d, p) = w.sample(u);
            let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            assert!((n - 1.0).abs() < 1e-14);
            assert_eq!(p, w.pdf(d));
            let back = w.invert(d);
            assert!((back[0] - u[0]).abs() < 1e-9 && (back[1] - u[1]).abs() < 1e-9, "{u:?} -> {back:?}");
        }
        for u in [[0.0, 0.0], [ONE_MINUS_EPS, ONE_MINUS_EPS], [0.0, ONE_MINUS_EPS], [0.5, 0.5]] {
            let (d, p) = w.sample(u);
            assert!(p > 0.0 && p.is_finite() && d.iter().all(|x| x.is_finite()));
            assert_eq!(p, w.pdf(d));
        }
    }

    /// The polynomial sector lookup is bit for bit the libm one: random directions, directions on and
    /// next to every sector edge, axes, poles, signed zeros, and the error bound of the polynomial.
    #[test]
    fn phi_sector_matches_libm() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        for depth in [0u32, 1, 3, 8, 10, 12] {
            let res = 1usize << depth;
            for _ in 0..200_000 {
                let (x, y) = (rng.gen_range(-1.0..1.0f64), rng.gen_range(-1.0..1.0f64));
                assert_eq!(phi_sector(x, y, res), phi_sector_exact(x, y, res), "({x}, {y}) at res {res}");
            }
            for j in 0..res.min(4096) {
                let phi = 2.0 * PI * j as f64 / res as f64;
                for dphi in [0.0, 1e-15, -1e-15, 1e-12, -1e-12, 1e-9, -1e-9] {
                    let (y, x) = (phi + dphi).sin_cos();
                    assert_eq!(phi_sector(x, y, res), phi_sector_exact(x, y, res), "phi {phi} + {dphi} at res {res}");
                }
            }
            for (x, y) in [(0.0, 0.0), (-0.0, 0.0), (0.0, -0.0), (1.0, 0.0), (1.0, -0.0), (-1.0, 0.0), (-1.0, -0.0),
                (0.0, 1.0), (0.0, -1.0), (1e-300, -1e-300), (f64::NAN, 1.0), (1.0, f64::INFINITY), (1e-320, 1.0)]
            {
                assert_eq!(phi_sector(x, y, res), phi_sector_exact(x, y, res), "({x}, {y}) at res {res}");
            }
        }
        let worst = (0..=1_000_000)
            .map(|k| {
                let a = k as f64 / 1e6;
                let p = ATAN_POLY.iter().rev().fold(0.0, |p, &c| p * a * a + c);
                (a * p - a.atan()).abs()
            })
            .fold(0.0, f64::max);
        assert!(worst < 5e-11, "{worst:e}");
    }

    /// The batch sampler (lockstep walks, and where the CPU has it the AVX-512 build) gives bit for
    /// bit what `sample` gives row by row, including u on split and leaf edges.
    #[test]
    fn sample_batch_is_sample_bit_for_bit() {
        use rand::{Rng, SeedableRng};
        let c = blocky_coeffs(6);
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        for (depth, method) in [(8u32, Method::Robust), (5, Method::Offset), (10, Method::Clamp), (0, Method::Robust)] {
            let w = ShWarp::new(&c, depth, 0.01, method).unwrap();
            let n = 3 * BATCH_CHUNK + 13;
            let mut u: Vec<f64> = (0..2 * n).map(|_| rng.gen::<f64>()).collect();
            for k in 0..64 {
                u[2 * k] = (k % 8) as f64 / 8.0;
                u[2 * k + 1] = if k % 2 == 0 { 0.0 } else { ONE_MINUS_EPS };
            }
            let (mut d, mut p) = (vec![0.0; 3 * n], vec![0.0; n]);
            w.sample_batch(&u, &mut d, &mut p);
            for k in 0..n {
                let (dk, pk) = w.sample([u[2 * k], u[2 * k + 1]]);
                assert_eq!(pk.to_bits(), p[k].to_bits(), "row {k}");
                for a in 0..3 {
                    assert_eq!(dk[a].to_bits(), d[3 * k + a].to_bits(), "row {k}");
                }
            }
        }
    }

    #[test]
    fn epsilon_one_half_is_uniform() {
        let c = blocky_coeffs(5);
        let w = ShWarp::new(&c, 7, 0.5, Method::Robust).unwrap();
        assert!(w.leaf_pdf().iter().all(|&p| p == 1.0 / (4.0 * PI)));
        let u = ShWarp::new(&c, 7, 0.3, Method::Uniform).unwrap();
        assert!(u.leaf_pdf().iter().all(|&p| p == 1.0 / (4.0 * PI)));
    }

    /// On a non-negative reconstruction the PDF tends to the leaf-resolution distribution of f^ as
    /// eps -> 0: the difference is at most linear in eps.
    #[test]
    fn small_epsilon_tends_to_leaf_distribution() {
        let order = 4;
        let mut c = vec![0.0; (order + 1) * (order + 1)];
        c[0] = 3.0;
        c[2] = 0.6;
        c[7] = -0.4;
        c[12] = 0.3;
        assert!(find_minimum(&c, order).min > 0.0);
        let depth = 6;
        let leaves = leaf_integrals(&c, order, depth);
        let total: f64 = leaves.iter().sum();
        let cell = 4.0 * PI / leaves.len() as f64;
        let mut last = f64::INFINITY;
        for eps in [1e-2, 1e-4, 1e-6, 1e-9] {
            let w = ShWarp::new(&c, depth, eps, Method::Robust).unwrap();
            let err = w
                .leaf_pdf()
                .iter()
                .zip(&leaves)
                .map(|(p, l)| (p * cell - l / total).abs() / (l / total))
                .fold(0.0, f64::max);
            assert!(err <= last);
            last = err;
        }
        assert!(last < 1e-12, "{last:e}");
    }

    #[test]
    fn degenerate_functions_are_uniform() {
        let zero = vec![0.0; 16];
        let w = ShWarp::new(&zero, 5, 0.01, Method::Robust).unwrap();
        assert!(w.leaf_pdf().iter().all(|&p| p == 1.0 / (4.0 * PI)));
        let mut neg = vec![0.0; 16];
        neg[0] = -1.0;
        let w = ShWarp::new(&neg, 5, 0.01, Method::Robust).unwrap();
        assert!(w.leaf_pdf().iter().all(|&p| p == 1.0 / (4.0 * PI)));
    }

    #[test]
    fn clamp_starves_negative_regions_offset_does_not() {
        let order = 6;
        let c = blocky_coeffs(order);
        let depth = 7;
        let clamp = ShWarp::new(&c, depth, 0.0, Method::Clamp).unwrap();
        assert!(clamp.leaf_pdf().iter().any(|&p| p == 0.0));
        let off = ShWarp::new(&c, depth, 0.0, Method::Offset).unwrap();
        assert!(off.leaf_pdf().iter().all(|&p| p > 0.0));
        let ext = find_minimum(&c, order);
        assert!(off.offset() >= -ext.min && off.offset() - (-ext.min) <= OFFSET_MARGIN * ext.max_abs * (1.0 + 1e-9));
        // Where the offset function is positive, its PDF is (f^ + c) / integral at leaf resolution.
        let mut sc = BasisScratch::new(order);
        let d = from_z_phi(0.1, 1.0);
        let f = sc.eval_sum(&c, d) + off.offset();
        let approx = f / off.root_integral();
        assert!((off.pdf(d) - approx).abs() < 0.05 * approx);
    }

    #[test]
    fn bad_arguments_are_named() {
        let c = vec![1.0; 16];
        assert_eq!(ShWarp::new(&c, 13, 0.1, Method::Robust).unwrap_err().argument, "depth");
        for eps in [0.0, -0.1, 0.6, f64::NAN] {
            assert_eq!(ShWarp::new(&c, 4, eps, Method::Robust).unwrap_err().argument, "epsilon");
        }
        assert_eq!(ShWarp::new(&c, 12, 1e-14, Method::Robust).unwrap_err().argument, "epsilon");
        assert_eq!(ShWarp::new(&[1.0; 15], 4, 0.1, Method::Robust).unwrap_err().argument, "coeffs");
        assert_eq!(ShWarp::new(&[f64::NAN; 4], 4, 0.1, Method::Robust).unwrap_err().argument, "coeffs");
        assert_eq!(Method::parse("jarosz").unwrap_err().argument, "method");
    }

    /// Coefficients near f64::MAX made the sum of |leaf integrals| overflow, so that every node fell
    /// below the (infinite) noise floor and the warp was silently uniform; near f64::MIN_POSITIVE the
    /// integrals lost their digits in subnormals. The warp is now the same at every scale.
    #[test]
    fn regression_extreme_coefficient_scales_give_the_same_warp() {
        let c = blocky_coeffs(6);
        for method in [Method::Robust, Method::Offset, Method::Clamp] {
            let reference = ShWarp::new(&c, 6, 0.01, method).unwrap();
            let max = c.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for scale in [1e307, 1e308 / max, 1e-310] {
                let s: Vec<f64> = c.iter().map(|v| v * scale).collect();
                let w = ShWarp::new(&s, 6, 0.01, method).unwrap();
                // Relative per leaf; for clamp, whose leaves near a zero crossing are differences of
                // nearly equal numbers, relative to the largest leaf.
                let top = reference.leaf_pdf().iter().cloned().fold(0.0, f64::max);
                let worst = w
                    .leaf_pdf()
                    .iter()
                    .zip(reference.leaf_pdf())
                    .map(|(a, b)| (a - b).abs() / if method == Method::Clamp { top } else { *b })
                    .fold(0.0, f64::max);
                // At 1e-310 the input coefficients themselves are subnormal, with 44 significant bits.
                let tol = if scale < 1e-300 { 1e-9 } else { 1e-12 };
                assert!(worst <= tol, "{method:?} scale {scale:e}: leaf pdfs differ by {worst:e}");
                if (reference.root_integral() * scale).abs() < 1e300 {
                    let integral = w.root_integral() / scale;
                    assert!((integral / reference.root_integral() - 1.0).abs() < tol, "{method:?} scale {scale:e}");
                }
            }
        }
    }

    /// Found by the fuzz: below `f64::EPSILON / 2` the clamp's upper bound `1 - eps` rounds to 1, so the
    /// complement of a split clamped there was 0 and whole leaves got PDF 0 (here at depth 2, eps 1e-75,
    /// which the constructor accepts). The complement is now at least `eps`.
    #[test]
    fn regression_tiny_epsilon_keeps_every_leaf_positive() {
        let c = [0.020514168756981657, 0.0, 0.0, 0.3190357181313099];
        for &(depth, eps) in &[(2u32, 1e-75), (5, 1e-20), (9, 3e-17), (4, 1.5 * f64::EPSILON / 2.0)] {
            let w = ShWarp::new(&c, depth, eps, Method::Robust).unwrap();
            let res = 1usize << depth;
            let bound = eps.powi(2 * depth as i32) * (res * res) as f64 / (4.0 * PI);
            let min = w.leaf_pdf().iter().cloned().fold(f64::INFINITY, f64::min);
            assert!(min > 0.0 && min >= bound * (1.0 - 1e-9), "depth {depth} eps {eps:e}: smallest leaf pdf {min:e}, bound {bound:e}");
            let total: f64 = w.leaf_pdf().iter().map(|p| p * 4.0 * PI / (res * res) as f64).sum();
            assert!((total - 1.0).abs() <= 1e-12, "depth {depth} eps {eps:e}: total {total}");
        }
    }
}

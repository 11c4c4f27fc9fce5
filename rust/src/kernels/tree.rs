//! The batch and single-sample kernels of [`ShWarp`]: the tree walk in f32 lanes, the direction and
//! the leaf lookup in f64 (see the module above for what float32 changes).
//!
//! **Tables.** Per node four f32: its three splits as absolute thresholds on `u`, `(t_z,
//! t_phi|lower, t_phi|upper, 0)` (see [`NodeTable`]), in heap order with a node's four children in one
//! 64-byte line. About 5.3 bytes per leaf beside the f64 reference tables' 16, plus `(cos, sin)` of each
//! leaf column's first angle for the direction.
//!
//! **The walk.** Per level, `upper = u_z >= t_z` and `right = u_phi >= t_phi` (the threshold of the
//! chosen z-half), and the leaf's `u`-rectangle narrows to the chosen sides. No division: the
//! reference rescales `u` at every level, which is the same partition of `[0, 1)^2` up to rounding.
//! The position in the leaf is `u`'s (f64) position in the leaf's rectangle.
//!
//! **What was tried** (single sample at depth 8, Zen 3, docs/KERNELS.md): the reference's rescaling
//! walk in f32 (95 ns), thresholds instead of rescaling (80), heap order (70), integer selects kept
//! out of the vectoriser (65), the column angle table (50). Reciprocal splits instead of divisions
//! (48-byte nodes) had made the portable path 1.5x faster but AVX2 0.75x; prefetching children or
//! grandchildren, or the leaf PDFs, gained nothing once the walk was a chain of integer compares.

use super::simd::{Scalar, Simd};
#[cfg(target_arch = "x86_64")]
use super::simd::{Avx2, Avx512};
use super::{Isa, KERNEL_MIN_SPLIT, ONE_BELOW_1_F32};
use super::lanemath::angle;
use crate::fastmath::sin_cos;
#[cfg(test)]
use crate::fastmath::ATAN_POLY_F32;
use crate::warp::{level_offset, ShWarp, BATCH_CHUNK};
use rayon::prelude::*;
use std::f64::consts::PI;

/// The kernel table's slot of node `n` of the heap order (root 0, the children of `n` at `4n + 1 ..
/// 4n + 4`, in the order `(lower, left), (lower, right), (upper, left), (upper, right)`): `n + 3`, so
/// that a node's four children fill one 64-byte line and its sixteen grandchildren four lines in a row.
#[inline(always)]
pub(crate) const fn slot(n: usize) -> usize {
    n + 3
}

/// f32 per node in the kernel table.
pub(crate) const NODE: usize = 4;

/// One cache line of the node table.
#[repr(C, align(64))]
#[derive(Clone, Copy, Debug)]
struct Line([f32; 16]);

/// The kernels' copy of a warp's tree: per node its three splits as **absolute thresholds** in `u`,
/// `(t_z, t_phi|lower, t_phi|upper, 0)`, in heap order with the children of a node in one cache line
/// (see [`slot`]).
///
/// A node's `u`-domain is the rectangle the reference walk rescales to `[0, 1)^2` on its way down
/// (a product of intervals, one per coordinate, fixed by the path to the node), so its split `p_z` is
/// the threshold `t_z = z_lo + p_z (z_hi - z_lo)` on the original `u_z`, and likewise in phi. The walk
/// then compares `u` against thresholds and never divides; the rectangle of the leaf it reaches gives
/// the position in the leaf at the end. The thresholds are computed in f64 and rounded to f32, which
/// is monotone, so children stay inside their parents.
#[derive(Clone, Debug)]
pub(crate) struct NodeTable {
    lines: Vec<Line>,
    /// `(cos, sin)` of each leaf column's first angle `2 pi j / res` (`res = 2^depth`).
    angles: Vec<[f64; 2]>,
}

impl NodeTable {
    #[inline(always)]
    pub(crate) fn angles(&self) -> &[[f64; 2]] {
        &self.angles
    }

    /// The table as f32, `NODE` per slot.
    #[inline(always)]
    pub(crate) fn as_slice(&self) -> &[f32] {
        // SAFETY: `Line` is 16 f32 with no padding (repr(C), size 64).
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr() as *const f32, 16 * self.lines.len()) }
    }

    pub(crate) fn bytes(&self) -> usize {
        64 * self.lines.len() + 16 * self.angles.len()
    }
}

/// The kernel table of a depth-`depth` tree with the reference's splits, or `None` where some split
/// is too close to 0 or 1 for the f32 walk (see [`KERNEL_MIN_SPLIT`]).
pub(crate) fn node_table(split_z: &[f64], split_phi: &[f64], depth: u32) -> Option<NodeTable> {
    assert!(split_z.len() == level_offset(depth) && split_phi.len() == 2 * split_z.len(), "node_table: splits of another depth");
    let fits = |p: f64| p == 0.0 || p == 1.0 || (p.min(1.0 - p) >= KERNEL_MIN_SPLIT);
    if !split_z.iter().chain(split_phi).all(|&p| fits(p)) {
        return None;
    }
    let floats = NODE * slot(level_offset(depth));
    let mut lines = vec![Line([0.0; 16]); floats.div_ceil(16)];
    // SAFETY: as in `as_slice`, mutably.
    let t = unsafe { std::slice::from_raw_parts_mut(lines.as_mut_ptr() as *mut f32, 16 * lines.len()) };
    if depth > 0 {
        let table = Thresholds { at: t.as_mut_ptr(), len: t.len() };
        fill_thresholds(&table, split_z, split_phi, depth, (0, 0, 0, 0), [0.0, 1.0, 0.0, 1.0]);
    }
    Some(NodeTable { lines, angles: column_angles(depth) })
}

/// `(cos, sin)` of each leaf column's first angle `2 pi j / 2^depth` (libm's, correctly rounded).
fn column_angles(depth: u32) -> Vec<[f64; 2]> {
    let res = 1usize << depth;
    (0..res)
        .map(|j| {
            let (s, c) = (2.0 * PI * j as f64 / res as f64).sin_cos();
            [c, s]
        })
        .collect()
}

/// `lo + p (hi - lo)`, exactly `lo` or `hi` where `p` is 0 or 1, and never outside `[lo, hi]`.
#[inline]
fn threshold(lo: f64, hi: f64, p: f64) -> f64 {
    match p {
        0.0 => lo,
        1.0 => hi,
        _ => (lo + p * (hi - lo)).clamp(lo, hi),
    }
}

/// The threshold table being filled, shared by the tasks that fill disjoint subtrees of it.
struct Thresholds {
    at: *mut f32,
    len: usize,
}

// SAFETY: the tasks write disjoint entries (each heap index belongs to one subtree), and the table
// outlives them (`fill_thresholds` returns after its tasks).
unsafe impl Sync for Thresholds {}

impl Thresholds {
    #[inline]
    fn put(&self, at: usize, v: [f32; 3]) {
        assert!(at + 3 <= self.len, "threshold slot {at} outside the table");
        // SAFETY: in bounds (checked), and no other task writes these entries (see `Sync`).
        unsafe { std::ptr::copy_nonoverlapping(v.as_ptr(), self.at.add(at), 3) };
    }
}

/// Subtrees below this level are filled by one task each (16 tasks); shallower trees in one.
const PARALLEL_LEVEL: u32 = 2;

/// The thresholds of node `(i, j)` of level `k` (heap index `h`), whose `u`-rectangle is `[z_lo, z_hi)
/// x [phi_lo, phi_hi)`, and of its descendants (depth first, so that no level is held in memory).
fn fill_thresholds(t: &Thresholds, split_z: &[f64], split_phi: &[f64], depth: u32, (k, i, j, h): (u32, usize, usize, usize), rect: [f64; 4]) {
    let n = level_offset(k) + (i << k) + j;
    let [zlo, zhi, plo, phi] = rect;
    let tz = threshold(zlo, zhi, split_z[n]);
    let tl = threshold(plo, phi, split_phi[2 * n]);
    let tu = threshold(plo, phi, split_phi[2 * n + 1]);
    t.put(NODE * slot(h), [tz as f32, tl as f32, tu as f32]);
    if k + 1 < depth {
        let child = |(upper, right): (usize, usize)| {
            let z = if upper == 1 { [tz, zhi] } else { [zlo, tz] };
            let tp = if upper == 1 { tu } else { tl };
            let p = if right == 1 { [tp, phi] } else { [plo, tp] };
            let at = (k + 1, 2 * i + upper, 2 * j + right, 4 * h + 1 + 2 * upper + right);
            fill_thresholds(t, split_z, split_phi, depth, at, [z[0], z[1], p[0], p[1]]);
        };
        let quadrants = [(0, 0), (0, 1), (1, 0), (1, 1)];
        if k < PARALLEL_LEVEL && depth >= 8 {
            quadrants.into_par_iter().for_each(child);
        } else {
            quadrants.into_iter().for_each(child);
        }
    }
}

/// The f32 walk of `S::W` samples (`u`: `2 W` f64, interleaved), finished into `dirs` (`3 W`) and
/// `pdf` (`W`). Per level, `upper = u_z >= t_z` and `right = u_phi >= t_phi` (the threshold of the
/// chosen z-half), and the leaf's rectangle narrows to the chosen side of each.
#[inline(always)]
fn sample_block<S: Simd>(w: &ShWarp, nodes: &[f32], u: &[f64], dirs: &mut [f64], pdf: &mut [f64]) {
    let n = S::W;
    let (zero, one, top) = (S::splat(0.0), S::splat(1.0), S::splat(ONE_BELOW_1_F32));
    let (uz0, up0) = S::load_xy(u);
    let uz = S::min(S::max(uz0, zero), top);
    let up = S::min(S::max(up0, zero), top);
    let (mut i, mut j, mut h) = (S::splat_i(0), S::splat_i(0), S::splat_i(0));
    let (mut zlo, mut zhi, mut plo, mut phi) = (zero, one, zero, one);
    let base = nodes.as_ptr();
    for _ in 0..w.depth() {
        let at = S::shl(S::iadd(h, S::splat_i(slot(0) as i32)), 2);
        // SAFETY: a node of level k < depth has heap index below level_offset(depth); NODE f32 per slot.
        let (tz, tl, tu) = unsafe { (S::gather(base, at), S::gather(base.add(1), at), S::gather(base.add(2), at)) };
        let upper = S::ge(uz, tz);
        zlo = S::select(upper, tz, zlo);
        zhi = S::select(upper, zhi, tz);
        let tp = S::select(upper, tu, tl);
        let right = S::ge(up, tp);
        plo = S::select(right, tp, plo);
        phi = S::select(right, phi, tp);
        let (a, b) = (S::one_where(upper), S::one_where(right));
        h = S::iadd(S::iadd(S::shl(h, 2), S::splat_i(1)), S::iadd(S::iadd(a, a), b));
        i = S::iadd(S::iadd(i, i), a);
        j = S::iadd(S::iadd(j, j), b);
    }
    let (mut bi, mut bj) = ([0i32; 16], [0i32; 16]);
    let mut rect = [[0f32; 16]; 4];
    S::store_i(i, &mut bi);
    S::store_i(j, &mut bj);
    for (r, v) in rect.iter_mut().zip([zlo, zhi, plo, phi]) {
        S::store(v, r);
    }
    for l in 0..n {
        let leaf_rect = [rect[0][l], rect[1][l], rect[2][l], rect[3][l]];
        let (d, p) = finish(w, bi[l] as usize, bj[l] as usize, [u[2 * l], u[2 * l + 1]], leaf_rect);
        dirs[3 * l..3 * l + 3].copy_from_slice(&d);
        pdf[l] = p;
    }
}

/// The position of `u` in the leaf's `u`-rectangle `[z_lo, z_hi) x [phi_lo, phi_hi)`, from the f64 `u`
/// (the f32 walk chose the leaf; the position keeps all of `u`'s bits), clamped into `[0, 1)` (NaN to
/// 0, as the walk's f32 clamp does).
#[inline(always)]
fn in_rect(u: f64, lo: f32, hi: f32) -> f64 {
    let (lo, hi) = (lo as f64, hi as f64);
    let f = (u - lo) / (hi - lo);
    if f > 0.0 {
        f.min(1.0 - f64::EPSILON / 2.0)
    } else {
        0.0
    }
}

/// The direction of leaf `(i, j)` at `u`'s position in the leaf's `u`-rectangle, guarded into the leaf,
/// and the leaf's PDF (as `ShWarp`'s reference does, with the polynomial sine and cosine).
#[inline(always)]
fn finish(w: &ShWarp, i: usize, j: usize, u: [f64; 2], rect: [f32; 4]) -> ([f64; 3], f64) {
    let (fz, fp) = (in_rect(u[0], rect[0], rect[1]), in_rect(u[1], rect[2], rect[3]));
    let angles = w.kernel_angles();
    if w.depth() >= NARROW_DEPTH {
        w.guarded(i, j, fz, fp, |i, j, fz, fp| leaf_point_narrow(w.depth(), angles, i, j, fz, fp))
    } else {
        w.guarded(i, j, fz, fp, |i, j, fz, fp| leaf_point(w.depth(), i, j, fz, fp))
    }
}

/// The unit direction at `(fz, fp)` in leaf `(i, j)`, with [`sin_cos`] (shallow warps).
#[inline(always)]
fn leaf_point(depth: u32, i: usize, j: usize, fz: f64, fp: f64) -> [f64; 3] {
    let (z, s, inv_res) = leaf_z(depth, i, fz);
    let (sp, cp) = sin_cos(2.0 * PI * (j as f64 + fp) * inv_res);
    [s * cp, s * sp, z]
}

/// `z` and `sin(theta)` at `fz` in leaf row `i`, and `1 / res` (multiplying by the power of two
/// `1 / res` is exactly dividing by `res`).
#[inline(always)]
fn leaf_z(depth: u32, i: usize, fz: f64) -> (f64, f64, f64) {
    let inv_res = 1.0 / (1usize << depth) as f64;
    let z = (-1.0 + 2.0 * (i as f64 + fz) * inv_res).clamp(-1.0, 1.0);
    (z, ((1.0 - z) * (1.0 + z)).max(0.0).sqrt(), inv_res)
}

/// Leaves of this depth and deeper are at most `2 pi / 64 < 0.1` wide in phi.
const NARROW_DEPTH: u32 = 6;

/// [`leaf_point`] for leaves narrower than 0.1 in phi: `phi = 2 pi j / res + delta` with the table's
/// `(cos, sin)` of column `j`'s first angle and Taylor series of `delta = 2 pi fp / res` (to `d^9` and
/// `d^8`; the first omitted terms stay below `3e-17`), through the angle-sum formulas. A table read
/// and two short series instead of a range reduction and two long series: about 15 ns less per
/// single sample on Zen 3 (measured), and the same accuracy (tested against libm).
#[inline(always)]
fn leaf_point_narrow(depth: u32, angles: &[[f64; 2]], i: usize, j: usize, fz: f64, fp: f64) -> [f64; 3] {
    let (z, s, inv_res) = leaf_z(depth, i, fz);
    // SAFETY: j < res, the table's length.
    let [ca, sa] = unsafe { *angles.get_unchecked(j) };
    let d = fp * (2.0 * PI * inv_res);
    let d2 = d * d;
    let d4 = d2 * d2;
    let sd = d + d * d2 * ((-1.0 / 6.0 + d2 * (1.0 / 120.0)) + d4 * (-1.0 / 5040.0 + d2 * (1.0 / 362880.0)));
    let cd = 1.0 + d2 * ((-0.5 + d2 * (1.0 / 24.0)) + d4 * (-1.0 / 720.0 + d2 * (1.0 / 40320.0)));
    let (sp, cp) = (sa * cd + ca * sd, ca * cd - sa * sd);
    [s * cp, s * sp, z]
}

/// Margins (in leaf units, per unit of `res`) beyond which the f32 leaf position is certain: z's f32
/// error is below `2e-7 res`, phi's below `3e-7 res` (conversion, normalisation, the polynomial and
/// the quadrant arithmetic; tested).
const Z_MARGIN: f32 = 1e-6;
const PHI_MARGIN: f32 = 2e-6;

/// Lanes where the position `t` (in `[0, res]`) is farther than `margin` from every integer and
/// inside `[0, res)`: its floor is certain. (A function, not a closure: closures do not inherit the
/// caller's target features, and the intrinsics in them would not be inlined.)
#[inline(always)]
fn certain_at<S: Simd>(t: S::F, margin: f32, res: f32) -> S::M {
    let (lo, hi) = (S::sub(t, S::splat(margin)), S::add(t, S::splat(margin)));
    S::and(S::and(S::ge(lo, S::splat(0.0)), S::lt(hi, S::splat(res))), S::ieq(S::trunc(lo), S::trunc(hi)))
}

/// `pdf` of `v / |v|` for `S::W` rows of `dirs` (`3 W` f64) into `out`; false if some row is zero or
/// not finite.
#[inline(always)]
fn pdf_block<S: Simd>(w: &ShWarp, dirs: &[f64], out: &mut [f64]) -> bool {
    let n = S::W;
    let (x, y, z) = S::load_xyz(dirs);
    let depth = w.depth();
    let res = (1u32 << depth) as f32;
    let n2 = S::add(S::add(S::mul(x, x), S::mul(y, y)), S::mul(z, z));
    let zc = S::div(z, S::sqrt(n2));
    let tz = S::mul(S::add(zc, S::splat(1.0)), S::splat(0.5 * res));
    let r = angle::<S>(x, y);
    let hi = S::max(S::abs(x), S::abs(y));
    let tp = S::mul(r, S::splat(res / (2.0 * std::f32::consts::PI)));
    // Certain: a vector whose f32 copy has full relative precision, and both positions farther than
    // their margins from every leaf edge (and from the domain's ends).
    let scaled = S::and(S::and(S::ge(n2, S::splat(1e-30)), S::lt(n2, S::splat(1e30))), S::ge(hi, S::splat(1e-30)));
    let certain = S::bits(S::and(scaled, S::and(certain_at::<S>(tz, Z_MARGIN * res, res), certain_at::<S>(tp, PHI_MARGIN * res, res))));
    let leaf = S::iadd(S::shl(S::trunc(tz), depth), S::trunc(tp));
    let mut idx = [0i32; 16];
    S::store_i(leaf, &mut idx);
    let table = w.leaf_pdf();
    let mut ok = true;
    for l in 0..n {
        if certain >> l & 1 == 1 {
            out[l] = table[idx[l] as usize];
        } else {
            ok &= w.pdf_chunk_normalised(&dirs[3 * l..3 * l + 3], &mut out[l..l + 1]);
        }
    }
    ok
}

#[inline(always)]
fn sample_chunk_with<S: Simd>(w: &ShWarp, nodes: &[f32], u: &[f64], dirs: &mut [f64], pdf: &mut [f64]) {
    let n = pdf.len();
    let full = n - n % S::W;
    for k in (0..full).step_by(S::W) {
        sample_block::<S>(w, nodes, &u[2 * k..2 * (k + S::W)], &mut dirs[3 * k..3 * (k + S::W)], &mut pdf[k..k + S::W]);
    }
    for k in full..n {
        sample_block::<Scalar>(w, nodes, &u[2 * k..2 * k + 2], &mut dirs[3 * k..3 * k + 3], &mut pdf[k..k + 1]);
    }
}

#[inline(always)]
fn pdf_chunk_with<S: Simd>(w: &ShWarp, dirs: &[f64], out: &mut [f64]) -> bool {
    let n = out.len();
    let full = n - n % S::W;
    let mut ok = true;
    for k in (0..full).step_by(S::W) {
        ok &= pdf_block::<S>(w, &dirs[3 * k..3 * (k + S::W)], &mut out[k..k + S::W]);
    }
    for k in full..n {
        ok &= pdf_block::<Scalar>(w, &dirs[3 * k..3 * k + 3], &mut out[k..k + 1]);
    }
    ok
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn sample_chunk_avx2(w: &ShWarp, nodes: &[f32], u: &[f64], dirs: &mut [f64], pdf: &mut [f64]) {
    sample_chunk_with::<Avx2>(w, nodes, u, dirs, pdf)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2")]
fn sample_chunk_avx512(w: &ShWarp, nodes: &[f32], u: &[f64], dirs: &mut [f64], pdf: &mut [f64]) {
    sample_chunk_with::<Avx512>(w, nodes, u, dirs, pdf)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn pdf_chunk_avx2(w: &ShWarp, dirs: &[f64], out: &mut [f64]) -> bool {
    pdf_chunk_with::<Avx2>(w, dirs, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2")]
fn pdf_chunk_avx512(w: &ShWarp, dirs: &[f64], out: &mut [f64]) -> bool {
    pdf_chunk_with::<Avx512>(w, dirs, out)
}

/// `sample` for the rows of `u` (`n x 2`, in `[0, 1)`) into `dirs` (`n x 3`) and `pdf` (`n`), on the
/// calling thread, with the path `isa` (the portable one where the CPU lacks it). A warp without
/// kernel tables runs the f64 reference.
pub fn sample_chunk(w: &ShWarp, isa: Isa, u: &[f64], dirs: &mut [f64], pdf: &mut [f64]) {
    assert!(u.len() == 2 * pdf.len() && dirs.len() == 3 * pdf.len(), "sample_chunk: mismatched lengths");
    let Some(nodes) = w.kernel_nodes() else {
        return w.sample_chunk(u, dirs, pdf);
    };
    match isa {
        // SAFETY (both): the CPU has the features the functions are compiled for.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 if isa.available() => unsafe { sample_chunk_avx512(w, nodes, u, dirs, pdf) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 if isa.available() => unsafe { sample_chunk_avx2(w, nodes, u, dirs, pdf) },
        _ => sample_chunk_with::<super::simd::Portable>(w, nodes, u, dirs, pdf),
    }
}

/// `pdf` of `v / |v|` for the rows `v` of `dirs` (`n x 3`) into `out`, on the calling thread, with the
/// path `isa`: bit for bit [`ShWarp::pdf_chunk_normalised`]. False if some row is zero-length or not
/// finite (its output is then meaningless).
pub fn pdf_chunk(w: &ShWarp, isa: Isa, dirs: &[f64], out: &mut [f64]) -> bool {
    assert!(dirs.len() == 3 * out.len(), "pdf_chunk: mismatched lengths");
    match isa {
        // SAFETY (both): the CPU has the features the functions are compiled for.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 if isa.available() => unsafe { pdf_chunk_avx512(w, dirs, out) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 if isa.available() => unsafe { pdf_chunk_avx2(w, dirs, out) },
        _ => pdf_chunk_with::<super::simd::Portable>(w, dirs, out),
    }
}

/// [`sample_chunk`] over all cores (chunks of [`BATCH_CHUNK`] rows).
pub fn sample_batch(w: &ShWarp, isa: Isa, u: &[f64], dirs: &mut [f64], pdf: &mut [f64]) {
    dirs.par_chunks_mut(3 * BATCH_CHUNK)
        .zip(pdf.par_chunks_mut(BATCH_CHUNK))
        .zip(u.par_chunks(2 * BATCH_CHUNK))
        .for_each(|((d, p), u)| sample_chunk(w, isa, u, d, p));
}

/// [`pdf_chunk`] over all cores; false if some row is zero-length or not finite.
pub fn pdf_batch(w: &ShWarp, isa: Isa, dirs: &[f64], out: &mut [f64]) -> bool {
    out.par_chunks_mut(BATCH_CHUNK).zip(dirs.par_chunks(3 * BATCH_CHUNK)).map(|(o, d)| pdf_chunk(w, isa, d, o)).reduce(|| true, |a, b| a && b)
}

/// One sample through the kernel (bit for bit a lane of the batch kernels), or the f64 reference for a
/// warp without kernel tables.
///
/// The walk runs on the thresholds' bits in integer registers: for the non-negative f32 values of the
/// walk, `a >= b` as floats is `a >= b` as their bits, so the decisions are the batch lanes'. Each
/// level is then a load, two integer compares and conditional moves, a chain of about 10 cycles
/// where the float compare, mask move and select took about 25.
#[inline]
pub fn sample_one(w: &ShWarp, u: [f64; 2]) -> ([f64; 3], f64) {
    let Some(nodes) = w.kernel_nodes() else {
        return w.sample(u);
    };
    let (i, j, rect) = walk_one(nodes, w.depth(), u);
    finish(w, i, j, u, rect)
}

/// `u` rounded to f32 and clamped into `[0, 1)` as the lanes' `min(max(u, 0), top)` does (NaN and -0 to
/// +0), as bits.
#[inline(always)]
fn clamped_bits(u: f64) -> u32 {
    let f = u as f32;
    if f > 0.0 {
        f.min(ONE_BELOW_1_F32).to_bits()
    } else {
        0
    }
}

/// The one-lane walk on integer registers: the leaf and its `u`-rectangle (as f32).
#[inline(always)]
fn walk_one(nodes: &[f32], depth: u32, u: [f64; 2]) -> (usize, usize, [f32; 4]) {
    let (uz, up) = (clamped_bits(u[0]), clamped_bits(u[1]));
    let t = nodes.as_ptr() as *const u32;
    let (mut i, mut j, mut h) = (0usize, 0usize, 0usize);
    let (mut zlo, mut zhi, mut plo, mut phi) = (0u32, 1f32.to_bits(), 0u32, 1f32.to_bits());
    for _ in 0..depth {
        let at = NODE * slot(h);
        // SAFETY: h < level_offset(depth) at levels below depth. Both phi thresholds come in one 8-byte
        // read (inside the node's 16 bytes), so that choosing one is a shift, not a dependent load.
        let (tz, tlu) = unsafe { (*t.add(at), opaque((t.add(at + 1) as *const u64).read_unaligned())) };
        let upper = uz >= tz;
        let tp = (tlu >> (32 * upper as u32)) as u32;
        let right = up >= tp;
        // Integer selects: LLVM makes them conditional moves.
        (zlo, zhi) = if upper { (tz, zhi) } else { (zlo, tz) };
        (plo, phi) = if right { (tp, phi) } else { (plo, tp) };
        [zlo, zhi, plo, phi] = [zlo, zhi, plo, phi].map(|v| opaque(v as u64) as u32);
        let (upper, right) = (upper as u32, right as u32);
        h = 4 * h + 1 + (2 * upper + right) as usize;
        i = 2 * i + upper as usize;
        j = 2 * j + right as usize;
    }
    (i, j, [zlo, zhi, plo, phi].map(f32::from_bits))
}

/// `x`, hidden from the optimiser: without it LLVM turns the shift that picks a phi threshold back into
/// a load whose address depends on the z decision, one more load latency per level.
#[inline(always)]
fn opaque(mut x: u64) -> u64 {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: an empty instruction sequence; it only claims to change the register.
    unsafe {
        std::arch::asm!("/* {0} */", inout(reg) x, options(pure, nomem, nostack, preserves_flags))
    };
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::projection::project_latlong;
    use crate::warp::Method;
    use rand::{Rng, SeedableRng};

    /// A stiff map: a bright small light over a dark gradient, order 12 (rings negative around the
    /// light), so that splits span their whole clamped range.
    fn stiff_warp(depth: u32, eps: f64) -> ShWarp {
        let (h, w) = (64, 128);
        let mut img = vec![0.0; h * w];
        for i in 0..h {
            for j in 0..w {
                img[i * w + j] = 0.01 * i as f64 / h as f64 + if (20..23).contains(&i) && (40..44).contains(&j) { 500.0 } else { 0.0 };
            }
        }
        ShWarp::new(&project_latlong(&img, h, w, 12), depth, eps, Method::Robust).unwrap()
    }

    fn paths() -> Vec<Isa> {
        let p: Vec<Isa> = Isa::ALL.into_iter().filter(|i| i.available()).collect();
        eprintln!("kernel paths this CPU runs: {:?} (the others are not tested here)", p.iter().map(|i| i.name()).collect::<Vec<_>>());
        p
    }

    /// `u` for the sample tests: random, the corners of `[0,1)^2`, dyadic values (split and leaf edges of
    /// a uniform tree) and values within one f32 ulp of the warp's own top-level splits.
    fn sample_inputs(w: &ShWarp, n: usize, seed: u64) -> Vec<f64> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut u: Vec<f64> = (0..2 * n).map(|_| rng.gen::<f64>()).collect();
        let top = 1.0 - f64::EPSILON / 2.0;
        let special = [0.0, top, 0.5, 0.25, 0.75, 1.0 / 256.0, 255.0 / 256.0, 1.0 - 1e-8, 1e-300, (1.0 - f32::EPSILON as f64 / 4.0)];
        let mut k = 0;
        for &a in &special {
            for &b in &special {
                u[2 * k] = a;
                u[2 * k + 1] = b;
                k += 1;
            }
        }
        for &p in w.split_z().iter().take(5).chain(w.split_phi().iter().take(10)) {
            for d in [-1e-7, 0.0, 1e-7] {
                u[2 * k] = (p + d).clamp(0.0, top);
                u[2 * k + 1] = (p - d).clamp(0.0, top);
                k += 1;
            }
        }
        u
    }

    /// Every path (and the one-lane single-sample call) gives bit for bit the portable path's result,
    /// on random and edge inputs, for lengths that leave a remainder.
    #[test]
    fn sample_paths_agree_bit_for_bit() {
        for (depth, eps) in [(8u32, 0.01), (5, 1e-4), (12, 0.05), (0, 0.1), (1, 0.3)] {
            let w = stiff_warp(depth, eps);
            assert!(w.kernel_nodes().is_some());
            let n = 4099;
            let u = sample_inputs(&w, n, 3 + depth as u64);
            let (mut d0, mut p0) = (vec![0.0; 3 * n], vec![0.0; n]);
            sample_chunk(&w, Isa::Portable, &u, &mut d0, &mut p0);
            for isa in paths() {
                let (mut d, mut p) = (vec![0.0; 3 * n], vec![0.0; n]);
                sample_chunk(&w, isa, &u, &mut d, &mut p);
                assert!(d.iter().zip(&d0).all(|(a, b)| a.to_bits() == b.to_bits()), "{isa:?} depth {depth}: directions differ");
                assert!(p.iter().zip(&p0).all(|(a, b)| a.to_bits() == b.to_bits()), "{isa:?} depth {depth}: pdfs differ");
            }
            for k in 0..n {
                let (d, p) = sample_one(&w, [u[2 * k], u[2 * k + 1]]);
                assert_eq!(p.to_bits(), p0[k].to_bits(), "row {k}");
                assert!((0..3).all(|a| d[a].to_bits() == d0[3 * k + a].to_bits()), "row {k}");
                // The plain-Rust lane of CPUs without SSE.
                let (mut d, mut p) = ([0.0; 3], [0.0; 1]);
                sample_block::<super::super::simd::Plain>(&w, w.kernel_nodes().unwrap(), &u[2 * k..2 * k + 2], &mut d, &mut p);
                assert_eq!(p[0].to_bits(), p0[k].to_bits(), "row {k} (plain lane)");
                assert!((0..3).all(|a| d[a].to_bits() == d0[3 * k + a].to_bits()), "row {k} (plain lane)");
            }
        }
    }

    /// Against the f64 reference: the PDF returned is the reference `pdf` of the returned direction
    /// (bit for bit), the direction is a unit vector, and the leaf is the reference's leaf for all but a
    /// tiny share of `u` (those within f32 rounding of a split's edge).
    #[test]
    fn samples_match_the_f64_reference() {
        for (depth, eps) in [(8u32, 0.01), (8, 1e-4), (10, 0.001), (3, 0.2)] {
            let w = stiff_warp(depth, eps);
            let n = 200_000;
            let u = sample_inputs(&w, n, 17);
            let (mut d, mut p) = (vec![0.0; 3 * n], vec![0.0; n]);
            sample_chunk(&w, Isa::best(), &u, &mut d, &mut p);
            let mut other_leaf = 0;
            for k in 0..n {
                let v = [d[3 * k], d[3 * k + 1], d[3 * k + 2]];
                assert_eq!(p[k].to_bits(), w.pdf(v).to_bits(), "depth {depth} row {k}: returned pdf is not pdf(direction)");
                assert!(p[k] > 0.0 && p[k].is_finite());
                let norm = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                assert!((norm - 1.0).abs() < 1e-15, "norm {norm}");
                let (i, j, _, _) = w.sample_leaf([u[2 * k], u[2 * k + 1]]);
                other_leaf += (w.leaf_of(v) != (i, j)) as usize;
            }
            let share = other_leaf as f64 / n as f64;
            eprintln!("depth {depth} eps {eps}: {other_leaf} of {n} samples in another leaf than the f64 walk's");
            assert!(share < 1e-4, "depth {depth}: share {share:e}");
        }
    }

    /// Directions for the pdf tests: random vectors at many scales, directions on and next to leaf
    /// edges in z and in phi, axes, poles, signed zeros, subnormal, huge and non-finite components.
    fn pdf_inputs(depth: u32, n: usize, seed: u64) -> Vec<f64> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let res = 1usize << depth;
        let mut d = Vec::with_capacity(3 * n);
        for k in 0..n {
            let v = match k % 4 {
                0 | 1 => {
                    let s = 10f64.powi(rng.gen_range(-12..12));
                    [rng.gen_range(-1.0..1.0) * s, rng.gen_range(-1.0..1.0) * s, rng.gen_range(-1.0..1.0) * s]
                }
                2 => {
                    // On or next to a z edge.
                    let z = (-1.0 + 2.0 * rng.gen_range(0..=res) as f64 / res as f64 + [0.0, 1e-9, -1e-9, 1e-16][k % 3]).clamp(-1.0, 1.0);
                    let phi = rng.gen_range(0.0..2.0 * PI);
                    let s = ((1.0 - z) * (1.0 + z)).max(0.0).sqrt();
                    [s * phi.cos(), s * phi.sin(), z]
                }
                _ => {
                    // On or next to a phi edge.
                    let phi = 2.0 * PI * rng.gen_range(0..res) as f64 / res as f64 + [0.0, 1e-9, -1e-9, 1e-15][k % 3];
                    let z: f64 = rng.gen_range(-1.0..1.0);
                    let s = ((1.0 - z) * (1.0 + z)).sqrt();
                    [s * phi.cos(), s * phi.sin(), z]
                }
            };
            d.extend_from_slice(&v);
        }
        let special: [[f64; 3]; 16] = [
            [0.0, 0.0, 1.0],
            [0.0, 0.0, -1.0],
            [-0.0, -0.0, 1.0],
            [1.0, 0.0, 0.0],
            [1.0, -0.0, 0.0],
            [-1.0, 0.0, 0.0],
            [-1.0, -0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, -1.0, 0.0],
            [1e-40, 1e-41, 1.0],
            [1e300, -1e300, 1e300],
            [1e-300, 2e-300, -1e-300],
            [0.0, 0.0, 0.0],
            [f64::NAN, 0.0, 1.0],
            [f64::INFINITY, 1.0, 0.0],
            [3e-39, -2e-39, 1e-39],
        ];
        for (k, v) in special.iter().enumerate() {
            d[3 * k..3 * k + 3].copy_from_slice(v);
        }
        d
    }

    /// Every path's `pdf` is bit for bit the f64 reference's, and so is its verdict on bad rows.
    #[test]
    fn pdf_paths_match_the_reference_bit_for_bit() {
        for (depth, eps) in [(8u32, 0.01), (12, 0.05), (0, 0.1), (1, 0.3), (6, 1e-4)] {
            let w = stiff_warp(depth, eps);
            for (n, with_bad) in [(100_003, true), (4096, false)] {
                let mut d = pdf_inputs(depth, n, 5 + depth as u64);
                if !with_bad {
                    d[..3 * 16].iter_mut().for_each(|x| *x = 0.5);
                }
                let mut reference = vec![0.0; n];
                let ok = w.pdf_chunk_normalised(&d, &mut reference);
                assert_eq!(ok, !with_bad);
                let mut plain = vec![0.0; n];
                for k in 0..n {
                    pdf_block::<super::super::simd::Plain>(&w, &d[3 * k..3 * k + 3], &mut plain[k..k + 1]);
                }
                assert!(plain.iter().zip(&reference).all(|(a, b)| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())), "plain lane");
                for isa in paths().into_iter().chain([Isa::Portable]) {
                    let mut out = vec![0.0; n];
                    assert_eq!(pdf_chunk(&w, isa, &d, &mut out), ok, "{isa:?}");
                    for k in 0..n {
                        let same = out[k].to_bits() == reference[k].to_bits() || (out[k].is_nan() && reference[k].is_nan());
                        assert!(same, "{isa:?} depth {depth} row {k} {:?}: {} vs {}", &d[3 * k..3 * k + 3], out[k], reference[k]);
                    }
                }
            }
        }
    }

    /// The margins the pdf kernel trusts are several times the f32 positions' measured error.
    #[test]
    fn pdf_margins_cover_the_f32_error() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(23);
        let (mut ez, mut ep): (f64, f64) = (0.0, 0.0);
        for _ in 0..1_000_000 {
            let s = 10f64.powi(rng.gen_range(-14..14));
            let v: [f64; 3] = [rng.gen_range(-1.0..1.0) * s, rng.gen_range(-1.0..1.0) * s, rng.gen_range(-1.0..1.0) * s];
            let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            let (x, y, z) = (v[0] as f32, v[1] as f32, v[2] as f32);
            let zc = z / (x * x + y * y + z * z).sqrt();
            ez = ez.max(((zc + 1.0) * 0.5) as f64 - (v[2] / n + 1.0) * 0.5);
            let (ax, ay) = (x.abs(), y.abs());
            let a = ax.min(ay) / ax.max(ay);
            let mut p = ATAN_POLY_F32[7];
            for &c in ATAN_POLY_F32[..7].iter().rev() {
                p = p * (a * a) + c;
            }
            let mut r = a * p;
            if ax < ay {
                r = std::f32::consts::FRAC_PI_2 - r;
            }
            if x < 0.0 {
                r = std::f32::consts::PI - r;
            }
            if y < 0.0 {
                r = 2.0 * std::f32::consts::PI - r;
            }
            let (_, _, phi) = crate::basis::to_spherical([v[0] / n, v[1] / n, v[2] / n]);
            let mut diff = (r * (1.0 / (2.0 * std::f32::consts::PI))) as f64 - phi / (2.0 * PI);
            diff -= diff.round();
            ep = ep.max(diff.abs());
        }
        eprintln!("f32 position error per unit of res: z {ez:e}, phi {ep:e}");
        assert!(ez.abs() * 4.0 < Z_MARGIN as f64, "z: {ez:e}");
        assert!(ep * 4.0 < PHI_MARGIN as f64, "phi: {ep:e}");
    }

    /// Both ways of making a leaf's direction agree with libm's `sin_cos` of the same angle to a few
    /// ulp, at every depth that uses them, on random positions and the leaves' edges. (The reference's
    /// own angle `2 pi (j + fp) / res` is rounded in `j + fp` and in `phi`; the bound adds that.)
    #[test]
    fn leaf_points_match_libm() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(41);
        for depth in [0u32, 3, 5, 6, 8, 12] {
            let res = 1usize << depth;
            let angles = column_angles(depth);
            let mut worst: f64 = 0.0;
            for k in 0..200_000 {
                let (i, j) = (rng.gen_range(0..res), rng.gen_range(0..res));
                let edge = [0.0, 1.0 - f64::EPSILON / 2.0, 0.5];
                let (fz, fp) = if k < 9 { (edge[k / 3], edge[k % 3]) } else { (rng.gen::<f64>(), rng.gen::<f64>()) };
                let z = (-1.0 + 2.0 * (i as f64 + fz) / res as f64).clamp(-1.0, 1.0);
                let s = ((1.0 - z) * (1.0 + z)).max(0.0).sqrt();
                let (sp, cp) = (2.0 * PI * (j as f64 + fp) / res as f64).sin_cos();
                let exact = [s * cp, s * sp, z];
                let d = if depth >= NARROW_DEPTH { leaf_point_narrow(depth, &angles, i, j, fz, fp) } else { leaf_point(depth, i, j, fz, fp) };
                let angle_rounding = (2.0 * PI / res as f64) * (j as f64 + 1.0) * f64::EPSILON + 4.0 * f64::EPSILON;
                worst = (0..3).fold(worst, |m, a| m.max((d[a] - exact[a]).abs() / (angle_rounding + 2.0 * f64::EPSILON)));
            }
            eprintln!("depth {depth}: largest component error against libm, in units of its bound {worst:.3}");
            assert!(worst <= 1.0, "depth {depth}: {worst}");
        }
    }

    /// Warps whose splits the f32 walk cannot honour closely get no kernel tables, and the kernels run
    /// the reference for them, bit for bit.
    #[test]
    fn tight_splits_fall_back_to_the_reference() {
        let w = stiff_warp(8, 1e-6);
        assert!(w.kernel_nodes().is_none());
        let n = 1000;
        let u = sample_inputs(&w, n, 9);
        let (mut d, mut p) = (vec![0.0; 3 * n], vec![0.0; n]);
        let (mut d0, mut p0) = (vec![0.0; 3 * n], vec![0.0; n]);
        sample_chunk(&w, Isa::best(), &u, &mut d, &mut p);
        w.sample_chunk(&u, &mut d0, &mut p0);
        assert!(d == d0 && p == p0);
        assert_eq!(sample_one(&w, [0.3, 0.7]), w.sample([0.3, 0.7]));
        // Splits of exactly 0 or 1 (the clamp and offset baselines' empty halves) are honoured exactly
        // by the f32 walk (`u >= 0` always, `u >= 1` never), so they keep the tables; 2^-14 is the limit.
        let mut phi = vec![0.5; 10];
        phi[..6].copy_from_slice(&[1.0, 0.0, 0.5, 0.5, KERNEL_MIN_SPLIT, 1.0 - KERNEL_MIN_SPLIT]);
        assert!(node_table(&[0.0, 1.0, 0.5, 0.5, 0.5], &phi, 2).is_some());
        assert!(node_table(&[0.5], &[0.5, KERNEL_MIN_SPLIT * 0.99], 1).is_none());
        assert!(node_table(&[1.0 - KERNEL_MIN_SPLIT * 0.99], &[0.5, 0.5], 1).is_none());
    }
}

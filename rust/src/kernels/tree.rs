//! The batch and single-sample kernels of [`ShWarp`]: the tree walk in f32 lanes, the direction and
//! the leaf lookup in f64 (see the module above for what float32 changes).
//!
//! **Tables.** Per node four f32: `(p_z, p_phi|lower, p_phi|upper, 0)`, so that a node's three splits
//! are one 16-byte slot (one cache line for the lanes' three gathers), and a node's four children two
//! lines (which the one-lane walk prefetches). About 5.3 bytes per leaf beside the f64 reference
//! tables' 16. (Storing the reciprocals `1/p`, `1/(1-p)` to multiply instead of divide was measured:
//! 48-byte nodes, the portable path 1.5x faster, AVX2 0.75x, single samples no faster.)
//!
//! **The walk.** Per level, `upper = u_z >= p_z`, `u_z <- (u_z - [upper] p_z) / (upper ? 1-p_z : p_z)`,
//! clamped below 1, and the same for `u_phi` with the split of the chosen z-half: the reference's
//! rescaling, in f32.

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

/// The kernel's f32 copy of a warp's splits, or `None` where some split is too close to 0 or 1 for
/// the f32 walk (see [`KERNEL_MIN_SPLIT`]).
pub(crate) fn node_table(split_z: &[f64], split_phi: &[f64]) -> Option<Vec<f32>> {
    let fits = |p: f64| p == 0.0 || p == 1.0 || (p.min(1.0 - p) >= KERNEL_MIN_SPLIT);
    if !split_z.iter().chain(split_phi).all(|&p| fits(p)) {
        return None;
    }
    let mut t = Vec::with_capacity(NODE * split_z.len());
    for (n, &pz) in split_z.iter().enumerate() {
        t.extend_from_slice(&[pz as f32, split_phi[2 * n] as f32, split_phi[2 * n + 1] as f32, 0.0]);
    }
    Some(t)
}

/// f32 per node in the kernel table.
pub(crate) const NODE: usize = 4;

/// The f32 walk of `S::W` samples (`u`: `2 W` f64, interleaved), finished into `dirs` (`3 W`) and
/// `pdf` (`W`).
#[inline(always)]
fn sample_block<S: Simd>(w: &ShWarp, nodes: &[f32], u: &[f64], dirs: &mut [f64], pdf: &mut [f64]) {
    let n = S::W;
    let (zero, one, top) = (S::splat(0.0), S::splat(1.0), S::splat(ONE_BELOW_1_F32));
    let (uz0, up0) = S::load_xy(u);
    let mut uz = S::min(S::max(uz0, zero), top);
    let mut up = S::min(S::max(up0, zero), top);
    let (mut i, mut j) = (S::splat_i(0), S::splat_i(0));
    let base = nodes.as_ptr();
    let depth = w.depth();
    for k in 0..depth {
        let node = S::iadd(S::iadd(S::splat_i(level_offset(k) as i32), S::shl(i, k)), j);
        let slot = S::shl(node, 2);
        // SAFETY: node < level_offset(depth) (i, j < 2^k), and the table has NODE f32 per node.
        let (pz, pl, pu) = unsafe { (S::gather(base, slot), S::gather(base.add(1), slot), S::gather(base.add(2), slot)) };
        if S::PREFETCH && k + 1 < depth {
            // The four children: rows 2i and 2i+1 of the next level, columns 2j and 2j+1 (32 bytes
            // each, one line). Only the one-lane walk sets PREFETCH, where `i`, `j` are plain integers.
            let (mut i0, mut j0) = ([0i32; 16], [0i32; 16]);
            S::store_i(i, &mut i0);
            S::store_i(j, &mut j0);
            let c = level_offset(k + 1) + ((2 * i0[0] as usize) << (k + 1)) + 2 * j0[0] as usize;
            // SAFETY: both rows exist at level k+1 < depth; prefetches do not fault anyway.
            unsafe {
                S::prefetch(base.add(NODE * c));
                S::prefetch(base.add(NODE * (c + (1 << (k + 1)))));
            }
        }
        // `u < p ? u / p : (u - p) / (1 - p)` with one division: `u - 0` is exactly `u`.
        let upper = S::ge(uz, pz);
        uz = S::min(S::div(S::sub(uz, S::select(upper, pz, zero)), S::select(upper, S::sub(one, pz), pz)), top);
        let pp = S::select(upper, pu, pl);
        let right = S::ge(up, pp);
        up = S::min(S::div(S::sub(up, S::select(right, pp, zero)), S::select(right, S::sub(one, pp), pp)), top);
        i = S::iadd(S::iadd(i, i), S::one_where(upper));
        j = S::iadd(S::iadd(j, j), S::one_where(right));
    }
    let (mut bi, mut bj, mut bz, mut bp) = ([0i32; 16], [0i32; 16], [0f32; 16], [0f32; 16]);
    S::store_i(i, &mut bi);
    S::store_i(j, &mut bj);
    S::store(uz, &mut bz);
    S::store(up, &mut bp);
    for l in 0..n {
        let (d, p) = finish(w, bi[l] as usize, bj[l] as usize, bz[l] as f64, bp[l] as f64);
        dirs[3 * l..3 * l + 3].copy_from_slice(&d);
        pdf[l] = p;
    }
}

/// The direction of leaf `(i, j)` at `(fz, fp)`, guarded into the leaf, and the leaf's PDF (as
/// `ShWarp`'s reference does, with the polynomial sine and cosine).
#[inline(always)]
fn finish(w: &ShWarp, i: usize, j: usize, fz: f64, fp: f64) -> ([f64; 3], f64) {
    w.guarded(i, j, fz, fp, |i, j, fz, fp| leaf_point(w.depth(), i, j, fz, fp))
}

#[inline(always)]
fn leaf_point(depth: u32, i: usize, j: usize, fz: f64, fp: f64) -> [f64; 3] {
    // Multiplying by the power of two 1/res is exactly dividing by res.
    let inv_res = 1.0 / (1usize << depth) as f64;
    let z = (-1.0 + 2.0 * (i as f64 + fz) * inv_res).clamp(-1.0, 1.0);
    let phi = 2.0 * PI * (j as f64 + fp) * inv_res;
    let s = ((1.0 - z) * (1.0 + z)).max(0.0).sqrt();
    let (sp, cp) = sin_cos(phi);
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

/// One sample through the one-lane kernel (bit for bit a lane of the batch kernels), or the f64
/// reference for a warp without kernel tables.
#[inline]
pub fn sample_one(w: &ShWarp, u: [f64; 2]) -> ([f64; 3], f64) {
    let Some(nodes) = w.kernel_nodes() else {
        return w.sample(u);
    };
    let (mut d, mut p) = ([0.0; 3], [0.0; 1]);
    sample_block::<Scalar>(w, nodes, &u, &mut d, &mut p);
    (d, p[0])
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
        assert!(node_table(&[0.0, 1.0, 0.5], &[1.0, 0.0, 0.5, 0.5, KERNEL_MIN_SPLIT, 1.0 - KERNEL_MIN_SPLIT]).is_some());
        assert!(node_table(&[0.5], &[0.5, KERNEL_MIN_SPLIT * 0.99]).is_none());
        assert!(node_table(&[1.0 - KERNEL_MIN_SPLIT * 0.99], &[0.5, 0.5]).is_none());
    }
}

//! The batch kernels of [`ProductWarp`]: `sample` and `pdf` in f32 lanes over float32 copies of its
//! tables, the arithmetic of `sh_envmap`'s Dr.Jit walk (`mitsuba_plugin/plugins/drjit_product.py`) without its
//! fused multiply-adds.
//!
//! **What float32 changes.** The kernels compute the reference's formulas in f32: the PDF of a
//! direction is the reference's to within f32 rounding (relative `1e-5`, tested) wherever both place
//! the direction in the same patch and the normal in the same bin; they differ in patch or bin only
//! within rounding of an edge (a share below `1e-4`, tested). A sample's PDF is the kernel's `pdf` of
//! the returned direction, bit for bit (the direction is returned as the f32 values `pdf` reads back).
//! Every path (AVX-512, AVX2, portable, one lane) gives the same bits. Alias thresholds are the
//! reference's lattice values, which float32 holds exactly where the lattice step allows.
//!
//! **Tables.** f32 copies of the cell and patch alias tables, the cell densities (floored at the
//! smallest normal f32 where positive, as the Dr.Jit walk does) and the texel weights: about half the
//! f64 tables' bytes, built on the first batch call.

use super::lanemath::{angle, sin_cos};
use super::simd::{Portable, Scalar, Simd};
#[cfg(target_arch = "x86_64")]
use super::simd::{Avx2, Avx512};
use super::{density_f32, Isa, ONE_BELOW_1_F32};
use crate::product::ProductWarp;
use crate::warp::{BATCH_CHUNK, EDGE_GUARD};
use rayon::prelude::*;
use std::f32::consts::PI;

/// The float32 tables and the layout of one product warp.
#[derive(Clone, Debug)]
pub struct ProductTables {
    bins: i32,
    rows: i32,
    cols: i32,
    cell_h: i32,
    cell_w: i32,
    cells_c: i32,
    cell_slots: i32,
    patch_slots: i32,
    /// Per bin and cell slot: threshold, alias (its bits), the slot's density and the alias's, so
    /// that a sample learns its cell's density from the cache line that picks the cell.
    cell_packets: Vec<f32>,
    cell_density: Vec<f32>,
    /// Per cell and patch slot: threshold and alias (its bits).
    patches: Vec<f32>,
    texels: Vec<f32>,
}

impl ProductTables {
    pub(crate) fn of(w: &ProductWarp) -> Self {
        let [cell_h, cell_w, _, cells_c, cell_slots, patch_slots] = w.layout().map(|v| v as i32);
        let (rows, cols) = w.grid();
        let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        let cell_density: Vec<f32> = w.cell_density().iter().map(|&d| density_f32(d)).collect();
        let slots = cell_slots as usize;
        let mut cell_packets = Vec::with_capacity(4 * cell_density.len());
        for (k, (&q, &a)) in w.cell_q().iter().zip(w.cell_alias()).enumerate() {
            let base = k / slots * slots;
            cell_packets.extend_from_slice(&[q as f32, f32::from_bits(a), cell_density[k], cell_density[base + a as usize]]);
        }
        ProductTables {
            bins: w.bins() as i32,
            rows: rows as i32,
            cols: cols as i32,
            cell_h,
            cell_w,
            cells_c,
            cell_slots,
            patch_slots,
            cell_packets,
            cell_density,
            patches: w.patch_q().iter().zip(w.patch_alias()).flat_map(|(&q, &a)| [q as f32, f32::from_bits(a)]).collect(),
            texels: f32s(w.texels()),
        }
    }

    pub fn bytes(&self) -> usize {
        4 * (self.cell_packets.len() + self.cell_density.len() + self.patches.len() + self.texels.len())
    }
}

/// `trunc(clamp(v, 0, hi))` as an index; NaN gives `hi` (the min takes its second operand then), so an
/// index is in range whatever the input.
#[inline(always)]
fn index<S: Simd>(v: S::F, hi: f32) -> S::I {
    S::trunc(S::max(S::min(v, S::splat(hi)), S::splat(0.0)))
}

/// `a / d` for non-negative integers `a < 2^22` and `d >= 1`, through f32: `(a + 1/2) / d` lies at
/// least `1 / (2d)` from every integer, and the product with the rounded reciprocal is within
/// `2^-22 a / d` of it, less than that.
#[inline(always)]
fn idiv<S: Simd>(a: S::I, d: i32) -> S::I {
    S::trunc(S::mul(S::add(S::itof(a), S::splat(0.5)), S::splat(1.0 / d as f32)))
}

/// The normal bin (`product::bin_of`): the cube-map face of the first largest component, the cell of
/// the other two; `6 bins^2` for a zero normal.
#[inline(always)]
fn bin_of<S: Simd>(t: &ProductTables, nx: S::F, ny: S::F, nz: S::F) -> S::I {
    let (ax, ay, az) = (S::abs(nx), S::abs(ny), S::abs(nz));
    let is_x = S::and(S::ge(ax, ay), S::ge(ax, az));
    let y_over_z = S::ge(ay, az);
    let major = S::select(is_x, nx, S::select(y_over_z, ny, nz));
    let s = S::select(is_x, ny, S::select(y_over_z, nz, nx));
    let u = S::select(is_x, nz, S::select(y_over_z, nx, ny));
    let axis = S::select_i(is_x, S::splat_i(0), S::select_i(y_over_z, S::splat_i(1), S::splat_i(2)));
    let face = S::iadd(S::iadd(axis, axis), S::select_i(S::lt(major, S::splat(0.0)), S::splat_i(1), S::splat_i(0)));
    let am = S::abs(major);
    let k = t.bins as f32;
    let inv = S::div(S::splat(1.0), am);
    let cs = index::<S>(S::mul(S::add(S::mul(s, inv), S::splat(1.0)), S::splat(0.5 * k)), k - 1.0);
    let ct = index::<S>(S::mul(S::add(S::mul(u, inv), S::splat(1.0)), S::splat(0.5 * k)), k - 1.0);
    let kb = S::splat_i(t.bins);
    let b = S::iadd(S::imul(S::iadd(S::imul(face, kb), cs), kb), ct);
    S::select_i(S::lt(S::splat(0.0), am), b, S::splat_i(6 * t.bins * t.bins))
}

/// Patch row and column, the position `(fx, fy)` in the patch, and `|(d_x, d_z)|`.
type Located<S> = (<S as Simd>::I, <S as Simd>::I, <S as Simd>::F, <S as Simd>::F, <S as Simd>::F);

/// The patch `(r, j)` of a direction and the position `(fx, fy)` in it (`ProductWarp::patch_of`), and
/// `|(x, z)|` (the direction's `sin theta` times its length).
#[inline(always)]
fn locate<S: Simd>(t: &ProductTables, dx: S::F, dy: S::F, dz: S::F) -> Located<S> {
    let zero = S::splat(0.0);
    let one = S::splat(1.0);
    let mut u = S::mul(angle::<S>(S::sub(zero, dz), dx), S::splat(0.5 / PI));
    u = S::select(S::ge(u, one), zero, u);
    let sxz = S::sqrt(S::add(S::mul(dx, dx), S::mul(dz, dz)));
    let v = S::mul(angle::<S>(dy, sxz), S::splat(1.0 / PI));
    let cols = t.cols as f32;
    let x = S::sub(S::mul(u, S::splat(cols)), S::splat(0.5));
    let xf = S::floor(x);
    let j = index::<S>(S::select(S::lt(xf, zero), S::add(xf, S::splat(cols)), xf), cols - 1.0);
    let y = S::mul(v, S::splat((t.rows - 1) as f32));
    let r = index::<S>(y, (t.rows - 2) as f32);
    let fx = S::max(S::min(S::sub(x, xf), one), zero);
    let fy = S::max(S::min(S::sub(y, S::itof(r)), one), zero);
    (r, j, fx, fy, sxz)
}

/// Patch `(r, j)`'s corners: `(lo0, lo1)` on row `r`, `(hi0, hi1)` on row `r + 1`, along `u`.
#[inline(always)]
fn corners<S: Simd>(t: &ProductTables, r: S::I, j: S::I) -> [S::F; 4] {
    let a = S::iadd(S::imul(r, S::splat_i(t.cols + 1)), j);
    let b = S::iadd(a, S::splat_i(t.cols + 1));
    let p = t.texels.as_ptr();
    // SAFETY: r <= rows - 2 and j <= cols - 1 (clamped by `locate`, or built from in-range alias
    // slots), so both rows' columns j and j + 1 lie in the (rows x (cols + 1)) table.
    unsafe { [S::gather(p, a), S::gather(p.add(1), a), S::gather(p, b), S::gather(p.add(1), b)] }
}

/// `x / sin x` on `[0, h]`, 1 at 0 (`drjit_product.x_over_sin`).
#[inline(always)]
fn x_over_sin<S: Simd>(x: S::F, h: f32) -> S::F {
    let x2 = S::mul(x, x);
    if h <= 0.4 {
        // The next term, 127 x^8 / 604800, stays below 1.2e-7.
        let p = S::add(S::mul(x2, S::splat(31.0 / 15120.0)), S::splat(7.0 / 360.0));
        return S::add(S::mul(S::add(S::mul(x2, p), S::splat(1.0 / 6.0)), x2), S::splat(1.0));
    }
    let series = S::add(S::mul(x2, S::splat(1.0 / 6.0)), S::splat(1.0));
    S::select(S::lt(x, S::splat(1e-3)), series, S::div(x, sin_cos::<S>(x).0))
}

/// The PDF (solid angle) of the direction `d` (any length) in bin `b`.
#[inline(always)]
fn pdf_lanes<S: Simd>(t: &ProductTables, b: S::I, dx: S::F, dy: S::F, dz: S::F) -> S::F {
    located_pdf::<S>(t, &locate_in_bin::<S>(t, b, [dx, dy, dz]))
}

/// The first half of `pdf`: the patch and position of a direction and the index of its cell's density
/// in bin `b`. The batch `pdf` prefetches that entry and runs the second half ([`located_pdf`]) one block
/// later.
struct InBin<S: Simd> {
    r: S::I,
    j: S::I,
    fx: S::F,
    fy: S::F,
    sxz: S::F,
    d: [S::F; 3],
    density_at: S::I,
}

#[inline(always)]
fn locate_in_bin<S: Simd>(t: &ProductTables, b: S::I, d: [S::F; 3]) -> InBin<S> {
    let (r, j, fx, fy, sxz) = locate::<S>(t, d[0], d[1], d[2]);
    let cell = S::iadd(S::imul(idiv::<S>(r, t.cell_h), S::splat_i(t.cells_c)), idiv::<S>(j, t.cell_w));
    InBin { r, j, fx, fy, sxz, d, density_at: S::iadd(S::imul(b, S::splat_i(t.cell_slots)), cell) }
}

#[inline(always)]
fn located_pdf<S: Simd>(t: &ProductTables, l: &InBin<S>) -> S::F {
    // SAFETY: b <= 6 bins^2 and cell < cells, within the (6 bins^2 + 1) x cell_slots table.
    let density = unsafe { S::gather(t.cell_density.as_ptr(), l.density_at) };
    patch_pdf::<S>(t, density, corners::<S>(t, l.r, l.j), l.r, l.fx, l.fy, l.d, l.sxz)
}

/// The PDF at `(fx, fy)` of patch row `r` with corners `c` and the cell's density factor, for the
/// direction `d` there (`product::over_sine` times the density; `sxz = |(d_x, d_z)|`).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn patch_pdf<S: Simd>(t: &ProductTables, density: S::F, c: [S::F; 4], r: S::I, fx: S::F, fy: S::F, d: [S::F; 3], sxz: S::F) -> S::F {
    let [lo0, lo1, hi0, hi1] = c;
    let pr = t.rows - 1;
    let h = PI / pr as f32;
    let bottom = S::add(S::mul(S::sub(lo1, lo0), fx), lo0);
    let top = S::add(S::mul(S::sub(hi1, hi0), fx), hi0);
    let north = S::ieq(r, S::splat_i(0));
    let south = S::ieq(r, S::splat_i(pr - 1));
    let x = S::mul(S::splat(h), S::select(north, fy, S::sub(S::splat(1.0), fy)));
    let edge = S::mul(S::mul(S::select(north, top, bottom), S::splat(1.0 / h)), x_over_sin::<S>(x, h));
    let [dx, dy, dz] = d;
    let norm = S::sqrt(S::add(S::add(S::mul(dx, dx), S::mul(dy, dy)), S::mul(dz, dz)));
    let inner = S::div(S::mul(S::add(S::mul(S::sub(top, bottom), fy), bottom), norm), S::max(sxz, S::splat(f32::MIN_POSITIVE)));
    S::max(S::mul(density, S::select(S::or(north, south), edge, inner)), S::splat(f32::MIN_POSITIVE))
}

/// The slot an alias table gives `u` (`product::alias_pick`), `u`'s unused fraction rescaled to
/// `[0, 1)`, whether the slot kept its own entry, and the slot's index: the table's entries are
/// `stride` f32 from `base` (threshold first, the alias's bits second).
#[inline(always)]
fn pick<S: Simd>(table: &[f32], stride: i32, base: S::I, slots: i32, u: S::F) -> (S::I, S::F, S::M, S::I) {
    let x = S::mul(u, S::splat(slots as f32));
    let k = index::<S>(x, (slots - 1) as f32);
    let rest = S::sub(x, S::itof(k));
    let at = S::imul(S::iadd(base, k), S::splat_i(stride));
    // SAFETY: base is a multiple of `slots` below the table's entries and k < slots.
    let (qk, ak) = unsafe { (S::gather(table.as_ptr(), at), S::gather_i(table.as_ptr().add(1) as *const i32, at)) };
    let keep = S::lt(rest, qk);
    let num = S::sub(rest, S::select(keep, S::splat(0.0), qk));
    let den = S::select(keep, qk, S::sub(S::splat(1.0), qk));
    let f = S::max(S::min(S::div(num, den), S::splat(ONE_BELOW_1_F32)), S::splat(0.0));
    (S::select_i(keep, k, ak), f, keep, at)
}

/// Inverse CDF of the density proportional to `a (1 - x) + b x` (`product::sample_linear`).
#[inline(always)]
fn sample_linear<S: Simd>(a: S::F, b: S::F, u: S::F) -> S::F {
    let disc = S::max(S::add(S::mul(a, a), S::mul(u, S::sub(S::mul(b, b), S::mul(a, a)))), S::splat(0.0));
    let den = S::add(a, S::sqrt(disc));
    let x = S::max(S::min(S::div(S::mul(u, S::add(a, b)), den), S::splat(1.0)), S::splat(0.0));
    S::select(S::lt(S::splat(0.0), den), x, u)
}

/// The map-frame direction at `(fx, fy)` of patch `(r, j)`.
#[inline(always)]
fn patch_point<S: Simd>(t: &ProductTables, r: S::I, j: S::I, fx: S::F, fy: S::F) -> (S::F, S::F, S::F) {
    let mut u = S::mul(S::add(S::add(S::itof(j), S::splat(0.5)), fx), S::splat(1.0 / t.cols as f32));
    u = S::select(S::ge(u, S::splat(1.0)), S::sub(u, S::splat(1.0)), u);
    let v = S::mul(S::add(S::itof(r), fy), S::splat(1.0 / (t.rows - 1) as f32));
    let (st, ct) = sin_cos::<S>(S::mul(v, S::splat(PI)));
    let (sp, cp) = sin_cos::<S>(S::mul(u, S::splat(2.0 * PI)));
    (S::mul(sp, st), ct, S::sub(S::splat(0.0), S::mul(cp, st)))
}

/// The first part of a block of samples: its normals' bins and its `u` (clamped into `[0, 1)`), with
/// the cell packets it will pick requested (their address needs only the bin and `u_x`), and whether
/// the normals are finite in f32. The batch runs it one block ahead of [`sample_finish`], so that the
/// packets (a cache miss in the tables of hundreds of bins) arrive while the block before is finished.
struct SampleStart<S: Simd> {
    b: S::I,
    ux: S::F,
    uy: S::F,
    fine: bool,
}

#[inline(always)]
fn sample_start<S: Simd>(t: &ProductTables, n: &[f64], u: &[f64]) -> SampleStart<S> {
    let (nx, ny, nz) = S::load_xyz(n);
    let b = bin_of::<S>(t, nx, ny, nz);
    let (zero, top) = (S::splat(0.0), S::splat(ONE_BELOW_1_F32));
    let (ux, uy) = S::load_xy(u);
    let (ux, uy) = (S::max(S::min(ux, top), zero), S::max(S::min(uy, top), zero));
    let k = index::<S>(S::mul(ux, S::splat(t.cell_slots as f32)), (t.cell_slots - 1) as f32);
    let at = S::imul(S::iadd(S::imul(b, S::splat_i(t.cell_slots)), k), S::splat_i(4));
    let mut idx = [0i32; 16];
    S::store_i(at, &mut idx);
    for &i in &idx[..S::W] {
        // SAFETY: an in-bounds packet (b and k are clamped); prefetches do not fault anyway.
        unsafe { S::prefetch(t.cell_packets.as_ptr().add(i as usize)) };
    }
    SampleStart { b, ux, uy, fine: S::bits(finite::<S>(nx, ny, nz)) == (1u32 << S::W) - 1 }
}

/// `S::W` samples: normals `n` and `u` (interleaved f64 rows) into directions and PDFs; false if some
/// normal is not finite in f32.
#[inline(always)]
fn sample_block<S: Simd>(t: &ProductTables, n: &[f64], u: &[f64], dirs: &mut [f64], pdf: &mut [f64]) -> bool {
    let start = sample_start::<S>(t, n, u);
    sample_finish::<S>(t, &start, dirs, pdf);
    start.fine
}

/// The rest of a block of samples ([`sample_start`]): cell, patch, point, direction and PDF.
#[inline(always)]
fn sample_finish<S: Simd>(t: &ProductTables, start: &SampleStart<S>, dirs: &mut [f64], pdf: &mut [f64]) {
    let w = S::W;
    let SampleStart { b, ux, uy, .. } = *start;
    let (cell, ux, keep, at) = pick::<S>(&t.cell_packets, 4, S::imul(b, S::splat_i(t.cell_slots)), t.cell_slots, ux);
    // SAFETY: `at` is the picked packet's first f32, and a packet has four.
    let density = unsafe { S::select(keep, S::gather(t.cell_packets.as_ptr().add(2), at), S::gather(t.cell_packets.as_ptr().add(3), at)) };
    let (slot, uy, _, _) = pick::<S>(&t.patches, 2, S::imul(cell, S::splat_i(t.patch_slots)), t.patch_slots, uy);
    let (cr, sr) = (idiv::<S>(cell, t.cells_c), idiv::<S>(slot, t.cell_w));
    let cc = S::iadd(cell, S::imul(cr, S::splat_i(-t.cells_c)));
    let sc = S::iadd(slot, S::imul(sr, S::splat_i(-t.cell_w)));
    let r = S::iadd(S::imul(cr, S::splat_i(t.cell_h)), sr);
    let j = S::iadd(S::imul(cc, S::splat_i(t.cell_w)), sc);
    let c = corners::<S>(t, r, j);
    let [lo0, lo1, hi0, hi1] = c;
    let fx = sample_linear::<S>(S::add(lo0, hi0), S::add(lo1, hi1), ux);
    let bottom = S::add(S::mul(S::sub(lo1, lo0), fx), lo0);
    let topv = S::add(S::mul(S::sub(hi1, hi0), fx), hi0);
    let fy = sample_linear::<S>(bottom, topv, uy);
    let (mut dx, mut dy, mut dz) = patch_point::<S>(t, r, j, fx, fy);
    let (mut r2, mut j2, mut fx2, mut fy2, mut sxz) = locate::<S>(t, dx, dy, dz);
    let mut home = S::and(S::ieq(r2, r), S::ieq(j2, j));
    if S::bits(home) != (1u32 << w) - 1 {
        // Rounding put the point on a neighbouring patch (whose cell may have another density): move
        // it EDGE_GUARD inside its own, and locate it again.
        let g = EDGE_GUARD as f32;
        let (gx, gy, gz) = patch_point::<S>(
            t,
            r,
            j,
            S::max(S::min(fx, S::splat(1.0 - g)), S::splat(g)),
            S::max(S::min(fy, S::splat(1.0 - g)), S::splat(g)),
        );
        (dx, dy, dz) = (S::select(home, dx, gx), S::select(home, dy, gy), S::select(home, dz, gz));
        (r2, j2, fx2, fy2, sxz) = locate::<S>(t, dx, dy, dz);
        home = S::and(S::ieq(r2, r), S::ieq(j2, j));
    }
    // Where the direction lies in the sampled patch, `pdf` would read this density and these corners:
    // evaluate with them at the located position, bit for bit `pdf`'s value. Elsewhere (even the
    // guarded point rounded off), `pdf` itself.
    let mut p = patch_pdf::<S>(t, density, c, r, fx2, fy2, [dx, dy, dz], sxz);
    if S::bits(home) != (1u32 << w) - 1 {
        p = S::select(home, p, pdf_lanes::<S>(t, b, dx, dy, dz));
    }
    S::store_f64(p, pdf);
    S::store_xyz(dx, dy, dz, dirs);
}

/// `S::W` PDFs: normals `n` and directions `d` (interleaved f64 rows, any non-zero length); false if
/// some row is not finite in f32 (or a direction is zero there).
#[inline(always)]
fn pdf_block<S: Simd>(t: &ProductTables, n: &[f64], d: &[f64], out: &mut [f64]) -> bool {
    let (l, fine) = pdf_start::<S>(t, n, d);
    S::store_f64(located_pdf::<S>(t, &l), out);
    fine
}

/// Lanes whose three values are finite (in f32: huge f64 values are not).
#[inline(always)]
fn finite<S: Simd>(x: S::F, y: S::F, z: S::F) -> S::M {
    let inf = S::splat(f32::INFINITY);
    S::and(S::and(S::lt(S::abs(x), inf), S::lt(S::abs(y), inf)), S::lt(S::abs(z), inf))
}

#[inline(always)]
fn sample_chunk_with<S: Simd>(t: &ProductTables, n: &[f64], u: &[f64], dirs: &mut [f64], pdf: &mut [f64]) -> bool {
    let m = pdf.len();
    let full = m - m % S::W;
    let mut fine = true;
    if full > 0 {
        // Software pipelining, as in `pdf`: block k+1 is started (its packets requested) before block k
        // is finished.
        let mut ahead = sample_start::<S>(t, &n[..3 * S::W], &u[..2 * S::W]);
        for k in (0..full).step_by(S::W) {
            let e = k + S::W;
            let next = if e < full { Some(sample_start::<S>(t, &n[3 * e..3 * (e + S::W)], &u[2 * e..2 * (e + S::W)])) } else { None };
            sample_finish::<S>(t, &ahead, &mut dirs[3 * k..3 * e], &mut pdf[k..e]);
            fine &= ahead.fine;
            match next {
                Some(x) => ahead = x,
                None => break,
            }
        }
    }
    for k in full..m {
        fine &= sample_block::<Scalar>(t, &n[3 * k..3 * k + 3], &u[2 * k..2 * k + 2], &mut dirs[3 * k..3 * k + 3], &mut pdf[k..k + 1]);
    }
    fine
}

/// [`locate_in_bin`] for one block of rows, with the density's line prefetched, and whether the rows are
/// fine (finite in f32, directions non-zero there).
#[inline(always)]
fn pdf_start<S: Simd>(t: &ProductTables, n: &[f64], d: &[f64]) -> (InBin<S>, bool) {
    let (nx, ny, nz) = S::load_xyz(n);
    let b = bin_of::<S>(t, nx, ny, nz);
    let (dx, dy, dz) = S::load_xyz(d);
    let l = locate_in_bin::<S>(t, b, [dx, dy, dz]);
    let mut idx = [0i32; 16];
    S::store_i(l.density_at, &mut idx);
    for &i in &idx[..S::W] {
        // SAFETY: an in-bounds entry (b and the cell are clamped); prefetches do not fault anyway.
        // (Prefetching the corners' texel lines too was measured: no gain, the table is small.)
        unsafe { S::prefetch(t.cell_density.as_ptr().add(i as usize)) };
    }
    let d2 = S::add(S::add(S::mul(dx, dx), S::mul(dy, dy)), S::mul(dz, dz));
    let ok = S::and(finite::<S>(nx, ny, nz), S::and(S::lt(S::splat(0.0), d2), S::lt(d2, S::splat(f32::INFINITY))));
    (l, S::bits(ok) == (1u32 << S::W) - 1)
}

#[inline(always)]
fn pdf_chunk_with<S: Simd>(t: &ProductTables, n: &[f64], d: &[f64], out: &mut [f64]) -> bool {
    let m = out.len();
    let full = m - m % S::W;
    let mut fine = true;
    if full > 0 {
        // Software pipelining: block k+1 is located (and its table lines requested) before block k
        // is finished.
        let mut ahead = pdf_start::<S>(t, &n[..3 * S::W], &d[..3 * S::W]);
        for k in (0..full).step_by(S::W) {
            let e = k + S::W;
            let next = if e < full { Some(pdf_start::<S>(t, &n[3 * e..3 * (e + S::W)], &d[3 * e..3 * (e + S::W)])) } else { None };
            S::store_f64(located_pdf::<S>(t, &ahead.0), &mut out[k..e]);
            fine &= ahead.1;
            match next {
                Some(x) => ahead = x,
                None => break,
            }
        }
    }
    for k in full..m {
        fine &= pdf_block::<Scalar>(t, &n[3 * k..3 * k + 3], &d[3 * k..3 * k + 3], &mut out[k..k + 1]);
    }
    fine
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn sample_chunk_avx2(t: &ProductTables, n: &[f64], u: &[f64], dirs: &mut [f64], pdf: &mut [f64]) -> bool {
    sample_chunk_with::<Avx2>(t, n, u, dirs, pdf)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2")]
fn sample_chunk_avx512(t: &ProductTables, n: &[f64], u: &[f64], dirs: &mut [f64], pdf: &mut [f64]) -> bool {
    sample_chunk_with::<Avx512>(t, n, u, dirs, pdf)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn pdf_chunk_avx2(t: &ProductTables, n: &[f64], d: &[f64], out: &mut [f64]) -> bool {
    pdf_chunk_with::<Avx2>(t, n, d, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2")]
fn pdf_chunk_avx512(t: &ProductTables, n: &[f64], d: &[f64], out: &mut [f64]) -> bool {
    pdf_chunk_with::<Avx512>(t, n, d, out)
}

/// `sample` for rows of normals `n` (`m x 3`, map frame, any length, zero for none) and `u` (`m x 2`,
/// in `[0, 1)`) into `dirs` (`m x 3`) and `pdf` (`m`), on the calling thread, with the path `isa`
/// (the portable one where the CPU lacks it). False if some normal is not finite in f32 (non-finite,
/// or beyond f32's range): those rows' outputs are then meaningless (but every table read stays in
/// bounds whatever the input).
pub fn sample_chunk(w: &ProductWarp, isa: Isa, n: &[f64], u: &[f64], dirs: &mut [f64], pdf: &mut [f64]) -> bool {
    assert!(n.len() == 3 * pdf.len() && u.len() == 2 * pdf.len() && dirs.len() == 3 * pdf.len(), "sample_chunk: mismatched lengths");
    let t = w.kernel_tables();
    match isa {
        // SAFETY (both): the CPU has the features the functions are compiled for.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 if isa.available() => unsafe { sample_chunk_avx512(t, n, u, dirs, pdf) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 if isa.available() => unsafe { sample_chunk_avx2(t, n, u, dirs, pdf) },
        _ => sample_chunk_with::<Portable>(t, n, u, dirs, pdf),
    }
}

/// `pdf` for rows of normals `n` and directions `d` (`m x 3` each, any length) into `out`, on the
/// calling thread, with the path `isa`. False if some normal or direction is not finite in f32, or a
/// direction is zero there: those rows' outputs are then meaningless (table reads stay in bounds).
pub fn pdf_chunk(w: &ProductWarp, isa: Isa, n: &[f64], d: &[f64], out: &mut [f64]) -> bool {
    assert!(n.len() == 3 * out.len() && d.len() == 3 * out.len(), "pdf_chunk: mismatched lengths");
    let t = w.kernel_tables();
    match isa {
        // SAFETY (both): the CPU has the features the functions are compiled for.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 if isa.available() => unsafe { pdf_chunk_avx512(t, n, d, out) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 if isa.available() => unsafe { pdf_chunk_avx2(t, n, d, out) },
        _ => pdf_chunk_with::<Portable>(t, n, d, out),
    }
}

/// [`sample_chunk`] over all cores; false if some chunk was.
pub fn sample_batch(w: &ProductWarp, isa: Isa, n: &[f64], u: &[f64], dirs: &mut [f64], pdf: &mut [f64]) -> bool {
    w.kernel_tables();
    dirs.par_chunks_mut(3 * BATCH_CHUNK)
        .zip(pdf.par_chunks_mut(BATCH_CHUNK))
        .zip(n.par_chunks(3 * BATCH_CHUNK).zip(u.par_chunks(2 * BATCH_CHUNK)))
        .map(|((d, p), (n, u))| sample_chunk(w, isa, n, u, d, p))
        .reduce(|| true, |a, b| a && b)
}

/// [`pdf_chunk`] over all cores; false if some chunk was.
pub fn pdf_batch(w: &ProductWarp, isa: Isa, n: &[f64], d: &[f64], out: &mut [f64]) -> bool {
    w.kernel_tables();
    out.par_chunks_mut(BATCH_CHUNK)
        .zip(n.par_chunks(3 * BATCH_CHUNK).zip(d.par_chunks(3 * BATCH_CHUNK)))
        .map(|(o, (n, d))| pdf_chunk(w, isa, n, d, o))
        .reduce(|| true, |a, b| a && b)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::product::bin_of as bin_of_reference;
    use rand::{Rng, SeedableRng};

    /// A sky gradient with a small sun (a few texels), 64 x 128.
    fn sun_warp(compensation: f64) -> ProductWarp {
        let (h, w) = (64, 128);
        let mut lum = vec![0.0; h * w];
        for i in 0..h {
            for j in 0..w {
                let sky = 0.2 + (1.0 - i as f64 / h as f64);
                let sun = if (18..20).contains(&i) && (30..33).contains(&j) { 4000.0 } else { 0.0 };
                lum[i * w + j] = if i < h / 2 { sky + sun } else { 0.05 };
            }
        }
        ProductWarp::new(&lum, h, w, 5, 16, 1e-4, compensation).unwrap()
    }

    fn unit(v: [f64; 3]) -> [f64; 3] {
        let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        [v[0] / l, v[1] / l, v[2] / l]
    }

    /// Normals: random unit, zero ("no normal"), axes and cube-map diagonals (bin edges).
    fn normals(m: usize, rng: &mut impl Rng) -> Vec<f64> {
        let mut n = Vec::with_capacity(3 * m);
        for k in 0..m {
            let v = match k % 16 {
                0 => [0.0, 0.0, 0.0],
                1 => [0.0, 1.0, 0.0],
                2 => [-1.0, 0.0, 0.0],
                3 => unit([1.0, 1.0, -1.0]),
                _ => unit([rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0)]),
            };
            n.extend_from_slice(&v);
        }
        n
    }

    fn samples(m: usize, rng: &mut impl Rng) -> Vec<f64> {
        let top = 1.0 - f64::EPSILON / 2.0;
        (0..2 * m).map(|k| match k % 37 { 0 => 0.0, 1 => top, _ => rng.gen::<f64>() }).collect()
    }

    fn paths() -> Vec<Isa> {
        Isa::ALL.into_iter().filter(|i| i.available()).collect()
    }

    #[test]
    fn paths_agree_bit_for_bit() {
        let w = sun_warp(0.2);
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let m = 4099;
        let (n, u) = (normals(m, &mut rng), samples(m, &mut rng));
        let (mut d0, mut p0) = (vec![0.0; 3 * m], vec![0.0; m]);
        sample_chunk(&w, Isa::Portable, &n, &u, &mut d0, &mut p0);
        let mut q0 = vec![0.0; m];
        pdf_chunk(&w, Isa::Portable, &n, &d0, &mut q0);
        for isa in paths() {
            let (mut d, mut p) = (vec![0.0; 3 * m], vec![0.0; m]);
            sample_chunk(&w, isa, &n, &u, &mut d, &mut p);
            assert!(d.iter().zip(&d0).all(|(a, b)| a.to_bits() == b.to_bits()), "{isa:?}: directions differ");
            assert!(p.iter().zip(&p0).all(|(a, b)| a.to_bits() == b.to_bits()), "{isa:?}: pdfs differ");
            let mut q = vec![0.0; m];
            pdf_chunk(&w, isa, &n, &d, &mut q);
            assert!(q.iter().zip(&q0).all(|(a, b)| a.to_bits() == b.to_bits()), "{isa:?}: pdf differs");
        }
        // One lane (the remainder path, and the plain-Rust lane of CPUs without SSE) on every row.
        for k in 0..m {
            let (mut d, mut p) = ([0.0; 3], [0.0; 1]);
            assert!(sample_block::<Scalar>(w.kernel_tables(), &n[3 * k..3 * k + 3], &u[2 * k..2 * k + 2], &mut d, &mut p));
            assert_eq!(p[0].to_bits(), p0[k].to_bits(), "row {k}");
            let (mut e, mut q) = ([0.0; 3], [0.0; 1]);
            assert!(sample_block::<super::super::simd::Plain>(w.kernel_tables(), &n[3 * k..3 * k + 3], &u[2 * k..2 * k + 2], &mut e, &mut q));
            assert!(q[0].to_bits() == p0[k].to_bits() && e == d, "row {k} (plain lane)");
            let mut r = [0.0; 1];
            pdf_block::<super::super::simd::Plain>(w.kernel_tables(), &n[3 * k..3 * k + 3], &d, &mut r);
            assert_eq!(r[0].to_bits(), q0[k].to_bits(), "row {k} (plain lane pdf)");
        }
    }

    /// A sample's PDF is the kernel's `pdf` of its direction exactly; the kernel's `pdf` is the f64
    /// reference's to f32 rounding wherever both locate the same patch and bin, and they locate
    /// differently for a tiny share of directions only; sampled patches are the reference sampler's
    /// for all but a tiny share of `u`.
    #[test]
    fn kernels_match_the_f64_reference() {
        for compensation in [0.0, 0.2] {
            let w = sun_warp(compensation);
            let mut rng = rand::rngs::StdRng::seed_from_u64(2);
            let m = 200_000;
            let (n, u) = (normals(m, &mut rng), samples(m, &mut rng));
            let (mut d, mut p) = (vec![0.0; 3 * m], vec![0.0; m]);
            sample_chunk(&w, Isa::best(), &n, &u, &mut d, &mut p);
            let mut q = vec![0.0; m];
            pdf_chunk(&w, Isa::best(), &n, &d, &mut q);
            assert!(p.iter().zip(&q).all(|(a, b)| a.to_bits() == b.to_bits()), "sample pdf != pdf(direction)");
            let (mut other_patch, mut worst) = (0usize, 0.0f64);
            for k in 0..m {
                let nk = [n[3 * k], n[3 * k + 1], n[3 * k + 2]];
                let dk = [d[3 * k], d[3 * k + 1], d[3 * k + 2]];
                let norm = (dk[0] * dk[0] + dk[1] * dk[1] + dk[2] * dk[2]).sqrt();
                assert!((norm - 1.0).abs() < 1e-6 && p[k] > 0.0 && p[k].is_finite(), "row {k}: |d| {norm}, pdf {}", p[k]);
                let (ds, _) = w.sample(nk, [u[2 * k], u[2 * k + 1]]);
                let (a, b) = (w.patch_of(unit(dk)), w.patch_of(ds));
                other_patch += ((a.0, a.1) != (b.0, b.1)) as usize;
                let reference = w.pdf(nk, unit(dk));
                worst = worst.max((p[k] / reference - 1.0).abs());
            }
            eprintln!("compensation {compensation}: {other_patch} of {m} samples in another patch than the f64 sampler's; worst pdf ratio error {worst:e}");
            assert!((other_patch as f64) < 1e-3 * m as f64, "{other_patch}");
            // Directions anywhere: the pdf against the reference, where both agree on patch and bin.
            // f32 places a direction to about 3e-7 rad, and where the bilinear radiance is steep (a
            // sun's rim) that alone moves the PDF: the kernel's value must lie within the reference's
            // range over 1e-6 rad around the direction, widened by 2e-5 relative.
            let mut dirs = Vec::with_capacity(3 * m);
            for _ in 0..m {
                dirs.extend_from_slice(&unit([rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0)]));
            }
            pdf_chunk(&w, Isa::best(), &n, &dirs, &mut q);
            let (mut elsewhere, mut worst, mut steep) = (0usize, 0.0f64, 0usize);
            for k in 0..m {
                let nk = [n[3 * k], n[3 * k + 1], n[3 * k + 2]];
                let dk = [dirs[3 * k], dirs[3 * k + 1], dirs[3 * k + 2]];
                let (_, _, fx, fy) = w.patch_of(dk);
                let near_edge = [fx, fy].iter().any(|f| f.min(1.0 - f) < 1e-4);
                let bins = w.bins();
                let b32 = bin_of_reference([nk[0] as f32 as f64, nk[1] as f32 as f64, nk[2] as f32 as f64], bins);
                if near_edge || b32 != bin_of_reference(nk, bins) {
                    elsewhere += 1;
                    continue;
                }
                let reference = w.pdf(nk, dk);
                let (mut lo, mut hi) = (reference, reference);
                for (a, b) in [(0, 1), (1, 2), (2, 0)] {
                    for s in [-1e-6, 1e-6] {
                        let mut e = dk;
                        e[a] += s * dk[b];
                        e[b] -= s * dk[a];
                        let v = w.pdf(nk, unit(e));
                        (lo, hi) = (lo.min(v), hi.max(v));
                    }
                }
                let (lo, hi) = (lo * (1.0 - 2e-5), hi * (1.0 + 2e-5));
                assert!((lo..=hi).contains(&q[k]), "direction {dk:?}: kernel {} outside the reference's [{lo}, {hi}]", q[k]);
                steep += (hi / lo > 1.0 + 1e-4) as usize;
                worst = worst.max((q[k] / reference - 1.0).abs());
            }
            eprintln!("pdf at random directions: worst ratio error {worst:e} ({steep} steep), {elsewhere} of {m} near a patch or bin edge");
            assert!((elsewhere as f64) < 1e-3 * m as f64);
        }
    }

    /// The bins of the kernel are the reference's (away from cube-map edges), zero normals included.
    #[test]
    fn bins_match_the_reference() {
        let w = sun_warp(0.0);
        let t = w.kernel_tables();
        let mut rng = rand::rngs::StdRng::seed_from_u64(4);
        let mut differ = 0;
        let m = 100_000;
        for _ in 0..m / 8 {
            let n: Vec<[f64; 3]> = (0..8).map(|_| unit([rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0)])).collect();
            let col = |a: usize| std::array::from_fn::<f32, 8, _>(|l| n[l][a] as f32);
            let b = bin_of::<Portable>(t, col(0), col(1), col(2));
            for l in 0..8 {
                differ += (b[l] as usize != bin_of_reference(n[l], w.bins())) as usize;
            }
        }
        assert!(differ < m / 10_000, "{differ}");
        let zero = bin_of::<Portable>(t, [0.0; 8], [0.0; 8], [-0.0; 8]);
        assert!(zero.iter().all(|&b| b as usize == 6 * w.bins() * w.bins()));
    }
}

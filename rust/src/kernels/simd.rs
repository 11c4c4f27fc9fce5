//! The handful of lane operations the kernels are written in, for four lane sets: one lane (single
//! samples), eight portable lanes (plain Rust, which any CPU runs and the compiler may vectorise),
//! AVX2 (eight f32 lanes, hardware gathers) and AVX-512 (sixteen).
//!
//! Every operation is one IEEE-754 operation with round-to-nearest (no fused multiply-add, no
//! approximate reciprocal), so a kernel gives bit for bit the same answer with every lane set. The
//! AVX2 and AVX-512 sets may only be used inside functions compiled for those features, after the CPU
//! has been checked (see `super::Isa`).

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Lanes of `f32` (`F`), `i32` (`I`) and their comparison masks (`M`).
///
/// # Safety
/// `gather` reads `base[idx[l]]` without bounds checks: callers guarantee every index is in bounds.
/// The x86 implementations must only run on CPUs with their features.
pub(crate) trait Simd {
    const W: usize;
    type F: Copy;
    type I: Copy;
    type M: Copy;
    fn splat(x: f32) -> Self::F;
    fn splat_i(x: i32) -> Self::I;
    /// The first `W` values of `a`.
    fn load(a: &[f32]) -> Self::F;
    fn store(v: Self::F, a: &mut [f32]);
    fn store_i(v: Self::I, a: &mut [i32]);
    fn add(a: Self::F, b: Self::F) -> Self::F;
    fn sub(a: Self::F, b: Self::F) -> Self::F;
    fn mul(a: Self::F, b: Self::F) -> Self::F;
    fn div(a: Self::F, b: Self::F) -> Self::F;
    fn min(a: Self::F, b: Self::F) -> Self::F;
    fn max(a: Self::F, b: Self::F) -> Self::F;
    fn sqrt(a: Self::F) -> Self::F;
    fn abs(a: Self::F) -> Self::F;
    fn ge(a: Self::F, b: Self::F) -> Self::M;
    fn lt(a: Self::F, b: Self::F) -> Self::M;
    fn and(a: Self::M, b: Self::M) -> Self::M;
    fn or(a: Self::M, b: Self::M) -> Self::M;
    /// `m ? a : b` per lane.
    fn select(m: Self::M, a: Self::F, b: Self::F) -> Self::F;
    /// Bit `l` set where lane `l` of `m` is.
    fn bits(m: Self::M) -> u32;
    fn iadd(a: Self::I, b: Self::I) -> Self::I;
    fn imul(a: Self::I, b: Self::I) -> Self::I;
    /// `m ? a : b` per lane.
    fn select_i(m: Self::M, a: Self::I, b: Self::I) -> Self::I;
    /// Exact conversion (the values used are below `2^24`).
    fn itof(a: Self::I) -> Self::F;
    fn shl(a: Self::I, k: u32) -> Self::I;
    /// 1 where `m` is set, else 0.
    fn one_where(m: Self::M) -> Self::I;
    fn ieq(a: Self::I, b: Self::I) -> Self::M;
    /// Truncation towards zero (floor for the non-negative values it is used on).
    fn trunc(a: Self::F) -> Self::I;
    /// # Safety
    /// Every `idx[l]` must be in bounds of `base`.
    unsafe fn gather(base: *const f32, idx: Self::I) -> Self::F;
    /// # Safety
    /// Every `idx[l]` must be in bounds of `base`.
    unsafe fn gather_i(base: *const i32, idx: Self::I) -> Self::I;
    /// `floor` for `|a| < 2^31`, from truncation (one definition for every lane set, so that all agree).
    #[inline(always)]
    fn floor(a: Self::F) -> Self::F {
        let t = Self::itof(Self::trunc(a));
        Self::select(Self::lt(a, t), Self::sub(t, Self::splat(1.0)), t)
    }
    /// The `3 W` interleaved f64 values `x0 y0 z0 x1 ...` as three lane vectors of f32 (each rounded to
    /// nearest, as `as f32` does).
    #[inline(always)]
    fn load_xyz(v: &[f64]) -> (Self::F, Self::F, Self::F) {
        let (mut x, mut y, mut z) = ([0f32; 16], [0f32; 16], [0f32; 16]);
        for l in 0..Self::W {
            (x[l], y[l], z[l]) = (v[3 * l] as f32, v[3 * l + 1] as f32, v[3 * l + 2] as f32);
        }
        (Self::load(&x), Self::load(&y), Self::load(&z))
    }
    /// The `2 W` interleaved f64 values `x0 y0 x1 y1 ...` as two lane vectors of f32.
    #[inline(always)]
    fn load_xy(v: &[f64]) -> (Self::F, Self::F) {
        let (mut x, mut y) = ([0f32; 16], [0f32; 16]);
        for l in 0..Self::W {
            (x[l], y[l]) = (v[2 * l] as f32, v[2 * l + 1] as f32);
        }
        (Self::load(&x), Self::load(&y))
    }
    /// Three lane vectors widened to f64 and interleaved (`x0 y0 z0 x1 ...`) into `out[..3 W]`.
    #[inline(always)]
    fn store_xyz(x: Self::F, y: Self::F, z: Self::F, out: &mut [f64]) {
        let (mut a, mut b, mut c) = ([0f32; 16], [0f32; 16], [0f32; 16]);
        Self::store(x, &mut a);
        Self::store(y, &mut b);
        Self::store(z, &mut c);
        for l in 0..Self::W {
            out[3 * l..3 * l + 3].copy_from_slice(&[a[l] as f64, b[l] as f64, c[l] as f64]);
        }
    }
    /// The lanes of `v` widened to f64 into `out[..W]`.
    #[inline(always)]
    fn store_f64(v: Self::F, out: &mut [f64]) {
        let mut a = [0f32; 16];
        Self::store(v, &mut a);
        for l in 0..Self::W {
            out[l] = a[l] as f64;
        }
    }
    /// A hint to fetch the cache line at `p` (no effect where there is no such instruction).
    /// # Safety
    /// None beyond `p` being computed without overflow; prefetches do not fault.
    #[inline(always)]
    unsafe fn prefetch(_p: *const f32) {}
}

/// One lane: the batch calls' remainders and the product warp's single rows (the tree's single
/// samples have their own integer walk, `tree::sample_one`). On x86-64 it lives in the low lane of an
/// SSE register, with SSE's compare masks and logic selects: written with `bool`s and `f32`s, LLVM turns the walk's
/// selects into branches (even through `std::hint::select_unpredictable`, even arithmetic ones), and
/// each level's coin flip then costs a misprediction half the time (measured: 190 against 105 ns).
#[cfg(target_arch = "x86_64")]
pub(crate) struct Scalar;

#[cfg(target_arch = "x86_64")]
impl Simd for Scalar {
    const W: usize = 1;
    type F = __m128;
    type I = i32;
    type M = __m128;
    #[inline(always)]
    fn splat(x: f32) -> __m128 {
        unsafe { _mm_set_ss(x) }
    }
    #[inline(always)]
    fn splat_i(x: i32) -> i32 {
        x
    }
    #[inline(always)]
    fn load(a: &[f32]) -> __m128 {
        unsafe { _mm_set_ss(a[0]) }
    }
    #[inline(always)]
    fn store(v: __m128, a: &mut [f32]) {
        a[0] = unsafe { _mm_cvtss_f32(v) };
    }
    #[inline(always)]
    fn store_i(v: i32, a: &mut [i32]) {
        a[0] = v;
    }
    #[inline(always)]
    fn add(a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_add_ss(a, b) }
    }
    #[inline(always)]
    fn sub(a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_sub_ss(a, b) }
    }
    #[inline(always)]
    fn mul(a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_mul_ss(a, b) }
    }
    #[inline(always)]
    fn div(a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_div_ss(a, b) }
    }
    #[inline(always)]
    fn min(a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_min_ss(a, b) }
    }
    #[inline(always)]
    fn max(a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_max_ss(a, b) }
    }
    #[inline(always)]
    fn sqrt(a: __m128) -> __m128 {
        unsafe { _mm_sqrt_ss(a) }
    }
    #[inline(always)]
    fn abs(a: __m128) -> __m128 {
        unsafe { _mm_and_ps(a, _mm_castsi128_ps(_mm_set1_epi32(i32::MAX))) }
    }
    #[inline(always)]
    fn ge(a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_cmpge_ss(a, b) }
    }
    #[inline(always)]
    fn lt(a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_cmplt_ss(a, b) }
    }
    #[inline(always)]
    fn and(a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_and_ps(a, b) }
    }
    #[inline(always)]
    fn select(m: __m128, a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_or_ps(_mm_and_ps(m, a), _mm_andnot_ps(m, b)) }
    }
    #[inline(always)]
    fn bits(m: __m128) -> u32 {
        unsafe { (_mm_movemask_ps(m) & 1) as u32 }
    }
    #[inline(always)]
    fn iadd(a: i32, b: i32) -> i32 {
        a.wrapping_add(b)
    }
    #[inline(always)]
    fn shl(a: i32, k: u32) -> i32 {
        a << k
    }
    #[inline(always)]
    fn one_where(m: __m128) -> i32 {
        unsafe { _mm_movemask_ps(m) & 1 }
    }
    #[inline(always)]
    fn ieq(a: i32, b: i32) -> __m128 {
        // An all-ones or all-zeros low lane, from the integer comparison.
        unsafe { _mm_castsi128_ps(_mm_set1_epi32(-((a == b) as i32))) }
    }
    #[inline(always)]
    fn trunc(a: __m128) -> i32 {
        unsafe { _mm_cvttss_si32(a) }
    }
    #[inline(always)]
    fn or(a: __m128, b: __m128) -> __m128 {
        unsafe { _mm_or_ps(a, b) }
    }
    #[inline(always)]
    fn imul(a: i32, b: i32) -> i32 {
        a.wrapping_mul(b)
    }
    #[inline(always)]
    fn select_i(m: __m128, a: i32, b: i32) -> i32 {
        std::hint::select_unpredictable(Self::bits(m) == 1, a, b)
    }
    #[inline(always)]
    fn itof(a: i32) -> __m128 {
        unsafe { _mm_cvtsi32_ss(_mm_setzero_ps(), a) }
    }
    #[inline(always)]
    unsafe fn gather_i(base: *const i32, idx: i32) -> i32 {
        *base.add(idx as usize)
    }
    #[inline(always)]
    unsafe fn gather(base: *const f32, idx: i32) -> __m128 {
        _mm_set_ss(*base.add(idx as usize))
    }
    #[inline(always)]
    unsafe fn prefetch(p: *const f32) {
        _mm_prefetch::<_MM_HINT_T0>(p as *const i8);
    }
}

/// One lane in plain Rust: the one-lane calls where there is no SSE (compiled, and tested
/// against the SSE lane, everywhere). Selects are integer conditional moves (with `f32` selects LLVM
/// emits a branch on each level's coin flip).
#[cfg_attr(target_arch = "x86_64", allow(dead_code))]
pub(crate) struct Plain;

#[cfg(not(target_arch = "x86_64"))]
pub(crate) type Scalar = Plain;

impl Simd for Plain {
    const W: usize = 1;
    type F = f32;
    type I = i32;
    type M = bool;
    #[inline(always)]
    fn splat(x: f32) -> f32 {
        x
    }
    #[inline(always)]
    fn splat_i(x: i32) -> i32 {
        x
    }
    #[inline(always)]
    fn load(a: &[f32]) -> f32 {
        a[0]
    }
    #[inline(always)]
    fn store(v: f32, a: &mut [f32]) {
        a[0] = v;
    }
    #[inline(always)]
    fn store_i(v: i32, a: &mut [i32]) {
        a[0] = v;
    }
    #[inline(always)]
    fn add(a: f32, b: f32) -> f32 {
        a + b
    }
    #[inline(always)]
    fn sub(a: f32, b: f32) -> f32 {
        a - b
    }
    #[inline(always)]
    fn mul(a: f32, b: f32) -> f32 {
        a * b
    }
    #[inline(always)]
    fn div(a: f32, b: f32) -> f32 {
        a / b
    }
    #[inline(always)]
    fn min(a: f32, b: f32) -> f32 {
        // `a < b ? a : b`, as minps computes it (f32::min differs only for NaN, which never reaches it).
        if a < b { a } else { b }
    }
    #[inline(always)]
    fn max(a: f32, b: f32) -> f32 {
        if a > b { a } else { b }
    }
    #[inline(always)]
    fn sqrt(a: f32) -> f32 {
        a.sqrt()
    }
    #[inline(always)]
    fn abs(a: f32) -> f32 {
        a.abs()
    }
    #[inline(always)]
    fn ge(a: f32, b: f32) -> bool {
        a >= b
    }
    #[inline(always)]
    fn lt(a: f32, b: f32) -> bool {
        a < b
    }
    #[inline(always)]
    fn and(a: bool, b: bool) -> bool {
        a & b
    }
    #[inline(always)]
    fn select(m: bool, a: f32, b: f32) -> f32 {
        f32::from_bits(std::hint::select_unpredictable(m, a.to_bits(), b.to_bits()))
    }
    #[inline(always)]
    fn bits(m: bool) -> u32 {
        m as u32
    }
    #[inline(always)]
    fn iadd(a: i32, b: i32) -> i32 {
        a.wrapping_add(b)
    }
    #[inline(always)]
    fn shl(a: i32, k: u32) -> i32 {
        a << k
    }
    #[inline(always)]
    fn one_where(m: bool) -> i32 {
        m as i32
    }
    #[inline(always)]
    fn ieq(a: i32, b: i32) -> bool {
        a == b
    }
    #[inline(always)]
    fn trunc(a: f32) -> i32 {
        // cvttps2dq gives i32::MIN for NaN and out-of-range values; `as` saturates. The kernels only
        // use the result where the value is known in range.
        a as i32
    }
    #[inline(always)]
    fn or(a: bool, b: bool) -> bool {
        a | b
    }
    #[inline(always)]
    fn imul(a: i32, b: i32) -> i32 {
        a.wrapping_mul(b)
    }
    #[inline(always)]
    fn select_i(m: bool, a: i32, b: i32) -> i32 {
        std::hint::select_unpredictable(m, a, b)
    }
    #[inline(always)]
    fn itof(a: i32) -> f32 {
        a as f32
    }
    #[inline(always)]
    unsafe fn gather_i(base: *const i32, idx: i32) -> i32 {
        *base.add(idx as usize)
    }
    #[inline(always)]
    unsafe fn gather(base: *const f32, idx: i32) -> f32 {
        *base.add(idx as usize)
    }
}

/// Eight lanes in plain Rust: the portable path.
pub(crate) struct Portable;

const P: usize = 8;

macro_rules! lanes {
    (|$l:ident| $e:expr) => {{
        let mut out = [Default::default(); P];
        for $l in 0..P {
            out[$l] = $e;
        }
        out
    }};
}

impl Simd for Portable {
    const W: usize = P;
    type F = [f32; P];
    type I = [i32; P];
    type M = [bool; P];
    #[inline(always)]
    fn splat(x: f32) -> [f32; P] {
        [x; P]
    }
    #[inline(always)]
    fn splat_i(x: i32) -> [i32; P] {
        [x; P]
    }
    #[inline(always)]
    fn load(a: &[f32]) -> [f32; P] {
        a[..P].try_into().expect("eight lanes")
    }
    #[inline(always)]
    fn store(v: [f32; P], a: &mut [f32]) {
        a[..P].copy_from_slice(&v);
    }
    #[inline(always)]
    fn store_i(v: [i32; P], a: &mut [i32]) {
        a[..P].copy_from_slice(&v);
    }
    #[inline(always)]
    fn add(a: [f32; P], b: [f32; P]) -> [f32; P] {
        lanes!(|l| a[l] + b[l])
    }
    #[inline(always)]
    fn sub(a: [f32; P], b: [f32; P]) -> [f32; P] {
        lanes!(|l| a[l] - b[l])
    }
    #[inline(always)]
    fn mul(a: [f32; P], b: [f32; P]) -> [f32; P] {
        lanes!(|l| a[l] * b[l])
    }
    #[inline(always)]
    fn div(a: [f32; P], b: [f32; P]) -> [f32; P] {
        lanes!(|l| a[l] / b[l])
    }
    #[inline(always)]
    fn min(a: [f32; P], b: [f32; P]) -> [f32; P] {
        lanes!(|l| if a[l] < b[l] { a[l] } else { b[l] })
    }
    #[inline(always)]
    fn max(a: [f32; P], b: [f32; P]) -> [f32; P] {
        lanes!(|l| if a[l] > b[l] { a[l] } else { b[l] })
    }
    #[inline(always)]
    fn sqrt(a: [f32; P]) -> [f32; P] {
        lanes!(|l| a[l].sqrt())
    }
    #[inline(always)]
    fn abs(a: [f32; P]) -> [f32; P] {
        lanes!(|l| a[l].abs())
    }
    #[inline(always)]
    fn ge(a: [f32; P], b: [f32; P]) -> [bool; P] {
        lanes!(|l| a[l] >= b[l])
    }
    #[inline(always)]
    fn lt(a: [f32; P], b: [f32; P]) -> [bool; P] {
        lanes!(|l| a[l] < b[l])
    }
    #[inline(always)]
    fn and(a: [bool; P], b: [bool; P]) -> [bool; P] {
        lanes!(|l| a[l] & b[l])
    }
    #[inline(always)]
    fn select(m: [bool; P], a: [f32; P], b: [f32; P]) -> [f32; P] {
        lanes!(|l| if m[l] { a[l] } else { b[l] })
    }
    #[inline(always)]
    fn bits(m: [bool; P]) -> u32 {
        (0..P).fold(0, |b, l| b | ((m[l] as u32) << l))
    }
    #[inline(always)]
    fn iadd(a: [i32; P], b: [i32; P]) -> [i32; P] {
        lanes!(|l| a[l].wrapping_add(b[l]))
    }
    #[inline(always)]
    fn shl(a: [i32; P], k: u32) -> [i32; P] {
        lanes!(|l| a[l] << k)
    }
    #[inline(always)]
    fn one_where(m: [bool; P]) -> [i32; P] {
        lanes!(|l| m[l] as i32)
    }
    #[inline(always)]
    fn ieq(a: [i32; P], b: [i32; P]) -> [bool; P] {
        lanes!(|l| a[l] == b[l])
    }
    #[inline(always)]
    fn trunc(a: [f32; P]) -> [i32; P] {
        lanes!(|l| a[l] as i32)
    }
    #[inline(always)]
    fn or(a: [bool; P], b: [bool; P]) -> [bool; P] {
        lanes!(|l| a[l] | b[l])
    }
    #[inline(always)]
    fn imul(a: [i32; P], b: [i32; P]) -> [i32; P] {
        lanes!(|l| a[l].wrapping_mul(b[l]))
    }
    #[inline(always)]
    fn select_i(m: [bool; P], a: [i32; P], b: [i32; P]) -> [i32; P] {
        lanes!(|l| if m[l] { a[l] } else { b[l] })
    }
    #[inline(always)]
    fn itof(a: [i32; P]) -> [f32; P] {
        lanes!(|l| a[l] as f32)
    }
    #[inline(always)]
    unsafe fn gather_i(base: *const i32, idx: [i32; P]) -> [i32; P] {
        lanes!(|l| *base.add(idx[l] as usize))
    }
    #[inline(always)]
    unsafe fn gather(base: *const f32, idx: [i32; P]) -> [f32; P] {
        lanes!(|l| *base.add(idx[l] as usize))
    }
}

/// AVX2: eight f32 lanes; masks are all-ones lanes.
#[cfg(target_arch = "x86_64")]
pub(crate) struct Avx2;

#[cfg(target_arch = "x86_64")]
impl Simd for Avx2 {
    const W: usize = 8;
    type F = __m256;
    type I = __m256i;
    type M = __m256;
    #[inline(always)]
    fn splat(x: f32) -> __m256 {
        unsafe { _mm256_set1_ps(x) }
    }
    #[inline(always)]
    fn splat_i(x: i32) -> __m256i {
        unsafe { _mm256_set1_epi32(x) }
    }
    #[inline(always)]
    fn load(a: &[f32]) -> __m256 {
        assert!(a.len() >= 8);
        unsafe { _mm256_loadu_ps(a.as_ptr()) }
    }
    #[inline(always)]
    fn store(v: __m256, a: &mut [f32]) {
        assert!(a.len() >= 8);
        unsafe { _mm256_storeu_ps(a.as_mut_ptr(), v) }
    }
    #[inline(always)]
    fn store_i(v: __m256i, a: &mut [i32]) {
        assert!(a.len() >= 8);
        unsafe { _mm256_storeu_si256(a.as_mut_ptr() as *mut __m256i, v) }
    }
    #[inline(always)]
    fn add(a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_add_ps(a, b) }
    }
    #[inline(always)]
    fn sub(a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_sub_ps(a, b) }
    }
    #[inline(always)]
    fn mul(a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_mul_ps(a, b) }
    }
    #[inline(always)]
    fn div(a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_div_ps(a, b) }
    }
    #[inline(always)]
    fn min(a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_min_ps(a, b) }
    }
    #[inline(always)]
    fn max(a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_max_ps(a, b) }
    }
    #[inline(always)]
    fn sqrt(a: __m256) -> __m256 {
        unsafe { _mm256_sqrt_ps(a) }
    }
    #[inline(always)]
    fn abs(a: __m256) -> __m256 {
        unsafe { _mm256_and_ps(a, _mm256_castsi256_ps(_mm256_set1_epi32(i32::MAX))) }
    }
    #[inline(always)]
    fn ge(a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_cmp_ps::<_CMP_GE_OQ>(a, b) }
    }
    #[inline(always)]
    fn lt(a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_cmp_ps::<_CMP_LT_OQ>(a, b) }
    }
    #[inline(always)]
    fn and(a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_and_ps(a, b) }
    }
    #[inline(always)]
    fn select(m: __m256, a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_blendv_ps(b, a, m) }
    }
    #[inline(always)]
    fn bits(m: __m256) -> u32 {
        unsafe { _mm256_movemask_ps(m) as u32 }
    }
    #[inline(always)]
    fn iadd(a: __m256i, b: __m256i) -> __m256i {
        unsafe { _mm256_add_epi32(a, b) }
    }
    #[inline(always)]
    fn shl(a: __m256i, k: u32) -> __m256i {
        unsafe { _mm256_sllv_epi32(a, _mm256_set1_epi32(k as i32)) }
    }
    #[inline(always)]
    fn one_where(m: __m256) -> __m256i {
        unsafe { _mm256_srli_epi32::<31>(_mm256_castps_si256(m)) }
    }
    #[inline(always)]
    fn ieq(a: __m256i, b: __m256i) -> __m256 {
        unsafe { _mm256_castsi256_ps(_mm256_cmpeq_epi32(a, b)) }
    }
    #[inline(always)]
    fn trunc(a: __m256) -> __m256i {
        unsafe { _mm256_cvttps_epi32(a) }
    }
    #[inline(always)]
    fn or(a: __m256, b: __m256) -> __m256 {
        unsafe { _mm256_or_ps(a, b) }
    }
    #[inline(always)]
    fn imul(a: __m256i, b: __m256i) -> __m256i {
        unsafe { _mm256_mullo_epi32(a, b) }
    }
    #[inline(always)]
    fn select_i(m: __m256, a: __m256i, b: __m256i) -> __m256i {
        unsafe { _mm256_castps_si256(_mm256_blendv_ps(_mm256_castsi256_ps(b), _mm256_castsi256_ps(a), m)) }
    }
    #[inline(always)]
    fn itof(a: __m256i) -> __m256 {
        unsafe { _mm256_cvtepi32_ps(a) }
    }
    #[inline(always)]
    unsafe fn gather_i(base: *const i32, idx: __m256i) -> __m256i {
        _mm256_i32gather_epi32::<4>(base, idx)
    }
    #[inline(always)]
    fn load_xyz(v: &[f64]) -> (__m256, __m256, __m256) {
        assert!(v.len() >= 24);
        // Six loads of four f64, narrowed to f32 (cvtpd2ps rounds to nearest, as `as f32`), then the
        // 4-lane deinterleave of (x y z x)(y z x y)(z x y z) on each half.
        unsafe {
            let p = v.as_ptr();
            let q0 = _mm256_cvtpd_ps(_mm256_loadu_pd(p));
            let q1 = _mm256_cvtpd_ps(_mm256_loadu_pd(p.add(4)));
            let q2 = _mm256_cvtpd_ps(_mm256_loadu_pd(p.add(8)));
            let q3 = _mm256_cvtpd_ps(_mm256_loadu_pd(p.add(12)));
            let q4 = _mm256_cvtpd_ps(_mm256_loadu_pd(p.add(16)));
            let q5 = _mm256_cvtpd_ps(_mm256_loadu_pd(p.add(20)));
            let (x0, y0, z0) = deinterleave4(q0, q1, q2);
            let (x1, y1, z1) = deinterleave4(q3, q4, q5);
            (_mm256_set_m128(x1, x0), _mm256_set_m128(y1, y0), _mm256_set_m128(z1, z0))
        }
    }
    #[inline(always)]
    fn load_xy(v: &[f64]) -> (__m256, __m256) {
        assert!(v.len() >= 16);
        unsafe {
            let p = v.as_ptr();
            let q0 = _mm256_cvtpd_ps(_mm256_loadu_pd(p));
            let q1 = _mm256_cvtpd_ps(_mm256_loadu_pd(p.add(4)));
            let q2 = _mm256_cvtpd_ps(_mm256_loadu_pd(p.add(8)));
            let q3 = _mm256_cvtpd_ps(_mm256_loadu_pd(p.add(12)));
            let (x0, y0) = (_mm_shuffle_ps::<0b10_00_10_00>(q0, q1), _mm_shuffle_ps::<0b11_01_11_01>(q0, q1));
            let (x1, y1) = (_mm_shuffle_ps::<0b10_00_10_00>(q2, q3), _mm_shuffle_ps::<0b11_01_11_01>(q2, q3));
            (_mm256_set_m128(x1, x0), _mm256_set_m128(y1, y0))
        }
    }
    #[inline(always)]
    fn store_xyz(x: __m256, y: __m256, z: __m256, out: &mut [f64]) {
        assert!(out.len() >= 24);
        unsafe {
            let p = out.as_mut_ptr();
            let (x0, y0, z0) = (_mm256_castps256_ps128(x), _mm256_castps256_ps128(y), _mm256_castps256_ps128(z));
            let (x1, y1, z1) = (_mm256_extractf128_ps::<1>(x), _mm256_extractf128_ps::<1>(y), _mm256_extractf128_ps::<1>(z));
            let (a, b, c) = interleave4(x0, y0, z0);
            _mm256_storeu_pd(p, _mm256_cvtps_pd(a));
            _mm256_storeu_pd(p.add(4), _mm256_cvtps_pd(b));
            _mm256_storeu_pd(p.add(8), _mm256_cvtps_pd(c));
            let (a, b, c) = interleave4(x1, y1, z1);
            _mm256_storeu_pd(p.add(12), _mm256_cvtps_pd(a));
            _mm256_storeu_pd(p.add(16), _mm256_cvtps_pd(b));
            _mm256_storeu_pd(p.add(20), _mm256_cvtps_pd(c));
        }
    }
    #[inline(always)]
    fn store_f64(v: __m256, out: &mut [f64]) {
        assert!(out.len() >= 8);
        unsafe {
            _mm256_storeu_pd(out.as_mut_ptr(), _mm256_cvtps_pd(_mm256_castps256_ps128(v)));
            _mm256_storeu_pd(out.as_mut_ptr().add(4), _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(v)));
        }
    }
    #[inline(always)]
    unsafe fn prefetch(p: *const f32) {
        _mm_prefetch::<_MM_HINT_T0>(p as *const i8);
    }
    #[inline(always)]
    unsafe fn gather(base: *const f32, idx: __m256i) -> __m256 {
        _mm256_i32gather_ps::<4>(base, idx)
    }
}

/// `(x0 y0 z0 x1)(y1 z1 x2 y2)(z2 x3 y3 z3)` to `(x0..x3)`, `(y0..y3)`, `(z0..z3)`. (A function, not a
/// closure: closures do not inherit the caller's target features.)
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn deinterleave4(a: __m128, b: __m128, c: __m128) -> (__m128, __m128, __m128) {
    unsafe {
        let x = _mm_shuffle_ps::<0b10_00_10_00>(_mm_shuffle_ps::<0b11_11_00_00>(a, a), _mm_shuffle_ps::<0b01_01_10_10>(b, c));
        let y = _mm_shuffle_ps::<0b10_00_10_00>(_mm_shuffle_ps::<0b00_00_01_01>(a, b), _mm_shuffle_ps::<0b10_10_11_11>(b, c));
        let z = _mm_shuffle_ps::<0b10_00_10_00>(_mm_shuffle_ps::<0b01_01_10_10>(a, b), _mm_shuffle_ps::<0b11_11_00_00>(c, c));
        (x, y, z)
    }
}

/// The inverse of [`deinterleave4`]: `(x0..x3)`, `(y0..y3)`, `(z0..z3)` to `(x0 y0 z0 x1)(y1 z1 x2 y2)
/// (z2 x3 y3 z3)`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn interleave4(x: __m128, y: __m128, z: __m128) -> (__m128, __m128, __m128) {
    unsafe {
        let a = _mm_shuffle_ps::<0b10_00_10_00>(_mm_shuffle_ps::<0b00_00_00_00>(x, y), _mm_shuffle_ps::<0b01_01_00_00>(z, x));
        let b = _mm_shuffle_ps::<0b10_00_10_00>(_mm_shuffle_ps::<0b01_01_01_01>(y, z), _mm_shuffle_ps::<0b10_10_10_10>(x, y));
        let c = _mm_shuffle_ps::<0b10_00_10_00>(_mm_shuffle_ps::<0b11_11_10_10>(z, x), _mm_shuffle_ps::<0b11_11_11_11>(y, z));
        (a, b, c)
    }
}

/// AVX-512 (F): sixteen f32 lanes; masks are mask registers.
#[cfg(target_arch = "x86_64")]
pub(crate) struct Avx512;

#[cfg(target_arch = "x86_64")]
impl Simd for Avx512 {
    const W: usize = 16;
    type F = __m512;
    type I = __m512i;
    type M = __mmask16;
    #[inline(always)]
    fn splat(x: f32) -> __m512 {
        unsafe { _mm512_set1_ps(x) }
    }
    #[inline(always)]
    fn splat_i(x: i32) -> __m512i {
        unsafe { _mm512_set1_epi32(x) }
    }
    #[inline(always)]
    fn load(a: &[f32]) -> __m512 {
        assert!(a.len() >= 16);
        unsafe { _mm512_loadu_ps(a.as_ptr()) }
    }
    #[inline(always)]
    fn store(v: __m512, a: &mut [f32]) {
        assert!(a.len() >= 16);
        unsafe { _mm512_storeu_ps(a.as_mut_ptr(), v) }
    }
    #[inline(always)]
    fn store_i(v: __m512i, a: &mut [i32]) {
        assert!(a.len() >= 16);
        unsafe { _mm512_storeu_si512(a.as_mut_ptr() as *mut __m512i, v) }
    }
    #[inline(always)]
    fn add(a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_add_ps(a, b) }
    }
    #[inline(always)]
    fn sub(a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_sub_ps(a, b) }
    }
    #[inline(always)]
    fn mul(a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_mul_ps(a, b) }
    }
    #[inline(always)]
    fn div(a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_div_ps(a, b) }
    }
    #[inline(always)]
    fn min(a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_min_ps(a, b) }
    }
    #[inline(always)]
    fn max(a: __m512, b: __m512) -> __m512 {
        unsafe { _mm512_max_ps(a, b) }
    }
    #[inline(always)]
    fn sqrt(a: __m512) -> __m512 {
        unsafe { _mm512_sqrt_ps(a) }
    }
    #[inline(always)]
    fn abs(a: __m512) -> __m512 {
        unsafe { _mm512_abs_ps(a) }
    }
    #[inline(always)]
    fn ge(a: __m512, b: __m512) -> __mmask16 {
        unsafe { _mm512_cmp_ps_mask::<_CMP_GE_OQ>(a, b) }
    }
    #[inline(always)]
    fn lt(a: __m512, b: __m512) -> __mmask16 {
        unsafe { _mm512_cmp_ps_mask::<_CMP_LT_OQ>(a, b) }
    }
    #[inline(always)]
    fn and(a: __mmask16, b: __mmask16) -> __mmask16 {
        a & b
    }
    #[inline(always)]
    fn select(m: __mmask16, a: __m512, b: __m512) -> __m512 {
        // blend(k, b, a) takes a where k is set.
        unsafe { _mm512_mask_blend_ps(m, b, a) }
    }
    #[inline(always)]
    fn bits(m: __mmask16) -> u32 {
        m as u32
    }
    #[inline(always)]
    fn iadd(a: __m512i, b: __m512i) -> __m512i {
        unsafe { _mm512_add_epi32(a, b) }
    }
    #[inline(always)]
    fn shl(a: __m512i, k: u32) -> __m512i {
        unsafe { _mm512_sllv_epi32(a, _mm512_set1_epi32(k as i32)) }
    }
    #[inline(always)]
    fn one_where(m: __mmask16) -> __m512i {
        unsafe { _mm512_maskz_mov_epi32(m, _mm512_set1_epi32(1)) }
    }
    #[inline(always)]
    fn ieq(a: __m512i, b: __m512i) -> __mmask16 {
        unsafe { _mm512_cmpeq_epi32_mask(a, b) }
    }
    #[inline(always)]
    fn trunc(a: __m512) -> __m512i {
        unsafe { _mm512_cvttps_epi32(a) }
    }
    #[inline(always)]
    fn or(a: __mmask16, b: __mmask16) -> __mmask16 {
        a | b
    }
    #[inline(always)]
    fn imul(a: __m512i, b: __m512i) -> __m512i {
        unsafe { _mm512_mullo_epi32(a, b) }
    }
    #[inline(always)]
    fn select_i(m: __mmask16, a: __m512i, b: __m512i) -> __m512i {
        unsafe { _mm512_mask_blend_epi32(m, b, a) }
    }
    #[inline(always)]
    fn itof(a: __m512i) -> __m512 {
        unsafe { _mm512_cvtepi32_ps(a) }
    }
    #[inline(always)]
    unsafe fn gather_i(base: *const i32, idx: __m512i) -> __m512i {
        _mm512_i32gather_epi32::<4>(idx, base)
    }
    #[inline(always)]
    unsafe fn prefetch(p: *const f32) {
        _mm_prefetch::<_MM_HINT_T0>(p as *const i8);
    }
    #[inline(always)]
    unsafe fn gather(base: *const f32, idx: __m512i) -> __m512 {
        _mm512_i32gather_ps::<4>(idx, base)
    }
}

//! Vectorised batch kernels for the warps, chosen at run time for the CPU: AVX-512 (16 lanes), AVX2
//! (8 lanes, hardware gathers) or a portable path (8 lanes of plain Rust), all three giving bit for bit
//! the same results, and a one-lane version of the same code for single samples.
//!
//! **What they compute.** [`tree`]: [`crate::ShWarp`]'s `sample` and `pdf` (domain, measure and tree
//! as documented there). The f64 methods of `ShWarp` stay the reference; the kernels differ from it only
//! as stated here, and the tests hold them to that.
//!
//! **Where float32 enters, and what it changes.**
//! - `pdf` locates the leaf of a direction in f32 with a margin: where the f32 position is farther than
//!   the margin (`1e-6` of a leaf row's `res` in z, `2e-6` in phi, several times the f32 error bound)
//!   from every leaf edge, the leaf is certain; otherwise, and for zero, tiny, huge or non-finite
//!   vectors, the f64 reference decides. The returned PDF is therefore bit for bit the reference's.
//! - `sample` walks the tree in f32 (`u` rounded to f32, against f32 thresholds: each split as a
//!   point of the original `u`, see `tree::NodeTable`). Its leaf is the reference's except where `u`
//!   lies within f32 rounding (about `1e-7`) of a threshold; the measured share is in the tests (under
//!   `1e-4`). The direction is computed in f64 from the leaf and `u`'s position in it, guarded into its
//!   leaf as the reference does, and the returned PDF is the f64 table's value of that leaf: exactly
//!   `pdf(direction)` of both the kernel and the reference.
//! - The f32 walk honours each threshold to within f32 rounding (`2^-24` of its value), the
//!   resolution an f32 `u` has, as in Dr.Jit's walk and Mitsuba's own f32 samplers. So that this stays
//!   small against every branch, a warp gets kernel tables only when every split `p` has
//!   `min(p, 1 - p) >= KERNEL_MIN_SPLIT` (`2^-14`, or `p` exactly 0 or 1): rounding is then at most
//!   `2^-10` of a top-level branch. Deep branches of unlikely regions get the resolution f32 has
//!   there, as in any f32 sampler. Other warps (e.g. `epsilon`
//!   below `2^-14`) run the f64 reference, which the batch calls then use transparently.
//!
//! **Choosing the path.** [`Isa::selected`] is the best the CPU has, unless the environment variable
//! `SH_SAMPLING_ISA` (`portable`, `avx2`, `avx512`) asks for another that it has.

mod lanemath;
pub mod product;
pub(crate) mod simd;
pub mod tree;

use std::sync::OnceLock;

/// The smallest `min(p, 1 - p)` of a split the f32 walk accepts (other than exactly 0 or 1).
pub const KERNEL_MIN_SPLIT: f64 = 1.0 / 16384.0;

/// Largest f32 below 1.
pub(crate) const ONE_BELOW_1_F32: f32 = 1.0 - f32::EPSILON / 2.0;

/// A density in float32 for code that reads float32 tables: rounded, and where positive at least
/// f32's smallest normal, so that no direction a sample can reach reports 0 (what such a tiny density
/// changes is far below any sample's reach).
#[inline]
pub(crate) fn density_f32(p: f64) -> f32 {
    if p > 0.0 {
        (p as f32).max(f32::MIN_POSITIVE)
    } else {
        p as f32
    }
}

/// An instruction-set path of the kernels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    Portable,
    Avx2,
    Avx512,
}

impl Isa {
    pub const ALL: [Isa; 3] = [Isa::Portable, Isa::Avx2, Isa::Avx512];

    pub fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }

    pub fn parse(name: &str) -> Option<Isa> {
        Isa::ALL.into_iter().find(|i| i.name() == name)
    }

    /// Whether this CPU can run the path.
    pub fn available(self) -> bool {
        match self {
            Isa::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => std::is_x86_feature_detected!("avx2"),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx2"),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The widest path this CPU has.
    pub fn best() -> Isa {
        [Isa::Avx512, Isa::Avx2].into_iter().find(|i| i.available()).unwrap_or(Isa::Portable)
    }

    /// The path the batch calls use: [`Isa::best`], or `SH_SAMPLING_ISA` where the CPU has it (a path it
    /// lacks is reported once on stderr and the best one used).
    pub fn selected() -> Isa {
        static CHOICE: OnceLock<Isa> = OnceLock::new();
        *CHOICE.get_or_init(|| match std::env::var("SH_SAMPLING_ISA") {
            Ok(v) if !v.is_empty() => match Isa::parse(&v) {
                Some(i) if i.available() => i,
                _ => {
                    eprintln!(
                        "sh_sampling: SH_SAMPLING_ISA={v:?} is not a path this CPU runs (portable, avx2, avx512); using {}",
                        Isa::best().name()
                    );
                    Isa::best()
                }
            },
            _ => Isa::best(),
        })
    }
}

//! Robust importance sampling of spherical functions given as real spherical harmonics.
//!
//! Modules, in data-flow order: [`basis`] (the real SH basis in Dr.Jit's convention), [`quadrature`]
//! (Gauss-Legendre rules), [`matmul`] (the dense products the next two use), [`projection`] (exact projection of lat-long maps), [`rotation`] (its coefficients from the map's
//! frame into the emitter's), [`integrals`] (integrals of
//! the reconstruction over rectangles of the `(cos theta, phi)` domain), [`extrema`] (the minimum of a
//! reconstruction, for the offset baseline), [`warp`] (the robust hierarchical warp and its baselines), [`product`]
//! (environment x clamped-cosine product sampling at a shading normal), [`kernels`] (their vectorised
//! batch and single-sample kernels, with [`fastmath`]'s polynomials), [`moments`] (the exact moments the
//! automatic epsilon compares),
//! and, with the `python` feature, `bindings` (the `mitsuba_plugin._core` extension module).

pub mod basis;
pub mod error;
pub mod extrema;
pub mod fastmath;
pub mod integrals;
pub mod kernels;
pub mod matmul;
pub mod moments;
pub mod product;
pub mod projection;
pub mod quadrature;
pub mod rotation;
pub mod warp;

#[cfg(test)]
mod fuzz_tests;

#[cfg(feature = "python")]
mod bindings;

pub use error::{ArgError, Result};
pub use warp::{Method, ShWarp};

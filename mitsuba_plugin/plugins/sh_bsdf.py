"""
SH-sampled BSDF wrapper (:monosp:`sh_bsdf`)
-------------------------------------------

.. pluginparameters::

 * - (nested bsdf)
   - |bsdf|
   - The BSDF to wrap (exactly one child). Its ``eval`` answers every radiometric query.
 * - method
   - |string|
   - The SH warp: ``robust`` (the seed paper's epsilon-clamped warp), ``offset``, ``clamp`` (negative
     parts removed: biased, leaves lit directions unsampled; for comparison only) or ``uniform``.
     (Default: ``robust``)
 * - order
   - |int|
   - SH order of each tabulated lobe, ``1..128`` (the build of 8 bins: 0.3 s at 48, 0.4 s at 64, 0.9 s at
     128 in ``llvm_ad_rgb`` on 2 cores).
     (Default: 48)
 * - depth
   - |int|
   - Depth of the warp's quadtree, ``1..10`` (``4**depth`` leaves over the sphere). (Default: 7)
 * - epsilon
   - |float|
   - Clamping bound of ``robust``, in ``(0, 1/2]``. (Default: 0.05)
 * - bins
   - |int|
   - Number of incident-elevation bins, equal steps in ``|cos theta_i|``, ``1..64``. (Default: 8)

What it samples. For an isotropic BSDF the cosine-weighted lobe ``f(wi, wo) |cos theta_o|`` (what
Mitsuba's ``BSDF.eval`` returns; its luminance through Mitsuba's weights) depends on ``wi`` only through
``cos theta_i`` and the azimuth ``phi_o - phi_i``. At construction the lobe is tabulated on a lat-long grid
for one ``wi`` per elevation bin (at the bin's centre, azimuth 0), projected to SH (``project_latlong``)
and turned into one ``SHWarp`` per bin. At run time the bin of ``|wi.z|`` picks the warp and the warp's
frame is rotated about the normal by ``wi``'s azimuth; ``pdf`` rotates ``wo`` back and reads the same
leaf, so it returns exactly the density ``sample`` used (float32) and ``sample``'s weight is
``eval / pdf`` with the nested BSDF's own ``eval``.

* Reflection-only BSDFs (no transmission flag): the lobe is extended evenly across the surface
  (``F(x, y, -z) = F(x, y, z)``, so the function projected is continuous at the horizon) and the warp is
  conditioned on the upper hemisphere: its first z-split is set to "upper" and the upper leaves' PDFs
  divided by that split's probability. Nothing is sampled below the surface, where such a BSDF is zero,
  and the epsilon clamp keeps every direction above it positive.
* BSDFs with transmission: the whole sphere is tabulated and sampled.
* ``wi`` below the surface (``wi.z < 0``): the mirror image, ``|cos theta_i|`` for the bin and ``wo.z``
  flipped, in ``sample`` and ``pdf`` alike (what ``twosided`` does).

Fallback: anisotropic BSDFs (``BSDFFlags.Anisotropic``) and BSDFs with any delta or null component are
not tabulated; ``sample``, ``pdf`` and ``eval`` all go to the nested BSDF, which is then used exactly as
if unwrapped. So do queries whose ``BSDFContext`` selects a component or a subset of lobes.

Textured nested BSDFs are tabulated at one reference point (``uv = (0.5, 0.5)``). The estimator stays
unbiased everywhere: ``robust`` keeps the PDF positive wherever the BSDF can be non-zero, and the
weight uses the true ``eval`` at the shading point; only the match of the PDF to the lobe suffers where
the texture differs from its value at the reference point.

In JIT variants the per-sample walk (bin, rotation, tree walk, leaf PDF) is Dr.Jit code over the float32
tables of all bins stacked (``drjit_warp.DrJitWarp``), so it traces under Mitsuba's default symbolic
loops and calls; in scalar variants the Rust warp (f64) walks. Memory: ``bins * 8 * 4**depth`` bytes on
the device (float32), twice that on the host (f64): 1 MiB and 2 MiB at the defaults.

Defaults: measured on GGX ``roughconductor`` (alpha 0.1 and 0.3), ``roughplastic`` and ``diffuse`` by the
relative variance of the weight under a constant environment (see the README's ``sh_bsdf`` section);
building takes 0.25 to 0.5 s per BSDF at the defaults (2 shared cores, ``llvm_ad_rgb``; about 1.2 s in
``scalar_rgb``, which evaluates the lobe point by point).
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from ..core import METHODS, SHWarp, luminance, project_latlong
from .drjit_warp import DrJitWarp, is_jit
from ..latlong import latlong_directions
from .variants import variant_class

DEFAULTS = {"method": "robust", "order": 48, "depth": 7, "epsilon": 0.05, "bins": 8}
#: Ranges of the integer properties (inclusive).
RANGES = {"order": (1, 128), "depth": (1, 10), "bins": (1, 64)}


# -- the small pieces of math -------------------------------------------------------------------------
def bin_cosines(bins: int) -> np.ndarray:
    """``cos theta_i`` at which each elevation bin is tabulated: the bin centres of ``|cos theta_i|`` in
    ``bins`` equal steps over ``[0, 1]``."""
    return (np.arange(bins) + 0.5) / bins


def bin_of(cos_abs, bins: int):
    """Elevation bin (``mi.UInt32``) of ``|cos theta_i|`` in ``[0, 1]``."""
    return dr.minimum(mi.UInt32(dr.clip(cos_abs, 0.0, 1.0) * bins), bins - 1)


def tabulation_grid(order: int) -> tuple[int, int]:
    """Lat-long grid ``(H, W)`` the lobes are tabulated on: 4 rows per SH degree, at least 64."""
    h = max(64, 4 * order)
    return h, 2 * h


def incident_frame(wi):
    """``(cos phi_i, sin phi_i, sign)`` of an incident direction: its azimuth about the normal (``(1, 0)``
    at normal incidence) and ``-1`` below the surface (the mirror image is sampled there)."""
    r2 = dr.square(wi.x) + dr.square(wi.y)
    inv = dr.select(r2 > 0, dr.rsqrt(dr.maximum(r2, 1e-38)), 0.0)
    c = dr.select(r2 > 0, wi.x * inv, 1.0)
    s = dr.select(r2 > 0, wi.y * inv, 0.0)
    sign = dr.select(wi.z < 0, -1.0, 1.0)
    return c, s, sign


def warp_to_local(d, c, s, sign):
    """Warp frame (lobe tabulated at azimuth 0, above the surface) -> BSDF local frame."""
    return mi.Vector3f(c * d.x - s * d.y, s * d.x + c * d.y, sign * d.z)


def local_to_warp(w, c, s, sign):
    """BSDF local frame -> warp frame (normalised, since the warp's leaves are read from ``z``)."""
    return dr.normalize(mi.Vector3f(c * w.x + s * w.y, c * w.y - s * w.x, sign * w.z))


class HemisphereWarp:
    """An ``SHWarp`` conditioned on its upper hemisphere (``z >= 0``), with the interface ``DrJitWarp``
    reads (``depth``, ``tables()``, ``sample_leaf``): the root's z-split goes to the upper half with
    probability 1, the upper leaves' PDFs are divided by the root's upper probability ``1 - p0`` and the
    lower ones are 0. The walk below the root is the original's, with ``u_z`` rescaled by the root split
    exactly as the original does it, so ``sample_leaf(u)`` is the Rust warp's at ``u_z' = p0 + u_z (1-p0)``."""

    def __init__(self, warp: SHWarp):
        self.warp = warp
        self.depth = warp.depth
        t = warp.tables()
        self.p0 = float(t["split_z"][0])
        if not 0 <= self.p0 < 1:
            raise ValueError(f"HemisphereWarp: root split {self.p0} leaves the upper hemisphere no mass")
        split_z = t["split_z"].copy()
        split_z[0] = 0.0
        leaf_pdf = t["leaf_pdf"].copy()
        half = leaf_pdf.shape[0] // 2
        leaf_pdf[:half] = 0.0
        leaf_pdf[half:] /= 1.0 - self.p0
        self._tables = {**t, "split_z": split_z, "leaf_pdf": leaf_pdf}

    def tables(self) -> dict:
        return self._tables

    def sample_leaf(self, u):
        u = np.array(u, dtype=np.float64)
        u[..., 0] = np.minimum(self.p0 + u[..., 0] * (1.0 - self.p0), np.nextafter(1.0, 0.0))
        return self.warp.sample_leaf(u)

    def pdf(self, dirs) -> np.ndarray:
        """f64 PDF of directions ``(n, 3)`` (0 below the surface)."""
        d = np.asarray(dirs, dtype=np.float64)
        p = self.warp.pdf(d) / (1.0 - self.p0)
        return np.where(d[:, 2] / np.linalg.norm(d, axis=1) >= 0, p, 0.0)


def lobe_images(bsdf, cosines: np.ndarray, height: int, width: int, even: bool) -> np.ndarray:
    """Luminance of ``bsdf.eval`` (``f |cos theta_o|``) on a lat-long grid ``(bins, H, W)``, one image per
    incident cosine (``wi`` at azimuth 0), with ``wo`` the grid's direction (its ``|z|`` if ``even``), at
    the reference point ``uv = (0.5, 0.5)``. Pixel ``(u, v)`` holds the value at Mitsuba's envmap
    direction of ``(u, v)``, so ``project_latlong`` gives the lobe's coefficients in the BSDF frame."""
    dirs = latlong_directions(height, width).reshape(-1, 3)
    if even:
        dirs = np.c_[dirs[:, :2], np.abs(dirs[:, 2])]
    ctx = mi.BSDFContext()
    out = np.empty((len(cosines), height * width, 3))
    for k, cz in enumerate(cosines):
        wi = (math.sqrt(max(0.0, 1 - cz * cz)), 0.0, float(cz))
        if is_jit():
            si = dr.zeros(mi.SurfaceInteraction3f, len(dirs))
            si.wi = mi.Vector3f(*wi)
            si.uv = mi.Point2f(0.5, 0.5)
            wo = mi.Vector3f(*dirs.T.astype(np.float32))
            value = np.array(bsdf.eval(ctx, si, wo), dtype=np.float64)  # (channels, n) from Color3f
            value = value.reshape(-1, len(dirs)).T
        else:
            si = dr.zeros(mi.SurfaceInteraction3f)
            si.wi = mi.Vector3f(*wi)
            si.uv = mi.Point2f(0.5, 0.5)
            value = np.array([list(bsdf.eval(ctx, si, mi.Vector3f(*map(float, d)))) for d in dirs], dtype=np.float64)
        if value.shape[1] == 1:
            value = np.repeat(value, 3, axis=1)
        out[k] = value[:, :3]
    lum = luminance(np.nan_to_num(out.reshape(-1, width, 3), nan=0.0, posinf=0.0, neginf=0.0))
    return np.maximum(lum, 0.0).reshape(len(cosines), height, width)


def check_property(name: str, value, bounds) -> int:
    lo, hi = bounds
    if isinstance(value, bool) or int(value) != value or not lo <= int(value) <= hi:
        raise ValueError(f"sh_bsdf: {name} = {value!r} must be an integer in {lo}..{hi}")
    return int(value)


def can_tabulate(flags: int) -> bool:
    """Whether the SH sampler can serve a BSDF with these flags: isotropic, no delta or null lobe."""
    unsupported = mi.BSDFFlags.Anisotropic | mi.BSDFFlags.Delta | mi.BSDFFlags.Null | mi.BSDFFlags.Delta1D
    return (int(flags) & int(unsupported)) == 0


# -- the BSDF -----------------------------------------------------------------------------------------
def bsdf_class() -> type:
    """The BSDF class for the active variant (``mi.BSDF`` differs per variant)."""
    return variant_class("SHBSDF", mi.BSDF, SHBSDFMethods)


class SHBSDFMethods:
    """The methods of ``sh_bsdf``; copied onto ``mi.BSDF`` of each variant by ``bsdf_class``."""

    def __init__(self, props: mi.Properties):
        mi.BSDF.__init__(self, props)
        nested = [props.get(k) for k in props.keys() if isinstance(props.get(k), mi.BSDF)]
        if len(nested) != 1:
            raise ValueError(f"sh_bsdf: needs exactly one nested bsdf, got {len(nested)}")
        self.nested = nested[0]
        self.method = str(props.get("method", DEFAULTS["method"]))
        if self.method not in METHODS:
            raise ValueError(f"sh_bsdf: method = {self.method!r} must be one of {METHODS}")
        self.order = check_property("order", props.get("order", DEFAULTS["order"]), RANGES["order"])
        self.depth = check_property("depth", props.get("depth", DEFAULTS["depth"]), RANGES["depth"])
        self.bins = check_property("bins", props.get("bins", DEFAULTS["bins"]), RANGES["bins"])
        eps = props.get("epsilon", DEFAULTS["epsilon"])
        if not (isinstance(eps, (int, float)) and 0 < float(eps) <= 0.5):
            raise ValueError(f"sh_bsdf: epsilon = {eps!r} must be in (0, 1/2]")
        self.epsilon = float(eps)
        flags = int(self.nested.flags())
        self.m_flags = flags
        self.m_components = [int(self.nested.flags(i)) for i in range(self.nested.component_count())]
        self.fallback = not can_tabulate(flags)
        self.hemisphere = (flags & int(mi.BSDFFlags.Transmission)) == 0
        self._eta = self._nested_eta()
        self._sampled_type = self._sampled_types(flags)
        self.warps, self._tables = [], None
        if not self.fallback:
            self._build()

    # -- construction helpers ---------------------------------------------------------------------
    def _build(self) -> None:
        """Tabulates the lobe per elevation bin and builds the stacked warps."""
        h, w = tabulation_grid(self.order)
        images = lobe_images(self.nested, bin_cosines(self.bins), h, w, even=self.hemisphere)
        for image in images:
            warp = SHWarp(project_latlong(image, self.order), depth=self.depth, epsilon=self.epsilon,
                          method=self.method)
            self.warps.append(HemisphereWarp(warp) if self.hemisphere else warp)
        self._tables = DrJitWarp(self.warps)

    def _nested_eta(self) -> float:
        """Relative IOR of a transmitting nested BSDF (its ``eta`` parameter), for ``BSDFSample3f.eta``;
        1 where it has none (only Russian roulette reads it)."""
        try:
            params = mi.traverse(self.nested)
            return float(dr.ravel(params["eta"])[0]) if "eta" in params else 1.0
        except Exception:
            return 1.0

    @staticmethod
    def _sampled_types(flags: int) -> tuple[int, int]:
        """``sampled_type`` reported for a reflected and for a transmitted sample: the nested BSDF's
        glossy lobe of that kind where it has one, else its diffuse one."""
        F = mi.BSDFFlags
        reflect = int(F.GlossyReflection) if flags & int(F.GlossyReflection) else int(F.DiffuseReflection)
        transmit = int(F.GlossyTransmission) if flags & int(F.GlossyTransmission) else int(F.DiffuseTransmission)
        return reflect, transmit

    def _delegate(self, ctx) -> bool:
        """True where the nested BSDF answers sample and pdf itself (fallback, or a context that selects
        a component or a subset of lobes)."""
        lobes = self.m_flags & int(mi.BSDFFlags.All)
        return self.fallback or ctx.component != 0xFFFFFFFF or (int(ctx.type_mask) & lobes) != lobes

    def _frame(self, si):
        c, s, sign = incident_frame(si.wi)
        return c, s, sign, bin_of(dr.abs(si.wi.z), self.bins)

    # -- the warp in the BSDF frame ---------------------------------------------------------------
    def _sample_wo(self, si, sample2, active):
        c, s, sign, b = self._frame(si)
        _, wo, pdf = self._tables.sample(sample2, active, table=b,
                                         forward=lambda d: warp_to_local(d, c, s, sign),
                                         back=lambda w: local_to_warp(w, c, s, sign))
        return wo, pdf

    def _pdf_wo(self, si, wo, active):
        c, s, sign, b = self._frame(si)
        return self._tables.pdf(local_to_warp(wo, c, s, sign), active, table=b)

    # -- the Mitsuba BSDF interface ---------------------------------------------------------------
    def sample(self, ctx, si, sample1, sample2, active=True):
        if self._delegate(ctx):
            return self.nested.sample(ctx, si, sample1, sample2, active)
        wo, pdf = self._sample_wo(si, sample2, active)
        bs = dr.zeros(mi.BSDFSample3f)
        bs.wo = wo
        bs.pdf = dr.select(active, pdf, 0.0)
        transmitted = wo.z * si.wi.z < 0
        bs.eta = dr.select(transmitted, dr.select(si.wi.z > 0, self._eta, 1.0 / self._eta), 1.0)
        bs.sampled_type = dr.select(transmitted, mi.UInt32(self._sampled_type[1]), mi.UInt32(self._sampled_type[0]))
        bs.sampled_component = mi.UInt32(0)
        ok = active & (pdf > 0)
        value = self.nested.eval(ctx, si, wo, ok)
        weight = value / dr.select(ok, pdf, 1.0)
        return bs, dr.select(ok, weight, 0.0)

    def eval(self, ctx, si, wo, active=True):
        return self.nested.eval(ctx, si, wo, active)

    def pdf(self, ctx, si, wo, active=True):
        if self._delegate(ctx):
            return self.nested.pdf(ctx, si, wo, active)
        return self._pdf_wo(si, wo, active)

    def eval_pdf(self, ctx, si, wo, active=True):
        if self._delegate(ctx):
            return self.nested.eval_pdf(ctx, si, wo, active)
        return self.nested.eval(ctx, si, wo, active), self._pdf_wo(si, wo, active)

    def eval_pdf_sample(self, ctx, si, wo, sample1, sample2, active=True):
        if self._delegate(ctx):
            return self.nested.eval_pdf_sample(ctx, si, wo, sample1, sample2, active)
        value, pdf = self.eval_pdf(ctx, si, wo, active)
        bs, weight = self.sample(ctx, si, sample1, sample2, active)
        return value, pdf, bs, weight

    def eval_diffuse_reflectance(self, si, active=True):
        return self.nested.eval_diffuse_reflectance(si, active)

    def eval_null_transmission(self, si, active=True):
        return self.nested.eval_null_transmission(si, active)

    def to_string(self):
        mode = ("fallback: sampled by the nested BSDF" if self.fallback else
                f"{'upper hemisphere' if self.hemisphere else 'sphere'}, {self.bins} elevation bins")
        return (
            "SHBSDF[\n"
            f'  method = "{self.method}", order = {self.order}, depth = {self.depth}, epsilon = {self.epsilon:g},\n'
            f"  {mode},\n"
            f"  nested = {self.nested}\n"
            "]"
        )

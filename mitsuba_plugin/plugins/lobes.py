"""Which product lobe ``sh_path`` gives each BSDF of a scene, and the tables it samples them from.

A vertex is *served* when its BSDF's lobe is known well enough to tabulate: a diffuse surface, and a
smooth plastic's diffuse base under its mirror coat, follow the clamped cosine around the normal; a
rough conductor a glossy lobe (GGX-shaped, with its tails) around the mirror direction of ``wi``; a
rough plastic a mixture of the two (``GLOSSY_SHARE_PLASTIC`` glossy); Mitsuba's ``principled`` a
mixture between the plastic's and the conductor's by ``metallic``; a ``blendbsdf`` of two served BSDFs
the mixture of their lobes. The glossy lobe of roughness ``alpha`` is ``1 / (1 + k (1 - r.w))^2`` with
``k = GLOSSY_SHARPNESS / alpha^2``, rounded to a power of two so that BSDFs of similar roughness share
one table, and capped at the sharpest lobe the tables' bins resolve (``resolvable_sharpness``). The adapters ``twosided``, ``bumpmap``, ``normalmap`` and ``mask`` pass their nested BSDF's
lobe on. A BSDF with a smooth part whose lobe is not known (dielectrics' rough surfaces, procedurally
textured roughness, two different sides, measured BSDFs, ...) gets ``generic_lobe``: the cosine where
it only reflects, the map alone where it also transmits. Delta and null BSDFs are not served: they take
no emitter samples, as in Mitsuba's ``path``. The lobe only shapes the sampling density; the PDF stays
exact whatever it is, because sampling and ``pdf`` read the same tables.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import drjit as dr
import mitsuba as mi
import numpy as np

from ..core import ProductWarp
from .drjit_product import DrJitProductWarp

#: ``k alpha^2`` of the glossy lobe ``1 / (1 + k (1 - cos t))^2`` (``rust/src/product.rs``): GGX of
#: roughness ``alpha`` in the reflected angle ``t`` (twice the half-vector's) for ``k = 1 / (2 alpha^2)``.
GLOSSY_SHARPNESS = 0.5
#: Sharpness limits: below 1 a lobe covers the hemisphere (the cosine does as well), above 4096
#: (about 1 degree) the lobe is far narrower than the cells and bins that resolve it.
SHARPNESS_RANGE = (1.0, 4096.0)
#: The sharpest glossy table worth building at 9 normal bins per face (``resolvable_sharpness``).
RESOLVED_SHARPNESS_AT_9_BINS = 512.0
#: The glossy shares of the mixtures. Measured (docs/SH_PATH.md, relMSE of envmap's on the held-out
#: metals scene): a conductor's glossy lobe alone 0.559-0.563, three quarters 0.568, half 0.582, the
#: cosine alone 0.650. (With a von Mises-Fisher lobe, whose tails fall too fast for GGX's, the glossy
#: lobe alone lost to the cosine alone: 0.70.)
GLOSSY_SHARE_CONDUCTOR = 1.0
GLOSSY_SHARE_PLASTIC = 0.25
#: Mitsuba's defaults where a BSDF does not state its roughness.
DEFAULT_ALPHA = 0.1
#: A map is *sun-dominated* where its brightest texels covering ``SUN_SOLID_ANGLE`` of the sphere (a cap
#: of about 3.6 degrees) hold at least ``SUN_POWER_SHARE`` of its power. The shipped maps are far from
#: the line: the two suns 0.65 and 0.97, the studio, museum and blocky maps 0.005-0.052.
SUN_SOLID_ANGLE = 1e-3
SUN_POWER_SHARE = 0.5


@dataclass(frozen=True)
class Lobe:
    """A served BSDF's lobe: ``glossy`` is the glossy share of the mixture (0: cosine only, 1: glossy
    only), ``sharpness`` the glossy lobe's (``None`` where ``glossy`` is 0). ``map_only``: no lobe at
    all, the map's (compensated) radiance alone, the tables' normal-free bin (``generic_lobe``)."""

    glossy: float
    sharpness: float | None
    map_only: bool = False


#: The lobe of a BSDF that lights from both sides and whose shape is unknown.
MAP_ONLY = Lobe(0.0, None, map_only=True)


def sharpness_of(alpha: float) -> float:
    """The table sharpness for GGX/Beckmann roughness ``alpha``: ``GLOSSY_SHARPNESS / alpha^2``
    rounded to a power of two, within ``SHARPNESS_RANGE``."""
    k = GLOSSY_SHARPNESS / max(alpha, 1e-4) ** 2
    k = 2.0 ** round(math.log2(k))
    return float(min(max(k, SHARPNESS_RANGE[0]), SHARPNESS_RANGE[1]))


def resolvable_sharpness(bins: int) -> float:
    """The sharpest glossy lobe whose table differs from a sharper one's, for ``bins`` normal bins per
    cube-map face: a bin's lobe is the glossy lobe smoothed over the bin (``k / (1 + k s^2)`` with ``s``
    0.7 times the bin's and a patch group's radius, ``rust/src/product.rs``), which saturates at
    ``1 / s^2``, about 80 at 9 bins, and ``s`` shrinks as ``1 / bins``. At 9 bins, tables capped at 256,
    512 and 4096 measured alike on conductors of alpha 0.01-0.06 (docs/SH_PATH.md); 512 keeps a factor
    of two. Sharper lobes share that table: less build time and memory for near-mirrors."""
    if isinstance(bins, bool) or not isinstance(bins, int) or bins < 1:
        raise ValueError(f"bins: {bins!r} must be a positive integer")
    k = RESOLVED_SHARPNESS_AT_9_BINS * (bins / 9.0) ** 2
    return float(min(2.0 ** math.ceil(math.log2(k)), SHARPNESS_RANGE[1]))


def _parameter(params, name: str) -> tuple[bool, float | None]:
    """Whether a BSDF has the parameter ``name``, and its value: a uniform texture's (``name.value``), a
    plain float's (``name``) or a bitmap's mean (``name.data``: the lobe only shapes the sampling
    density, so one value for the whole surface costs efficiency where it varies, never correctness);
    ``None`` for a procedural texture."""
    keys = set(params.keys())
    for key in (name + ".value", name, name + ".data"):
        if key in keys:
            return True, float(np.mean(np.array(params[key])))
    return any(k.startswith(name + ".") for k in keys), None


def _roughness(params, prefix: str) -> float | None:
    """The roughness that shapes a BSDF's tabulated lobe: ``alpha`` (or the mean of ``alpha_u`` and
    ``alpha_v``), ``DEFAULT_ALPHA`` if the BSDF gives none, ``None`` if it is procedural (``generic_lobe``
    then gives the BSDF its lobe)."""
    has, alpha = _parameter(params, prefix + "alpha")
    if has:
        return alpha
    (has_u, u), (has_v, v) = _parameter(params, prefix + "alpha_u"), _parameter(params, prefix + "alpha_v")
    if has_u or has_v:
        return 0.5 * (u + v) if u is not None and v is not None else None
    return DEFAULT_ALPHA


def _principled(params, prefix: str = "") -> Lobe | None:
    """Mitsuba's ``principled``: its specular lobe's roughness is ``roughness^2``; the glossy share
    runs from a plastic's (metallic 0) to a conductor's (metallic 1)."""
    (_, roughness), (_, metallic) = _parameter(params, prefix + "roughness"), _parameter(params, prefix + "metallic")
    if roughness is None or metallic is None:
        return None
    m = min(max(metallic, 0.0), 1.0)
    glossy = GLOSSY_SHARE_PLASTIC + (GLOSSY_SHARE_CONDUCTOR - GLOSSY_SHARE_PLASTIC) * m
    return Lobe(glossy, sharpness_of(max(roughness, 0.0) ** 2))


#: Mitsuba's adapters that hold one nested BSDF, and the prefix of its parameters. A mask's lobe is its
#: nested BSDF's whatever the opacity (the pass-through is a null interaction, never light-sampled).
WRAPPERS = {"TwoSided": "brdf_0.", "TwoSidedBRDF": "brdf_0.", "BumpMap": "nested_bsdf.", "NormalMap": "nested_bsdf.",
            "MaskBSDF": "nested_bsdf."}
#: A ``blendbsdf`` whose weight is procedural is served as an even mixture of its two lobes.
BLEND_WEIGHT_UNKNOWN = 0.5


def _nested_class(params, prefix: str) -> str | None:
    """The class of the BSDF whose parameters start with ``prefix`` (a nested BSDF, whose object Python
    cannot reach), told by its parameters' names; ``None`` where they do not say."""
    tail = {k[len(prefix):].split(".")[0] for k in params.keys() if k.startswith(prefix)}
    if tail == {"reflectance"}:
        return "SmoothDiffuse"
    if tail >= {"eta", "k"} and ("alpha" in tail or "alpha_u" in tail):
        return "RoughConductor"
    if "diffuse_reflectance" in tail:
        return "RoughPlastic" if "alpha" in tail else "SmoothPlastic"
    if tail >= {"roughness", "metallic", "base_color"}:
        return "Principled"
    if tail >= {"bsdf_0", "bsdf_1"}:
        return "BlendBSDF"
    if "nested_bsdf" in tail:
        return "MaskBSDF" if "opacity" in tail else "NormalMap" if "normalmap" in tail else "BumpMap"
    if tail and tail <= {"brdf_0", "brdf_1"}:
        return "TwoSidedBRDF"
    return None


def _blend(a: Lobe, b: Lobe, weight: float) -> Lobe:
    """The lobe of ``(1 - weight) a + weight b`` (Mitsuba's ``blendbsdf``): the glossy shares mix; one
    glossy sharpness is tabulated per lobe, the one of the part with the larger glossy share."""
    w = min(max(weight, 0.0), 1.0)
    ga, gb = (1.0 - w) * a.glossy, w * b.glossy
    if ga + gb <= 0.0:
        return Lobe(0.0, None)
    return Lobe(ga + gb, a.sharpness if ga >= gb else b.sharpness)


def _lobe_at(params, name: str | None, prefix: str) -> Lobe | None:
    """The lobe of the BSDF of class ``name`` whose parameters start with ``prefix``."""
    if name in WRAPPERS:
        if name.startswith("TwoSided") and any(k.startswith(prefix + "brdf_1.") for k in params.keys()):
            return None  # two different sides: a lobe would fit one only (generic_lobe gives the cosine)
        inner = prefix + WRAPPERS[name]
        return _lobe_at(params, _nested_class(params, inner), inner)
    if name in ("SmoothDiffuse", "SmoothPlastic"):
        # A smooth plastic's light-sampled part is its diffuse base (its coat is a mirror).
        return Lobe(0.0, None)
    if name == "Principled":
        return _principled(params, prefix)
    if name in ("RoughConductor", "RoughPlastic"):
        alpha = _roughness(params, prefix)
        if alpha is None:
            return None
        glossy = GLOSSY_SHARE_CONDUCTOR if name == "RoughConductor" else GLOSSY_SHARE_PLASTIC
        return Lobe(glossy, sharpness_of(alpha))
    if name == "BlendBSDF":
        parts = [_lobe_at(params, _nested_class(params, prefix + p), prefix + p) for p in ("bsdf_0.", "bsdf_1.")]
        if None in parts:
            return None
        _, weight = _parameter(params, prefix + "weight")
        return _blend(parts[0], parts[1], BLEND_WEIGHT_UNKNOWN if weight is None else weight)
    return None


def lobe_of(bsdf) -> Lobe | None:
    """The lobe of a Mitsuba BSDF, or ``None`` where ``sh_path`` does not serve it. The adapters
    ``twosided``, ``bumpmap``, ``normalmap`` and ``mask`` get their nested BSDF's lobe around the
    unperturbed shading frame (it only shapes the sampling density); a ``blendbsdf`` of two served BSDFs
    the mixture of theirs (``_blend``)."""
    return _lobe_at(mi.traverse(bsdf), bsdf.class_name(), "")


def generic_lobe(bsdf) -> Lobe | None:
    """The lobe of a BSDF that ``lobe_of`` does not know (a dielectric's rough surface, a procedural
    roughness, two different sides, a blend with a mirror part, a measured or hair BSDF): the clamped
    cosine where it only reflects, the map alone where it also transmits smoothly (light from both
    sides), ``None`` where it has no smooth part (delta and null BSDFs take no emitter samples). Either
    is a safe sampling density: sampling and PDF read the same tables, and BSDF sampling covers what the
    lobe leaves dim (MIS). Against the scene's own emitter sampling it gains what the product emitter
    gains under Mitsuba's ``path`` (its cosine and its compensation) or, with the map alone, what the
    compensation gains."""
    flags = bsdf.flags()
    if not mi.has_flag(flags, mi.BSDFFlags.Smooth):
        return None
    transmits = mi.has_flag(flags, mi.BSDFFlags.DiffuseTransmission) or mi.has_flag(flags, mi.BSDFFlags.GlossyTransmission)
    return MAP_ONLY if transmits else Lobe(0.0, None)


#: ``concentrated_power_share`` sums larger maps into blocks of texels, at most this many rows (and
#: twice as many columns) of them: a block of a map that size spans 2.4e-5 of the sphere at most, far
#: below ``SUN_SOLID_ANGLE``, so a sun's power stays within the brightest blocks.
SUN_BLOCK_ROWS = 512


def concentrated_power_share(lum: np.ndarray, solid_angle: float = SUN_SOLID_ANGLE) -> float:
    """The share of a lat-long map's power (luminance times solid angle; ``lum`` of shape ``(H, W)``,
    negative texels taken as 0) held by its brightest texels that together cover ``solid_angle`` of
    the sphere (a fraction of ``4 pi``); 0 for a map without light. Maps of more than
    ``SUN_BLOCK_ROWS`` rows are summed into blocks first, one band of rows at a time (an 8192x4096
    map took 0.16 s and a few MiB beyond the map here)."""
    lum = np.asarray(lum)
    h, w = lum.shape
    sines = np.sin((np.arange(h) + 0.5) * (np.pi / h))  # a texel's solid angle, up to a constant
    fh, fw = -(-h // SUN_BLOCK_ROWS), -(-w // (2 * SUN_BLOCK_ROWS))
    cols = np.arange(0, w, fw)
    widths = np.diff(np.append(cols, w))
    power = np.empty((len(range(0, h, fh)), len(cols)))
    omega = np.empty_like(power)
    for i, r0 in enumerate(range(0, h, fh)):
        band = np.maximum(lum[r0:r0 + fh], 0.0) * sines[r0:r0 + fh, None]
        power[i] = np.add.reduceat(band.sum(axis=0), cols)
        omega[i] = sines[r0:r0 + fh].sum() * widths
    power, omega = power.ravel(), omega.ravel()
    total = power.sum()
    if not total > 0.0:
        return 0.0
    brightest = np.argsort(-(power / omega), kind="stable")
    covered = np.cumsum(omega[brightest])
    n = int(np.searchsorted(covered, solid_angle * covered[-1])) + 1
    return float(power[brightest[:n]].sum() / total)


class SceneLobes:
    """The product tables of one scene's environment and the lobes of its BSDFs.

    ``served``: ``(bsdf, glossy share, offset)`` per served BSDF, ``offset`` selecting its glossy
    table in ``warp`` (the cosine table is offset 0; -1 for the map alone, ``MAP_ONLY``);
    ``bsdf_table`` the same by the BSDFs' Dr.Jit registry ids, for one read per vertex. BSDFs that
    ``lobe_of`` does not know are served with ``generic_lobe`` (``generic`` counts them); ``unserved``
    are those without a smooth part, which take no emitter samples. ``warp`` is ``None`` where nothing
    is served (no environment map, or no BSDF with a smooth part)."""

    def __init__(self, scene, bins: int, cells: int, epsilon: float, compensation: float):
        from .sh_envmap import data_luminance

        self.env = scene.environment()
        emitters = list(scene.emitters())
        self.n_emitters = len(emitters)
        self.env_index = next((i for i, e in enumerate(emitters) if e.is_environment()), None)
        self.served, self.unserved, self.generic = [], [], 0
        #: Whether some shape's BSDF is out of this object's sight (instances): its vertices then take
        #: the scene's own emitter sampling.
        self.unlisted = False
        self.shares = set()
        self.bsdf_table, self.bsdf_ids = None, 0
        self.warp = None
        #: ``concentrated_power_share`` of the map (0 where nothing is served).
        self.sun_share = 0.0
        if self.env is None or self.env_index is None:
            return
        params = mi.traverse(self.env)
        if "data" not in params:
            return  # an environment that is not a map (constant, sunsky, ...): Mitsuba's path behaviour
        lobes, seen = [], set()
        for shape in scene.shapes():
            if shape.class_name() == "Instance":  # its shape group's BSDFs are out of Python's reach
                self.unlisted = True
                continue
            bsdf = shape.bsdf()
            if bsdf is None or id(bsdf) in seen:
                continue
            seen.add(id(bsdf))
            lobe = lobe_of(bsdf)
            if lobe is None:
                lobe = generic_lobe(bsdf)
                self.generic += lobe is not None
            if lobe is None:
                self.unserved.append(bsdf)
            else:
                lobes.append((bsdf, lobe))
        if not lobes:
            return
        try:
            lum = data_luminance(params["data"])
        except ValueError as e:
            raise ValueError(f"sh_path: the environment map {self.env.id()!r}: {e} (under Mitsuba's path such "
                             "a texel makes pixels inf or NaN)") from None
        self.sun_share = concentrated_power_share(lum)
        settings = dict(bins=bins, cell_rows=cells, epsilon=epsilon, compensation=compensation)
        cosine = ProductWarp(lum, **settings)  # (it checks the settings)
        cap = resolvable_sharpness(bins)
        lobes = [(bsdf, replace(lobe, sharpness=min(lobe.sharpness, cap)) if lobe.sharpness is not None else lobe)
                 for bsdf, lobe in lobes]
        sharpnesses = sorted({lobe.sharpness for _, lobe in lobes if lobe.sharpness is not None})
        # The glossy warps share the cosine warp's map tables: one map build for all lobes.
        glossy = [cosine.for_lobe(k) for k in sharpnesses]
        self.warp = DrJitProductWarp(cosine, stacked=glossy)
        # No f64 tables are kept (sh_path runs in JIT variants only): the render reads the float32 copies.
        self.warp.release_reference()
        self.sharpnesses = sharpnesses
        offset = {k: (i + 1) * self.warp.nbins for i, k in enumerate(sharpnesses)}
        self.served = [(bsdf, lobe.glossy, -1 if lobe.map_only else offset.get(lobe.sharpness, 0))
                       for bsdf, lobe in lobes]
        #: Whether some BSDF samples the map alone (then the traced code selects its bin).
        self.map_only = any(lobe.map_only for _, lobe in lobes)
        # Per BSDF registry id (Dr.Jit's id of the BSDF pointer): 1 + its glossy share (0: not served)
        # and its glossy table's offset (-1: the map alone), so that a vertex finds its lobe with one read.
        ids = [int(dr.reinterpret_array(mi.UInt32, mi.BSDFPtr(bsdf))[0]) for bsdf, _, _ in self.served]
        table = np.zeros((max(ids) + 1, 2), dtype=np.float32)
        for i, (_, g, off) in zip(ids, self.served):
            table[i] = (1.0 + g, off)
        self.bsdf_table = mi.Float(table.ravel())
        self.bsdf_ids = len(table)
        #: The glossy shares in use: which mixture components the traced code needs.
        self.shares = {lobe.glossy for _, lobe in lobes}
        self.to_world = self.env.world_transform()
        self.to_local = self.to_world.inverse()

    @property
    def needs_fallback(self) -> bool:
        """Whether some vertex may need Mitsuba's own emitter sampling: other emitters, or BSDFs out of
        sight (instances). (BSDFs that are not served have no smooth part: they take no emitter
        samples.)"""
        return self.warp is None or self.n_emitters > 1 or self.unlisted

    def describe(self) -> str:
        if self.warp is None:
            return "nothing served"
        return (f"{len(self.served)} BSDFs served ({self.generic} with a generic lobe), {len(self.unserved)} "
                f"without a smooth part; glossy sharpness "
                f"{self.sharpnesses}, float32 tables {self.table_mib:.0f} MiB; "
                f"{100 * self.sun_share:.1f} % of the map's power in {100 * SUN_SOLID_ANGLE:g} % of the sphere")

    @property
    def sun_dominated(self) -> bool:
        """Whether the map has a sun (``SUN_POWER_SHARE``)."""
        return self.sun_share >= SUN_POWER_SHARE

    @property
    def table_mib(self) -> float:
        """The float32 tables the render reads, in MiB."""
        return self.warp.nbytes / 2**20

"""
Path tracer with environment x BSDF-lobe sampling (:monosp:`sh_path`)
---------------------------------------------------------------------

.. pluginparameters::

 * - max_depth
   - |int|
   - Longest path, as Mitsuba's ``path``: 1 shows emitters only, 2 direct light, -1 no limit.
     (Default: -1)
 * - rr_depth
   - |int|
   - Path depth at which Russian roulette starts. (Default: 5)
 * - hide_emitters
   - |bool|
   - Hide directly visible emitters (the environment included). (Default: false)
 * - emitter_samples
   - |int|
   - Emitter samples at a path's first vertex (later vertices take one), combined with its BSDF
     sample by multi-sample MIS. (Default: automatic: 2 where the product tables serve the scene and
     the map has no sun, i.e. its brightest 0.1 % of the sphere holds less than half its power; 1
     elsewhere)
 * - product_bins, product_cells, epsilon, compensation
   - |int|, |int|, |float|, |float|
   - The product tables' settings, as ``sh_envmap``'s ``method="product"``.
     (Default: 9, 32, 1e-4, 0.5)

Mitsuba's ``path`` with two changes. First, at a vertex whose BSDF has a smooth part, the
environment's share of emitter sampling draws directions from the product of the map's radiance and
that BSDF's lobe *at this vertex* (``mitsuba_plugin.plugins.lobes``): the clamped cosine around the
normal (diffuse, smooth plastic), a glossy lobe around the mirror direction of ``wi`` for the BSDF's
roughness (rough conductor), or their mixture (rough plastic, principled, blends of these). A BSDF
whose lobe it does not know (rough dielectric, procedural roughness, ...) gets a generic one: the
cosine where it only reflects, the map alone where it also transmits. Emitter and BSDF samples are
combined by the power heuristic as in ``path``, with the exact PDF of the product tables
(``rust/src/product.rs``: cells by the seed's clamped splits, so no direction where the map has light
goes unsampled). Second, the
first vertex may take more than one emitter sample (``emitter_samples``), stratified in the walk's
first dimension: each weighs ``1 / n``, and the power heuristic weighs the light strategy by ``n``
times its density (Veach's multi-sample MIS).
A second light sample costs a shadow ray and a walk; under maps without a sun it took 12-20 % more
time and 17-28 % less error at equal samples, under a sun it bought 2-4 % (docs/SH_PATH.md).

Everything else is ``path``: area lights are sampled by the scene as before, delta and null BSDFs
take no emitter samples, and vertices of instanced shapes (whose BSDFs Python cannot see) sample every
emitter as ``path`` does. The scene's emitter may be Mitsuba's ``envmap`` or ``sh_envmap``; the tables are built from
its ``data`` when a render starts (and again when the data changed). Scenes without an environment
map render as with ``path``. JIT variants only (``llvm_ad_*``, ``cuda_ad_*``, not polarized): in
scalar and polarized variants, use Mitsuba's ``path``.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from .drjit_warp import is_jit
from .lobes import SceneLobes
from .variants import variant_class
from .sh_envmap import (DEFAULT_PRODUCT_BINS, DEFAULT_PRODUCT_CELLS, DEFAULT_PRODUCT_COMPENSATION,
                        DEFAULT_PRODUCT_EPSILON, float_property, integer_property)

#: How many scenes' tables one integrator keeps (each is tens of MiB).
CACHED_SCENES = 4
#: Emitter samples at a path's first vertex by default (every later vertex takes one): where the map
#: has no sun, and where it has one (``lobes.SUN_POWER_SHARE``). docs/SH_PATH.md, "Two emitter samples
#: at the first vertex".
FIRST_VERTEX_SAMPLES = 2
FIRST_VERTEX_SAMPLES_SUN = 1
#: Mitsuba's ``path``: the Russian roulette survival probability is capped here.
RR_CAP = 0.95


def mis_weight(a, b):
    """The power heuristic, as Mitsuba's ``path`` (0 where both densities are 0)."""
    a2, b2 = dr.square(a), dr.square(b)
    w = a2 / (a2 + b2)
    return dr.select(dr.isfinite(w), w, 0.0)


def light_sample_weight(light_pdf, bsdf_pdf, delta, count):
    """The MIS weight of one of ``count`` light samples taken at a vertex beside its one BSDF sample,
    over ``count`` (Veach's multi-sample power heuristic: the light strategy's density counts
    ``count`` times); 1 / ``count`` for a delta emitter's sample, which BSDF sampling cannot find."""
    return dr.select(delta, 1.0, mis_weight(count * light_pdf, bsdf_pdf)) / count


def mirror(wi):
    """The mirror direction of the local ``wi`` about the shading normal (on ``wi``'s side)."""
    return mi.Vector3f(-wi.x, -wi.y, wi.z)


def cosine_axis(lobes, si):
    """The map-frame axis of a vertex's cosine lobe: the shading normal on ``wi``'s side."""
    return lobes.to_local @ si.to_world(mi.Vector3f(0.0, 0.0, dr.select(si.wi.z < 0, -1.0, 1.0)))


def glossy_axis(lobes, si):
    """The map-frame axis of a vertex's glossy lobe: ``wi``'s mirror direction."""
    return lobes.to_local @ si.to_world(mirror(si.wi))


def lobe_bins(lobes, si, offset):
    """The product tables' bins of a vertex's two lobes: the cosine lobe's, and the glossy lobe's in the
    table at ``offset``. All a vertex's sampling and PDFs need of it, before and after its BSDF sample.
    Where every served BSDF uses one kind of lobe, only its axis is binned (the other bin is never
    read) and it stands for both."""
    b_cos = lobes.warp.bin_of(cosine_axis(lobes, si)) if lobes.shares != {1.0} else None
    b_gl = lobes.warp.bin_of(glossy_axis(lobes, si)) + offset if lobes.shares != {0.0} else None
    return (b_gl if b_cos is None else b_cos), (b_cos if b_gl is None else b_gl)


def mixture_pdf(lobes, bins, glossy, d_local, active):
    """PDF (solid angle) of the map-frame direction ``d_local`` under the mixture
    ``(1 - glossy) cosine + glossy glossy`` of the lobes in ``bins`` (``lobe_bins``). Components no served
    BSDF uses are left out of the traced code."""
    warp, shares = lobes.warp, lobes.shares
    b_cos, b_gl = bins
    # The direction is located once; each component then reads its bin's density of the cell.
    at = warp.located(d_local, active)
    p_cos = warp.pdf_at(at, b_cos, active & (glossy < 1.0)) if shares != {1.0} else mi.Float(0.0)
    p_gl = warp.pdf_at(at, b_gl, active & (glossy > 0.0)) if shares != {0.0} else mi.Float(0.0)
    return dr.select(glossy <= 0.0, p_cos, dr.select(glossy >= 1.0, p_gl, mix(glossy, p_gl, p_cos)))


def mix(glossy, p_gl, p_cos):
    """The mixture's density from its components' (one expression for ``mixture_pdf`` and
    ``sample_lobe``, so that both round alike)."""
    return dr.fma(glossy, p_gl - p_cos, p_cos)


def sample_lobe(lobes, bins, glossy, u_lobe, u_dir, active):
    """A world direction from the vertex's mixture lobe (``bins`` from ``lobe_bins``) times the map
    (``u_lobe`` picks the component, ``u_dir`` the direction) and its PDF, exactly ``mixture_pdf`` of the
    direction as a BSDF sample that escapes will see it (``lobes.to_local @ d``)."""
    warp, xf, back = lobes.warp, lobes.to_world, lobes.to_local
    b_cos, b_gl = bins
    use_glossy = u_lobe < glossy
    _, d, p_chosen, at = warp.sample_located(dr.select(use_glossy, b_gl, b_cos), u_dir, active,
                                             forward=lambda v: xf @ v, back=lambda v: back @ v)
    # The other component's density at the same direction (where the mixture has two; the sample has
    # located it already), combined as mixture_pdf combines them; left out where no served BSDF mixes.
    if not lobes.shares - {0.0, 1.0}:
        return d, p_chosen
    mixed = active & (glossy > 0.0) & (glossy < 1.0)
    p_other = warp.pdf_at(at, dr.select(use_glossy, b_cos, b_gl), mixed)
    p_gl = dr.select(use_glossy, p_chosen, p_other)
    p_cos = dr.select(use_glossy, p_other, p_chosen)
    return d, dr.select(mixed, mix(glossy, p_gl, p_cos), p_chosen)


def environment_selection(lobes, scene, active):
    """The probability that the scene's emitter sampling picks the environment: Mitsuba's own
    (``scene.pdf_emitter``, which follows the emitters' ``sampling_weight``), read in the kernel so that
    it stays the scene's after any update; 1 where the environment is the only emitter."""
    if lobes.n_emitters == 1:
        return mi.Float(1.0)
    return scene.pdf_emitter(mi.UInt32(lobes.env_index), active)


def make_integrator(props: mi.Properties):
    """``sh_path``'s constructor for ``mi.register_integrator``: a clear error in scalar variants."""
    if not is_jit():
        raise RuntimeError(f"sh_path: the variant {mi.variant()!r} is not a JIT variant; sh_path runs in "
                           "llvm_ad_* and cuda_ad_* variants (use Mitsuba's path in scalar variants)")
    if mi.is_polarized:
        raise RuntimeError(f"sh_path: the variant {mi.variant()!r} is polarized, which sh_path does not "
                           "support (use Mitsuba's path)")
    return integrator_class()(props)


def integrator_class() -> type:
    """The integrator class of the active variant (``mi.SamplingIntegrator`` differs per variant)."""
    return variant_class("SHPathIntegrator", mi.SamplingIntegrator, SHPathMethods)


class SHPathMethods:
    """The methods of ``sh_path``'s integrator class (copied onto the variant's subclass)."""

    def __init__(self, props: mi.Properties):
        mi.SamplingIntegrator.__init__(self, props)
        self.max_depth = integer_property("max_depth", props.get("max_depth", -1))
        self.rr_depth = integer_property("rr_depth", props.get("rr_depth", 5))
        if self.max_depth < -1:
            raise ValueError(f"max_depth: {self.max_depth} must be -1 (no limit) or at least 0")
        if self.rr_depth <= 0:
            raise ValueError(f"rr_depth: {self.rr_depth} must be positive")
        self.hide_emitters = bool(props.get("hide_emitters", False))
        #: Emitter samples at the first vertex; None: automatic (``first_vertex_samples``).
        self.emitter_samples = None
        if "emitter_samples" in props:
            self.emitter_samples = integer_property("emitter_samples", props.get("emitter_samples"))
            if self.emitter_samples < 1:
                raise ValueError(f"emitter_samples: {self.emitter_samples} must be at least 1")
        self.settings = dict(
            bins=integer_property("product_bins", props.get("product_bins", DEFAULT_PRODUCT_BINS)),
            cells=integer_property("product_cells", props.get("product_cells", DEFAULT_PRODUCT_CELLS)),
            epsilon=float_property("epsilon", props.get("epsilon", DEFAULT_PRODUCT_EPSILON)),
            compensation=float_property("compensation", props.get("compensation", DEFAULT_PRODUCT_COMPENSATION)),
        )
        self._lobes = None  # the tables of the scene being rendered
        self._cache = {}  # key -> SceneLobes of the last few scenes rendered

    # -- set-up, on the host, before the kernel is traced ------------------------------------------
    def prepare_lobes(self, scene) -> SceneLobes:
        """The scene's product tables, built on the first render and again when the environment's
        data or its transform changed; the tables of the last ``CACHED_SCENES`` scenes are kept, so
        that one integrator can render several scenes in turn."""
        env = scene.environment()
        key = (id(scene), id(env))
        if env is not None:
            params = mi.traverse(env)
            if "data" in params:
                # An update of the map replaces its Dr.Jit variable. (Stale tables would cost
                # efficiency only: sampling and PDF read the same tables, so renders stay unbiased.)
                data = params["data"]
                key += (data.array.index, tuple(data.shape), str(env.world_transform()))
        if key not in self._cache:
            # Entries of the same scene with older data go first, then the oldest.
            for old in [k for k in self._cache if k[:2] == key[:2]] + list(self._cache)[:-CACHED_SCENES + 1]:
                self._cache.pop(old, None)
            self._cache[key] = SceneLobes(scene, **self.settings)
        self._lobes = self._cache[key]
        return self._lobes

    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        self.prepare_lobes(scene)
        return mi.SamplingIntegrator.render(self, scene, sensor, seed, spp, develop, evaluate)

    def first_vertex_samples(self, lobes: SceneLobes) -> int:
        """The emitter samples a path takes at its first vertex: ``emitter_samples`` where given, else
        two where product tables serve the scene under a map without a sun and one elsewhere. A
        second light sample costs a shadow ray and a walk; it pays where light sampling's variance
        is a large part of the image's, and under a sun it is not (docs/SH_PATH.md)."""
        if self.emitter_samples is not None:
            return self.emitter_samples
        if lobes.warp is None:
            return 1
        return FIRST_VERTEX_SAMPLES_SUN if lobes.sun_dominated else FIRST_VERTEX_SAMPLES

    # -- the per-vertex pieces -----------------------------------------------------------------
    @staticmethod
    def _served(lobes, bsdf_ptr):
        """Per lane: whether the BSDF is served, its glossy share, its glossy table's offset and whether
        it samples the map alone (one read of the scene's table by the BSDF's registry id)."""
        ids = dr.reinterpret_array(mi.UInt32, bsdf_ptr)
        entry = dr.gather(mi.Vector2f, lobes.bsdf_table, ids, ids < lobes.bsdf_ids)
        return entry.x > 0.5, dr.maximum(entry.x - 1.0, 0.0), mi.UInt32(dr.maximum(entry.y, 0.0)), entry.y < 0.0

    # The light PDF of a product direction (an attribute, so that a test can give a wrong one).
    _mixture_pdf = staticmethod(mixture_pdf)

    def _sample_product(self, lobes, scene, si, bins, glossy, u_lobe, u_dir, active):
        """An environment direction from the vertex's mixture lobe, its light-sampling PDF (times
        the environment's selection probability) and the radiance weight (radiance over PDF,
        0 where occluded)."""
        d, p_mix = sample_lobe(lobes, bins, glossy, u_lobe, u_dir, active)
        pdf = p_mix * environment_selection(lobes, scene, active)
        visible = active & ~scene.ray_test(si.spawn_ray(d), active)
        si_env = dr.zeros(mi.SurfaceInteraction3f)
        si_env.wi = -d
        si_env.wavelengths = si.wavelengths
        radiance = lobes.env.eval(si_env, visible)
        weight = dr.select(visible & (pdf > 0), radiance / pdf, 0.0)
        return d, pdf, weight

    @dr.syntax
    def _emitter_sample(self, lobes, scene, si, served, bins, glossy, u_em, u_lobe, active_em):
        """One emitter sample at the vertex: from the product tables where the vertex is served and
        the environment is the emitter chosen, from the scene's emitter sampling elsewhere. Its
        direction, PDF, whether it is a delta emitter's, and its weight (radiance over PDF, 0 where
        occluded)."""
        em_d = mi.Vector3f(0.0)
        em_pdf_s = mi.Float(0.0)
        em_delta = mi.Bool(False)
        em_weight = mi.Spectrum(0.0)
        use_product = mi.Bool(False)
        if lobes.warp is not None:
            if lobes.n_emitters > 1:
                index, _, u_rest = scene.sample_emitter(u_em.x, active_em & served)
                use_product = active_em & served & (index == lobes.env_index)
                u_dir = mi.Point2f(u_rest, u_em.y)
            else:
                use_product = active_em & served
                u_dir = mi.Point2f(u_em)
            # Branches (here and for the escape PDF in sample()): a packet with no lane that needs the
            # walk skips it, as Mitsuba's own emitter calls skip emitters no lane needs.
            if use_product:
                em_d, em_pdf_s, em_weight = self._sample_product(lobes, scene, si, bins, glossy,
                                                                 u_lobe, u_dir, use_product)
        if lobes.needs_fallback:
            scene_em = active_em & ~use_product
            ds_em, w_em = scene.sample_emitter_direction(si, u_em, True, scene_em)
            em_d = dr.select(scene_em, ds_em.d, em_d)
            em_pdf_s = dr.select(scene_em, ds_em.pdf, em_pdf_s)
            em_delta = scene_em & ds_em.delta
            em_weight = dr.select(scene_em, w_em, em_weight)
        return em_d, em_pdf_s, em_delta, em_weight

    # -- the path tracer -----------------------------------------------------------------------
    @dr.syntax
    def sample(self, scene, sampler, ray, medium=None, active=True):
        if dr.hint(self.max_depth == 0, mode="scalar"):
            return mi.Spectrum(0.0), mi.Bool(False), []  # as path: nothing, not even emitters
        # render() built the tables on the host; a direct call of sample() builds them here.
        lobes = self._lobes if self._lobes is not None else self.prepare_lobes(scene)
        has_product = lobes.warp is not None
        fallback = lobes.needs_fallback
        max_depth = self.max_depth if self.max_depth >= 0 else 0xFFFFFFFF
        bsdf_ctx = mi.BSDFContext()

        ray = mi.Ray3f(dr.detach(ray))
        depth = mi.UInt32(0)
        result = mi.Spectrum(0.0)
        throughput = mi.Spectrum(1.0)
        eta = mi.Float(1.0)
        active = mi.Bool(active)
        valid_ray = mi.Bool((not self.hide_emitters) and scene.environment() is not None)
        prev_si = dr.zeros(mi.Interaction3f)
        prev_bsdf_pdf = mi.Float(1.0)
        prev_bsdf_delta = mi.Bool(True)
        # The previous vertex's product lobe (for the MIS weight of a BSDF sample that escapes): its
        # two bins and the glossy share.
        prev_served = mi.Bool(False)
        prev_b_cos = mi.UInt32(0)
        prev_b_gl = mi.UInt32(0)
        prev_glossy = mi.Float(0.0)
        # Emitter samples at the first vertex; where it is one, no count is traced at all.
        n_first = self.first_vertex_samples(lobes)
        split = n_first > 1

        while active:
            si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=(depth == 0))

            # ---- emission that the BSDF sample found ------------------------------------------
            emitter = si.emitter(scene)  # null where no emitter was hit: its eval and pdf give 0
            hit_emitter = mi.Bool(active)
            if self.hide_emitters:
                hit_emitter &= depth > 0
            ds = mi.DirectionSample3f(scene, si, prev_si)
            em_pdf = mi.Float(0.0)
            search = hit_emitter & ~prev_bsdf_delta
            by_product = search & prev_served & ~si.is_valid() if has_product else mi.Bool(False)
            if fallback:
                em_pdf = scene.pdf_emitter_direction(prev_si, ds, search & ~by_product)
            if has_product:
                if by_product:  # a branch, as the product sample's (_emitter_sample)
                    em_pdf = dr.select(by_product, self._mixture_pdf(
                        lobes, (prev_b_cos, prev_b_gl), prev_glossy, lobes.to_local @ ray.d, by_product)
                        * environment_selection(lobes, scene, by_product), em_pdf)
            # (The previous vertex was the first where depth is 1: see n_first below.)
            mis_bsdf = mis_weight(prev_bsdf_pdf, em_pdf * dr.select(depth == 1, float(n_first), 1.0)
                                  if split else em_pdf)
            result = dr.select(hit_emitter, dr.fma(throughput, emitter.eval(si, hit_emitter & (prev_bsdf_pdf > 0))
                                                   * mis_bsdf, result), result)

            active_next = ((depth + 1) < max_depth) & si.is_valid()
            bsdf = si.bsdf(ray)

            # ---- emitter sampling ----------------------------------------------------------
            can_em = active & active_next & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
            active_em = mi.Bool(can_em)
            u_em = sampler.next_2d()
            u_lobe = sampler.next_1d()
            if split:
                # The first vertex's samples are stratified in the walk's first dimension (sample k
                # in [k/n, (k+1)/n)), which picks the cell: each is unbiased for its stratum, so the
                # MIS weights stay those of n independent samples (docs/SH_PATH.md).
                u_em = mi.Point2f(dr.select(depth == 0, u_em.x * (1.0 / n_first), u_em.x), u_em.y)
            served = mi.Bool(False)
            glossy = mi.Float(0.0)
            bins = (mi.UInt32(0), mi.UInt32(0))
            if has_product:
                served, glossy, offset, map_only = self._served(lobes, si.bsdf())
                served &= active_next
                bins = lobe_bins(lobes, si, offset)
                if dr.hint(lobes.map_only, mode="scalar"):
                    # The tables' normal-free bin: the map's compensated radiance alone.
                    bins = tuple(dr.select(map_only, lobes.warp.nbins - 1, b) for b in bins)
            em_d, em_pdf_s, em_delta, em_weight = self._emitter_sample(
                lobes, scene, si, served, bins, glossy, u_em, u_lobe, active_em)
            active_em &= em_pdf_s != 0.0
            wo = si.to_local(em_d)

            # ---- BSDF evaluation and sampling ---------------------------------------------------
            u_bsdf1 = sampler.next_1d()
            u_bsdf2 = sampler.next_2d()
            bsdf_val, bsdf_pdf, bsdf_sample, bsdf_weight = bsdf.eval_pdf_sample(
                bsdf_ctx, si, wo, u_bsdf1, u_bsdf2, active_next)
            # The first vertex takes `n_first` emitter samples: each weighs 1 / n_first, and the power
            # heuristic sees the light strategy's density times its count (Veach's multi-sample MIS),
            # here and where the BSDF sample finds an emitter.
            if split:
                n_em = dr.select(depth == 0, float(n_first), 1.0)
                mis_em = light_sample_weight(em_pdf_s, bsdf_pdf, em_delta, n_em)
            else:
                mis_em = dr.select(em_delta, 1.0, mis_weight(em_pdf_s, bsdf_pdf))
            result = dr.select(active_em, dr.fma(throughput, bsdf_val * em_weight * mis_em, result), result)
            for k in range(1, n_first):
                u_em_k = sampler.next_2d()
                u_lobe_k = sampler.next_1d()
                u_em_k = mi.Point2f((u_em_k.x + k) * (1.0 / n_first), u_em_k.y)
                extra = can_em & (depth == 0)
                if extra:
                    d_k, pdf_k, delta_k, weight_k = self._emitter_sample(
                        lobes, scene, si, served, bins, glossy, u_em_k, u_lobe_k, extra)
                    extra &= pdf_k != 0.0
                    val_k, bsdf_pdf_k = bsdf.eval_pdf(bsdf_ctx, si, si.to_local(d_k), extra)
                    mis_k = light_sample_weight(pdf_k, bsdf_pdf_k, delta_k, n_first)
                    result = dr.select(extra, dr.fma(throughput, val_k * weight_k * mis_k, result), result)

            ray = si.spawn_ray(si.to_world(bsdf_sample.wo))
            throughput *= bsdf_weight
            eta *= bsdf_sample.eta
            valid_ray |= active & si.is_valid() & ~mi.has_flag(bsdf_sample.sampled_type, mi.BSDFFlags.Null)

            prev_si = mi.Interaction3f(si)
            prev_bsdf_pdf = bsdf_sample.pdf
            prev_bsdf_delta = mi.has_flag(bsdf_sample.sampled_type, mi.BSDFFlags.Delta)
            if has_product:
                prev_served = served
                prev_b_cos, prev_b_gl = bins
                prev_glossy = glossy

            # ---- Russian roulette, as path --------------------------------------------------
            depth[si.is_valid()] += 1
            throughput_max = dr.max(throughput)
            rr_prob = dr.minimum(throughput_max * dr.square(eta), RR_CAP)
            rr_active = depth >= self.rr_depth
            rr_continue = sampler.next_1d() < rr_prob
            throughput[rr_active] *= dr.rcp(dr.detach(rr_prob))
            active = active_next & (~rr_active | rr_continue) & (throughput_max != 0.0)

        return dr.select(valid_ray, result, 0.0), valid_ray, []

    def aov_names(self):
        return []

    def to_string(self):
        lobes = self._lobes.describe() if self._lobes is not None else "tables not built yet"
        if self._lobes is not None:
            samples = f"{self.first_vertex_samples(self._lobes)}"
        else:
            samples = "automatic" if self.emitter_samples is None else f"{self.emitter_samples}"
        return (f"SHPathIntegrator[max_depth = {self.max_depth}, rr_depth = {self.rr_depth}, "
                f"hide_emitters = {self.hide_emitters}, emitter_samples = {samples}, {lobes}]")

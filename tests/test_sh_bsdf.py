"""The `sh_bsdf` BSDF wrapper: Mitsuba's chi-square test, the Dr.Jit walk against the Rust warp, the
fallback, bad properties, and render z-tests against the unwrapped BSDFs.

False alarms: each chi-square test runs at Mitsuba's default significance 0.01 (the probability that a
correct sampler fails it, for a random seed); with the 8 accepting cases here a correct implementation
fails one with probability at most 8 %. The seeds are fixed (ChiSquareTest's seed 0), so the outcome is
reproducible and was checked. The render z-tests are Bonferroni-corrected to a family-wise false-alarm
rate of ALPHA = 1e-3 per comparison (4 comparisons: at most 0.4 %). Each rejection test is the same test
fed a wrong sampler, and must reject it.
"""

import math

import numpy as np
import pytest

import stats_support
from emitter_support import map_file, use_variant, vec_to_numpy
from stats_support import RES, biased

GGX = '<string name="distribution" value="ggx"/>'


def wi_at(cos_theta: float, azimuth_leaves: int, depth: int = 7) -> list:
    """Incident direction with the given cosine and an azimuth of a whole number of warp leaves, so
    that the rotated leaves stay aligned with the chi-square bins (see `chi2_test`)."""
    phi = 2 * math.pi * azimuth_leaves / 2**depth
    s = math.sqrt(max(0.0, 1 - cos_theta**2))
    return [s * math.cos(phi), s * math.sin(phi), cos_theta]


def chi2_test(mi, nested_xml: str, wi, pdf_wi=None, extra: str = ""):
    """Mitsuba's own BSDF chi-square test (`BSDFAdapter` + `ChiSquareTest`), as in its BSDF test suite.
    The warp's PDF is piecewise constant on its leaves, and the test integrates the PDF per bin by the
    trapezoid rule, exact only where no leaf edge crosses a bin: at depth 7 with res=128 each leaf lies
    in one bin (128 bins in cos theta; 64 in phi, split by a leaf edge at their middle, where the
    16-point trapezoid grid has no node), and `wi_at` keeps that under the rotation by wi's azimuth.
    `pdf_wi`, if given, is the incident direction the PDF is evaluated for (a deliberately wrong PDF)."""
    xml = nested_xml + '<integer name="depth" value="7"/>' + extra
    sample_func, pdf_func = mi.chi2.BSDFAdapter("sh_bsdf", xml, wi=wi)
    if pdf_wi is not None:
        _, pdf_func = mi.chi2.BSDFAdapter("sh_bsdf", xml, wi=pdf_wi)
    chi2 = mi.chi2.ChiSquareTest(domain=mi.chi2.SphericalDomain(), sample_func=sample_func,
                                 pdf_func=pdf_func, sample_dim=3, res=128, ires=16)
    return chi2.run(), chi2.messages


CASES = {
    "diffuse": ('<bsdf type="diffuse"/>', wi_at(0.7, 5)),
    "diffuse-normal": ('<bsdf type="diffuse"/>', [0.0, 0.0, 1.0]),
    "ggx-0.1": (f'<bsdf type="roughconductor">{GGX}<float name="alpha" value="0.1"/></bsdf>', wi_at(0.8, 9)),
    "ggx-0.3-grazing": (f'<bsdf type="roughconductor">{GGX}<float name="alpha" value="0.3"/></bsdf>', wi_at(0.06, 40)),
    "roughplastic": ('<bsdf type="roughplastic"><float name="alpha" value="0.2"/></bsdf>', wi_at(0.5, 100)),
    "roughplastic-grazing": ('<bsdf type="roughplastic"><float name="alpha" value="0.1"/></bsdf>', wi_at(0.1, 64)),
    # Below the surface: twosided serves the back side as the mirror image, which is what sh_bsdf samples.
    "twosided-ggx-0.2-below": (f'<bsdf type="twosided"><bsdf type="roughconductor">{GGX}<float name="alpha" '
                               'value="0.2"/></bsdf></bsdf>', wi_at(-0.6, 20)),
    "twosided-diffuse-grazing-below": ('<bsdf type="twosided"><bsdf type="diffuse"/></bsdf>', wi_at(-0.05, 77)),
}


@pytest.fixture
def in_tmp(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # ChiSquareTest writes chi2_data.py on failure


# -- Mitsuba's chi-square test ------------------------------------------------------------------------
@pytest.mark.parametrize("case", list(CASES))
def test_chi2(case, in_tmp):
    mi = use_variant("llvm_ad_rgb")
    nested, wi = CASES[case]
    ok, messages = chi2_test(mi, nested, wi)
    assert ok, messages


@pytest.mark.parametrize("wrong", ["unrotated", "neighbouring-bin"])
def test_chi2_rejects_a_wrong_pdf(wrong, in_tmp):
    """Power check: samples for wi, but the PDF of the lobe without the azimuth rotation (wi at azimuth
    0), or of the neighbouring elevation bin (bins of 1/8 in cos theta: 0.55 is in bin 4, 0.45 in 3)."""
    mi = use_variant("llvm_ad_rgb")
    nested = f'<bsdf type="roughconductor">{GGX}<float name="alpha" value="0.2"/></bsdf>'
    wi = wi_at(0.55, 16)
    pdf_wi = wi_at(0.55, 0) if wrong == "unrotated" else wi_at(0.45, 16)
    ok, _ = chi2_test(mi, nested, wi, pdf_wi=pdf_wi)
    assert not ok


# -- the Dr.Jit walk against the Rust warp ------------------------------------------------------------
def rust_reference(bsdf, wi: np.ndarray, u: np.ndarray):
    """Directions and PDFs that the Rust warp (f64) gives for `u` under `bsdf`'s rules: the bin of
    |wi.z|, the upper-hemisphere conditioning (root split p0), the rotation by wi's azimuth, the mirror."""
    wz = np.float32(wi[2])
    b = min(int(np.float32(abs(wz)) * np.float32(bsdf.bins)), bsdf.bins - 1)
    hw = bsdf.warps[b]
    uz = np.minimum(hw.p0 + u[:, 0].astype(np.float64) * (1 - hw.p0), np.nextafter(1.0, 0.0))
    d, pdf = hw.warp.sample(np.c_[uz, u[:, 1]])
    pdf = pdf / (1 - hw.p0)
    r = math.hypot(wi[0], wi[1])
    c, s = (wi[0] / r, wi[1] / r) if r > 0 else (1.0, 0.0)
    sign = -1.0 if wz < 0 else 1.0
    wo = np.c_[c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], sign * d[:, 2]]
    return wo, pdf


def plugin_samples(mi, bsdf, wi, u: np.ndarray):
    """`bsdf.sample` and `bsdf.pdf` for each row of `u`: one wide call in JIT variants, a loop in scalar."""
    import drjit as dr

    ctx = mi.BSDFContext()
    if dr.is_jit_v(mi.Float):
        si = dr.zeros(mi.SurfaceInteraction3f, len(u))
        si.wi = mi.Vector3f(*map(float, wi))
        bs, weight = bsdf.sample(ctx, si, mi.Float(0.5), mi.Point2f(u[:, 0], u[:, 1]))
        pdf = bsdf.pdf(ctx, si, bs.wo)
        return vec_to_numpy(bs.wo), np.array(bs.pdf), np.array(pdf), np.array(weight).reshape(3, -1).T
    si = dr.zeros(mi.SurfaceInteraction3f)
    si.wi = mi.Vector3f(*map(float, wi))
    rows = []
    for x, y in u:
        bs, weight = bsdf.sample(ctx, si, 0.5, mi.Point2f(float(x), float(y)))
        rows.append([*bs.wo, bs.pdf, bsdf.pdf(ctx, si, bs.wo), *weight])
    rows = np.array(rows, dtype=np.float64)
    return rows[:, :3], rows[:, 3], rows[:, 4], rows[:, 5:]


@pytest.mark.parametrize("variant, n", [("llvm_ad_rgb", 200_000), ("scalar_rgb", 300)])
@pytest.mark.parametrize("wi", [wi_at(0.83, 11.3), wi_at(-0.3, -50.7)], ids=["above", "below"])
def test_walk_agrees_with_rust_warp(variant, n, wi):
    """Same u in, same direction and PDF out, to float32 precision, and pdf() of the sampled direction
    equals the sample's PDF. Where a float32 u lies within rounding of a split the f64 walk may take the
    other side: such samples are counted, and must be rare (under 1 in 2000)."""
    mi = use_variant(variant)
    bsdf = mi.load_dict({"type": "sh_bsdf", "inner": {"type": "roughconductor", "distribution": "ggx",
                                                      "alpha": 0.2}})
    u = np.random.default_rng(7).random((n, 2)).astype(np.float32)
    wo, pdf_sample, pdf_query, weight = plugin_samples(mi, bsdf, wi, u)
    ref_wo, ref_pdf = rust_reference(bsdf, np.array(wi, dtype=np.float32), u)
    same = (np.abs(wo - ref_wo).max(axis=1) < 2e-5) & (np.abs(pdf_sample / ref_pdf - 1) < 1e-5)
    print(f"{variant}: {np.count_nonzero(~same)} of {n} samples differ from the Rust warp")
    assert np.count_nonzero(~same) <= n / 2000
    assert np.allclose(pdf_query, pdf_sample, rtol=1e-6, atol=0)
    assert np.all(np.sign(wo[:, 2]) == np.sign(wi[2]))  # reflection only: the lobe's side of the surface
    assert np.isfinite(weight).all() and (weight >= 0).all()


# -- fallback -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("nested", [
    {"type": "roughconductor", "distribution": "ggx", "alpha_u": 0.05, "alpha_v": 0.3},
    {"type": "conductor"},
    {"type": "dielectric"},
    {"type": "plastic"},
], ids=["anisotropic", "conductor", "dielectric", "plastic"])
def test_fallback_is_the_nested_bsdf(nested):
    """Anisotropic BSDFs and BSDFs with a delta lobe: sample, pdf and eval are the nested BSDF's, bit
    for bit."""
    mi = use_variant("llvm_ad_rgb")
    import drjit as dr

    ours = mi.load_dict({"type": "sh_bsdf", "inner": dict(nested)})
    theirs = mi.load_dict(dict(nested))
    assert ours.fallback and ours.flags() == theirs.flags()
    n = 10_000
    rng = np.random.default_rng(3)
    u = rng.random((n, 3)).astype(np.float32)
    ctx = mi.BSDFContext()
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.wi = dr.normalize(mi.Vector3f(0.3, -0.2, 0.8))
    results = []
    for b in (ours, theirs):
        bs, w = b.sample(ctx, si, mi.Float(u[:, 0]), mi.Point2f(u[:, 1], u[:, 2]))
        pdf = b.pdf(ctx, si, bs.wo)
        value = b.eval(ctx, si, bs.wo)
        results.append([vec_to_numpy(bs.wo), np.array(bs.pdf), np.array(w), np.array(pdf), np.array(value)])
    for a, b in zip(*results):
        assert np.array_equal(a, b)


def test_context_selecting_a_lobe_goes_to_the_nested_bsdf():
    mi = use_variant("llvm_ad_rgb")
    import drjit as dr

    nested = {"type": "roughplastic", "alpha": 0.2}
    ours, theirs = mi.load_dict({"type": "sh_bsdf", "inner": dict(nested)}), mi.load_dict(dict(nested))
    ctx = mi.BSDFContext()
    ctx.type_mask = int(mi.BSDFFlags.DiffuseReflection)
    si = dr.zeros(mi.SurfaceInteraction3f, 1000)
    si.wi = dr.normalize(mi.Vector3f(0.3, -0.2, 0.8))
    u = np.random.default_rng(1).random((1000, 2)).astype(np.float32)
    a, _ = ours.sample(ctx, si, mi.Float(0.3), mi.Point2f(u[:, 0], u[:, 1]))
    b, _ = theirs.sample(ctx, si, mi.Float(0.3), mi.Point2f(u[:, 0], u[:, 1]))
    assert np.array_equal(vec_to_numpy(a.wo), vec_to_numpy(b.wo))
    assert np.array_equal(np.array(ours.pdf(ctx, si, a.wo)), np.array(theirs.pdf(ctx, si, a.wo)))


# -- properties ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("key, value, message", [
    ("order", 0, "order = 0"), ("order", 129, "order = 129"), ("depth", 0, "depth = 0"),
    ("depth", 11, "depth = 11"), ("bins", 0, "bins = 0"), ("bins", 65, "bins = 65"),
    ("epsilon", 0.0, "epsilon = 0.0"), ("epsilon", 0.7, "epsilon = 0.7"),
    ("method", "jarosz", "method = 'jarosz'"), ("order", 2.5, "order = 2.5"),
])
def test_bad_properties_raise(key, value, message):
    """The constructor raises ValueError naming the property and its value; through mi.load_dict,
    Mitsuba reports it (as RuntimeError) with the same message."""
    mi = use_variant("scalar_rgb")
    from mitsuba_plugin.plugins.sh_bsdf import bsdf_class

    props = mi.Properties("sh_bsdf")
    props["inner"] = mi.load_dict({"type": "diffuse"})
    props[key] = value
    with pytest.raises(ValueError, match=message.replace(".", r"\.")):
        bsdf_class()(props)
    with pytest.raises(Exception, match=message.replace(".", r"\.")):
        mi.load_dict({"type": "sh_bsdf", "inner": {"type": "diffuse"}, key: value})


def test_needs_one_nested_bsdf():
    mi = use_variant("llvm_ad_rgb")
    with pytest.raises(Exception, match="exactly one nested bsdf, got 0"):
        mi.load_dict({"type": "sh_bsdf"})
    with pytest.raises(Exception, match="exactly one nested bsdf, got 2"):
        mi.load_dict({"type": "sh_bsdf", "a": {"type": "diffuse"}, "b": {"type": "diffuse"}})


def test_defaults_and_to_string():
    mi = use_variant("llvm_ad_rgb")
    from mitsuba_plugin.plugins.sh_bsdf import DEFAULTS

    b = mi.load_dict({"type": "sh_bsdf", "inner": {"type": "roughplastic"}})
    assert (b.method, b.order, b.depth, b.epsilon, b.bins) == tuple(DEFAULTS[k] for k in
                                                                     ("method", "order", "depth", "epsilon", "bins"))
    assert len(b.warps) == b.bins and b.hemisphere and not b.fallback
    assert "upper hemisphere" in str(b) and "RoughPlastic" in str(b)


# -- render z-tests against the unwrapped BSDFs -------------------------------------------------------
SPP = 64
INTEGRATORS = {
    "bsdf": {"type": "direct", "emitter_samples": 0, "bsdf_samples": 1},  # BSDF sampling alone
    "mis": {"type": "path", "max_depth": 4},
}


def render_scene(mi, envmap: str, integrator: dict, wrap: dict | None) -> dict:
    """A rough plastic and a GGX conductor sphere on a diffuse floor under an environment map; with
    `wrap` (sh_bsdf's properties) every BSDF is wrapped in sh_bsdf."""
    def bsdf(d):
        return {"type": "sh_bsdf", "inner": d, **wrap} if wrap is not None else d

    return {
        "type": "scene",
        "integrator": integrator,
        "sensor": {"type": "perspective", "fov": 45,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 1.6, 4.0], target=[0, 0.4, 0], up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": RES, "height": RES, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent"}},
        "plastic": {"type": "sphere", "center": [-0.55, 0.5, 0], "radius": 0.5,
                    "bsdf": bsdf({"type": "roughplastic", "alpha": 0.15,
                                  "diffuse_reflectance": {"type": "rgb", "value": [0.6, 0.3, 0.2]}})},
        "metal": {"type": "sphere", "center": [0.6, 0.45, 0.2], "radius": 0.45,
                  "bsdf": bsdf({"type": "roughconductor", "distribution": "ggx", "alpha": 0.2})},
        "floor": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(4).rotate([1, 0, 0], -90),
                  "bsdf": bsdf({"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.4}})},
        "env": {"type": "envmap", "filename": envmap},
    }


def block_means(mi, scene_dict: dict, seed0: int) -> np.ndarray:
    return stats_support.block_means(mi, scene_dict, seed0, spp=SPP)


@pytest.fixture(scope="module")
def envmap_path(tmp_path_factory):
    return map_file("blocky", str(tmp_path_factory.mktemp("maps")))


@pytest.fixture(scope="module")
def plain(envmap_path):
    mi = use_variant("llvm_ad_rgb")
    return {k: block_means(mi, render_scene(mi, envmap_path, integ, None), seed0=0) for k, integ in INTEGRATORS.items()}


@pytest.mark.parametrize("estimator", list(INTEGRATORS))
@pytest.mark.parametrize("wrap", [{}, {"order": 6}], ids=["defaults", "order-6"])
def test_render_unbiased_against_plain_bsdfs(estimator, wrap, plain, envmap_path):
    """sh_bsdf-wrapped BSDFs render the same image as the plain ones in expectation, under BSDF
    sampling alone (`direct`, emitter_samples=0: sh_bsdf's sampler alone) and under the path tracer's
    MIS. Family-wise false-alarm rate ALPHA = 1e-3 per comparison."""
    mi = use_variant("llvm_ad_rgb")
    ours = block_means(mi, render_scene(mi, envmap_path, INTEGRATORS[estimator], wrap), seed0=1000)
    rel = ours[:, 0].mean() / plain[estimator][:, 0].mean() - 1
    print(f"{wrap} {estimator}: image mean off by {100 * rel:+.3f} %")
    assert not biased(ours, plain[estimator])


def test_render_rejects_clamp_under_bsdf_sampling(plain, envmap_path):
    """Power check: `method="clamp"` at order 6 never samples where the lobe's reconstruction is
    negative (about 5 % of the GGX lobe's mass there), so BSDF sampling alone loses that light; the
    same test must reject it (while robust at order 6 passes above)."""
    mi = use_variant("llvm_ad_rgb")
    ours = block_means(mi, render_scene(mi, envmap_path, INTEGRATORS["bsdf"], {"order": 6, "method": "clamp"}),
                       seed0=2000)
    rel = ours[:, 0].mean() / plain["bsdf"][:, 0].mean() - 1
    print(f"clamp bsdf: image mean off by {100 * rel:+.3f} %")
    assert biased(ours, plain["bsdf"])
    assert rel < 0

"""The `sh_envmap` emitter: Mitsuba's chi-square test, weights, the Dr.Jit path against the Rust warp,
the float32 boundary, radiance identical to `envmap`, parameters, variants."""

import math
import os

import numpy as np
import pytest

from emitter_support import map_file, random_samples, use_variant, vec_to_numpy
from mitsuba_plugin.core import leaf_index

METHODS = ["robust", "offset", "clamp", "uniform"]
MAPS = ["blocky", "sunsky", "museum"]


@pytest.fixture(scope="module")
def maps_dir(tmp_path_factory):
    return str(tmp_path_factory.mktemp("maps"))


def need(path):
    if not os.path.exists(path):
        pytest.skip(f"{path} not present")
    return path


# -- Mitsuba's chi-square test ------------------------------------------------------------------------
@pytest.mark.parametrize("map_name", MAPS)
@pytest.mark.parametrize("method", METHODS)
def test_chi2(map_name, method, maps_dir, monkeypatch, tmp_path):
    """`mi.chi2.ChiSquareTest` with `EmitterAdapter("sh_envmap")`, Mitsuba's own emitter test, at its
    default significance 0.01. The warp's PDF is piecewise constant on its leaves, and the test integrates
    the PDF per bin with the trapezoid rule, which is exact only when no leaf edge crosses a bin: so the
    warp's depth is tied to the binning (depth 7: 128 bins in cos(theta), 64 in phi, each leaf inside one
    bin, two leaves per phi-bin split at its middle, where the even trapezoid grid has no node)."""
    mi = use_variant("llvm_ad_rgb")
    path = need(map_file(map_name, maps_dir))
    monkeypatch.chdir(tmp_path)  # the test writes chi2_data.py on failure
    xml = (f'<string name="filename" value="{path}"/><string name="method" value="{method}"/>'
           + ('<integer name="depth" value="7"/>' if method != "uniform" else ""))
    sample_func, pdf_func = mi.chi2.EmitterAdapter("sh_envmap", xml)
    chi2 = mi.chi2.ChiSquareTest(domain=mi.chi2.SphericalDomain(), sample_func=sample_func,
                                 pdf_func=pdf_func, sample_dim=2, res=128, ires=16)
    assert chi2.run(), chi2.messages


def test_chi2_rejects_a_wrong_pdf(maps_dir, monkeypatch, tmp_path):
    """Power check: the same test, fed the robust warp's samples but the PDF of another epsilon, rejects."""
    mi = use_variant("llvm_ad_rgb")
    path = map_file("blocky", maps_dir)
    monkeypatch.chdir(tmp_path)
    base = f'<string name="filename" value="{path}"/><integer name="depth" value="7"/><integer name="order" value="6"/>'
    sample_func, _ = mi.chi2.EmitterAdapter("sh_envmap", base + '<float name="epsilon" value="0.02"/>')
    _, pdf_func = mi.chi2.EmitterAdapter("sh_envmap", base + '<float name="epsilon" value="0.1"/>')
    chi2 = mi.chi2.ChiSquareTest(domain=mi.chi2.SphericalDomain(), sample_func=sample_func,
                                 pdf_func=pdf_func, sample_dim=2, res=128, ires=16)
    assert not chi2.run()


# -- weights, as in Mitsuba's own envmap test -----------------------------------------------------------
@pytest.mark.parametrize("variant", ["llvm_ad_rgb", "scalar_rgb"])
@pytest.mark.parametrize("method", ["robust", "offset", "uniform"])
def test_weights_agree(variant, method, maps_dir):
    mi = use_variant(variant)
    import drjit as dr

    emitter = mi.load_dict({"type": "sh_envmap", "filename": map_file("sunsky", maps_dir), "method": method,
                            "to_world": mi.ScalarTransform4f().rotate([1/3, 2/3, 2/3], 37)})
    n = 20000 if variant.startswith("llvm") else 50
    u, _ = random_samples(n, seed=3)
    for k in range(1 if variant.startswith("llvm") else n):
        sample = mi.Point2f(u[:, 0], u[:, 1]) if variant.startswith("llvm") else mi.Point2f(*map(float, u[k]))
        si = dr.zeros(mi.SurfaceInteraction3f)
        ds, w = emitter.sample_direction(si, sample)
        si.wi = -ds.d
        w2 = emitter.eval(si) / emitter.pdf_direction(si, ds)
        w3 = emitter.eval_direction(si, ds) / ds.pdf
        assert dr.allclose(w, w2, rtol=1e-3)
        assert dr.allclose(w, w3, rtol=1e-3)


def test_sample_ray_weight(maps_dir):
    mi = use_variant("llvm_ad_rgb")
    import drjit as dr

    emitter = mi.load_dict({"type": "sh_envmap", "filename": map_file("sunsky", maps_dir), "bsphere_radius": 1.0})
    _, s2 = random_samples(10000, seed=4)
    _, s3 = random_samples(10000, seed=5)
    ray, w = emitter.sample_ray(0, 0, s2, s3)
    si = dr.zeros(mi.SurfaceInteraction3f)
    si.wi = ray.d
    ds = dr.zeros(mi.DirectionSample3f)
    ds.d = -ray.d
    w4 = emitter.eval(si) / emitter.pdf_direction(si, ds) * math.pi
    assert dr.allclose(w4, w, rtol=1e-3)
    # Rays start on the bounding sphere's disk facing the scene: |origin - centre| <= sqrt(2) r.
    assert np.all(np.linalg.norm(vec_to_numpy(ray.o), axis=1) <= math.sqrt(2) * (1 + 1e-5))


# -- the Dr.Jit path against the Rust warp --------------------------------------------------------------
@pytest.mark.parametrize("map_name,epsilon", [("blocky", 0.01), ("sunsky", 0.1), ("blocky", 0.5)])
def test_drjit_path_matches_rust_warp(map_name, epsilon, maps_dir):
    """Same float32 samples in, same direction and PDF out, to float32 precision. The float32 walk may
    take the other side of a split where u lies within rounding of it (or move a sample off a leaf edge,
    see EDGE_GUARD); at most 0.1 % of samples may differ (measured: 0.002 to 0.012 %), and every such sample
    must be matched by the f64 reference walk at a u within 2e-6 of the given one: a nearby u that reaches
    the leaf the float32 walk reports (its own float32 leaf lookup of the direction, which near an edge
    can differ from a float64 lookup of the same float32 direction) with the PDF it reports."""
    mi = use_variant("llvm_ad_rgb")
    import drjit as dr

    from mitsuba_plugin.plugins.drjit_warp import leaf_of

    emitter = mi.load_dict({"type": "sh_envmap", "filename": map_file(map_name, maps_dir), "epsilon": epsilon, "depth": 9})
    n = 200_000
    u, sample = random_samples(n, seed=11)
    ds, _ = emitter.sample_direction(dr.zeros(mi.SurfaceInteraction3f), sample)
    d32, p32 = vec_to_numpy(ds.d), np.array(ds.pdf, dtype=np.float64)
    d64, p64 = emitter.warp.sample(u.astype(np.float64), reference=True)
    same = (np.linalg.norm(d32 - d64, axis=1) < 2e-5) & (np.abs(p32 / p64 - 1) < 2e-7)
    mismatched = np.flatnonzero(~same)
    print(f"{map_name} eps={epsilon}: {len(mismatched)} of {n} samples take another branch in float32")
    assert len(mismatched) <= 1e-3 * n
    depth = emitter.warp.depth
    i32, j32 = leaf_of(ds.d, depth)
    leaf32 = np.array(i32, dtype=np.int64) * 2**depth + np.array(j32, dtype=np.int64)
    offsets = np.array([(a, b) for a in np.linspace(-2e-6, 2e-6, 21) for b in np.linspace(-2e-6, 2e-6, 21)])
    for k in mismatched:
        dk, pk = emitter.warp.sample(np.clip(u[k] + offsets, 0, 1 - 1e-12), reference=True)
        near = (leaf_index(dk, depth) == leaf32[k]) & (np.abs(pk / p32[k] - 1) < 1e-6)
        assert near.any(), f"sample {u[k]}: its float32 leaf is not reached by any f64 sample nearby"


def test_scalar_variant_uses_the_rust_warp(maps_dir):
    mi = use_variant("scalar_rgb")
    emitter = mi.load_dict({"type": "sh_envmap", "filename": map_file("blocky", maps_dir)})
    u, _ = random_samples(200, seed=12)
    d64, p64 = emitter.warp.sample(u.astype(np.float64))
    import drjit as dr

    for k in range(len(u)):
        ds, _ = emitter.sample_direction(dr.zeros(mi.SurfaceInteraction3f), mi.Point2f(*map(float, u[k])))
        np.testing.assert_allclose([ds.d.x, ds.d.y, ds.d.z], d64[k], atol=1e-6)
        assert ds.pdf == pytest.approx(p64[k], rel=1e-6)


def test_float32_underflow_never_gives_zero_pdf(maps_dir):
    """epsilon = 1e-12 at depth 10: the smallest f64 leaf PDFs are far below float32's range. Every leaf
    must still report a positive float32 PDF, both in the table and through pdf_direction."""
    mi = use_variant("llvm_ad_rgb")
    import drjit as dr

    from mitsuba_plugin.plugins.drjit_warp import FLT_MIN

    emitter = mi.load_dict({"type": "sh_envmap", "filename": map_file("blocky", maps_dir), "order": 6,
                            "depth": 10, "epsilon": 1e-12})
    leaf64 = emitter.warp.tables()["leaf_pdf"]
    assert leaf64.min() > 0 and leaf64.min() < 1e-45, "the case must underflow float32 to be a test"
    res = leaf64.shape[0]
    i, j = np.meshgrid(np.arange(res), np.arange(res), indexing="ij")
    z = -1 + 2 * (i.ravel() + 0.5) / res
    phi = 2 * np.pi * (j.ravel() + 0.5) / res
    s = np.sqrt(1 - z**2)
    d = np.stack([s * np.cos(phi), s * np.sin(phi), z], -1).astype(np.float32)
    ds = dr.zeros(mi.DirectionSample3f, len(d))
    ds.d = mi.Vector3f(d[:, 0], d[:, 1], d[:, 2])
    p = np.array(emitter.pdf_direction(dr.zeros(mi.SurfaceInteraction3f), ds))
    assert p.min() >= FLT_MIN and np.isfinite(p).all()
    # Where float32 can hold the value, it is the f64 one rounded.
    ok = leaf64.ravel() > 1e-30
    np.testing.assert_allclose(p[ok], leaf64.ravel()[ok], rtol=1e-6)


# -- radiance identical to envmap; parameters -------------------------------------------------------
@pytest.mark.parametrize("variant", ["llvm_ad_rgb", "scalar_rgb", "llvm_ad_spectral"])
def test_radiance_identical_to_envmap(variant, maps_dir):
    mi = use_variant(variant)
    import drjit as dr

    path = map_file("sunsky", maps_dir)
    common = {"filename": path, "scale": 2.5, "to_world": mi.ScalarTransform4f().rotate([0, 1, 0], 60)}
    ours = mi.load_dict({"type": "sh_envmap", **common})
    theirs = mi.load_dict({"type": "envmap", **common})
    n = 5000 if dr.is_jit_v(mi.Float) else 20
    d = np.random.default_rng(1).normal(size=(n, 3)).astype(np.float32)
    for k in range(1 if dr.is_jit_v(mi.Float) else n):
        si = dr.zeros(mi.SurfaceInteraction3f)
        si.wi = mi.Vector3f(*d.T) if dr.is_jit_v(mi.Float) else mi.Vector3f(*d[k])
        si.wi = dr.normalize(si.wi)
        if "spectral" in variant:
            si.wavelengths = mi.Spectrum([500.0, 550.0, 600.0, 650.0])
        assert dr.all(ours.eval(si) == theirs.eval(si), axis=None)


def test_parameters_changed(maps_dir):
    mi = use_variant("llvm_ad_rgb")
    import drjit as dr

    emitter = mi.load_dict({"type": "sh_envmap", "filename": map_file("sunsky", maps_dir)})
    si = dr.zeros(mi.SurfaceInteraction3f, 100)
    si.wi = dr.normalize(mi.Vector3f(0.3, -1, 0.2))
    before = emitter.eval(si)
    _, sample = random_samples(100, seed=1)
    ds0, _ = emitter.sample_direction(si, sample)
    params = mi.traverse(emitter)
    assert {"scale", "to_world", "data"} <= set(params.keys())
    params["scale"] = 3.0
    params.update()
    assert dr.allclose(emitter.eval(si), 3.0 * before)
    rot = mi.ScalarTransform4f().rotate([0, 0, 1], 90)
    params["to_world"] = rot
    params.update()
    ds1, _ = emitter.sample_direction(si, sample)
    assert dr.allclose(ds1.d, mi.Transform4f(rot) @ ds0.d, atol=1e-5)
    # New map data rebuilds the warp: a map lit only in one row concentrates the samples there.
    data = np.zeros(np.array(params["data"]).shape, np.float32)
    data[10, :, :] = 1.0
    params["data"] = mi.TensorXf(data)
    params.update()
    ds2, _ = emitter.sample_direction(si, sample)
    pdf_uniform = 1 / (4 * np.pi)
    assert np.median(np.array(ds2.pdf)) > 10 * pdf_uniform


def test_to_string_shows_parameters(maps_dir):
    mi = use_variant("llvm_ad_rgb")
    e = mi.load_dict({"type": "sh_envmap", "filename": map_file("blocky", maps_dir), "order": 5, "method": "offset"})
    s = str(e)
    for key in ["SHEnvironmentEmitter", "blocky.exr", "method = \"offset\"", "order = 5,", "depth = ", "(automatic)", "bsphere"]:
        assert key in s, (key, s)


def test_bad_properties_raise_clearly(maps_dir):
    mi = use_variant("scalar_rgb")
    path = map_file("blocky", maps_dir)
    with pytest.raises(Exception, match="epsilon"):
        mi.load_dict({"type": "sh_envmap", "filename": path, "epsilon": 0.7})
    with pytest.raises(Exception, match="method"):
        mi.load_dict({"type": "sh_envmap", "filename": path, "method": "jarosz"})
    with pytest.raises(Exception, match="filename"):
        mi.load_dict({"type": "sh_envmap"})
    # Integer properties given as fractional floats or strings: an error naming them, not a truncation.
    for name, value in (("order", 6.5), ("order", "six"), ("depth", float("nan")), ("epsilon", "small")):
        with pytest.raises(Exception, match=f"{name}: .* is not an? (integer|number)"):
            mi.load_dict({"type": "sh_envmap", "filename": path, name: value})
    assert mi.load_dict({"type": "sh_envmap", "filename": path, "order": 6.0, "depth": 5}).order == 6
    # Properties the method never reads: an error naming them.
    for extra, name in (({"method": "robust", "product_bins": 5}, "product_bins"), ({"method": "product", "order": 8}, "order"),
                        ({"method": "uniform", "depth": 4}, "depth")):
        with pytest.raises(Exception, match=f"{name}: method .* has no use for it"):
            mi.load_dict({"type": "sh_envmap", "filename": path, **extra})
    # Scales and shears change solid angles: an error, where envmap renders the map distorted.
    with pytest.raises(Exception, match="to_world.*not a rotation"):
        mi.load_dict({"type": "sh_envmap", "filename": path, "to_world": mi.ScalarTransform4f().scale([1, 2, 1])})
    mi.load_dict({"type": "sh_envmap", "filename": path, "to_world": mi.ScalarTransform4f().rotate([0.6, 0.8, 0], 40)})


def test_defaults_follow_the_map(maps_dir):
    """Without order/depth/epsilon the rule of the docstring applies, and uniform builds no tables."""
    mi = use_variant("llvm_ad_rgb")
    smooth = np.ones((64, 128, 3), np.float32) * np.linspace(0.5, 1.5, 64)[:, None, None]
    e = mi.load_dict({"type": "sh_envmap", "bitmap": mi.Bitmap(smooth)})
    assert e.order <= 3 and e.depth == max(3, math.ceil(math.log2(4 * (e.order + 1))))
    sharp = mi.load_dict({"type": "sh_envmap", "filename": map_file("sunsky", maps_dir)})
    assert 64 <= sharp.order <= 128 and sharp.depth == min(10, math.ceil(math.log2(4 * (sharp.order + 1))))
    assert 0.01 <= sharp.epsilon <= 0.25 and sharp.method == "robust"
    u = mi.load_dict({"type": "sh_envmap", "filename": map_file("sunsky", maps_dir), "method": "uniform"})
    assert u._tables is None and u.depth == 0


def test_global_flags_untouched(maps_dir):
    mi = use_variant("llvm_ad_rgb")
    import drjit as dr

    before = {f: dr.flag(f) for f in dr.JitFlag}
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "path", "max_depth": 3},
        "sensor": {"type": "perspective", "film": {"type": "hdrfilm", "width": 8, "height": 8}},
        "sphere": {"type": "sphere", "center": [0, 0, 3]},
        "env": {"type": "sh_envmap", "filename": map_file("blocky", maps_dir)},
    })
    img = np.array(mi.render(scene, spp=4))
    assert np.isfinite(img).all() and {f: dr.flag(f) for f in dr.JitFlag} == before


@pytest.mark.parametrize("variant", ["llvm_ad_spectral", "llvm_ad_mono", "scalar_spectral"])
def test_renders_in_other_variants(variant, maps_dir):
    """Spectral and mono variants render under default flags, with the plain and the product warp, and
    agree with envmap's image mean (a smoke test: 16x16 pixels at 64 spp leave about 1.5 % noise on the
    mean, the bound is 10 %)."""
    mi = use_variant(variant)
    path = map_file("blocky", maps_dir)
    means = {}
    emitters = {"envmap": {"type": "envmap"}, "sh_envmap": {"type": "sh_envmap"},
                "product": {"type": "sh_envmap", "method": "product"}}
    for em, props in emitters.items():
        scene = mi.load_dict({
            "type": "scene", "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
            "sensor": {"type": "perspective", "to_world": mi.ScalarTransform4f().look_at([0, 0, 4], [0, 0, 0], [0, 1, 0]),
                       "film": {"type": "hdrfilm", "width": 16, "height": 16, "rfilter": {"type": "box"}}},
            "sphere": {"type": "sphere", "bsdf": {"type": "diffuse"}},
            "env": {**props, "filename": path},
        })
        img = np.array(mi.render(scene, spp=64, seed=1 if em == "envmap" else 2), dtype=np.float64)
        assert np.isfinite(img).all() and img.min() >= 0
        means[em] = img.mean()
    assert means["sh_envmap"] == pytest.approx(means["envmap"], rel=0.1)
    assert means["product"] == pytest.approx(means["envmap"], rel=0.1)


# -- maps with nothing to follow ---------------------------------------------------------------------
def _small_scene(mi, emitter: dict) -> object:
    import mitsuba_plugin

    return mitsuba_plugin.load_dict({
        "type": "scene", "emitter": emitter, "integrator": {"type": "path"},
        "ball": {"type": "sphere", "center": [0, 0, 4], "bsdf": {"type": "diffuse"}},
        "sensor": {"type": "perspective", "film": {"type": "hdrfilm", "width": 8, "height": 8}}})


@pytest.mark.parametrize("method", [None, "robust", "auto", "offset", "clamp", "product"])
def test_maps_without_a_positive_texel_load_and_render(method):
    """Black and all-negative maps (where inverse rendering starts) load with every method and are
    sampled uniformly: black renders exactly 0, as envmap does; a map of -1 renders exactly the negative
    of a map of +1 sampled uniformly (same seed, same paths), the unbiased answer (envmap's own warp
    is degenerate on negative maps and renders another value)."""
    mi = use_variant("llvm_ad_rgb")

    def render(value, m):
        emitter = {"type": "sh_envmap", "bitmap": mi.Bitmap(np.full((16, 32, 3), value, np.float32))}
        if m is not None:
            emitter["method"] = m
        scene = _small_scene(mi, emitter)
        assert scene.emitters()[0].method == (m or "robust")
        return np.array(mi.render(scene, spp=16, seed=3), dtype=np.float64)

    black = render(0.0, method)
    assert np.isfinite(black).all() and (black == 0).all()
    negative, positive = render(-1.0, method), render(1.0, "uniform")
    assert positive.mean() > 0.5
    np.testing.assert_allclose(negative, -positive, rtol=1e-5, atol=1e-6)


def test_one_texel_map_renders_as_envmap():
    """A 1x1 map (a constant) with the defaults and with product sampling: finite, and its image mean
    within the render z-test's tolerance of envmap's (Welch, 8 renders each, false alarm 1e-3)."""
    from stats_support import ALPHA, welch_pvalues

    mi = use_variant("llvm_ad_rgb")
    bitmap = mi.Bitmap(np.full((1, 1, 3), 0.8, np.float32))
    means = {}
    for name, extra in (("envmap", {"type": "envmap"}), ("default", {}), ("product", {"method": "product"})):
        scene = _small_scene(mi, {"type": "sh_envmap", "bitmap": bitmap, **extra})
        imgs = [np.array(mi.render(scene, spp=64, seed=s), dtype=np.float64) for s in range(8)]
        assert all(np.isfinite(i).all() for i in imgs)
        means[name] = np.array([[i.mean()] for i in imgs])
    for name in ("default", "product"):
        assert welch_pvalues(means[name], means["envmap"])[0] > ALPHA, name


# -- differentiable rendering ---------------------------------------------------------------------
@pytest.mark.parametrize("key", ["scale", "data"])
def test_prb_gradients_reach_scale_and_data(key):
    """Under Mitsuba's `prb`, the radiance is differentiable in `scale` and `data` as envmap's is: both
    are flagged differentiable (no warning when gradients are enabled), and the image is linear in
    each, so sum(value x gradient of the image mean) is the image mean itself. prb's replayed adjoint
    pass matches its primal only to its own estimator's agreement; envmap's `scale` meets it within
    0.6 % on this scene, and the check asks 2 %."""
    mi = use_variant("llvm_ad_rgb")
    import drjit as dr

    import mitsuba_plugin
    from mitsuba_plugin.tools.maps import sun_sky_map

    bitmap = mi.Bitmap(sun_sky_map(32, 64).astype(np.float32))
    scene = mitsuba_plugin.load_dict({
        "type": "scene", "emitter": {"type": "sh_envmap", "bitmap": bitmap, "method": "product"},
        "integrator": {"type": "prb", "max_depth": 3},
        "ball": {"type": "sphere", "center": [0, 0, 4], "bsdf": {"type": "diffuse"}},
        "sensor": {"type": "perspective", "film": {"type": "hdrfilm", "width": 16, "height": 16}}})
    params = mi.traverse(scene)
    assert params.flags(f"emitter.{key}") & int(mi.ParamFlags.NonDifferentiable) == 0
    dr.enable_grad(params[f"emitter.{key}"])
    params.update()
    image = mi.render(scene, params, spp=16, seed=1)
    loss = dr.mean(image, axis=None)
    dr.backward(loss)
    euler = float(np.sum(np.array(dr.grad(params[f"emitter.{key}"])) * np.array(params[f"emitter.{key}"])))
    primal = float(np.array(loss).ravel()[0])
    assert primal > 0.05 and abs(euler / primal - 1) < 0.02, (euler, primal)


@pytest.mark.parametrize("variant", ["llvm_ad_rgb", "llvm_ad_mono", "llvm_ad_spectral", "scalar_spectral"])
def test_data_updates_keep_the_sampling(variant, maps_dir):
    """A no-op update of `data` rebuilds the same warp in every colour mode: the luminance is read from
    envmap's own tensor as envmap's warp reads it (in spectral variants the sRGB model's mean times the
    texel's scale, not the coefficients taken for RGB, which dropped the order from 26 to 2)."""
    mi = use_variant(variant)
    from mitsuba_plugin.plugins.sh_envmap import data_luminance

    path = map_file("sunsky", maps_dir)
    emitter = mi.load_dict({"type": "sh_envmap", "filename": path})
    before = (emitter.order, emitter.depth, emitter.epsilon, emitter.warp.coeffs.copy())
    params = mi.traverse(emitter)
    params["data"] = type(params["data"])(params["data"])
    params.update()
    assert (emitter.order, emitter.depth, emitter.epsilon) == before[:3]
    np.testing.assert_array_equal(emitter.warp.coeffs, before[3])
    # The luminance follows envmap's convention: the sun is the brightest texel in every mode.
    lum = data_luminance(params["data"])
    assert lum.shape == (256, 512) and np.unravel_index(np.argmax(lum), lum.shape)[0] < 128


def test_data_updates_reuse_their_row_integrals_exactly(maps_dir):
    """An update keeps the rows' Legendre integrals (they depend on the map's height, the order and the
    depth only) for the next, and the warp it builds is the one built from scratch, bit for bit; a
    wrong-sized map or order is refused with the argument named."""
    mi = use_variant("llvm_ad_rgb")
    from mitsuba_plugin import SHWarp, _core, project_latlong
    from mitsuba_plugin.plugins.sh_envmap import data_luminance

    emitter = mi.load_dict({"type": "sh_envmap", "filename": map_file("sunsky", maps_dir)})
    params = mi.traverse(emitter)
    data = np.array(params["data"])
    kept = None
    for k, new in enumerate([data * 1.5, np.roll(data, 37, axis=1), data[::-1].copy()]):
        params["data"] = type(params["data"])(np.ascontiguousarray(new))
        params.update()
        assert emitter._rows is not None and (kept is None or emitter._rows is kept), k
        kept = emitter._rows
        lum = data_luminance(params["data"])
        fresh = SHWarp(project_latlong(lum, emitter.order), depth=emitter.depth, epsilon=emitter.epsilon)
        np.testing.assert_array_equal(emitter.warp.coeffs, fresh.coeffs)
        for key in ("split_z", "split_phi", "leaf_pdf"):
            np.testing.assert_array_equal(emitter.warp.tables()[key], fresh.tables()[key], err_msg=f"{key}, update {k}")
    assert kept.key == (lum.shape[0], emitter.order, emitter.depth) and kept.nbytes > 0
    with pytest.raises(ValueError, match="image: has 8 rows"):
        kept.project(np.ones((8, 16)))
    with pytest.raises(ValueError, match="coeffs: are of order 1"):
        kept.leaf_integrals(np.ones(4))
    for args, name in [((0, 4, 2), "height"), ((4, -1, 2), "order"), ((4, 4, 13), "depth")]:
        with pytest.raises(ValueError, match=name):
            _core.RowIntegrals(*args)
        with pytest.raises(ValueError, match=name):
            _core.RowIntegrals.bytes_for(*args)
    # The size the emitter checks before making a table is the table's.
    for args in [kept.key, (7, 3, 0), (8, 0, 1), (33, 12, 5)]:
        assert _core.RowIntegrals.bytes_for(*args) == _core.RowIntegrals(*args).nbytes, args


def test_data_updates_keep_the_automatic_choices_once_made(maps_dir):
    """An update that changes the map re-projects it at the order chosen on load, with the same depth and
    epsilon (choosing again costs five times the rebuild); a map loaded black chooses at the first update
    that gives it light, and its samples then follow that light."""
    mi = use_variant("llvm_ad_rgb")
    import drjit as dr

    path = map_file("sunsky", maps_dir)
    emitter = mi.load_dict({"type": "sh_envmap", "filename": path})
    chosen = (emitter.order, emitter.depth, emitter.epsilon)
    params = mi.traverse(emitter)
    data = np.array(params["data"])
    # A smooth sky gradient instead of the sun: loaded afresh, it would get a far lower order.
    smooth = np.ones_like(data) * np.linspace(1.0, 2.0, data.shape[0], dtype=np.float32)[:, None, None]
    params["data"] = type(params["data"])(smooth)
    params.update()
    assert (emitter.order, emitter.depth, emitter.epsilon) == chosen
    fresh = mi.load_dict({"type": "sh_envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(smooth[:, 1:-1, :3]))})
    assert fresh.order < chosen[0]

    black = mi.load_dict({"type": "sh_envmap", "bitmap": mi.Bitmap(np.zeros((64, 128, 3), np.float32))})
    assert (black.order, black.depth) == (0, 0)
    bp = mi.traverse(black)
    sun = np.zeros(np.array(bp["data"]).shape, np.float32)
    sun[20:24, 40:44] = 1000.0  # rows 20-23 of 64: above the horizon (+y)
    bp["data"] = type(bp["data"])(sun)
    bp.update()
    assert black.order > 0 and black.depth > 0
    ds, _ = black.sample_direction(dr.zeros(mi.SurfaceInteraction3f, 1000),
                                   mi.Point2f(*np.random.default_rng(3).random((2, 1000)).astype(np.float32)))
    assert np.mean(np.array(ds.d)[1] > 0) > 0.9

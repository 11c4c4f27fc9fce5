"""Product sampling (environment x clamped cosine at the shading normal): `ProductWarp` (Rust) and
`sh_envmap`'s `method="product"` (Dr.Jit walk): normalisation, exact PDFs, Mitsuba's chi-square test at a
shading point, the Dr.Jit walk against the Rust one, renders unbiased against `envmap`, bad input."""

import os

import numpy as np
import pytest

from emitter_support import map_file, random_samples, use_variant, vec_to_numpy
from mitsuba_plugin import LUMINANCE_WEIGHTS, ProductWarp, luminance
from mitsuba_plugin.maps import blocky_map, sun_sky_map
from stats_support import biased, block_means, welch_pvalues

#: A proper rotation taking the map's +y to world +z and its azimuth to minus world's: the product
#: tree's leaves (equal steps in the map's cos(theta) and azimuth) then fall inside the chi-square
#: test's bins (equal steps in world cos(theta) and phi), which its trapezoid rule needs.
ALIGN = [[0, 0, -1, 0], [-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]]


@pytest.fixture(scope="module")
def maps_dir(tmp_path_factory):
    return str(tmp_path_factory.mktemp("maps"))


def leaf_centres(depth: int) -> np.ndarray:
    """Map-frame directions at the centres of the product tree's leaves (equal areas)."""
    res = 2**depth
    z = -1 + (np.arange(res) + 0.5) * 2 / res
    phi = (np.arange(res) + 0.5) * 2 * np.pi / res
    s = np.sqrt(1 - z**2)[:, None]
    return np.stack(np.broadcast_arrays(s * np.sin(phi), z[:, None], -s * np.cos(phi)), -1).reshape(-1, 3)


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


NORMALS = [unit([0.3, 0.8, -0.2]), unit([0.0, -1.0, 0.05]), unit([0.9, 0.1, 0.4]), np.zeros(3)]


# -- the Rust reference ---------------------------------------------------------------------------------
@pytest.mark.parametrize("lobe", ["robust", "offset"])
@pytest.mark.parametrize("epsilon,levels", [(0.01, 4), (0.1, 6), (0.001, 2)])
def test_pdf_is_normalised_positive_and_exact(lobe, epsilon, levels):
    lum = luminance(sun_sky_map(64, 128))
    warp = ProductWarp(lum, depth=7, product_levels=levels, epsilon=epsilon, lobe=lobe)
    dirs = leaf_centres(7)
    u = np.random.default_rng(5).random((20000, 2))
    for n in NORMALS:
        pdf = warp.pdf(np.broadcast_to(n, dirs.shape), dirs)
        assert pdf.min() > 0
        assert abs(pdf.sum() * 4 * np.pi / len(dirs) - 1) < 1e-12
        d, p = warp.sample(np.broadcast_to(n, (len(u), 3)), u)
        np.testing.assert_array_equal(p, warp.pdf(np.broadcast_to(n, d.shape), d))
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1, atol=1e-12)


def test_epsilon_one_half_is_uniform():
    warp = ProductWarp(luminance(blocky_map()), depth=6, product_levels=4, epsilon=0.5)
    dirs = leaf_centres(6)
    np.testing.assert_allclose(warp.pdf(np.broadcast_to(NORMALS[0], dirs.shape), dirs), 1 / (4 * np.pi), rtol=1e-14)


def lobe_integral(lum: np.ndarray, n: np.ndarray, g, where) -> float:
    """integral of L(w) g(n.w) over the map-frame directions with where(d) true: 16 x 16 midpoint points
    per texel (independent of the warp's closed-form moments)."""
    h, w = lum.shape
    sub = 16
    v = (np.arange(h * sub) + 0.5) / (h * sub)
    u = (np.arange(w * sub) + 0.5) / (w * sub)
    t, p = np.meshgrid(v * np.pi, u * 2 * np.pi, indexing="ij")
    d = np.stack([np.sin(p) * np.sin(t), np.cos(t), -np.cos(p) * np.sin(t)], -1)
    weight = np.sin(t) * (np.pi / (h * sub)) * (2 * np.pi / (w * sub))
    radiance = np.repeat(np.repeat(lum, sub, 0), sub, 1)
    return float((radiance * g(d @ n) * weight * where(d)).sum())


@pytest.mark.parametrize("lobe", ["robust", "offset"])
def test_top_split_is_the_exact_product_integral(lobe):
    """The root's z-split (map +y up or down) is W(lower) / W(root) with W the integral of luminance x
    lobe: checked against a quadrature of the map and the lobe's formula."""
    lum = luminance(sun_sky_map(32, 64))
    warp = ProductWarp(lum, depth=5, product_levels=3, epsilon=1e-6, lobe=lobe)
    g0, g1, g2 = warp.tables()["lobe"]
    g = lambda t: g0 + g1 * t + g2 * t * t  # noqa: E731
    assert (g0, g1, g2) == pytest.approx((3 / 32 + (19 / 480 if lobe == "offset" else 0), 1 / 2, 15 / 32), rel=1e-15)
    for n in NORMALS[:3]:
        lower = lobe_integral(lum, n, g, lambda d: d[..., 1] < 0)
        total = lobe_integral(lum, n, g, lambda d: np.ones(d.shape[:-1], bool))
        # The probability of the lower half: sum of the PDF over its leaves.
        dirs = leaf_centres(5)
        pdf = warp.pdf(np.broadcast_to(n, dirs.shape), dirs)
        p_lower = pdf[dirs[:, 1] < 0].sum() * 4 * np.pi / len(dirs)
        assert p_lower == pytest.approx(np.clip(lower / total, 1e-6, 1 - 1e-6), rel=2e-4)


def test_lobe_follows_the_normal():
    """On a constant map the product follows the lobe alone: each leaf's PDF is proportional to the
    lobe's mean over the leaf (here from 8 x 8 points per leaf), and its maximum lies around n."""
    depth = 6
    warp = ProductWarp(np.ones((32, 64)), depth=depth, product_levels=depth, epsilon=1e-4, lobe="offset")
    dirs = leaf_centres(depth)
    fine = leaf_centres(depth + 3).reshape(2**depth, 8, 2**depth, 8, 3)
    for n in NORMALS[:3]:
        pdf = warp.pdf(np.broadcast_to(n, dirs.shape), dirs)
        assert dirs[np.argmax(pdf)] @ n > 0.99
        g = np.polyval([15 / 32, 1 / 2, 3 / 32 + 19 / 480], fine @ n).mean(axis=(1, 3)).ravel()
        np.testing.assert_allclose(pdf / pdf.mean(), g / g.mean(), rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize("kwargs,message", [
    ({"lobe": "cosine"}, "lobe"),
    ({"epsilon": 0.0}, "epsilon"),
    ({"epsilon": "x"}, "epsilon"),
    ({"depth": 13}, "depth"),
    ({"depth": 5, "product_levels": 6}, "product_levels"),
    ({"product_levels": 1.5}, "product_levels"),
])
def test_bad_arguments_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ProductWarp(np.ones((8, 16)), **kwargs)


def test_bad_input_arrays_are_named():
    warp = ProductWarp(np.ones((8, 16)), depth=4)
    with pytest.raises(ValueError, match="luminance"):
        ProductWarp(np.ones(16))
    bad = np.ones((8, 16))
    bad[2, 3] = np.nan
    with pytest.raises(ValueError, match="row 2, column 3"):
        ProductWarp(bad)
    with pytest.raises(ValueError, match="normals"):
        warp.pdf(np.full((1, 3), np.inf), np.ones((1, 3)))
    with pytest.raises(ValueError, match="rows"):
        warp.pdf(np.ones((2, 3)), np.ones((3, 3)))
    with pytest.raises(ValueError, match="u"):
        warp.sample(np.ones((1, 3)), np.array([[0.5, 1.5]]))


# -- Mitsuba's chi-square test at a shading point --------------------------------------------------------
def shading_point_adapter(mi, xml: str, normal, pdf_normal=None):
    """`mi.chi2.EmitterAdapter`, but with a reference point that has a normal (world frame); the PDF
    may be asked at another normal (to check that the test rejects a wrong PDF)."""
    import drjit as dr

    def interaction(n, width):
        it = dr.zeros(mi.SurfaceInteraction3f, width)
        it.n = mi.Normal3f(*(float(v) for v in n))
        return it

    def instantiate():
        return mi.load_string(f'<emitter version="3.0.0" type="sh_envmap">{xml}</emitter>')

    def sample_func(sample):
        ds, _ = instantiate().sample_direction(interaction(normal, dr.width(sample)), sample)
        return ds.d

    def pdf_func(wo):
        ds = dr.zeros(mi.DirectionSample3f)
        ds.d = wo
        return instantiate().pdf_direction(interaction(normal if pdf_normal is None else pdf_normal, dr.width(wo)), ds)

    return sample_func, pdf_func


def product_xml(path: str, lobe: str, epsilon: float = 0.01) -> str:
    matrix = " ".join(str(float(v)) for row in ALIGN for v in row)
    return (f'<string name="filename" value="{path}"/><string name="method" value="product"/>'
            f'<string name="lobe" value="{lobe}"/><float name="epsilon" value="{epsilon}"/>'
            f'<integer name="product_depth" value="7"/><transform name="to_world"><matrix value="{matrix}"/></transform>')


def run_chi2(mi, sample_func, pdf_func) -> bool:
    chi2 = mi.chi2.ChiSquareTest(domain=mi.chi2.SphericalDomain(), sample_func=sample_func, pdf_func=pdf_func,
                                 sample_dim=2, res=128, ires=16)
    ok = chi2.run()
    print(chi2.messages.splitlines()[-1] if chi2.messages else "")
    return ok


@pytest.mark.parametrize("map_name,lobe,normal", [
    ("blocky", "robust", [0.3, -0.5, 0.8]),
    ("blocky", "offset", [-0.7, 0.1, -0.2]),
    ("sunsky", "robust", [0.0, 0.0, 1.0]),
    ("sunsky", "offset", [0.5, 0.5, -0.3]),
    ("museum", "robust", [-0.2, 0.9, 0.1]),
])
def test_chi2_at_a_shading_point(map_name, lobe, normal, maps_dir, monkeypatch, tmp_path):
    """Mitsuba's chi-square test (default significance 0.01, so each case falsely fails with
    probability 1 %) of sample_direction against pdf_direction at a reference point with a normal. The
    emitter is rotated by ALIGN and its tree has depth 7, so that every leaf lies inside one bin
    (see test_emitter.test_chi2 for why the test's trapezoid rule needs this)."""
    mi = use_variant("llvm_ad_rgb")
    path = map_file(map_name, maps_dir)
    if not os.path.exists(path):
        pytest.skip(f"{path} not present")
    monkeypatch.chdir(tmp_path)
    assert run_chi2(mi, *shading_point_adapter(mi, product_xml(path, lobe), unit(normal)))


def test_chi2_without_a_normal(maps_dir, monkeypatch, tmp_path):
    """Mitsuba's own EmitterAdapter (its reference point has no normal): the lobe is constant and the
    walk follows the map alone; still a valid density."""
    mi = use_variant("llvm_ad_rgb")
    monkeypatch.chdir(tmp_path)
    sample_func, pdf_func = mi.chi2.EmitterAdapter("sh_envmap", product_xml(map_file("blocky", maps_dir), "robust"))
    assert run_chi2(mi, sample_func, pdf_func)


def test_chi2_rejects_the_pdf_of_another_normal(maps_dir, monkeypatch, tmp_path):
    """Power check: samples drawn at one normal, PDF asked at another 30 degrees away: rejected."""
    mi = use_variant("llvm_ad_rgb")
    monkeypatch.chdir(tmp_path)
    n = unit([0.3, -0.5, 0.8])
    other = unit(n + 0.55 * unit(np.cross(n, [0, 0, 1])))
    funcs = shading_point_adapter(mi, product_xml(map_file("blocky", maps_dir), "robust"), n, pdf_normal=other)
    assert not run_chi2(mi, *funcs)


# -- the Dr.Jit walk against the Rust warp ---------------------------------------------------------------
def shading_points(mi, normals: np.ndarray):
    import drjit as dr

    it = dr.zeros(mi.SurfaceInteraction3f, len(normals))
    n32 = normals.astype(np.float32)
    it.n = mi.Normal3f(n32[:, 0], n32[:, 1], n32[:, 2])
    return it


@pytest.mark.parametrize("map_name", ["sunsky", "blocky"])
@pytest.mark.parametrize("lobe,epsilon", [("robust", 0.01), ("offset", 0.003), ("robust", 0.2)])
def test_drjit_walk_matches_rust(map_name, lobe, epsilon, maps_dir):
    """Same float32 normal and sample in, same direction and PDF out, to what float32 allows. The PDF
    `sample_direction` reports is bit for bit `pdf_direction`'s; every weight is finite and positive.
    The walk carries each node's integral down and takes the other half as a difference, so float32
    cancellation (where one half of a node dwarfs the other, as around a sun) perturbs split
    probabilities by up to ~1e-4 relative, compounded over the product levels: measured, the PDFs of
    equal directions agree to a median 2e-7 and a 99.9th percentile of 3e-5 to 1.3e-3 (limits: 1e-6 and
    2e-3),
    and 0.003 % to 0.26 % of samples take another branch near a split (limit 0.3 %)."""
    mi = use_variant("llvm_ad_rgb")
    emitter = mi.load_dict({"type": "sh_envmap", "filename": map_file(map_name, maps_dir), "method": "product",
                            "lobe": lobe, "epsilon": epsilon})
    n = 100_000
    rng = np.random.default_rng(7)
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    normals[:100] = 0  # no normal: the lobe is constant
    it = shading_points(mi, normals)
    u, sample = random_samples(n, seed=8)
    ds, w = emitter.sample_direction(it, sample)
    p32 = np.array(ds.pdf, dtype=np.float64)
    np.testing.assert_array_equal(p32, np.array(emitter.pdf_direction(it, ds), dtype=np.float64))
    assert np.isfinite(vec_to_numpy(w)).all() and p32.min() > 0
    n32 = normals.astype(np.float32).astype(np.float64)
    d64, p64 = emitter.product.sample(n32, u.astype(np.float64))
    d32 = vec_to_numpy(ds.d)
    same = np.linalg.norm(d32 - d64, axis=1) < 2e-4
    err = np.abs(p32[same] / p64[same] - 1)
    print(f"{map_name} {lobe} eps={epsilon}: {np.sum(~same)} of {n} take another branch; PDF error median "
          f"{np.median(err):.1e}, 99.9 % {np.quantile(err, 0.999):.1e}, max {err.max():.1e}")
    assert np.sum(~same) <= 3e-3 * n
    assert np.median(err) < 1e-6 and np.quantile(err, 0.999) < 2e-3


def test_scalar_variant_uses_the_rust_warp(maps_dir):
    mi = use_variant("scalar_rgb")
    import drjit as dr

    emitter = mi.load_dict({"type": "sh_envmap", "filename": map_file("blocky", maps_dir), "method": "product"})
    u, _ = random_samples(100, seed=12)
    for k, n in enumerate([NORMALS[k % 4] for k in range(len(u))]):
        it = dr.zeros(mi.SurfaceInteraction3f)
        it.n = mi.Normal3f(*n)
        ds, w = emitter.sample_direction(it, mi.Point2f(*map(float, u[k])))
        d64, p64 = emitter.product.sample(n[None], u[k : k + 1].astype(np.float64))
        np.testing.assert_allclose([ds.d.x, ds.d.y, ds.d.z], d64[0], atol=1e-5)
        assert ds.pdf == pytest.approx(p64[0], rel=1e-5)
        assert emitter.pdf_direction(it, ds) == pytest.approx(ds.pdf, rel=1e-6)


def test_weights_agree_with_a_rotated_emitter(maps_dir):
    """As Mitsuba's envmap test: sample weight == eval / pdf_direction, here at shading points."""
    mi = use_variant("llvm_ad_rgb")
    import drjit as dr

    emitter = mi.load_dict({"type": "sh_envmap", "filename": map_file("sunsky", maps_dir), "method": "product",
                            "to_world": mi.ScalarTransform4f().rotate([1 / 3, 2 / 3, 2 / 3], 37)})
    normals = np.random.default_rng(3).normal(size=(20000, 3))
    it = shading_points(mi, normals / np.linalg.norm(normals, axis=1, keepdims=True))
    _, sample = random_samples(20000, seed=3)
    ds, w = emitter.sample_direction(it, sample)
    si = dr.zeros(mi.SurfaceInteraction3f, 20000)
    si.n, si.wi = it.n, -ds.d
    assert dr.allclose(w, emitter.eval(si) / emitter.pdf_direction(si, ds), rtol=1e-3)


def test_emitter_properties_and_errors(maps_dir):
    mi = use_variant("llvm_ad_rgb")
    path = map_file("blocky", maps_dir)
    emitter = mi.load_dict({"type": "sh_envmap", "filename": path, "method": "product"})
    text = str(emitter)
    assert 'method = "product"' in text and "product_levels = 4 (automatic)" in text
    assert emitter.product.lobe == "offset" and emitter.product.epsilon == 0.01
    for props, message in [({"lobe": "cosine"}, "lobe"), ({"product_levels": 9}, "product_levels"),
                           ({"product_depth": 13}, "depth")]:
        with pytest.raises(Exception, match=message):
            mi.load_dict({"type": "sh_envmap", "filename": path, "method": "product", **props})
    with pytest.raises(Exception, match="method"):
        mi.load_dict({"type": "sh_envmap", "filename": path, "method": "products"})
    # Changing the map through traverse rebuilds the product warp.
    params = mi.traverse(emitter)
    params["data"] = params["data"] * 0 + 1.0
    params.update()
    dirs = leaf_centres(emitter.product.depth)
    p = emitter.product.pdf(np.zeros_like(dirs), dirs)
    np.testing.assert_allclose(p, 1 / (4 * np.pi), rtol=1e-6)


def test_importance_image_is_mitsubas_radiance(maps_dir):
    """The product warp integrates envmap_lookup_image: Mitsuba's envmap radiance (its luminance) at the
    centres of the finer grid, to float32 precision."""
    mi = use_variant("llvm_ad_rgb")
    import drjit as dr

    from mitsuba_plugin.sh_envmap import envmap_lookup_image

    rgb = sun_sky_map(32, 64)
    path = os.path.join(maps_dir, "lookup.exr")
    mi.Bitmap(rgb.astype(np.float32)).write(path)
    envmap = mi.load_dict({"type": "envmap", "filename": path})
    for factor in (2, 3):
        h, w = 32 * factor, 64 * factor
        v, u = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
        t, p = v.ravel() * np.pi, u.ravel() * 2 * np.pi
        d = np.stack([np.sin(p) * np.sin(t), np.cos(t), -np.cos(p) * np.sin(t)], -1).astype(np.float32)
        si = dr.zeros(mi.SurfaceInteraction3f, len(d))
        si.wi = -mi.Vector3f(*d.T)
        radiance = np.array(envmap.eval(si), dtype=np.float64).reshape(3, -1).T
        want = (radiance @ LUMINANCE_WEIGHTS).reshape(h, w)
        got = envmap_lookup_image(luminance(rgb.astype(np.float32).astype(np.float64)), factor)
        np.testing.assert_allclose(got, want, rtol=2e-4, atol=1e-6 * want.max())


# -- renders against envmap ----------------------------------------------------------------------------
RENDER_CASES = {"nee": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
                "mis": {"type": "path", "max_depth": 4}}


def render_dict(mi, emitter: dict, integrator: dict) -> dict:
    from test_render_unbiased import scene_dict

    return scene_dict(mi, emitter, integrator)


@pytest.fixture(scope="module")
def envmap_renders(maps_dir):
    mi = use_variant("llvm_ad_rgb")
    return {(m, k): block_means(mi, render_dict(mi, {"type": "envmap", "filename": map_file(m, maps_dir)}, v), seed0=0)
            for m in ("blocky", "sunsky") for k, v in RENDER_CASES.items()}


@pytest.mark.parametrize("estimator", list(RENDER_CASES))
@pytest.mark.parametrize("map_name,lobe", [("blocky", "robust"), ("blocky", "offset"), ("sunsky", "offset")])
def test_renders_unbiased_against_envmap(estimator, map_name, lobe, envmap_renders, maps_dir):
    """Welch + Bonferroni over the image mean and 16 blocks at a family-wise false-alarm rate of
    stats_support.ALPHA (1e-3) per comparison: these 6 comparisons falsely fail with probability 0.6 %.
    The sun-and-sky map is the stiff case (a sun 2e6 times its sky, spread by envmap's bilinear lookup)."""
    mi = use_variant("llvm_ad_rgb")
    emitter = {"type": "sh_envmap", "filename": map_file(map_name, maps_dir), "method": "product", "lobe": lobe}
    ours = block_means(mi, render_dict(mi, emitter, RENDER_CASES[estimator]), seed0=1000)
    ref = envmap_renders[(map_name, estimator)]
    print(f"{map_name} {lobe} {estimator}: image mean off by {100 * (ours[:, 0].mean() / ref[:, 0].mean() - 1):+.3f} % "
          f"(p = {welch_pvalues(ours, ref)[0]:.3f})")
    assert not biased(ours, ref)


class ConstantLobePdf:
    """A deliberately biased product sampler: directions from the product warp, but the PDF (reported
    with the sample and by pdf_direction) of the map alone."""

    def __init__(self, inner):
        self.inner = inner

    def sample(self, n, sample, active, forward=None, back=None):
        import mitsuba as mi

        d_local, d, _ = self.inner.sample(n, sample, active, forward, back)
        return d_local, d, self.inner.pdf(mi.Vector3f(0.0), d_local, active)

    def pdf(self, n, d_local, active):
        import mitsuba as mi

        return self.inner.pdf(mi.Vector3f(0.0), d_local, active)


def test_renders_reject_a_biased_product_sampler(envmap_renders, maps_dir):
    mi = use_variant("llvm_ad_rgb")
    scene = mi.load_dict(render_dict(mi, {"type": "sh_envmap", "filename": map_file("blocky", maps_dir),
                                          "method": "product"}, RENDER_CASES["nee"]))
    emitter = scene.emitters()[0]
    emitter._product = ConstantLobePdf(emitter._product)
    ours = block_means(mi, scene, seed0=2000)
    print(f"biased: image mean off by {100 * (ours[:, 0].mean() / envmap_renders[('blocky', 'nee')][:, 0].mean() - 1):+.3f} %")
    assert biased(ours, envmap_renders[("blocky", "nee")])


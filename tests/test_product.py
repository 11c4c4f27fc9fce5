"""Product sampling (environment x clamped cosine at the shading normal): `ProductWarp` (Rust) and
`sh_envmap`'s `method="product"` (Dr.Jit): normalisation, exact PDFs, bounded weights, a sun behind the
surface left alone, Mitsuba's chi-square test at a shading point, Dr.Jit against Rust, renders unbiased
against `envmap` (with and without compensation), bad input."""

import os

import numpy as np
import pytest

from emitter_support import map_file, random_samples, use_variant, vec_to_numpy
from mitsuba_plugin import LUMINANCE_WEIGHTS, ProductWarp, luminance
from mitsuba_plugin.core import PRODUCT_LOBE_BOUND_SHARE as LOBE_BOUND_SHARE
from mitsuba_plugin.latlong import direction
from mitsuba_plugin.tools.maps import blocky_map, sun_sky_map
from stats_support import biased, block_means, welch_pvalues

#: A proper rotation taking the map's +y to world +z and its azimuth to minus world's: the map's rows
#: and columns then run along the chi-square test's bins (world theta and phi).
ALIGN = [[0, 0, -1, 0], [-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]]


@pytest.fixture(scope="module")
def maps_dir(tmp_path_factory):
    return str(tmp_path_factory.mktemp("maps"))


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def sphere_rule(n_theta: int):
    """Directions (map frame) and solid-angle weights of a midpoint rule in (theta, phi)."""
    t = (np.arange(n_theta) + 0.5) * np.pi / n_theta
    p = (np.arange(2 * n_theta) + 0.5) * np.pi / n_theta
    t, p = np.meshgrid(t, p, indexing="ij")
    d = direction(t, p).reshape(-1, 3)
    return d, (np.sin(t) * (np.pi / n_theta) ** 2).ravel()


def patch_rule(warp):
    """Directions and weights of the 2 x 2 Gauss rule on each bilinear patch of the warp, in ``(u, v)``
    (``dw = 2 pi^2 sin(theta) du dv``): exact for a density whose product with sin(theta) is bilinear
    on each patch, as the product warp's is, if ``pdf`` reads the tables the way ``sample`` writes them."""
    rows, cols = warp.tables()["grid"]
    g = np.array([0.5 - 0.5 / np.sqrt(3), 0.5 + 0.5 / np.sqrt(3)])
    r, j, fy, fx = np.meshgrid(np.arange(rows - 1), np.arange(cols), g, g, indexing="ij")
    u = ((j + 0.5 + fx) / cols) % 1.0
    v = (r + fy) / (rows - 1)
    t, p = (v * np.pi).ravel(), (u * 2 * np.pi).ravel()
    d = direction(t, p)
    return d, np.sin(t) * 2 * np.pi**2 / (4 * (rows - 1) * cols)


# (Away from the bins' edges, where float32 and f64 normals may fall into neighbouring bins.)
NORMALS = [unit([0.3, 0.8, -0.2]), unit([0.0, -1.0, 0.05]), unit([0.9, 0.13, 0.4]), np.zeros(3)]


# -- the Rust reference ---------------------------------------------------------------------------------
@pytest.mark.parametrize("bins,cells,epsilon,compensation,sharpness", [
    (9, 32, 0.001, 0.2, None), (3, 8, 0.1, 0.0, None), (5, 16, 1e-5, 0.9, None),
    (9, 32, 1e-4, 0.2, 64.0), (5, 16, 0.01, 0.0, 1.0),  # glossy lobes (sh_path): the same rules
])
def test_pdf_is_normalised_positive_and_exact(bins, cells, epsilon, compensation, sharpness):
    lum = luminance(sun_sky_map(64, 128))
    warp = ProductWarp(lum, bins=bins, cell_rows=cells, epsilon=epsilon, compensation=compensation,
                       lobe_sharpness=sharpness)
    assert warp.lobe_sharpness == sharpness
    dirs, weight = patch_rule(warp)
    u = np.random.default_rng(5).random((20000, 2))
    for n in NORMALS:
        pdf = warp.pdf(np.broadcast_to(n, dirs.shape), dirs, reference=True)
        assert pdf.min() > 0
        assert abs(pdf @ weight - 1) < 1e-12
        d, p = warp.sample(np.broadcast_to(n, (len(u), 3)), u, reference=True)
        np.testing.assert_array_equal(p, warp.pdf(np.broadcast_to(n, d.shape), d, reference=True))
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1, atol=1e-12)
        # The float32 kernels: the same rule to float32 rounding, and exact self-consistency.
        pdf32 = warp.pdf(np.broadcast_to(n, dirs.shape), dirs)
        assert pdf32.min() > 0 and abs(pdf32 @ weight - 1) < 1e-5
        d, p = warp.sample(np.broadcast_to(n, (len(u), 3)), u)
        np.testing.assert_array_equal(p, warp.pdf(np.broadcast_to(n, d.shape), d))
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1, atol=1e-6)


def patch_probabilities(warp, n, reference=True) -> np.ndarray:
    """The probability of each patch of the lookup grid, ``(rows - 1, cols)``, from the exact patch rule."""
    rows, cols = warp.tables()["grid"]
    dirs, weight = patch_rule(warp)
    pdf = warp.pdf(np.broadcast_to(n, dirs.shape), dirs, reference=reference)
    return (pdf * weight).reshape(rows - 1, cols, 4).sum(axis=-1)


def patch_counts(warp, d) -> np.ndarray:
    """Samples per patch (located in f64 from the directions, as ``envmap`` looks them up)."""
    rows, cols = warp.tables()["grid"]
    u = np.mod(np.arctan2(d[:, 0], -d[:, 2]) / (2 * np.pi), 1.0)
    v = np.arccos(np.clip(d[:, 1], -1, 1)) / np.pi
    j = np.mod(np.floor(u * cols - 0.5).astype(np.int64), cols)
    r = np.minimum((v * (rows - 1)).astype(np.int64), rows - 2)
    return np.bincount(r * cols + j, minlength=(rows - 1) * cols).reshape(rows - 1, cols)


def chi_square_pvalue(counts: np.ndarray, probs: np.ndarray) -> float:
    """Pearson's test, cells with fewer than 5 expected samples pooled into one."""
    from scipy import stats

    expected = counts.sum() * probs.ravel() / probs.sum()
    counts = counts.ravel()
    keep = expected >= 5
    obs = np.append(counts[keep], counts[~keep].sum())
    exp = np.append(expected[keep], expected[~keep].sum())
    if exp[-1] == 0:
        obs, exp = obs[:-1], exp[:-1]
    return float(stats.chisquare(obs, exp).pvalue)


def test_kernel_samples_follow_the_reference_density():
    """10^6 samples of the float32 kernels, binned by patch (3 x 4 patches per bin), against the f64
    reference's patch probabilities: Pearson's test at a false-alarm rate of 1e-3 per case (fixed seeds).
    The same samples against a density a little off (another normal's; for no normal, that of the map
    raised to the power 1.05) must be rejected."""
    lum = luminance(sun_sky_map(64, 128))
    warp = ProductWarp(lum, bins=5, cell_rows=16, epsilon=1e-4, compensation=0.2)
    sharper = ProductWarp(lum**1.05, bins=5, cell_rows=16, epsilon=1e-4, compensation=0.2)
    rng = np.random.default_rng(21)
    coarse = lambda a: a.reshape(a.shape[0] // 3, 3, a.shape[1] // 4, 4).sum(axis=(1, 3))  # noqa: E731
    for n, off in ((NORMALS[0], patch_probabilities(warp, NORMALS[2])), (NORMALS[3], patch_probabilities(sharper, NORMALS[3]))):
        u = rng.random((1_000_000, 2))
        d, _ = warp.sample(np.broadcast_to(n, u.shape[:1] + (3,)), u)
        counts = coarse(patch_counts(warp, d))
        assert chi_square_pvalue(counts, coarse(patch_probabilities(warp, n))) > 1e-3
        assert chi_square_pvalue(counts, coarse(off)) < 1e-3


def test_weights_of_a_constant_map_are_bounded():
    """On a constant map, cos / pdf (the light-sampling weight of a white diffuse surface, up to 1/pi)
    stays below 2 pi / LOBE_BOUND_SHARE for every normal and every direction in front of it: each bin's
    lobe keeps that share of an upper bound of the cosine over its normals (whose weights stay below
    2 pi), so no direction in front is starved (cosine sampling has pi)."""
    warp = ProductWarp(np.ones((64, 128)), bins=9, cell_rows=32, epsilon=0.001)
    dirs, _ = sphere_rule(256)
    rng = np.random.default_rng(11)
    for n in rng.normal(size=(40, 3)):
        n = unit(n)
        cos = dirs @ n
        pdf = warp.pdf(np.broadcast_to(n, dirs.shape), dirs)
        front = cos > 0
        assert (cos[front] / pdf[front]).max() < 2 * np.pi / LOBE_BOUND_SHARE


def test_a_sun_behind_the_surface_gets_almost_nothing():
    """The order-2 SH lobe of the earlier product warp gave a sun behind the surface 66-95 % of the
    product. Here the lobe is zero past pi/2 + the bin's radius, so the sun's share is what the
    clamps leave it: at most a few epsilon."""
    rgb = sun_sky_map(128, 256)
    lum = luminance(rgb)
    sun = np.unravel_index(np.argmax(lum), lum.shape)
    theta, phi = (sun[0] + 0.5) * np.pi / 128, (sun[1] + 0.5) * 2 * np.pi / 256
    d_sun = direction(theta, phi)
    warp = ProductWarp(lum, epsilon=0.001)
    u = np.random.default_rng(2).random((200_000, 2))
    for n, most in ((d_sun, 0.5), (-d_sun, 0.0)):
        d, _ = warp.sample(np.broadcast_to(n, (len(u), 3)), u)
        share = np.mean(d @ d_sun > np.cos(np.radians(2)))
        if most:
            assert share > most
        else:
            assert share < 0.005


@pytest.mark.parametrize("kwargs,message", [
    ({"bins": 0}, "bins"),
    ({"bins": 33}, "bins"),
    ({"bins": 2.5}, "bins"),
    ({"cell_rows": 0}, "cell_rows"),
    ({"epsilon": 0.0}, "epsilon"),
    ({"epsilon": "x"}, "epsilon"),
    ({"compensation": 1.0}, "compensation"),
    ({"compensation": -0.1}, "compensation"),
    ({"lobe_sharpness": 0.0}, "lobe_sharpness"),
    ({"lobe_sharpness": 1e6}, "lobe_sharpness"),
    ({"lobe_sharpness": float("nan")}, "lobe_sharpness"),
    ({"lobe_sharpness": "sharp"}, "lobe_sharpness"),
    ({"lobe_sharpness": True}, "lobe_sharpness"),
])
def test_bad_arguments_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ProductWarp(np.ones((8, 16)), **kwargs)


def test_bad_input_arrays_are_named():
    warp = ProductWarp(np.ones((8, 16)))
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


def test_warps_for_other_lobes_share_the_map():
    """``for_lobe`` gives the warp a fresh ``ProductWarp`` of the map gives, table for table and
    sample for sample, sharing the first warp's map tables; ``tables(map_tables=False)`` leaves out only
    those, and ``map_tables32`` gives them in float32 as the Dr.Jit walk lays them out; bad arguments
    are named."""
    lum = luminance(blocky_map(32, 64))
    settings = dict(bins=3, cell_rows=8, epsilon=1e-3, compensation=0.5)
    cosine = ProductWarp(lum, **settings)
    rng = np.random.default_rng(5)
    n, u = rng.normal(size=(1000, 3)), rng.random((1000, 2))
    for sharpness in (16.0, None):
        derived = cosine.for_lobe(sharpness)
        fresh = ProductWarp(lum, lobe_sharpness=sharpness, **settings)
        assert derived.shares_map(cosine) and cosine.shares_map(derived) and not fresh.shares_map(cosine)
        assert (derived.lobe_sharpness, derived.bins, derived.epsilon, derived.compensation) == \
            (sharpness, 3, 1e-3, 0.5)
        a, b = derived.tables(), fresh.tables()
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        for x, y in zip(derived.sample(n, u), fresh.sample(n, u)):
            np.testing.assert_array_equal(x, y)
        assert set(a) - set(derived.tables(map_tables=False)) == {"patch_q", "patch_alias", "texels"}
        # The float32 map tables the Dr.Jit walk reads, as made from the f64 ones.
        patches, pairs = derived.map_tables32()
        assert patches.dtype == pairs.dtype == np.float32
        np.testing.assert_array_equal(patches, np.stack([a["patch_q"], a["patch_alias"]], -1).astype(np.float32).ravel())
        texels = a["texels"].reshape(a["grid"][0], a["grid"][1] + 1)
        np.testing.assert_array_equal(pairs, np.stack([texels[:, :-1], texels[:, 1:]], -1).astype(np.float32).ravel())
    with pytest.raises(ValueError, match="lobe_sharpness"):
        cosine.for_lobe(0.0)
    with pytest.raises(ValueError, match="lobe_sharpness"):
        cosine.for_lobe("sharp")
    with pytest.raises(ValueError, match="map_tables"):
        cosine.tables(map_tables=1)
    with pytest.raises(ValueError, match="other"):
        cosine.shares_map(lum)


def test_stacked_warps_must_be_of_one_map():
    """``DrJitProductWarp`` stacks warps that share the map tables or hold equal ones, and names the
    first that does neither."""
    mi = use_variant("llvm_ad_rgb")
    from mitsuba_plugin.plugins.drjit_product import DrJitProductWarp

    lum = luminance(blocky_map(32, 64))
    settings = dict(bins=3, cell_rows=8, epsilon=1e-3, compensation=0.5)
    cosine = ProductWarp(lum, **settings)
    fresh = ProductWarp(lum, lobe_sharpness=16.0, **settings)  # equal map tables, not shared
    stacked = DrJitProductWarp(cosine, stacked=[cosine.for_lobe(4.0), fresh])
    n, d, active = mi.Vector3f(0.3, 0.8, -0.2), mi.Vector3f(0.1, 0.9, 0.3), mi.Bool(True)
    # The third stacked warp's density is the fresh warp's own, bit for bit.
    p = stacked.pdf(n, d, active, offset=2 * stacked.nbins)
    assert float(p[0]) > 0 and float(p[0]) == float(DrJitProductWarp(fresh).pdf(n, d, active)[0])
    other = ProductWarp(2.0 * lum + 1.0, lobe_sharpness=16.0, **settings)
    with pytest.raises(ValueError, match=r"stacked\[1\]: a warp of another map"):
        DrJitProductWarp(cosine, stacked=[fresh, other])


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


def product_xml(path: str, compensation: float = 0.2, epsilon: float = 0.001) -> str:
    matrix = " ".join(str(float(v)) for row in ALIGN for v in row)
    return (f'<string name="filename" value="{path}"/><string name="method" value="product"/>'
            f'<float name="compensation" value="{compensation}"/><float name="epsilon" value="{epsilon}"/>'
            f'<transform name="to_world"><matrix value="{matrix}"/></transform>')


class PatchDomain:
    """The chi-square test's domain in the map's lookup coordinates ``(u, v)`` (world directions
    through ALIGN), one bin per bilinear patch of the product warp. Inside a bin ``pdf x sin(theta)``
    is bilinear, so the test's trapezoid rule integrates the density exactly (on a spherical grid
    it would cut the warp's cells, whose edges are jumps, and mistake its quadrature error for a
    mismatch). Densities given to the test are per ``du dv``: ``pdf x 2 pi^2 sin(theta)``."""

    def __init__(self, mi, rows: int, cols: int):
        self.mi, self.rows, self.cols = mi, rows, cols
        self.align = np.array(ALIGN, dtype=np.float64)[:3, :3]

    def bounds(self):
        return self.mi.ScalarBoundingBox2f([0.5 / self.cols, 0.0], [1 + 0.5 / self.cols, 1.0])

    def aspect(self):
        # res.x = res / aspect columns of bins, res.y = res rows (res = patch rows).
        return (self.rows - 1) / (self.cols + 0.5)

    def map_forward(self, p):
        import drjit as dr

        mi = self.mi
        theta, phi = p.y * np.pi, p.x * (2 * np.pi)
        st, ct = dr.sincos(theta)
        sp, cp = dr.sincos(phi)
        local = [sp * st, ct, -cp * st]
        a = self.align
        return mi.Vector3f(*(sum(float(a[i, k]) * local[k] for k in range(3)) for i in range(3)))

    def map_backward(self, d):
        import drjit as dr

        a = self.align
        local = [sum(float(a[k, i]) * d[k] for k in range(3)) for i in range(3)]
        u = dr.atan2(local[0], -local[2]) * (0.5 / np.pi)
        u = dr.select(u < 0.5 / self.cols, u + 1.0, u)
        return self.mi.Vector2f(u, dr.safe_acos(local[1]) * (1 / np.pi))


def run_chi2(mi, sample_func, pdf_func, grid) -> bool:
    import drjit as dr

    rows, cols = grid
    domain = PatchDomain(mi, rows, cols)

    def pdf_uv(d):
        a = domain.align
        y = sum(float(a[k, 1]) * d[k] for k in range(3))
        return pdf_func(d) * (2 * np.pi**2) * dr.safe_sqrt(1 - y * y)

    chi2 = mi.chi2.ChiSquareTest(domain=domain, sample_func=sample_func, pdf_func=pdf_uv, sample_dim=2,
                                 res=rows - 1, ires=2, sample_count=4_000_000)
    ok = chi2.run()
    print(chi2.messages.splitlines()[-1] if chi2.messages else "")
    return ok


def grid_of(mi, xml: str):
    return mi.load_string(f'<emitter version="3.0.0" type="sh_envmap">{xml}</emitter>').product.tables()["grid"]


@pytest.mark.parametrize("map_name,compensation,normal", [
    ("blocky", 0.0, [0.3, -0.5, 0.8]),
    ("blocky", 0.2, [-0.7, 0.1, -0.2]),
    ("sunsky", 0.2, [0.0, 0.0, 1.0]),
    ("sunsky", 0.9, [0.5, 0.5, -0.3]),
    ("museum", 0.2, [-0.2, 0.9, 0.1]),
])
def test_chi2_at_a_shading_point(map_name, compensation, normal, maps_dir, monkeypatch, tmp_path):
    """Mitsuba's chi-square test (default significance 0.01, so each case falsely fails with
    probability 1 %) of sample_direction against pdf_direction at a reference point with a normal. The
    emitter is rotated by ALIGN, so that the map's rows and columns run along the test's bins."""
    mi = use_variant("llvm_ad_rgb")
    path = map_file(map_name, maps_dir)
    if not os.path.exists(path):
        pytest.skip(f"{path} not present")
    monkeypatch.chdir(tmp_path)
    xml = product_xml(path, compensation)
    assert run_chi2(mi, *shading_point_adapter(mi, xml, unit(normal)), grid_of(mi, xml))


def test_chi2_without_a_normal(maps_dir, monkeypatch, tmp_path):
    """Mitsuba's own EmitterAdapter (its reference point has no normal): the lobe is constant and the
    warp follows the map alone; still a valid density."""
    mi = use_variant("llvm_ad_rgb")
    monkeypatch.chdir(tmp_path)
    xml = product_xml(map_file("blocky", maps_dir))
    sample_func, pdf_func = mi.chi2.EmitterAdapter("sh_envmap", xml)
    assert run_chi2(mi, sample_func, pdf_func, grid_of(mi, xml))


def test_chi2_rejects_the_pdf_of_another_normal(maps_dir, monkeypatch, tmp_path):
    """Power check: samples drawn at one normal, PDF asked at another 30 degrees away: rejected."""
    mi = use_variant("llvm_ad_rgb")
    monkeypatch.chdir(tmp_path)
    n = unit([0.3, -0.5, 0.8])
    other = unit(n + 0.55 * unit(np.cross(n, [0, 0, 1])))
    xml = product_xml(map_file("blocky", maps_dir))
    funcs = shading_point_adapter(mi, xml, n, pdf_normal=other)
    assert not run_chi2(mi, *funcs, grid_of(mi, xml))


# -- the Dr.Jit walk against the Rust warp ---------------------------------------------------------------
def shading_points(mi, normals: np.ndarray):
    import drjit as dr

    it = dr.zeros(mi.SurfaceInteraction3f, len(normals))
    n32 = normals.astype(np.float32)
    it.n = mi.Normal3f(n32[:, 0], n32[:, 1], n32[:, 2])
    return it


@pytest.mark.parametrize("map_name", ["sunsky", "blocky"])
@pytest.mark.parametrize("compensation,epsilon", [(0.2, 0.001), (0.0, 0.01), (0.9, 0.2)])
def test_drjit_walk_matches_rust(map_name, compensation, epsilon, maps_dir):
    """Same float32 normal and sample in, same direction and PDF out, to what float32 allows. The PDF
    `sample_direction` reports is bit for bit `pdf_direction`'s; every weight is finite and positive.
    Where they differ, float32 put the normal in a neighbouring bin, or an alias coin (a float32
    threshold) fell the other way, or a point on a patch's edge into the next patch (limit: 0.1 % of
    the samples); elsewhere the PDFs agree to float32 rounding of the tables and of the lookup:
    measured on the sun-and-sky map, median 8.5e-8 and 99.9th percentile 1.9e-4 (the bilinear
    interpolation between a sun's texel and its sky's cancels in float32); limits median 1e-6 and
    99.9th percentile 1e-3."""
    mi = use_variant("llvm_ad_rgb")
    emitter = mi.load_dict({"type": "sh_envmap", "filename": map_file(map_name, maps_dir), "method": "product",
                            "compensation": compensation, "epsilon": epsilon})
    n = 100_000
    rng = np.random.default_rng(7)
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    normals[:100] = 0  # no normal: the lobe is constant
    normals[100:200] = [0, 1, 0]  # a floor: the centre of a bin
    it = shading_points(mi, normals)
    u, sample = random_samples(n, seed=8)
    ds, w = emitter.sample_direction(it, sample)
    p32 = np.array(ds.pdf, dtype=np.float64)
    np.testing.assert_array_equal(p32, np.array(emitter.pdf_direction(it, ds), dtype=np.float64))
    assert np.isfinite(vec_to_numpy(w)).all() and p32.min() > 0
    n32 = normals.astype(np.float32).astype(np.float64)
    d64, p64 = emitter.product.sample(n32, u.astype(np.float64), reference=True)
    d32 = vec_to_numpy(ds.d)
    same = np.linalg.norm(d32 - d64, axis=1) < 1e-4
    err = np.abs(p32[same] / p64[same] - 1)
    print(f"{map_name} c={compensation} eps={epsilon}: {np.sum(~same)} of {n} differ; PDF error median "
          f"{np.median(err):.1e}, 99.9 % {np.quantile(err, 0.999):.1e}, max {err.max():.1e}")
    assert np.sum(~same) <= 1e-3 * n
    assert np.median(err) < 1e-6 and np.quantile(err, 0.999) < 1e-3


def test_located_pdfs_equal_pdf_for_every_bin(maps_dir):
    """``located`` + ``pdf_at`` (one locate, one density read per bin; sh_path's mixture lobes) give
    ``pdf``'s values bit for bit, for random directions and for the directions ``sample_located`` makes
    through a rotated frame, in the sampled bin and in another normal's bin. A wrong cell or a wrong
    ``over_sine`` in what is handed over would show as unequal values."""
    mi = use_variant("llvm_ad_rgb")
    from mitsuba_plugin.plugins.drjit_product import DrJitProductWarp

    emitter = mi.load_dict({"type": "sh_envmap", "filename": map_file("sunsky", maps_dir), "method": "product"})
    warp = DrJitProductWarp(emitter.product)
    n = 200_000
    rng = np.random.default_rng(11)

    def vectors():
        return mi.Vector3f(*rng.normal(size=(3, n)).astype(np.float32))

    first, second, d = vectors(), vectors(), vectors()
    active = mi.Bool(True)
    at = warp.located(d, active)
    for normal in (first, second):
        np.testing.assert_array_equal(np.array(warp.pdf_at(at, warp.bin_of(normal), active)),
                                      np.array(warp.pdf(normal, d, active)))
    r = np.array(mi.ScalarTransform4f().rotate([0.3, 1.0, 0.2], 37.0).matrix, dtype=np.float64)[:3, :3]
    rotation, inverse = mi.Matrix3f(r), mi.Matrix3f(r.T)
    forward, back = (lambda v: rotation @ v), (lambda v: inverse @ v)
    u = mi.Point2f(*rng.random((2, n)).astype(np.float32))
    _, world, p, at = warp.sample_located(warp.bin_of(first), u, active, forward=forward, back=back)
    seen = back(world)
    np.testing.assert_array_equal(np.array(p), np.array(warp.pdf(first, seen, active)))
    np.testing.assert_array_equal(np.array(warp.pdf_at(at, warp.bin_of(second), active)),
                                  np.array(warp.pdf(second, seen, active)))
    assert (np.array(p) > 0).all()


def test_samples_on_patch_corners_take_the_guard(maps_dir):
    """Samples on the alias tables' lattice (``u = (k / cell_slots, m / patch_slots)``) land on patch
    corners, where rounding puts about half of the directions in a neighbouring patch: the walk's guard
    (a branch, skipped by packets without such lanes) moves those EDGE_GUARD inside their patch. Their
    PDFs are ``pdf``'s bit for bit, through a rotated frame, and some lanes did take the guard."""
    mi = use_variant("llvm_ad_rgb")
    from mitsuba_plugin.plugins.drjit_product import EDGE_GUARD, DrJitProductWarp

    emitter = mi.load_dict({"type": "sh_envmap", "filename": map_file("sunsky", maps_dir), "method": "product"})
    warp = DrJitProductWarp(emitter.product)
    k, m = np.meshgrid(np.arange(warp.cell_slots), np.arange(warp.patch_slots))
    u = mi.Point2f((k.ravel() / warp.cell_slots).astype(np.float32), (m.ravel() / warp.patch_slots).astype(np.float32))
    normal = mi.Vector3f(0.3, -0.5, 0.8)
    r = np.array(mi.ScalarTransform4f().rotate([1 / 3, 2 / 3, 2 / 3], 37.0).matrix, dtype=np.float64)[:3, :3]
    rotation, inverse = mi.Matrix3f(r), mi.Matrix3f(r.T)
    active = mi.Bool(True)
    _, world, p, _ = warp.sample_located(warp.bin_of(normal), u, active, forward=lambda v: rotation @ v,
                                         back=lambda v: inverse @ v)
    seen = inverse @ world
    np.testing.assert_array_equal(np.array(p), np.array(warp.pdf(normal, seen, active)))
    assert (np.array(p) > 0).all()
    _, _, fx, fy, _ = warp._locate(seen)
    guarded = (np.abs(np.array(fx) - EDGE_GUARD) < 1e-4) | (np.abs(np.array(fy) - EDGE_GUARD) < 1e-4)
    assert guarded.mean() > 0.1, guarded.mean()


def test_scalar_variant_uses_the_rust_warp(maps_dir):
    mi = use_variant("scalar_rgb")
    import drjit as dr

    emitter = mi.load_dict({"type": "sh_envmap", "filename": map_file("blocky", maps_dir), "method": "product"})
    u, _ = random_samples(100, seed=12)
    for k, n in enumerate([NORMALS[k % 4] for k in range(len(u))]):
        it = dr.zeros(mi.SurfaceInteraction3f)
        it.n = mi.Normal3f(*n)
        ds, w = emitter.sample_direction(it, mi.Point2f(*map(float, u[k])))
        d64, p64 = emitter.product.sample(n[None], u[k : k + 1].astype(np.float64), reference=True)
        np.testing.assert_allclose([ds.d.x, ds.d.y, ds.d.z], d64[0], atol=1e-5)
        assert ds.pdf == pytest.approx(p64[0], rel=1e-5)
        # ds.d is the float32 copy of the f64 direction: the bilinear density moves with it (2e-6 seen).
        assert emitter.pdf_direction(it, ds) == pytest.approx(ds.pdf, rel=1e-5)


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
    # ds.uv (the walk's own location of the direction) is the map-frame direction's lat-long point.
    from mitsuba_plugin.plugins.drjit_product import uv_of

    u, v = uv_of(emitter._to_local @ ds.d)
    du = np.abs(np.array(ds.uv.x) - np.array(u))
    assert np.minimum(du, 1 - du).max() < 1e-5 and np.abs(np.array(ds.uv.y) - np.array(v)).max() < 1e-5


def test_emitter_properties_and_errors(maps_dir):
    mi = use_variant("llvm_ad_rgb")
    path = map_file("blocky", maps_dir)
    emitter = mi.load_dict({"type": "sh_envmap", "filename": path, "method": "product"})
    text = str(emitter)
    assert 'method = "product"' in text and "bins = 9 (automatic)" in text and "compensation = 0.5" in text
    assert emitter.product.epsilon == 1e-4 and emitter.product.compensation == 0.5
    plain = mi.load_dict({"type": "sh_envmap", "filename": path, "method": "product", "mis_compensation": False})
    assert plain.product.compensation == 0.0
    for props, message in [({"product_bins": 40}, "bins"), ({"product_cells": 0}, "cell_rows"),
                           ({"compensation": 1.5}, "compensation"),
                           ({"compensation": 0.3, "mis_compensation": True}, "compensation")]:
        with pytest.raises(Exception, match=message):
            mi.load_dict({"type": "sh_envmap", "filename": path, "method": "product", **props})
    with pytest.raises(Exception, match="method"):
        mi.load_dict({"type": "sh_envmap", "filename": path, "method": "products"})
    # Changing the map through traverse rebuilds the product warp: a constant map, no normal, is
    # sampled in proportion to its solid angle (up to the bilinear sine within a patch).
    params = mi.traverse(emitter)
    params["data"] = params["data"] * 0 + 1.0
    params.update()
    dirs, _ = sphere_rule(64)
    p = emitter.product.pdf(np.zeros_like(dirs), dirs)
    np.testing.assert_allclose(p, 1 / (4 * np.pi), rtol=0.02)


def test_density_follows_mitsubas_radiance_inside_a_cell(maps_dir):
    """Inside a cell the warp follows envmap's own bilinear radiance (a sun's halo included): with no
    normal, pdf / (Mitsuba's luminance) is one constant per cell, up to the bilinear interpolation of
    sin(theta) (envmap's own warp interpolates L sin(theta) the same way): within a row that differs
    from L times the interpolated sine by at most the relative change of sin(theta) across a row
    (cot(theta) pi / H, 1.2 % here), checked around the sun of the sun-and-sky map."""
    mi = use_variant("llvm_ad_rgb")
    import drjit as dr

    path = map_file("sunsky", maps_dir)
    emitter = mi.load_dict({"type": "sh_envmap", "filename": path, "method": "product"})
    envmap = mi.load_dict({"type": "envmap", "filename": path})
    t = emitter.product.tables()
    rows, cols = t["grid"]
    lum = luminance(np.array(mi.Bitmap(path), dtype=np.float64)[..., :3])
    r0, c0 = np.unravel_index(np.argmax(lum), lum.shape)
    # Directions in the sun's cell, at random points of its patches.
    cell_r, cell_c = min(r0, rows - 2) // t["cell_h"], ((c0 - 1) % cols) // t["cell_w"]
    rng = np.random.default_rng(4)
    r = cell_r * t["cell_h"] + rng.integers(0, t["cell_h"], 4000) + rng.random(4000)
    c = cell_c * t["cell_w"] + rng.integers(0, t["cell_w"], 4000) + rng.random(4000)
    theta, phi = r / (rows - 1) * np.pi, ((c + 0.5) / cols % 1) * 2 * np.pi
    d = direction(theta, phi)
    si = dr.zeros(mi.SurfaceInteraction3f, len(d))
    si.wi = -mi.Vector3f(*d.astype(np.float32).T)
    radiance = np.array(envmap.eval(si), dtype=np.float64).reshape(3, -1).T @ LUMINANCE_WEIGHTS
    ratio = emitter.product.pdf(np.zeros_like(d), d) / radiance
    assert ratio.max() / ratio.min() < 1.02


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
@pytest.mark.parametrize("map_name,compensation", [("blocky", 0.0), ("blocky", 0.5), ("sunsky", 0.5)])
def test_renders_unbiased_against_envmap(estimator, map_name, compensation, envmap_renders, maps_dir):
    """Welch + Bonferroni over the image mean and 16 blocks at a family-wise false-alarm rate of
    stats_support.ALPHA (1e-3) per comparison: these 6 comparisons falsely fail with probability 0.6 %.
    The sun-and-sky map is the stiff case (a sun 2e6 times its sky, spread by envmap's bilinear lookup);
    compensation 0.5 is the default, under which the dim sky's cells have weight 0 (the seed's rules
    keep them sampled)."""
    mi = use_variant("llvm_ad_rgb")
    emitter = {"type": "sh_envmap", "filename": map_file(map_name, maps_dir), "method": "product",
               "compensation": compensation}
    ours = block_means(mi, render_dict(mi, emitter, RENDER_CASES[estimator]), seed0=1000)
    ref = envmap_renders[(map_name, estimator)]
    print(f"{map_name} c={compensation} {estimator}: image mean off by "
          f"{100 * (ours[:, 0].mean() / ref[:, 0].mean() - 1):+.3f} % (p = {welch_pvalues(ours, ref)[0]:.3f})")
    assert not biased(ours, ref)


class ConstantLobePdf:
    """A deliberately biased product sampler: directions from the product warp, but the PDF (reported
    with the sample and by pdf_direction) of the map alone."""

    def __init__(self, inner):
        self.inner = inner

    def bin_of(self, n):
        return self.inner.bin_of(n)

    def sample_located(self, b, sample, active, forward=None, back=None):
        import mitsuba as mi

        d_local, d, _, at = self.inner.sample_located(b, sample, active, forward, back)
        return d_local, d, self.inner.pdf(mi.Vector3f(0.0), d_local, active), at

    def pdf(self, n, d_local, active):
        import mitsuba as mi

        return self.inner.pdf(mi.Vector3f(0.0), d_local, active)


def test_renders_reject_a_biased_product_sampler(envmap_renders, maps_dir):
    """Power check: directions from the product, PDF of the map alone (no lobe): rejected."""
    mi = use_variant("llvm_ad_rgb")
    scene = mi.load_dict(render_dict(mi, {"type": "sh_envmap", "filename": map_file("blocky", maps_dir),
                                          "method": "product"}, RENDER_CASES["nee"]))
    emitter = scene.emitters()[0]
    emitter._product = ConstantLobePdf(emitter._product)
    ours = block_means(mi, scene, seed0=2000)
    print(f"biased: image mean off by {100 * (ours[:, 0].mean() / envmap_renders[('blocky', 'nee')][:, 0].mean() - 1):+.3f} %")
    assert biased(ours, envmap_renders[("blocky", "nee")])



def test_out_arrays_and_reference_for_the_product_warp():
    """`out=` is filled and returned; `reference=True` runs the f64 code, which the float32 kernels
    follow to float32 rounding; bad `out` and `reference` arguments are named."""
    warp = ProductWarp(luminance(sun_sky_map(32, 64)), bins=3, cell_rows=8)
    rng = np.random.default_rng(4)
    n = np.broadcast_to(NORMALS[0], (500, 3))
    u = rng.random((500, 2))
    out = (np.empty((500, 3)), np.empty(500))
    d, p = warp.sample(n, u, out=out)
    assert d is out[0] and p is out[1]
    q = np.empty(500)
    assert warp.pdf(n, d, out=q) is q
    np.testing.assert_array_equal(q, p)
    d64, p64 = warp.sample(n, u, reference=True)
    close = np.linalg.norm(d - d64, axis=1) < 1e-5
    assert close.mean() > 0.99
    np.testing.assert_allclose(p[close], p64[close], rtol=1e-4)
    for bad in [(np.empty((500, 3), np.float32), np.empty(500)), (np.empty((499, 3)), np.empty(500)), np.empty(500)]:
        with pytest.raises(ValueError, match=r"^out"):
            warp.sample(n, u, out=bad)
    with pytest.raises(ValueError, match=r"^out"):
        warp.pdf(n, d, out=np.empty(3))
    with pytest.raises(ValueError, match=r"^reference"):
        warp.pdf(n, d, reference=1)


def test_product_renders_after_a_scalar_variant_imported_it():
    """The product walk's Mitsuba types are those of the variant active at each call, not of the one
    active when its module was first imported (here scalar_rgb, through register()): a fresh
    interpreter, as a user who starts in scalar_rgb and switches."""
    import subprocess
    import sys

    code = (
        "import mitsuba as mi, numpy as np\n"
        "mi.set_variant('scalar_rgb')\n"
        "import mitsuba_plugin\n"
        "mitsuba_plugin.register()\n"
        "mi.set_variant('llvm_ad_rgb')\n"
        "scene = mitsuba_plugin.load_file('scenes/heldout/metals.xml', emitter='sh_envmap', method='product',"
        " res=8, spp=2)\n"
        "img = np.array(mi.render(scene))\n"
        "assert np.isfinite(img).all() and img.mean() > 0\n"
        "print('ok')\n"
    )
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    r = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-2000:]


@pytest.mark.parametrize("cell_rows", [1, 4, 32, 64])
def test_cell_words_pack_the_thresholds_exactly(cell_rows):
    """The Dr.Jit walk's cell table packs each slot's alias threshold (a lattice index) and alias into
    one 32-bit word: unpacked, they are the float32 threshold and the alias bit for bit, for grids of 2 to
    8192 cells; a threshold off the lattice is refused rather than rounded."""
    from mitsuba_plugin.plugins.drjit_product import cell_packing, pack_cells

    lum = luminance(sun_sky_map(32, 64, 1.0))
    t = ProductWarp(lum, bins=3, cell_rows=cell_rows, epsilon=1e-4, compensation=0.5).tables()
    slots = int(t["cell_slots"])
    words = pack_cells(t["cell_q"], t["cell_alias"], slots)
    bits, step = cell_packing(slots)
    q = ((words & ((1 << bits) - 1)).astype(np.float32) * np.float32(step)).astype(np.float32)
    assert np.array_equal(q, np.asarray(t["cell_q"], dtype=np.float32))
    assert np.array_equal(words >> bits, np.asarray(t["cell_alias"], dtype=np.uint32))
    assert 0 < np.count_nonzero(q < 1) and bits + max(0, (slots - 1).bit_length()) <= 24
    off = np.array(t["cell_q"], dtype=np.float64)
    off[np.argmax((off > 0) & (off < 1))] += step / 3
    with pytest.raises(ValueError, match="cell_q"):
        pack_cells(off, t["cell_alias"], slots)

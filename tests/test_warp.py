"""The robust warp and its baselines on the seed's blocky case (order 6: large negative parts)."""

import numpy as np
import pytest
from scipy import stats

from conftest import sphere_grid
from mitsuba_plugin import SHWarp, eval_sh

DEPTH = 8
#: Per-test false-alarm rate of the chi-square tests (probability of rejecting a correct sampler).
ALPHA = 1e-3


def cell_bins(warp: SHWarp, dirs: np.ndarray, level: int) -> np.ndarray:
    """Index of the level-`level` cell of the warp's (z, phi) grid containing each direction."""
    res = 2**level
    z = np.clip(dirs[:, 2], -1, 1)
    phi = np.mod(np.arctan2(dirs[:, 1], dirs[:, 0]), 2 * np.pi)
    i = np.minimum(((z + 1) / 2 * res).astype(int), res - 1)
    j = np.minimum((phi / (2 * np.pi) * res).astype(int), res - 1)
    return i * res + j


def expected_cell_probabilities(warp: SHWarp, level: int) -> np.ndarray:
    """Integral of the PDF over each level-`level` cell, from the leaf table."""
    leaf = warp.tables()["leaf_pdf"] * 4 * np.pi / 4**warp.depth
    k = 2 ** (warp.depth - level)
    res = 2**level
    return leaf.reshape(res, k, res, k).sum(axis=(1, 3)).ravel()


def chi_square_pvalue(counts: np.ndarray, probs: np.ndarray) -> float:
    n = counts.sum()
    expected = n * probs
    keep = expected >= 5  # pool the sparse cells into one
    obs = np.append(counts[keep], counts[~keep].sum())
    exp = np.append(expected[keep], expected[~keep].sum())
    if exp[-1] == 0:
        obs, exp = obs[:-1], exp[:-1]
    if np.any((exp == 0) & (obs > 0)):
        return 0.0
    chi2 = ((obs - exp) ** 2 / exp).sum()
    return float(stats.chi2.sf(chi2, len(obs) - 1))


@pytest.fixture(scope="module")
def robust(blocky_coeffs):
    return SHWarp(blocky_coeffs, depth=DEPTH, epsilon=0.1)


def test_reconstruction_has_large_negative_parts(blocky_coeffs):
    d, w = sphere_grid(200, 400)
    f = eval_sh(blocky_coeffs, d)
    negative_area = w[f < 0].sum() / (4 * np.pi)
    assert f.min() < -0.1 * f.max() and negative_area > 0.15


def test_pdf_integrates_to_one(robust):
    # Exactly by cells (the leaf table), and by an independent, non-aligned quadrature.
    leaf = robust.tables()["leaf_pdf"]
    assert leaf.sum() * 4 * np.pi / leaf.size == pytest.approx(1.0, abs=1e-12)
    d, w = sphere_grid(1000, 2000)
    assert np.dot(robust.pdf(d), w) == pytest.approx(1.0, abs=1e-3)


def test_pdf_positive_everywhere(robust):
    leaf = robust.tables()["leaf_pdf"]
    assert leaf.min() > 0 and np.isfinite(leaf).all()
    assert leaf.min() >= 0.1 ** (2 * DEPTH) / (4 * np.pi) * 4**DEPTH
    d, _ = sphere_grid(300, 600)
    assert robust.pdf(d).min() > 0


def test_sample_pdf_equals_pdf_of_direction(robust):
    u = np.random.default_rng(5).random((200_000, 2))
    d, p = robust.sample(u)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-14)
    np.testing.assert_allclose(p, robust.pdf(d), rtol=1e-9, atol=0)
    # The kernel's f32 walk: directions within f32 rounding of the f64 walk's, whose exact inverse
    # `invert` is, except where u lies within rounding of a split edge (about 1 in 10^5).
    close = np.abs(robust.invert(d) - u).max(axis=1) < 1e-6
    assert close.mean() > 1 - 1e-4, close.mean()
    d_ref, p_ref = robust.sample(u, reference=True)
    np.testing.assert_allclose(np.linalg.norm(d_ref, axis=1), 1.0, atol=1e-14)
    np.testing.assert_array_equal(p_ref, robust.pdf(d_ref))
    np.testing.assert_allclose(robust.invert(d_ref), u, atol=1e-9)


def test_chi_square_one_million_samples(robust, blocky_coeffs):
    """10^6 samples binned on the warp's level-5 cells (1024 bins) against the PDF's cell integrals;
    rejects at p < ALPHA. The same test on samples of the biased `clamp` warp must reject."""
    n = 1_000_000
    u = np.random.default_rng(2024).random((n, 2))
    probs = expected_cell_probabilities(robust, 5)
    d, _ = robust.sample(u)
    counts = np.bincount(cell_bins(robust, d, 5), minlength=probs.size)
    p_value = chi_square_pvalue(counts, probs)
    assert p_value > ALPHA, p_value
    clamp = SHWarp(blocky_coeffs, depth=DEPTH, method="clamp")
    d_clamp, _ = clamp.sample(u)
    counts = np.bincount(cell_bins(robust, d_clamp, 5), minlength=probs.size)
    assert chi_square_pvalue(counts, probs) < ALPHA


def test_epsilon_one_half_is_exactly_uniform(blocky_coeffs):
    w = SHWarp(blocky_coeffs, depth=6, epsilon=0.5)
    d, p = w.sample(np.random.default_rng(1).random((1000, 2)))
    assert np.all(p == 1 / (4 * np.pi))
    assert np.all(w.tables()["leaf_pdf"] == 1 / (4 * np.pi))


def test_small_epsilon_tends_to_leaf_distribution_of_nonnegative_function():
    from mitsuba_plugin import project_latlong
    from mitsuba_plugin.latlong import latlong_directions

    # (1 + z)^8 / 256 + 1e-3 is of degree 8, so its order-8 projection barely differs from it: positive,
    # with a contrast of 1000:1 and z-split probabilities down to 0.0064.
    z = latlong_directions(256, 512)[..., 2]
    c = project_latlong((1 + z) ** 8 / 256 + 1e-3, 8)
    d, _ = sphere_grid(200, 400)
    assert eval_sh(c, d).min() > 0
    depth = 6
    # Leaf-resolution distribution of f^: the warp at an epsilon below every split probability.
    exact = SHWarp(c, depth=depth, epsilon=1e-12).tables()
    assert 1e-3 < exact["split_z"].min() < 1e-2
    errors = []
    for eps in [0.1, 0.01, 0.001, 1e-4]:
        leaf = SHWarp(c, depth=depth, epsilon=eps).tables()["leaf_pdf"]
        errors.append(np.abs(leaf / exact["leaf_pdf"] - 1).max())
    # The error shrinks with epsilon and vanishes once epsilon is below every split probability.
    assert errors[0] > errors[1] > 0 and errors[2] == errors[3] == 0, errors
    exact = exact["leaf_pdf"]
    # And epsilon 1e-12 itself is f^'s leaf distribution: ratios of leaf pdfs are ratios of integrals.
    from mitsuba_plugin._core import region_integral

    res = 2**depth
    for i, j in [(0, 0), (10, 40), (63, 63), (31, 7)]:
        z = (-1 + 2 * i / res, -1 + 2 * (i + 1) / res)
        ph = (2 * np.pi * j / res, 2 * np.pi * (j + 1) / res)
        expect = region_integral(c, *z, *ph) / (c[0] * np.sqrt(4 * np.pi)) / (4 * np.pi / res**2)
        assert exact[i, j] == pytest.approx(expect, rel=1e-9)


def test_clamp_has_zero_pdf_where_the_map_is_positive(blocky_coeffs):
    from mitsuba_plugin import luminance
    from mitsuba_plugin.latlong import latlong_directions
    from mitsuba_plugin.tools.maps import blocky_map

    clamp = SHWarp(blocky_coeffs, depth=DEPTH, method="clamp")
    img = luminance(blocky_map())
    dirs = latlong_directions(*img.shape).reshape(-1, 3)
    p = clamp.pdf(dirs)
    starved = (p == 0) & (img.ravel() > 0)
    assert starved.any(), "clamp should leave part of the lit map unsampled"


def test_offset_positive_with_offset_near_minus_min(blocky_coeffs):
    off = SHWarp(blocky_coeffs, depth=DEPTH, method="offset")
    assert off.tables()["leaf_pdf"].min() > 0
    d, _ = sphere_grid(1500, 3000)
    f = eval_sh(blocky_coeffs, d)
    dense_min = f.min()
    # Found minimum is at or below the dense grid's (it searches continuously), and the offset is
    # -min + at most the documented margin 1e-7 max|f^| (plus the grid's own coarseness).
    assert off.offset >= -dense_min - 1e-12
    assert off.offset <= -dense_min + 1e-7 * np.abs(f).max() + 1e-4 * np.abs(f).max()
    from mitsuba_plugin._core import find_minimum

    fmin, _, fmax = find_minimum(blocky_coeffs)
    assert off.offset == pytest.approx(-fmin + 1e-7 * fmax, rel=1e-12)


def test_uniform_and_offset_and_clamp_samples_match_their_pdf(blocky_coeffs):
    u = np.random.default_rng(9).random((300_000, 2))
    for method in ["uniform", "offset", "clamp"]:
        w = SHWarp(blocky_coeffs, depth=DEPTH, method=method)
        d, p = w.sample(u)
        np.testing.assert_array_equal(p, w.pdf(d))
        counts = np.bincount(cell_bins(w, d, 4), minlength=256)
        assert chi_square_pvalue(counts, expected_cell_probabilities(w, 4)) > ALPHA, method


def test_tables_layout(robust):
    t = robust.tables()
    k = t["depth"]
    assert t["level_offsets"] == [(4**i - 1) // 3 for i in range(k + 1)]
    assert t["split_z"].shape == ((4**k - 1) // 3,) and t["split_phi"].shape == (2 * (4**k - 1) // 3,)
    assert t["leaf_pdf"].shape == (2**k, 2**k)
    assert np.all((t["split_z"] >= 0.1) & (t["split_z"] <= 0.9))
    # Walking the tables by hand reproduces the leaf pdf.
    i, j, mass = 0, 0, 1.0
    path = [(1, 0), (0, 1), (1, 1), (0, 0), (1, 0), (1, 1), (0, 1), (1, 0)]
    for level, (up, right) in enumerate(path):
        node = t["level_offsets"][level] + i * 2**level + j
        pz = t["split_z"][node]
        pp = t["split_phi"][2 * node + up]
        mass *= (pz if not up else 1 - pz) * (pp if not right else 1 - pp)
        i, j = 2 * i + up, 2 * j + right
    assert t["leaf_pdf"][i, j] == pytest.approx(mass * 4**k / (4 * np.pi), rel=1e-14)


def test_out_arrays_are_filled_and_returned(robust):
    u = np.random.default_rng(8).random((1000, 2))
    d0, p0 = robust.sample(u)
    out = (np.empty((1000, 3)), np.empty(1000))
    d, p = robust.sample(u, out=out)
    assert d is out[0] and p is out[1]
    np.testing.assert_array_equal(d, d0)
    np.testing.assert_array_equal(p, p0)
    q = np.empty(1000)
    assert robust.pdf(d0, out=q) is q
    np.testing.assert_array_equal(q, p0)
    for bad in [(np.empty((999, 3)), np.empty(1000)), (np.empty((1000, 3), np.float32), np.empty(1000)),
                (np.empty((3, 1000)).T, np.empty(1000)), np.empty((1000, 3))]:
        with pytest.raises(ValueError, match=r"^out"):
            robust.sample(u, out=bad)
    ro = np.empty(1000)
    ro.flags.writeable = False
    with pytest.raises(ValueError, match=r"^out: .*read-only"):
        robust.pdf(d0, out=ro)
    with pytest.raises(ValueError, match=r"^reference"):
        robust.sample(u, reference="yes")


def test_kernel_paths_agree_from_python(robust):
    """The batch kernels on the portable path (forced with SH_SAMPLING_ISA in a fresh interpreter)
    give bit for bit the results of the CPU's widest path."""
    import subprocess
    import sys

    from mitsuba_plugin import kernel_isa

    assert kernel_isa() in ("portable", "avx2", "avx512")
    code = ("import hashlib, numpy as np, sys; from mitsuba_plugin import SHWarp, kernel_isa; "
            "c = np.load(sys.argv[1]); w = SHWarp(c, depth=8, epsilon=0.1); "
            "u = np.random.default_rng(3).random((50_001, 2)); d, p = w.sample(u); q = w.pdf(d + 1e-3); "
            "print(kernel_isa(), hashlib.sha256(d.tobytes() + p.tobytes() + q.tobytes()).hexdigest())")
    import os
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "c.npy")
        np.save(path, robust.coeffs)
        runs = {}
        for isa in ("", "portable"):
            env = dict(os.environ, SH_SAMPLING_ISA=isa)
            out = subprocess.run([sys.executable, "-c", code, path], env=env, capture_output=True, text=True, check=True)
            runs[isa] = out.stdout.split()
    assert runs["portable"][0] == "portable"
    assert runs[""][1:] == runs["portable"][1:]
    # A path the CPU does not run (or no such path) is reported once and the best one used.
    env = dict(os.environ, SH_SAMPLING_ISA="sse9")
    out = subprocess.run([sys.executable, "-c", "from mitsuba_plugin import kernel_isa; print(kernel_isa())"], env=env,
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == kernel_isa() and "SH_SAMPLING_ISA=\"sse9\"" in out.stderr


def test_warp_from_precomputed_leaves_is_the_warp():
    """sh_envmap builds its robust warp from the leaf integrals its automatic epsilon computed: the
    same warp, bit for bit, as from the coefficients."""
    from mitsuba_plugin import _core, project_latlong

    rng = np.random.default_rng(1)
    c = project_latlong(rng.random((64, 128)) ** 4, 12)
    u = rng.random((5000, 2))
    d = rng.normal(size=(5000, 3))
    for depth, eps in ((0, 0.1), (6, 0.01), (9, 0.003)):
        a = SHWarp(c, depth=depth, epsilon=eps)
        b = SHWarp._robust_from_leaves(c, _core.leaf_integrals(c, depth), depth, eps)
        np.testing.assert_array_equal(a.pdf(d), b.pdf(d))
        for x, y in zip(a.sample(u), b.sample(u)):
            np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError, match="leaves"):
        SHWarp._robust_from_leaves(c, np.ones(7), 2, 0.1)
    with pytest.raises(ValueError, match="leaves"):
        SHWarp._robust_from_leaves(c, np.full(16, np.nan), 2, 0.1)
    with pytest.raises(ValueError, match="epsilon"):
        SHWarp._robust_from_leaves(c, np.ones(16), 2, 0.0)


def test_float32_tables_are_the_float64_ones_rounded():
    """``SHWarp.tables32`` (what the Dr.Jit walk reads, made in Rust) equals the float64 tables rounded to
    float32 as ``leaf_pdf32`` rounds them, at depths 0 to 7 and epsilons down to 1e-6."""
    from mitsuba_plugin.plugins.drjit_warp import leaf_pdf32

    rng = np.random.default_rng(5)
    for depth, eps in ((0, 0.5), (3, 0.1), (7, 1e-6)):
        c = rng.normal(size=(9 + 1) ** 2) / np.arange(1, 101)
        c[0] = 0.05  # rings negative: robust leaves far below the rest
        w = SHWarp(c, depth=depth, epsilon=eps)
        t, t32 = w.tables(), w.tables32()
        assert t32["split_z"].dtype == np.float32 and t32["leaf_pdf"].dtype == np.float32
        np.testing.assert_array_equal(t32["split_z"], t["split_z"].astype(np.float32))
        np.testing.assert_array_equal(t32["split_phi"], t["split_phi"].astype(np.float32))
        np.testing.assert_array_equal(t32["leaf_pdf"], leaf_pdf32(t["leaf_pdf"]).ravel())
        np.testing.assert_array_equal(t32["level_offsets"], t["level_offsets"])

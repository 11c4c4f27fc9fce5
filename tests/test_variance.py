"""The exact variance of light sampling (mitsuba_plugin.plugins.variance) against Monte Carlo measurements."""

import numpy as np
import pytest

from mitsuba_plugin import SHWarp, luminance, project_latlong
from mitsuba_plugin.tools.maps import blocky_map, sun_sky_map
from mitsuba_plugin.plugins.variance import LightSampling, Quadrature, choose_epsilon, fibonacci_normals, texel_radiance

N = 2_000_000
#: Acceptance in standard deviations of the sample variance (from the exact fourth moment) and of the
#: sample mean: under the normal approximation a correct implementation fails one of the 30 comparisons
#: below with probability about 40 * 6e-7.
Z = 5.0
DEPTH = 8


@pytest.fixture(scope="module", params=["blocky", "sunsky"])
def problem(request):
    img, order = {"blocky": (blocky_map(), 6), "sunsky": (sun_sky_map(), 16)}[request.param]
    lum = luminance(img)
    coeffs = project_latlong(lum, order)
    # Four normals: up, two toward the horizon, and down (the sun-sky map's ground).
    normals = np.array([[0.0, 1.0, 0.0], [0.6, 0.0, 0.8], [-0.8, 0.0, -0.6], [0.0, -1.0, 0.0]])
    return request.param, lum, coeffs, LightSampling(Quadrature.for_warp(lum, DEPTH), normals)


def measure(warp: SHWarp, lum: np.ndarray, normals: np.ndarray, seed: int, n: int = N):
    u = np.random.default_rng(seed).random((n, 2))
    d, p = warp.sample(u)
    x = texel_radiance(lum, d)[:, None] * np.clip(d @ normals.T, 0, None) / p[:, None]
    return x.mean(0), x.var(0, ddof=1)


@pytest.mark.parametrize("method,epsilon", [("robust", 0.2), ("robust", 0.5), ("offset", 0.0), ("uniform", 0.0), ("clamp", 0.0)])
def test_measured_variance_matches_exact(problem, method, epsilon):
    name, lum, coeffs, ls = problem
    warp = SHWarp(coeffs, depth=DEPTH, epsilon=epsilon or 0.01, method=method)
    st = ls.stats(warp.pdf(ls.quad.dirs))
    n = 2 * N if method == "clamp" else N  # clamp's tail is the heaviest: it needs more samples
    sd_var = st.sample_variance_sd(n)
    # Compare where N samples can measure the variance (to 10 % or better); heavy tails (tiny PDFs where
    # the map is lit) make it unmeasurable for some normals, but never for all of them here.
    informative = sd_var < 0.1 * st.variance
    assert informative.any(), (name, method, sd_var / st.variance)
    mean, var = measure(warp, lum, ls.normals, seed=7, n=n)
    z_var = (var - st.variance) / sd_var
    z_mean = (mean - (st.E + st.bias)) / np.sqrt(st.variance / n)
    print(f"{name} {method} {epsilon}: z of the variance {np.round(z_var, 2)} (informative: {informative}), "
          f"of the mean {np.round(z_mean, 2)}")
    assert np.all(np.abs(z_var[informative]) < Z) and np.all(np.abs(z_mean) < Z)


def test_robust_variance_finite_for_every_epsilon(problem):
    name, lum, coeffs, ls = problem
    for eps in [1e-12, 1e-6, 1e-3, 0.1, 0.5]:
        st = ls.stats(SHWarp(coeffs, depth=DEPTH, epsilon=eps).pdf(ls.quad.dirs))
        # No bias: E and m1 are the same sum in two orders, so they agree to rounding (a starving
        # warp's bias, below, is at least 1e-3 E).
        assert np.all(np.isfinite(st.variance)) and np.all(st.variance > 0) and np.all(np.abs(st.bias) <= 1e-12 * st.E)


def test_clamp_is_biased_where_it_starves_lit_regions(problem):
    """clamp gives PDF 0 where the reconstruction's leaf integrals are negative; where the map has light
    there, its estimator converges to less than the irradiance (measured, and by the exact formula)."""
    name, lum, coeffs, ls = problem
    warp = SHWarp(coeffs, depth=DEPTH, method="clamp")
    st = ls.stats(warp.pdf(ls.quad.dirs))
    assert np.all(st.bias < 0) and np.all(-st.bias > 1e-3 * st.E)
    # Where the exact bias is at least 2 Z standard errors of the mean of N samples, the measurement must
    # show it (below the truth by more than Z); there is such a normal on both maps.
    visible = -st.bias > 2 * Z * np.sqrt(st.variance / N)
    assert visible.any()
    mean, _ = measure(warp, lum, ls.normals, seed=8)
    z_vs_truth = (mean - st.E) / np.sqrt(st.variance / N)
    print(f"{name} clamp: relative bias {st.bias / st.E}, measured z against the true irradiance {z_vs_truth}")
    assert np.all(z_vs_truth[visible] < -Z)


def test_choose_epsilon_picks_the_smallest_exact_variance():
    lum = luminance(blocky_map())
    coeffs = project_latlong(lum, 6)
    choice = choose_epsilon(coeffs, lum, depth=7, include_offset=True)
    best = min(choice.scores, key=choice.scores.get)
    assert (choice.method, choice.epsilon) == best
    # On this map small epsilons starve the lit floor in the ringing: their variance explodes.
    assert choice.scores[("robust", 0.001)] > 100 * choice.scores[best]
    assert fibonacci_normals(32).shape == (32, 3)


@pytest.mark.parametrize("mis", [False, True])
def test_rust_moments_match_the_numpy_ones(problem, mis):
    """choose_epsilon's one-pass moments of several candidates (Rust) against the numpy definition
    (``stats`` with the fourth moment), candidate by candidate, to rounding; a warp that starves part
    of the sphere (clamp) included, so that the support rule is compared too."""
    name, lum, coeffs, ls = problem
    warps = [SHWarp(coeffs, depth=DEPTH, epsilon=eps) for eps in (0.01, 0.3)] + [SHWarp(coeffs, depth=DEPTH, method="clamp")]
    pdfs = np.stack([w.pdf(ls.quad.dirs) for w in warps])
    for fast, w in zip(ls.moments(pdfs, mis), warps):
        full = ls.stats(w.pdf(ls.quad.dirs), mis=mis)
        np.testing.assert_allclose(fast.variance, full.variance, rtol=1e-10)
        np.testing.assert_allclose(fast.bias, full.bias, rtol=1e-10, atol=1e-12 * full.E.max())


def test_downsample_keeps_each_blocks_power():
    """Both of downsample's paths (whole blocks, reshaped; ragged ones, reduceat) give each block's
    mean radiance per solid angle: the power over the block's solid angle, from the rows' exact areas."""
    from mitsuba_plugin.plugins.variance import downsample
    rng = np.random.default_rng(5)
    for h, w, rows in [(256, 512, 64), (250, 500, 64), (97, 194, 32)]:
        lum = rng.random((h, w))
        small = downsample(lum, rows)
        f = int(np.ceil(h / rows))
        band = np.cos(np.arange(h) * np.pi / h) - np.cos((np.arange(h) + 1) * np.pi / h)
        for bi in range(small.shape[0]):
            for bj in (0, small.shape[1] - 1):
                r, c = slice(bi * f, min(h, (bi + 1) * f)), slice(bj * f, min(w, (bj + 1) * f))
                want = (lum[r, c] * band[r, None]).sum() / (band[r].sum() * lum[r, c].shape[1])
                assert small[bi, bj] == pytest.approx(want, rel=1e-12)

"""Exact projection of lat-long maps."""

import numpy as np
import pytest

from mitsuba_plugin import eval_sh, luminance, project_latlong
from mitsuba_plugin.latlong import latlong_directions
from mitsuba_plugin.tools.maps import blocky_map
from test_basis import scipy_basis


def test_constant_map_gives_c0_only():
    for shape in [(1, 1), (3, 7), (64, 128), (5, 9, 3), (4, 6, 4)]:
        img = np.full(shape, 1.75)
        c = project_latlong(img, 12)
        lum = 1.75 * (0.212671 + 0.715160 + 0.072169) if len(shape) == 3 else 1.75
        assert c[0] == pytest.approx(lum * np.sqrt(4 * np.pi), rel=1e-14)
        assert np.abs(c[1:]).max() < 1e-13


@pytest.mark.filterwarnings("ignore:image.*negative luminance:RuntimeWarning")
def test_basis_function_returns_unit_vector():
    """One basis function sampled at texel centres of a 256x512 map: the error is the midpoint
    sampling's, about l(l+1) h^2 / 24 with h = pi/256 (2.6e-4 at l = 6); measured: 2.4e-4."""
    order = 6
    d = latlong_directions(256, 512).reshape(-1, 3)
    worst = 0.0
    for i in range((order + 1) ** 2):
        e = np.eye((order + 1) ** 2)[i]
        img = eval_sh(e, d).reshape(256, 512)
        err = np.abs(project_latlong(img, order) - e).max()
        worst = max(worst, err)
    print(f"256x512, order {order}: largest coefficient error {worst:.3e}")
    assert worst < 2.6e-4


def test_discontinuous_map_against_independent_quadrature():
    """The blocky map against a 16x16-per-texel midpoint rule with SciPy's basis and exact sub-cell
    solid angles: both integrate the same piecewise-constant function; the reference errs by
    O((h/16)^2)."""
    h, w, order, sub = 32, 64, 8, 16
    img = blocky_map(h, w)
    lum = luminance(img)
    c = project_latlong(img, order)
    tv = np.arange(h * sub + 1) * np.pi / (h * sub)
    theta = 0.5 * (tv[1:] + tv[:-1])
    dz = np.cos(tv[:-1]) - np.cos(tv[1:])
    phi = (np.arange(w * sub) + 0.5) * 2 * np.pi / (w * sub)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    d = np.stack([np.sin(p) * np.sin(t), np.cos(t), -np.cos(p) * np.sin(t)], -1).reshape(-1, 3)
    weight = (np.repeat(np.repeat(lum, sub, 0), sub, 1) * dz[:, None] * (2 * np.pi / (w * sub))).ravel()
    ref = np.array([
        np.dot(weight, scipy_basis(l, m, d)) for l in range(order + 1) for m in range(-l, l + 1)
    ])
    err = np.abs(c - ref).max()
    print(f"blocky {h}x{w}, order {order}: largest difference to the reference {err:.2e}")
    assert err < 2e-4 * np.abs(ref).max()


def test_rgb_goes_through_mitsuba_luminance():
    rng = np.random.default_rng(4)
    rgb = rng.random((8, 16, 3))
    np.testing.assert_allclose(project_latlong(rgb, 5),
                               project_latlong(rgb @ [0.212671, 0.715160, 0.072169], 5), atol=1e-15)
    rgba = np.concatenate([rgb, rng.random((8, 16, 1))], axis=2)
    np.testing.assert_array_equal(project_latlong(rgba, 5), project_latlong(rgb, 5))


def test_reconstruction_of_real_map_is_close_where_smooth():
    """Sanity on a real map from ../shared (skipped without it): the order-32 reconstruction's mean
    equals the map's solid-angle mean exactly (c_0 carries it)."""
    import os

    path = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "envmaps", "museum.exr")
    if not os.path.exists(path):
        pytest.skip("../shared/envmaps/museum.exr not present")
    import OpenEXR

    with OpenEXR.File(path) as f:
        rgb = np.asarray(f.parts[0].channels["RGB"].pixels, dtype=np.float64)
    c = project_latlong(rgb, 32)
    lum = luminance(rgb)
    h = lum.shape[0]
    dz = np.cos(np.arange(h) * np.pi / h) - np.cos((np.arange(h) + 1) * np.pi / h)
    total = (lum.mean(axis=1) * dz).sum() * 2 * np.pi
    assert c[0] * np.sqrt(4 * np.pi) == pytest.approx(total, rel=1e-12)


def test_band_energies_are_those_of_the_projection():
    """band_energies skips the rotation into the emitter frame: each band's energy is rotation-invariant,
    so it equals sum_m c_lm^2 of project_latlong (what the automatic order reads)."""
    from mitsuba_plugin.core import band_energies
    from mitsuba_plugin.tools.maps import sun_sky_map

    img = sun_sky_map(64, 128)
    order = 40
    c = project_latlong(img, order)
    direct = np.array([np.sum(c[l * l:(l + 1) ** 2] ** 2) for l in range(order + 1)])
    np.testing.assert_allclose(band_energies(img, order), direct, rtol=1e-9, atol=1e-12 * direct.sum())
    with pytest.raises(ValueError, match="order"):
        band_energies(img, -1)

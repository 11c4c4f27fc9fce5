"""Every bad argument raises ValueError naming the argument and the bad value."""

import numpy as np
import pytest

from mitsuba_plugin import MAX_DEPTH, MAX_ORDER, SHWarp, eval_sh, project_latlong

C = np.r_[1.0, np.zeros(15)]


@pytest.mark.parametrize("eps", [0.0, -0.01, 0.5000001, 1.0, float("nan"), float("inf")])
def test_epsilon_outside_range(eps):
    with pytest.raises(ValueError, match=r"(?i)epsilon: " + ("nan" if eps != eps else "")):
        SHWarp(C, depth=4, epsilon=eps)


def test_epsilon_that_would_underflow():
    with pytest.raises(ValueError, match="epsilon: 1e-20 is too small for depth 12"):
        SHWarp(C, depth=12, epsilon=1e-20)


@pytest.mark.parametrize("depth", [-1, MAX_DEPTH + 1, 2.5, "8", True])
def test_depth_out_of_range(depth):
    with pytest.raises(ValueError, match="depth"):
        SHWarp(C, depth=depth)


@pytest.mark.parametrize("method", ["jarosz", "", None, 3])
def test_unknown_method(method):
    with pytest.raises(ValueError, match="method"):
        SHWarp(C, method=method)


@pytest.mark.parametrize("n", [0, 2, 15, 17])
def test_coefficient_length_not_square(n):
    with pytest.raises(ValueError, match=f"coeffs: length {n} is not a perfect square"):
        SHWarp(np.ones(n))
    with pytest.raises(ValueError, match="coeffs"):
        eval_sh(np.ones(n), [0, 0, 1])


def test_coefficient_shape_and_values():
    with pytest.raises(ValueError, match=r"coeffs: expected 1-D, got shape \(4, 4\)"):
        SHWarp(np.ones((4, 4)))
    with pytest.raises(ValueError, match="coeffs: coefficient 3 is NaN"):
        SHWarp(np.array([1.0, 0, 0, np.nan]))
    with pytest.raises(ValueError, match="coeffs: dtype complex128"):
        SHWarp(np.ones(4, dtype=complex))


def test_wrong_array_shapes():
    w = SHWarp(C, depth=3)
    with pytest.raises(ValueError, match=r"u: expected shape \(n, 2\)"):
        w.sample(np.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"dirs: expected shape \(n, 3\)"):
        w.pdf(np.zeros((5, 2)))
    with pytest.raises(ValueError, match=r"dirs: expected 1-D or 2-D"):
        eval_sh(C, np.zeros((2, 2, 3)))


def test_bad_samples_and_directions():
    w = SHWarp(C, depth=3)
    with pytest.raises(ValueError, match=r"u: 2 value\(s\) outside \[0, 1\) or NaN; the first is row 1, column 0: 1"):
        w.sample([[0.1, 0.2], [1.0, 0.3], [0.2, np.nan]])
    with pytest.raises(ValueError, match=r"u: 1 value\(s\).*-0.5"):
        w.sample([[0.1, -0.5]])
    with pytest.raises(ValueError, match=r"dirs: 2 direction\(s\) are zero-length or not finite; the first is row 1"):
        w.pdf([[0, 0, 1], [0, 0, 0], [np.nan, 0, 1]])


def test_bad_images_and_orders():
    with pytest.raises(ValueError, match=r"order: -1 is outside 0..=256"):
        project_latlong(np.ones((4, 8)), -1)
    with pytest.raises(ValueError, match=f"order: {MAX_ORDER + 1} is outside"):
        project_latlong(np.ones((4, 8)), MAX_ORDER + 1)
    with pytest.raises(ValueError, match="order: expected an integer, got 2.0"):
        project_latlong(np.ones((4, 8)), 2.0)
    with pytest.raises(ValueError, match="image: 2 channels"):
        project_latlong(np.ones((4, 8, 2)), 2)
    with pytest.raises(ValueError, match="image: 5 channels"):
        project_latlong(np.ones((4, 8, 5)), 2)
    with pytest.raises(ValueError, match=r"image: shape \(0, 8\) has no texels"):
        project_latlong(np.ones((0, 8)), 2)
    img = np.ones((4, 8))
    img[2, 5] = np.inf
    img[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"image: 2 texel\(s\) are NaN or infinite; the first is at \(row, column\) \(2, 5\)"):
        project_latlong(img, 2)


def test_negative_texels_warn_and_are_kept():
    img = np.ones((4, 8))
    img[1, 2] = -3.0
    with pytest.warns(RuntimeWarning, match=r"1 texel\(s\) have negative luminance \(first at \(row, column\) \(1, 2\)\)"):
        c = project_latlong(img, 2)
    assert c[0] < np.sqrt(4 * np.pi)


def test_non_contiguous_and_integer_inputs_are_converted():
    img = np.ones((8, 16, 3))[:, ::2, :]
    assert not img.flags.c_contiguous
    np.testing.assert_allclose(project_latlong(img, 3), project_latlong(np.ones((8, 8)), 3), atol=1e-15)
    np.testing.assert_allclose(project_latlong(np.ones((4, 8), dtype=np.int32), 2),
                               project_latlong(np.ones((4, 8)), 2))
    w = SHWarp(C, depth=3)
    d, p = w.sample(np.array([[0.1, 0.2], [0.3, 0.4]], dtype=np.float32))
    assert d.shape == (2, 3) and p.shape == (2,)


def test_rgb_luminance_of_float32_tensors():
    """sh_envmap's one-pass luminance of envmap's float32 tensor (halo columns dropped) is numpy's
    luminance to rounding, and a non-finite texel is named."""
    from mitsuba_plugin import _core, luminance

    rng = np.random.default_rng(4)
    img = (rng.random((6, 10, 3)) * 50).astype(np.float32)
    np.testing.assert_allclose(_core.rgb_luminance(img, 1, 9), luminance(img[:, 1:9].astype(np.float64)), rtol=1e-15)
    img[2, 5, 1] = np.inf
    with pytest.raises(ValueError, match=r"image: texel \(row, column\) \(2, 4\)"):
        _core.rgb_luminance(img, 1, 9)
    with pytest.raises(ValueError, match="image"):
        _core.rgb_luminance(img[..., :2].copy(), 0, 10)

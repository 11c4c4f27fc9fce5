"""The stability campaign (issue 5), fast versions: every case of `scripts/stability.py` (which writes
docs/STABILITY.md from the full versions) must keep its invariants, every bad input must raise a
ValueError naming the argument, and the fixes the campaign made stay fixed."""

import importlib.util
import os
import sys
import warnings

import numpy as np
import pytest

from mitsuba_plugin import SHWarp, _core, project_latlong
from mitsuba_plugin.tools.maps import blocky_map

_path = os.path.join(os.path.dirname(__file__), "..", "scripts", "stability.py")
_spec = importlib.util.spec_from_file_location("stability", _path)
stability = importlib.util.module_from_spec(_spec)
sys.modules["stability"] = stability  # dataclasses look their module up there
_spec.loader.exec_module(stability)

CASES = [(group, k) for group, make in stability.GROUPS.items() for k in range(len(list(make(False))))]


@pytest.mark.parametrize("group,k", CASES, ids=[f"{g}-{k}" for g, k in CASES])
def test_case_keeps_its_invariants(group, k):
    """Leaf probabilities sum to 1 (1e-12), every PDF positive and finite (robust: >= eps^(2K)), the PDF
    that `sample` returns equals `pdf(direction)` exactly, unit directions, no NaN/Inf anywhere, for the
    random and the edge samples, poles, seam and deepest cell corners; plus each case's own checks
    (orthonormality to 1e-10, uniform where nothing better is defined)."""
    row = list(stability.GROUPS[group](False))[k]()
    assert not row.failures, f"{row.name} ({row.params}): {row.failures}"


F32 = list(range(len(list(stability.float32_cases(False)))))


@pytest.mark.parametrize("k", F32)
def test_float32_path_never_loses_a_direction(k):
    """Dr.Jit's float32 walk against the f64 warp on the stiff maps: no float32 PDF 0 where f64 is
    positive (over every leaf), PDFs equal to float32 rounding at the same direction, at most 0.1 % of
    samples on another branch."""
    row = list(stability.float32_cases(False))[k]()
    assert not row.failures, f"{row.name}: {row.failures}"


@pytest.mark.parametrize("name,argument,call", stability.invalid_inputs(), ids=[n for n, _, _ in stability.invalid_inputs()])
def test_invalid_input_is_a_clear_error(name, argument, call):
    result, ok = stability.run_invalid(call, argument)
    assert ok, f"{name}: {result}"


def test_projection_overflow_is_a_value_error():
    """Texels near the float64 maximum made the projection return NaN coefficients silently."""
    with pytest.raises(ValueError, match=r"image: the projection overflows float64 \(largest \|luminance\| 5e\+307\)"):
        project_latlong(np.full((4, 8), 5e307), 2)
    assert np.isfinite(project_latlong(np.full((4, 8), 1e306), 2)).all()


def test_bad_sample_message_is_readable():
    """A tiny bad u was printed as a 300-digit decimal."""
    w = SHWarp(np.r_[1.0, np.zeros(3)], depth=2)
    with pytest.raises(ValueError, match=r"u: 1 value\(s\) outside \[0, 1\) or NaN; the first is row 0, column 1: -1e-300$"):
        w.sample([[0.2, -1e-300]])


def test_tiny_epsilon_keeps_every_pdf_positive():
    """Below f64::EPSILON/2 a split's complement rounded to 0, so leaves got PDF 0 (fixed in the warp)."""
    c = project_latlong(blocky_map(), 6)
    for depth, eps in [(2, 1e-75), (6, 1e-24), (9, 3e-17)]:
        leaf = SHWarp(c, depth=depth, epsilon=eps).tables()["leaf_pdf"]
        assert leaf.min() > 0 and leaf.min() >= eps ** (2 * depth) * leaf.size / (4 * np.pi) * (1 - 1e-9)
        assert abs(leaf.sum() * 4 * np.pi / leaf.size - 1) < 1e-12


def test_extreme_coefficient_scales_give_the_same_warp():
    """Coefficients near f64::MAX made the warp silently uniform (fixed in the warp)."""
    c = project_latlong(blocky_map(), 6)
    ref = SHWarp(c, depth=6, epsilon=0.01).tables()["leaf_pdf"]
    for scale in [1e307, 1e308 / np.abs(c).max(), 1e-300]:
        leaf = SHWarp(c * scale, depth=6, epsilon=0.01).tables()["leaf_pdf"]
        np.testing.assert_allclose(leaf, ref, rtol=1e-12)


def test_robust_leaf_pdf_matches_the_warp():
    c = project_latlong(blocky_map(), 6)
    leaves = _core.leaf_integrals(c, 7)
    for eps in [0.5, 0.1, 1e-3, 1e-12]:
        np.testing.assert_array_equal(_core.robust_leaf_pdf(leaves, eps),
                                      SHWarp(c, depth=7, epsilon=eps).tables()["leaf_pdf"].ravel())
    with pytest.raises(ValueError, match="epsilon"):
        _core.robust_leaf_pdf(leaves, 0.0)
    # All candidates at once (choose_epsilon's call): each row is its candidate's warp, at the cells.
    eps = [0.5, 0.1, 1e-3, 1e-12]
    cells = np.random.default_rng(3).integers(0, len(leaves), 5000)
    rows = _core.robust_leaf_pdfs(leaves, eps, cells)
    for e, row in zip(eps, rows):
        np.testing.assert_array_equal(row, _core.robust_leaf_pdf(leaves, e)[cells])
    with pytest.raises(ValueError, match="epsilon"):
        _core.robust_leaf_pdfs(leaves, [0.1, 0.0], cells)
    with pytest.raises(ValueError, match="cells"):
        _core.robust_leaf_pdfs(leaves, [0.1], np.array([len(leaves)]))
    with pytest.raises(ValueError, match="cells"):
        _core.robust_leaf_pdfs(leaves, [0.1], np.array([-1]))


def test_inputs_that_are_converted():
    """Fortran-order, strided, float16/float32, bool and list inputs are converted; -0.0 is a valid u."""
    img = np.random.default_rng(0).random((6, 12)) + 0.1
    ref = project_latlong(img, 4)
    np.testing.assert_array_equal(project_latlong(np.asfortranarray(img), 4), ref)
    np.testing.assert_array_equal(project_latlong(np.repeat(img, 2, axis=1)[:, ::2], 4), ref)
    np.testing.assert_allclose(project_latlong(img.astype(np.float32), 4),
                               project_latlong(img.astype(np.float32).astype(np.float64), 4), rtol=0, atol=0)
    assert np.isfinite(project_latlong(img.astype(np.float16), 4)).all()
    np.testing.assert_allclose(project_latlong(img > 0.5, 4), project_latlong((img > 0.5).astype(float), 4))
    w = SHWarp(ref.tolist(), depth=5)
    u = np.random.default_rng(1).random((10, 4))[:, ::2]
    np.testing.assert_array_equal(w.sample(u)[1], w.sample(np.ascontiguousarray(u))[1])
    d0, p0 = w.sample([[-0.0, -0.0]])
    d1, p1 = w.sample([[0.0, 0.0]])
    assert np.array_equal(d0, d1) and p0[0] == p1[0] > 0
    d = np.asfortranarray(np.random.default_rng(2).normal(size=(50, 3)))
    np.testing.assert_array_equal(w.pdf(d), w.pdf(np.ascontiguousarray(d)))


def test_negative_texels_are_kept_with_a_warning_and_sampling_stays_positive():
    img = np.ones((16, 32))
    img[3:5, 7:20] = -5.0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        c = project_latlong(img, 8)
    assert any(issubclass(x.category, RuntimeWarning) and "negative luminance" in str(x.message) for x in caught)
    leaf = SHWarp(c, depth=8, epsilon=0.01).tables()["leaf_pdf"]
    assert leaf.min() > 0 and np.isfinite(leaf).all()

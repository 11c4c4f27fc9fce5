"""The SH basis against Dr.Jit's `sh_eval` and the SciPy formula of ARCHITECTURE.md."""

import numpy as np
import pytest
import scipy.special as sp

from conftest import random_directions
from mitsuba_plugin import eval_sh
from mitsuba_plugin.core import exact_sphere_rule


def scipy_basis(l: int, m: int, d: np.ndarray) -> np.ndarray:
    theta = np.arccos(np.clip(d[:, 2], -1, 1))
    phi = np.arctan2(d[:, 1], d[:, 0])
    y = sp.sph_harm_y(l, abs(m), theta, phi)
    if m == 0:
        return y.real
    return np.sqrt(2) * (y.real if m > 0 else y.imag)


@pytest.mark.parametrize("order", range(10))
def test_matches_drjit_sh_eval(order):
    """`eval_sh(c, d) = sum_i c_i dr.sh_eval(d, order)[i]`: to 1e-12 against Dr.Jit's float64
    evaluation, and against its float32 one (what Mitsuba's rgb variants use) within float32 rounding:
    Dr.Jit's own float32 error reaches 1.07e-6 at order 8 (measured; SciPy agrees with us to 1e-15)."""
    import drjit as dr
    from drjit.llvm import Array3f, Array3f64

    d = random_directions(200, seed=order)
    d = np.vstack([d, [[0, 0, 1], [0, 0, -1], [1, 0, 0]]])
    n = (order + 1) ** 2
    rng = np.random.default_rng(100 + order)
    coeffs = [np.eye(n)[i] for i in range(n)] + [rng.normal(size=n) / np.sqrt(n) for _ in range(3)]
    d32 = d.astype(np.float32)
    for dirs, basis, tol in [
        (d, dr.sh_eval(Array3f64(*d.T), order), 1e-12),
        (d32.astype(np.float64), dr.sh_eval(Array3f(*d32.T), order), 2e-6),
    ]:
        basis = [np.broadcast_to(np.array(b, dtype=np.float64), len(d)) for b in basis]
        for c in coeffs:
            expect = sum(c[i] * basis[i] for i in range(n))
            np.testing.assert_allclose(eval_sh(c, dirs), expect, rtol=0, atol=tol * np.abs(c).sum())


@pytest.mark.parametrize("order", [0, 1, 5, 16, 33, 64])
def test_matches_scipy_formula(order):
    d = random_directions(40, seed=7)
    d = np.vstack([d, [[0, 0, 1], [0, 0, -1], [0.6, 0.8, 0.0]]])
    # Unit coefficient vectors pick out single basis functions; check every one at these orders.
    indices = range((order + 1) ** 2) if order <= 16 else np.random.default_rng(order).integers(0, (order + 1) ** 2, 80)
    for i in indices:
        l = int(np.floor(np.sqrt(i)))
        m = int(i - l * (l + 1))
        c = np.zeros((order + 1) ** 2)
        c[i] = 1.0
        np.testing.assert_allclose(eval_sh(c, d), scipy_basis(l, m, d), rtol=0, atol=1e-11, err_msg=f"l={l} m={m}")


def test_orthonormal_on_exact_grid():
    """Full Gram matrix through `eval_sh` on an exact product rule at order 24 (order 128 is checked
    block by block in the Rust tests, where the full matrix is affordable)."""
    order = 24
    d, weights = exact_sphere_rule(order)
    n = (order + 1) ** 2
    basis = np.stack([eval_sh(np.eye(n)[i], d) for i in range(n)])
    gram = (basis * weights) @ basis.T
    assert np.abs(gram - np.eye(n)).max() < 1e-10


def test_single_direction_and_normalisation():
    c = np.random.default_rng(3).normal(size=16)
    d = np.array([0.2, -0.4, 0.5])
    assert isinstance(eval_sh(c, d), float)
    assert eval_sh(c, d) == pytest.approx(eval_sh(c, 7.0 * d), rel=1e-14)

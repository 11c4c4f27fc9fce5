import numpy as np
import pytest

from mitsuba_plugin import project_latlong
from mitsuba_plugin.tools.maps import blocky_map


@pytest.fixture(scope="session")
def blocky_coeffs():
    """The seed's test case at order 6: large negative parts in the reconstruction."""
    return project_latlong(blocky_map(), 6)


def random_directions(n: int, seed: int) -> np.ndarray:
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def sphere_grid(n_theta: int, n_phi: int, frame_offset: float = 0.123):
    """Midpoint product rule over (theta, phi) about the emitter frame's +y axis, deliberately not aligned
    with the warp's (z, phi) cells; returns directions (n, 3) and solid-angle weights (n,)."""
    theta = (np.arange(n_theta) + 0.5) * np.pi / n_theta
    phi = (np.arange(n_phi) + frame_offset) * 2 * np.pi / n_phi
    t, p = np.meshgrid(theta, phi, indexing="ij")
    d = np.stack([np.sin(p) * np.sin(t), np.cos(t), -np.cos(p) * np.sin(t)], axis=-1).reshape(-1, 3)
    w = (np.sin(t) * (np.pi / n_theta) * (2 * np.pi / n_phi)).ravel()
    return d, w

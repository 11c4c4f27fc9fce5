"""Shared helpers of the emitter tests: variants, maps written to EXR, emitters and small scenes."""

from __future__ import annotations

import os

import numpy as np

SHARED = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "envmaps")


def use_variant(name: str):
    import mitsuba as mi

    import mitsuba_plugin

    mi.set_variant(name)
    mitsuba_plugin.register()
    return mi


def map_file(name: str, folder: str) -> str:
    """Path of a test map: the project's generated ones written to `folder`, or a real one from
    ../shared (the caller skips when it is missing)."""
    import mitsuba as mi

    from mitsuba_plugin.tools.maps import blocky_map, sun_sky_map

    if name == "museum":
        return os.path.join(SHARED, "museum.exr")
    path = os.path.join(folder, f"{name}.exr")
    if not os.path.exists(path):
        img = {"blocky": blocky_map, "sunsky": sun_sky_map}[name]()
        mi.Bitmap(img.astype(np.float32)).write(path)
    return path


def random_samples(n: int, seed: int):
    """float32 samples (n, 2), and as an `mi.Point2f` in JIT variants (None in scalar ones)."""
    import drjit as dr
    import mitsuba as mi

    u = np.random.default_rng(seed).random((n, 2)).astype(np.float32)
    return u, (mi.Point2f(u[:, 0], u[:, 1]) if dr.is_jit_v(mi.Float) else None)


def vec_to_numpy(v) -> np.ndarray:
    """(n, 3) array of a Dr.Jit 3-vector."""
    return np.stack([np.array(v.x), np.array(v.y), np.array(v.z)], axis=-1)

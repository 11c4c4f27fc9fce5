"""How sh_bsdf's parameters trade sampling quality for build time: the table behind its defaults.

    python scripts/bsdf_defaults.py

For GGX roughconductor (alpha 0.1, 0.3), roughplastic (alpha 0.1) and diffuse, the relative variance
of the sample weight ``f cos / pdf`` (luminance) under a constant environment, averaged over 24 incident
directions with 100,000 samples each, for the nested BSDF's own sampling and for sh_bsdf at several
settings, with the build time of each sh_bsdf. A perfect sampler of the lobe scores 0. A few minutes
on 2 cores (``llvm_ad_rgb``).
"""

from __future__ import annotations

import time

import drjit as dr
import mitsuba as mi
import numpy as np

BSDFS = {"GGX 0.1": {"type": "roughconductor", "distribution": "ggx", "alpha": 0.1},
         "GGX 0.3": {"type": "roughconductor", "distribution": "ggx", "alpha": 0.3},
         "roughplastic 0.1": {"type": "roughplastic", "distribution": "ggx", "alpha": 0.1},
         "diffuse": {"type": "diffuse"}}
SETTINGS = [dict(order=16, depth=6, epsilon=0.05, bins=8), dict(order=32, depth=7, epsilon=0.1, bins=8),
            dict(order=48, depth=7, epsilon=0.05, bins=8), dict(order=48, depth=7, epsilon=0.05, bins=16),
            dict(order=64, depth=7, epsilon=0.05, bins=8)]
DIRECTIONS, SAMPLES = 24, 100_000


def main() -> None:
    mi.set_variant("llvm_ad_rgb")
    import mitsuba_plugin
    from mitsuba_plugin.core import LUMINANCE_WEIGHTS

    mitsuba_plugin.register()
    rng = np.random.default_rng(1)
    cz = (np.arange(DIRECTIONS) + rng.random(DIRECTIONS)) / DIRECTIONS
    phi = rng.random(DIRECTIONS) * 2 * np.pi
    sz = np.sqrt(1 - cz**2)
    wi = np.repeat(np.c_[sz * np.cos(phi), sz * np.sin(phi), cz], SAMPLES, axis=0).astype(np.float32)
    n = len(wi)
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.wi = mi.Vector3f(*wi.T)
    sample1 = mi.Float(rng.random(n).astype(np.float32))
    sample2 = mi.Point2f(*rng.random((n, 2)).astype(np.float32).T)

    def relative_variance(bsdf) -> float:
        _, w = bsdf.sample(mi.BSDFContext(), si, sample1, sample2)
        w = (np.array(w).reshape(3, -1).T @ LUMINANCE_WEIGHTS).reshape(DIRECTIONS, SAMPLES)
        return float(np.mean(w.var(1) / np.maximum(w.mean(1), 1e-12) ** 2))

    print("| settings | " + " | ".join(BSDFS) + " | build (largest) |\n|---|" + "---:|" * (len(BSDFS) + 1))
    print("| nested BSDF's own sampling | " + " | ".join(f"{relative_variance(mi.load_dict(d)):.3f}"
                                                       for d in BSDFS.values()) + " | - |", flush=True)
    for s in SETTINGS:
        cells, build = [], 0.0
        for d in BSDFS.values():
            t0 = time.perf_counter()
            bsdf = mi.load_dict({"type": "sh_bsdf", "inner": d, **s})
            build = max(build, time.perf_counter() - t0)
            cells.append(f"{relative_variance(bsdf):.3f}")
        label = ", ".join(f"{k} {v}" for k, v in s.items())
        print(f"| {label} | " + " | ".join(cells) + f" | {build:.2f} s |", flush=True)


if __name__ == "__main__":
    main()

"""Exact variance of irradiance estimators with product sampling against a texel-exact map sampler.

    python scripts/product_variance.py [--levels K] [--normals N]

For each map (the generated ones in scenes/maps, and ../shared's museum when present) prints, as a
markdown table, the mean relative variance Var/E^2 over N Fibonacci normals of the irradiance
estimator with light sampling alone and MIS-combined with cosine sampling (``variance.LightSampling``):
for a PDF proportional to the texel luminance (what Mitsuba's envmap approximates) and for
``ProductWarp`` with each lobe and a ladder of epsilons. About a minute on 2 cores.
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from mitsuba_plugin import ProductWarp, luminance
from mitsuba_plugin.maps import read_exr
from mitsuba_plugin.variance import LightSampling, Quadrature, fibonacci_normals

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MAPS = {"studio": "scenes/maps/studio.exr", "sunsky": "scenes/maps/sunsky.exr", "blocky": "scenes/maps/blocky.exr",
        "museum": "../shared/envmaps/museum.exr"}
CANDIDATES = [("robust", 0.003), ("robust", 0.01), ("robust", 0.1), ("offset", 0.01)]


def texel_pdf(lum: np.ndarray, quad: Quadrature) -> np.ndarray:
    h, w = lum.shape
    rows = np.cos(np.arange(h) * np.pi / h) - np.cos((np.arange(h) + 1) * np.pi / h)
    return quad.radiance / ((lum * rows[:, None]).sum() * 2 * np.pi / w)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--levels", type=int, default=4, help="product levels (default: 4, the emitter's)")
    ap.add_argument("--normals", type=int, default=16)
    args = ap.parse_args()
    normals = fibonacci_normals(args.normals)
    head = ["texel PDF"] + [f"product {lobe} {eps:g}" for lobe, eps in CANDIDATES]
    print("| map, estimator | " + " | ".join(head) + " |\n|---|" + "---|" * len(head))
    for name, rel in MAPS.items():
        path = os.path.join(ROOT, rel)
        if not os.path.exists(path):
            continue
        lum = luminance(read_exr(path).astype(np.float64))
        quad = Quadrature.of(lum, 768)
        depth = int(min(10, max(6, np.ceil(np.log2(lum.shape[0])))))

        def score(pdf_of, mis):
            return np.mean([LightSampling(quad, n[None]).stats(pdf_of(n), fourth=False, mis=mis).relative_variance
                            for n in normals])

        warps = [ProductWarp(lum, depth=depth, product_levels=min(args.levels, depth), epsilon=e, lobe=l)
                 for l, e in CANDIDATES]
        fns = [lambda n: texel_pdf(lum, quad)] + [
            (lambda w: lambda n: w.pdf(np.broadcast_to(n, quad.dirs.shape), quad.dirs))(w) for w in warps]
        for mis in (False, True):
            cells = [f"{score(f, mis):.3g}" for f in fns]
            print(f"| {name}, {'MIS with cosine' if mis else 'light alone'} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()

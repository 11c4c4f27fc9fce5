"""Render cost of product sampling and ``sh_path`` against ``envmap mis_compensation=true``, interleaved
in one process: the harness behind the render-time ratios of docs/PRODUCT.md ("Compact cell packets")
and docs/SH_PATH.md.

    python scripts/render_cost.py SCENE.xml [SPP] [NAME='{"product_cells": 16}' ...]

Loads the scene with ``envmap_mis`` under Mitsuba's ``path``, ``sh_envmap_product`` under ``path`` and
the plain ``envmap`` under ``sh_path`` (each extra ``NAME=JSON`` adds an ``sh_path`` with those
properties), compiles each at 1, 4 and SPP spp, then renders each 10 times at 128x128, max_depth 4, in
a rotating order, and prints each one's median time and its ratio to ``envmap-mis``'s. Timing only:
the images are not compared.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def main() -> int:
    if len(sys.argv) < 2:
        print(__doc__)
        return 2
    import drjit as dr
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    import mitsuba_plugin
    from mitsuba_plugin.plugins.scene import load_file
    from mitsuba_plugin.tools import report as rp

    scene_path = sys.argv[1]
    spp = int(sys.argv[2]) if len(sys.argv) > 2 else 64
    mitsuba_plugin.register()
    setups = {"envmap-mis": ("envmap_mis", {"type": "path"}), "product": ("sh_envmap_product", {"type": "path"}),
              "sh_path": ("envmap", {"type": "sh_path"})}
    for extra in sys.argv[3:]:
        name, props = extra.split("=", 1)
        setups[name] = ("envmap", {"type": "sh_path", **json.loads(props)})
    runs = {}
    for name, (emitter, props) in setups.items():
        scene = load_file(scene_path, res=128, emitter=emitter)
        integrator = mi.load_dict({**props, "max_depth": 4})
        for s in (1, 4, spp):
            rp.render_timed(mi, dr, scene, integrator, s, seed=1)  # compile
        runs[name] = (scene, integrator)
    times = {name: [] for name in runs}
    order = list(runs)
    for r in range(10):
        for name in order[r % len(order):] + order[:r % len(order)]:
            scene, integrator = runs[name]
            times[name].append(rp.render_timed(mi, dr, scene, integrator, spp, seed=100 + r)[1])
    base = np.median(times["envmap-mis"])
    for name, t in times.items():
        print(f"{name:12s} {np.median(t):.4f}s  {np.median(t) / base:.3f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())

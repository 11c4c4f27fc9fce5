"""Quick comparison of product-sampling settings on one scene: the harness behind docs/PRODUCT.md's
design tables.

    python scripts/product_settings.py SCENE.xml '{"name": {load_file params}, ...}' \
        [--params '{"envmap": "..."}'] [--spp 64] [--repeats 8] [--max-depth 4]

Renders ``envmap``, ``envmap-mis`` and each named setting (keyword arguments of
``mitsuba_plugin.load_file``, e.g. ``{"emitter": "sh_envmap_product", "epsilon": 1e-5}``, and optionally
``"integrator": "sh_path"`` for another integrator than Mitsuba's ``path``, or
``"integrator": {"type": "sh_path", "product_cells": 16}`` with its properties) at 128x128, ``--repeats``
renders each, interleaved, and prints each one's relMSE against the
report's cached 4096-spp ``envmap`` reference (``out/report/cache``, rendered on first use), its
relMSE relative to ``envmap`` (equal spp; deterministic for fixed seeds) and its efficiency relative to
the better of ``envmap`` and ``envmap-mis`` (equal time; render times are noisy on a shared machine:
the report, not this, is the measurement of record). With ``--max-depth`` other than 4 the reference
is rendered here at 8 x 512 spp instead.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("settings", help="JSON: {name: load_file keyword arguments}")
    ap.add_argument("--params", default="{}", help="JSON: scene parameters for every render (e.g. envmap)")
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=8)
    ap.add_argument("--max-depth", type=int, default=4)
    args = ap.parse_args()
    settings, params = json.loads(args.settings), json.loads(args.params)

    import drjit as dr
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    import mitsuba_plugin
    from mitsuba_plugin.tools import report as rp
    from mitsuba_plugin.plugins.scene import load_file

    res = 128
    integrator = mi.load_dict({"type": "path", "max_depth": args.max_depth})
    if args.max_depth == 4:  # the report's own integrator and reference
        ref, _ = rp.reference(mi, dr, args.scene, "mis", res, 4096, os.path.join(ROOT, "out", "report", "cache"),
                              tuple(sorted(params.items())))
    else:
        scene = load_file(args.scene, res=res, emitter="envmap", **params)
        ref = np.mean([rp.render_timed(mi, dr, scene, integrator, 512, seed=9000 + k)[0] for k in range(8)], axis=0)
    setups = {"envmap": {"emitter": "envmap"}, "envmap-mis": {"emitter": "envmap_mis"}, **settings}
    # A setting may name another integrator ("integrator": "sh_path"), with the same max_depth.
    mitsuba_plugin.register()
    def integrator_of(given):
        props = dict(given) if isinstance(given, dict) else {"type": given}
        return mi.load_dict({"max_depth": args.max_depth, **props})

    integrators = {k: integrator_of(v.pop("integrator")) if "integrator" in v else integrator
                   for k, v in setups.items()}
    scenes = {k: load_file(args.scene, res=res, **params, **v) for k, v in setups.items()}
    for k, scene in scenes.items():
        rp.render_timed(mi, dr, scene, integrators[k], 4, seed=1)  # compile
    err = {k: [] for k in scenes}
    seconds = {k: [] for k in scenes}
    for r in range(args.repeats):
        for k, scene in scenes.items():
            img, t = rp.render_timed(mi, dr, scene, integrators[k], args.spp, seed=100 + r)
            err[k].append(np.mean((img - ref) ** 2 / (ref**2 + 0.01)))
            seconds[k].append(t)
    efficiency = {k: 1 / (np.mean(err[k]) * np.median(seconds[k])) for k in scenes}
    best = max(efficiency["envmap"], efficiency["envmap-mis"])
    for k in scenes:
        print(f"{k:14s} relMSE {np.mean(err[k]):.3e}  t {np.median(seconds[k]):.3f}s  "
              f"eff/best {efficiency[k] / best:.3f}  relMSE/envmap {np.mean(err[k]) / np.mean(err['envmap']):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

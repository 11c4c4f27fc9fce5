"""Render cost of product sampling and ``sh_path`` against ``envmap mis_compensation=true``, interleaved
in one process: the harness behind the render-time ratios of docs/PRODUCT.md ("Compact cell packets")
and docs/SH_PATH.md.

    python scripts/render_cost.py SCENE.xml [SPP] [NAME='{"product_cells": 16}' ...] [--walk-from REV]
        [--integrator-from REV] [--no-fastmath]

Loads the scene with ``envmap_mis`` under Mitsuba's ``path``, ``sh_envmap_product`` under ``path`` and
the plain ``envmap`` under ``sh_path`` (each extra ``NAME=JSON`` adds an ``sh_path`` with those
properties), compiles each at 1, 4 and SPP spp, then renders each 10 times at 128x128, max_depth 4, in
a rotating order, and prints each one's median time and its ratio to ``envmap-mis``'s. Timing only:
the images are not compared, except a version's against its predecessor's (below).

``--walk-from REV`` adds ``product@REV`` and ``sh_path@REV``: the same, with the product walk
(``mitsuba_plugin/plugins/drjit_product.py``'s ``DrJitProductWarp``) of git revision ``REV``, so that a
change of the walk is timed against its predecessor in one process. ``--integrator-from REV`` adds
``sh_path@REV``, the integrator of ``mitsuba_plugin/plugins/sh_path.py`` at ``REV`` (as its own class:
the variant classes are cached by name, so a copy that kept the name would silently run today's
methods). Each says whether the two versions render the same image at SPP (bit for bit only with
Dr.Jit's ``FastMath`` off, which ``--no-fastmath`` sets, and not always then: other kernels, other
code from LLVM).
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def module_at(rev: str, name: str, edit=lambda source: source):
    """The plugin module ``mitsuba_plugin/plugins/NAME.py`` as git revision ``rev`` has it, imported from
    a copy (relative imports made absolute, then ``edit`` applied)."""
    source = subprocess.run(["git", "-C", ROOT, "show", f"{rev}:mitsuba_plugin/plugins/{name}.py"],
                            check=True, capture_output=True, text=True).stdout
    path = os.path.join(tempfile.mkdtemp(), f"{name}_at_rev.py")
    with open(path, "w") as f:
        f.write(edit(re.sub(r"^from \.(\w+) import", r"from mitsuba_plugin.plugins.\1 import", source, flags=re.M)))
    spec = importlib.util.spec_from_file_location(f"{name}_at_rev", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def walk_class(rev: str):
    """``DrJitProductWarp`` as git revision ``rev`` has it."""
    return module_at(rev, "drjit_product").DrJitProductWarp


def register_integrator_at(mi, rev: str) -> str:
    """Registers ``sh_path`` as git revision ``rev`` has it, under the name ``sh_path@REV``."""
    module = module_at(rev, "sh_path", lambda source: source.replace(
        'variant_class("SHPathIntegrator"', f'variant_class("SHPathIntegrator@{rev}"'))
    name = f"sh_path@{rev}"
    mi.register_integrator(name, lambda props: module.integrator_class()(props))
    return name


def use_walk(scene, integrator, cls) -> None:
    """Gives the scene's product emitter, or the integrator's tables (built by a first render), the walk
    class ``cls``; the tables themselves stay (the walk reads them through its attributes)."""
    for emitter in scene.emitters():
        if getattr(emitter, "_product", None) is not None:
            emitter._product.__class__ = cls
    for lobes in getattr(integrator, "_cache", {}).values():
        if lobes.warp is not None:
            lobes.warp.__class__ = cls


def main() -> int:
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    flags = [a for a in sys.argv[1:] if a.startswith("--")]
    revs = {}
    for flag in ("--walk-from", "--integrator-from"):
        if flag in sys.argv:
            revs[flag] = sys.argv[sys.argv.index(flag) + 1]
            args.remove(revs[flag])
    rev, integrator_rev = revs.get("--walk-from"), revs.get("--integrator-from")
    if not args or any(f not in ("--walk-from", "--integrator-from", "--no-fastmath") for f in flags):
        print(__doc__)
        return 2
    import drjit as dr
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    if "--no-fastmath" in flags:
        dr.set_flag(dr.JitFlag.FastMath, False)
    import mitsuba_plugin
    from mitsuba_plugin.plugins.scene import load_file
    from mitsuba_plugin.tools import report as rp

    scene_path = args[0]
    spp = int(args[1]) if len(args) > 1 else 64
    mitsuba_plugin.register()
    setups = {"envmap-mis": ("envmap_mis", {"type": "path"}), "product": ("sh_envmap_product", {"type": "path"}),
              "sh_path": ("envmap", {"type": "sh_path"})}
    old = walk_class(rev) if rev else None
    if old is not None:
        setups[f"product@{rev}"] = setups["product"]
        setups[f"sh_path@{rev}"] = setups["sh_path"]
    compared = [(name, f"{name}@{rev}") for name in ("product", "sh_path")] if old is not None else []
    if integrator_rev:
        setups[f"sh_path@{integrator_rev}"] = ("envmap", {"type": register_integrator_at(mi, integrator_rev)})
        compared.append(("sh_path", f"sh_path@{integrator_rev}"))
    for extra in args[2:]:
        name, props = extra.split("=", 1)
        setups[name] = ("envmap", {"type": "sh_path", **json.loads(props)})
    runs = {}
    for name, (emitter, props) in setups.items():
        scene = load_file(scene_path, res=128, emitter=emitter)
        integrator = mi.load_dict({**props, "max_depth": 4})
        rp.render_timed(mi, dr, scene, integrator, 1, seed=1)  # builds sh_path's tables
        if old is not None and name.endswith(f"@{rev}"):
            use_walk(scene, integrator, old)
        for s in (1, 4, spp):
            rp.render_timed(mi, dr, scene, integrator, s, seed=1)  # compile
        runs[name] = (scene, integrator)
    for name, other in compared:
        a = rp.render_timed(mi, dr, *runs[name], spp, seed=5)[0]
        b = rp.render_timed(mi, dr, *runs[other], spp, seed=5)[0]
        print(f"{name} and {other}: {'the same image' if np.array_equal(a, b) else f'images differ by up to {np.abs(a - b).max():.2g}'}")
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

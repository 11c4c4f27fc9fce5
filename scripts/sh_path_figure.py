"""The README's sh_path picture: a scene rendered at equal time by Mitsuba's ``path`` with ``envmap
mis_compensation=true`` and by ``sh_path`` with the plain ``envmap``, next to a reference, with each
render's relMSE.

    python scripts/sh_path_figure.py [SCENE.xml] [--out docs/sh_path_glossy.png] [--res 192] [--spp 32]

The spp of ``sh_path`` is scaled so that both renders take the same time (measured here, median of
three timings each); the reference is ``path`` with ``envmap`` at 64x the spp.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", default=os.path.join(ROOT, "scenes", "glossy.xml"))
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "sh_path_glossy.png"))
    ap.add_argument("--res", type=int, default=192)
    ap.add_argument("--spp", type=int, default=32)
    args = ap.parse_args()

    import drjit as dr
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    import mitsuba_plugin
    from mitsuba_plugin.plugins.scene import load_file
    from mitsuba_plugin.tools.render import tonemap
    from mitsuba_plugin.tools.report import render_timed

    mitsuba_plugin.register()
    path = mi.load_dict({"type": "path", "max_depth": 4})
    sh_path = mi.load_dict({"type": "sh_path", "max_depth": 4})
    base = load_file(args.scene, res=args.res, emitter="envmap_mis")
    plain = load_file(args.scene, res=args.res, emitter="envmap")

    def render(scene, integ, spp, seed):
        return render_timed(mi, dr, scene, integ, spp, seed)

    # A new spp compiles a new kernel: each is rendered once before it is timed.
    render(base, path, args.spp, 0)
    render(plain, sh_path, args.spp, 0)
    t_base = np.median([render(base, path, args.spp, 1 + k)[1] for k in range(3)])
    t_ours = np.median([render(plain, sh_path, args.spp, 1 + k)[1] for k in range(3)])
    spp_ours = max(1, int(round(args.spp * t_base / t_ours)))
    ref = np.mean([render(plain, path, 16 * args.spp, 100 + k)[0] for k in range(4)], axis=0)
    render(plain, sh_path, spp_ours, 0)
    a, ta = render(base, path, args.spp, 7)
    b, tb = render(plain, sh_path, spp_ours, 7)

    def relmse(img):
        return float(np.mean((img - ref) ** 2 / (ref**2 + 0.01)))

    fig, axes = plt.subplots(1, 3, figsize=(12, 4.4), constrained_layout=True)
    for ax, img, title in zip(axes, (a, b, ref), (
            f"path + envmap mis_compensation\n{args.spp} spp, {ta:.2f} s, relMSE {relmse(a):.2e}",
            f"sh_path + envmap\n{spp_ours} spp, {tb:.2f} s, relMSE {relmse(b):.2e}",
            f"reference (path, {64 * args.spp} spp)")):
        ax.imshow(tonemap(img))
        ax.set_title(title, fontsize=10)
        ax.axis("off")
    fig.suptitle(f"{os.path.basename(args.scene)}: equal render time (AMD EPYC Zen 3, 2 cores, llvm_ad_rgb)")
    fig.savefig(args.out, dpi=90)
    print(f"{args.out}: relMSE {relmse(a):.3e} (path, envmap-mis) vs {relmse(b):.3e} (sh_path); "
          f"times {ta:.2f} s vs {tb:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

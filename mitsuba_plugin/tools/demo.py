"""The main job, in two parts.

``run``: project a map the project makes itself, build the robust warp and Jarosz's offset warp, and draw
the map, its SH reconstruction with the negative parts marked, and samples from each warp (after the seed
paper's Fig. 3): ``out/warp_<map>.png``.

``compare``: render ``scenes/main.xml`` with Mitsuba's ``envmap`` and with ``sh_envmap`` at equal samples
per pixel and draw both, their difference and their times: ``out/compare_main.png`` (and the EXR/PNG of
each render).
"""

from __future__ import annotations

import os
import time

import numpy as np

from ..core import LUMINANCE_WEIGHTS, SHWarp, eval_sh, luminance, project_latlong
from ..latlong import directions_to_latlong, latlong_directions
from .maps import blocky_map, scenes_with_maps, studio_map, sun_sky_map


def run(out_dir: str = "out", map_name: str = "blocky", order: int = 6, depth: int = 8,
        epsilon: float = 0.1, samples: int = 4000, seed: int = 1) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import TwoSlopeNorm

    image = {"blocky": blocky_map, "sunsky": sun_sky_map, "studio": studio_map}[map_name]()
    t0 = time.perf_counter()
    coeffs = project_latlong(image, order)
    t1 = time.perf_counter()
    robust = SHWarp(coeffs, depth=depth, epsilon=epsilon, method="robust")
    offset = SHWarp(coeffs, depth=depth, method="offset")
    t2 = time.perf_counter()

    h, w = 128, 256
    grid = latlong_directions(h, w).reshape(-1, 3)
    recon = eval_sh(coeffs, grid).reshape(h, w)
    u = np.random.default_rng(seed).random((samples, 2))
    neg_frac = float((recon < 0).mean())
    print(f"map {map_name} {image.shape[1]}x{image.shape[0]}: order {order} projected in {t1 - t0:.3f} s, "
          f"two warps of depth {depth} built in {t2 - t1:.3f} s")
    print(f"reconstruction: min {recon.min():.3f}, max {recon.max():.3f}, negative on "
          f"{100 * neg_frac:.1f}% of the lat-long grid; offset baseline adds {offset.offset:.3f}")

    lum = luminance(image)
    fig, axes = plt.subplots(2, 3, figsize=(15, 6.2), constrained_layout=True)
    ext = (0, 1, 1, 0)
    axes[0, 0].imshow(lum, extent=ext, cmap="magma", aspect="auto")
    axes[0, 0].set_title(f"{map_name} map (luminance)")
    lim = float(np.abs(recon).max())
    norm = TwoSlopeNorm(vmin=-lim, vcenter=0.0, vmax=lim)
    axes[0, 1].imshow(recon, extent=ext, cmap="RdBu_r", norm=norm, aspect="auto")
    axes[0, 1].contour(np.linspace(0, 1, w), np.linspace(0, 1, h), recon, levels=[0.0], colors="k", linewidths=0.8)
    axes[0, 1].set_title(f"SH reconstruction, order {order} (blue < 0 < red)")
    neg = np.ma.masked_where(recon >= 0, recon)
    axes[0, 2].imshow(np.where(recon < 0, 1.0, 0.0), extent=ext, cmap="Greys", vmin=0, vmax=3, aspect="auto")
    axes[0, 2].imshow(neg, extent=ext, cmap="Blues_r", aspect="auto")
    axes[0, 2].set_title(f"negative parts: {100 * neg_frac:.1f}% of the map")
    for col, (warp, name) in enumerate([(robust, f"robust, eps = {epsilon}"), (offset, f"offset (+{offset.offset:.2f})")]):
        d, _ = warp.sample(u)
        su, sv = directions_to_latlong(d)
        ax = axes[1, col]
        ax.imshow(recon, extent=ext, cmap="RdBu_r", norm=norm, aspect="auto", alpha=0.6)
        ax.scatter(su, sv, s=1.5, c="k", linewidths=0)
        ax.set_title(f"{samples} samples, {name}")
    pdf_r = robust.pdf(grid).reshape(h, w)
    im = axes[1, 2].imshow(pdf_r, extent=ext, cmap="viridis", aspect="auto")
    fig.colorbar(im, ax=axes[1, 2], shrink=0.8)
    axes[1, 2].set_title("robust warp's PDF (per steradian)")
    for ax in axes.flat:
        ax.set_xlabel("u")
        ax.set_ylabel("v")
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, f"warp_{map_name}.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}")
    return path


def scene_max_depth(scene) -> int:
    """The ``max_depth`` of the scene's integrator, read from its description (``-1`` if it has none):
    Mitsuba's integrators do not expose it as a parameter."""
    import re

    m = re.search(r"max_depth\s*=\s*(-?\d+)", str(scene.integrator()))
    return int(m.group(1)) if m else -1


def compare(out_dir: str = "out", scene_path: str | None = None, spp: int = 64, res: int = 256,
            variant: str | None = None, progress: bool = True) -> str:
    """Renders ``scene_path`` (default: the shipped ``scenes/main.xml``, writing its generated maps first
    if they are missing) with ``emitter=envmap``, ``emitter=sh_envmap``, ``sh_envmap`` with
    ``method=product`` and, in JIT variants, the ``sh_path`` integrator with ``envmap`` (same
    ``max_depth`` as the scene's ``path``) at ``spp`` samples per pixel and ``res`` x ``res`` pixels,
    writes each as EXR and PNG (one exposure for all), and draws the images, the differences of the
    product's and ``sh_path``'s luminance to envmap's and their times into
    ``out_dir/compare_<scene>.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .render import auto_exposure, render_passes, set_variant, tonemap, write_outputs
    from ..plugins.scene import load_file

    if scene_path is None:
        scene_path = os.path.join(scenes_with_maps(out_dir), "main.xml")
    active = set_variant(variant)
    stem = os.path.splitext(os.path.basename(scene_path))[0]
    renders = {}
    configs = {"envmap": {"emitter": "envmap"}, "sh_envmap": {"emitter": "sh_envmap"},
               "sh_envmap_product": {"emitter": "sh_envmap", "method": "product"}}
    from ..plugins.drjit_warp import is_jit

    if is_jit():  # sh_path runs in JIT variants only
        configs["sh_path"] = {"emitter": "envmap"}
    for emitter, params in configs.items():
        t0 = time.perf_counter()
        scene = load_file(scene_path, spp=spp, res=res, **params)
        integrator = None
        if emitter == "sh_path":
            import mitsuba as mi

            integrator = mi.load_dict({"type": "sh_path", "max_depth": scene_max_depth(scene)})
            integrator.prepare_lobes(scene)  # its tables, timed with the load
        load_s = time.perf_counter() - t0
        image, render_s, stderr = render_passes(scene, spp, progress=progress, desc=emitter, integrator=integrator)
        lum = image[..., :3] @ LUMINANCE_WEIGHTS
        # RMS standard error of the pixels' luminance relative to the mean luminance (nan for one pass).
        noise = float(np.sqrt(np.mean(stderr**2)) / np.mean(lum)) if stderr is not None else float("nan")
        info = ""
        em = scene.emitters()[0]
        if getattr(em, "_product", None) is not None:
            p = em.product
            info = f" (product, {p.bins} bins, eps {p.epsilon:.3g}, compensation {p.compensation:.3g})"
        elif hasattr(em, "set_bounds"):
            info = f" ({em.method}, order {em.order}, depth {em.depth}, eps {em.epsilon:.3g})"
        elif integrator is not None:
            info = " (integrator, with envmap)"
        renders[emitter] = dict(image=image, lum=lum, load=load_s, render=render_s, noise=noise, info=info)
        print(f"{stem} with {emitter}{info}: {res}x{res}, {spp} spp, {active}: loaded in {load_s:.2f} s, "
              f"rendered in {render_s:.2f} s; mean luminance {lum.mean():.4f}, relative noise {noise:.4f}")

    os.makedirs(out_dir, exist_ok=True)
    exposure = auto_exposure(renders["envmap"]["image"])
    for emitter, r in renders.items():
        write_outputs(r["image"], os.path.join(out_dir, f"{stem}_{emitter}.exr"), exposure)

    ref = renders["envmap"]
    compared = [k for k in ("sh_envmap_product", "sh_path") if k in renders]
    fig, axes = plt.subplots(2, 3, figsize=(16, 11.6), constrained_layout=True)
    axes = axes.ravel()
    panels = [("envmap (Mitsuba)", ref), (f"sh_envmap{renders['sh_envmap']['info']}", renders["sh_envmap"]),
              (f"sh_envmap{renders['sh_envmap_product']['info']}", renders["sh_envmap_product"])]
    if "sh_path" in renders:
        panels.append((f"sh_path{renders['sh_path']['info']}", renders["sh_path"]))
    for ax, (name, r) in zip(axes, panels):
        ax.imshow(tonemap(r["image"], exposure))
        ax.set_title(f"{name}\n{spp} spp: load {r['load']:.2f} s, render {r['render']:.2f} s\n"
                     f"relative noise {r['noise']:.4f} (from the spread of the passes)", fontsize=10)
    diffs = {k: renders[k]["lum"] - ref["lum"] for k in compared}
    lim = max(float(np.percentile(np.abs(d), 99)) for d in diffs.values()) or 1.0
    for ax, k in zip(axes[4:], compared):
        im = ax.imshow(diffs[k], cmap="RdBu_r", vmin=-lim, vmax=lim)
        fig.colorbar(im, ax=ax, shrink=0.8)
        ax.set_title(f"luminance, {k} - envmap (colour scale: 99th percentile)\n"
                     f"mean luminance {renders[k]['lum'].mean():.4f} vs {ref['lum'].mean():.4f}", fontsize=10)
    for ax in axes:
        ax.set_axis_off()
    fig.suptitle(f"{stem}.xml, {res}x{res}, {spp} spp each, path tracer, {active}")
    path = os.path.join(out_dir, f"compare_{stem}.png")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    print(f"wrote {path}")
    return path

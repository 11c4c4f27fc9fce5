"""The main job until the emitter exists: project a map the project makes itself, build the robust warp
and Jarosz's offset warp, and draw the map, its SH reconstruction with the negative parts marked, and
samples from each warp (after the seed paper's Fig. 3)."""

from __future__ import annotations

import os
import time

import numpy as np

from .core import SHWarp, eval_sh, luminance, project_latlong
from .maps import blocky_map, latlong_directions, sun_sky_map


def directions_to_latlong(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lat-long ``(u, v)`` in ``[0,1]^2`` of emitter-frame directions (inverse of Mitsuba's mapping)."""
    theta = np.arccos(np.clip(d[:, 1], -1.0, 1.0))
    phi = np.arctan2(d[:, 0], -d[:, 2])
    return np.mod(phi / (2 * np.pi), 1.0), theta / np.pi


def run(out_dir: str = "out", map_name: str = "blocky", order: int = 6, depth: int = 8,
        epsilon: float = 0.1, samples: int = 4000, seed: int = 1) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import TwoSlopeNorm

    image = {"blocky": blocky_map, "sunsky": sun_sky_map}[map_name]()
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

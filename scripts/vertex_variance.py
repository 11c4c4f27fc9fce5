"""Relative variance of a path tracer's direct-light estimate at fixed diffuse shading points: the
harness behind docs/PRODUCT.md's "Where a sun map's error lies".

    python scripts/vertex_variance.py SCENE.xml [--emitters envmap envmap_mis sh_envmap_product]
        [--params '{"envmap": "...", "epsilon": 1e-5}'] [--samples 1048576]

At a point 0.5 above the origin, for each of seven normals, one light sample (the scene's emitter,
loaded as each of ``--emitters``) and one cosine-distributed BSDF sample are combined by the power
heuristic, as Mitsuba's ``path`` combines them on a diffuse surface. Directions below the horizon
(``y < 0``) count as blocked (a floor), nothing else occludes. Printed per normal: ``Var(F) / E^2``
of the combined estimate ``F`` of the irradiance's luminance, and in brackets the light sample's part
``Var(F_light) / E^2`` (they differ by the cosine part and the covariance). Fixed seeds: the figures
repeat exactly. ``below`` faces 37 degrees under the horizon and sees
the upper part of its hemisphere only.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

#: The shading normals (world frame; normalised before use).
NORMALS = {"up": (0, 1, 0), "+x": (1, 0, 0), "-x": (-1, 0, 0), "+z": (0, 0, 1), "-z": (0, 0, -1),
           "below": (0.8, -0.6, 0), "tilted": (0.6, 0.64, 0.48)}


def relative_variances(mi, dr, emitter, n: np.ndarray, u_light, u_bsdf) -> tuple[float, float]:
    """``Var(F) / E^2`` and ``Var(F_light) / E^2`` at the normal ``n`` (see the module docstring)."""
    count = dr.width(u_light)
    it = dr.zeros(mi.SurfaceInteraction3f, count)
    it.p = mi.Point3f(0.0, 0.5, 0.0)
    it.n = mi.Normal3f(*(float(v) for v in n))
    it.sh_frame = mi.Frame3f(it.n)
    # Light sample, weighted against the cosine density.
    ds, weight = emitter.sample_direction(it, u_light, True)
    cos_l = dr.maximum(dr.dot(ds.d, it.n), 0.0)
    p_l, p_b = ds.pdf, cos_l / dr.pi
    w_l = dr.select(p_l > 0, dr.square(p_l) / (dr.square(p_l) + dr.square(p_b)), 0.0)
    f_light = dr.select((ds.d.y > 0) & (cos_l > 0), mi.luminance(weight) * cos_l * w_l, 0.0)
    # Cosine sample, weighted against the light density.
    local = mi.warp.square_to_cosine_hemisphere(u_bsdf)
    d = it.sh_frame.to_world(local)
    p_cos = local.z / dr.pi
    ds_b = dr.zeros(mi.DirectionSample3f, count)
    ds_b.d = d
    ds_b.p = it.p + d * 1e5
    ds_b.emitter = mi.EmitterPtr(emitter)
    p_light = emitter.pdf_direction(it, ds_b, True)
    si = dr.zeros(mi.SurfaceInteraction3f, count)
    si.wi = -d
    si.p = it.p + d
    radiance = mi.luminance(emitter.eval(si, True))
    w_b = dr.square(p_cos) / (dr.square(p_light) + dr.square(p_cos))
    f_bsdf = dr.select((d.y > 0) & (local.z > 0), radiance * local.z / p_cos * w_b, 0.0)
    f = np.array(f_light + f_bsdf, dtype=np.float64)
    e = f.mean()
    if not e > 0:
        return float("nan"), float("nan")
    return float(np.var(f) / e**2), float(np.var(np.array(f_light, dtype=np.float64)) / e**2)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("--emitters", nargs="+", default=["envmap", "envmap_mis", "sh_envmap_product"],
                    help="values of the scenes' emitter parameter (scenes/emitters/*.xml)")
    ap.add_argument("--params", default="{}", help="JSON: scene parameters (envmap, epsilon, ...)")
    ap.add_argument("--samples", type=int, default=1 << 20)
    args = ap.parse_args()
    if args.samples < 1000:
        ap.error(f"--samples: {args.samples} is too few for a variance (at least 1000)")

    import drjit as dr
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    import mitsuba_plugin
    from mitsuba_plugin.plugins.scene import load_file

    mitsuba_plugin.register()
    rng = np.random.default_rng(1)
    u = [mi.Point2f(*rng.random((2, args.samples)).astype(np.float32)) for _ in range(2)]
    params = json.loads(args.params)
    print(f"{'':20s}" + "".join(f"{k:>22s}" for k in NORMALS))
    for name in args.emitters:
        emitter = load_file(args.scene, emitter=name, res=16, **params).emitters()[0]
        cells = []
        for n in NORMALS.values():
            n = np.asarray(n, dtype=np.float64) / np.linalg.norm(n)
            total, light = relative_variances(mi, dr, emitter, n, u[0], u[1])
            cells.append(f"{total:.3g} ({light:.3g})")
        print(f"{name:20s}" + "".join(f"{c:>22s}" for c in cells), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

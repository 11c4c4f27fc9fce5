"""The SH warp's per-sample walk in Mitsuba types, shared by the plugins (``sh_envmap``, ``sh_bsdf``).

Domain: the unit sphere in the warp's frame (polar axis +z), cut by the quadtree of ``SHWarp`` into
``2**depth x 2**depth`` leaves of equal area (equal steps in ``z`` and in ``phi``). ``sample`` maps
``u`` in ``[0,1)^2`` to a direction and its PDF (solid angle); ``pdf`` gives the same density for a
direction; the walk's inverse is ``SHWarp.invert`` (f64, Rust).

In JIT variants the walk is Dr.Jit code over float32 copies of the warp's tables, so that it traces
under symbolic loops and calls; in scalar variants the Rust warp (f64) answers. Several warps of one
depth can be stacked (``sh_bsdf``'s one warp per incident elevation): ``table`` picks one per lane.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import drjit as dr
import mitsuba as mi
import numpy as np

from .. import _core

#: Largest float32 below 1.
ONE_MINUS_EPS32 = float(np.nextafter(np.float32(1), np.float32(0)))
#: Smallest normal float32: leaf PDFs that underflow in float32 are raised to this (see `leaf_pdf32`).
FLT_MIN = float(np.finfo(np.float32).tiny)
#: The Rust warp's rule: how far inside its leaf a sample that rounding put on a neighbour is moved.
EDGE_GUARD = _core.EDGE_GUARD


def is_jit() -> bool:
    return dr.is_jit_v(mi.Float)


def leaf_pdf32(leaf_pdf: np.ndarray) -> np.ndarray:
    """Leaf PDFs in float32. Where the f64 PDF is positive but below float32's smallest normal, the
    float32 value is raised to that normal (1.2e-38) so that no direction the warp can sample reports a
    PDF of 0. Such leaves have probability below 1e-38 * (4 pi / 4^depth): float32 samples never reach
    them, so the raised value only enters other strategies' MIS weights, where it is indistinguishable
    from the true one."""
    out = leaf_pdf.astype(np.float32)
    out[(leaf_pdf > 0) & (out < FLT_MIN)] = FLT_MIN
    return out


def tables32(warp) -> dict:
    """A warp's tables as the JIT walk reads them (``SHWarp.tables32``); for a warp that offers only
    ``tables()`` (``sh_bsdf``'s hemisphere warp), the same made from those."""
    if hasattr(warp, "tables32"):
        return warp.tables32()
    t = warp.tables()
    return {"level_offsets": t["level_offsets"], "split_z": t["split_z"].astype(np.float32),
            "split_phi": t["split_phi"].astype(np.float32), "leaf_pdf": leaf_pdf32(t["leaf_pdf"]).ravel()}


def leaf_of(d, depth: int):
    """Leaf ``(i, j)`` of a ``depth``-level quadtree containing the direction ``d`` (as the Rust warp
    computes it: ``i`` from ``z``, ``j`` from ``phi = atan2(y, x)`` in ``[0, 2 pi)``)."""
    res = 2**depth
    z = dr.clip(d.z, -1.0, 1.0)
    phi = dr.atan2(d.y, d.x)
    phi = dr.select(phi < 0, phi + 2 * math.pi, phi)
    i = dr.minimum(mi.UInt32((z + 1.0) * (0.5 * res)), res - 1)
    j = dr.minimum(mi.UInt32(phi * (0.5 / math.pi * res)), res - 1)
    return i, j


def leaf_point(i, j, fz, fp, depth: int):
    """Direction at position ``(fz, fphi)`` in ``[0,1]^2`` of leaf ``(i, j)``: uniform in solid angle
    for uniform ``(fz, fphi)`` (equal steps in ``z`` are equal areas)."""
    res = float(2**depth)
    z = dr.clip(-1.0 + 2.0 * (mi.Float(i) + fz) / res, -1.0, 1.0)
    phi = (2.0 * math.pi / res) * (mi.Float(j) + fp)
    s = dr.safe_sqrt((1.0 - z) * (1.0 + z))
    sp, cp = dr.sincos(phi)
    return mi.Vector3f(s * cp, s * sp, z)


def guarded_point(leaf_point, leaf_of, i, j, fz, fp, forward, back):
    """The direction at ``(fz, fphi)`` of leaf ``(i, j)`` (``leaf_point``), and the same mapped by
    ``forward``. The caller's PDF lookup will see the mapped direction and map it back with ``back``;
    where rounding (of the point, or of that round trip) lands on a neighbouring leaf (``leaf_of``), the
    point is moved EDGE_GUARD inside its own leaf, so that the direction, the PDF of the sampled leaf and
    the lookup's agree."""
    d_local = leaf_point(i, j, fz, fp)
    d = forward(d_local)
    i2, j2 = leaf_of(back(d))
    off = (i2 != i) | (j2 != j)
    guarded = leaf_point(i, j, dr.clip(fz, EDGE_GUARD, 1 - EDGE_GUARD), dr.clip(fp, EDGE_GUARD, 1 - EDGE_GUARD))
    return dr.select(off, guarded, d_local), dr.select(off, forward(guarded), d)


class DrJitWarp:
    """One or several ``SHWarp`` of one depth, ready for per-sample use inside a render."""

    def __init__(self, warps: Sequence):
        if not warps:
            raise ValueError("warps: need at least one SHWarp")
        depths = {w.depth for w in warps}
        if len(depths) != 1:
            raise ValueError(f"warps: all warps must have one depth, got depths {sorted(depths)}")
        self.warps = list(warps)
        self.depth = depths.pop()
        tables = [tables32(w) if is_jit() else w.tables() for w in self.warps]
        self.offsets = [int(o) for o in tables[0]["level_offsets"]]
        self.nodes = len(tables[0]["split_z"])  # split_z entries per warp (split_phi has twice as many)
        self.leaves = 4**self.depth
        if is_jit():
            cat = (lambda key: tables[0][key]) if len(tables) == 1 else (lambda key: np.concatenate([t[key] for t in tables]))
            self._split_z, self._split_phi, self._leaf_pdf = (mi.Float(cat(k)) for k in ("split_z", "split_phi", "leaf_pdf"))
            dr.eval(self._split_z, self._split_phi, self._leaf_pdf)
        else:
            self._leaf_pdf = [t["leaf_pdf"].ravel() for t in tables]

    def walk(self, sample, active, table=0):
        """Leaf ``(i, j)`` and position ``(fz, fphi)`` in it for a 2D sample: the warp's tree walk."""
        if not is_jit():
            i, j, f = self.warps[table].sample_leaf([min(max(sample.x, 0.0), ONE_MINUS_EPS32),
                                                     min(max(sample.y, 0.0), ONE_MINUS_EPS32)])
            return i, j, float(f[0]), float(f[1])
        uz = dr.clip(sample.x, 0.0, ONE_MINUS_EPS32)
        up = dr.clip(sample.y, 0.0, ONE_MINUS_EPS32)
        base = mi.UInt32(table) * self.nodes
        i = dr.zeros(mi.UInt32, dr.width(uz))
        j = dr.zeros(mi.UInt32, dr.width(uz))
        for k in range(self.depth):
            node = base + self.offsets[k] + (i << k) + j
            pz = dr.gather(mi.Float, self._split_z, node, active)
            upper = uz >= pz
            uz = dr.minimum(dr.select(upper, (uz - pz) / (1.0 - pz), uz / pz), ONE_MINUS_EPS32)
            pp = dr.gather(mi.Float, self._split_phi, 2 * node + dr.select(upper, 1, 0), active)
            right = up >= pp
            up = dr.minimum(dr.select(right, (up - pp) / (1.0 - pp), up / pp), ONE_MINUS_EPS32)
            i = 2 * i + dr.select(upper, 1, 0)
            j = 2 * j + dr.select(right, 1, 0)
        return i, j, uz, up

    def leaf_pdf(self, i, j, active, table=0):
        index = i * 2**self.depth + j
        if is_jit():
            return dr.gather(mi.Float, self._leaf_pdf, mi.UInt32(table) * self.leaves + index, active)
        return mi.Float(self._leaf_pdf[table][index]) if active else mi.Float(0.0)

    def leaf_of(self, d):
        return leaf_of(d, self.depth)

    def leaf_point(self, i, j, fz, fp):
        return leaf_point(i, j, fz, fp, self.depth)

    def sample(self, sample, active, table=0, forward: Callable | None = None, back: Callable | None = None):
        """Direction in the warp's frame for a 2D sample, the same direction mapped by ``forward`` (the
        caller's frame; identity if ``None``), and its PDF (solid angle); ``back`` maps the caller's
        frame back (see ``guarded_point``)."""
        i, j, fz, fp = self.walk(sample, active, table)
        d_local, d = guarded_point(self.leaf_point, self.leaf_of, i, j, fz, fp, forward or (lambda v: v),
                                   back or (lambda v: v))
        return d_local, d, self.leaf_pdf(i, j, active, table)

    def pdf(self, d_local, active, table=0):
        """PDF (solid angle) of a direction in the warp's frame."""
        i, j = self.leaf_of(d_local)
        return self.leaf_pdf(i, j, active, table)

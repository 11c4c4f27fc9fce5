"""The product warp's per-sample walk in Mitsuba types (``sh_envmap``'s ``method="product"``).

Domain, measure and rules are those of the Rust reference, ``rust/src/product.rs``: directions of the
map's frame through the area-preserving ``(Z, phi)`` rectangle with ``Z = d.y`` and ``phi`` the map's
azimuth; PDFs per unit solid angle. The first ``product_levels`` levels split by the exact integrals of
environment x order-2 cosine lobe around the normal ``n`` (ten moments per cell, combined with ten
weights from ``n``; two rows read per level, the node's own integral carried down), the remaining
levels by the environment's tabulated splits. ``sample`` and ``pdf`` compute the split probabilities
with the same function (``_level``), so for the same normal the
density ``pdf`` returns is the one ``sample`` used, bit for bit in JIT variants. No inverse: ``u``
depends on ``n``.

In JIT variants the walk is Dr.Jit code over float32 tables (traces under symbolic loops and calls);
in scalar variants the Rust warp (f64) answers.
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from .drjit_warp import FLT_MIN, ONE_MINUS_EPS32, guarded_point, is_jit, leaf_of, leaf_point

#: Moments per cell (``1, x, y, z, xx, yy, zz, xy, xz, yz`` in tree coordinates).
MOMENTS = 10
#: Moment rows per product node: lower half, lower-left quadrant, upper-left quadrant.
ROWS = 3


def to_tree(d):
    """Tree coordinates ``(-d.z, d.x, d.y)`` of a map-frame vector."""
    return mi.Vector3f(-d.z, d.x, d.y)


def from_tree(t):
    """Map-frame vector ``(t.y, t.z, -t.x)`` of tree coordinates."""
    return mi.Vector3f(t.y, t.z, -t.x)


def lobe_weights(lobe, n):
    """The ten weights ``w_q`` with ``W(cell) = sum_q w_q M_q(cell)`` for the tree-frame normal ``n``."""
    g0, g1, g2 = (float(v) for v in lobe)
    x, y, z = n.x, n.y, n.z
    return [mi.Float(g0) + 0 * x, g1 * x, g1 * y, g1 * z, g2 * x * x, g2 * y * y, g2 * z * z,
            2 * g2 * x * y, 2 * g2 * x * z, 2 * g2 * y * z]


class DrJitProductWarp:
    """A ``mitsuba_plugin.ProductWarp``, ready for per-sample use inside a render."""

    def __init__(self, warp):
        self.warp = warp
        t = warp.tables()
        self.depth = int(t["depth"])
        self.levels = int(t["product_levels"])
        self.epsilon = float(t["epsilon"])
        self.tau = float(t["tau"])
        self.lobe = [float(v) for v in t["lobe"]]
        self.offsets = [int(o) for o in t["level_offsets"]]
        self._root_moments = [float(np.float32(v)) for v in t["root_moments"]]
        if is_jit():
            self._moments = mi.Float(t["moments"].astype(np.float32))
            self._split_z = mi.Float(t["split_z"].astype(np.float32))
            self._split_phi = mi.Float(t["split_phi"].astype(np.float32))
            self._leaf_cond = mi.Float(t["leaf_cond"].astype(np.float32))
            dr.eval(self._moments, self._split_z, self._split_phi, self._leaf_cond)

    # -- the per-node rules, shared by sample and pdf -------------------------------------------------
    def _row(self, k, i, j, row, lw, active):
        """Product integral of moment row ``row`` (0 lower half, 1 lower-left, 2 upper-left) of
        product node ``(k, i, j)``."""
        base = ((self.offsets[k] + (i << k) + j) * ROWS + row) * MOMENTS
        w = lw[0] * dr.gather(mi.Float, self._moments, base, active)
        for q in range(1, MOMENTS):
            w = dr.fma(lw[q], dr.gather(mi.Float, self._moments, base + q, active), w)
        return w

    def _level(self, k, i, j, w, lw, stopped, active, choose_upper, choose_right):
        """One product level (``ProductWarp::level`` in rust/src/product.rs): the chosen quadrant's
        factor ``4 p_z p_phi``, its integral, the two choices and whether the node stops. Lanes that
        ``stopped`` above split 1/2 with factor 1, as everything below a stopped node."""
        eps, tau = self.epsilon, self.tau
        lower = self._row(k, i, j, 0, lw, active & ~stopped)
        upper_w = w - lower
        stop = stopped | ~(w > tau * (dr.abs(lower) + dr.abs(upper_w)))
        pz = dr.select(stop, 0.5, dr.clip(lower / dr.select(stop, 1.0, w), eps, 1 - eps))
        upper = choose_upper(pz)
        half = dr.select(upper, upper_w, lower)
        left = self._row(k, i, j, dr.select(upper, 2, 1), lw, active & ~stop)
        right_w = half - left
        ok = ~stop & (half > tau * (dr.abs(left) + dr.abs(right_w)))
        pp = dr.select(ok, dr.clip(left / dr.select(ok, half, 1.0), eps, 1 - eps), 0.5)
        right = choose_right(pp)
        factor = dr.select(stop, 1.0, 4.0 * dr.select(upper, 1.0 - pz, pz) * dr.select(right, 1.0 - pp, pp))
        return factor, dr.select(right, right_w, left), upper, right, stop

    def _root(self, lw):
        w = lw[0] * self._root_moments[0]
        for q in range(1, MOMENTS):
            w = dr.fma(lw[q], self._root_moments[q], w)
        return w

    def _finish(self, prob, stopped, i, j, active):
        cond = dr.gather(mi.Float, self._leaf_cond, i * 2**self.depth + j, active & ~stopped)
        pdf = prob * dr.select(stopped, 1.0, cond) * (1 / (4 * math.pi))
        # Far below any sample's reach, but never 0 where the f64 density is positive.
        return dr.select(active, dr.maximum(pdf, FLT_MIN), 0.0)

    # -- leaves --------------------------------------------------------------------------------------
    def leaf_of(self, d):
        """Leaf ``(i, j)`` containing the map-frame direction ``d``: the plain warp's rule in tree
        coordinates (``Z = d.y``, ``phi`` the map's azimuth)."""
        return leaf_of(to_tree(d), self.depth)

    def leaf_point(self, i, j, fz, fp):
        """Map-frame direction at ``(fz, fphi)`` in leaf ``(i, j)``."""
        return from_tree(leaf_point(i, j, fz, fp, self.depth))

    # -- sampling and density ------------------------------------------------------------------------
    def sample(self, n, sample, active, forward=None, back=None):
        """For the map-frame unit normal ``n`` and a 2D sample: the map-frame direction, the same
        mapped by ``forward`` (identity if ``None``), and its PDF (solid angle). As in
        ``DrJitWarp.sample``, a point that rounding of the ``forward``/``back`` round trip puts on a
        neighbouring leaf is moved EDGE_GUARD inside its own."""
        forward = forward or (lambda d: d)
        back = back or (lambda d: d)
        if not is_jit():
            d, pdf = self.warp.sample(np.array([[n.x, n.y, n.z]], dtype=np.float64),
                                      np.array([[min(max(sample.x, 0.0), ONE_MINUS_EPS32),
                                                 min(max(sample.y, 0.0), ONE_MINUS_EPS32)]]))
            d_local = mi.Vector3f(*(float(v) for v in d[0]))
            return d_local, forward(d_local), mi.Float(float(pdf[0]) if active else 0.0)
        lw = lobe_weights(self.lobe, to_tree(n))
        state = {"uz": dr.clip(sample.x, 0.0, ONE_MINUS_EPS32), "up": dr.clip(sample.y, 0.0, ONE_MINUS_EPS32)}

        def descend(key):
            def choose(p):
                v = state[key]
                hi = v >= p
                state[key] = dr.minimum(dr.select(hi, (v - p) / (1.0 - p), v / p), ONE_MINUS_EPS32)
                return hi
            return choose

        width = dr.width(state["uz"])
        i = dr.zeros(mi.UInt32, width)
        j = dr.zeros(mi.UInt32, width)
        prob = dr.full(mi.Float, 1.0, width)
        stopped = dr.full(mi.Bool, False, width)
        w = self._root(lw)
        for k in range(self.depth):
            live = active & ~stopped
            if k < self.levels:
                factor, w, upper, right, stopped = self._level(k, i, j, w, lw, stopped, active, descend("uz"),
                                                               descend("up"))
                prob = prob * factor
            else:
                node = self.offsets[k] + (i << k) + j
                upper = descend("uz")(dr.select(stopped, 0.5, dr.gather(mi.Float, self._split_z, node, live)))
                pp = dr.gather(mi.Float, self._split_phi, 2 * node + dr.select(upper, 1, 0), live)
                right = descend("up")(dr.select(stopped, 0.5, pp))
            i = 2 * i + dr.select(upper, 1, 0)
            j = 2 * j + dr.select(right, 1, 0)
        d_local, d = guarded_point(self.leaf_point, self.leaf_of, i, j, state["uz"], state["up"], forward, back)
        return d_local, d, self._finish(prob, stopped, i, j, active)

    def pdf(self, n, d_local, active):
        """PDF (solid angle) of the map-frame direction ``d_local`` for the map-frame unit normal ``n``."""
        if not is_jit():
            p = self.warp.pdf(np.array([[n.x, n.y, n.z]], dtype=np.float64),
                              np.array([[d_local.x, d_local.y, d_local.z]], dtype=np.float64))
            return mi.Float(float(p[0]) if active else 0.0)
        lw = lobe_weights(self.lobe, to_tree(n))
        li, lj = self.leaf_of(d_local)
        prob = dr.full(mi.Float, 1.0, dr.width(li))
        stopped = dr.full(mi.Bool, False, dr.width(li))
        w = self._root(lw)
        for k in range(self.levels):
            shift = self.depth - k
            upper = ((li >> (shift - 1)) & 1) == 1
            right = ((lj >> (shift - 1)) & 1) == 1
            factor, w, _, _, stopped = self._level(k, li >> shift, lj >> shift, w, lw, stopped, active,
                                                   lambda p: upper, lambda p: right)
            prob = prob * factor
        return self._finish(prob, stopped, li, lj, active)

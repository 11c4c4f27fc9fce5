"""The product warp's per-sample code in Mitsuba types (``sh_envmap``'s ``method="product"``).

Domain, measure and rules are those of the Rust reference, ``rust/src/product.rs``: directions of the
map's frame, PDFs per unit solid angle. A sample bins the normal on a cube map, picks a cell from the
bin's alias table (one 32-bit word: threshold and alias) and its density (one read), a patch of
Mitsuba's bilinear lookup in the cell from the cell's alias table (one read), and a point in the patch
by its bilinear radiance (its four corner texels, two reads); its PDF needs no further read. ``pdf``
reads the bin's density factor of the cell and the patch's corners. ``sample`` returns ``pdf`` of the
direction exactly as ``pdf_direction`` will see it (mapped forward to the caller's frame and back), so
the two agree bit for bit. No inverse: alias tables have none. A direction's PDF for several normals
(``sh_path``'s mixture lobes) locates it once: ``located`` (or ``sample_located``) then ``pdf_at`` per
bin, one read each.

In JIT variants this is Dr.Jit code over float32 tables (it traces under symbolic loops and calls);
in scalar variants the Rust warp's f64 reference answers (``reference=True``).
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from .drjit_warp import EDGE_GUARD, FLT_MIN, ONE_MINUS_EPS32, is_jit, leaf_pdf32


def direction_of_uv(u, v):
    """Mitsuba ``envmap``'s local direction of lat-long coordinates."""
    st, ct = dr.sincos(math.pi * v)
    sp, cp = dr.sincos(2 * math.pi * u)
    return mi.Vector3f(sp * st, ct, -cp * st)


def uv_of(d):
    """Mitsuba ``envmap``'s lat-long coordinates of a local direction, ``u`` in ``[0, 1)``."""
    u = dr.atan2(d.x, -d.z) * (0.5 / math.pi)
    u = dr.select(u < 0, u + 1.0, u)
    return dr.select(u >= 1.0, 0.0, u), dr.safe_acos(d.y) * (1 / math.pi)


def cell_packing(cell_slots: int) -> tuple[int, float]:
    """How a cell slot's alias threshold is packed (``pack_cells``): the bits of its lattice index and
    the lattice step. The cells' alias thresholds are multiples of ``cell_slots x 2^-23`` (the step of
    Mitsuba's float32 samples within a slot, ``product::lattice_alias_table``), so a threshold is an
    integer ``k <= 2^23 / cell_slots`` and ``k`` and the alias (``< cell_slots``) fit 24 bits."""
    alias_bits = max(0, (cell_slots - 1).bit_length())
    return 24 - alias_bits, cell_slots * 2.0**-23


def pack_cells(q, alias, cell_slots: int) -> np.ndarray:
    """The cell slots' alias thresholds ``q`` and aliases as one ``uint32`` each: the threshold's lattice
    index in the low bits, the alias above. Exact: unpacked, the threshold is ``q`` bit for bit in
    float32 (an error if some ``q`` is off the lattice)."""
    bits, step = cell_packing(cell_slots)
    q = np.asarray(q, dtype=np.float64)
    k = np.rint(q / step)
    if not (np.array_equal(k * step, q) and k.min(initial=0) >= 0 and k.max(initial=0) < 2**bits
            and np.array_equal((k * step).astype(np.float32).astype(np.float64), q)):
        raise ValueError("cell_q: thresholds off the sample lattice; the packed table would change them")
    alias = np.asarray(alias, dtype=np.uint64)
    return (k.astype(np.uint64) | (alias << np.uint64(bits))).astype(np.uint32)


def sample_linear(a, b, u):
    """Inverse CDF of the density proportional to ``a (1-x) + b x`` (``rust/src/product.rs``)."""
    den = a + dr.safe_sqrt(dr.fma(u, b * b - a * a, a * a))
    return dr.select(den > 0, dr.clip(u * (a + b) / den, 0.0, 1.0), u)


def x_over_sin(x, x_max: float):
    """``x / sin(x)`` on ``[0, x_max]``, 1 at 0: a series where ``x_max`` is small enough for it to
    be exact in float32 (no ``sin``), else the quotient."""
    x2 = x * x
    if x_max <= 0.4:  # the next term, 127 x^8 / 604800, stays below 1.2e-7
        return dr.fma(x2, dr.fma(x2, dr.fma(x2, 31 / 15120, 7 / 360), 1 / 6), 1.0)
    return dr.select(x < 1e-3, dr.fma(x2, 1 / 6, 1.0), x / dr.sin(x))


def over_sine(lo, hi, fx, fy, r, pr: int, d):
    """``bilinear / sin(theta)`` at the direction ``d`` in patch row ``r`` of ``pr``
    (``product::over_sine``): the corner pairs ``lo`` (row ``r``) and ``hi`` (row ``r + 1``). Inner rows
    take ``sin(theta)`` from ``d`` itself (no cancellation, no ``sin``); the two polar rows, where the
    pole's corners are 0, the form ``x / sin(x)`` that stays finite at the pole."""
    h = math.pi / pr
    bottom = dr.fma(lo.y - lo.x, fx, lo.x)
    top = dr.fma(hi.y - hi.x, fx, hi.x)
    north, south = r == 0, r == pr - 1
    polar = north | south
    x = h * dr.select(north, fy, 1.0 - fy)
    edge = dr.select(north, top, bottom) * (1 / h) * x_over_sin(x, h)
    inner = dr.fma(top - bottom, fy, bottom) * dr.rsqrt(dr.maximum(dr.fma(d.x, d.x, d.z * d.z), FLT_MIN))
    return dr.select(polar, edge, inner)


class DrJitProductWarp:
    """A ``mitsuba_plugin.ProductWarp``, ready for per-sample use inside a render.

    Several warps of one map with one layout (lobes of several shapes, ``sh_path``) stack into one
    object (``DrJitProductWarp(first, stacked=[others])``): warp ``k``'s bins are ``k nbins + b``, chosen
    per lane by the ``offset`` argument of ``sample`` and ``pdf``. Scalar variants take one warp only."""

    def __init__(self, warp, stacked=()):
        self.warp = warp
        t = warp.tables(map_tables=False)  # the map tables come in float32 below
        self.bins = int(t["bins"])
        self.nbins = 6 * self.bins * self.bins + 1
        self.rows, self.cols = (int(v) for v in t["grid"])
        self.cell_h, self.cell_w = int(t["cell_h"]), int(t["cell_w"])
        self.cells_c = int(t["cells_c"])
        self.cell_slots, self.patch_slots = int(t["cell_slots"]), int(t["patch_slots"])
        if stacked and not is_jit():
            raise ValueError("stacked: scalar variants take one warp")
        layout = ("grid", "cell_h", "cell_w", "cells_c", "cell_slots", "patch_slots", "bins")
        others = []
        texels = None  # the first warp's, copied out only for a stacked warp that does not share them
        for k, other in enumerate(stacked):
            # Warps made by for_lobe share the map tables themselves; others must hold equal ones.
            o = other.tables(map_tables=False)
            shared = other.shares_map(warp)
            if not shared and texels is None:
                texels = warp.tables()["texels"]
            if any(np.any(np.asarray(o[key]) != np.asarray(t[key])) for key in layout) or not (
                    shared or np.array_equal(other.tables()["texels"], texels)):
                raise ValueError(f"stacked[{k}]: a warp of another map or layout; stacked warps share the map, "
                                 "bins and cells")
            others.append(o)
        if is_jit():
            self._q_bits, self._q_step = cell_packing(self.cell_slots)
            cells, densities = [], []
            for tk in [t] + others:
                cells.append(pack_cells(tk["cell_q"], tk["cell_alias"], self.cell_slots))
                densities.append(leaf_pdf32(tk["cell_density"]))
            # Per bin and slot one 32-bit word (threshold and alias), and the density table that pdf
            # reads: 8 bytes per bin and cell, where a packet of threshold, alias and both candidates'
            # densities took 16 more. A render's random normals read these tables all over; the
            # smaller they are, the more of them the caches hold (docs/PRODUCT.md, "Compact cell
            # packets").
            self._cells = mi.UInt32(np.concatenate(cells))
            self._cell_density = mi.Float(np.concatenate(densities))
            # Per patch slot its threshold and alias, and each texel with its right neighbour (a patch's
            # corners are two packet reads), made in float32 by the warp itself.
            patches, pairs = warp.map_tables32()
            self._patches = mi.Float(patches)
            self._pairs = mi.Float(pairs)
            del patches, pairs
            dr.eval(self._cells, self._cell_density, self._patches, self._pairs)

    @property
    def nbytes(self) -> int:
        """Bytes of the float32 tables a render reads."""
        return 4 * sum(dr.width(t) for t in (self._cells, self._cell_density, self._patches, self._pairs))

    def release_reference(self) -> None:
        """Drops the f64 reference warp (its tables are as large as the float32 copies): JIT variants
        read only the copies. Scalar variants need it, so there it stays."""
        if is_jit():
            self.warp = None

    # -- the shared pieces ---------------------------------------------------------------------------
    def bin_of(self, n):
        """The normal bin (``product::bin_of``): cube-map face of the first largest component, then the
        cell of the other two; ``6 bins^2`` for a zero normal."""
        k = self.bins
        a = dr.abs(n)
        ax_x = (a.x >= a.y) & (a.x >= a.z)
        ax_y = ~ax_x & (a.y >= a.z)
        major = dr.select(ax_x, n.x, dr.select(ax_y, n.y, n.z))
        s = dr.select(ax_x, n.y, dr.select(ax_y, n.z, n.x))
        t = dr.select(ax_x, n.z, dr.select(ax_y, n.x, n.y))
        axis = dr.select(ax_x, 0, dr.select(ax_y, 1, 2))
        face = 2 * mi.UInt32(axis) + dr.select(major < 0, 1, 0)
        inv = dr.rcp(dr.maximum(dr.abs(major), FLT_MIN))

        def cell(x):
            return dr.minimum(mi.UInt32(dr.maximum((x * inv + 1.0) * (0.5 * k), 0.0)), k - 1)

        b = (face * k + cell(s)) * k + cell(t)
        return dr.select(dr.abs(major) > 0, b, 6 * k * k)

    def _corners(self, r, j, active):
        """Patch ``(r, j)``'s corner pairs along ``u``: rows ``r`` and ``r + 1``, columns ``j, j + 1``."""
        index = r * self.cols + j
        return (dr.gather(mi.Vector2f, self._pairs, index, active),
                dr.gather(mi.Vector2f, self._pairs, index + self.cols, active))

    @staticmethod
    def _pick(slots, u, read):
        """Alias-table slot chosen by ``u`` and ``u``'s unused fraction (``product::alias_pick``);
        ``read(k)`` gives slot ``k``'s threshold and alias."""
        x = u * slots
        k = dr.minimum(mi.UInt32(x), slots - 1)
        r = x - mi.Float(k)
        q, alias = read(k)
        keep = r < q
        rest = dr.select(keep, r / q, (r - q) / (1.0 - q))
        return dr.select(keep, k, alias), dr.clip(rest, 0.0, ONE_MINUS_EPS32)

    def _cell_slot(self, index, active):
        """A cell slot's threshold and alias from its packed word: the threshold is the word's lattice
        index times the step, exactly the float32 threshold."""
        word = dr.gather(mi.UInt32, self._cells, index, active)
        return mi.Float(word & ((1 << self._q_bits) - 1)) * self._q_step, word >> self._q_bits

    def _patch_slot(self, index, active):
        """A patch slot's threshold and alias (a float32 pair)."""
        entry = dr.gather(mi.Vector2f, self._patches, index, active)
        return entry[0], mi.UInt32(entry[1])

    def located(self, d, active):
        """What ``pdf`` needs of the map-frame direction ``d`` whatever the normal: its cell and
        ``over_sine`` at it (the patch's bilinear over ``sin(theta)``), and, third, its lat-long
        coordinates. ``pdf_at`` then gives its PDF for any normal with one more read, bit for bit
        ``pdf``'s."""
        r, j, fx, fy, uv = self._locate(d)
        lo, hi = self._corners(r, j, active)
        return self._cell_of(r, j), over_sine(lo, hi, fx, fy, r, self.rows - 1, d), uv

    def _cell_of(self, r, j):
        """The cell of patch ``(r, j)``."""
        return (r // self.cell_h) * self.cells_c + j // self.cell_w

    def _density(self, b, cell, active):
        return dr.gather(mi.Float, self._cell_density, b * self.cell_slots + cell, active)

    @staticmethod
    def _pdf_of(density, at_sine, active):
        # Far below any sample's reach, but never 0 where the f64 density is positive.
        return dr.select(active, dr.maximum(density * at_sine, FLT_MIN), 0.0)

    def pdf_at(self, at, b, active):
        """``pdf`` of the direction that ``at`` (from ``located``, or the fourth value of
        ``sample_located``) locates, in bin ``b`` (``bin_of(n) + offset``). JIT variants only."""
        cell, at_sine, _ = at
        return self._pdf_of(self._density(b, cell, active), at_sine, active)

    # -- sampling and density ------------------------------------------------------------------------
    def sample(self, n, sample, active, forward=None, back=None, offset=0):
        """For the map-frame normal ``n`` (any length; zero: none) and a 2D sample: the map-frame direction,
        the same mapped by ``forward`` (identity if ``None``), and the PDF (solid angle) that ``pdf``
        gives the direction mapped ``back``. ``offset``: ``k nbins`` for the ``k``-th stacked warp."""
        forward = forward or (lambda d: d)
        back = back or (lambda d: d)
        if not is_jit():
            d, pdf = self.warp.sample(np.array([[n.x, n.y, n.z]], dtype=np.float64),
                                      np.array([[min(max(sample.x, 0.0), ONE_MINUS_EPS32),
                                                 min(max(sample.y, 0.0), ONE_MINUS_EPS32)]]), reference=True)
            d_local = mi.Vector3f(*(float(v) for v in d[0]))
            return d_local, forward(d_local), mi.Float(float(pdf[0]) if active else 0.0)
        return self.sample_located(self.bin_of(n) + offset, sample, active, forward, back)[:3]

    def sample_located(self, b, sample, active, forward=None, back=None):
        """``sample`` in bin ``b`` (``bin_of(n) + offset``): its three values and, fourth, the direction
        mapped ``back`` as ``located`` gives it, for ``pdf_at`` (another bin's PDF of the same direction
        at the cost of one read). JIT variants only."""
        forward = forward or (lambda d: d)
        back = back or (lambda d: d)
        ux = dr.clip(sample.x, 0.0, ONE_MINUS_EPS32)
        uy = dr.clip(sample.y, 0.0, ONE_MINUS_EPS32)
        cell, ux = self._pick(self.cell_slots, ux, lambda k: self._cell_slot(b * self.cell_slots + k, active))
        slot, uy = self._pick(self.patch_slots, uy, lambda k: self._patch_slot(cell * self.patch_slots + k, active))
        r = (cell // self.cells_c) * self.cell_h + slot // self.cell_w
        j = (cell % self.cells_c) * self.cell_w + slot % self.cell_w
        lo, hi = self._corners(r, j, active)
        fx = sample_linear(lo.x + hi.x, lo.y + hi.y, ux)
        fy = sample_linear(dr.fma(lo.y - lo.x, fx, lo.x), dr.fma(hi.y - hi.x, fx, hi.x), uy)
        d_local = self.patch_point(r, j, fx, fy)
        d = forward(d_local)
        d_back = back(d)
        at = self._locate(d_back)
        density = self._density(b, cell, active)
        # Where rounding (of the point, or of the round trip through the caller's frame) lands the
        # direction on a neighbouring patch, whose cell may have another density, the point moves
        # EDGE_GUARD inside its own; should even that round off, the PDF is that of the patch it is
        # located in, as ``pdf`` computes it. Such lanes are rare, so this is a branch: a packet with
        # none of them skips it (computing it for every lane took a sixth of an isolated sample's time,
        # docs/PRODUCT.md).
        off = active & ((at[0] != r) | (at[1] != j))
        d_local, d, d_back, at, lo, hi, cell, density = dr.if_stmt(
            (r, j, fx, fy, d_local, d, d_back, at, lo, hi, cell, density), off,
            lambda *state: self._guarded(b, forward, back, *state),
            lambda r, j, fx, fy, *kept: kept)
        r2, j2, fx2, fy2, uv = at
        at_sine = over_sine(lo, hi, fx2, fy2, r2, self.rows - 1, d_back)
        return d_local, d, self._pdf_of(density, at_sine, active), (cell, at_sine, uv)

    def _guarded(self, b, forward, back, r, j, fx, fy, d_local, d, d_back, at, lo, hi, cell, density):
        """``sample_located``'s lanes whose direction ``pdf`` would locate off patch ``(r, j)``: the
        point EDGE_GUARD inside the patch (map frame, mapped ``forward``, mapped ``back`` again) and its
        location, and where even that rounds off, the corners, cell and density of the patch it is
        located in. Locating is a per-lane function, so the location is exactly the one ``pdf``
        computes."""
        g_local = self.patch_point(r, j, dr.clip(fx, EDGE_GUARD, 1 - EDGE_GUARD), dr.clip(fy, EDGE_GUARD, 1 - EDGE_GUARD))
        g = forward(g_local)
        g_back = back(g)
        at_g = self._locate(g_back)
        r2, j2 = at_g[0], at_g[1]
        elsewhere = (r2 != r) | (j2 != j)
        lo_e, hi_e = self._corners(r2, j2, elsewhere)
        cell_e = self._cell_of(r2, j2)
        density_e = self._density(b, cell_e, elsewhere)
        return (g_local, g, g_back, at_g, dr.select(elsewhere, lo_e, lo), dr.select(elsewhere, hi_e, hi),
                dr.select(elsewhere, cell_e, cell), dr.select(elsewhere, density_e, density))

    def patch_point(self, r, j, fx, fy):
        """Map-frame direction at ``(fx, fy)`` in patch ``(r, j)``."""
        u = (mi.Float(j) + 0.5 + fx) * (1.0 / self.cols)
        u = dr.select(u >= 1.0, u - 1.0, u)
        return direction_of_uv(u, (mi.Float(r) + fy) * (1.0 / (self.rows - 1)))

    def _locate(self, d):
        """Patch ``(r, j)`` of ``d``, the position ``(fx, fy)`` in it (``ProductWarp::patch_of``), and
        ``d``'s lat-long coordinates (``uv_of``)."""
        u, v = uv_of(d)
        x = u * self.cols - 0.5
        xf = dr.floor(x)
        j = dr.minimum(mi.UInt32(dr.select(xf < 0, xf + self.cols, xf)), self.cols - 1)
        y = v * (self.rows - 1)
        r = dr.minimum(mi.UInt32(dr.maximum(y, 0.0)), self.rows - 2)
        return r, j, dr.clip(x - xf, 0.0, 1.0), dr.clip(y - mi.Float(r), 0.0, 1.0), mi.Point2f(u, v)

    def pdf(self, n, d_local, active, offset=0):
        """PDF (solid angle) of the map-frame direction ``d_local`` for the map-frame normal ``n`` (any
        length); ``offset`` as for ``sample``."""
        if not is_jit():
            p = self.warp.pdf(np.array([[n.x, n.y, n.z]], dtype=np.float64),
                              np.array([[d_local.x, d_local.y, d_local.z]], dtype=np.float64), reference=True)
            return mi.Float(float(p[0]) if active else 0.0)
        return self.pdf_at(self.located(d_local, active), self.bin_of(n) + offset, active)

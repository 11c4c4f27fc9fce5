"""The numerical stability campaign (issue 5): runs every case and writes docs/STABILITY.md.

    python scripts/stability.py                 # full versions -> docs/STABILITY.md (make stability)
    python scripts/stability.py --fast --out -  # the fast versions (what tests/test_stability.py runs)
    python scripts/stability.py --only sun      # cases whose name contains "sun"

Every case builds a warp (and for the float32 table, the `sh_envmap` emitter in `llvm_ad_rgb`) and measures
it with `measure`; `Row.failures` lists the invariants it breaks, and the tests assert that it is empty.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from mitsuba_plugin import MAX_DEPTH, MAX_ORDER, SHWarp, eval_sh, luminance, project_latlong  # noqa: E402
from mitsuba_plugin.core import exact_sphere_rule, leaf_index  # noqa: E402
from mitsuba_plugin.latlong import latlong_directions  # noqa: E402
from mitsuba_plugin.tools.maps import blocky_map, mitsuba_sunsky_map  # noqa: E402
from mitsuba_plugin.plugins.variance import texel_radiance  # noqa: E402

FOUR_PI = 4 * math.pi
ONE_MINUS_EPS64 = float(np.nextafter(1.0, 0.0))
ONE_MINUS_EPS32 = float(np.nextafter(np.float32(1), np.float32(0)))
#: Edge samples every case is fed besides its random ones.
EDGE_U = np.array([[0, 0], [0, ONE_MINUS_EPS64], [ONE_MINUS_EPS64, 0], [ONE_MINUS_EPS64, ONE_MINUS_EPS64],
                   [ONE_MINUS_EPS32, ONE_MINUS_EPS32], [0, ONE_MINUS_EPS32], [ONE_MINUS_EPS32, 0], [0.5, 0.5],
                   [5e-324, 5e-324], [-0.0, 0.25]])


def automatic_depth(order: int) -> int:
    """The emitter's automatic depth (``sh_envmap.automatic_depth``), without importing Mitsuba."""
    return int(min(10, max(3, math.ceil(math.log2(4 * (order + 1))))))


# -- memory and time --------------------------------------------------------------------------------------
def _status_kib(key: str) -> Optional[int]:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


class Meter:
    """Wall time and peak resident memory above the start of a block. The peak is the kernel's high-water
    mark (VmHWM), reset at the start by writing 5 to /proc/self/clear_refs (Linux >= 4.0); where that is
    not possible the peak is not reported (None)."""

    def __enter__(self):
        self.ok = True
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
        except OSError:
            self.ok = False
        self.rss0 = _status_kib("VmRSS")
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self.t0
        hwm = _status_kib("VmHWM")
        self.peak_mib = (hwm - self.rss0) / 1024 if self.ok and hwm and self.rss0 else None
        return False


# -- one row --------------------------------------------------------------------------------------------
@dataclass
class Row:
    group: str
    name: str
    params: str
    integral_error: float = float("nan")  # sum of the leaf probabilities minus 1
    min_pdf: float = float("nan")  # smallest leaf PDF (per steradian)
    max_weight: float = float("nan")  # largest L / (pdf * integral of L): 1 for perfect sampling
    disagreement: float = float("nan")  # largest |sample pdf - pdf(direction)| / pdf(direction)
    bad: int = 0  # NaN or Inf in any direction, PDF or weight, plus zero PDFs where positive
    seconds: float = float("nan")  # projection + warp build
    peak_mib: Optional[float] = None
    note: str = ""
    failures: list = field(default_factory=list)

    def check(self, ok: bool, what: str) -> None:
        if not ok:
            self.failures.append(what)


def boundary_directions(depth: int, rng: np.random.Generator, n: int = 2000) -> np.ndarray:
    """Poles, the phi seam (both signs of zero) and random corners of the deepest cells."""
    res = 2**depth
    fixed = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [1, -0.0, 0], [1, -1e-300, 0], [1, 1e-300, 0],
                      [-1, -0.0, 0], [-1, 0, 0], [1e-300, 0, 1], [0, 1e-300, -1]], dtype=np.float64)
    i = rng.integers(0, res + 1, n)
    j = rng.integers(0, res + 1, n)
    z = -1 + 2 * i / res
    phi = 2 * np.pi * j / res
    s = np.sqrt(np.maximum(0, (1 - z) * (1 + z)))
    corners = np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=-1)
    return np.vstack([fixed, corners])


def measure(row: Row, warp: SHWarp, radiance: Callable[[np.ndarray], np.ndarray], integral: float,
            n: int, grid: Optional[np.ndarray] = None, seed: int = 0, positive: bool = True) -> Row:
    """Fills `row` from `warp`: the leaf table, `n` random samples plus the edge ones and the root's
    split points, boundary directions; `radiance(dirs)` is the function the user gave (the map's
    luminance, or the reconstruction), `integral` its integral, `grid` extra directions (texel centres)
    for the weight. `positive=False` for warps that may have PDF 0 (clamp)."""
    rng = np.random.default_rng(seed)
    t = warp.tables()
    leaf = t["leaf_pdf"]
    cell = FOUR_PI / leaf.size
    row.integral_error = math.fsum((leaf * cell).ravel()) - 1
    row.min_pdf = float(leaf.min())
    bad = int((~np.isfinite(leaf)).sum()) + (int((leaf <= 0).sum()) if positive else 0)
    u = [rng.random((n, 2)), EDGE_U]
    if warp.depth > 0:
        pz, pp = t["split_z"][0], t["split_phi"][0]
        u.append(np.array([[pz, pp], [np.nextafter(pz, 0), np.nextafter(pp, 0)], [pz, 0], [0, pp]]))
    u = np.vstack(u)
    d, p = warp.sample(u)
    q = warp.pdf(d)
    bad += int((~np.isfinite(d)).sum() + (~np.isfinite(p)).sum() + (~np.isfinite(q)).sum())
    norm_err = float(np.abs(np.linalg.norm(d, axis=1) - 1).max())
    with np.errstate(divide="ignore", invalid="ignore"):
        row.disagreement = float(np.where(q > 0, np.abs(p - q) / q, np.where(p == q, 0, np.inf)).max())
    bd = boundary_directions(warp.depth, rng)
    pb = warp.pdf(bd)
    bad += int((~np.isfinite(pb)).sum()) + (int((pb <= 0).sum()) + int((p <= 0).sum()) if positive else 0)
    dirs = d if grid is None else np.vstack([d, grid])
    pdfs = q if grid is None else np.concatenate([q, warp.pdf(grid)])
    L = radiance(dirs)
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(L != 0, np.abs(L) / (pdfs * integral), 0.0)
    bad += int((~np.isfinite(w)).sum()) if positive else 0
    row.max_weight = float(np.nanmax(np.where(np.isfinite(w), w, np.nan))) if np.isfinite(w).any() else float("nan")
    row.bad = bad
    row.check(abs(row.integral_error) <= 1e-12, f"leaf probabilities sum to 1 {row.integral_error:+.1e}")
    row.check(row.min_pdf > 0 or not positive, f"smallest PDF {row.min_pdf:g}")
    row.check(row.disagreement == 0, f"sample/pdf disagree by {row.disagreement:g}")
    row.check(bad == 0, f"{bad} NaN/Inf/zero values")
    row.check(norm_err <= 1e-15, f"directions off unit length by {norm_err:g}")
    if warp.method == "robust":
        bound = warp.epsilon ** (2 * warp.depth) * leaf.size / FOUR_PI
        row.check(row.min_pdf >= bound * (1 - 1e-9), f"smallest PDF {row.min_pdf:g} below eps^(2K) bound {bound:g}")
    return row


def map_row(group: str, name: str, lum: np.ndarray, order: int, depth: int, epsilon: float, n: int,
            method: str = "robust", note: str = "") -> Row:
    """Projects a luminance map, builds the warp and measures it against the map itself."""
    h, w = lum.shape
    row = Row(group, name, f"{h}x{w}, order {order}, depth {depth}, " +
              (f"eps {epsilon:g}" if method == "robust" else method), note=note)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # negative texels, where a case has them
        with Meter() as m:
            c = project_latlong(lum, order)
            warp = SHWarp(c, depth=depth, epsilon=epsilon, method=method)
    row.seconds, row.peak_mib = m.seconds, m.peak_mib
    row.check(bool(np.isfinite(c).all()), "non-finite coefficients")
    rows = np.cos(np.arange(h) * np.pi / h) - np.cos((np.arange(h) + 1) * np.pi / h)
    integral = float((lum * rows[:, None]).sum() * 2 * np.pi / w)
    grid = latlong_directions(h, w).reshape(-1, 3) if h * w <= 2**20 else None
    if integral <= 0:
        integral = 1.0
    measure(row, warp, lambda d: texel_radiance(lum, d), integral, n, grid, positive=method != "clamp")
    row.warp, row.coeffs = warp, c
    return row


def coeff_row(group: str, name: str, c: np.ndarray, depth: int, epsilon: float, n: int, note: str = "",
              method: str = "robust") -> Row:
    """A warp of user coefficients, measured against the reconstruction f^ (weights of |f^|)."""
    order = int(round(math.sqrt(len(c)))) - 1
    row = Row(group, name, f"order {order}, depth {depth}, eps {epsilon:g}", note=note)
    with Meter() as m:
        warp = SHWarp(c, depth=depth, epsilon=epsilon, method=method)
    row.seconds, row.peak_mib = m.seconds, m.peak_mib
    d = np.random.default_rng(1).normal(size=(4000, 3))
    absint = float(np.abs(eval_sh(c, d)).mean() * FOUR_PI)  # Monte Carlo scale of |f^|, for the weight
    measure(row, warp, lambda x: eval_sh(c, x), absint if absint > 0 else 1.0, n)
    row.warp, row.coeffs = warp, c
    return row


# -- the maps ---------------------------------------------------------------------------------------------
def sun_map(h: int, w: int, ratio: float = 1e6, radius_texels: float = 1.5) -> np.ndarray:
    """A smooth sky with a sun `ratio` times brighter than the sky's mean, a few texels wide."""
    d = latlong_directions(h, w)
    up = d[..., 1]
    sky = np.where(up > 0, 0.3 + 0.7 * (1 - up) ** 2, 0.02)
    st, sp = 0.8, 2.0
    sun = np.array([np.sin(sp) * np.sin(st), np.cos(st), -np.cos(sp) * np.sin(st)])
    disk = np.arccos(np.clip(d @ sun, -1, 1)) < radius_texels * np.pi / h
    sky[disk] = ratio * sky.mean()
    return sky


def one_texel(h: int, w: int, i: int, j: int, background: float = 0.0) -> np.ndarray:
    img = np.full((h, w), background)
    img[i, j] = 1.0
    return img


def baked_sunsky(h: int, w: int) -> np.ndarray:
    """Mitsuba's own `sunsky` emitter baked to a lat-long luminance map (`maps.mitsuba_sunsky_map`)."""
    return luminance(mitsuba_sunsky_map(h, w))


def negative_almost_everywhere(order: int = 16) -> np.ndarray:
    """A narrow positive lobe (order-`order` delta at a direction) minus a constant: f^ < 0 on most of the
    sphere, integral still positive."""
    n = (order + 1) ** 2
    d0 = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    l = np.floor(np.sqrt(np.arange(n)))
    # The delta's coefficients Y_i(d0), damped per band so that the lobe barely rings: f^ >= 0, mean 1/(4 pi).
    c = np.array([eval_sh(np.eye(n)[i], d0) for i in range(n)]) * np.exp(-l * (l + 1) / 72)
    c[0] -= 0.95 / math.sqrt(FOUR_PI)  # minus 95 % of the mean: integral of f^ 0.05 > 0
    return c


# -- the cases --------------------------------------------------------------------------------------------
def stiff_cases(full: bool):
    h, w = (512, 1024) if full else (128, 256)
    n = 200_000 if full else 20_000
    for order in (8, 16, 32, 64):
        yield lambda order=order: map_row("stiff", f"sun 1e6 x sky, order {order}", sun_map(h, w), order,
                                          automatic_depth(order), 0.05, n, note="sun 3 texels wide")
    hh, ww = (128, 256) if full else (32, 64)
    for label, (i, j) in {"pole row": (0, ww // 3), "seam (column 0)": (hh // 2, 0),
                          "seam (last column)": (hh // 2, ww - 1), "equator": (hh // 2, ww // 2)}.items():
        yield lambda i=i, j=j, label=label: map_row("stiff", f"one texel on black, {label}", one_texel(hh, ww, i, j),
                                                    32, 7, 0.05, n, note="black but for one texel")
    yield lambda: map_row("stiff", "one texel on a sky 1e-6 as bright", one_texel(hh, ww, 3, 5, 1e-6), 32, 7, 0.05, n)
    sh, sw = (256, 512) if full else (64, 128)
    for order in (16, 64):
        yield lambda order=order: map_row("stiff", f"Mitsuba sunsky baked, order {order}", baked_sunsky(sh, sw), order,
                                          automatic_depth(order), 0.05, n, note="sun 31.5 degrees up, texels 8x8 supersampled (the sun's 256x256)")
    yield lambda: map_row("stiff", "blocky (seed), order 6", luminance(blocky_map()),
                          6, 8, 0.1, n)
    yield lambda: map_row("stiff", "blocky, order 32", luminance(blocky_map()),
                          32, 7, 0.01, n)


def orthonormality_error(order: int, vectors: int, seed: int = 0) -> float:
    """Largest |integral f_a f_b - a.b| over random unit coefficient vectors, by a product rule exact for
    products of two order-`order` functions (Gauss-Legendre in z, order+1 points; 2 order + 2 in phi)."""
    d, weights = exact_sphere_rule(order)
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(vectors, (order + 1) ** 2))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    f = np.stack([eval_sh(v, d) for v in a])
    gram = (f * weights) @ f.T
    return float(np.abs(gram - a @ a.T).max())


def order_cases(full: bool):
    orders = [0, 1, 2, 8, 32, 64, 128] + ([MAX_ORDER] if full else [])
    n = 50_000 if full else 5_000
    lum = luminance(blocky_map(32, 64))

    def case(order):
        row = map_row("orders", f"order {order}", lum, order, automatic_depth(order), 0.05, n)
        err = orthonormality_error(order, 2 if order > 128 else 6 if full else 3)
        row.note = f"orthonormality error {err:.1e}"
        row.check(err <= 1e-10, f"orthonormality error {err:g}")
        return row

    for order in orders:
        yield lambda order=order: case(order)


def depth_cases(full: bool):
    depths = [0, 1, 4, 8, 10] + ([11, 12] if full else [])
    lum = luminance(blocky_map())
    for depth in depths:
        yield lambda depth=depth: map_row("depth", f"depth {depth}", lum, 6, depth, 0.01, 20_000,
                                          note=f"tables {16 * 4**depth} bytes")


def epsilon_cases(full: bool):
    depth = 10 if full else 8
    lum = luminance(blocky_map())
    smallest = 10 ** (-300 / (2 * MAX_DEPTH)) * (1 + 1e-9)
    for eps in (1e-12, 1e-6, 1e-3, 0.1, 0.5):
        yield lambda eps=eps: map_row("epsilon", f"eps {eps:g}", lum, 6, depth, eps, 20_000)
    yield lambda: map_row("epsilon", f"eps {smallest:.3g} (smallest accepted at depth 12)", lum, 6, 12 if full else 9,
                          smallest, 20_000)


def degenerate_cases(full: bool):
    n = 20_000

    def uniform_row(row, expect_uniform=True):
        uniform = bool(np.all(row.warp.tables()["leaf_pdf"] == 1 / FOUR_PI))
        row.note = "uniform" if uniform else "not uniform"
        row.check(uniform == expect_uniform, "expected uniform" if expect_uniform else "unexpectedly uniform")
        return row

    yield lambda: uniform_row(coeff_row("degenerate", "all-zero coefficients", np.zeros(81), 8, 0.01, n))
    yield lambda: uniform_row(map_row("degenerate", "black map", np.zeros((32, 64)), 8, 8, 0.01, n))
    c = np.random.default_rng(3).normal(size=81)
    c[0] = -1.0
    yield lambda: uniform_row(coeff_row("degenerate", "c_0 < 0 (user coefficients)", c, 8, 0.01, n))
    c0 = c.copy()
    c0[0] = 0.0
    yield lambda: uniform_row(coeff_row("degenerate", "c_0 = 0 (user coefficients)", c0, 8, 0.01, n))

    def negative():
        c = negative_almost_everywhere()
        row = coeff_row("degenerate", "reconstruction negative almost everywhere", c, 7, 0.05, n)
        d = np.random.default_rng(2).normal(size=(20000, 3))
        share = float((eval_sh(c, d) < 0).mean())
        row.note = f"f^ < 0 on {share:.0%} of the sphere"
        row.check(share > 0.8, "the case is not negative almost everywhere")
        return uniform_row(row, expect_uniform=False) if share > 0.8 else row

    yield negative


def size_cases(full: bool):
    for h, w in [(1, 1), (1, 2), (2, 1), (3, 7)]:
        img = np.random.default_rng(h * 10 + w).random((h, w)) + 0.1
        yield lambda img=img, h=h, w=w: map_row("size", f"{h} row(s) x {w} column(s)", img, 16, 6, 0.05, 20_000)

    def big():
        h, w = (4096, 8192) if full else (1024, 2048)
        # A smooth sky and a sun, made row by row (no (H, W, 3) direction array).
        theta = (np.arange(h) + 0.5) / h * np.pi
        phi = (np.arange(w) + 0.5) / w * 2 * np.pi
        lum = 1 + 0.5 * np.cos(theta)[:, None] * np.cos(phi)[None, :]
        lum[h // 3 : h // 3 + 3, w // 5 : w // 5 + 3] = 1e6
        row = map_row("size", f"{w}x{h} map ({h} rows)", lum, 64, 9, 0.05, 50_000,
                      note=f"peak excludes the {lum.nbytes / 2**20:.0f} MiB input")
        return row

    yield big


GROUPS = {"stiff": stiff_cases, "orders": order_cases, "depth": depth_cases, "epsilon": epsilon_cases,
          "degenerate": degenerate_cases, "size": size_cases}


# -- the float32 boundary ---------------------------------------------------------------------------------
@dataclass
class Float32Row:
    name: str
    params: str
    samples: int = 0
    flips: int = 0  # samples whose float32 walk took another branch than the f64 one
    edge: int = 0  # directions whose float32 leaf lookup differs from the f64 one (within rounding of an edge)
    max_rel_pdf: float = float("nan")  # largest |pdf32 - pdf64| / pdf64 at the same direction
    raised: int = 0  # leaves whose f64 PDF underflows float32 (raised to its smallest normal)
    zero32: int = 0  # directions with float32 PDF 0 where the f64 PDF is positive
    bad: int = 0
    seconds: float = float("nan")
    failures: list = field(default_factory=list)


def float32_row(name: str, lum: np.ndarray, order: int, depth: int, epsilon: float, n: int,
                expect_raised: bool = False) -> Float32Row:
    """The Dr.Jit walk of `sh_envmap` (llvm_ad_rgb, float32) against the Rust warp (f64): the same samples,
    and every leaf's centre through `pdf_direction`."""
    import drjit as dr
    import mitsuba as mi

    import mitsuba_plugin
    from mitsuba_plugin.plugins.drjit_warp import FLT_MIN

    mi.set_variant("llvm_ad_rgb")
    mitsuba_plugin.register()
    row = Float32Row(name, f"{lum.shape[0]}x{lum.shape[1]}, order {order}, depth {depth}, eps {epsilon:g}")
    t0 = time.perf_counter()
    rgb = np.repeat(lum[..., None], 3, axis=2).astype(np.float32)
    emitter = mi.load_dict({"type": "sh_envmap", "bitmap": mi.Bitmap(rgb), "order": order, "depth": depth,
                            "epsilon": epsilon})
    warp = emitter.warp
    # float32 samples: the f64 edges below 1 round to 1 in float32, so they become its largest below 1.
    u = np.minimum(np.vstack([np.random.default_rng(7).random((n, 2)), EDGE_U]).astype(np.float32),
                   np.float32(ONE_MINUS_EPS32))
    si = dr.zeros(mi.SurfaceInteraction3f)
    ds, _ = emitter.sample_direction(si, mi.Point2f(u[:, 0], u[:, 1]))
    d32 = np.stack([np.array(ds.d.x), np.array(ds.d.y), np.array(ds.d.z)], -1).astype(np.float64)
    p32 = np.array(ds.pdf, dtype=np.float64)
    d64, p64 = warp.sample(u.astype(np.float64))
    row.samples = len(u)
    res = 2**depth
    i, j = np.meshgrid(np.arange(res), np.arange(res), indexing="ij")
    z = -1 + 2 * (i.ravel() + 0.5) / res
    ph = 2 * np.pi * (j.ravel() + 0.5) / res
    s = np.sqrt((1 - z) * (1 + z))
    c32 = np.stack([s * np.cos(ph), s * np.sin(ph), z], -1).astype(np.float32)
    dsc = dr.zeros(mi.DirectionSample3f)
    dsc.d = mi.Vector3f(c32[:, 0], c32[:, 1], c32[:, 2])
    pc32 = np.array(emitter.pdf_direction(si, dsc), dtype=np.float64)

    def leaf32(d):  # the leaf the emitter's float32 lookup finds (its local frame is the world frame here)
        li, lj = emitter._tables.leaf_of(mi.Vector3f(d[:, 0], d[:, 1], d[:, 2]))
        return np.array(li, dtype=np.int64) * res + np.array(lj, dtype=np.int64)

    flat = warp.tables()["leaf_pdf"].ravel()
    # Same u: the float32 walk's leaf against the f64 walk's.
    walk32, walk64 = leaf32(d32.astype(np.float32)), leaf_index(d64, depth)
    row.flips = int((walk32 != walk64).sum())
    # Same direction: the float32 lookup's leaf against the f64 lookup of the same float32 direction
    # (they differ only within float32 rounding of a leaf edge); and the PDFs where they agree.
    dirs32 = np.vstack([d32, c32.astype(np.float64)]).astype(np.float32)
    allp32 = np.concatenate([p32, pc32])
    l32, l64 = leaf32(dirs32), leaf_index(dirs32.astype(np.float64), depth)
    row.edge = int((l32 != l64).sum())
    allp64 = flat[l64]
    agree = l32 == l64
    row.max_rel_pdf = float(np.max(np.abs(allp32[agree] - allp64[agree]) / allp64[agree]))
    row.raised = int(((flat > 0) & (flat < FLT_MIN)).sum())
    row.zero32 = int(((allp32 == 0) & (flat[l32] > 0)).sum() + ((pc32 == 0) & (flat > 0)).sum())
    row.bad = int((~np.isfinite(d32)).sum() + (~np.isfinite(allp32)).sum())
    row.seconds = time.perf_counter() - t0
    # Where the f64 PDF is a normal float32, float32 rounding alone: 2^-24 relative. Below, the raised
    # value FLT_MIN differs from it by design.
    normal = agree & (allp64 >= FLT_MIN)
    rel = float(np.max(np.abs(allp32[normal] - allp64[normal]) / allp64[normal]))
    row.max_rel_pdf = rel
    if expect_raised and not row.raised:
        row.failures.append("no leaf PDF below float32's range: the case does not test the underflow")
    if row.zero32:
        row.failures.append(f"{row.zero32} directions with float32 PDF 0 where f64 is positive")
    if row.bad:
        row.failures.append(f"{row.bad} NaN/Inf")
    if rel > 2**-24 * 1.0001:
        row.failures.append(f"float32 PDF differs from f64 by {rel:g} at the same direction")
    if row.flips > 1e-3 * row.samples:
        row.failures.append(f"{row.flips} of {row.samples} samples took another branch")
    if row.edge > 1e-3 * len(dirs32):
        row.failures.append(f"{row.edge} directions found in another leaf in float32")
    return row


def float32_cases(full: bool):
    h, w = (512, 1024) if full else (128, 256)
    n = 200_000 if full else 20_000
    for order in (8, 16, 32, 64):
        yield lambda order=order: float32_row(f"sun 1e6 x sky, order {order}", sun_map(h, w), order,
                                              min(automatic_depth(order), 9 if full else 8), 0.05, n)
    yield lambda: float32_row("sun 1e6 x sky, order 64, eps 1e-12 (leaf PDFs below float32's range)",
                              sun_map(h, w), 64, 9 if full else 8, 1e-12, n, expect_raised=True)
    hh, ww = (128, 256) if full else (32, 64)
    for label, (i, j) in {"pole row": (0, ww // 3), "seam": (hh // 2, 0), "equator": (hh // 2, ww // 2)}.items():
        yield lambda i=i, j=j, label=label: float32_row(f"one texel on black, {label}", one_texel(hh, ww, i, j),
                                                        32, 7, 0.05, n)
    sh, sw = (256, 512) if full else (64, 128)
    yield lambda: float32_row("Mitsuba sunsky baked, order 64", baked_sunsky(sh, sw), 64, 8, 0.05, n)
    yield lambda: float32_row("blocky, order 6", luminance(blocky_map()), 6, 8, 0.1, n)


# -- invalid input ----------------------------------------------------------------------------------------
def invalid_inputs():
    """(input, argument, callable): each must raise ValueError whose message starts with the argument's
    name (or, for negative texels, warn naming it)."""
    ok = np.r_[1.0, np.zeros(15)]
    w = SHWarp(ok, depth=3)
    img = np.ones((4, 8))
    nan_img = img.copy()
    nan_img[1, 2], nan_img[3, 3] = np.nan, np.inf
    neg = img.copy()
    neg[2, 6] = -1.0
    return [
        ("image with NaN and Inf texels", "image", lambda: project_latlong(nan_img, 2)),
        ("negative texel", "image", lambda: project_latlong(neg, 2)),
        ("image with 2 channels", "image", lambda: project_latlong(np.ones((4, 8, 2)), 2)),
        ("image with 5 channels", "image", lambda: project_latlong(np.ones((4, 8, 5)), 2)),
        ("image of shape (0, 8)", "image", lambda: project_latlong(np.ones((0, 8)), 2)),
        ("4-D image", "image", lambda: project_latlong(np.ones((2, 4, 8, 3)), 2)),
        ("complex image", "image", lambda: project_latlong(np.ones((4, 8), complex), 2)),
        ("string image", "image", lambda: project_latlong(np.full((4, 8), "a"), 2)),
        ("texels near f64 max (projection overflows)", "image", lambda: project_latlong(np.full((4, 8), 1e308), 2)),
        (f"order {MAX_ORDER + 1}", "order", lambda: project_latlong(img, MAX_ORDER + 1)),
        ("order -1", "order", lambda: project_latlong(img, -1)),
        ("order 2.0", "order", lambda: project_latlong(img, 2.0)),
        ("order True", "order", lambda: project_latlong(img, True)),
        (f"coefficients of order {MAX_ORDER + 1}", "coeffs", lambda: SHWarp(np.ones((MAX_ORDER + 2) ** 2))),
        ("15 coefficients", "coeffs", lambda: SHWarp(np.ones(15))),
        ("NaN coefficient", "coeffs", lambda: SHWarp(np.r_[1.0, np.nan, 0, 0])),
        ("epsilon 0", "epsilon", lambda: SHWarp(ok, epsilon=0.0)),
        ("epsilon -0.1", "epsilon", lambda: SHWarp(ok, epsilon=-0.1)),
        ("epsilon 0.5000001", "epsilon", lambda: SHWarp(ok, epsilon=0.5000001)),
        ("epsilon NaN", "epsilon", lambda: SHWarp(ok, epsilon=float("nan"))),
        ("epsilon 1e-13 at depth 12", "epsilon", lambda: SHWarp(ok, depth=12, epsilon=1e-13)),
        ("depth -1", "depth", lambda: SHWarp(ok, depth=-1)),
        (f"depth {MAX_DEPTH + 1}", "depth", lambda: SHWarp(ok, depth=MAX_DEPTH + 1)),
        ("method 'jarosz'", "method", lambda: SHWarp(ok, method="jarosz")),
        ("u = 1.0", "u", lambda: w.sample([[0.2, 1.0]])),
        ("u = NaN", "u", lambda: w.sample([[np.nan, 0.2]])),
        ("u = -1e-300", "u", lambda: w.sample([[0.2, -1e-300]])),
        ("u = Inf", "u", lambda: w.sample([[0.2, np.inf]])),
        ("u of shape (3, 3)", "u", lambda: w.sample(np.zeros((3, 3)))),
        ("zero-length direction", "dirs", lambda: w.pdf([[0, 0, 1], [0, 0, 0]])),
        ("NaN direction", "dirs", lambda: w.pdf([[np.nan, 0, 1]])),
        ("Inf direction", "dirs", lambda: w.pdf([[np.inf, 0, 1]])),
        ("direction of shape (2,)", "dirs", lambda: w.pdf([1.0, 0.0])),
    ]


def run_invalid(call, argument: str) -> tuple:
    """What a bad input gives (the ValueError's message, a warning's, or 'accepted'), and whether that is
    right: a ValueError, or for negative texels a RuntimeWarning, whose message starts with `argument:`."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            call()
        except ValueError as e:
            return f"ValueError: {e}", str(e).startswith(argument + ":")
    if caught:
        msg = str(caught[0].message)
        return f"{caught[0].category.__name__}: {msg}", caught[0].category is RuntimeWarning and msg.startswith(argument + ":")
    return "accepted", False


# -- the document -----------------------------------------------------------------------------------------
def verdict(failures) -> str:
    """A row's ``ok`` cell: ``yes``, or ``NO:`` and what failed."""
    return "yes" if not failures else "NO: " + "; ".join(failures)


def fmt(x, spec=".2g"):
    if x is None:
        return "n/a"
    if isinstance(x, float) and math.isnan(x):
        return "-"
    return format(x, spec)


def markdown(rows, f32rows, invalid, full: bool, seconds: float) -> str:
    import platform

    out = ["# Numerical stability", "",
           f"Written by `python scripts/stability.py{'' if full else ' --fast'}` (`make stability`) on "
           f"{platform.machine()} with {os.cpu_count()} cores in {seconds:.0f} s; every figure below comes from "
           "that run. `tests/test_stability.py` runs the same cases in their fast versions (smaller maps, "
           "fewer samples) and asserts every invariant the table checks; the Rust property test "
           "(`rust/src/fuzz_tests.rs`) fuzzes the same invariants on random input.", "",
           "## Valid input", "",
           "Columns: **int-1**: sum of the leaf probabilities minus 1 (the exact integral of the piecewise-constant "
           "PDF); **min pdf**: smallest leaf PDF per steradian; **max weight**: largest `L / (pdf * integral of L)` "
           "over the samples and texel centres, 1 for perfect sampling (`L` the map's texel luminance, or `|f^|` "
           "for coefficient cases); **disagree**: largest `|pdf returned by sample - pdf(direction)| / pdf`; "
           "**bad**: NaN or Inf in any direction, PDF or weight, plus zero PDFs (samples, the leaf table, poles, "
           "seam and deepest cell corners); **time**: projection and warp build; **peak**: resident memory above "
           "the case's start (kernel high-water mark; 0 where the case fit in memory the process already held; "
           "the input map is made before it starts). Parameters give maps as rows x columns. Every case also feeds the edge samples 0, the largest f64 "
           "and float32 below 1, 5e-324, -0.0, and the root's split points and the floats just below them.", "",
           "| group | case | parameters | int-1 | min pdf | max weight | disagree | bad | time (s) | peak (MiB) | note | ok |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ok = verdict(r.failures)
        out.append(f"| {r.group} | {r.name} | {r.params} | {fmt(r.integral_error, '.1e')} | {fmt(r.min_pdf, '.3g')} | "
                   f"{fmt(r.max_weight, '.3g')} | {fmt(r.disagreement, '.1g')} | {r.bad} | {fmt(r.seconds, '.3f')} | "
                   f"{fmt(r.peak_mib, '.1f')} | {r.note} | {ok} |")
    out += ["", "## The float32 boundary", "",
            "`sh_envmap` in `llvm_ad_rgb` (Dr.Jit, float32 tables) against its own f64 Rust warp (`emitter.warp`). "
            "**flips**: samples (same u) whose float32 walk ends in another leaf than the f64 walk (u within "
            "rounding of a split); **edge**: directions (the float32 samples and every leaf's centre) that the "
            "float32 lookup puts in another leaf than the f64 lookup of the same direction (within float32 "
            "rounding of a leaf edge); **max rel pdf**: largest `|pdf32 - pdf64| / pdf64` at the same direction "
            "where the two lookups agree and the f64 PDF is within float32's normal range (`sample_direction`'s "
            "PDF for the samples, `pdf_direction`'s for the centres); **raised**: leaves whose f64 PDF is below float32's smallest "
            "normal and is raised to it; **pdf32 = 0**: directions with float32 PDF 0 where the f64 PDF is "
            "positive (every leaf is visited, so 0 here is exhaustive).", "",
            "| case | parameters | samples | flips | edge | max rel pdf | raised | pdf32 = 0 | bad | time (s) | ok |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in f32rows:
        ok = verdict(r.failures)
        out.append(f"| {r.name} | {r.params} | {r.samples} | {r.flips} | {r.edge} | {fmt(r.max_rel_pdf, '.2g')} | {r.raised} | "
                   f"{r.zero32} | {r.bad} | {fmt(r.seconds, '.2f')} | {ok} |")
    out += ["", "## Invalid input", "",
            "Each must raise `ValueError` naming the argument and the bad value; negative texels are the one "
            "documented exception (projected as they are, with a `RuntimeWarning` naming how many and the first).",
            "", "| input | result | ok |", "|---|---|---|"]
    for name, result, ok in invalid:
        out.append(f"| {name} | `{result}` | {'yes' if ok else 'NO'} |")
    out += ["", "## Fuzzing", "",
            "`rust/src/fuzz_tests.rs` (proptest) checks the invariants above on random coefficient vectors "
            "(smooth, magnitudes over 16 decades, sparse, a sun delta, zero, negative mean; scales from subnormal "
            "to near overflow), random small maps with hot texels, orders up to 256, depths up to 12, epsilons "
            "down to the smallest accepted, every method, and the basis's addition theorem. `cargo test` runs "
            "256 cases per property with a fixed seed; the long run is "
            "`SH_FUZZ_CASES=400 SH_FUZZ_SEED=<n> [SH_FUZZ_BIG=1] cargo test --release fuzz_`, in batches with "
            "recorded seeds.", "",
            "What the campaign found and fixed (each with a regression test): epsilon below `f64::EPSILON / 2` "
            "gave whole leaves PDF 0 (`1 - eps` rounded to 1); coefficients near `f64::MAX` made the warp "
            "silently uniform (the noise floor overflowed), and near `f64::MIN_POSITIVE` lost their digits; "
            "texels near `f64::MAX` made the projection return NaN without an error; a tiny bad `u` was printed "
            "as a 300-digit decimal. Left as it is: `SHWarp.integral` (reported, not used for sampling) is inf "
            "where the warped function's integral exceeds `f64::MAX` (coefficients near 1e307 with `offset`), "
            "the correctly rounded value; the PDFs there are finite and positive."]
    return "\n".join(out) + "\n"


def run(full: bool, only: Optional[str] = None, progress: bool = True):
    from tqdm import tqdm

    cases = [(g, c) for g, f in GROUPS.items() for c in f(full)]
    f32 = list(float32_cases(full))
    rows, f32rows = [], []
    bar = tqdm(total=len(cases) + len(f32), disable=not progress, desc="stability", unit="case")
    for group, case in cases:
        row = case()
        if only is None or only in row.name:
            rows.append(row)
        bar.update()
    for case in f32:
        if only is None or only in "float32":
            f32rows.append(case())
        bar.update()
    bar.close()
    return rows, f32rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fast", action="store_true", help="the fast versions (as the tests run them)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(HERE), "docs", "STABILITY.md"),
                    help="output Markdown file, or - for stdout")
    ap.add_argument("--only", help="only cases whose name contains this")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows, f32rows = run(not args.fast, args.only)
    invalid = [(name, *run_invalid(call, arg)) for name, arg, call in invalid_inputs()]
    text = markdown(rows, f32rows, invalid, not args.fast, time.perf_counter() - t0)
    if args.out == "-":
        sys.stdout.write(text)
    else:
        with open(args.out, "w") as f:
            f.write(text)
        print(f"wrote {args.out}")
    failed = [r for r in rows + f32rows if r.failures] + [n for n, _, ok in invalid if not ok]
    if failed:
        print(f"{len(failed)} case(s) failed", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

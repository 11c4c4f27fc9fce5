"""Variance of light-sampling estimators of irradiance, computed from the map and a warp's PDF.

For a shading normal ``n``, the irradiance ``E(n) = integral of L(w) max(0, n.w) dw`` is estimated by
drawing ``w`` from a warp and scoring ``X = L(w) max(0, n.w) / pdf(w)``. Its variance is

    Var(n) = integral over {pdf > 0} of (L cos)^2 / pdf  -  E_s(n)^2,
    E_s(n) = integral over {pdf > 0} of L cos              (= E(n) unless the warp starves a region),

and its bias is ``E_s(n) - E(n)``. Both integrals are taken here by the midpoint rule on a grid aligned
with the warp's leaves (where its PDF is constant), with ``L`` the map's luminance, constant over each
texel (the function the projection sees). ``choose_epsilon`` uses the mean relative variance ``Var / E^2`` over a set of normals to pick the
robust warp's epsilon, or the offset baseline where that is better.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .. import _core
from ..core import SHWarp, leaf_index
from ..latlong import directions_to_latlong


@dataclass(frozen=True)
class Quadrature:
    """Midpoints of a uniform ``res x res`` grid over the warp's area-preserving domain ``(z, phi)``:
    equal solid-angle weights ``4 pi / res^2``. With ``res`` a multiple of ``2**depth`` every point lies
    inside one warp leaf, so a warp's PDF is exact at each point and only the map's texel edges are cut
    by the grid cells."""

    dirs: np.ndarray  # (Q, 3) emitter-frame directions
    weights: np.ndarray  # (Q,) solid angles, summing to 4 pi
    radiance: np.ndarray  # (Q,) luminance of the texel each point lies in

    @staticmethod
    def of(luminance: np.ndarray, res: int) -> "Quadrature":
        z = -1 + (np.arange(res) + 0.5) * 2 / res
        phi = (np.arange(res) + 0.5) * 2 * np.pi / res
        s = np.sqrt(1 - z**2)[:, None]
        d = np.stack(np.broadcast_arrays(s * np.cos(phi), s * np.sin(phi), z[:, None]), -1).reshape(-1, 3)
        weights = np.full(len(d), 4 * np.pi / res**2)
        return Quadrature(d, weights, texel_radiance(luminance, d))

    @staticmethod
    def for_warp(luminance: np.ndarray, depth: int, points: int = 1 << 20) -> "Quadrature":
        """A grid aligned with the leaves of a warp of ``depth``, with about ``points`` points (at least
        one per leaf) and at least four per texel row of the map."""
        res = 2**depth
        while res * res < points or res < 4 * luminance.shape[0]:
            res *= 2
        return Quadrature.of(luminance, res)


def texel_radiance(luminance: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Luminance of the texel containing each emitter-frame direction (Mitsuba's lat-long mapping)."""
    h, w = luminance.shape
    u, v = directions_to_latlong(dirs)
    i = np.minimum((v * h).astype(np.int64), h - 1)
    j = np.minimum((u * w).astype(np.int64), w - 1)
    return luminance[i, j]


def fibonacci_normals(n: int = 32) -> np.ndarray:
    """``n`` nearly uniformly spread unit vectors (a Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + 5**0.5) * k
    s = np.sqrt(1 - z**2)
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], -1)


@dataclass(frozen=True)
class IrradianceStats:
    """Per normal: irradiance ``E``, and of the estimator ``X``: its ``variance``, ``bias`` and fourth
    central moment ``mu4`` (which sets how well ``N`` samples can measure the variance:
    ``sd(sample variance) ~ sqrt((mu4 - variance^2) / N)``)."""

    E: np.ndarray
    variance: np.ndarray
    bias: np.ndarray
    mu4: np.ndarray

    @property
    def relative_variance(self) -> float:
        """Mean of Var / E^2 over the normals that receive light."""
        lit = self.E > 0
        return float(np.mean(self.variance[lit] / self.E[lit] ** 2))

    def sample_variance_sd(self, n: int) -> np.ndarray:
        return np.sqrt(np.maximum(self.mu4 - self.variance**2, 0) / n)


class LightSampling:
    """The parts of the irradiance problem that do not depend on the warp: the quadrature, the normals
    and ``L max(0, n.w)`` at every point, so that many PDFs can be scored cheaply."""

    def __init__(self, quad: Quadrature, normals: np.ndarray):
        self.quad, self.normals = quad, normals
        cos = quad.dirs @ normals.T
        self.cos = np.maximum(cos, 0, out=cos)  # (Q, K); np.clip is several times slower

    @cached_property
    def f(self) -> np.ndarray:
        """``L max(0, n.w)`` at every point, per normal (Q, K)."""
        return self.quad.radiance[:, None] * self.cos

    @cached_property
    def wf(self) -> np.ndarray:
        return self.quad.weights[:, None] * self.f

    @cached_property
    def E(self) -> np.ndarray:
        """Irradiance per normal (one matrix-vector product; a full support's ``m1`` is the same sum in
        another order, so such a warp's bias is 0 to rounding)."""
        return (self.quad.weights * self.quad.radiance) @ self.cos

    def moments(self, pdfs: np.ndarray, mis: bool = False) -> list[IrradianceStats]:
        """``stats(pdf, fourth=False, mis=mis)`` for each row of ``pdfs`` (candidates x points), in one
        pass over the points (what ``choose_epsilon`` compares)."""
        m1, m2 = _core.irradiance_moments(self.quad.weights, self.quad.radiance, self.cos,
                                          np.ascontiguousarray(np.atleast_2d(pdfs), dtype=np.float64), bool(mis))
        return [IrradianceStats(E=self.E, variance=b - a**2, bias=a - self.E, mu4=np.full_like(a, np.nan))
                for a, b in zip(m1, m2)]

    def stats(self, pdf: np.ndarray, fourth: bool = True, mis: bool = False) -> IrradianceStats:
        """Irradiance, and variance, bias and (unless ``fourth`` is false: NaN) fourth central moment of
        light sampling with ``pdf`` at the quadrature's points, from the raw moments
        ``E[X^k] = integral over {pdf > 0} of (L cos)^k / pdf^(k-1)``.

        With ``mis``, the same for sampling the mixture ``(pdf + cos/pi) / 2`` of the light and a diffuse
        BSDF's cosine lobe: the variance of one-sample MIS with the balance heuristic, which bounds that
        of the two-sample estimator a path tracer forms (Veach 1997, theorem 9.2)."""
        if not fourth:
            # The first two moments alone: one pass in Rust.
            return self.moments(pdf, mis)[0]
        p = 0.5 * (pdf[:, None] + self.cos / np.pi) if mis else pdf[:, None]
        support = p > 0
        wfs = self.wf * support
        x = self.f * np.where(support, 1.0 / np.where(support, p, 1.0), 0.0)  # the estimator's values
        m1, m2 = wfs.sum(0), (wfs * x).sum(0)
        m3, m4 = (wfs * x**2).sum(0), (wfs * x**3).sum(0)
        mu4 = m4 - 4 * m1 * m3 + 6 * m1**2 * m2 - 3 * m1**4
        return IrradianceStats(E=self.E, variance=m2 - m1**2, bias=m1 - self.E, mu4=mu4)


def warp_stats(warp: SHWarp, quad: Quadrature, normals: np.ndarray) -> IrradianceStats:
    return LightSampling(quad, normals).stats(warp.pdf(quad.dirs))


#: Candidate epsilons of ``choose_epsilon``, a geometric ladder over the useful range.
EPSILON_CANDIDATES = (0.001, 0.003, 0.01, 0.03, 0.1, 0.2, 0.35, 0.5)


@dataclass(frozen=True)
class Choice:
    method: str  # "robust" or "offset"
    epsilon: float  # the robust epsilon (0 for offset)
    scores: dict  # candidate -> mean relative variance


def choose_epsilon(coeffs: np.ndarray, luminance: np.ndarray, depth: int, include_offset: bool = False,
                   mis: bool = False, candidates=EPSILON_CANDIDATES, normals: int = 32,
                   max_rows: int = 128, leaves: np.ndarray | None = None) -> Choice:
    """The robust epsilon (and, with ``include_offset``, robust or offset) whose estimator of irradiance
    has the smallest mean relative variance over ``normals`` Fibonacci normals: light sampling alone, or
    with ``mis`` its balance-heuristic combination with cosine sampling (``LightSampling.stats``). The map is
    block-averaged to at most ``max_rows`` rows and the integrals taken on a 256 x 256 grid, so the cost
    does not grow with its size (the grid is coarser than deep leaves: a choice, not a measurement). The
    leaf integrals are computed once and reused for every candidate (or given: ``leaves``, those of
    ``coeffs`` at ``depth``). Scores within 1 % of the best count as a tie, which goes to robust over
    offset and to the larger epsilon."""
    problem = LightSampling(Quadrature.of(downsample(luminance, max_rows), 256), fibonacci_normals(normals))
    if leaves is None:
        leaves = _core.leaf_integrals(np.ascontiguousarray(coeffs, dtype=np.float64), depth)
    cell = leaf_index(problem.quad.dirs, depth)
    pdfs = _core.robust_leaf_pdfs(np.ascontiguousarray(leaves, dtype=np.float64), [float(e) for e in candidates],
                                  np.ascontiguousarray(cell, dtype=np.int64))
    scores = {("robust", eps): st.relative_variance for eps, st in zip(candidates, problem.moments(pdfs, mis))}
    if include_offset:
        pdf = SHWarp(coeffs, depth=depth, method="offset").pdf(problem.quad.dirs)
        scores[("offset", 0.0)] = problem.stats(pdf, fourth=False, mis=mis).relative_variance
    # Scores within 1 % of the best are a tie, broken toward the larger epsilon (the lighter tail).
    best = min(scores.values())
    (method, eps), _ = max(((k, v) for k, v in scores.items() if v <= 1.01 * best), key=lambda kv: (kv[0][0] == "robust", kv[0][1]))
    return Choice(method, eps, scores)


def downsample(luminance: np.ndarray, max_rows: int) -> np.ndarray:
    """Block average to at most ``max_rows`` rows, keeping each block's mean radiance per solid angle."""
    h, w = luminance.shape
    f = max(1, int(np.ceil(h / max_rows)))
    if f == 1:
        return luminance
    rows = np.cos(np.arange(h) * np.pi / h) - np.cos((np.arange(h) + 1) * np.pi / h)
    if h % f == 0 and w % f == 0:
        # Whole blocks: sums over reshaped axes (several times faster than reduceat).
        power = (luminance * rows[:, None]).reshape(h // f, f, w // f, f).sum(axis=(1, 3))
        area = rows.reshape(h // f, f).sum(axis=1)[:, None] * f
        return power / area
    r0, c0 = np.arange(0, h, f), np.arange(0, w, f)
    power = np.add.reduceat(np.add.reduceat(luminance * rows[:, None], r0, axis=0), c0, axis=1)
    area = np.add.reduceat(np.add.reduceat(np.broadcast_to(rows[:, None], (h, w)), r0, axis=0), c0, axis=1)
    return power / area

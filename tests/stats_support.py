"""Render z-tests shared by the test files: R renders per sampler, Welch's t-test on the image mean and
on each of BLOCKS x BLOCKS pixel blocks, Bonferroni-corrected to a family-wise false-alarm rate ALPHA
per comparison."""

from __future__ import annotations

import numpy as np
from scipy import stats

ALPHA = 1e-3
RENDERS = 12
SPP = 128
RES = 32
BLOCKS = 4


def block_means(mi, scene, seed0: int, renders: int = RENDERS, spp: int = SPP) -> np.ndarray:
    """``renders`` renders' (image mean, BLOCKS^2 block means), ``(renders, 1 + BLOCKS^2)``; ``scene``
    is a loaded scene or a dict for ``mi.load_dict``. Every pixel must be finite and non-negative."""
    if isinstance(scene, dict):
        scene = mi.load_dict(scene)
    out = []
    for r in range(renders):
        img = np.array(mi.render(scene, spp=spp, seed=seed0 + r), dtype=np.float64)
        assert np.isfinite(img).all() and (img >= 0).all()
        img = img.mean(axis=2)
        b = img.shape[0] // BLOCKS
        out.append(np.r_[img.mean(), img.reshape(BLOCKS, b, BLOCKS, b).mean(axis=(1, 3)).ravel()])
    return np.array(out)


def welch_pvalues(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Welch's t-test per column (numpy's two-pass variance, stable for blocks that see only the
    environment and so vary very little). Columns without noise in either set pass if equal, else fail."""
    va, vb = a.var(0, ddof=1) / len(a), b.var(0, ddof=1) / len(b)
    se = np.sqrt(va + vb)
    noiseless = se == 0
    t = np.where(noiseless, 0.0, (a.mean(0) - b.mean(0)) / np.where(noiseless, 1.0, se))
    dof = np.where(noiseless, 1.0, (va + vb) ** 2 / np.where(noiseless, 1.0, va**2 / (len(a) - 1) + vb**2 / (len(b) - 1)))
    p = 2 * stats.t.sf(np.abs(t), dof)
    return np.where(noiseless, np.where(a[0] == b[0], 1.0, 0.0), p)


def biased(a: np.ndarray, b: np.ndarray, alpha: float = ALPHA) -> bool:
    """Family-wise (Bonferroni) rejection at ``alpha`` over the image mean and the blocks."""
    p = welch_pvalues(a, b)
    return bool(p.min() < alpha / p.size)

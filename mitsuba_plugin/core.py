"""The numpy face of the Rust core: SH projection and evaluation, and the robust warp.

Conventions (see ARCHITECTURE.md): directions are unit vectors of the emitter's local frame (Mitsuba's
``envmap`` frame); the SH basis is Dr.Jit's (``dr.sh_eval``, index ``l*(l+1)+m``, polar axis +z);
``order`` is the largest degree ``l``, with ``(order+1)**2`` coefficients; every PDF is per unit solid angle.

Inputs are converted to C-contiguous float64 here; the Rust side checks values and releases the GIL for
every batch call. Every bad argument raises ``ValueError`` naming the argument and the bad value.
"""

from __future__ import annotations

import numbers
import warnings

import numpy as np

from . import _core

MAX_ORDER: int = _core.MAX_ORDER
MAX_DEPTH: int = _core.MAX_DEPTH
#: Share of the upper bound of the cosine in a product bin's lobe (``rust/src/product.rs``).
PRODUCT_LOBE_BOUND_SHARE: float = _core.PRODUCT_LOBE_BOUND_SHARE
METHODS = ("robust", "offset", "clamp", "uniform")

#: Mitsuba's luminance weights (``mi.luminance`` for linear sRGB).
LUMINANCE_WEIGHTS = np.array([0.212671, 0.715160, 0.072169])


def _real_array(name: str, value, ndim: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(value)
    except Exception as e:  # ragged lists and the like
        raise ValueError(f"{name}: cannot be read as an array ({e})") from None
    if a.dtype.kind not in "biuf":
        raise ValueError(f"{name}: dtype {a.dtype} is not a real number type")
    if a.ndim not in ndim:
        raise ValueError(f"{name}: expected {' or '.join(f'{n}-D' for n in ndim)}, got shape {a.shape}")
    return np.ascontiguousarray(a, dtype=np.float64)


def _order(value) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"order: expected an integer, got {value!r}")
    if not 0 <= int(value) <= MAX_ORDER:
        raise ValueError(f"order: {value} is outside 0..={MAX_ORDER}")
    return int(value)


def _first_bad(mask: np.ndarray) -> tuple[int, tuple[int, ...]]:
    idx = np.argwhere(mask)
    return len(idx), tuple(int(i) for i in idx[0])


def luminance(image) -> np.ndarray:
    """Luminance ``(H, W)`` of a lat-long image ``(H, W)``, ``(H, W, 1)``, ``(H, W, 3)`` or ``(H, W, 4)``
    (RGB through Mitsuba's weights; alpha ignored). NaN or infinite pixels raise ``ValueError``."""
    img = _real_array("image", image, (2, 3))
    if img.ndim == 3:
        channels = img.shape[2]
        if channels == 1:
            img = img[:, :, 0]
        elif channels in (3, 4):
            img = img[:, :, :3] @ LUMINANCE_WEIGHTS
        else:
            raise ValueError(f"image: {channels} channels; expected 1, 3 (RGB) or 4 (RGBA)")
    if img.shape[0] == 0 or img.shape[1] == 0:
        raise ValueError(f"image: shape {img.shape} has no texels")
    bad = ~np.isfinite(img)
    if bad.any():
        n, first = _first_bad(bad)
        raise ValueError(f"image: {n} texel(s) are NaN or infinite; the first is at (row, column) {first}")
    return np.ascontiguousarray(img)


def project_latlong(image, order: int) -> np.ndarray:
    """SH coefficients ``c_i = integral of L(w) Y_i(w) dw`` of a lat-long map's luminance ``L``.

    ``image`` is in Mitsuba's ``envmap`` layout, row 0 looking along local +y. Each texel is taken as
    constant over its solid-angle rectangle and the basis is integrated over it exactly, so a constant map
    gives ``c_0 = L sqrt(4 pi)`` and zeros elsewhere, to rounding. Negative texels are projected as they
    are (the robust warp copes with negative reconstructions) with a ``RuntimeWarning`` saying how many.
    Returns float64 ``((order+1)**2,)``.
    """
    order = _order(order)
    return _checked_projection(image, lambda lum: _core.project_latlong(lum, order))


def _project_with_rows(image, rows) -> np.ndarray:
    """``project_latlong(image, order)`` from kept row integrals ``rows`` (``_core.RowIntegrals`` of the
    image's height and that order): the same coefficients without computing the rows' integrals."""
    return _checked_projection(image, rows.project)


def _checked_projection(image, project) -> np.ndarray:
    """``project(lum)`` of the image's luminance, with the warning for negative texels and the error
    for a projection that overflows."""
    lum = luminance(image)
    _warn_negative(lum)
    return _finite_projection(project(lum), lum)


def band_energies(image, order: int) -> np.ndarray:
    """The energies ``sum_m c_lm^2`` of bands ``l = 0..order`` of ``project_latlong(image, order)``, without
    its rotation into the emitter frame (a rotation mixes coefficients only within a band,
    orthogonally). What the automatic order needs; float64 ``(order+1,)``."""
    order = _order(order)
    energies = _core.band_energies(luminance(image), order)
    if not np.isfinite(energies).all():
        raise ValueError("image: the projection overflows float64; scale the map down")
    return energies


def _finite_projection(coeffs: np.ndarray, lum: np.ndarray) -> np.ndarray:
    """``coeffs``, or the error for a map whose texels near the float64 maximum overflow the sums (and
    inf - inf gives NaN)."""
    if not np.isfinite(coeffs).all():
        raise ValueError(f"image: the projection overflows float64 (largest |luminance| "
                         f"{np.abs(lum).max():g}); scale the map down")
    return coeffs


def _warn_negative(lum: np.ndarray) -> None:
    neg = lum < 0
    if neg.any():
        n, first = _first_bad(neg)
        warnings.warn(
            f"image: {n} texel(s) have negative luminance (first at (row, column) {first}); "
            "they are projected as they are",
            RuntimeWarning,
            stacklevel=3,
        )


def project_at_chosen_order(image, cap: int, choose) -> tuple[int, np.ndarray]:
    """``project_latlong(image, order)`` at the order ``choose(band_energies(image, cap))`` picks
    (``<= cap``), from one pass over the map: the map-frame coefficients up to ``cap`` give the band
    energies, and their truncation, rotated, the coefficients (equal to ``project_latlong``'s to rounding).
    Returns ``(order, coeffs)``."""
    cap = _order(cap)
    lum = luminance(image)
    _warn_negative(lum)
    map_frame = _finite_projection(_core.project_map_frame(lum, cap), lum)
    energies = np.array([np.sum(map_frame[l * l:(l + 1) * (l + 1)] ** 2) for l in range(cap + 1)])
    order = int(choose(energies))
    if not 0 <= order <= cap:
        raise ValueError(f"order: the chosen order {order} is outside 0..={cap}")
    return order, _core.rotate_map_frame(map_frame, order)


def _coeffs(coeffs) -> np.ndarray:
    c = _real_array("coeffs", coeffs, (1,))
    return c


def _batch(name: str, value, width: int) -> tuple[np.ndarray, bool]:
    a = _real_array(name, value, (1, 2))
    single = a.ndim == 1
    if single:
        a = a.reshape(1, -1)
    if a.shape[1] != width:
        raise ValueError(f"{name}: expected shape (n, {width}) or ({width},), got {np.shape(value)}")
    return np.ascontiguousarray(a), single


def _out_array(name: str, a, shape: tuple) -> np.ndarray:
    """A caller's output array, checked: float64, C-contiguous, writeable, of the expected shape."""
    if not isinstance(a, np.ndarray):
        raise ValueError(f"{name}: expected a numpy array, got {type(a).__name__}")
    if a.dtype != np.float64 or a.shape != shape or not a.flags.c_contiguous or not a.flags.writeable:
        raise ValueError(f"{name}: expected a writeable C-contiguous float64 array of shape {shape}, got "
                         f"{a.dtype} {a.shape}{'' if a.flags.c_contiguous else ', not contiguous'}"
                         f"{'' if a.flags.writeable else ', read-only'}")
    return a


def kernel_isa() -> str:
    """The instruction-set path of the batch kernels on this CPU: ``"avx512"``, ``"avx2"`` or
    ``"portable"`` (the environment variable ``SH_SAMPLING_ISA`` may ask for a narrower one)."""
    return _core.kernel_isa()


def eval_sh(coeffs, dirs) -> np.ndarray:
    """The reconstruction ``sum_i c_i Y_i(d)`` at directions ``dirs`` ``(n, 3)`` (or one ``(3,)``,
    giving a float). Directions are normalised; zero-length or non-finite ones raise ``ValueError``."""
    d, single = _batch("dirs", dirs, 3)
    v = _core.eval_sh(_coeffs(coeffs), d)
    return float(v[0]) if single else v


def exact_sphere_rule(order: int) -> tuple[np.ndarray, np.ndarray]:
    """Directions ``(n, 3)`` and solid-angle weights ``(n,)`` of a product rule (Gauss-Legendre in z with
    ``order + 1`` points, ``2 order + 2`` uniform in phi) that integrates the product of any two functions
    of degree ``<= order`` exactly: the grid for checking orthonormality."""
    z, wz = np.polynomial.legendre.leggauss(order + 1)
    nphi = 2 * order + 2
    phi = 2 * np.pi * np.arange(nphi) / nphi
    zz, pp = np.meshgrid(z, phi, indexing="ij")
    s = np.sqrt(1 - zz**2)
    d = np.stack([s * np.cos(pp), s * np.sin(pp), zz], axis=-1).reshape(-1, 3)
    weights = (wz[:, None] * np.full(nphi, 2 * np.pi / nphi)[None, :]).ravel()
    return d, weights


def leaf_index(dirs: np.ndarray, depth: int) -> np.ndarray:
    """Flat index ``i * 2**depth + j`` of the warp leaf containing each direction of ``dirs`` ``(n, 3)``
    (unit vectors): leaf ``(i, j)`` covers ``z`` in ``-1 + 2 [i, i+1] / 2**depth`` and ``phi = atan2(y, x)``
    in ``2 pi [j, j+1] / 2**depth``, as ``SHWarp.tables()["leaf_pdf"]`` is laid out."""
    res = 2**depth
    z = np.clip(dirs[:, 2], -1, 1)
    phi = np.mod(np.arctan2(dirs[:, 1], dirs[:, 0]), 2 * np.pi)
    i = np.minimum(((z + 1) * 0.5 * res).astype(np.int64), res - 1)
    j = np.minimum((phi / (2 * np.pi) * res).astype(np.int64), res - 1)
    return i * res + j


class SHWarp:
    """Robust hierarchical warp of an SH reconstruction (seed paper, section 3), or a baseline.

    Parameters
    ----------
    coeffs : array ``((order+1)**2,)``
        SH coefficients in Dr.Jit's layout.
    depth : int, default 8
        Levels of the quadtree over ``(cos theta, phi)``: ``4**depth`` leaves, ``0..=MAX_DEPTH`` (12).
        The tables hold ``16 * 4**depth`` bytes (1 MiB at 8, 16 MiB at 10, 256 MiB at 12); building
        needs about three times that for a moment.
    epsilon : float, default 0.01
        Split probabilities are clamped to ``[epsilon, 1-epsilon]``; ``(0, 1/2]``, only for ``"robust"``.
        ``1/2`` gives the uniform distribution. Values whose ``epsilon**(2*depth)`` underflows are rejected.
    method : {"robust", "offset", "clamp", "uniform"}, default "robust"
        ``"offset"``: Jarosz et al. with the smallest offset making the reconstruction non-negative
        (found automatically, plus a margin of ``1e-7 max|f|``). ``"clamp"``: negative parts set to
        zero (biased: regions get no samples; for comparison only). ``"uniform"``: ``1/(4 pi)``.

    The warp maps ``u = (u_z, u_phi)`` in ``[0,1)^2`` through the area-preserving domain
    ``(z, phi) = (cos theta, phi)`` of the coefficients' frame; ``u_z`` drives the z-splits, ``u_phi`` the
    phi-splits, so stratification of ``u`` is kept. See ``rust/src/warp.rs`` for the exact rules where the
    seed is silent (non-positive halves, rounding-level integrals, non-positive totals).
    """

    def __init__(self, coeffs, depth: int = 8, epsilon: float = 0.01, method: str = "robust"):
        if isinstance(depth, bool) or not isinstance(depth, numbers.Integral):
            raise ValueError(f"depth: expected an integer, got {depth!r}")
        if not isinstance(method, str):
            raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
        try:
            eps = float(epsilon)
        except (TypeError, ValueError):
            raise ValueError(f"epsilon: expected a number, got {epsilon!r}") from None
        self._coeffs = _coeffs(coeffs)
        self._warp = _core.SHWarp(self._coeffs, int(depth), eps, method)

    @classmethod
    def _robust_from_leaves(cls, coeffs, leaves: np.ndarray, depth: int, epsilon: float) -> "SHWarp":
        """``SHWarp(coeffs, depth, epsilon)`` from ``leaves = _core.leaf_integrals(coeffs, depth)``
        computed before (``sh_envmap``'s load: the automatic epsilon needs them too). Internal: the
        leaves are not checked to be those of ``coeffs``."""
        self = cls.__new__(cls)
        self._coeffs = _coeffs(coeffs)
        self._warp = _core.SHWarp.robust_from_leaves(self._coeffs, np.ascontiguousarray(leaves, dtype=np.float64),
                                                     int(depth), float(epsilon))
        return self

    @classmethod
    def _of_core(cls, coeffs, warp) -> "SHWarp":
        """An ``SHWarp`` around a ``_core.SHWarp`` built elsewhere (``_core.RowIntegrals.robust_warp``) from
        ``coeffs``. Internal: the warp is not checked to be of ``coeffs``."""
        self = cls.__new__(cls)
        self._coeffs = _coeffs(coeffs)
        self._warp = warp
        return self

    # -- sampling ---------------------------------------------------------------------------------
    def sample(self, u, out=None, reference: bool = False):
        """Directions ``(n, 3)`` and their PDFs ``(n,)`` for samples ``u`` ``(n, 2)`` in ``[0, 1)``
        (or one ``(2,)`` sample, giving ``((3,), float)``). The PDF equals ``pdf(direction)`` exactly.

        ``out``: optional ``(dirs, pdf)`` float64 arrays of shapes ``(n, 3)`` and ``(n,)`` to write into
        (and return), so that repeated batches allocate nothing.

        By default the vectorised kernels run (``kernel_isa()``; an f32 tree walk, see
        ``rust/src/kernels``): the leaf is the f64 walk's except where ``u`` lies within float32 rounding
        of a split edge (about 1 sample in 10^5), and the direction is within about 1e-7 of the f64
        walk's. ``reference=True`` runs the f64 walk itself (4-5x slower), whose exact inverse is
        ``invert``."""
        if not isinstance(reference, bool):
            raise ValueError(f"reference: expected True or False, got {reference!r}")
        a, single = _batch("u", u, 2)
        if out is not None:
            if single or not isinstance(out, tuple) or len(out) != 2:
                raise ValueError("out: expected a (dirs, pdf) tuple of arrays, for a batch of samples")
            out = (_out_array("out[0]", out[0], (a.shape[0], 3)), _out_array("out[1]", out[1], (a.shape[0],)))
        d, p = self._warp.sample(a, out, reference)
        if out is not None:
            return out
        d = d.reshape(-1, 3)
        return (d[0], float(p[0])) if single else (d, p)

    def sample_leaf(self, u):
        """The tree walk alone (the f64 reference walk of ``sample(u, reference=True)``): leaf indices ``i``
        (along z), ``j`` (along phi) as int arrays ``(n,)``, and the position ``(fz, fphi)`` in ``[0, 1)^2``
        inside the leaf, ``(n, 2)`` (or one of each)."""
        a, single = _batch("u", u, 2)
        r = self._warp.sample_leaf(a).reshape(-1, 4)
        i, j, f = r[:, 0].astype(np.int64), r[:, 1].astype(np.int64), r[:, 2:]
        return (int(i[0]), int(j[0]), f[0]) if single else (i, j, f)

    def pdf(self, dirs, out=None):
        """PDF per unit solid angle at ``dirs`` ``(n, 3)`` (or one ``(3,)``); directions are normalised.
        ``out``: an optional float64 array ``(n,)`` to write into (and return)."""
        d, single = _batch("dirs", dirs, 3)
        if out is not None:
            if single:
                raise ValueError("out: only for a batch of directions")
            out = _out_array("out", out, (d.shape[0],))
        p = self._warp.pdf(d, out)
        return float(p[0]) if single else p

    def invert(self, dirs):
        """The samples ``u`` that ``sample`` maps to ``dirs`` (the warp's inverse), ``(n, 2)``."""
        d, single = _batch("dirs", dirs, 3)
        u = self._warp.invert(d).reshape(-1, 2)
        return u[0] if single else u

    def tables(self) -> dict:
        """The finished warp as flat tables, for Dr.Jit code that walks the same tree.

        ``split_z[level_offsets[k] + i * 2**k + j]``: probability of the lower z-half of level-``k`` node
        ``(i, j)`` (``i`` along z, ``j`` along phi); ``split_phi[2 * node + h]``: probability of the lower
        phi-half inside z-half ``h`` (0 lower, 1 upper); ``leaf_pdf[i, j]``: PDF of leaf ``(i, j)``, which
        covers ``z`` in ``-1 + 2 [i, i+1] / 2**depth`` and ``phi`` in ``2 pi [j, j+1] / 2**depth``.
        """
        return self._warp.tables()

    def tables32(self) -> dict:
        """``level_offsets``, ``split_z``, ``split_phi`` and the flat ``leaf_pdf`` of ``tables()`` in float32,
        as the Dr.Jit walk reads them: rounded, with leaf PDFs that are positive but below float32's
        smallest normal raised to it (so that no leaf a sample can reach reports a PDF of 0). Made in
        one pass, without the float64 copies."""
        return self._warp.tables32()

    # -- properties -------------------------------------------------------------------------------
    @property
    def coeffs(self) -> np.ndarray:
        return self._coeffs.copy()

    @property
    def order(self) -> int:
        return self._warp.order

    @property
    def depth(self) -> int:
        return self._warp.depth

    @property
    def epsilon(self) -> float:
        """The clamping bound in effect: the given one for ``robust``, 0 for ``offset``/``clamp``,
        1/2 for ``uniform``."""
        return self._warp.epsilon

    @property
    def method(self) -> str:
        return self._warp.method

    @property
    def offset(self) -> float:
        """The constant added to the reconstruction by ``offset`` (0 for the other methods)."""
        return self._warp.offset

    @property
    def integral(self) -> float:
        """Integral over the sphere of the function the warp follows (sum of its leaf integrals)."""
        return self._warp.root_integral

    @property
    def nbytes(self) -> int:
        return self._warp.nbytes

    def __repr__(self) -> str:
        return (
            f"SHWarp(order={self.order}, depth={self.depth}, epsilon={self.epsilon:g}, "
            f"method={self.method!r}, offset={self.offset:g}, tables={self.nbytes / 2**20:.1f} MiB)"
        )


def _sharpness_arg(lobe_sharpness):
    """``lobe_sharpness`` as a float, or ``None``; anything else is an error that names it."""
    if lobe_sharpness is None:
        return None
    if isinstance(lobe_sharpness, bool):
        raise ValueError(f"lobe_sharpness: expected a number or None, got {lobe_sharpness!r}")
    try:
        return float(lobe_sharpness)
    except (TypeError, ValueError):
        raise ValueError(f"lobe_sharpness: expected a number or None, got {lobe_sharpness!r}") from None


class ProductWarp:
    """Samples the product of an environment map's luminance and a lobe around an axis: the clamped
    cosine around a normal (default), or a glossy lobe around a reflection direction.

    Parameters
    ----------
    luminance : array ``(H, W)``
        The map's luminance in Mitsuba's lat-long layout, texel values as ``envmap`` stores them. The
        warp follows their bilinear lookup, as ``envmap`` does.
    bins : int, default 9
        Normals are binned on a cube map of ``bins x bins`` cells per face, ``1..=32``; each bin samples
        the environment times its lobe: a quarter of the smallest upper bound of ``max(0, n.w)`` over
        its normals plus three quarters of its centre's cosine smoothed over the bin.
    cell_rows : int, default 32
        The map's patches are grouped into ``cell_rows x 2 cell_rows`` cells (fewer for small maps),
        ``1..=128``; a cell is picked by the product, a patch in it by the map alone.
    epsilon : float, default 0.0001
        Every kd-split of the cells is clamped to ``[epsilon, 1-epsilon]``, in ``[1e-6, 1/2]``.
    compensation : float, default 0.0
        MIS compensation, in ``[0, 1)``: the cells' weights take only the radiance above this
        fraction of the lobe-weighted mean (clamped per group of a few patches; ``0.5``, the
        emitter's default, balances one cosine-distributed BSDF sample); the seed's rules keep the
        cells left at 0 sampled.
    lobe_sharpness : float, optional
        ``None`` (default): the lobe is the clamped cosine ``max(0, n.w)`` and the rows of ``normals``
        are surface normals. A number ``k`` in ``(0, 1e5]``: the lobe is ``1 / (1 + k (1 - r.w))^2``
        (GGX of roughness ``alpha`` in the reflected angle for ``k = 1 / (2 alpha^2)``, tails included)
        and the rows are axes ``r``, e.g. reflection directions; the bins and their bounds are the same.

    ``sample(normals, u)`` and ``pdf(normals, dirs)`` take one normal per row (emitter frame; zero rows
    mean "no normal": the lobe is then constant and the warp follows the luminance alone). See
    ``rust/src/product.rs`` for the rules.
    """

    def __init__(self, luminance, bins: int = 9, cell_rows: int = 32, epsilon: float = 1e-4,
                 compensation: float = 0.0, lobe_sharpness=None):
        for name, v in (("bins", bins), ("cell_rows", cell_rows)):
            if isinstance(v, bool) or not isinstance(v, numbers.Integral):
                raise ValueError(f"{name}: expected an integer, got {v!r}")
        floats = {}
        for name, v in (("epsilon", epsilon), ("compensation", compensation)):
            try:
                floats[name] = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"{name}: expected a number, got {v!r}") from None
        lum = np.asarray(luminance, dtype=np.float64)
        if lum.ndim != 2:
            raise ValueError(f"luminance: expected an (H, W) array, got shape {lum.shape}")
        self._warp = _core.ProductWarp(np.ascontiguousarray(lum), int(bins), int(cell_rows), floats["epsilon"],
                                       floats["compensation"], _sharpness_arg(lobe_sharpness))

    def sample(self, normals, u, out=None, reference: bool = False):
        """Directions ``(n, 3)`` and PDFs ``(n,)`` for normals ``(n, 3)`` and samples ``u`` ``(n, 2)``.
        The PDF equals ``pdf(normals, direction)`` exactly.

        ``out``: optional ``(dirs, pdf)`` float64 arrays of shapes ``(n, 3)`` and ``(n,)`` to write into
        (and return). By default the vectorised float32 kernels run (``kernel_isa()``; the arithmetic of
        the Dr.Jit walk, see ``rust/src/kernels/product.rs``); ``reference=True`` runs the f64 code."""
        if not isinstance(reference, bool):
            raise ValueError(f"reference: expected True or False, got {reference!r}")
        n, _ = _batch("normals", normals, 3)
        a, _ = _batch("u", u, 2)
        if out is not None:
            if not isinstance(out, tuple) or len(out) != 2:
                raise ValueError("out: expected a (dirs, pdf) tuple of arrays")
            out = (_out_array("out[0]", out[0], (a.shape[0], 3)), _out_array("out[1]", out[1], (a.shape[0],)))
        d, p = self._warp.sample(n, a, out, reference)
        return out if out is not None else (d.reshape(-1, 3), p)

    def pdf(self, normals, dirs, out=None, reference: bool = False):
        """PDF per unit solid angle of ``dirs`` ``(n, 3)`` for normals ``(n, 3)`` (one per row);
        ``out``, ``reference`` as for ``sample``."""
        if not isinstance(reference, bool):
            raise ValueError(f"reference: expected True or False, got {reference!r}")
        n, _ = _batch("normals", normals, 3)
        d, _ = _batch("dirs", dirs, 3)
        if out is not None:
            out = _out_array("out", out, (d.shape[0],))
        return self._warp.pdf(n, d, out, reference)

    def bin_of(self, normals):
        """The normal bin of each row of ``normals`` ``(n, 3)`` (``6 bins**2`` for a zero row)."""
        n, _ = _batch("normals", normals, 3)
        return self._warp.bin_of(n)

    def for_lobe(self, lobe_sharpness=None) -> "ProductWarp":
        """The warp of the same map, ``bins``, ``cell_rows``, ``epsilon`` and ``compensation`` for the lobe
        ``lobe_sharpness`` (``None``: the cosine), equal table for table to a fresh ``ProductWarp`` of the
        map. It shares this warp's map tables (the patches' alias tables and the texel weights, built
        once and held once), so that the warps of several lobes cost one map's build and memory and
        each lobe its cell tables: on a 4096x2048 map a warp built so took 0.16 s against a fresh one's
        0.4 s (2 cores), and holds 19 MiB of its own where a fresh one holds 179."""
        other = object.__new__(ProductWarp)
        other._warp = self._warp.for_lobe(_sharpness_arg(lobe_sharpness))
        return other

    def shares_map(self, other: "ProductWarp") -> bool:
        """Whether ``other`` shares this warp's map tables (one was made from the other by ``for_lobe``)."""
        if not isinstance(other, ProductWarp):
            raise ValueError(f"other: expected a ProductWarp, got {type(other).__name__}")
        return self._warp.shares_map(other._warp)

    def tables(self, map_tables: bool = True) -> dict:
        """Flat tables for Dr.Jit code (``mitsuba_plugin.plugins.drjit_product``): per normal bin and cell slot
        ``cell_q``/``cell_alias`` (alias table) and ``cell_density`` (the cell's probability over its
        mass and ``2 pi^2``); per cell and patch slot ``patch_q``/``patch_alias``; per lookup row the
        ``cols + 1`` texel weights ``texels`` (last column = first); and the layout (``grid`` = lookup
        rows and columns, ``cell_h``, ``cell_w``, ``cells_r``, ``cells_c``, ``cell_slots``,
        ``patch_slots``). ``map_tables=False`` leaves out the three map tables (``patch_q``, ``patch_alias``,
        ``texels``), which warps that share them (``shares_map``) have in common."""
        if not isinstance(map_tables, bool):
            raise ValueError(f"map_tables: expected True or False, got {map_tables!r}")
        return self._warp.tables(map_tables)

    def map_tables32(self) -> tuple[np.ndarray, np.ndarray]:
        """The map tables in float32 as the Dr.Jit walk reads them: per cell and patch slot the pair
        ``(patch_q, patch_alias)``, and per texel of the ``grid`` the pair of it and its right neighbour
        (``texels`` without the halo column, each with the next); flat arrays. Equal to those made
        from ``tables()``, without copying the f64 tables out first (on an 8192x4096 map, 700 MiB)."""
        return self._warp.map_tables32()

    @property
    def bins(self) -> int:
        return self._warp.bins

    @property
    def epsilon(self) -> float:
        return self._warp.epsilon

    @property
    def compensation(self) -> float:
        return self._warp.compensation

    @property
    def lobe_sharpness(self):
        """The glossy lobe's sharpness, or ``None`` for the cosine lobe."""
        return self._warp.lobe_sharpness

    @property
    def nbytes(self) -> int:
        """Bytes of the warp's tables (f64, and the batch kernels' float32 copies once made); the map's
        tables count in full for each warp that shares them (``for_lobe``), though they are held once."""
        return self._warp.nbytes

    def __repr__(self) -> str:
        lobe = "cosine" if self.lobe_sharpness is None else f"glossy {self.lobe_sharpness:g}"
        return (f"ProductWarp(bins={self.bins}, lobe={lobe}, epsilon={self.epsilon:g}, compensation={self.compensation:g}, "
                f"tables={self.nbytes / 2**20:.1f} MiB)")

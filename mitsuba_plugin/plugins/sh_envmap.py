"""
SH-sampled environment emitter (:monosp:`sh_envmap`)
----------------------------------------------------

.. pluginparameters::

 * - filename
   - |string|
   - Lat-long radiance image, exactly as for Mitsuba's ``envmap``.
 * - bitmap
   - :monosp:`Bitmap object`
   - An existing ``mi.Bitmap`` instead of ``filename``.
 * - scale
   - |Float|
   - Radiance scale factor. (Default: 1.0)
 * - to_world
   - |transform|
   - Emitter-to-world rotation; a scale or shear is an error. (Default: identity)
 * - method
   - |string|
   - ``robust`` (the seed paper's epsilon-clamped warp), ``offset`` (Jarosz et al. with the smallest
     offset making the reconstruction non-negative), ``clamp`` (negative parts removed: biased, for
     comparison only), ``uniform``, ``auto`` (robust or offset, whichever has the smaller exact
     variance; see below), or ``product`` (environment x clamped cosine at each shading point; see
     below). A map without a single positive texel (black, all negative) is sampled uniformly
     whatever the method. (Default: ``robust``)
 * - order
   - |int|
   - SH order of the map's luminance. (Default: automatic, see below)
 * - depth
   - |int|
   - Depth of the warp's quadtree, ``0..12``. (Default: automatic)
 * - epsilon
   - |float|
   - Clamping bound of ``robust``, in ``(0, 1/2]``. (Default: automatic)
 * - product_bins
   - |int|
   - ``product`` only: normals are binned on a cube map of ``product_bins x product_bins`` cells per
     face, ``1..32``; each bin samples the map times its lobe: the clamped cosine smoothed over the
     bin's normals, kept above a quarter of its upper bound. (Default: 9)
 * - product_cells
   - |int|
   - ``product`` only: rows of the cell grid (``product_cells x 2 product_cells`` cells) whose
     probabilities follow the product; inside a cell the map alone is followed. (Default: 32)
 * - mis_compensation
   - |bool|
   - As Mitsuba's ``envmap``: sample what BSDF sampling leaves over. ``product``: the cells' weights
     take only the radiance above ``0.5`` of the lobe-weighted mean (per group of a few patches; the
     seed's rules keep the cells left at 0 sampled). Other methods: not supported (an error).
     (Default: true for ``product``)
 * - compensation
   - |float|
   - ``product`` only: that fraction, in ``[0, 1)``, instead of ``mis_compensation``. (Default: 0.5)
 * - bsphere_center, bsphere_radius
   - |point|, |float|
   - The scene's bounding sphere, used by ``sample_direction`` (shadow-ray end points) and
     ``sample_ray``. Mitsuba does not pass the scene to Python emitters, so ``mitsuba_plugin.load_file``,
     ``load_dict`` and ``attach(scene)`` fill these in from the scene's bounding box. (Default: centre
     0, radius 1e5: far enough for any scene within 1e5 units of the origin, so unbiased, but
     ``sample_ray`` then wastes most rays until the real sphere is attached, and warns once.)

Radiance is Mitsuba's own: a nested ``envmap`` built from the same ``filename``/``bitmap``, ``scale`` and
``to_world`` answers ``eval``, ``eval_direction`` and ``sample_wavelengths``, so images agree with
``envmap`` pixel for pixel in expectation. Only the sampling of directions is ours: the luminance is
projected to SH (``project_latlong``) and sampled by ``SHWarp``. In JIT variants the per-sample walk is
Dr.Jit code over the warp's float32 tables; in scalar variants the Rust warp (f64) answers directly.

Automatic parameters (when the scene does not set them):

* ``order``: the luminance is projected at ``L = min(128, max(2, H // 2))`` (what the map's rows can
  resolve); ``order`` is the smallest degree whose bands ``1..order`` hold 95 % of the energy
  ``sum c_lm^2`` of bands ``1..L`` (at least 2). Smooth maps get low orders, sharp ones (a sun) the cap:
  on ``scenes/main.xml``'s sun, order 128 has 1/9 the variance of order 32. The band energies come
  from the projection in the map's own frame (rotation-invariant, so the rotation is paid only at
  the chosen order), and that one pass over the map also gives the coefficients: those of
  degree ``<= order`` are the truncation, rotated (``core.project_at_chosen_order``).
* ``depth``: ``clamp(ceil(log2(4 (order + 1))), 3, 10)``: leaves a quarter of the finest SH wavelength.
* ``epsilon``: the candidate of ``variance.EPSILON_CANDIDATES`` (0.001 to 0.5) with the smallest exact
  variance, relative to ``E^2`` and averaged over 32 normals, of the irradiance estimator a path tracer
  forms on a diffuse surface: light sampling combined with cosine sampling by the balance heuristic
  (``variance.choose_epsilon(..., mis=True)``). Light sampling alone would punish every small epsilon
  for the regions it starves, which MIS covers by BSDF sampling.
* ``method = "auto"``: robust or offset, and epsilon, by the exact variance of light sampling alone
  (``mis=False``): the choice for direct-illumination integrators without BSDF sampling.
  The choice and every candidate's score are kept in ``emitter.choice``.
* These are chosen when the map is loaded (or, for a map loaded black, at the first update that gives
  it light). A ``data`` update through ``mi.traverse(...).update()`` keeps them and only re-projects
  the map and rebuilds the warp: an optimiser's step changes the map little, and choosing again would
  cost five times the rebuild. Load the emitter again to choose anew. From the first update on, the
  emitter keeps the rows' Legendre integrals the projection and the warp need (they depend on the
  map's height, the order and the depth only; at most 32 MiB, 8.4 MiB for a 256x512 map at order 74):
  each update then costs about 6-10x ``envmap``'s (docs/MEASUREMENTS.md).

Product sampling (``method = "product"``, ``mitsuba_plugin.ProductWarp``, ``rust/src/product.rs``):
directions are drawn in proportion to the map's luminance times the clamped cosine around the
reference point's normal ``it.n`` (Mitsuba passes the geometric normal; it is taken one-sided, as the
side the normal points to). Normals are binned on a cube map; per bin, a cell of the map (a block of
Mitsuba's bilinear lookup patches) is drawn from an alias table whose probabilities follow
``L x lobe`` by the seed's rules (kd-splits clamped to ``[epsilon, 1-epsilon]``, stops where a node's
weight is not positive), then a patch in the cell by ``L`` alone, then a point in the patch by its
bilinear radiance, as ``envmap`` does. Sampling costs four table reads and ``pdf_direction`` three,
whatever the map's size. The PDF is exact: ``pdf_direction`` at the same reference point returns the
density of ``sample_direction``'s direction bit for bit, and the cells' alias tables are laid on the
lattice of Mitsuba's float32 samples, so that the density reported is the one realised. Where the
reference point has no normal (media, sensors, ``sample_ray``) the lobe is constant and the warp
follows the map alone. No SH projection of the map is made.

* ``epsilon = 0.0001``, ``compensation = 0.5``: measured best of 0.00001-0.1 and 0-0.7 on the shipped
  and held-out scenes (docs/PRODUCT.md). A smaller epsilon spends fewer light samples where the
  compensated product is 0 (a dim sky, which BSDF sampling covers under MIS): on sun maps each one is a
  sample lost to the sun. Compensation 0.5 is the balance-heuristic optimum for one cosine-distributed
  BSDF sample; with the clamp per group it is 5-18 % ahead of 0.2 under the real and sun maps and
  level with it elsewhere. With light sampling alone (``direct`` with ``bsdf_samples=0``) give
  ``mis_compensation=false``, as for ``envmap``: nothing else samples the dim sky then (``main.xml``'s
  direct light: relMSE 0.78 against 0.0043).

Memory: the f64 warp (``emitter.warp``, ``16 * 4**depth`` bytes) and, in JIT variants, its float32
copy on the device (``8 * 4**depth`` bytes): 1.5 MiB at depth 8. ``product``: per normal bin and cell 20 bytes, per
patch 12 and per texel 8 in f64 (``emitter.product``), and 8, 8 and 8 in float32: 19 MiB (f64) for a
512x256 map with the defaults. ``uniform`` projects
nothing and builds no tables. Leaf PDFs below float32's smallest normal are raised to it (see ``drjit_warp.leaf_pdf32``).
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from .. import _core
from ..core import ProductWarp, SHWarp, _project_with_rows, project_at_chosen_order, project_latlong
from .drjit_product import DrJitProductWarp, uv_of
from .drjit_warp import DrJitWarp, is_jit
from .variants import variant_class
from .variance import choose_epsilon

METHODS = ("robust", "offset", "clamp", "uniform", "auto", "product")
#: Properties a method never reads: giving them is an error rather than silently nothing.
IGNORED_BY = {"product": ("order", "depth"), "uniform": ("order", "depth", "product_bins", "product_cells"),
              **{m: ("product_bins", "product_cells") for m in ("robust", "offset", "clamp", "auto")}}
#: The product warp's settings when not given (see the docstring for the measurements behind them).
DEFAULT_PRODUCT_BINS = 9
DEFAULT_PRODUCT_CELLS = 32
DEFAULT_PRODUCT_EPSILON = 1e-4
#: The fraction of the lobe-weighted mean radiance above which the product's cells take the radiance
#: under ``mis_compensation`` (on by default for the product: it wins on every shipped scene).
DEFAULT_PRODUCT_COMPENSATION = 0.5
DEFAULT_MIS_COMPENSATION = True

DEFAULT_BSPHERE_RADIUS = 1e5
#: Mitsuba's ``math::RayEpsilon<float>`` (``mi.math.RayEpsilon``: 1500 float32 epsilons), which
#: ``envmap`` widens the scene's bounding sphere by.
RAY_EPSILON = 1500 * 2.0**-24
#: Largest memory (bytes) of the row integrals a ``data`` update keeps for the next (``_row_integrals``):
#: 8.4 MiB for museum.exr (256 rows, order 74, depth 9), where they save a third of an update.
ROW_INTEGRALS_MAX_BYTES = 32 << 20
#: Largest automatic SH order: sharp maps (a sun) need it. Load and update times grow with the order
#: (the projection as order x H x W, the warp's leaf integrals as order x 4^depth).
AUTO_ORDER_CAP = 128


# -- automatic parameters -----------------------------------------------------------------------------
def automatic_order(band: np.ndarray) -> int:
    """Smallest order whose bands ``1..order`` hold 95 % of the energy of bands ``1..cap`` (at least 2);
    ``band`` holds the energies ``sum_m c_lm^2`` of bands ``0..cap`` (as ``band_energies`` gives them)."""
    tail = np.cumsum(np.asarray(band, dtype=np.float64)[1:])
    if tail[-1] <= 0:
        return 2
    return int(max(2, np.searchsorted(tail, 0.95 * tail[-1]) + 1))


def automatic_depth(order: int) -> int:
    return int(min(10, max(3, math.ceil(math.log2(4 * (order + 1))))))


# -- the emitter --------------------------------------------------------------------------------------
def emitter_class() -> type:
    """The emitter class for the active variant (``mi.Emitter`` differs per variant)."""
    return variant_class("SHEnvironmentEmitter", mi.Emitter, SHEnvironmentEmitterMethods)


class SHEnvironmentEmitterMethods:
    """The methods of ``sh_envmap``; copied onto ``mi.Emitter`` of each variant by ``emitter_class``."""

    def __init__(self, props: mi.Properties):
        mi.Emitter.__init__(self, props)
        self.m_flags = mi.EmitterFlags.Infinite | mi.EmitterFlags.SpatiallyVarying
        self._filename = props.get("filename") if "filename" in props else None
        has_bitmap = "bitmap" in props
        if has_bitmap == (self._filename is not None):
            raise ValueError('sh_envmap: give exactly one of "filename" and "bitmap"')
        self.method = str(props.get("method", "robust"))
        self.choice = None  # set when epsilon (and, for "auto", the method) is chosen by variance
        self._choices = None  # (order, depth, method, epsilon) of the last SH build, kept by data updates
        self._given = {k: props.get(k) for k in ("order", "depth", "epsilon", "product_bins", "product_cells",
                                                 "compensation", "mis_compensation") if k in props}
        for name in ("order", "depth", "product_bins", "product_cells"):
            if name in self._given:
                self._given[name] = integer_property(name, self._given[name])
        for name in ("epsilon", "compensation"):
            if name in self._given:
                self._given[name] = float_property(name, self._given[name])
        if self.method not in METHODS:
            raise ValueError(f"method: {self.method!r} is not one of {list(METHODS)}")
        unused = [k for k in IGNORED_BY.get(self.method, ()) if k in self._given]
        if unused:
            raise ValueError(f"{unused[0]}: method {self.method!r} has no use for it (a property left over from "
                             f"another method?); remove {', '.join(unused)}")
        if self.method != "product" and (self._given.get("mis_compensation") or "compensation" in self._given):
            raise ValueError(f'mis_compensation: only method="product" compensates; method {self.method!r} '
                             "samples the map itself (set method=\"product\", or leave mis_compensation false)")
        scale = float(props.get("scale", 1.0))
        to_world = props.get("to_world", mi.ScalarTransform4f())
        check_rigid(to_world.matrix)
        inner = {"type": "envmap", "scale": scale, "to_world": to_world}
        if has_bitmap:
            inner["bitmap"] = props.get("bitmap")
        else:
            inner["filename"] = str(mi.file_resolver().resolve(self._filename))
        self.inner = mi.load_dict(inner)
        # Exposed parameters, as Mitsuba types so that SceneParameters can update them in place.
        self._scale = mi.Float(scale) if is_jit() else dr.scalar.ArrayXf([scale])
        self._to_world = mi.Transform4f(as_float_transform(to_world))
        self._data = type(mi.traverse(self.inner)["data"])(mi.traverse(self.inner)["data"])
        self._set_bsphere(props.get("bsphere_center", mi.ScalarPoint3f(0)),
                          float(props.get("bsphere_radius", DEFAULT_BSPHERE_RADIUS)))
        # Whether ``sample_ray`` still owes a warning that the sphere is not the scene's (neither given nor
        # set by ``set_bounds``); it warns once.
        self._bounds_warning_due = "bsphere_radius" not in props
        # The luminance of envmap's own tensor, at load as after any update (in spectral variants the
        # sRGB model's mean, as envmap's warp takes it).
        self._build(data_luminance(self._data))
        self._update_transform()

    # -- construction helpers ---------------------------------------------------------------------
    def _build(self, lum: np.ndarray, keep_choices: bool = False) -> None:
        """Projects the map's luminance ``(H, W)`` and builds the warp and the tables it is read through.
        ``keep_choices``: reuse the automatic order, depth and epsilon (and ``auto``'s method) of the last
        build that chose them, instead of choosing again (a ``data`` update)."""
        previous = self._choices if keep_choices else None
        self._resolution = (lum.shape[1], lum.shape[0])
        self._product = None
        # A map with no positive texel (black, all negative: what inverse rendering often starts from)
        # has nothing to follow: it is sampled uniformly, as a constant map would be.
        if self.method == "uniform" or not (lum > 0).any():
            self.warp = SHWarp(np.r_[1.0], depth=0, method="uniform")
            self.order, self.depth, self.epsilon = 0, 0, 0.5
            self._tables = None
            return
        if self.method == "product":
            self._build_product(lum)
            return
        leaves = rows = None
        if previous is not None:
            # A data update (an optimiser's step): choosing again costs 5x the rebuild itself.
            order, depth, method, eps = previous
            rows = self._row_integrals(lum.shape[0], order, depth) if method == "robust" else None
            if rows is None:
                coeffs = project_latlong(lum, order)
            else:
                coeffs = _project_with_rows(lum, rows)
        else:
            if "order" in self._given:
                order = int(self._given["order"])
                coeffs = project_latlong(lum, order)
            else:
                cap = min(AUTO_ORDER_CAP, max(2, lum.shape[0] // 2))
                order, coeffs = project_at_chosen_order(lum, cap, automatic_order)
            depth = int(self._given.get("depth", automatic_depth(order)))
            method, eps = self.method, 0.01
            if "epsilon" in self._given:
                eps = float(self._given["epsilon"])
            elif method in ("robust", "auto"):
                # robust: epsilon for the path tracer (MIS with the BSDF); auto: the issue-defined
                # criterion, light sampling alone, weighing the offset baseline too. The leaf integrals
                # serve the choice and the warp.
                auto = self.method == "auto"
                leaves = _core.leaf_integrals(np.ascontiguousarray(coeffs, dtype=np.float64), depth)
                self.choice = choose_epsilon(coeffs, lum, depth, include_offset=auto, mis=not auto, leaves=leaves)
                method, eps = self.choice.method, (self.choice.epsilon or 0.01)
            if method == "auto":
                method = "robust"
        if previous is not None and rows is not None:
            self.warp = SHWarp._of_core(coeffs, rows.robust_warp(np.ascontiguousarray(coeffs, dtype=np.float64), eps))
        elif leaves is not None and method == "robust":
            self.warp = SHWarp._robust_from_leaves(coeffs, leaves, depth, eps)
        else:
            self.warp = SHWarp(coeffs, depth=depth, epsilon=eps, method=method)
        self.order, self.depth, self.epsilon = order, depth, self.warp.epsilon
        self._choices = (order, depth, method, eps)
        self._tables = DrJitWarp([self.warp])

    def _row_integrals(self, height: int, order: int, depth: int):
        """The row Legendre integrals the projection and the leaf integrals of this map's updates
        share (``_core.RowIntegrals``: they depend on the map's height, the order and the depth, not on
        the data), made at the first update and kept while those stay; ``None`` where they would take
        more than ``ROW_INTEGRALS_MAX_BYTES``."""
        key = (height, order, depth)
        kept = getattr(self, "_rows", None)
        if kept is not None and kept.key == key:
            return kept
        if _core.RowIntegrals.bytes_for(height, order, depth) > ROW_INTEGRALS_MAX_BYTES:
            self._rows = None
            return None
        self._rows = _core.RowIntegrals(height, order, depth)
        return self._rows

    def _build_product(self, lum: np.ndarray) -> None:
        """The product warp (environment x clamped cosine at the reference point's normal)."""
        g = self._given
        if "compensation" in g and "mis_compensation" in g:
            raise ValueError("compensation: give either compensation or mis_compensation, not both")
        comp = float(g["compensation"]) if "compensation" in g else (
            DEFAULT_PRODUCT_COMPENSATION if g.get("mis_compensation", DEFAULT_MIS_COMPENSATION) else 0.0)
        self.product = ProductWarp(lum, bins=g.get("product_bins", DEFAULT_PRODUCT_BINS),
                                   cell_rows=g.get("product_cells", DEFAULT_PRODUCT_CELLS),
                                   epsilon=g.get("epsilon", DEFAULT_PRODUCT_EPSILON), compensation=comp)
        self._product = DrJitProductWarp(self.product)
        self.warp, self._tables = None, None
        self.order, self.depth, self.epsilon = 2, 0, self.product.epsilon

    def _update_transform(self) -> None:
        # Use the nested envmap's own transform (matrix and inverse as Mitsuba converted them from the
        # double-precision property), so that directions map to exactly the texels its eval() reads.
        self._xf = self.inner.world_transform()
        self._to_local = self._xf.inverse()

    def _set_bsphere(self, center, radius: float) -> None:
        if not (radius > 0 and math.isfinite(radius)):
            raise ValueError(f"bsphere_radius: {radius!r} must be positive and finite")
        self._bsphere = (mi.ScalarPoint3f(center), float(radius))
        self._center = mi.Point3f(self._bsphere[0])
        self._radius = mi.Float(self._bsphere[1])
        if is_jit():
            dr.make_opaque(self._center, self._radius)

    def set_bounds(self, bbox) -> None:
        """Adopts the scene's bounding box as ``envmap`` does in ``set_scene``: its bounding sphere,
        widened by ``RAY_EPSILON``; an empty box (a scene without shapes) gives centre 0 and radius
        ``RAY_EPSILON``."""
        if bbox.valid():
            sphere = bbox.bounding_sphere()
            self._set_bsphere(sphere.center, max(RAY_EPSILON, float(sphere.radius) * (1 + RAY_EPSILON)))
        else:
            self._set_bsphere(mi.ScalarPoint3f(0), RAY_EPSILON)
        self._bounds_warning_due = False

    # -- the warp, in the emitter's local frame ----------------------------------------------------------
    def _local_normal(self, it):
        """The reference point's normal in the local frame, not normalised (the product's normal bins
        are scale-invariant); zero where it has none (media, sensors, ``sample_ray``), which makes the
        product's lobe constant."""
        if it is None:
            return mi.Vector3f(0.0)
        return self._to_local @ mi.Vector3f(it.n)

    def _sample_world(self, sample, active, it=None):
        """World and local direction of a 2D sample, its PDF (solid angle), and the lat-long
        coordinates of the world direction where the sampler knows them (else ``None``): for
        ``method="product"`` the product warp at ``it``'s normal, else the warp."""
        forward, back = (lambda v: self._xf @ v), (lambda v: self._to_local @ v)
        if self._product is not None:
            if not is_jit():
                d_local, d, pdf = self._product.sample(self._local_normal(it), sample, active, forward, back)
                return d, d_local, pdf, None
            # The walk has located the direction as pdf_direction will; its coordinates come with it.
            d_local, d, pdf, (_, _, uv) = self._product.sample_located(
                self._product.bin_of(self._local_normal(it)), sample, active, forward, back)
            return d, d_local, pdf, uv
        if self._tables is None:
            d_local = mi.warp.square_to_uniform_sphere(sample)
            return self._xf @ d_local, d_local, dr.select(active, mi.Float(1 / (4 * math.pi)), 0.0), None
        d_local, d, pdf = self._tables.sample(sample, active, forward=forward, back=back)
        return d, d_local, pdf, None

    def _pdf_world(self, d, active, it=None):
        if self._product is not None:
            return self._product.pdf(self._local_normal(it), self._to_local @ d, active)
        if self._tables is None:
            return dr.select(active, mi.Float(1 / (4 * math.pi)), 0.0)
        return self._tables.pdf(self._to_local @ d, active)

    # -- the Mitsuba emitter interface ----------------------------------------------------------------
    def sample_direction(self, it, sample, active=True):
        d, d_local, pdf, uv = self._sample_world(sample, active, it)
        radius = dr.maximum(self._radius, dr.norm(it.p - self._center))
        dist = 2.0 * radius
        ds = mi.DirectionSample3f(
            # uv exactly as envmap's eval() will derive it from the world direction, so that eval and
            # eval_direction read the texture at the same point even across sharp edges.
            p=it.p + d * dist, n=-d, uv=uv if uv is not None else mi.Point2f(*uv_of(self._to_local @ d)), time=it.time,
            pdf=dr.select(active, pdf, 0.0),
            delta=mi.Bool(False), d=d, dist=dist, emitter=mi.EmitterPtr(self) if is_jit() else self,
        )
        active = active & (pdf > 0)
        weight = self.inner.eval_direction(it, ds, active) / dr.select(active, pdf, 1.0)
        return ds, dr.select(active, weight, 0.0)

    def pdf_direction(self, it, ds, active=True):
        return self._pdf_world(ds.d, active, it)

    def eval(self, si, active=True):
        return self.inner.eval(si, active)

    def eval_direction(self, it, ds, active=True):
        return self.inner.eval_direction(it, ds, active)

    def sample_wavelengths(self, si, sample, active=True):
        return self.inner.sample_wavelengths(si, sample, active)

    def pdf_wavelengths(self, wavelengths, active=True):
        return self.inner.pdf_wavelengths(wavelengths, active)

    def sample_ray(self, time, wavelength_sample, sample2, sample3, active=True):
        if self._bounds_warning_due:
            # Traced once per kernel: a scene loaded with plain mi.load_file/load_dict never handed this
            # emitter its bounds, and its rays start on a sphere of radius 1e5 (unbiased, but most miss).
            self._bounds_warning_due = False
            mi.Log(mi.LogLevel.Warn, "sh_envmap: the scene's bounding sphere is unknown (Mitsuba "
                   "does not hand it to Python emitters), so rays start on a sphere of radius "
                   f"{float(self._bsphere[1]):g} and most of them miss the scene; load the scene with "
                   "mitsuba_plugin.load_file/load_dict or call mitsuba_plugin.attach(scene)")
        offset = mi.warp.square_to_uniform_disk_concentric(sample2)
        d, d_local, pdf, _ = self._sample_world(sample3, active)
        active = active & (pdf > 0)
        # The ray travels from the environment (direction d) toward the scene, starting on the disk of
        # the bounding sphere's radius that faces the scene.
        perpendicular = mi.Frame3f(d).to_world(mi.Vector3f(offset.x, offset.y, 0))
        origin = self._center + (perpendicular + d) * self._radius
        si = dr.zeros(mi.SurfaceInteraction3f)
        si.time = time
        si.p = origin
        si.uv = mi.Point2f(*uv_of(d_local))
        wavelengths, weight = self.inner.sample_wavelengths(si, wavelength_sample, active)
        weight = weight * (math.pi * dr.square(self._radius)) / dr.select(active, pdf, 1.0)
        return mi.Ray3f(origin, -d, time, wavelengths), dr.select(active, weight, 0.0)

    def sample_position(self, time, sample, active=True):
        if is_jit():
            return dr.zeros(mi.PositionSample3f), dr.nan
        raise NotImplementedError("sh_envmap.sample_position: an environment has no position to sample")

    def pdf_position(self, ps, active=True):
        if is_jit():
            return mi.Float(dr.nan)
        raise NotImplementedError("sh_envmap.pdf_position: an environment has no position to sample")

    def bbox(self):
        return mi.ScalarBoundingBox3f()

    def traverse(self, callback):
        # As envmap's: radiance is differentiable in scale and data (the nested envmap's eval carries
        # the gradients); sampling follows the detached values.
        callback.put("scale", self._scale, mi.ParamFlags.Differentiable)
        callback.put("to_world", self._to_world, mi.ParamFlags.NonDifferentiable)
        callback.put("data", self._data, mi.ParamFlags.Differentiable)

    def parameters_changed(self, keys=[]):
        changed = set(keys) if keys else {"scale", "to_world", "data"}
        inner = mi.traverse(self.inner)
        if "scale" in changed:
            # The JIT value itself (not float()), so that a gradient on it reaches envmap's eval.
            inner["scale"] = self._scale if is_jit() else float(self._scale[0])
        if "to_world" in changed:
            check_rigid(self._to_world.matrix)
            inner["to_world"] = self._to_world
        if "data" in changed:
            inner["data"] = self._data
        inner.update()
        self._update_transform()
        if "data" in changed:
            # envmap's tensor has a halo column on each side (periodic azimuth): drop them. The order,
            # depth and epsilon chosen when the map was loaded (or first had light) are kept.
            self._build(data_luminance(self._data), keep_choices=True)

    def to_string(self):
        name = f'"{self._filename}"' if self._filename else "<bitmap>"
        c, r = self._bsphere
        auto = lambda key: "" if key in self._given else " (automatic)"  # noqa: E731
        if self._product is not None:
            p = self.product
            warp = (f"  product = [bins = {p.bins}{auto('product_bins')}, epsilon = {p.epsilon:g}{auto('epsilon')}, "
                    f"compensation = {p.compensation:g}],\n"
                    f"  tables = {p.nbytes / 2**20:.2f} MiB,\n")
        else:
            warp = (f"  order = {self.order}{auto('order')},\n"
                    f"  depth = {self.depth}{auto('depth')},\n"
                    f"  epsilon = {self.epsilon:g}{auto('epsilon') if self.warp.method == 'robust' else ''},\n"
                    f"  tables = {self.warp.nbytes / 2**20:.2f} MiB,\n")
        method = f" ({self.warp.method})" if self.method == "auto" else ""
        return (
            "SHEnvironmentEmitter[\n"
            f"  filename = {name},\n"
            f"  resolution = {self._resolution[0]}x{self._resolution[1]},\n"
            f"  scale = {float(self._scale[0]):g},\n"
            f'  method = "{self.method}"{method},\n'
            + warp +
            f"  bsphere = [center = {list(c)}, radius = {r:g}],\n"
            f"  to_world = {np.array(self._to_world.matrix).reshape(4, 4).tolist()}\n"
            "]"
        )


def data_luminance(data) -> np.ndarray:
    """The luminance ``(H, W)`` of the nested envmap's ``data`` tensor, as envmap's own warp takes it:
    RGB in RGB variants, the stored luminance in mono ones, and in spectral ones the mean of the sRGB
    model's spectrum times the texel's scale (its fourth channel). The tensor's halo columns (one each
    side, periodic azimuth) are dropped. RGB is weighed in float64 in one pass over the float32 tensor,
    without a copy of it (a 2048x1024 map's float64 copy would be 50 MB)."""
    from ..core import luminance

    # A view of the tensor where Dr.Jit's memory is the host's (LLVM variants), a copy otherwise.
    array = np.asarray(data, dtype=np.float32)
    if mi.is_spectral:
        array = array[:, 1:-1, :]
        coeffs = array[..., :3].reshape(-1, 3)
        mean = mi.srgb_model_mean(mi.Color3f(*coeffs.T)) if is_jit() else np.array(
            [mi.srgb_model_mean(mi.Color3f(*c)) for c in coeffs])
        return np.array(mean, dtype=np.float64).reshape(array.shape[:2]) * array[..., 3]
    if array.shape[2] < 3:
        return luminance(array[:, 1:-1, :])
    return _core.rgb_luminance(np.ascontiguousarray(array), 1, array.shape[1] - 1)


def integer_property(name: str, value) -> int:
    """``value`` as an int, or a ``ValueError`` naming ``name`` (a float with a fraction, a string)."""
    if (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)
            or value != int(value)):
        raise ValueError(f"{name}: {value!r} is not an integer (give it as <integer name=\"{name}\" .../>)")
    return int(value)


def float_property(name: str, value) -> float:
    """``value`` as a float, or a ``ValueError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name}: {value!r} is not a number (give it as <float name=\"{name}\" .../>)")
    return float(value)


def check_rigid(matrix) -> None:
    """Raises unless ``matrix``'s linear part is a rotation (or a reflection): a scale or a shear would
    change solid angles, which the sampled PDFs do not follow (``envmap`` itself renders such maps
    distorted)."""
    m = np.array(matrix, dtype=np.float64).reshape(4, 4)[:3, :3]
    error = np.abs(m @ m.T - np.eye(3)).max()
    if not error < 1e-4:
        raise ValueError(f"to_world: {m.round(6).tolist()} is not a rotation (|M M^T - I| = {error:.3g}); "
                         "environment maps take rotations only")


def as_float_transform(t) -> "mi.ScalarTransform4f":
    """Properties hold double-precision transforms; emitters use them in single precision."""
    return mi.ScalarTransform4f(np.array(t.matrix, dtype=np.float32))

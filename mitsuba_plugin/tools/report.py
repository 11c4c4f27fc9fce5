"""Error against run time for every sampling method on every scene: ``python -m mitsuba_plugin report``.

For each scene and each estimator (``nee``: direct illumination by light sampling only, which isolates the
sampler; ``mis``: the path tracer with MIS, what users run), each method renders the scene at a ladder of
samples per pixel, ``repeats`` (default ``REPEATS``) independent renders per rung. Each rung's wall time is the median of its
renders (so that one that compiled a kernel does not count; compilation is also done ahead by a
calibration render) and excludes the emitter's precomputation (the scene's load time, recorded on its
own). Small renders carry a fixed overhead of a few tens of milliseconds per image, which flattens the
first rungs' times. Errors are against a reference rendered with
Mitsuba's ``envmap`` at many more samples, cached in ``DIR/cache`` by a hash of everything it depends on.

Outputs (a contract: outside scripts read them):

* ``DIR/report.csv``: ``scene, estimator, method, spp, seconds, precompute_seconds, rmse, relmse, bias,
  bias_stderr, relmse_ref``; ``rmse`` and ``relmse`` (mean of ``(x-ref)^2 / (ref^2 + 0.01)``) over pixels
  and RGB channels, averaged over the repeats; ``bias`` the mean over repeats of the image mean's
  difference to the reference, ``bias_stderr`` its standard error (repeats and reference noise
  combined); ``relmse_ref`` the part of ``relmse`` that is the reference's own noise (``reference_floor``).
  Every comparison (``report.md``, ``efficiency.csv``, the plots) uses ``relmse - relmse_ref``, the error
  of the method itself: the reference's noise is common to all methods, and left in it pulls every
  ratio toward 1 at the top rungs (on ``metals`` at 256 spp against a 2048-spp reference it was 13-25 %
  of the measured errors, docs/MEASUREMENTS.md).
* ``DIR/<scene>.png``: relMSE against seconds, log-log, every method, both estimators.
* ``DIR/<scene>_<estimator>_images.png``: the reference and each method's render at about equal time
  (the rung nearest in time to ``envmap``'s top rung), at one exposure, and below each the block where
  plain ``envmap``'s render is noisiest, enlarged. The report keeps only each render's errors and these
  few images, so large images do not fill the memory.
* ``DIR/report.md``: per scene and estimator, each method's relMSE at equal time relative to ``envmap``,
  and its bias pooled over all its renders (each weighted by its spp, its standard error from their
  spread), which resolves a bias far better than one rung's few repeats; ``DIR/bias.csv`` holds the
  pooled biases (``scene, estimator, method, bias, bias_stderr``).
* ``DIR/efficiency.csv``: ``scene, estimator, method, efficiency, efficiency_lo, efficiency_hi``: the
  equal-time efficiency against the better of ``BASELINES`` (as in ``report.md``) and its percentile
  bootstrap interval (``INTERVAL``, ``BOOTSTRAP`` replicates, fixed seed): each rung's renders are drawn
  again with replacement, its relMSE recomputed, and the ratio taken again, with the baselines and the
  method drawn in the same replicate. It sees the spread of the renders' errors, not of their times
  (each rung keeps its measured median time), and with few renders per rung it is somewhat too narrow
  (simulated coverage in ``tests/test_report.py``).

The methods of one scene are loaded together and their renders interleaved, rung by rung and repeat by
repeat in a rotating order, so that the shared machine's changes of speed fall on all of them alike.
"""

from __future__ import annotations

import csv
import gc
import hashlib
import math
import os
import time
from dataclasses import dataclass

import numpy as np

from . import host
from .maps import MAPS, scenes_with_maps

#: The shipped scenes the report renders when given none.
DEFAULT_SCENE_FILES = ("main.xml", "blocky.xml", "sunsky.xml", "glossy.xml")
EPSILONS = (0.001, 0.01, 0.1, 0.5)
#: ``auto``: sh_envmap's method=auto (robust or offset by light sampling's exact variance); ``default``:
#: sh_envmap with nothing set (epsilon by the exact variance of light sampling combined with BSDF MIS);
#: ``product``: sh_envmap's environment x cosine product sampling at each shading point; ``sh_bsdf``:
#: Mitsuba's envmap with every BSDF wrapped in sh_bsdf (BSDF sampling by the robust SH warp);
#: ``sh_path``: the scene's plain envmap rendered by the sh_path integrator (environment x BSDF lobe);
#: ``sh_path-<n>`` the same with ``emitter_samples=<n>`` (the count at a path's first vertex).
METHODS = ["envmap", "envmap-mis", *[f"robust-{e:g}" for e in EPSILONS], "offset", "clamp", "uniform", "bsdf",
           "auto", "default", "product", "sh_bsdf", "sh_path"]
ESTIMATORS = ("nee", "mis")
#: What a Mitsuba user has without this project: ``envmap`` and ``envmap mis_compensation=true``.
BASELINES = ("envmap", "envmap-mis")
REPEATS = 3
#: The reference is rendered in this many independent chunks (their spread gives its standard error).
REF_CHUNKS = 8
#: The reference chunks' first seed; the rungs' renders take ``1000 (k + 1) + r``, below 14000 for any
#: ladder (top rung at most 4096 spp).
REFERENCE_SEED = 10_000_000
CSV_COLUMNS = ["scene", "estimator", "method", "spp", "seconds", "precompute_seconds", "rmse", "relmse",
               "bias", "bias_stderr", "relmse_ref"]
#: A method's own relMSE is ``relmse - relmse_ref``, kept at least this share of ``relmse``: below it
#: the reference is too noisy for the rung (counted and reported in ``report.md``).
OWN_ERROR_MIN_SHARE = 0.01
#: The efficiency intervals: bootstrap replicates, their seed, and the interval's nominal coverage.
BOOTSTRAP = 1000
BOOTSTRAP_SEED = 20261222
INTERVAL = 0.90


def is_sh_path(method: str) -> bool:
    """Whether a method renders with the sh_path integrator (``sh_path`` or ``sh_path-<n>``)."""
    return method == "sh_path" or method.startswith("sh_path-")


def sh_path_samples(method: str) -> int | None:
    """The ``emitter_samples`` of a method ``sh_path-<n>`` (``None`` for ``sh_path``: automatic); a
    ``ValueError`` naming the method where ``<n>`` is not a positive integer."""
    if method == "sh_path":
        return None
    count = method.split("-", 1)[1]
    if not count.isdigit() or int(count) < 1:
        raise ValueError(f"methods: {method!r}: the emitter samples of sh_path-<n> must be a positive integer")
    return int(count)


def emitter_params(method: str) -> dict:
    """Scene parameters (``emitters/<emitter>.xml`` and its inputs) of a report method."""
    if is_sh_path(method):
        sh_path_samples(method)  # validates the count
        return {"emitter": "envmap"}
    if method in ("envmap", "bsdf", "sh_bsdf"):
        return {"emitter": "envmap"}
    if method == "envmap-mis":
        return {"emitter": "envmap_mis"}
    if method.startswith("robust-"):
        return {"emitter": "sh_envmap_eps", "epsilon": float(method.split("-", 1)[1])}
    if method in ("offset", "clamp", "uniform", "auto", "product"):
        return {"emitter": "sh_envmap", "method": method}
    if method == "default":
        return {"emitter": "sh_envmap"}
    raise ValueError(f"methods: unknown method {method!r}; expected one of {METHODS}, robust-<eps> or sh_path-<n>")


@dataclass(frozen=True)
class SceneSpec:
    """A scene file and the ``<default>`` parameters it is loaded with (``"main.xml envmap=m.exr"``)."""
    path: str
    params: tuple = ()

    @property
    def name(self) -> str:
        stem = os.path.splitext(os.path.basename(self.path))[0]
        if not self.params:
            return stem
        tags = [os.path.basename(v) if k == "envmap" else f"{k}={v}" for k, v in self.params]
        return f"{stem}[{','.join(tags)}]"


def parse_scene(spec: str) -> SceneSpec:
    """``"path.xml KEY=VALUE ..."``: a scene and the parameters (``-D`` of ``render``) it is loaded with.
    ``emitter`` and ``method`` belong to the report's methods and may not be given here."""
    path, *pairs = spec.split()
    params = []
    for pair in pairs:
        key, eq, value = pair.partition("=")
        if not eq or not key:
            raise ValueError(f"scenes: {pair!r} in {spec!r} is not KEY=VALUE")
        if key in ("emitter", "method", "res", "spp"):
            raise ValueError(f"scenes: {key!r} in {spec!r} is set by the report itself")
        params.append((key, value))
    path = os.path.abspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"scenes: {path} does not exist")
    return SceneSpec(path, tuple(sorted(params)))


def load_options(method: str) -> dict:
    """Keyword arguments of ``mitsuba_plugin.load_file`` for a report method."""
    opts = dict(emitter_params(method))
    if method == "sh_bsdf":
        opts["bsdf_sampler"] = "sh_bsdf"
    return opts


def is_parametrised(path: str) -> bool:
    """Whether a scene is written for the report, with this project's ``<default name="emitter">`` (the
    shipped scenes); any other scene (a user's own) has its environment emitter and film rewritten."""
    with open(path, encoding="utf-8") as f:
        return '<default name="emitter"' in f.read()


def environment_of(method: str) -> tuple[str, dict]:
    """The environment emitter of a report method in a scene of one's own: its type and properties
    (what ``emitter_params`` selects in the shipped scenes' ``emitters/*.xml``)."""
    p = emitter_params(method)
    return {"envmap": ("envmap", {"mis_compensation": False}),
            "envmap_mis": ("envmap", {"mis_compensation": True}),
            "sh_envmap_eps": ("sh_envmap", {"method": "robust", "epsilon": p.get("epsilon")}),
            "sh_envmap": ("sh_envmap", {"method": p["method"]} if "method" in p else {})}[p["emitter"]]


def scene_max_depth(spec: "SceneSpec") -> int:
    """The path tracers' depth for a scene when ``run`` is given none: ``MAX_DEPTH`` for the shipped
    scenes, the scene's own integrator's (``integrator_max_depth``) for a scene of one's own."""
    if is_parametrised(spec.path):
        return MAX_DEPTH
    from ..plugins.scene import integrator_max_depth

    with open(spec.path, encoding="utf-8") as f:
        return integrator_max_depth(f.read(), dict(spec.params), source=spec.path)


def load_for_method(spec: "SceneSpec", method: str, res: int):
    """The scene of ``spec`` as a method renders it, ``res`` pixels wide: a shipped scene through its
    ``<default>`` parameters; any other through ``swap_environment`` (its one ``envmap`` or
    ``sh_envmap``) and ``set_film_size`` (the longer side ``res``, the aspect kept)."""
    from ..plugins.scene import load_file, load_string, set_film_size, swap_environment, wrap_bsdfs

    if is_parametrised(spec.path):
        return load_file(spec.path, res=res, **dict(spec.params), **load_options(method))
    with open(spec.path, encoding="utf-8") as f:
        text = f.read()
    text = set_film_size(swap_environment(text, *environment_of(method), source=spec.path), res, source=spec.path,
                         params=dict(spec.params))
    if method == "sh_bsdf":
        text = wrap_bsdfs(text, "sh_bsdf")
    return load_string(text, os.path.dirname(spec.path), **dict(spec.params))


#: The path tracers' depth on the shipped scenes unless given (``run``'s ``max_depth``).
MAX_DEPTH = 4


def integrator(mi, estimator: str, method: str, max_depth: int = MAX_DEPTH):
    """The integrator of an estimator; ``None`` where the method cannot run under it. Under ``nee`` the
    BSDF-side methods (``bsdf``, ``sh_bsdf``) sample the BSDF alone, the others the emitter alone."""
    if is_sh_path(method):
        if estimator != "mis":
            return None  # a path tracer: no light-sampling-only estimator
        import mitsuba_plugin

        mitsuba_plugin.register()
        samples = sh_path_samples(method)
        extra = {} if samples is None else {"emitter_samples": samples}
        return mi.load_dict({"type": "sh_path", "max_depth": max_depth, **extra})
    if estimator == "nee":
        samples = (0, 1) if method in ("bsdf", "sh_bsdf") else (1, 0)
        return mi.load_dict({"type": "direct", "emitter_samples": samples[0], "bsdf_samples": samples[1]})
    if estimator == "mis":
        # Mitsuba's path tracer always samples emitters: BSDF sampling alone has no MIS estimator here.
        return None if method == "bsdf" else mi.load_dict({"type": "path", "max_depth": max_depth})
    raise ValueError(f"estimator {estimator!r}")


@dataclass
class Rung:
    spp: int
    seconds: float
    rmse: float
    relmse: float
    bias: float
    bias_stderr: float
    #: Each render's relMSE (what the efficiency interval resamples) and wall time.
    relmses: tuple = ()
    times: tuple = ()
    #: The reference's own share of ``relmse`` (``reference_floor``; 0 where unknown).
    relmse_ref: float = 0.0


def own_error(relmse: float, relmse_ref: float) -> float:
    """A render's relMSE without the reference's own noise: ``E[(x - ref)^2] = Var(x) + Var(ref)`` for a
    render independent of the reference, so the difference is the render's own error (variance and
    squared bias); at least ``OWN_ERROR_MIN_SHARE`` of ``relmse``."""
    return max(relmse - relmse_ref, OWN_ERROR_MIN_SHARE * relmse)


def render_timed(mi, dr, scene, integ, spp: int, seed: int):
    t0 = time.perf_counter()
    img = mi.render(scene, integrator=integ, spp=spp, seed=seed)
    arr = np.array(img, dtype=np.float64)
    dr.sync_thread()
    return arr[..., :3], time.perf_counter() - t0


def reference(mi, dr, scene_path: str, estimator: str, res: int, spp: int, cache_dir: str, params: tuple = (),
              max_depth: int = MAX_DEPTH):
    """Mitsuba's envmap at ``spp`` (in REF_CHUNKS renders): mean image and its per-image-mean stderr.
    ``params``: the scene's ``(key, value)`` parameters (a ``SceneSpec``'s)."""
    image, stderr, _ = reference_with_variance(mi, dr, scene_path, estimator, res, spp, cache_dir, params, max_depth)
    return image, stderr


def reference_floor(ref: np.ndarray, ref_var: np.ndarray) -> float:
    """The reference's own noise in ``relmse``: the mean of its per-pixel variance over ``ref^2 + 0.01``
    (the relMSE's weights)."""
    return float(np.mean(ref_var / (ref**2 + 0.01)))


def reference_with_variance(mi, dr, scene_path: str, estimator: str, res: int, spp: int, cache_dir: str,
                            params: tuple = (), max_depth: int = MAX_DEPTH):
    """``reference`` and, third, the per-pixel variance of its mean image (from the spread of its
    REF_CHUNKS renders: unbiased, with REF_CHUNKS - 1 degrees of freedom per pixel). A cache written
    before the variance was kept is rendered again."""
    key = hashlib.sha256()
    for path in reference_inputs(scene_path, params):
        with open(path, "rb") as f:
            key.update(f.read())
    key.update(f"{estimator} {res} {spp} {REF_CHUNKS} {REFERENCE_SEED} {mi.__version__} {mi.variant()}".encode())
    if params:
        key.update(repr(params).encode())
    if max_depth != MAX_DEPTH:  # (the default leaves the keys of existing caches as they were)
        key.update(f"max_depth {max_depth}".encode())
    cache = os.path.join(cache_dir, f"ref_{key.hexdigest()[:24]}.npz")
    if os.path.exists(cache):
        data = np.load(cache)
        if "var" in data:
            return data["image"], float(data["stderr"]), data["var"]
    scene = load_for_method(SceneSpec(os.path.abspath(scene_path), tuple(params)), "envmap", res)
    integ = integrator(mi, estimator, "envmap", max_depth)
    chunk = max(1, spp // REF_CHUNKS)
    # Seeds far from the rungs' (1000 (k + 1) + r): a rung of envmap with a chunk's seed would share its
    # first samples with the reference, and its error would look smaller than it is.
    imgs = [render_timed(mi, dr, scene, integ, chunk, seed=REFERENCE_SEED + k)[0] for k in range(REF_CHUNKS)]
    image = np.mean(imgs, axis=0)
    var = np.var(imgs, axis=0, ddof=1) / REF_CHUNKS
    stderr = float(np.std([i.mean() for i in imgs], ddof=1) / math.sqrt(REF_CHUNKS))
    os.makedirs(cache_dir, exist_ok=True)
    np.savez_compressed(cache, image=image, stderr=stderr, var=var)
    return image, stderr, var


def reference_inputs(scene_path: str, params: tuple = ()) -> list[str]:
    """The files a scene's envmap reference depends on: the scene, its emitter fragment and its map
    (the scene's own generated map, or the ``envmap`` parameter's file); for a scene of one's own
    (``is_parametrised`` false), the scene and every file its ``filename`` properties name that exists
    beside it (maps, meshes, textures)."""
    folder = os.path.dirname(os.path.abspath(scene_path))
    text = open(scene_path).read()
    if not is_parametrised(scene_path):
        from ..plugins.scene import named_files

        return [scene_path, *named_files(text, folder, dict(params), source=scene_path)]
    given = dict(params).get("envmap")
    if given is not None:
        candidates = [given if os.path.isabs(given) else os.path.join(folder, given), os.path.abspath(given)]
        maps = [next((c for c in candidates if os.path.exists(c)), candidates[0])]
    else:
        maps = [os.path.join(folder, rel, f"{name}.exr") for name in MAPS for rel in ("maps", os.path.join("..", "maps"))
                if f"{os.path.join(rel, name)}.exr".replace(os.sep, "/") in text]
    emitters = [os.path.join(folder, rel, "emitters", "envmap.xml") for rel in (".", "..")]
    return [scene_path, *[e for e in emitters if os.path.exists(e)][:1], *[m for m in maps if os.path.exists(m)]]


def image_errors(img: np.ndarray, ref: np.ndarray) -> tuple[float, float, float]:
    """One render's MSE, relMSE and image-mean difference against the reference (what a rung keeps of
    a render, so that the report holds no more than a few images however large they are)."""
    return (float(np.mean((img - ref) ** 2)), float(np.mean((img - ref) ** 2 / (ref**2 + 0.01))),
            float(np.mean(img) - np.mean(ref)))


def errors(imgs, times, spp: int, ref: np.ndarray, ref_stderr: float, relmse_ref: float = 0.0) -> Rung:
    """A rung's errors against the reference; ``relmse_ref`` the reference's own share of the relMSE
    (``reference_floor``), which the per-render ``relmses`` leave out (``own_error``)."""
    return rung_of([image_errors(x, ref) for x in imgs], times, spp, ref_stderr, relmse_ref)


def rung_of(stats, times, spp: int, ref_stderr: float, relmse_ref: float = 0.0) -> Rung:
    """``errors`` from the renders' ``image_errors``."""
    mse, rel, diff = (list(v) for v in zip(*stats))
    se = math.sqrt(np.var(diff, ddof=1) / len(diff) + ref_stderr**2)
    return Rung(spp, float(np.median(times)), float(math.sqrt(np.mean(mse))), float(np.mean(rel)),
                float(np.mean(diff)), se, tuple(own_error(float(x), relmse_ref) for x in rel),
                tuple(float(t) for t in times), relmse_ref)


def ladder(top: int) -> list[int]:
    return [2**k for k in range(int(math.log2(top)) + 1)]


def run(scenes=None, methods=None, seconds: float = 240.0, out_dir: str = "out/report", res: int = 128,
        variant: str = "llvm_ad_rgb", progress: bool = True, repeats: int = REPEATS,
        estimators=ESTIMATORS, max_depth: int | None = None) -> dict:
    """Runs the report and writes its outputs; returns ``{"csv", "md", "plots", "rows"}``. More
    ``repeats`` per rung tighten the relMSE ratios at the cost of fewer rungs within the budget;
    ``estimators`` (a subset of ``ESTIMATORS``) leaves the others out; ``max_depth`` is the path
    tracers' (``path``, ``sh_path``; -1: no limit), by default ``scene_max_depth`` of each scene.

    A scene may be any Mitsuba scene with one ``envmap`` (or ``sh_envmap``) emitter in its file: one
    without the shipped scenes' ``<default>`` parameters has that emitter swapped for each method's and
    its film scaled to ``res`` pixels on the longer side (``load_for_method``)."""
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 2:
        raise ValueError(f"repeats: {repeats!r} must be an integer >= 2 (the bias's standard error needs two)")
    if max_depth is not None and (isinstance(max_depth, bool) or not isinstance(max_depth, int) or max_depth < -1
                                  or max_depth == 0):
        raise ValueError(f"max_depth: {max_depth!r} must be -1 (no limit) or a positive integer")
    estimators = tuple(estimators)
    if not estimators or any(e not in ESTIMATORS for e in estimators):
        raise ValueError(f"estimators: {list(estimators)!r}; expected one or more of {list(ESTIMATORS)}")
    import drjit as dr
    import mitsuba as mi
    from tqdm import tqdm

    shipped = scenes_with_maps(out_dir)
    scenes = [s if isinstance(s, SceneSpec) else parse_scene(s)
              for s in (scenes or [os.path.join(shipped, f) for f in DEFAULT_SCENE_FILES])]
    methods = list(methods or METHODS)
    for m in methods:
        emitter_params(m)  # validates the names
    mi.set_variant(variant)
    configs = [(s, e, m) for s in scenes for m in methods for e in estimators]
    # Budget: a fixed share for loads, compilation and references; the rest split evenly over configs.
    # The top rung is the largest power of two whose ladder (repeats renders per rung) fits.
    per_config = max(0.05, 0.6 * seconds / len(configs))
    rows: list[dict] = []
    pooled: dict = {}
    rungs: dict = {}  # (scene, estimator, method) -> its Rungs, for the efficiency intervals
    image_plots: list = []
    depths: dict = {}  # scene name -> the path tracers' max_depth
    exact: dict = {}
    os.makedirs(out_dir, exist_ok=True)  # (the equal-time images are written scene by scene)
    bar = tqdm(total=len(configs), desc="report", disable=not progress, unit="config")
    for spec in scenes:
        # The methods of one scene are loaded together and their renders interleaved (rung by rung,
        # repeat by repeat, in a rotating order), so that a change in the shared machine's speed falls
        # on every method alike instead of on whichever ran at the time. Only one scene's methods are
        # alive at a time: every scene kept alive made each later render slower (per-render overhead
        # grew from 0.01 s to 0.17 s over a full run of 60 loads).
        gc.collect()
        depth = depths[spec.name] = max_depth if max_depth is not None else scene_max_depth(spec)
        loaded = {}
        for method in methods:
            t0 = time.perf_counter()
            scene = load_for_method(spec, method, res)
            loaded[method] = (scene, time.perf_counter() - t0)
            exact[(spec.name, method)] = exact_relative_variance(scene)
        for estimator in estimators:
            bar.set_postfix_str(f"{spec.name} {estimator}")
            runs = {}  # method -> (integrator, ladder)
            for method in methods:
                integ = integrator(mi, estimator, method, depth)
                if integ is None:
                    continue
                scene = loaded[method][0]
                # Calibrate: compile (at the smallest and a mid-sized rung: a kernel may depend on the
                # spp), then time one render at 4 spp.
                render_timed(mi, dr, scene, integ, 1, seed=1)
                render_timed(mi, dr, scene, integ, 4, seed=1)
                _, t4 = render_timed(mi, dr, scene, integ, 4, seed=2)
                per_spp = max(t4 / 4, 1e-7)
                top = 1
                while repeats * (4 * top - 1) * per_spp < per_config and top < 4096:
                    top *= 2
                runs[method] = (integ, ladder(top))
            bar.set_postfix_str(f"{spec.name} {estimator}: reference, {reference_spp(seconds)} spp (cached after)")
            ref, ref_se, ref_var = reference_with_variance(mi, dr, spec.path, estimator, res, reference_spp(seconds),
                                                           os.path.join(out_dir, "cache"), spec.params, depth)
            bar.set_postfix_str(f"{spec.name} {estimator}")
            rel_floor = reference_floor(ref, ref_var)
            renders = {m: [[] for _ in lad] for m, (_, lad) in runs.items()}  # per rung: (image_errors, t)
            # The first render of each method's top PICTURE_RUNGS rungs, for the images at equal time.
            pictures = {m: {} for m in runs}
            order = list(runs)
            turn = 0
            for k in range(max((len(lad) for _, lad in runs.values()), default=0)):
                for r in range(repeats):
                    turn += 1
                    for method in order[turn % len(order):] + order[:turn % len(order)]:
                        integ, lad = runs[method]
                        if k < len(lad):
                            img, t = render_timed(mi, dr, loaded[method][0], integ, lad[k], seed=1000 * (k + 1) + r)
                            renders[method][k].append((image_errors(img, ref), t))
                            if r == 0 and k >= len(lad) - PICTURE_RUNGS:
                                pictures[method][k] = img.astype(np.float32)
            for method, (_, lad) in runs.items():
                diffs = []
                for spp, done in zip(lad, renders[method]):
                    stats, times = [x for x, _ in done], [t for _, t in done]
                    diffs += [(spp, d) for _, _, d in stats]
                    rung = rung_of(stats, times, spp, ref_se, rel_floor)
                    rungs.setdefault((spec.name, estimator, method), []).append(rung)
                    rows.append({"scene": spec.name, "estimator": estimator, "method": method, "spp": spp,
                                 "seconds": rung.seconds, "precompute_seconds": loaded[method][1],
                                 "rmse": rung.rmse, "relmse": rung.relmse, "bias": rung.bias,
                                 "bias_stderr": rung.bias_stderr, "relmse_ref": rung.relmse_ref})
                pooled[(spec.name, estimator, method)] = pooled_bias(diffs, ref_se)
            image_plots.append(plot_images(spec.name, estimator, equal_time_pictures(
                {m: rungs[(spec.name, estimator, m)] for m in runs}, pictures), ref, out_dir))
            bar.update(len(methods))
        loaded.clear()
    bar.close()
    csv_path = os.path.join(out_dir, "report.csv")
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    with open(os.path.join(out_dir, "bias.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scene", "estimator", "method", "bias", "bias_stderr"])
        for (scene, est, method), (b, se) in pooled.items():
            w.writerow([scene, est, method, f"{b:.6g}", f"{se:.6g}"])
    intervals = efficiency_intervals(rungs)
    with open(os.path.join(out_dir, "efficiency.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scene", "estimator", "method", "efficiency", "efficiency_lo", "efficiency_hi"])
        for (scene, est, method), (e, lo, hi) in intervals.items():
            w.writerow([scene, est, method, f"{e:.6g}", f"{lo:.6g}", f"{hi:.6g}"])
    plots = [plot_scene(rows, name, out_dir) for name in dict.fromkeys(r["scene"] for r in rows)] + image_plots
    md_path = os.path.join(out_dir, "report.md")
    with open(md_path, "w") as f:
        f.write(markdown(rows, pooled, exact, seconds, res, variant, repeats, intervals, depths))
    return {"csv": csv_path, "md": md_path, "plots": plots, "rows": rows, "bias": pooled,
            "efficiency": intervals}


def pooled_bias(diffs: list[tuple[int, float]], ref_stderr: float) -> tuple[float, float]:
    """Bias from all renders of a method: image-mean differences ``d`` at ``s`` spp have variance
    ``sigma^2 / s``, so the spp-weighted mean is the best estimate, with standard error
    ``sigma / sqrt(sum s)`` (``sigma^2`` from the weighted spread), plus the reference's own."""
    s = np.array([d[0] for d in diffs], dtype=np.float64)
    d = np.array([d[1] for d in diffs])
    bias = float((s * d).sum() / s.sum())
    sigma2 = float((s * (d - bias) ** 2).sum() / (len(d) - 1))
    return bias, math.sqrt(sigma2 / s.sum() + ref_stderr**2)


def reference_spp(seconds: float) -> int:
    """The reference's spp: 4096 for the default budget (32 times the usual top rung), scaled with it."""
    return max(256, 2 ** round(math.log2(4096 * seconds / 240)))


def plot_scene(rows: list[dict], scene: str, out_dir: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    estimators = [e for e in ESTIMATORS if any(r["scene"] == scene and r["estimator"] == e for r in rows)]
    fig, axes = plt.subplots(1, len(estimators), figsize=(6 * len(estimators), 4.6), constrained_layout=True,
                             squeeze=False)
    axes = axes[0]
    for ax, est in zip(axes, estimators):
        sub = [r for r in rows if r["scene"] == scene and r["estimator"] == est]
        for k, method in enumerate(dict.fromkeys(r["method"] for r in sub)):
            pts = sorted((r["seconds"], row_error(r)) for r in sub if r["method"] == method)
            style = "--" if method.startswith("envmap") or method == "bsdf" else "-"
            # 15 methods: tab20's colours are distinct; the product methods stand out, thick.
            color, width = plt.cm.tab20(k % 20), 1.2
            if method in ("product", "sh_bsdf"):
                style, color, width = ("-" if method == "product" else "-."), "black", 2.4
            elif is_sh_path(method):
                style, color, width = ("-" if method == "sh_path" else ":"), "tab:red", 2.4
            ax.loglog(*zip(*pts), style, marker="o", ms=3, label=method, color=color, lw=width)
        ax.set_title(f"{scene}: {est}")
        ax.set_xlabel("render time per image [s]")
        ax.set_ylabel("relMSE (the reference's own noise subtracted)")
        ax.grid(True, which="both", alpha=0.3)
        # Time labels at 1, 2 and 5 of each decade, as plain numbers: over a decade or two matplotlib
        # labels every minor tick as a power of ten, and those labels ran into each other.
        plain = matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}")
        ax.xaxis.set_minor_locator(matplotlib.ticker.LogLocator(base=10, subs=(2, 5)))
        ax.xaxis.set_minor_formatter(plain)
        ax.xaxis.set_major_formatter(plain)
        ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    axes[-1].legend(fontsize=8, ncol=2)
    path = os.path.join(out_dir, f"{scene}.png")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


#: The rungs whose first render the report keeps per method, for ``plot_images``.
PICTURE_RUNGS = 3


def equal_time_pictures(method_rungs: dict, pictures: dict) -> dict:
    """Per method, ``(image, rung)`` of its kept rung whose time is nearest (in ratio) the top time of
    ``envmap`` (or of the first method where there is none): the images a reader compares at equal time."""
    base = method_rungs.get("envmap") or next(iter(method_rungs.values()))
    t = max(r.seconds for r in base)
    out = {}
    for method, rs in method_rungs.items():
        kept = pictures.get(method, {})
        if kept:
            k = min(kept, key=lambda k: abs(math.log(max(rs[k].seconds, 1e-9) / t)))
            out[method] = (kept[k], rs[k])
    return out


def noisiest_block(img: np.ndarray, ref: np.ndarray, parts: int = 4) -> tuple[slice, slice]:
    """The block of a ``parts x parts`` grid over the image where ``img``'s relMSE is largest."""
    h, w = ref.shape[:2]
    bh, bw = max(1, h // parts), max(1, w // parts)
    err = (img[..., :3] - ref[..., :3]) ** 2 / (ref[..., :3] ** 2 + 0.01)
    i, j = max(((i, j) for i in range(0, h - bh + 1, bh) for j in range(0, w - bw + 1, bw)),
               key=lambda ij: float(err[ij[0]:ij[0] + bh, ij[1]:ij[1] + bw].mean()))
    return slice(i, i + bh), slice(j, j + bw)


def plot_images(scene: str, estimator: str, picks: dict, ref: np.ndarray, out_dir: str) -> str:
    """``DIR/<scene>_<estimator>_images.png``: the reference and each method's render at about equal
    time, at one exposure, each titled with its spp, time and own relMSE (against the reference, its
    noise subtracted); below, each enlarged where plain ``envmap``'s render is noisiest."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.patches
    import matplotlib.pyplot as plt

    from .render import auto_exposure, tonemap

    exposure = auto_exposure(ref)
    panels = [("reference (envmap)", ref, "")] + [
        (m, img, f"{r.spp} spp, {r.seconds:.3g} s\nrelMSE {float(np.mean(r.relmses)):.3g}") for m, (img, r) in picks.items()]
    base = picks.get("envmap", next(iter(picks.values()), (ref, None)))[0]
    rows, cols = noisiest_block(base, ref)
    h, w = ref.shape[:2]
    size = 3.0
    fig, axes = plt.subplots(2, len(panels), figsize=(size * len(panels), 2 * size * h / w + 1.2), squeeze=False)
    for k, (name, img, text) in enumerate(panels):
        axes[0, k].imshow(tonemap(img, exposure), interpolation="nearest")
        axes[0, k].add_patch(matplotlib.patches.Rectangle((cols.start - 0.5, rows.start - 0.5), cols.stop - cols.start,
                                                          rows.stop - rows.start, fill=False, ec="white", lw=1))
        axes[0, k].set_title(f"{name}\n{text}" if text else name, fontsize=9)
        axes[1, k].imshow(tonemap(img[rows, cols], exposure), interpolation="nearest")
        for ax in axes[:, k]:
            ax.axis("off")
    fig.suptitle(f"{scene}, {estimator}: renders at about equal time; below, enlarged where envmap's is noisiest",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    path = os.path.join(out_dir, f"{scene}_{estimator}_images.png")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def row_error(row: dict) -> float:
    """A row's own relMSE: ``relmse`` less the reference's share ``relmse_ref`` (``own_error``), or the
    resampled value that ``rung_row`` puts in ``own`` for the efficiency intervals."""
    if "own" in row:
        return row["own"]
    return own_error(float(row["relmse"]), float(row.get("relmse_ref", 0.0) or 0.0))


def cost_line(rows: list[dict]) -> tuple[float, float]:
    """Least-squares ``seconds = overhead + per_spp * spp`` over a method's rungs, with both terms
    non-negative: a render's fixed cost (tracing the Python plugins, launching kernels) and its cost per
    sample."""
    spp = np.array([float(r["spp"]) for r in rows])
    sec = np.array([float(r["seconds"]) for r in rows])
    if len(rows) < 2 or np.ptp(spp) == 0:
        return 0.0, float(sec.mean() / spp.mean())
    per_spp, overhead = np.polyfit(spp, sec, 1)
    if overhead < 0 or per_spp <= 0:
        return 0.0, float((sec / spp).mean())
    return float(overhead), float(per_spp)


def relmse_at(rows: list[dict], t: float) -> float:
    """relMSE at render time ``t``: interpolated in log-log between rungs; beyond the last rung (or
    before the first) extrapolated at the Monte Carlo rate ``relMSE ~ 1/spp`` along the method's cost
    line (``cost_line``), so that a fixed per-render overhead, which dominates short rungs, is not
    mistaken for a cost per sample."""
    pts = sorted((r["seconds"], row_error(r), r["spp"]) for r in rows)
    ts, es = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    lt = math.log(t)
    if ts[0] < lt < ts[-1]:
        return float(math.exp(np.interp(lt, ts, es)))
    overhead, per_spp = cost_line(rows)
    sec, err, spp = pts[-1] if lt >= ts[-1] else pts[0]
    spp_at_t = max(t - overhead, 1e-12) / per_spp
    return float(err * float(spp) / spp_at_t)


def equal_time_efficiency(by_method: dict) -> dict:
    """Per method, its efficiency ``1 / (relMSE x time)`` against the better of ``BASELINES``: the
    ratio of relMSEs at ``envmap``'s largest rung's time (``by_method``: method -> rung rows with
    ``spp``, ``seconds``, ``relmse``; ``{}`` without an ``envmap``)."""
    base = by_method.get("envmap")
    if not base:
        return {}
    t = max(r["seconds"] for r in base)
    best = min(relmse_at(by_method[m], t) for m in BASELINES if by_method.get(m))
    return {m: best / relmse_at(rows, t) for m, rows in by_method.items()}


def rung_row(rung: Rung, draw=None) -> dict:
    """A rung as ``relmse_at`` reads it: its own relMSE (the mean over its renders, the reference's noise
    left out) and time (their median); with ``draw`` (``n -> indices``) the relMSE over renders drawn
    again by those indices. The time stays
    the measured median: a median of few renders drawn with replacement is as fragile as the one slow
    render (a kernel compiled, the host busy) that the median is there to ignore."""
    rel = np.asarray(rung.relmses)
    n = len(rel)
    if n < 2 or draw is None:
        return {"spp": rung.spp, "seconds": rung.seconds, "own": float(np.mean(rel)) if n else
                own_error(rung.relmse, rung.relmse_ref)}
    # The spread of a mean over n draws with replacement is sqrt((n - 1) / n) of the mean's own: widened
    # back, so that few renders per rung do not make the interval narrower still.
    mean = float(np.mean(rel))
    drawn = mean + (float(np.mean(rel[draw(n)])) - mean) * math.sqrt(n / (n - 1))
    return {"spp": rung.spp, "seconds": rung.seconds, "own": max(drawn, 1e-300)}


def efficiency_intervals(rungs: dict, replicates: int = BOOTSTRAP, coverage: float = INTERVAL,
                         seed: int = BOOTSTRAP_SEED) -> dict:
    """``(scene, estimator, method) -> (efficiency, lo, hi)``: ``equal_time_efficiency`` and its
    percentile bootstrap interval of nominal ``coverage``. ``rungs``: ``(scene, estimator, method)``
    -> its ``Rung``s with their renders' ``relmses``. In each replicate every rung of every method of a
    scene and estimator draws its renders' errors again with replacement (``rung_row``; the time stays
    the rung's measured median), so the baselines and the method vary together."""
    rng = np.random.default_rng(seed)
    groups: dict = {}
    for (scene, est, method), rs in rungs.items():
        groups.setdefault((scene, est), {})[method] = rs
    out = {}
    for (scene, est), methods in groups.items():
        point = equal_time_efficiency({m: [rung_row(r) for r in rs] for m, rs in methods.items()})
        if not point:
            continue
        draws = {m: [] for m in point}
        for _ in range(replicates):
            draw = lambda n: rng.integers(0, n, n)  # noqa: E731
            rep = equal_time_efficiency({m: [rung_row(r, draw) for r in rs] for m, rs in methods.items()})
            for m, e in rep.items():
                draws[m].append(e)
        tail = 50.0 * (1.0 - coverage)
        for m, e in point.items():
            lo, hi = np.percentile(draws[m], [tail, 100.0 - tail])
            out[(scene, est, m)] = (float(e), float(lo), float(hi))
    return out


def exact_relative_variance(scene) -> float:
    """For an ``sh_envmap`` scene: the exact relative variance (mean ``Var / E^2`` over 32 normals) of
    light sampling irradiance with its warp (``variance.LightSampling``); NaN for other emitters."""
    from ..core import luminance
    from ..plugins.variance import LightSampling, Quadrature, downsample, fibonacci_normals

    emitter = scene.environment()
    if emitter is None or not hasattr(emitter, "warp"):
        return float("nan")
    data = np.array(emitter._data, dtype=np.float64)[:, 1:-1, :3]  # envmap's tensor without its halo
    quad, normals = Quadrature.of(downsample(luminance(data), 128), 256), fibonacci_normals(32)
    if getattr(emitter, "_product", None) is not None:
        # The product warp's PDF depends on the normal: one problem per normal.
        return float(np.mean([LightSampling(quad, n[None]).stats(
            emitter.product.pdf(np.broadcast_to(n, quad.dirs.shape), quad.dirs), fourth=False).relative_variance
            for n in normals]))
    return LightSampling(quad, normals).stats(emitter.warp.pdf(quad.dirs), fourth=False).relative_variance


def markdown(rows: list[dict], pooled: dict, exact: dict, seconds: float, res: int, variant: str,
             repeats: int = REPEATS, intervals: dict | None = None, depths: dict | None = None) -> str:
    """``report.md``; ``depths``: scene name -> the path tracers' max_depth (``MAX_DEPTH`` where absent)."""
    from ..core import kernel_isa

    lines = ["# Error against run time\n",
             f"`{res}x{res}` pixels (scenes of one's own: `{res}` on the longer side), `{variant}`, "
             f"budget {seconds:g} s, {repeats} renders per rung, on {host.describe()} (Rust kernels: {kernel_isa()}). "
             "relMSE at equal render time relative to "
             "Mitsuba's `envmap` (below 1: better), at the time of `envmap`'s largest rung; bias of the image "
             "mean pooled over all of a method's renders, with its standard error (`*` where |bias| > 4 "
             "standard errors); for `sh_envmap` methods the exact relative variance of light-sampled "
             "irradiance (mean Var/E^2 over 32 normals, from `mitsuba_plugin.plugins.variance`). Where that is large "
             "(heavy tails: tiny PDFs where the map is lit), a few renders rarely meet the rare large samples, "
             "so their errors and spread understate the method's true error.\n",
             "Every relMSE here is the method's own: the reference's noise (the mean over pixels of its "
             "variance, from the spread of its chunks; `relmse_ref` in `report.csv`) is subtracted, since it "
             "is common to all methods and would pull every ratio toward 1 at the top rungs.\n",
             f"Efficiency in brackets: a {INTERVAL:.0%} percentile bootstrap interval over each rung's renders' "
             "errors (`efficiency.csv`). It does not see the spread of render times (each rung keeps its measured "
             "median), and with few renders per rung it is too narrow; between two runs on a shared machine a "
             "figure can move by more (docs/MEASUREMENTS.md). A figure whose interval straddles a target is level "
             "with it, not above or below.\n"]
    for scene in dict.fromkeys(r["scene"] for r in rows):
        for est in ESTIMATORS:
            sub = [r for r in rows if r["scene"] == scene and r["estimator"] == est]
            base = [r for r in sub if r["method"] == "envmap"]
            if not base:
                continue
            t = max(r["seconds"] for r in base)
            ref = relmse_at(base, t)
            by_method = {m: [r for r in sub if r["method"] == m] for m in dict.fromkeys(r["method"] for r in sub)}
            efficiency = equal_time_efficiency(by_method)
            depth = (depths or {}).get(scene, MAX_DEPTH)
            heading = f"{scene}, {est}" + (f" (max_depth {depth})" if est == "mis" else "")
            lines.append(f"\n## {heading}\n\n| method | relMSE / envmap's at equal time | efficiency / better of "
                         f"{' and '.join(m for m in BASELINES if any(r['method'] == m for r in sub))} | bias "
                         "| precompute [s] | exact rel. variance, light sampling |\n|---|---|---|---|---|---|")
            for method, mrows in by_method.items():
                bias, se = pooled[(scene, est, method)]
                flag = " *" if abs(bias) > 4 * se else ""
                rv = exact.get((scene, method), float("nan"))
                rel = relmse_at(mrows, t)
                band = (intervals or {}).get((scene, est, method))
                eff = f"{efficiency[method]:.3g}" + (f" ({band[1]:.3g}-{band[2]:.3g})" if band else "")
                lines.append(f"| {method} | {rel / ref:.3g} | {eff} | {bias:+.3g} ± {se:.2g}{flag} "
                             f"| {mrows[0]['precompute_seconds']:.2f} | {'' if math.isnan(rv) else f'{rv:.3g}'} |")
            floored = [r for r in sub if float(r["relmse"]) - float(r.get("relmse_ref", 0.0) or 0.0)
                       < OWN_ERROR_MIN_SHARE * float(r["relmse"])]
            if floored:
                lines.append(f"\n{len(floored)} rung(s) within {OWN_ERROR_MIN_SHARE:.0%} of the reference's own noise "
                             "(their error kept at that share): the reference is too noisy for them; give more "
                             "`--seconds` (the reference's spp grows with them).")
    return "\n".join(lines) + "\n"

"""Benchmarks of issue 6: ours against a baseline measured in the same process, as ratios.

    python benchmarks/bench.py [--quick] [--out docs/BENCH.md] [--rust-json target/bench_rust.json]

Each row prints ours, the baseline and the ratio, with medians over repeated runs:

* throughput (M samples/s, higher is better; ratio = ours / baseline): Rust ``SHWarp.sample`` and
  ``SHWarp.pdf`` through numpy, and ``sh_envmap``'s Dr.Jit ``sample_direction``/``pdf_direction``,
  against Mitsuba's ``envmap`` in ``llvm_ad_rgb``, batches of 4M, all threads and 1 thread; product
  sampling's ``sample_direction``/``pdf_direction`` at random normals against the faster of ``envmap``
  and ``envmap mis_compensation=true`` (interleaved runs);
* times (s or ns, lower is better; ratio = baseline / ours, so > 1 means ahead): the main scene rendered
  with ``sh_envmap`` against ``envmap``; the render cost per sample (slope over resolution) of
  ``sh_envmap``, its product sampling and ``sh_path`` against ``envmap``, with issue 11's allowance of
  1.15x in the ratio (``1.15 baseline / ours``, so >= 1 means within it); precomputation and the single
  Rust sample against the issue's targets (0.5 s, 60 ns), from the Rust harness (``cargo bench --bench
  warp``, read from its JSON); data updates and loads against their targets' multiples likewise.

``--quick`` shrinks every size and repeat count: CI checks that the benchmarks run, not how fast.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def median_time(fn, reps: int) -> float:
    fn()  # warm-up (JIT compilation, caches)
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def machine() -> str:
    from mitsuba_plugin.tools.host import describe

    return describe()


def sampling_rows(n: int, reps: int, threads: int | None) -> list[dict]:
    import drjit as dr
    import mitsuba as mi

    import mitsuba_plugin
    from mitsuba_plugin import SHWarp

    mi.set_variant("llvm_ad_rgb")
    mitsuba_plugin.register()
    path = ROOT / "scenes" / "maps" / "studio.exr"
    if not path.exists():
        from mitsuba_plugin.tools.maps import write_maps
        write_maps(str(path.parent))
    env = mi.load_dict({"type": "envmap", "filename": str(path)})
    ours = mi.load_dict({"type": "sh_envmap", "filename": str(path)})
    rng = np.random.default_rng(1)
    u_np = rng.random((n, 2))
    u32 = u_np.astype(np.float32)
    sample = mi.Point2f(u32[:, 0], u32[:, 1])
    it = dr.zeros(mi.Interaction3f, n)
    dr.eval(sample, it)
    if threads is not None:
        # After loading: Mitsuba's loaders run nested tasks that a 1-thread pool can deadlock on.
        dr.set_thread_count(threads)

    def sample_with(emitter):
        def run():
            ds, w = emitter.sample_direction(it, sample)
            dr.eval(ds.d, ds.pdf, w)
            dr.sync_thread()
        return run

    ds_env, _ = env.sample_direction(it, sample)
    dr.eval(ds_env)

    def pdf_with(emitter):
        def run():
            p = emitter.pdf_direction(it, ds_env)
            dr.eval(p)
            dr.sync_thread()
        return run

    t_env_s = median_time(sample_with(env), reps)
    t_env_p = median_time(pdf_with(env), reps)
    t_our_s = median_time(sample_with(ours), reps)
    t_our_p = median_time(pdf_with(ours), reps)

    # The Rust warp through numpy at depth 8 (the issue's), on the emitter's coefficients and epsilon.
    warp = SHWarp(ours.warp.coeffs, depth=8, epsilon=ours.warp.epsilon, method=ours.warp.method)
    dirs = warp.sample(u_np)[0]
    out = (np.empty((n, 3)), np.empty(n))
    t_rust_s = median_time(lambda: warp.sample(u_np, out=out), reps)
    t_rust_p = median_time(lambda: warp.pdf(dirs, out=out[1]), reps)
    # Without `out=`: numpy's fresh output arrays are page-faulted in on first write.
    t_rust_sa = median_time(lambda: warp.sample(u_np), reps)
    t_rust_pa = median_time(lambda: warp.pdf(dirs), reps)
    label = "all threads" if threads is None else f"{threads} thread"
    m = n / 1e6
    size = f"{n >> 20}M" if n >= 1 << 20 else str(n)
    isa = mitsuba_plugin.kernel_isa()
    rows = [
        (f"Rust SHWarp.sample out= (order {warp.order}, depth 8, {isa} kernel) vs envmap.sample_direction", m / t_rust_s, m / t_env_s),
        (f"Rust SHWarp.pdf out= (depth 8, {isa} kernel) vs envmap.pdf_direction", m / t_rust_p, m / t_env_p),
        (f"Rust SHWarp.sample, new arrays (depth 8, {isa} kernel) vs envmap.sample_direction", m / t_rust_sa, m / t_env_s),
        (f"Rust SHWarp.pdf, new arrays (depth 8, {isa} kernel) vs envmap.pdf_direction", m / t_rust_pa, m / t_env_p),
        (f"sh_envmap.sample_direction (Dr.Jit, depth {ours.warp.depth}) vs envmap", m / t_our_s, m / t_env_s),
        (f"sh_envmap.pdf_direction (Dr.Jit, depth {ours.warp.depth}) vs envmap", m / t_our_p, m / t_env_p),
    ]
    return [dict(name=f"{name}, {size}, {label}", ours=o, base=b, unit="M/s", ratio=o / b) for name, o, b in rows]


def interleaved_medians(fns: dict, reps: int) -> dict:
    """Median time of each function, the functions run in turn within each repeat, so that a machine's
    slow spell costs every one of them alike."""
    for fn in fns.values():
        fn()  # warm-up (JIT compilation, caches)
    times = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
    return {k: statistics.median(v) for k, v in times.items()}


def product_rows(n: int, reps: int) -> list[dict]:
    """``method="product"`` against the faster of ``envmap`` and ``envmap mis_compensation=true``: Dr.Jit
    ``sample_direction``/``pdf_direction`` at ``n`` reference points with random normals (issue 11)."""
    import drjit as dr
    import mitsuba as mi

    import mitsuba_plugin

    mi.set_variant("llvm_ad_rgb")
    mitsuba_plugin.register()
    path = str(ROOT / "scenes" / "maps" / "studio.exr")
    emitters = {"envmap": mi.load_dict({"type": "envmap", "filename": path}),
                "envmap-mis": mi.load_dict({"type": "envmap", "filename": path, "mis_compensation": True}),
                "product": mi.load_dict({"type": "sh_envmap", "filename": path, "method": "product"})}
    rng = np.random.default_rng(1)
    u = rng.random((n, 2)).astype(np.float32)
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    sample = mi.Point2f(u[:, 0], u[:, 1])
    it = dr.zeros(mi.Interaction3f, n)
    it.n = mi.Normal3f(*normals.T.astype(np.float32))
    ds_env, _ = emitters["envmap"].sample_direction(it, sample)
    dr.eval(sample, it, ds_env)

    def sample_with(e):
        return lambda: (dr.eval(*e.sample_direction(it, sample)), dr.sync_thread())

    def pdf_with(e):
        return lambda: (dr.eval(e.pdf_direction(it, ds_env)), dr.sync_thread())

    fns = {(k, "sample"): sample_with(e) for k, e in emitters.items()}
    fns.update({(k, "pdf"): pdf_with(e) for k, e in emitters.items()})
    # The same warp through numpy (the Rust batch kernels), on the same normals and samples, into
    # preallocated outputs (issue 14).
    warp = emitters["product"].product
    u64, d64 = u.astype(np.float64), np.array(ds_env.d, dtype=np.float64).T.copy()
    out = (np.empty((n, 3)), np.empty(n))
    warp.sample(normals, u64, out=out)
    fns[("rust", "sample")] = lambda: warp.sample(normals, u64, out=out)
    fns[("rust", "pdf")] = lambda: warp.pdf(normals, d64, out=out[1])
    t = interleaved_medians(fns, reps)
    tables = warp.tables()
    size = f"{n >> 20}M" if n >= 1 << 20 else str(n)
    rows = []
    names = {
        "product": lambda op, best: f"product {op}_direction (bins {int(tables['bins'])}, cells {int(tables['cells_r'])}) vs {best}",
        "rust": lambda op, best: f"Rust ProductWarp.{op} out= ({mitsuba_plugin.kernel_isa()} kernel) vs {best}.{op}_direction",
    }
    for ours, name in names.items():
        for op in ("sample", "pdf"):
            best = min(("envmap", "envmap-mis"), key=lambda k: t[k, op])
            rows.append(dict(name=f"{name(op, best)}, {size} random normals, all threads", ours=n / t[ours, op] / 1e6,
                             base=n / t[best, op] / 1e6, unit="M/s", ratio=t[best, op] / t[ours, op]))
    return rows


#: Issue 11: a path-traced render's cost per sample at most this multiple of ``envmap``'s.
SLOPE_ALLOWANCE = 1.15


def render_slope_rows(spp: int, res: tuple[int, int], reps: int) -> list[dict]:
    """Render cost per sample of ``scenes/main.xml`` with ``path``: the slope of the time over the pixel
    count between two resolutions (a per-call overhead cancels), ``envmap`` against ``sh_envmap``, its
    product sampling (issue 11's 1.15x) and the ``sh_path`` integrator with the plain ``envmap``."""
    import drjit as dr
    import mitsuba as mi

    import mitsuba_plugin

    mi.set_variant("llvm_ad_rgb")
    mitsuba_plugin.register()
    scene_path = str(ROOT / "scenes" / "main.xml")
    sh_path = mi.load_dict({"type": "sh_path", "max_depth": 8})  # main.xml's path has max_depth 8
    setups = {"envmap": (dict(emitter="envmap"), None), "sh_envmap": (dict(emitter="sh_envmap"), None),
              "product": (dict(emitter="sh_envmap", method="product"), None),
              "sh_path": (dict(emitter="envmap"), sh_path)}
    fns = {}
    for name, (params, integrator) in setups.items():
        for r in res:
            scene = mitsuba_plugin.load_file(scene_path, spp=spp, res=r, **params)

            def run(scene=scene, integrator=integrator, seed=[0]):
                seed[0] += 1
                dr.eval(mi.render(scene, seed=seed[0], integrator=integrator))
                dr.sync_thread()
            fns[name, r] = run
    t = interleaved_medians(fns, reps)
    lo, hi = res
    per_sample = {k: (t[k, hi] - t[k, lo]) / ((hi * hi - lo * lo) * spp) * 1e9 for k in setups}
    # The ratio holds the allowance, as the update rows' do: >= 1 where a sample costs at most
    # SLOPE_ALLOWANCE times envmap's.
    return [dict(name=f"render cost per sample, scenes/main.xml, {'sh_path' if k == 'sh_path' else 'path'}, "
                      f"{spp} spp, slope {lo}^2..{hi}^2 px: {k} vs envmap (target {SLOPE_ALLOWANCE:g}x its cost)",
                 ours=per_sample[k], base=per_sample["envmap"], unit="ns",
                 ratio=SLOPE_ALLOWANCE * per_sample["envmap"] / per_sample[k])
            for k in ("sh_envmap", "product", "sh_path")]


def render_row(res: int, spp: int, reps: int) -> dict:
    import drjit as dr
    import mitsuba as mi

    import mitsuba_plugin

    mi.set_variant("llvm_ad_rgb")
    scene_path = str(ROOT / "scenes" / "main.xml")
    times = {}
    for emitter in ("envmap", "sh_envmap"):
        scene = mitsuba_plugin.load_file(scene_path, emitter=emitter, spp=spp, res=res)

        def run(seed=[0]):
            seed[0] += 1
            img = mi.render(scene, seed=seed[0])
            dr.eval(img)
            dr.sync_thread()
        times[emitter] = median_time(run, reps)
    return dict(name=f"render scenes/main.xml {res}x{res}, {spp} spp, path, llvm_ad_rgb (after warm-up)",
                ours=times["sh_envmap"], base=times["envmap"], unit="s", ratio=times["envmap"] / times["sh_envmap"])


def precompute_rows(quick: bool, reps: int) -> list[dict]:
    """Python-level precomputation: project + build from a numpy map (what the emitter does)."""
    from mitsuba_plugin import SHWarp, project_latlong
    from mitsuba_plugin.tools.maps import studio_map

    h, w, order, depth = (128, 256, 8, 6) if quick else (1024, 2048, 32, 10)
    img = studio_map(h, w)

    def run():
        SHWarp(project_latlong(img, order), depth=depth, epsilon=0.01)
    t = median_time(run, reps)
    return [dict(name=f"Python project_latlong {w}x{h} order {order} + SHWarp depth {depth} vs target 0.5 s",
                 ours=t, base=0.5, unit="s", ratio=0.5 / t)]


def large_studio_map(mi, h: int, w: int) -> tuple[np.ndarray, str]:
    """An ``h x w`` RGB map for the load benchmarks, and what it is: ../shared's studio.hdr repeated up to
    that size where it exists (a real map's structure), else the generated studio map at that size."""
    from mitsuba_plugin.tools.maps import studio_map

    studio = ROOT.parent / "shared" / "envmaps" / "studio.hdr"
    if not studio.exists():
        return studio_map(h, w), "generated studio"
    rgb = np.array(mi.Bitmap(str(studio)).convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.Float32))
    k = -(-h // rgb.shape[0])
    return np.repeat(np.repeat(rgb, k, axis=0), k, axis=1)[:h, :w], "studio.hdr upsampled"


def update_rows(reps: int, load_reps: int) -> list[dict]:
    """The cost of a ``data`` update (``mi.traverse(emitter)`` then ``params.update()``, as an optimiser's
    step does) of ``sh_envmap`` (default, and ``method="product"``) against ``envmap``'s, on the museum map
    where ``../shared`` has it (else the generated studio map); the runs interleaved, medians of ``reps``
    (21: with 5, the median moved by 25 % between runs on a busy machine), then ``load_reps`` loads of a
    2048x1024 map and their memory (issue 13)."""
    import drjit as dr
    import mitsuba as mi

    import mitsuba_plugin

    mi.set_variant("llvm_ad_rgb")
    mitsuba_plugin.register()
    shared = ROOT.parent / "shared" / "envmaps" / "museum.exr"
    path = str(shared if shared.exists() else ROOT / "scenes" / "maps" / "studio.exr")
    emitters = {"envmap": mi.load_dict({"type": "envmap", "filename": path}),
                "sh_envmap": mi.load_dict({"type": "sh_envmap", "filename": path}),
                "product": mi.load_dict({"type": "sh_envmap", "filename": path, "method": "product"})}

    def update(e):
        params = mi.traverse(e)
        key = next(k for k in params.keys() if k.endswith("data"))

        def run():
            params[key] = params[key] * 1.0001
            params.update()
            dr.eval()
            dr.sync_thread()
        return run

    t = interleaved_medians({k: update(e) for k, e in emitters.items()}, reps)
    name = Path(path).name
    rows = [dict(name=f"data update of {name}: {k} vs envmap (target 10x its time)", ours=t[k], base=t["envmap"],
                 unit="s", ratio=10 * t["envmap"] / t[k]) for k in ("sh_envmap", "product")]

    # Loading a 2048x1024 map: studio.hdr from ../shared upsampled 2x where it exists, else the generated
    # studio map at that size; envmap against default sh_envmap (issue 13's target: 3x).
    import tempfile

    from mitsuba_plugin.tools.maps import write_exr
    big, what = large_studio_map(mi, 1024, 2048)
    with tempfile.TemporaryDirectory() as tmp:
        big_path = str(Path(tmp) / "map_2048x1024.exr")
        write_exr(big_path, np.ascontiguousarray(big, dtype=np.float32))
        loads = {k: (lambda k=k: mi.load_dict({"type": k, "filename": big_path})) for k in ("envmap", "sh_envmap")}
        t = interleaved_medians(loads, load_reps)
        memory = {k: load_memory(k, big_path)[:2] for k in ("envmap", "sh_envmap")}
    rows.append(dict(name=f"load a 2048x1024 map ({what}): default sh_envmap vs envmap (target 3x its time)",
                     ours=t["sh_envmap"], base=t["envmap"], unit="s", ratio=3 * t["envmap"] / t["sh_envmap"]))
    for i, kind in enumerate(("peak", "resident after")):
        rows.append(dict(name=f"memory of that load, {kind} (MiB over the interpreter's): default sh_envmap vs "
                              "envmap (target 1.5x)", ours=memory["sh_envmap"][i], base=memory["envmap"][i],
                         unit="MiB", ratio=1.5 * memory["envmap"][i] / memory["sh_envmap"][i]))
    return rows


#: A fresh interpreter loads one emitter and reports its peak and its resident memory (after the
#: allocator has returned what was freed) over the interpreter's own, in MiB.
_LOAD_MEMORY = """
import ctypes, gc, sys
import drjit as dr, mitsuba as mi
mi.set_variant("llvm_ad_rgb")
import mitsuba_plugin
mitsuba_plugin.register()
status = lambda key: int(open("/proc/self/status").read().split(key + ":")[1].split()[0]) / 1024
import time
base = status("VmRSS")
t = time.perf_counter()
emitter = mi.load_dict({"type": sys.argv[1], "filename": sys.argv[2], **dict(a.split("=") for a in sys.argv[3:])})
dr.eval(); dr.sync_thread()
t = time.perf_counter() - t
gc.collect(); ctypes.CDLL("libc.so.6").malloc_trim(0)
print(status("VmHWM") - base, status("VmRSS") - base, t)
"""


#: A fresh interpreter loads the held-out ``metals.xml`` (five served BSDFs: the cosine and four glossy
#: lobes) under a plain ``envmap`` of the map ``sys.argv[1]`` and builds ``sh_path``'s tables for it
#: (what the first render does); prints the peak and resident MiB over the interpreter's own (scene
#: included), and the tables' time (s).
_SH_PATH_TABLES = """
import ctypes, gc, sys, time
import drjit as dr, mitsuba as mi
mi.set_variant("llvm_ad_rgb")
import mitsuba_plugin
from mitsuba_plugin.plugins.scene import load_file
mitsuba_plugin.register()
status = lambda key: int(open("/proc/self/status").read().split(key + ":")[1].split()[0]) / 1024
base = status("VmRSS")
scene = load_file("scenes/heldout/metals.xml", res=16, emitter="envmap", envmap=sys.argv[1])
integrator = mi.load_dict({"type": "sh_path"})
t = time.perf_counter()
integrator.prepare_lobes(scene)
dr.eval(); dr.sync_thread()
t = time.perf_counter() - t
gc.collect(); ctypes.CDLL("libc.so.6").malloc_trim(0)
print(status("VmHWM") - base, status("VmRSS") - base, t)
"""


def load_memory(kind: str, path: str, *props: str) -> tuple[float, float, float]:
    """Peak and resident MiB of one load in a fresh interpreter, and its time (s); ``props`` are
    ``name=value`` string properties of the emitter."""
    script, args = (_SH_PATH_TABLES, [path]) if kind == "sh_path" else (_LOAD_MEMORY, [kind, path, *props])
    out = subprocess.run([sys.executable, "-c", script, *args], cwd=ROOT, check=True, capture_output=True,
                         text=True).stdout.split()
    return float(out[-3]), float(out[-2]), float(out[-1])


def load_8k_rows(runs: int) -> list[dict]:
    """An 8192x4096 map (studio.hdr upsampled 8x where ../shared has it, else the generated studio
    map): each emitter loaded in fresh interpreters, ``runs`` times in turn, time and memory (issue 13:
    measured and stated; the targets are the 2048x1024 rows')."""
    import tempfile

    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    from mitsuba_plugin.tools.maps import write_exr
    big, _ = large_studio_map(mi, 4096, 8192)
    kinds = {"envmap": ("envmap",), "sh_envmap": ("sh_envmap",), "product": ("sh_envmap", "method=product"),
             "sh_path": ("sh_path",)}
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "map_8192x4096.exr")
        write_exr(path, np.ascontiguousarray(big, dtype=np.float32))
        del big
        runs_of = {k: [] for k in kinds}
        for _ in range(runs):
            for k, (kind, *props) in kinds.items():
                runs_of[k].append(load_memory(kind, path, *props))
    med = {k: [statistics.median(r[i] for r in v) for i in range(3)] for k, v in runs_of.items()}
    rows = []
    for k in ("sh_envmap", "product"):
        label = "default sh_envmap" if k == "sh_envmap" else 'sh_envmap method="product"'
        rows.append(dict(name=f"load an 8192x4096 map, fresh interpreter: {label} vs envmap (stated, no target)",
                         ours=med[k][2], base=med["envmap"][2], unit="s", ratio=med["envmap"][2] / med[k][2]))
        for i, kind in enumerate(("peak", "resident after")):
            rows.append(dict(name=f"memory of that load, {kind} (MiB over the interpreter's): {label} vs envmap",
                             ours=med[k][i], base=med["envmap"][i], unit="MiB", ratio=med["envmap"][i] / med[k][i]))
    # sh_path's tables are built when a render starts, from the scene's own envmap: their time against
    # the envmap's load, and the memory of scene and tables together against the envmap's load alone.
    label = "sh_path's tables, metals.xml's 5 lobes (scene loaded first)"
    rows.append(dict(name=f"{label}, for that map vs loading it with envmap (stated, no target)",
                     ours=med["sh_path"][2], base=med["envmap"][2], unit="s", ratio=med["envmap"][2] / med["sh_path"][2]))
    for i, kind in enumerate(("peak", "resident after")):
        rows.append(dict(name=f"memory of that scene and its tables, {kind} (MiB over the interpreter's) vs envmap's load",
                         ours=med["sh_path"][i], base=med["envmap"][i], unit="MiB",
                         ratio=med["envmap"][i] / med["sh_path"][i]))
    return rows


def rust_rows(quick: bool, path: Path) -> list[dict]:
    cmd = ["cargo", "bench", "-q", "--bench", "warp", "--", "--json", str(path)] + (["--quick"] if quick else [])
    subprocess.run(cmd, cwd=ROOT, check=True, stdout=sys.stderr)
    data = json.loads(path.read_text())
    rows = []
    for r in data["results"]:
        name, value, unit = r["name"], r["value"], r["unit"]
        base = ratio = None
        if name.startswith("single sample (kernel), depth 8"):
            base, ratio = 60.0, 60.0 / value
        elif name.startswith("precompute "):
            base, ratio = 0.5, 0.5 / value
        rows.append(dict(name="Rust " + name, ours=value, base=base, unit=unit, ratio=ratio))
    return rows


def isolated(kind: str, args: argparse.Namespace) -> list[dict]:
    """Runs one group in a fresh interpreter (thread counts are fixed at start-up)."""
    env = dict(os.environ)
    if kind == "sampling1":
        env["RAYON_NUM_THREADS"] = "1"
    out = subprocess.run([sys.executable, __file__, "--group", kind] + (["--quick"] if args.quick else []),
                         env=env, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes: check that the benchmarks run")
    ap.add_argument("--out", help="write the table as markdown here")
    ap.add_argument("--rust-json", default=str(ROOT / "target" / "bench_rust.json"))
    ap.add_argument("--no-rust", action="store_true", help="skip the Rust harness (cargo bench)")
    ap.add_argument("--group", help=argparse.SUPPRESS)
    args = ap.parse_args()
    q = args.quick
    n = 1 << 12 if q else 1 << 22
    reps = 2 if q else 7
    if args.group:
        rows = {
            "sampling": lambda: sampling_rows(n, reps, None),
            "sampling1": lambda: sampling_rows(n, reps, 1),
            "render": lambda: [render_row(32 if q else 256, 4 if q else 64, 2 if q else 5)],
            "product": lambda: product_rows(n, reps),
            "slope": lambda: render_slope_rows(4 if q else 32, (16, 32) if q else (128, 256), 2 if q else 5),
            "precompute": lambda: precompute_rows(q, 1 if q else 5),
            "update": lambda: update_rows(2 if q else 21, 2 if q else 3),
            "load8k": lambda: load_8k_rows(2),
        }[args.group]()
        print(json.dumps(rows))
        return 0

    rows = []
    # The 8K loads (about a minute, 3 GB files and 5 GB of memory) only in full runs.
    for group in ("sampling", "sampling1", "product", "render", "slope", "precompute", "update") + (() if q else ("load8k",)):
        print(f"[bench] {group} ...", file=sys.stderr, flush=True)
        rows += isolated(group, args)
    if not args.no_rust:
        print("[bench] Rust harness (cargo bench --bench warp) ...", file=sys.stderr, flush=True)
        rows += rust_rows(q, Path(args.rust_json))

    head = f"Machine: {machine()}. Medians over {reps} runs{' (quick mode: sizes too small to mean anything)' if q else ''}."
    lines = [head, "", "| benchmark | ours | baseline | unit | ratio (>= 1: target met) |", "|---|---:|---:|---|---:|"]
    for r in rows:
        lines.append(f"| {r['name']} | {fmt(r['ours'])} | {fmt(r['base'])} | {r['unit']} | {fmt(r['ratio'])} |")
    text = "\n".join(lines)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

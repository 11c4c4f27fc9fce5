"""A short run of the error-against-time report: its outputs, and the behaviour of unbiased methods."""

import csv
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from own_scene_support import OWN_SCENE, write_own_scene

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
METHODS = ["envmap", "envmap-mis", "robust-0.1", "offset", "uniform", "clamp", "bsdf", "auto", "default", "product",
           "sh_bsdf", "sh_path"]


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    cmd = [sys.executable, "-m", "mitsuba_plugin", "report", "--scenes", os.path.join(ROOT, "scenes", "blocky.xml"),
           "--methods", *METHODS, "--seconds", "20", "--out", str(out), "-q"]
    subprocess.run(cmd, check=True, cwd=ROOT, timeout=300)
    with open(out / "report.csv") as f:
        rows = list(csv.DictReader(f))
    with open(out / "bias.csv") as f:
        bias = {(r["estimator"], r["method"]): (float(r["bias"]), float(r["bias_stderr"])) for r in csv.DictReader(f)}
    return out, rows, bias


def test_outputs_and_columns(report):
    out, rows, _ = report
    assert os.path.isfile(out / "blocky.png") and os.path.isfile(out / "report.md")
    assert os.path.isfile(out / "blocky_nee_images.png") and os.path.isfile(out / "blocky_mis_images.png")
    assert list(rows[0].keys()) == ["scene", "estimator", "method", "spp", "seconds", "precompute_seconds",
                                    "rmse", "relmse", "bias", "bias_stderr", "relmse_ref"]
    # The reference's own share of the error: positive, one value per scene and estimator, and below
    # every rung's relMSE (the reference has far more samples than any rung).
    for est in ("nee", "mis"):
        refs = {float(r["relmse_ref"]) for r in rows if r["estimator"] == est}
        assert len(refs) == 1 and 0 < refs.pop() < min(float(r["relmse"]) for r in rows if r["estimator"] == est)
    seen = {(r["estimator"], r["method"]) for r in rows}
    # Every method under both estimators, except BSDF sampling alone under the path tracer's MIS and
    # the sh_path integrator under light sampling alone. (sh_bsdf under nee samples the BSDF alone,
    # like bsdf; under mis the path tracer adds the emitter.)
    assert seen == {(e, m) for e in ("nee", "mis") for m in METHODS} - {("mis", "bsdf"), ("nee", "sh_path")}
    md = open(out / "report.md").read()
    assert "## blocky, nee" in md and "## blocky, mis" in md and "| robust-0.1 |" in md
    assert "efficiency / better of envmap and envmap-mis" in md


def test_unbiased_methods_converge_under_nee(report):
    """Each unbiased method's error falls from the first rung to the last, and its bias pooled over all
    its renders lies within 4 standard errors (two-sided false alarm 6e-5 per method under the normal
    approximation). envmap-mis is left out: MIS compensation zeroes dim regions' PDF, which is biased
    under light sampling alone by design (it relies on BSDF sampling there)."""
    _, rows, bias = report
    for method in [m for m in METHODS if m not in ("clamp", "envmap-mis", "sh_path")]:
        mrows = sorted((r for r in rows if r["estimator"] == "nee" and r["method"] == method), key=lambda r: int(r["spp"]))
        assert len(mrows) >= 3, method
        first, last = mrows[0], mrows[-1]
        assert float(last["relmse"]) < 0.5 * float(first["relmse"]), method
        b, se = bias[("nee", method)]
        assert abs(b) < 4 * se, (method, b, se)


def test_bad_arguments_exit_cleanly():
    r = subprocess.run([sys.executable, "-m", "mitsuba_plugin", "report", "--methods", "jarosz", "--seconds", "1"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "unknown method 'jarosz'" in r.stderr
    r = subprocess.run([sys.executable, "-m", "mitsuba_plugin", "report", "--methods", "sh_path-0", "--seconds", "1"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "'sh_path-0'" in r.stderr and "positive integer" in r.stderr
    r = subprocess.run([sys.executable, "-m", "mitsuba_plugin", "report", "--seconds", "0"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--seconds" in r.stderr
    for args, needle in ((["--res", "0"], "--res: 0"), (["--variant", "foo"], "--variant: 'foo'")):
        r = subprocess.run([sys.executable, "-m", "mitsuba_plugin", "report", *args], cwd=ROOT, capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_equal_time_extrapolation_follows_the_cost_line():
    """Past a method's last rung, relMSE falls as 1/spp along its fitted cost line: a fixed overhead per
    render is not extrapolated as if it were a cost per sample."""
    from mitsuba_plugin.tools.report import cost_line, relmse_at

    # 0.05 s per render plus 1 ms per spp; relMSE 1/spp exactly.
    rows = [{"spp": n, "seconds": 0.05 + 0.001 * n, "relmse": 1.0 / n} for n in (1, 2, 4, 8, 16)]
    overhead, per_spp = cost_line(rows)
    assert overhead == pytest.approx(0.05) and per_spp == pytest.approx(0.001)
    # At 0.306 s the method would have rendered 256 spp.
    assert relmse_at(rows, 0.306) == pytest.approx(1 / 256, rel=1e-9)
    # Inside the ladder: log-log interpolation between rungs.
    assert relmse_at(rows, 0.054) == pytest.approx(1 / 4, rel=1e-9)


def test_scene_specs_take_parameters():
    """``--scenes "S.xml KEY=VALUE"``: the scene loads with those parameters, its rows are named after
    them, and its reference depends on the map it names; malformed specs fail naming the argument."""
    from mitsuba_plugin.tools.report import parse_scene, reference_inputs

    main = os.path.join(ROOT, "scenes", "main.xml")
    museum = os.path.join(ROOT, "..", "shared", "envmaps", "museum.exr")
    spec = parse_scene(f"{main} envmap={museum} max_depth=3")
    assert spec.name == "main[museum.exr,max_depth=3]" and dict(spec.params)["max_depth"] == "3"
    assert parse_scene(main).name == "main"
    if os.path.exists(museum):
        assert os.path.abspath(museum) in [os.path.abspath(p) for p in reference_inputs(spec.path, spec.params)]
    heldout = os.path.join(ROOT, "scenes", "heldout", "metals.xml")
    assert any(p.endswith(os.path.join("maps", "studio.exr")) for p in reference_inputs(heldout))
    for bad, needle in ((f"{main} envmap", "KEY=VALUE"), (f"{main} emitter=envmap", "set by the report"),
                        ("nowhere.xml", "does not exist")):
        with pytest.raises(ValueError, match=needle):
            parse_scene(bad)


def _synthetic_rungs(rel_at_1, seconds_per_spp, renders, noise, rng):
    """Rungs of 1..32 spp whose renders' relMSE scatter log-normally (``noise``) about ``rel_at_1 / spp``;
    their times are ``seconds_per_spp x spp``."""
    from mitsuba_plugin.tools.report import Rung

    out = []
    for spp in (1, 2, 4, 8, 16, 32):
        rel = rel_at_1 / spp * np.exp(noise * rng.standard_normal(renders))
        t = np.full(renders, seconds_per_spp * spp)
        out.append(Rung(spp, float(np.median(t)), 0.0, float(np.mean(rel)), 0.0, 0.0, tuple(rel), tuple(t)))
    return out


def test_efficiency_interval_is_exact_without_noise_and_covers_the_truth_with_it():
    """``efficiency_intervals``: without noise the interval is the point, the true ratio (envmap-mis
    0.8 and a method 0.5 of envmap's relMSE at the same cost: 1.6x the better baseline). With 10 %
    log-normal scatter in every render's error and 8 renders per rung, 40 experiments (fixed seeds)
    must cover the true ratio at least 32 times: the simulated coverage there is 93 % (82 % with 4
    renders, 80 % with 3: the report's own intervals are that much too narrow), and the chance of fewer
    than 32 is below 1e-3 (binomial). An interval that does not resample (lo = hi) covers it never."""
    from mitsuba_plugin.tools.report import efficiency_intervals

    rng = np.random.default_rng(7)

    def experiment(renders, noise, seed):
        data = {("s", "mis", m): _synthetic_rungs(rel, 0.01, renders, noise, rng)
                for m, rel in (("envmap", 1.0), ("envmap-mis", 0.8), ("product", 0.5))}
        return efficiency_intervals(data, replicates=200, seed=seed)

    exact = experiment(4, 0.0, 0)
    assert exact[("s", "mis", "product")] == pytest.approx((1.6, 1.6, 1.6), rel=1e-9)
    assert exact[("s", "mis", "envmap-mis")] == pytest.approx((1.0, 1.0, 1.0), rel=1e-9)
    hits, widths = 0, []
    for k in range(40):
        e, lo, hi = experiment(8, 0.1, k)[("s", "mis", "product")]
        assert lo <= e <= hi
        hits += lo <= 1.6 <= hi
        widths.append(hi / lo)
    assert hits >= 32, hits
    assert 1.05 < np.median(widths) < 2.0


def test_the_references_own_noise_is_subtracted():
    """A noisy reference adds its own variance to every method's measured relMSE, which pulls ratios
    toward 1. Synthetic images (fixed seed): a truth, a reference of 8 chunks of noise sigma_r, and
    renders of two methods of noise sigma and sigma / sqrt(2) (twice as efficient). ``reference_floor``
    estimates the reference's share, and the rungs' own errors (``errors``) recover the methods' true
    relMSE and their ratio 2 to within 3 %, where the raw relMSEs give about 1.7. (The reference's
    noise here is 1.5-6 % of a pixel, far more than a report's; its weights ``1 / (ref^2 + 0.01)`` see
    it, which the tolerances allow for.)"""
    from mitsuba_plugin.tools.report import REF_CHUNKS, errors, reference_floor

    rng = np.random.default_rng(11)
    shape = (64, 64, 3)
    truth = rng.uniform(0.5, 2.0, shape)
    sigma_r, sigma = 0.03, 0.06
    chunks = truth + sigma_r * np.sqrt(REF_CHUNKS) * rng.standard_normal((REF_CHUNKS,) + shape)
    ref, ref_var = chunks.mean(axis=0), np.var(chunks, axis=0, ddof=1) / REF_CHUNKS
    floor = reference_floor(ref, ref_var)
    weights = 1.0 / (ref**2 + 0.01)  # the relMSE's own weights (they see the reference, not the truth)
    assert floor == pytest.approx(sigma_r**2 * np.mean(weights), rel=0.05)
    own, raw = [], []
    for s in (sigma, sigma / math.sqrt(2)):
        imgs = [truth + s * rng.standard_normal(shape) for _ in range(8)]
        rung = errors(imgs, [1.0] * 8, 1, ref, 0.0, floor)
        own.append(np.mean(rung.relmses))
        raw.append(rung.relmse)
        assert own[-1] == pytest.approx(s**2 * np.mean(weights), rel=0.03)
    assert own[0] / own[1] == pytest.approx(2.0, rel=0.03)
    assert raw[0] / raw[1] < 1.8


def test_report_writes_efficiency_intervals(report):
    """``efficiency.csv`` holds every method's equal-time efficiency under the path tracer with an
    interval around it, and ``report.md`` shows the same figures."""
    out, _, _ = report
    with open(out / "efficiency.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0].keys()) == ["scene", "estimator", "method", "efficiency", "efficiency_lo", "efficiency_hi"]
    mis = {r["method"]: r for r in rows if r["estimator"] == "mis"}
    assert set(mis) == set(METHODS) - {"bsdf"}
    for r in rows:
        e, lo, hi = float(r["efficiency"]), float(r["efficiency_lo"]), float(r["efficiency_hi"])
        # (A percentile interval need not contain its point where the resamples are skewed.)
        assert 0 < lo <= hi and math.isfinite(e) and e > 0, r
    md = open(out / "report.md").read()
    e = mis["sh_path"]
    assert f"{float(e['efficiency']):.3g} ({float(e['efficiency_lo']):.3g}-{float(e['efficiency_hi']):.3g})" in md


def test_sh_path_methods_name_their_emitter_samples():
    """``sh_path`` leaves the count of emitter samples at the first vertex automatic, ``sh_path-<n>``
    sets it; both render the plain envmap."""
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    from mitsuba_plugin.tools.report import emitter_params, integrator

    assert emitter_params("sh_path") == emitter_params("sh_path-2") == {"emitter": "envmap"}
    assert integrator(mi, "mis", "sh_path").emitter_samples is None
    assert integrator(mi, "mis", "sh_path-3").emitter_samples == 3
    assert integrator(mi, "nee", "sh_path-1") is None
    for bad in ("sh_path-0", "sh_path-x", "sh_path-"):
        with pytest.raises(ValueError, match="positive integer"):
            emitter_params(bad)


def test_report_runs_on_a_scene_of_ones_own(tmp_path):
    """Any Mitsuba scene with one envmap: its emitter is swapped per method, its film scaled, the path
    tracers run at its own integrator's max_depth; a scene without an envmap is a clean error naming it."""
    scene = write_own_scene(tmp_path, "blocky")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "mitsuba_plugin", "report", "--scenes", str(scene), "--methods", "envmap", "envmap-mis",
           "product", "sh_path", "--estimators", "mis", "--seconds", "6", "--res", "32", "--out", str(out), "-q"]
    subprocess.run(cmd, check=True, cwd=tmp_path, timeout=300)
    with open(out / "efficiency.csv") as f:
        assert {r["method"] for r in csv.DictReader(f)} == {"envmap", "envmap-mis", "product", "sh_path"}
    md = open(out / "report.md").read()
    assert "## own, mis (max_depth 3)" in md and "Rust kernels" in md
    bare = tmp_path / "bare.xml"
    bare.write_text(OWN_SCENE.replace('type="envmap"', 'type="constant"'))
    r = subprocess.run(cmd[:5] + [str(bare), "--seconds", "1", "--out", str(out)], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "bare.xml has 0 emitters of type envmap" in r.stderr and "Traceback" not in r.stderr, r.stderr
    r = subprocess.run(cmd[:5] + [str(scene), "--max-depth", "0", "--out", str(out)], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "max_depth: 0" in r.stderr, r.stderr


def test_the_pictures_are_at_equal_time_and_enlarge_the_noisiest_block():
    from mitsuba_plugin.tools.report import Rung, equal_time_pictures, noisiest_block

    def rung(spp, seconds):
        return Rung(spp, seconds, 0.0, 1.0, 0.0, 0.0, (1.0,), (seconds,))

    rungs = {"envmap": [rung(s, 0.01 * s) for s in (1, 2, 4, 8)], "slow": [rung(s, 0.03 * s) for s in (1, 2, 4, 8)]}
    pictures = {"envmap": {2: "e4", 3: "e8"}, "slow": {1: "s2", 2: "s4", 3: "s8"}}
    picks = equal_time_pictures(rungs, pictures)
    # envmap's top rung takes 0.08 s; the slow method's nearest kept rung is its 2 spp (0.06 s), not 4 (0.12 s).
    assert picks["envmap"][0] == "e8" and picks["slow"][0] == "s2" and picks["slow"][1].spp == 2
    ref = np.ones((8, 8, 3))
    img = ref.copy()
    img[6, 1] = 3.0
    assert noisiest_block(img, ref) == (slice(6, 8), slice(0, 2))


def test_the_depth_of_a_scene_of_ones_own_is_its_integrators(tmp_path):
    from mitsuba_plugin.plugins.scene import integrator_max_depth
    from mitsuba_plugin.tools.report import MAX_DEPTH, SceneSpec, scene_max_depth

    with_depth = OWN_SCENE.replace("<shape", '<default name="d" value="7"/><integrator type="path">'
                                   '<integer name="max_depth" value="$d"/></integrator><shape')
    assert integrator_max_depth(with_depth) == 7 and integrator_max_depth(with_depth, {"d": 2}) == 2
    assert integrator_max_depth(OWN_SCENE) == -1  # no integrator: Mitsuba's path, no limit
    (tmp_path / "own.xml").write_text(with_depth)
    assert scene_max_depth(SceneSpec(str(tmp_path / "own.xml"), (("d", "5"),))) == 5
    assert scene_max_depth(SceneSpec(os.path.join(ROOT, "scenes", "glossy.xml"))) == MAX_DEPTH

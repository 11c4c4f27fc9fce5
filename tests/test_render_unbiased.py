"""Renders with `sh_envmap` are unbiased against Mitsuba's `envmap`.

Each comparison renders the same scene R times with independent seeds under `envmap` and under
`sh_envmap` and applies Welch's t-test to the image mean and to each of 16 pixel blocks (17 tests),
Bonferroni-corrected to a family-wise false-alarm rate of ALPHA per comparison. With the 8 unbiased
comparisons here, a correct implementation fails this file with probability at most 8 * ALPHA = 0.8 %
for a random choice of seeds; the seeds are fixed, so the outcome is reproducible. The same test must
reject `clamp` on the blocky map under light sampling alone (its bias is a few percent there), which
shows it has the power to see a biased sampler.
"""

import numpy as np
import pytest
from scipy import stats

from emitter_support import map_file, use_variant
from stats_support import ALPHA, RES, biased, block_means, welch_pvalues


@pytest.fixture(scope="module")
def maps_dir(tmp_path_factory):
    return str(tmp_path_factory.mktemp("maps"))


def scene_dict(mi, emitter: dict, integrator: dict) -> dict:
    return {
        "type": "scene",
        "integrator": integrator,
        "sensor": {
            "type": "perspective", "fov": 45,
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, 1.6, 4.0], target=[0, 0.4, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": RES, "height": RES, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent"},
        },
        "sphere": {"type": "sphere", "center": [-0.55, 0.5, 0], "radius": 0.5,
                   "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.7, 0.6, 0.5]}}},
        "glossy": {"type": "sphere", "center": [0.6, 0.45, 0.2], "radius": 0.45,
                   "bsdf": {"type": "roughconductor", "alpha": 0.25}},
        "floor": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(4).rotate([1, 0, 0], -90),
                  "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.4}}},
        "env": emitter,
    }


INTEGRATORS = {
    "nee": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
    "mis": {"type": "path", "max_depth": 4},
}


def renders(mi, emitter: dict, integrator: str, seed0: int) -> np.ndarray:
    """RENDERS renders' block means, (RENDERS, 1 + BLOCKS^2): image mean first."""
    return block_means(mi, scene_dict(mi, emitter, INTEGRATORS[integrator]), seed0)


@pytest.fixture(scope="module")
def reference(maps_dir):
    mi = use_variant("llvm_ad_rgb")
    path = map_file("blocky", maps_dir)
    return {est: renders(mi, {"type": "envmap", "filename": path}, est, seed0=0) for est in INTEGRATORS}


@pytest.mark.parametrize("estimator", list(INTEGRATORS))
@pytest.mark.parametrize("options", [
    {"method": "robust", "epsilon": 0.01},
    {"method": "robust", "epsilon": 0.1},
    {"method": "offset"},
    {"method": "uniform"},
], ids=["robust-0.01", "robust-0.1", "offset", "uniform"])
def test_unbiased_against_envmap(estimator, options, reference, maps_dir):
    mi = use_variant("llvm_ad_rgb")
    ours = renders(mi, {"type": "sh_envmap", "filename": map_file("blocky", maps_dir), **options},
                   estimator, seed0=1000)
    p = welch_pvalues(ours, reference[estimator])
    rel = ours[:, 0].mean() / reference[estimator][:, 0].mean() - 1
    print(f"{options} {estimator}: image mean off by {100 * rel:+.3f} % (p = {p[0]:.3f}), smallest block p {p[1:].min():.2e}")
    assert not biased(ours, reference[estimator])


def test_rejects_clamp_under_light_sampling(reference, maps_dir):
    mi = use_variant("llvm_ad_rgb")
    ours = renders(mi, {"type": "sh_envmap", "filename": map_file("blocky", maps_dir), "method": "clamp"},
                   "nee", seed0=2000)
    rel = ours[:, 0].mean() / reference["nee"][:, 0].mean() - 1
    print(f"clamp nee: image mean off by {100 * rel:+.3f} %")
    assert biased(ours, reference["nee"])
    assert rel < 0  # it loses light: the regions it never samples


def test_diffuse_sphere_matches_quadrature_irradiance(maps_dir):
    """A convex diffuse sphere lit directly (emitter sampling only) against rho/pi * E(n), with E the
    irradiance from Mitsuba's own radiance function integrated by a 256 x 512 product rule over the
    sphere of directions, averaged over 4 x 4 sub-pixel positions of each pixel the sphere fully covers."""
    mi = use_variant("llvm_ad_rgb")
    import drjit as dr

    path = map_file("blocky", maps_dir)
    rho = 0.6
    res = 24
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
        "sensor": {"type": "orthographic",
                   "to_world": mi.ScalarTransform4f().look_at([0, 0, 5], [0, 0, 0], [0, 1, 0]).scale([1.05, 1.05, 1]),
                   "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent"}},
        "sphere": {"type": "sphere", "radius": 1.0, "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": rho}}},
        "env": {"type": "sh_envmap", "filename": path, "epsilon": 0.05},
    })
    # Reference irradiance: Mitsuba's envmap radiance on a fine (theta, phi) grid.
    envmap = mi.load_dict({"type": "envmap", "filename": path})
    nt, nphi = 256, 512
    t = (np.arange(nt) + 0.5) * np.pi / nt
    ph = (np.arange(nphi) + 0.5) * 2 * np.pi / nphi
    tt, pp = np.meshgrid(t, ph, indexing="ij")
    w = (np.sin(tt) * (np.pi / nt) * (2 * np.pi / nphi)).ravel()
    dirs = np.stack([np.sin(pp) * np.sin(tt), np.cos(tt), -np.cos(pp) * np.sin(tt)], -1).reshape(-1, 3)
    si = dr.zeros(mi.SurfaceInteraction3f, len(dirs))
    si.wi = -mi.Vector3f(*dirs.T.astype(np.float32))
    radiance = np.array(envmap.eval(si), dtype=np.float64).reshape(3, -1).T  # (n, 3)
    # Sub-pixel camera rays -> sphere normals.
    sub = 4
    fx, fy = np.meshgrid((np.arange(res * sub) + 0.5) / (res * sub), (np.arange(res * sub) + 0.5) / (res * sub))
    sensor = scene.sensors()[0]
    rays, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(fx.ravel().astype(np.float32), fy.ravel().astype(np.float32)), mi.Point2f(0.5, 0.5))
    hit = scene.ray_intersect(rays)
    valid = np.array(hit.is_valid())
    n = np.stack([np.array(hit.n.x), np.array(hit.n.y), np.array(hit.n.z)], -1)
    covered = valid.reshape(res, sub, res, sub).all(axis=(1, 3))
    expected = np.zeros((res * sub * res * sub, 3))
    idx = np.flatnonzero(valid)
    for chunk in np.array_split(idx, max(1, len(idx) // 64)):
        cos = np.clip(n[chunk] @ dirs.T, 0, None)  # (k, ndirs)
        expected[chunk] = (cos * w) @ radiance * rho / np.pi
    expected = expected.reshape(res, sub, res, sub, 3).mean(axis=(1, 3))
    images = np.array([np.array(mi.render(scene, spp=64, seed=s), dtype=np.float64) for s in range(8)])
    # Totals over the covered pixels of each of 4 x 4 image blocks, per render: sums of many pixels are
    # close to normal even where single pixels are skewed by rare high-weight samples.
    blocks = np.repeat(np.repeat(np.arange(16).reshape(4, 4), res // 4, 0), res // 4, 1)
    per_render = np.array([[img[covered & (blocks == b)].sum() for b in range(16)] for img in images])
    keep = np.array([(covered & (blocks == b)).sum() > 0 for b in range(16)])
    per_render, ref = per_render[:, keep], np.array([expected[covered & (blocks == b)].sum() for b in range(16)])[keep]
    per_render = np.c_[per_render.sum(1), per_render]
    ref = np.r_[ref.sum(), ref]
    z = (per_render.mean(0) - ref) / (per_render.std(0, ddof=1) / np.sqrt(len(images)))
    print(f"{covered.sum()} covered pixels: rendered/expected - 1 = {per_render[:, 0].mean() / ref[0] - 1:+.2e}, "
          f"z of the total {z[0]:.2f}, largest |z| over {len(z)} sums {np.abs(z).max():.2f}")
    # Student's t with 7 degrees of freedom, Bonferroni over the sums, family-wise ALPHA.
    assert np.abs(z).max() < stats.t.isf(ALPHA / (2 * len(z)), df=len(images) - 1)

"""The ``sh_path`` integrator: unbiased against Mitsuba's ``path``, its product sampler's directions
follow its PDF, and what it cannot serve falls back to ``path``.

Render comparisons use the project's z-test (``stats_support``: Welch's t-test on the image mean and
16 blocks, Bonferroni-corrected to a family-wise false-alarm rate ALPHA = 1e-3 per comparison). With
the 18 unbiased comparisons below (9 scenes, 2 other variants, one with emitters hidden, one loaded
from XML with ``sh_envmap``, max_depth 1 and 2, and 3 scenes with another count of emitter samples at
the first vertex) a correct integrator fails with probability at most 1.8 %; the seeds are fixed.
The same test rejects a variant whose MIS weights use a wrong light PDF (twice the true one, for BSDF
samples that escape), with one and with two emitter samples at the first vertex and on two scenes,
which shows that it can see a bias of that kind.

The chi-square tests draw 10^6 directions from the product sampler at fixed shading points (several
BSDFs, roughnesses, grazing ``wi``) and compare their histogram with the integral of its PDF
(``mi.chi2.ChiSquareTest``, significance 1e-3 per test: a false alarm in 4 tests has probability at most 0.4 %).
"""

import numpy as np
import pytest

from emitter_support import map_file, use_variant
from stats_support import ALPHA, RES, biased, block_means


@pytest.fixture(scope="module")
def maps_dir(tmp_path_factory):
    return str(tmp_path_factory.mktemp("maps"))


def sensor(mi):
    return {"type": "perspective", "fov": 45,
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, 1.6, 4.0], target=[0, 0.4, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": RES, "height": RES, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent"}}


def floor(mi, bsdf=None):
    return {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(4).rotate([1, 0, 0], -90),
            "bsdf": bsdf or {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.4}}}


def scene(mi, kind: str, integrator: dict, env_path: str) -> dict:
    """Test scenes: ``glossy`` (rough conductors, a rough plastic, a principled, two-sided too), ``diffuse``,
    ``textured`` (a bitmap roughness, served with its mean, and a bump-mapped plastic), ``coated`` (smooth
    plastics, a blend of diffuse and rough conductor, a mask over a rough plastic), ``generic`` (BSDFs
    of unknown lobe: a rough dielectric, a procedural roughness, two different sides, a thin principled),
    ``dielectric`` (a glass sphere: not served), ``area`` (an area light and no environment) and
    ``mixed`` (the environment and an area light: emitter selection), ``weighted`` (the same with
    the emitters' ``sampling_weight`` 3 and 0.5: selection by weight)."""
    env = {"type": "envmap", "filename": env_path, "to_world": mi.ScalarTransform4f().rotate([0, 1, 0], 30)}
    s = {"type": "scene", "integrator": integrator, "sensor": sensor(mi)}
    if kind == "glossy":
        s |= {"a": {"type": "sphere", "center": [-0.6, 0.5, 0], "radius": 0.5,
                    "bsdf": {"type": "roughconductor", "alpha": 0.08}},
              "b": {"type": "sphere", "center": [0.6, 0.45, 0.2], "radius": 0.45,
                    "bsdf": {"type": "roughplastic", "alpha": 0.2,
                             "diffuse_reflectance": {"type": "rgb", "value": [0.3, 0.5, 0.6]}}},
              "c": {"type": "sphere", "center": [0.0, 0.3, 1.0], "radius": 0.3,
                    "bsdf": {"type": "principled", "roughness": 0.4, "metallic": 0.5,
                             "base_color": {"type": "rgb", "value": [0.8, 0.4, 0.2]}}},
              "floor": floor(mi, {"type": "twosided", "bsdf": {"type": "roughconductor", "alpha": 0.3}}),
              "env": env}
    elif kind == "diffuse":
        s |= {"a": {"type": "sphere", "center": [0, 0.5, 0], "radius": 0.5,
                    "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.7, 0.6, 0.5]}}},
              "floor": floor(mi), "env": env}
    elif kind == "textured":
        rough = np.full((8, 16, 1), 0.05, dtype=np.float32)
        rough[:, 8:] = 0.4  # two roughnesses on one sphere: the lobe takes their mean
        bumps = (np.indices((16, 32)).sum(0) % 2).astype(np.float32)[..., None]
        s |= {"a": {"type": "sphere", "center": [0, 0.5, 0], "radius": 0.5,
                    "bsdf": {"type": "roughconductor",
                             "alpha": {"type": "bitmap", "bitmap": mi.Bitmap(rough), "raw": True}}},
              "b": {"type": "sphere", "center": [1.0, 0.35, 0.4], "radius": 0.35,
                    "bsdf": {"type": "bumpmap", "scale": 0.5,
                             "arbitrary": {"type": "bitmap", "bitmap": mi.Bitmap(bumps), "raw": True},
                             "bsdf": {"type": "roughplastic", "alpha": 0.2}}},
              "floor": floor(mi), "env": env}
    elif kind == "coated":
        s |= {"a": {"type": "sphere", "center": [-0.6, 0.4, 0.2], "radius": 0.4,
                    "bsdf": {"type": "plastic", "diffuse_reflectance": {"type": "rgb", "value": [0.2, 0.5, 0.4]}}},
              "b": {"type": "sphere", "center": [0.6, 0.45, 0.0], "radius": 0.45,
                    "bsdf": {"type": "blendbsdf", "weight": 0.6, "a": {"type": "diffuse"},
                             "b": {"type": "roughconductor", "alpha": 0.15}}},
              "c": {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate([0, 0.5, -0.8]).scale(0.6),
                    "bsdf": {"type": "mask", "opacity": {"type": "checkerboard",
                                                         "to_uv": mi.ScalarTransform4f().scale([4, 4, 1])},
                             "bsdf": {"type": "twosided", "bsdf": {"type": "roughplastic", "alpha": 0.3}}}},
              "floor": floor(mi, {"type": "plastic"}), "env": env}
    elif kind == "generic":
        s |= {"a": {"type": "sphere", "center": [-0.6, 0.45, 0.1], "radius": 0.45,
                    "bsdf": {"type": "roughdielectric", "alpha": 0.2}},
              "b": {"type": "sphere", "center": [0.6, 0.45, 0.0], "radius": 0.45,
                    "bsdf": {"type": "roughconductor", "alpha": {"type": "checkerboard",
                                                                  "color0": 0.05, "color1": 0.3}}},
              "c": {"type": "sphere", "center": [0.0, 0.3, 0.9], "radius": 0.3,
                    "bsdf": {"type": "twosided", "a": {"type": "diffuse"}, "b": {"type": "roughplastic"}}},
              "d": {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate([0, 0.6, -0.9]).scale(0.5),
                    "bsdf": {"type": "principledthin", "roughness": 0.4, "spec_trans": 0.5, "diff_trans": 0.5}},
              "floor": floor(mi), "env": env}
    elif kind == "dielectric":
        s |= {"a": {"type": "sphere", "center": [0, 0.5, 0], "radius": 0.5, "bsdf": {"type": "dielectric"}},
              "floor": floor(mi), "env": env}
    elif kind in ("area", "mixed", "weighted"):
        s |= {"a": {"type": "sphere", "center": [0, 0.5, 0], "radius": 0.5,
                    "bsdf": {"type": "roughconductor", "alpha": 0.2}},
              "floor": floor(mi),
              "light": {"type": "rectangle", "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 4.0}},
                        "to_world": mi.ScalarTransform4f().translate([1.0, 2.0, 0.5]).rotate([1, 0, 0], 90).scale(0.4)}}
        if kind in ("mixed", "weighted"):
            s["env"] = env
        if kind == "weighted":  # emitters chosen by sampling weights, not uniformly
            s["env"] = dict(env, sampling_weight=3.0)
            s["light"]["emitter"]["sampling_weight"] = 0.5
    return s


KINDS = ["glossy", "diffuse", "textured", "coated", "generic", "dielectric", "area", "mixed", "weighted"]


@pytest.fixture(scope="module")
def references(maps_dir):
    mi = use_variant("llvm_ad_rgb")
    env = map_file("blocky", maps_dir)
    return {k: block_means(mi, scene(mi, k, {"type": "path", "max_depth": 4}, env), seed0=0) for k in KINDS}


def sh_path_means(mi, kind, env, seed0, patch=None, **props):
    import mitsuba_plugin

    mitsuba_plugin.register()
    loaded = mi.load_dict(scene(mi, kind, {"type": "sh_path", "max_depth": 4, **props}, env))
    if patch is not None:
        patch(loaded.integrator())
    return block_means(mi, loaded, seed0=seed0)


@pytest.mark.parametrize("kind", KINDS)
def test_unbiased_against_path(kind, references, maps_dir):
    mi = use_variant("llvm_ad_rgb")
    ours = sh_path_means(mi, kind, map_file("blocky", maps_dir), seed0=1000)
    rel = ours[:, 0].mean() / references[kind][:, 0].mean() - 1
    print(f"{kind}: image mean off by {100 * rel:+.3f} %")
    assert not biased(ours, references[kind])


@pytest.mark.parametrize("kind, samples", [("glossy", 1), ("mixed", 1), ("area", 2)])
def test_unbiased_with_other_emitter_samples(kind, samples, references, maps_dir):
    """The default takes two emitter samples at the first vertex under this map (it has no sun) and
    one where nothing is served (``area``): the other count, given."""
    mi = use_variant("llvm_ad_rgb")
    ours = sh_path_means(mi, kind, map_file("blocky", maps_dir), seed0=4000, emitter_samples=samples)
    assert not biased(ours, references[kind])


@pytest.mark.parametrize("variant", ["llvm_ad_mono", "llvm_ad_spectral"])
def test_unbiased_in_other_variants(variant, maps_dir):
    mi = use_variant(variant)
    env = map_file("blocky", maps_dir)
    ref = block_means(mi, scene(mi, "glossy", {"type": "path", "max_depth": 4}, env), seed0=0)
    ours = sh_path_means(mi, "glossy", env, seed0=1000)
    assert not biased(ours, ref)


def test_unbiased_with_emitters_hidden(maps_dir):
    mi = use_variant("llvm_ad_rgb")
    env = map_file("blocky", maps_dir)
    ref = block_means(mi, scene(mi, "glossy", {"type": "path", "max_depth": 3, "hide_emitters": True}, env), seed0=0)
    ours = sh_path_means(mi, "glossy", env, seed0=1000, max_depth=3, hide_emitters=True)
    assert not biased(ours, ref)
    # And hiding matters here: the environment fills part of the view (4 % of the image's mean).
    assert ours[:, 0].mean() < 0.98 * block_means(mi, scene(mi, "glossy", {"type": "path", "max_depth": 3}, env),
                                                 seed0=0, renders=2)[:, 0].mean()


def test_loads_from_xml_with_sh_envmap(references, maps_dir, tmp_path):
    """Plain ``mi.load_file`` of an XML scene that names ``sh_path`` (after ``register()``), with this
    project's ``sh_envmap`` as the environment: the same image as ``path`` with ``envmap``."""
    mi = use_variant("llvm_ad_rgb")
    import mitsuba_plugin

    mitsuba_plugin.register()
    env = map_file("blocky", maps_dir)
    xml = tmp_path / "scene.xml"
    xml.write_text(f"""<scene version="3.0.0">
    <integrator type="sh_path"><integer name="max_depth" value="4"/></integrator>
    <sensor type="perspective"><float name="fov" value="45"/>
        <transform name="to_world"><lookat origin="0, 1.6, 4" target="0, 0.4, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm"><integer name="width" value="{RES}"/><integer name="height" value="{RES}"/>
            <rfilter type="box"/></film>
        <sampler type="independent"/></sensor>
    <emitter type="sh_envmap"><string name="filename" value="{env}"/>
        <transform name="to_world"><rotate y="1" angle="30"/></transform></emitter>
    <shape type="sphere"><point name="center" x="0" y="0.5" z="0"/><float name="radius" value="0.5"/>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.7, 0.6, 0.5"/></bsdf></shape>
    <shape type="rectangle"><transform name="to_world"><rotate x="1" angle="-90"/><scale value="4"/></transform>
        <bsdf type="diffuse"><rgb name="reflectance" value="0.4"/></bsdf></shape>
</scene>""")
    loaded = mi.load_file(str(xml))
    assert "tables not built yet" in str(loaded.integrator())  # they are built when a render starts
    ours = block_means(mi, loaded, seed0=3000)
    assert "2 BSDFs served (0 with a generic lobe), 0 without a smooth part" in str(loaded.integrator())
    assert not biased(ours, references["diffuse"])


def test_tables_follow_a_data_update(maps_dir):
    """A ``params.update()`` of the map's data rebuilds the tables at the next render; a render with
    nothing changed reuses them."""
    mi = use_variant("llvm_ad_rgb")
    import mitsuba_plugin

    mitsuba_plugin.register()
    loaded = mi.load_dict(scene(mi, "diffuse", {"type": "sh_path", "max_depth": 3}, map_file("blocky", maps_dir)))
    integ = loaded.integrator()
    mi.render(loaded, spp=4)
    first = integ._lobes
    mi.render(loaded, spp=4, seed=1)
    assert integ._lobes is first
    params = mi.traverse(loaded)
    key = next(k for k in params.keys() if k.endswith("data"))
    data = np.array(params[key])
    data[: data.shape[0] // 2] = 0.0  # the upper half black
    params[key] = mi.TensorXf(data)
    params.update()
    mi.render(loaded, spp=4, seed=2)
    assert integ._lobes is not first
    # One integrator rendering two scenes in turn keeps both scenes' tables.
    other = mi.load_dict(scene(mi, "glossy", {"type": "path"}, map_file("blocky", maps_dir)))
    second = integ._lobes
    mi.render(other, integrator=integ, spp=4)
    mi.render(loaded, integrator=integ, spp=4, seed=3)
    assert integ._lobes is second and len(integ._cache) == 2


@pytest.mark.parametrize("kind, samples", [("glossy", 1), ("glossy", 2), ("coated", 2), ("generic", 2)])
def test_rejects_wrong_mis_weights(kind, samples, references, maps_dir):
    """The light PDF of a BSDF sample that escapes taken twice too large: its MIS weights no longer
    sum to one with the light samples', and light is lost (also where the lobes are smooth plastics',
    a blend's and a mask's, and generic ones)."""
    mi = use_variant("llvm_ad_rgb")
    from mitsuba_plugin.plugins.sh_path import mixture_pdf

    def wrong(integrator):
        integrator._mixture_pdf = lambda *a: 2.0 * mixture_pdf(*a)

    ours = sh_path_means(mi, kind, map_file("blocky", maps_dir), seed0=2000, patch=wrong,
                         emitter_samples=samples)
    rel = ours[:, 0].mean() / references[kind][:, 0].mean() - 1
    print(f"wrong MIS weights: image mean off by {100 * rel:+.3f} %")
    assert biased(ours, references[kind])
    assert rel < 0


@pytest.mark.parametrize("max_depth", [0, 1, 2])
def test_short_paths_are_paths(max_depth, maps_dir):
    """max_depth 0 renders nothing, 1 the emitters seen directly, 2 direct light: as path."""
    mi = use_variant("llvm_ad_rgb")
    env = map_file("blocky", maps_dir)
    ref = block_means(mi, scene(mi, "mixed", {"type": "path", "max_depth": max_depth}, env), seed0=0, renders=6)
    ours = sh_path_means(mi, "mixed", env, seed0=500, max_depth=max_depth)[:6]
    if max_depth == 0:
        assert (ours == 0).all() and (ref == 0).all()
    else:
        assert not biased(ours, ref)


def test_lobes_of_the_bsdfs():
    mi = use_variant("llvm_ad_rgb")
    from mitsuba_plugin.plugins.lobes import GLOSSY_SHARE_CONDUCTOR, GLOSSY_SHARE_PLASTIC, Lobe, lobe_of, sharpness_of

    def lobe(d):
        return lobe_of(mi.load_dict(d))

    assert lobe({"type": "diffuse"}) == Lobe(0.0, None)
    assert lobe({"type": "twosided", "bsdf": {"type": "diffuse"}}) == Lobe(0.0, None)
    assert lobe({"type": "roughconductor", "alpha": 0.1}) == Lobe(GLOSSY_SHARE_CONDUCTOR, sharpness_of(0.1))
    assert lobe({"type": "roughconductor", "alpha_u": 0.1, "alpha_v": 0.3}) == Lobe(GLOSSY_SHARE_CONDUCTOR, sharpness_of(0.2))
    assert lobe({"type": "roughplastic", "alpha": 0.3}) == Lobe(GLOSSY_SHARE_PLASTIC, sharpness_of(0.3))
    assert lobe({"type": "twosided", "bsdf": {"type": "roughconductor", "alpha": 0.3}}).sharpness == sharpness_of(0.3)
    bump = {"type": "bitmap", "bitmap": mi.Bitmap(np.full((4, 4, 1), 0.5, dtype=np.float32)), "raw": True}
    assert lobe({"type": "bumpmap", "arbitrary": bump, "bsdf": {"type": "roughconductor", "alpha": 0.3}}) == \
        Lobe(GLOSSY_SHARE_CONDUCTOR, sharpness_of(0.3))
    assert lobe({"type": "normalmap", "normalmap": bump, "bsdf": {"type": "diffuse"}}) == Lobe(0.0, None)
    assert lobe({"type": "bumpmap", "arbitrary": bump,
                 "bsdf": {"type": "twosided", "bsdf": {"type": "roughplastic", "alpha": 0.3}}}) == \
        Lobe(GLOSSY_SHARE_PLASTIC, sharpness_of(0.3))
    assert lobe({"type": "twosided", "bsdf": {"type": "principled", "roughness": 0.5}}).sharpness == sharpness_of(0.25)
    assert lobe({"type": "bumpmap", "arbitrary": bump, "bsdf": {"type": "dielectric"}}) is None
    # A bitmap roughness is served with its mean.
    rough = np.full((4, 8, 1), 0.1, dtype=np.float32)
    rough[:2] = 0.3
    textured = lobe({"type": "roughconductor", "alpha": {"type": "bitmap", "bitmap": mi.Bitmap(rough), "raw": True}})
    assert textured.sharpness == sharpness_of(0.2)
    p = lobe({"type": "principled", "roughness": 0.5, "metallic": 0.5})
    assert p.sharpness == sharpness_of(0.25)
    assert p.glossy == pytest.approx(0.5 * (GLOSSY_SHARE_PLASTIC + GLOSSY_SHARE_CONDUCTOR))
    # A smooth plastic's diffuse base, a blend of two served BSDFs, a mask's nested BSDF.
    assert lobe({"type": "plastic"}) == Lobe(0.0, None)
    assert lobe({"type": "twosided", "bsdf": {"type": "plastic"}}) == Lobe(0.0, None)
    blend = lobe({"type": "blendbsdf", "weight": 0.25, "a": {"type": "diffuse"},
                  "b": {"type": "roughconductor", "alpha": 0.2}})
    assert blend == Lobe(pytest.approx(0.25 * GLOSSY_SHARE_CONDUCTOR), sharpness_of(0.2))
    # The sharpness of the part with the larger glossy share; a procedural weight counts as even.
    blend = lobe({"type": "blendbsdf", "weight": {"type": "checkerboard"},
                  "a": {"type": "roughplastic", "alpha": 0.05}, "b": {"type": "roughconductor", "alpha": 0.3}})
    assert blend == Lobe(pytest.approx(0.5 * (GLOSSY_SHARE_PLASTIC + GLOSSY_SHARE_CONDUCTOR)), sharpness_of(0.3))
    assert lobe({"type": "blendbsdf", "weight": 0.5, "a": {"type": "diffuse"}, "b": {"type": "plastic"}}) == Lobe(0.0, None)
    assert lobe({"type": "twosided", "bsdf": {"type": "blendbsdf", "weight": 0.5, "a": {"type": "diffuse"},
                                              "b": {"type": "roughplastic", "alpha": 0.3}}}) == \
        Lobe(pytest.approx(0.5 * GLOSSY_SHARE_PLASTIC), sharpness_of(0.3))
    assert lobe({"type": "mask", "opacity": {"type": "checkerboard"},
                 "bsdf": {"type": "twosided", "bsdf": {"type": "roughplastic", "alpha": 0.3}}}) == \
        Lobe(GLOSSY_SHARE_PLASTIC, sharpness_of(0.3))
    # Adapters nested in twosided pass their nested BSDF's lobe on.
    assert lobe({"type": "twosided", "bsdf": {"type": "bumpmap", "arbitrary": bump,
                                              "bsdf": {"type": "roughconductor", "alpha": 0.3}}}) == \
        Lobe(GLOSSY_SHARE_CONDUCTOR, sharpness_of(0.3))
    assert lobe({"type": "twosided", "bsdf": {"type": "normalmap", "normalmap": bump, "bsdf": {"type": "plastic"}}}) == \
        Lobe(0.0, None)
    for unserved in ({"type": "dielectric"}, {"type": "conductor"}, {"type": "null"}, {"type": "roughdielectric"},
                     {"type": "blendbsdf", "weight": 0.5, "a": {"type": "conductor"}, "b": {"type": "diffuse"}},
                     {"type": "twosided", "a": {"type": "diffuse"}, "b": {"type": "plastic"}},
                     {"type": "roughconductor", "alpha": {"type": "checkerboard"}},
                     {"type": "principled", "roughness": {"type": "checkerboard"}}):
        assert lobe(unserved) is None, unserved
    assert sharpness_of(0.1) == 64.0 and sharpness_of(10.0) == 1.0 and sharpness_of(1e-3) == 4096.0


def test_vertices_find_their_lobe_by_bsdf_id(maps_dir):
    """A vertex's lobe comes from one read of the scene's table by the BSDF's registry id: served
    BSDFs get their share and table, BSDFs of unknown lobe a generic one (the cosine where they only
    reflect, the map alone where they transmit), those without a smooth part (and no BSDF) none."""
    mi = use_variant("llvm_ad_rgb")
    import drjit as dr

    from mitsuba_plugin.plugins.lobes import GLOSSY_SHARE_CONDUCTOR, GLOSSY_SHARE_PLASTIC, SceneLobes
    from mitsuba_plugin.plugins.sh_path import integrator_class

    bsdfs = [{"type": "diffuse"}, {"type": "roughconductor", "alpha": 0.2}, {"type": "dielectric"},
             {"type": "roughplastic", "alpha": 0.05}, {"type": "roughconductor", "alpha": 0.05},
             {"type": "roughconductor", "alpha": {"type": "checkerboard"}}, {"type": "roughdielectric"}]
    s = mi.load_dict({"type": "scene", **{f"s{k}": {"type": "sphere", "center": [3 * k, 0, 0], "bsdf": b}
                                          for k, b in enumerate(bsdfs)},
                      "env": {"type": "envmap", "filename": map_file("blocky", maps_dir)}})
    lobes = SceneLobes(s, bins=3, cells=8, epsilon=1e-3, compensation=0.2)
    shapes = sorted(s.shapes(), key=lambda sh: float(sh.bbox().center().x))
    ptrs = dr.zeros(mi.BSDFPtr, len(shapes) + 1)
    for k, sh in enumerate(shapes):
        dr.scatter(ptrs, mi.BSDFPtr(sh.bsdf()), k)
    served, glossy, offset, map_only = integrator_class()._served(lobes, ptrs)
    assert list(np.array(served)) == [True, True, False, True, True, True, True, False]  # the last: no BSDF
    np.testing.assert_allclose(np.array(glossy)[[0, 1, 3, 4, 5, 6]], [0, GLOSSY_SHARE_CONDUCTOR, GLOSSY_SHARE_PLASTIC,
                                                                      GLOSSY_SHARE_CONDUCTOR, 0, 0])
    o = np.array(offset)
    assert o[0] == 0 and o[1] > 0 and o[3] == o[4] > 0 and o[1] != o[4]  # alpha 0.05 shares one table
    assert o[5] == 0 and list(np.array(map_only)) == [False] * 6 + [True, False]
    assert lobes.generic == 2 and lobes.unserved == [shapes[2].bsdf()] and not lobes.needs_fallback


def test_near_mirrors_share_the_sharpest_table_the_bins_resolve(maps_dir):
    """Glossy lobes sharper than ``resolvable_sharpness`` (512 at 9 bins per face, growing as the bins'
    square) share its table: near-mirrors cost no tables of their own."""
    mi = use_variant("llvm_ad_rgb")
    from mitsuba_plugin.plugins.lobes import SceneLobes, resolvable_sharpness, sharpness_of

    assert [resolvable_sharpness(b) for b in (3, 9, 16, 32)] == [64.0, 512.0, 2048.0, 4096.0]
    assert sharpness_of(0.01) == 4096.0 and sharpness_of(0.02) == 1024.0  # what the BSDFs ask for
    s = mi.load_dict({"type": "scene", **{f"s{k}": {"type": "sphere", "center": [3 * k, 0, 0],
                                                    "bsdf": {"type": "roughconductor", "alpha": a}}
                                          for k, a in enumerate((0.01, 0.02, 0.04, 0.2))},
                      "env": {"type": "envmap", "filename": map_file("blocky", maps_dir)}})
    assert SceneLobes(s, bins=9, cells=8, epsilon=1e-3, compensation=0.5).sharpnesses == [16.0, 256.0, 512.0]
    assert SceneLobes(s, bins=32, cells=8, epsilon=1e-3, compensation=0.5).sharpnesses == [16.0, 256.0, 1024.0, 4096.0]


def test_instances_keep_the_scenes_emitter_sampling(maps_dir):
    """An instance's BSDFs are out of Python's sight: their vertices take the scene's own emitter
    sampling, so that code stays in the kernel."""
    mi = use_variant("llvm_ad_rgb")
    from mitsuba_plugin.plugins.lobes import SceneLobes

    env = {"type": "envmap", "filename": map_file("blocky", maps_dir)}
    group = {"type": "shapegroup", "a": {"type": "sphere", "bsdf": {"type": "roughplastic"}}}
    plain = mi.load_dict({"type": "scene", "a": {"type": "sphere"}, "env": env})
    instanced = mi.load_dict({"type": "scene", "g": group, "i": {"type": "instance", "shapegroup": {"type": "ref", "id": "g"}},
                              "a": {"type": "sphere", "center": [3, 0, 0]}, "env": env})
    assert not SceneLobes(plain, bins=3, cells=8, epsilon=1e-3, compensation=0.2).needs_fallback
    assert SceneLobes(instanced, bins=3, cells=8, epsilon=1e-3, compensation=0.2).needs_fallback


def test_scalar_variants_get_a_clear_error():
    mi = use_variant("scalar_rgb")
    import mitsuba_plugin

    mitsuba_plugin.register()
    with pytest.raises(Exception, match="sh_path: the variant 'scalar_rgb' is not a JIT variant"):
        mi.load_dict({"type": "sh_path"})


def test_polarized_variants_get_a_clear_error():
    mi = use_variant("llvm_ad_mono_polarized")
    with pytest.raises(Exception, match="sh_path: the variant 'llvm_ad_mono_polarized' is polarized"):
        mi.load_dict({"type": "sh_path"})


def test_a_map_with_a_non_finite_texel_is_a_clear_error():
    """Mitsuba's path renders inf or NaN pixels from such a map; sh_path, which tabulates the map,
    names the emitter and the texel instead."""
    mi = use_variant("llvm_ad_rgb")
    import mitsuba_plugin

    mitsuba_plugin.register()
    data = np.full((16, 32, 3), 0.5, dtype=np.float32)
    data[5, 7, 1] = np.inf
    s = scene(mi, "diffuse", {"type": "sh_path"}, map_file("blocky", "/tmp"))
    s["env"] = {"type": "envmap", "bitmap": mi.Bitmap(data), "id": "sky"}
    with pytest.raises(Exception) as e:
        mi.render(mi.load_dict(s), spp=1)
    message = f"{e.value} {e.value.__cause__}"
    assert "sh_path: the environment map 'sky'" in message and "(5, 7)" in message, message


def test_bad_properties_name_themselves():
    mi = use_variant("llvm_ad_rgb")
    import mitsuba_plugin

    mitsuba_plugin.register()
    for props, name in (({"max_depth": -2}, "max_depth"), ({"rr_depth": 0}, "rr_depth"),
                        ({"product_bins": 0}, "bins"), ({"epsilon": 2.0}, "epsilon")):
        with pytest.raises(Exception, match=name):
            integ = mi.load_dict({"type": "sh_path", **props})
            integ.prepare_lobes(mi.load_dict(scene(mi, "diffuse", {"type": "path"}, map_file("blocky", "/tmp"))))


# -- the product sampler at fixed shading points ---------------------------------------------------

def shading_point(mi, lobes, normal, wi_local, n):
    import drjit as dr

    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.sh_frame = mi.Frame3f(mi.Vector3f(*(float(v) for v in normal)))
    si.n = si.sh_frame.n
    si.wi = mi.Vector3f(*(float(v) for v in wi_local))
    return si


@pytest.mark.parametrize("bsdf, normal, wi_deg", [
    ({"type": "diffuse"}, [0, 1, 0], 30),
    ({"type": "roughconductor", "alpha": 0.05}, [0, 1, 0], 20),
    ({"type": "roughconductor", "alpha": 0.3}, [0.6, 0.0, 0.8], 85),  # grazing wi
    ({"type": "roughplastic", "alpha": 0.15}, [0, 0, -1], 60),
], ids=["diffuse", "conductor-0.05", "conductor-0.3-grazing", "plastic-0.15"])
def test_product_sampler_chi2_and_exact_pdf(bsdf, normal, wi_deg, maps_dir, monkeypatch, tmp_path):
    mi = use_variant("llvm_ad_rgb")
    monkeypatch.chdir(tmp_path)  # ChiSquareTest writes chi2_data.py on failure
    import drjit as dr

    from mitsuba_plugin.plugins.lobes import SceneLobes
    from mitsuba_plugin.plugins.sh_path import lobe_bins, mixture_pdf, sample_lobe

    s = mi.load_dict({"type": "scene", "a": {"type": "sphere", "bsdf": bsdf},
                      "env": {"type": "envmap", "filename": map_file("blocky", maps_dir),
                              "to_world": mi.ScalarTransform4f().rotate([0, 1, 0], 30)}})
    lobes = SceneLobes(s, bins=9, cells=32, epsilon=1e-4, compensation=0.2)
    (_, glossy, offset), = lobes.served
    t = np.radians(wi_deg)
    wi = [np.sin(t) * 0.6, np.sin(t) * 0.8, np.cos(t)]

    def sample(u):
        si = shading_point(mi, lobes, normal, wi, dr.width(u))
        bins = lobe_bins(lobes, si, mi.UInt32(offset))
        d, _ = sample_lobe(lobes, bins, mi.Float(glossy), u.x, mi.Point2f(u.y, u.z), mi.Bool(True))
        return d

    def pdf(d):
        si = shading_point(mi, lobes, normal, wi, dr.width(d))
        return mixture_pdf(lobes, lobe_bins(lobes, si, mi.UInt32(offset)), mi.Float(glossy), lobes.to_local @ d,
                           mi.Bool(True))

    test = mi.chi2.ChiSquareTest(domain=mi.chi2.SphericalDomain(), sample_func=sample, pdf_func=pdf,
                                 sample_dim=3, sample_count=1_000_000, res=101, ires=32)
    assert test.run(significance_level=1e-3), test.messages

    # The PDF that comes with a sample is the PDF of its direction, exactly.
    rng = np.random.default_rng(3)
    u = mi.Point3f(*rng.random((3, 100_000)).astype(np.float32))
    si = shading_point(mi, lobes, normal, wi, 100_000)
    bins = lobe_bins(lobes, si, mi.UInt32(offset))
    d, p = sample_lobe(lobes, bins, mi.Float(glossy), u.x, mi.Point2f(u.y, u.z), mi.Bool(True))
    again = mixture_pdf(lobes, bins, mi.Float(glossy), lobes.to_local @ d, mi.Bool(True))
    assert np.array_equal(np.array(p), np.array(again))
    assert (np.array(p) > 0).all()


def test_product_sampler_rejects_a_wrong_density(maps_dir, monkeypatch, tmp_path):
    """The chi-square above has the power to see a sampler whose density is not its PDF: the
    directions of one roughness against the PDF of another."""
    mi = use_variant("llvm_ad_rgb")
    monkeypatch.chdir(tmp_path)  # this test's chi-square fails on purpose, and a failure writes chi2_data.py
    import drjit as dr

    from mitsuba_plugin.plugins.lobes import SceneLobes
    from mitsuba_plugin.plugins.sh_path import lobe_bins, mixture_pdf, sample_lobe

    s = mi.load_dict({"type": "scene",
                      "a": {"type": "sphere", "bsdf": {"type": "roughconductor", "alpha": 0.05}},
                      "b": {"type": "sphere", "bsdf": {"type": "roughconductor", "alpha": 0.2}},
                      "env": {"type": "envmap", "filename": map_file("blocky", maps_dir)}})
    lobes = SceneLobes(s, bins=9, cells=32, epsilon=1e-4, compensation=0.2)
    (_, g, off_a), (_, _, off_b) = lobes.served
    wi = [0.3, 0.4, np.sqrt(0.75)]

    def sample(u):
        si = shading_point(mi, lobes, [0, 1, 0], wi, dr.width(u))
        bins = lobe_bins(lobes, si, mi.UInt32(off_a))
        return sample_lobe(lobes, bins, mi.Float(g), u.x, mi.Point2f(u.y, u.z), mi.Bool(True))[0]

    def pdf(d):
        si = shading_point(mi, lobes, [0, 1, 0], wi, dr.width(d))
        return mixture_pdf(lobes, lobe_bins(lobes, si, mi.UInt32(off_b)), mi.Float(g), lobes.to_local @ d,
                           mi.Bool(True))

    test = mi.chi2.ChiSquareTest(domain=mi.chi2.SphericalDomain(), sample_func=sample, pdf_func=pdf,
                                 sample_dim=3, sample_count=1_000_000, res=101, ires=32)
    assert not test.run(significance_level=1e-3)


def test_emitter_samples_follow_the_map(maps_dir):
    """Two emitter samples at the first vertex under a map without a sun, one under a sun and where
    nothing is served; a given count wins; a bad count is an error naming it."""
    mi = use_variant("llvm_ad_rgb")
    import mitsuba_plugin
    from mitsuba_plugin.plugins.lobes import SUN_POWER_SHARE, concentrated_power_share

    mitsuba_plugin.register()

    def samples(kind, env, **props):
        loaded = mi.load_dict(scene(mi, kind, {"type": "sh_path", "max_depth": 3, **props}, env))
        mi.render(loaded, spp=1)
        integ = loaded.integrator()
        assert f"emitter_samples = {integ.first_vertex_samples(integ._lobes)}," in str(integ)
        return integ.first_vertex_samples(integ._lobes), integ._lobes.sun_share

    blocky, sun = map_file("blocky", maps_dir), map_file("sunsky", maps_dir)
    n, share = samples("diffuse", blocky)
    assert n == 2 and share < 0.05
    n, share = samples("diffuse", sun)
    assert n == 1 and share > 0.9
    assert samples("area", blocky)[0] == 1  # no environment: nothing served
    assert samples("diffuse", sun, emitter_samples=3)[0] == 3
    assert samples("diffuse", blocky, emitter_samples=1)[0] == 1
    with pytest.raises(Exception, match="emitter_samples: 0 must be at least 1"):
        mi.load_dict({"type": "sh_path", "emitter_samples": 0})

    # The statistic itself: a constant map holds the share of the sphere it covers, one texel all of
    # the power, a black map none; rows weigh by their solid angle.
    assert abs(concentrated_power_share(np.ones((64, 128)), 1e-3) - 1e-3) < 2e-4
    one = np.zeros((64, 128))
    one[0, 5] = 1.0
    assert concentrated_power_share(one) == 1.0
    assert concentrated_power_share(np.zeros((8, 16))) == 0.0
    assert concentrated_power_share(-np.ones((8, 16))) == 0.0
    half = np.ones((64, 128))
    half[:32] = 0.0  # the lower hemisphere lit: a cap of 10 % of the sphere holds a fifth of the power
    assert abs(concentrated_power_share(half, 0.1) - 0.2) < 0.01
    assert SUN_POWER_SHARE == 0.5
    # Past SUN_BLOCK_ROWS rows the map is summed into blocks first: the same answers.
    big = np.zeros((1100, 2200))
    big[700, 1234] = 5.0
    assert concentrated_power_share(big) == 1.0
    assert abs(concentrated_power_share(np.ones((1100, 2200))) - 1e-3) < 2e-4

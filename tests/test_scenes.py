"""The shipped scenes, the scene loader, the render command and the generated maps."""

from __future__ import annotations

import glob
import os
import subprocess
import sys

import numpy as np
import pytest

import mitsuba_plugin
from mitsuba_plugin.latlong import latlong_directions
from mitsuba_plugin.tools import maps
from mitsuba_plugin.__main__ import main as cli
from own_scene_support import OWN_SCENE, write_own_scene

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENES = sorted(glob.glob(os.path.join(ROOT, "scenes", "*.xml")))
VARIANTS = ["scalar_rgb", "llvm_ad_rgb"]


@pytest.fixture(scope="module", autouse=True)
def generated_maps():
    """The maps `make setup` writes; written here when the tests run without it."""
    folder = os.path.join(ROOT, "scenes", "maps")
    if not all(os.path.isfile(os.path.join(folder, f"{name}.exr")) for name in maps.MAPS):
        maps.write_maps(folder)


def test_the_four_scenes_ship():
    assert [os.path.basename(s) for s in SCENES] == ["blocky.xml", "glossy.xml", "main.xml", "sunsky.xml"]


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("emitter", ["envmap", "sh_envmap"])
@pytest.mark.parametrize("scene_path", SCENES, ids=os.path.basename)
def test_scene_loads_and_renders(scene_path, emitter, variant, monkeypatch, tmp_path):
    import drjit as dr
    import mitsuba as mi

    mi.set_variant(variant)
    monkeypatch.chdir(tmp_path)  # scene paths resolve relative to the scene file
    flags = {f.name: dr.flag(f) for f in dr.JitFlag}
    scene = mitsuba_plugin.load_file(scene_path, emitter=emitter, res=16, spp=4)
    (em,) = scene.emitters()
    assert hasattr(em, "set_bounds") == (emitter == "sh_envmap")
    image = np.array(mi.render(scene))
    assert image.shape == (16, 16, 3)
    assert np.isfinite(image).all() and (image >= 0).all()
    assert image.mean() > 0
    assert {f.name: dr.flag(f) for f in dr.JitFlag} == flags


@pytest.mark.parametrize("params", [dict(emitter="envmap"), dict(emitter="sh_envmap", method="product")],
                         ids=["envmap", "product"])
@pytest.mark.parametrize("scene_path", sorted(glob.glob(os.path.join(ROOT, "scenes", "heldout", "*.xml"))),
                         ids=os.path.basename)
def test_heldout_scenes_load_and_render(scene_path, params, monkeypatch, tmp_path):
    """The held-out scenes (no default was tuned on them) include the emitters one folder up and read
    the generated maps from ../maps, from any working directory; the one written as a user writes a
    scene (no parameters) loads through the report's emitter swap."""
    import mitsuba as mi

    from mitsuba_plugin.tools.report import SceneSpec, is_parametrised, load_for_method

    mi.set_variant("llvm_ad_rgb")
    monkeypatch.chdir(tmp_path)
    if is_parametrised(scene_path):
        scene = mitsuba_plugin.load_file(scene_path, res=16, spp=4, **params)
    else:
        if not os.path.isfile(os.path.join(ROOT, "..", "shared", "envmaps", "museum.exr")):
            pytest.skip("needs ../shared/envmaps/museum.exr")
        scene = load_for_method(SceneSpec(scene_path), "envmap" if params["emitter"] == "envmap" else "product", 16)
    image = np.array(mi.render(scene, spp=4))
    assert image.shape[2] == 3 and max(image.shape[:2]) == 16 and np.isfinite(image).all() and image.mean() > 0


def test_mitsuba_sunsky_map_keeps_the_sun():
    """Mitsuba's sunsky baked: the brightest texel is the sun's direction, black below the horizon, the
    sun's texels' finer supersampling keeps its power (256 against 512 sub-samples per axis there, 8
    against 16 elsewhere: within 1 %; 16 per axis everywhere was 2 % off), and the active variant is
    restored."""
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    elevation, azimuth = 0.7, 1.0
    a = maps.mitsuba_sunsky_map(64, 128, elevation, azimuth)
    b = maps.mitsuba_sunsky_map(64, 128, elevation, azimuth, supersample=16, sun_supersample=512)
    assert mi.variant() == "scalar_rgb"
    lum_a, lum_b = mitsuba_plugin.luminance(a), mitsuba_plugin.luminance(b)
    i, j = np.unravel_index(np.argmax(lum_a), lum_a.shape)
    theta, phi = (i + 0.5) / 64 * np.pi, (j + 0.5) / 128 * 2 * np.pi
    assert abs(theta - (np.pi / 2 - elevation)) < np.pi / 64 and abs(phi - azimuth) < 2 * np.pi / 128
    sine = np.sin((np.arange(64) + 0.5) / 64 * np.pi)[:, None]
    assert abs((lum_a * sine).sum() / (lum_b * sine).sum() - 1) < 0.01
    assert maps.dynamic_range(a) > 1e4
    assert (lum_a[33:] == 0).all() and (lum_a[:31] > 0).all()


def test_wrap_bsdfs_rewrites_the_xml():
    """Every BSDF child of a shape or of the scene is wrapped, its id moved to the wrapper, its content
    kept; a BSDF nested in another one and one already wrapped are left alone."""
    import xml.etree.ElementTree as ET

    from mitsuba_plugin.plugins.scene import wrap_bsdfs

    xml = """<scene version="3.0.0">
        <bsdf type="diffuse" id="shared"><rgb name="reflectance" value="0.5"/></bsdf>
        <shape type="sphere"><ref id="shared"/></shape>
        <shape type="cube" id="c"><bsdf type="twosided"><bsdf type="roughconductor"/></bsdf></shape>
        <shape type="sphere"><bsdf type="sh_bsdf"><bsdf type="diffuse"/></bsdf></shape>
        <emitter type="constant"/>
    </scene>"""
    root = ET.fromstring(wrap_bsdfs(xml, options={"order": 8, "epsilon": 0.1, "method": "robust"}))
    top = root.find("bsdf")
    assert top.attrib == {"type": "sh_bsdf", "id": "shared"}
    assert [(e.tag, e.get("name"), e.get("value")) for e in top if e.tag != "bsdf"] == [
        ("integer", "order", "8"), ("float", "epsilon", "0.1"), ("string", "method", "robust")]
    inner = top.find("bsdf")
    assert inner.attrib == {"type": "diffuse"} and inner.find("rgb").get("value") == "0.5"
    shapes = root.findall("shape")
    assert shapes[0].find("ref").get("id") == "shared"
    wrapped = shapes[1].find("bsdf")
    assert wrapped.get("type") == "sh_bsdf" and wrapped.find("bsdf").get("type") == "twosided"
    assert wrapped.find("bsdf").find("bsdf").get("type") == "roughconductor"
    assert shapes[2].find("bsdf").find("bsdf").get("type") == "diffuse"  # not wrapped twice
    with pytest.raises(ValueError, match="bsdf_sampler: 'nope'"):
        wrap_bsdfs(xml, sampler="nope")


@pytest.mark.parametrize("scene_name", ["glossy.xml", "main.xml"])
def test_load_file_wraps_every_bsdf_in_sh_bsdf(scene_name, monkeypatch, tmp_path):
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    monkeypatch.chdir(tmp_path)  # includes and maps still resolve relative to the scene file
    path = os.path.join(ROOT, "scenes", scene_name)
    resolver_before = [str(p) for p in mi.file_resolver()]
    scene = mitsuba_plugin.load_file(path, bsdf_sampler="sh_bsdf", bsdf_options={"order": 16},
                                     emitter="envmap", res=16, spp=4)
    assert [str(p) for p in mi.file_resolver()] == resolver_before
    bsdfs = [shape.bsdf() for shape in scene.shapes()]
    assert bsdfs and all(type(b).__name__ == "SHBSDF" and b.order == 16 for b in bsdfs)
    image = np.array(mi.render(scene))
    assert np.isfinite(image).all() and image.mean() > 0
    with pytest.raises(ValueError, match="bsdf_options"):
        mitsuba_plugin.load_file(path, bsdf_options={"order": 16})


def test_attach_gives_sh_emitters_the_bounds():
    """attach() calls set_bounds(scene.bbox()) on emitters that have it and leaves the others alone."""

    class Emitter:
        def __init__(self):
            self.bounds = []

        def set_bounds(self, bbox):
            self.bounds.append(bbox)

    class Scene:
        def __init__(self, emitters):
            self._emitters = emitters

        def bbox(self):
            return "bbox"

        def emitters(self):
            return self._emitters

    ours, theirs = Emitter(), object()
    scene = Scene([theirs, ours])
    assert mitsuba_plugin.attach(scene) is scene
    assert ours.bounds == ["bbox"]


def test_load_dict_registers_and_attaches(tmp_path):
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    path = str(tmp_path / "blocky.exr")
    maps.write_exr(path, maps.blocky_map())
    scene = mitsuba_plugin.load_dict({
        "type": "scene",
        "ball": {"type": "sphere", "center": [10, 0, 0], "radius": 2},
        "env": {"type": "sh_envmap", "filename": path},
    })
    (em,) = scene.emitters()
    # Shadow rays end at twice the scene's bounding radius (2 sqrt 3, about its centre (10, 0, 0)), not at
    # twice the default 1e5.
    it = mi.Interaction3f()
    it.p = mi.Point3f(10, 0, 0)
    ds, _ = em.sample_direction(it, mi.Point2f(0.3, 0.6))
    assert ds.dist == pytest.approx(2 * 2 * 3**0.5, rel=1e-3)
    emitter = mitsuba_plugin.load_dict({"type": "sh_envmap", "filename": path})
    assert hasattr(emitter, "set_bounds")
    # A scene without shapes: as envmap, centre 0 and radius RayEpsilon (not the unattached 1e5).
    empty = mitsuba_plugin.load_dict({"type": "scene", "env": {"type": "sh_envmap", "filename": path}})
    assert float(empty.emitters()[0]._bsphere[1]) == pytest.approx(mi.math.RayEpsilon)


def test_sample_ray_of_a_scene_without_shapes_weighs_as_envmap(tmp_path):
    """With the scene attached, sample_ray's mean weight (pi r^2 times the map's integral: both emitters
    estimate the same) is envmap's, also for a scene without shapes; 4096 rays each, within 5 %."""
    import drjit as dr
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    path = str(tmp_path / "blocky.exr")
    maps.write_exr(path, maps.blocky_map())
    rng = np.random.default_rng(3)
    u = rng.random((4096, 4)).astype(np.float32)
    means = []
    for kind in ("envmap", "sh_envmap"):
        scene = mitsuba_plugin.load_dict({"type": "scene", "env": {"type": kind, "filename": path}})
        _, w = scene.emitters()[0].sample_ray(0.0, mi.Float(0.5), mi.Point2f(u[:, 0], u[:, 1]),
                                              mi.Point2f(u[:, 2], u[:, 3]))
        means.append(float(np.mean(np.array(mi.luminance(w)))))
        dr.eval()
    assert means[0] > 0 and means[1] == pytest.approx(means[0], rel=0.05)


def test_sample_ray_without_the_scenes_bounds_warns_once(tmp_path, capfd):
    """A scene loaded with plain ``mi.load_dict`` never hands ``sh_envmap`` its bounds (Mitsuba does not
    pass the scene to Python emitters): its first ``sample_ray`` says so, once, and names the remedy;
    attached, or with ``bsphere_radius`` given, it says nothing."""
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    mitsuba_plugin.register()
    path = str(tmp_path / "blocky.exr")
    maps.write_exr(path, maps.blocky_map())
    u = mi.Point2f(0.5, 0.5)
    scene_dict = {"type": "scene", "env": {"type": "sh_envmap", "filename": path},
                  "ball": {"type": "sphere"}}
    plain = mi.load_dict(scene_dict)
    for _ in range(2):
        plain.emitters()[0].sample_ray(0.0, 0.5, u, u)
    log = capfd.readouterr()
    assert (log.out + log.err).count("bounding sphere is unknown") == 1
    assert "mitsuba_plugin.attach(scene)" in log.out + log.err
    for quiet in (mitsuba_plugin.load_dict(scene_dict),
                  mi.load_dict({"type": "sh_envmap", "filename": path, "bsphere_radius": 2.0})):
        emitter = quiet.emitters()[0] if hasattr(quiet, "emitters") else quiet
        emitter.sample_ray(0.0, 0.5, u, u)
    log = capfd.readouterr()
    assert "bounding sphere is unknown" not in log.out + log.err


def test_render_command_writes_exr_and_png(tmp_path):
    out = tmp_path / "x.exr"
    run = subprocess.run(
        [sys.executable, "-m", "mitsuba_plugin", "render", os.path.join(ROOT, "scenes", "blocky.xml"),
         "-o", str(out), "--spp", "4", "-D", "res=16"],
        cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert "4 spp" in run.stdout and "rendered in" in run.stdout
    rgb = maps.read_exr(str(out))  # with the OpenEXR package
    assert rgb.shape == (16, 16, 3)
    assert np.isfinite(rgb).all() and rgb.mean() > 0
    png = tmp_path / "x.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("args, message", [
    (["missing.xml"], "not found"),
    (["{blocky}", "--variant", "no_such_variant"], "is not one of"),
    (["{blocky}", "-D", "res"], "expected key=value"),
    (["{blocky}", "--spp", "0"], "at least 1"),
    (["{blocky}", "-o", "x.png"], ".exr"),
    (["{blocky}", "-D", "emitter=envmap", "-D", "method=offset"], "unused parameters"),
    (["{blocky}", "-D", "emitter=sh_envmap_manual", "-D", "epsilon=0.7"], "epsilon: 0.7 is outside"),
    (["{blocky}", "-D", "res=0"], "film is 0x0 pixels"),
])
def test_render_command_errors_are_messages(args, message, capsys, tmp_path):
    args = [a.format(blocky=os.path.join(ROOT, "scenes", "blocky.xml")) for a in args]
    with pytest.raises(SystemExit) as e:
        cli(["render", *args, "-q", "-D", "spp=1"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "render: error:" in err and message in err and "Traceback" not in err


def test_passes_cover_the_samples():
    from mitsuba_plugin.tools.render import split_passes

    assert split_passes(64) == [8] * 8
    assert split_passes(3) == [1, 1, 1]
    assert split_passes(10) == [2, 2, 1, 1, 1, 1, 1, 1]


def test_tonemap():
    from mitsuba_plugin.tools.render import tonemap

    ramp = np.linspace(0, 8, 64)[None, :, None] * np.ones((1, 1, 3))
    png = tonemap(ramp, exposure=1.0)
    assert png.dtype == np.uint8 and png.shape == (1, 64, 3)
    assert png[0, 0, 0] == 0 and png[0, -1, 0] == 255
    assert (np.diff(png[0, :, 0].astype(int)) >= 0).all()


def test_maps_command_is_deterministic(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    assert cli(["maps", "--out", str(a)]) == 0
    maps.write_maps(str(b))
    for name, (make, shape) in maps.MAPS.items():
        data = (a / f"{name}.exr").read_bytes()
        assert data == (b / f"{name}.exr").read_bytes()
        image = maps.read_exr(str(a / f"{name}.exr"))
        assert image.shape == (*shape, 3) and np.array_equal(image, make(*shape))
    sunsky = maps.read_exr(str(a / "sunsky.exr"))
    assert sunsky.shape == (256, 512, 3)
    assert maps.dynamic_range(sunsky) >= 1e4


def test_blocky_rings_at_low_orders():
    """The seed's test case: at order 6 the reconstruction goes strongly negative."""
    from mitsuba_plugin import eval_sh, project_latlong

    image = maps.read_exr(os.path.join(ROOT, "scenes", "maps", "blocky.exr"))
    assert image.shape == (64, 128, 3) and image.min() >= 0
    recon = eval_sh(project_latlong(image, 6), latlong_directions(64, 128).reshape(-1, 3))
    assert recon.min() < -0.1 * recon.max()
    assert (recon < 0).mean() > 0.1


def test_demo_comparison_small(tmp_path):
    """The main job's comparison, at a tiny size."""
    from mitsuba_plugin.tools.demo import compare

    path = compare(str(tmp_path), spp=2, res=16, progress=False)
    assert os.path.isfile(path) and path.endswith("compare_main.png")
    for emitter in ("envmap", "sh_envmap", "sh_envmap_product"):
        assert (tmp_path / f"main_{emitter}.exr").is_file() and (tmp_path / f"main_{emitter}.png").is_file()


def test_shipped_scenes_get_their_maps_where_they_can(tmp_path, monkeypatch):
    """`demo` and `report` find the shipped scenes with their generated maps: written beside the scenes
    where that folder is writable, else (an installation in a read-only place) in a copy under the
    output folder."""
    import shutil

    shipped = tmp_path / "site" / "scenes"
    shutil.copytree(maps.SCENES_DIR, shipped, ignore=shutil.ignore_patterns("maps"))
    monkeypatch.setattr(maps, "SCENES_DIR", str(shipped))
    real_write = maps.write_maps

    def read_only(out_dir):
        if str(out_dir).startswith(str(shipped)):
            raise PermissionError(13, "Permission denied", out_dir)
        return real_write(out_dir)

    monkeypatch.setattr(maps, "write_maps", read_only)
    got = maps.scenes_with_maps(str(tmp_path / "out"))
    assert got == str(tmp_path / "out" / "scenes")
    assert os.path.isfile(os.path.join(got, "main.xml")) and os.path.isfile(os.path.join(got, "emitters", "envmap.xml"))
    assert all(os.path.isfile(os.path.join(got, "maps", f"{n}.exr")) for n in maps.MAPS)
    assert not os.path.exists(shipped / "maps")
    # Writable: the maps go beside the shipped scenes, and nothing is copied.
    monkeypatch.setattr(maps, "write_maps", real_write)
    assert maps.scenes_with_maps(str(tmp_path / "out2")) == str(shipped)
    assert all(os.path.isfile(shipped / "maps" / f"{n}.exr") for n in maps.MAPS)
    assert not os.path.exists(tmp_path / "out2")


def test_product_emitter_file_defaults_are_the_plugins():
    """`emitters/sh_envmap_product.xml` spells its settings out (so that `-D` can change each): its
    defaults must be `sh_envmap`'s own, or the scenes and the plugin disagree about "the default"
    (the file kept compensation 0.2 after the plugin's default became 0.5)."""
    import xml.etree.ElementTree as ET

    from mitsuba_plugin.plugins import sh_envmap as plugin

    root = ET.parse(os.path.join(ROOT, "scenes", "emitters", "sh_envmap_product.xml")).getroot()
    defaults = {d.get("name"): float(d.get("value")) for d in root.iter("default")}
    assert defaults == {"product_bins": plugin.DEFAULT_PRODUCT_BINS, "product_cells": plugin.DEFAULT_PRODUCT_CELLS,
                        "epsilon": plugin.DEFAULT_PRODUCT_EPSILON,
                        "compensation": plugin.DEFAULT_PRODUCT_COMPENSATION}


def test_swap_environment_keeps_the_map_and_sets_the_method():
    """The environment emitter of a scene of one's own becomes each method's, with its map, scale,
    transform and id kept and the other emitter's own properties dropped; anything the other emitter
    would render differently is an error naming it."""
    import xml.etree.ElementTree as ET

    from mitsuba_plugin.plugins.scene import swap_environment

    def emitter(xml):
        e = ET.fromstring(xml).find("emitter")
        return e.attrib, {c.get("name"): c.get("value") for c in e}, e.find("transform")

    attrib, props, transform = emitter(swap_environment(OWN_SCENE, "sh_envmap", {"method": "product"}))
    assert attrib == {"type": "sh_envmap", "id": "sky"}
    assert props == {"filename": "sky.exr", "scale": "1.5", "to_world": None, "sampling_weight": "2", "method": "product"}
    assert transform.find("rotate").get("angle") == "40"
    # Back to envmap: sh_envmap's own properties go, the compensation is the one asked for.
    back = swap_environment(swap_environment(OWN_SCENE, "sh_envmap", {"method": "product", "epsilon": 0.01}),
                            "envmap", {"mis_compensation": False})
    attrib, props, _ = emitter(back)
    assert attrib["type"] == "envmap" and props == {"filename": "sky.exr", "scale": "1.5", "to_world": None,
                                                    "sampling_weight": "2", "mis_compensation": "false"}
    # A scene of format 0.6 names them in camelCase; they are kept as written, for Mitsuba to upgrade.
    old_format = OWN_SCENE.replace('name="to_world"', 'name="toWorld"').replace('name="sampling_weight"', 'name="samplingWeight"')
    assert emitter(swap_environment(old_format, "envmap"))[1] == {"filename": "sky.exr", "scale": "1.5", "toWorld": None,
                                                                  "samplingWeight": "2"}
    for bad, needle in ((OWN_SCENE.replace('name="sampling_weight"', 'name="wrap_mode"'), "'wrap_mode'"),
                        (OWN_SCENE.replace('<shape type="sphere"/>', '<emitter type="envmap"><string name="filename" '
                                           'value="b.exr"/></emitter>'), "has 2 emitters"),
                        (OWN_SCENE.replace('type="envmap"', 'type="constant"'), "has 0 emitters"),
                        (OWN_SCENE.replace('type="envmap"', 'type="constant"').replace("<shape", '<include filename="e.xml"/><shape'),
                         "<include>d file"),
                        (OWN_SCENE.replace('<shape type="sphere"/>', "<!-- a -- b -->"), "not well-formed"),
                        (OWN_SCENE.replace('<string name="filename" value="sky.exr"/>', ""), "no filename")):
        with pytest.raises(ValueError, match="scene: own.xml") as e:
            swap_environment(bad, "envmap", source="own.xml")
        assert needle in str(e.value), str(e.value)
    with pytest.raises(ValueError, match="emitter_type: 'constant'"):
        swap_environment(OWN_SCENE, "constant")


def test_set_film_size_keeps_the_aspect():
    import xml.etree.ElementTree as ET

    from mitsuba_plugin.plugins.scene import set_film_size

    def size(xml):
        film = ET.fromstring(xml).find("sensor").find("film")
        return {c.get("name"): int(c.get("value")) for c in film}

    assert size(set_film_size(OWN_SCENE, 64)) == {"width": 64, "height": 32}  # "$w" read from its <default>
    assert size(set_film_size(OWN_SCENE, 64, params={"w": 50})) == {"width": 32, "height": 64}  # or as given
    no_size = OWN_SCENE.replace('<integer name="width" value="$w"/><integer name="height" value="100"/>', "")
    assert size(set_film_size(no_size, 100)) == {"width": 100, "height": 75}  # Mitsuba's 768 x 576
    with pytest.raises(ValueError, match="crop_width"):
        set_film_size(OWN_SCENE.replace('value="100"/>', 'value="100"/><integer name="crop_width" value="5"/>'), 64)
    with pytest.raises(ValueError, match="no <default>"):
        set_film_size(OWN_SCENE.replace('<default name="w" value="200"/>', ""), 64)
    with pytest.raises(ValueError, match="longest: 0"):
        set_film_size(OWN_SCENE, 0)


def test_the_report_loads_a_scene_of_ones_own(tmp_path):
    """A scene without this project's parameters loads for each method with the method's emitter and
    the report's film size (aspect kept), and renders the image mean of the scene as written (same map,
    scale and transform; 0.5 % is about eight standard errors of the difference); the reference's inputs
    are the scene and its map."""
    import shutil

    import mitsuba as mi

    from mitsuba_plugin.tools.report import SceneSpec, load_for_method, reference_inputs

    mi.set_variant("llvm_ad_rgb")
    path = write_own_scene(tmp_path, "studio")
    spec = SceneSpec(str(path))
    means = {}
    for method in ("envmap", "envmap-mis", "product", "sh_path"):
        scene = load_for_method(spec, method, 24)
        assert list(scene.sensors()[0].film().size()) == [24, 12], method
        env = scene.environment()
        assert hasattr(env, "product") == (method == "product"), method
        means[method] = float(np.mean(mi.render(scene, spp=512, seed=3)))
    # The scene as written (200 x 100, envmap with mis_compensation): the same image mean, in expectation.
    written = float(np.mean(mi.render(mitsuba_plugin.load_file(str(path)), spp=64, seed=4)))
    for method, mean in means.items():
        assert mean == pytest.approx(written, rel=0.005), (method, means, written)
    assert float(mi.traverse(load_for_method(spec, "envmap", 24).environment())["scale"][0]) == pytest.approx(1.5)
    assert sorted(os.path.basename(p) for p in reference_inputs(str(path))) == ["own.xml", "sky.exr"]
    # A map named by a parameter is an input too, the given one or the <default>'s.
    shutil.copy(tmp_path / "sky.exr", tmp_path / "other.exr")
    path.write_text(path.read_text().replace('value="sky.exr"', 'value="$map"').replace(
        '<default name="w"', '<default name="map" value="sky.exr"/><default name="w"'))
    assert sorted(os.path.basename(p) for p in reference_inputs(str(path))) == ["own.xml", "sky.exr"]
    assert sorted(os.path.basename(p) for p in reference_inputs(str(path), (("map", "other.exr"),))) == [
        "other.exr", "own.xml"]

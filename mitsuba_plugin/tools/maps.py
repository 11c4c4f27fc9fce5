"""Environment maps the project makes itself, in Mitsuba's lat-long layout (``(H, W, 3)`` float32 RGB).

* ``blocky_map``: the seed paper's test case (its Fig. 2): constant blocks with hard edges on a dim
  background, so that a low-order SH reconstruction rings strongly negative where the map is lit.
* ``sun_sky_map``: a smooth sky with a small sun ``ratio`` times brighter than the sky's mean; the
  default ``ratio`` gives a dynamic range above 1e4.
* ``studio_map``: soft, broad studio lights (dynamic range about 1e3), the main demo's map.
* ``mitsuba_sunsky_map``: Mitsuba's own ``sunsky`` emitter baked to a lat-long map (a real sun:
  0.54 degrees, 65 % of the power; black below the horizon), for the held-out scenes.

``write_maps(out_dir)`` writes them as float32 EXR files (``blocky.exr`` 64x128; ``sunsky.exr``, ``studio.exr`` and
``mitsuba_sunsky.exr`` 256x512,
the ``MAPS`` table) for the scenes in ``scenes/``: ``python -m mitsuba_plugin maps [--out scenes/maps]``.
Generation is deterministic: the same code writes the same bytes.
"""

from __future__ import annotations

import math
import os

import numpy as np

from ..latlong import direction, latlong_directions


def blocky_map(height: int = 64, width: int = 128) -> np.ndarray:
    """Blocks of constant radiance on a dim background: hard discontinuities, and a reconstruction that
    rings negative over large regions where the map itself is positive (so that clamping is biased)."""
    img = np.full((height, width, 3), (0.08, 0.08, 0.10), np.float32)
    # (v0, v1, u0, u1, rgb) in lat-long coordinates.
    blocks = [
        (0.10, 0.35, 0.05, 0.30, (4.0, 3.6, 3.0)),
        (0.20, 0.55, 0.55, 0.70, (1.0, 2.0, 4.0)),
        (0.45, 0.80, 0.25, 0.45, (2.5, 2.5, 2.5)),
        (0.60, 0.95, 0.75, 0.95, (0.6, 1.2, 0.4)),
        (0.00, 0.08, 0.00, 1.00, (0.8, 0.8, 1.0)),
    ]
    for v0, v1, u0, u1, rgb in blocks:
        img[int(v0 * height) : int(np.ceil(v1 * height)), int(u0 * width) : int(np.ceil(u1 * width))] = rgb
    return img


def sun_sky_map(
    height: int = 256,
    width: int = 512,
    sun_theta: float = 0.9,
    sun_phi: float = 1.2,
    sun_radius: float = 0.03,
    ratio: float = 1e5,
) -> np.ndarray:
    """A sky brightest near the horizon and the sun, a dark ground, and a sun disk whose radiance is
    ``ratio`` times the sky's mean. Angles in radians, in the map's (theta, phi)."""
    d = latlong_directions(height, width)
    up = d[..., 1]
    sun = direction(sun_theta, sun_phi)
    cos_sun = np.clip(d @ sun, -1.0, 1.0)
    sky = np.where(up > 0, 0.4 + 0.6 * (1 - up) ** 2 + 0.8 * np.exp(-(1 - cos_sun) * 8), 0.05)
    rgb = sky[..., None] * np.array([0.55, 0.75, 1.0])
    ground = up <= 0
    rgb[ground] = 0.03 * np.array([0.6, 0.5, 0.4])
    disk = np.arccos(cos_sun) < sun_radius
    rgb[disk] = ratio * sky.mean() * np.array([1.0, 0.95, 0.85])
    return rgb.astype(np.float32)


def studio_map(height: int = 256, width: int = 512) -> np.ndarray:
    """A photo studio: a large overhead softbox, a key and a rim softbox, a warm wall gradient and a dark
    floor. Soft, broad lights with a dynamic range of about 1e3: the kind of map SH sampling suits."""
    d = latlong_directions(height, width)
    up = d[..., 1]
    rgb = np.where(up[..., None] > 0, (0.25 + 0.15 * up)[..., None] * np.array([1.0, 0.92, 0.85]),
                   0.04 * np.array([0.9, 0.85, 0.8]))

    def softbox(direction, half_angle, radiance, colour):
        axis = np.asarray(direction, dtype=np.float64)
        axis /= np.linalg.norm(axis)
        angle = np.arccos(np.clip(d @ axis, -1, 1))
        # A disk light with a soft edge a fifth of its radius wide.
        weight = np.clip((half_angle - angle) / (0.2 * half_angle) + 0.5, 0, 1)
        return weight[..., None] * radiance * np.asarray(colour)

    rgb = rgb + softbox([0.0, 1.0, 0.1], 0.45, 12.0, [1.0, 1.0, 1.0])
    rgb = rgb + softbox([0.8, 0.45, 0.6], 0.22, 30.0, [1.0, 0.95, 0.88])
    rgb = rgb + softbox([-0.7, 0.35, -0.6], 0.15, 18.0, [0.85, 0.92, 1.0])
    return rgb.astype(np.float32)


def mitsuba_sunsky_map(
    height: int = 256,
    width: int = 512,
    sun_elevation: float = 0.55,
    sun_azimuth: float = 2.2,
    turbidity: float = 3.0,
    supersample: int = 8,
    sun_supersample: int = 256,
) -> np.ndarray:
    """Mitsuba's own ``sunsky`` emitter (Hosek-Wilkie sky and its sun) baked to a lat-long map: each
    texel the solid-angle mean of ``supersample^2`` evaluations spread over it, and of
    ``sun_supersample^2`` in the texels within a degree of the sun (0.54 degrees across, far below a
    texel), so that the sun keeps its power. ``sun_elevation`` (above the horizon) and ``sun_azimuth``
    in radians, in the map's frame (``y`` up; Mitsuba's ``sunsky`` has ``z`` up, so each direction
    ``(x, y, z)`` of the map is evaluated at ``(x, -z, y)``). Evaluated in ``llvm_ad_rgb`` whatever the
    active variant."""
    if not 0 < sun_elevation < math.pi / 2:
        raise ValueError(f"sun_elevation: {sun_elevation!r} must lie in (0, pi/2) (radians above the horizon)")
    for name, n in (("supersample", supersample), ("sun_supersample", sun_supersample)):
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"{name}: {n!r} must be an integer >= 1")
    import drjit as dr
    import mitsuba as mi

    previous = mi.variant()
    mi.set_variant("llvm_ad_rgb")
    try:
        sun = np.array([np.cos(sun_elevation) * np.sin(sun_azimuth), np.sin(sun_elevation),
                        -np.cos(sun_elevation) * np.cos(sun_azimuth)])
        emitter = mi.load_dict({"type": "sunsky", "sun_direction": [float(sun[0]), float(-sun[2]), float(sun[1])],
                                "turbidity": turbidity})

        def texel_means(rows: np.ndarray, cols: np.ndarray, n: int) -> np.ndarray:
            """Solid-angle means of the radiance over texels ``(rows, cols)``, from ``n x n`` points each;
            evaluated in batches of about 2^22 points."""
            f = (np.arange(n) + 0.5) / n
            fy, fx = (a.ravel() for a in np.meshgrid(f, f, indexing="ij"))
            step = max(1, (1 << 22) // rows.size)
            total, weight = np.zeros((rows.size, 3)), np.zeros(rows.size)
            for k in range(0, fy.size, step):
                theta = (rows[:, None] + fy[None, k:k + step]) / height * np.pi
                phi = (cols[:, None] + fx[None, k:k + step]) / width * 2 * np.pi
                x, y, z = np.moveaxis(direction(theta, phi), -1, 0)
                si = dr.zeros(mi.SurfaceInteraction3f, theta.size)
                si.wi = -mi.Vector3f(*(c.ravel().astype(np.float32) for c in (x, -z, y)))
                radiance = np.array(emitter.eval(si)).T.reshape(*theta.shape, 3)
                total += (radiance * np.sin(theta)[..., None]).sum(axis=1)
                weight += np.sin(theta).sum(axis=1)
            return total / weight[:, None]

        rows, cols = (a.ravel() for a in np.mgrid[0:height, 0:width])
        image = texel_means(rows, cols, supersample).reshape(height, width, 3)
        centres = latlong_directions(height, width)
        near = np.argwhere(centres @ sun > math.cos(math.radians(1.0) + math.pi / height * 1.5))
        image[near[:, 0], near[:, 1]] = texel_means(near[:, 0], near[:, 1], sun_supersample)
    finally:
        if previous is not None:
            mi.set_variant(previous)
    return image.astype(np.float32)


#: The maps the scenes use: name -> (generator, (height, width)); written as ``<name>.exr``.
MAPS = {
    "blocky": (blocky_map, (64, 128)),
    "sunsky": (sun_sky_map, (256, 512)),
    "studio": (studio_map, (256, 512)),
    "mitsuba_sunsky": (mitsuba_sunsky_map, (256, 512)),
}
#: Smallest dynamic range ``write_maps`` accepts for ``sunsky``.
SUNSKY_MIN_DYNAMIC_RANGE = 1e4


def dynamic_range(image: np.ndarray) -> float:
    """Largest over smallest positive luminance of an RGB image ``(H, W, 3)``."""
    from ..core import luminance

    lum = luminance(image)
    positive = lum[lum > 0]
    if positive.size == 0:
        raise ValueError("image: no texel has positive luminance")
    return float(positive.max() / positive.min())


def write_exr(path: str, image: np.ndarray) -> None:
    """Writes an ``(H, W, 3)`` image as a float32 RGB EXR (ZIP compression; no time stamps, so the
    bytes depend only on the pixels)."""
    import OpenEXR

    rgb = np.ascontiguousarray(image, dtype=np.float32)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"image: expected shape (H, W, 3), got {rgb.shape}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"RGB": rgb}) as f:
        f.write(path)


def read_exr(path: str) -> np.ndarray:
    """The ``(H, W, 3)`` RGB channels of an EXR file (float32, or the file's own type)."""
    import OpenEXR

    with OpenEXR.File(path) as f:
        channels = f.channels()
        if "RGB" in channels:
            return np.array(channels["RGB"].pixels)
        if all(c in channels for c in "RGB"):
            return np.stack([channels[c].pixels for c in "RGB"], axis=-1)
        raise ValueError(f"{path}: no R, G, B channels (found {sorted(channels)})")


def write_maps(out_dir: str = "scenes/maps") -> dict[str, str]:
    """Writes every map of ``MAPS`` to ``out_dir/<name>.exr``, reads each back to check it, and checks
    that ``sunsky`` spans at least ``SUNSKY_MIN_DYNAMIC_RANGE``. Returns ``{name: path}``."""
    import os

    os.makedirs(out_dir, exist_ok=True)
    paths = {}
    for name, (make, (height, width)) in MAPS.items():
        image = make(height, width)
        path = os.path.join(out_dir, f"{name}.exr")
        write_exr(path, image)
        back = read_exr(path)
        if back.shape != image.shape or not np.array_equal(back, image):
            raise RuntimeError(f"{path}: the file read back differs from the map written")
        if name == "sunsky" and dynamic_range(back) < SUNSKY_MIN_DYNAMIC_RANGE:
            raise RuntimeError(f"{path}: dynamic range {dynamic_range(back):.3g} is below {SUNSKY_MIN_DYNAMIC_RANGE:g}")
        paths[name] = path
    return paths


#: The shipped scenes: ``scenes/`` in a checkout (``mitsuba_plugin/scenes`` links to it), and their copy
#: inside the package in an installed wheel.
SCENES_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scenes")


def scenes_with_maps(out_dir: str) -> str:
    """A directory holding the shipped scenes with their generated maps beside them (``maps/``): the
    shipped one, its maps written where missing, or, where it cannot be written (an installation in a
    read-only place), a copy of the scenes in ``out_dir/scenes``."""
    import shutil

    def has_maps(d: str) -> bool:
        return all(os.path.isfile(os.path.join(d, "maps", f"{name}.exr")) for name in MAPS)

    if has_maps(SCENES_DIR):
        return SCENES_DIR
    try:
        write_maps(os.path.join(SCENES_DIR, "maps"))
        return SCENES_DIR
    except OSError:
        copy = os.path.join(out_dir, "scenes")
        shutil.copytree(SCENES_DIR, copy, dirs_exist_ok=True, ignore=shutil.ignore_patterns("maps"))
        if not has_maps(copy):
            write_maps(os.path.join(copy, "maps"))
        return copy

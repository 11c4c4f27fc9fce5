"""``python -m mitsuba_plugin render SCENE.xml [-o OUT.exr] [--variant V] [--spp N] [-D key=value ...]``.

Loads a scene with the plugins registered (``mitsuba_plugin.load_file``: the ``sh_envmap`` emitters get
the scene's bounds), renders it in up to ``MAX_PASSES`` passes with different seeds (so that a progress
bar can move; the passes are averaged, weighted by their samples), writes the EXR and a tone-mapped sRGB
PNG beside it, and prints the time. Dr.Jit's global flags are left as they are.

The default variant is ``llvm_ad_rgb``; where Dr.Jit finds no usable libLLVM (none, or one older than
16, which crashes drjit 1.5) it falls back to ``scalar_rgb`` and says so.
"""

from __future__ import annotations

import os
import re
import sys
import time
from typing import NamedTuple

import numpy as np

DEFAULT_VARIANT = "llvm_ad_rgb"
FALLBACK_VARIANT = "scalar_rgb"
MAX_PASSES = 8
#: Oldest libLLVM that drjit 1.5 renders with (Debian's LLVM 15 aborts at the first kernel).
MIN_LLVM = (16,)


class RenderError(Exception):
    """A user error (missing file, bad variant, bad parameter, scene that does not load)."""


def set_variant(requested: str | None) -> str:
    """Activates ``requested``, or ``DEFAULT_VARIANT`` falling back to ``FALLBACK_VARIANT`` (with a note on
    stderr) when Dr.Jit's LLVM backend is unusable. Returns the active variant."""
    import drjit as dr
    import mitsuba as mi

    variant = requested or DEFAULT_VARIANT
    if variant not in mi.variants():
        raise RenderError(f"variant {variant!r} is not one of this Mitsuba's: {', '.join(mi.variants())}")
    problem = None
    try:
        mi.set_variant(variant)
    except ImportError as e:  # the backend's shared library is missing
        problem = str(e).strip().splitlines()[0]
    if problem is None and variant.startswith("llvm_") and tuple(dr.detail.llvm_version()) < MIN_LLVM:
        found = ".".join(map(str, dr.detail.llvm_version()))
        problem = f"Dr.Jit found libLLVM {found}, which crashes drjit {dr.__version__} (it needs >= 16)"
    if problem is None:
        return variant
    if requested is not None:
        raise RenderError(f"variant {variant!r} is unavailable: {problem}")
    print(f"note: {variant} is unavailable ({problem}); rendering with {FALLBACK_VARIANT} instead, which is "
          f"much slower. `make setup` installs libLLVM 19.", file=sys.stderr)
    mi.set_variant(FALLBACK_VARIANT)
    return FALLBACK_VARIANT


def parse_defines(items: list[str] | None) -> dict[str, str]:
    """``["key=value", ...]`` -> ``{key: value}``; keys are XML parameter names."""
    params = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key):
            raise RenderError(f"-D {item!r}: expected key=value with a name such as spp, res or emitter")
        params[key] = value
    return params


def split_passes(spp: int, max_passes: int = MAX_PASSES) -> list[int]:
    """Samples per pass: ``min(max_passes, spp)`` passes as equal as possible (larger ones first)."""
    if spp < 1:
        raise RenderError(f"--spp: {spp} must be at least 1")
    n = min(max_passes, spp)
    return [spp // n + (1 if i < spp % n else 0) for i in range(n)]


class Render(NamedTuple):
    image: np.ndarray           #: (H, W, C) float32, the average of the passes
    seconds: float              #: wall time of the passes
    stderr: np.ndarray | None   #: (H, W) standard error of the image's luminance, from the passes' spread


def render_passes(scene, spp: int | None = None, max_passes: int = MAX_PASSES, progress: bool = True,
                  desc: str = "render", integrator=None) -> Render:
    """Renders ``scene`` (its first sensor) with ``spp`` samples per pixel in all (default: the sensor's
    sample count), in passes with seeds 0, 1, ...; returns the average image weighted by the passes'
    samples, the wall time, and the standard error of each pixel's luminance estimated from the spread of
    the passes (``None`` for a single pass): with ``n_i`` samples in pass ``i`` the per-sample variance is
    ``sum n_i (L_i - L)^2 / (k - 1)`` over the ``k`` passes. ``integrator``: another than the scene's."""
    import mitsuba as mi
    from tqdm import tqdm

    from ..core import LUMINANCE_WEIGHTS

    if spp is None:
        spp = scene.sensors()[0].sampler().sample_count()
    passes = split_passes(spp, max_passes)
    images = []
    t0 = time.perf_counter()
    with tqdm(total=spp, desc=desc, unit="spp", disable=not progress, leave=False, file=sys.stderr) as bar:
        for seed, n in enumerate(passes):
            images.append(np.array(mi.render(scene, spp=n, seed=seed, integrator=integrator), dtype=np.float64))
            bar.update(n)
    seconds = time.perf_counter() - t0
    weights = np.array(passes, dtype=np.float64) / spp
    image = np.tensordot(weights, np.stack(images), axes=1)
    stderr = None
    if len(passes) > 1 and image.shape[-1] >= 3:
        lum = np.stack([im[..., :3] @ LUMINANCE_WEIGHTS for im in images])
        spread = np.tensordot(np.array(passes, dtype=np.float64), (lum - image[..., :3] @ LUMINANCE_WEIGHTS) ** 2, axes=1)
        stderr = np.sqrt(spread / (len(passes) - 1) / spp)
    return Render(image.astype(np.float32), seconds, stderr)


def tonemap(image: np.ndarray, exposure: float | None = None) -> np.ndarray:
    """8-bit sRGB of a linear RGB image: ``exposure`` times the radiance (default: the exposure that puts
    the image's log-average luminance at 0.18), the extended Reinhard curve ``x (1 + x / 16) / (1 + x)``
    per channel (4 maps to white), then the sRGB curve. Returns ``(H, W, 3)`` uint8."""
    if exposure is None:
        exposure = auto_exposure(image)
    white = 4.0
    x = np.clip(np.asarray(image, dtype=np.float64)[..., :3], 0, None) * exposure
    x = np.clip(x * (1 + x / white**2) / (1 + x), 0, 1)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(255 * srgb).astype(np.uint8)


def auto_exposure(image: np.ndarray) -> float:
    """The exposure that maps the log-average luminance of the image's non-black pixels to 0.18 (black
    backgrounds would otherwise over-expose the rest); 1 for an image without such pixels."""
    from ..core import LUMINANCE_WEIGHTS

    rgb = np.clip(np.nan_to_num(np.asarray(image, dtype=np.float64)[..., :3]), 0, None)
    lum = rgb @ LUMINANCE_WEIGHTS
    lit = lum[lum > 1e-6]
    return 0.18 / float(np.exp(np.mean(np.log(lit)))) if lit.size else 1.0


def write_outputs(image: np.ndarray, exr_path: str, exposure: float | None = None) -> str:
    """Writes ``image`` to ``exr_path`` (float32, all channels, ``mi.Bitmap``) and its tone-mapped RGB to the
    PNG with the same stem; returns the PNG's path."""
    import mitsuba as mi

    folder = os.path.dirname(os.path.abspath(exr_path))
    os.makedirs(folder, exist_ok=True)
    mi.Bitmap(np.ascontiguousarray(image, dtype=np.float32)).write(exr_path)
    png_path = os.path.splitext(exr_path)[0] + ".png"
    mi.Bitmap(tonemap(image, exposure)).write(png_path)
    return png_path


def without_traceback(message: str) -> str:
    """A Mitsuba error message with any embedded Python traceback (a Python plugin that raised) reduced
    to its last line, the exception itself."""
    head, sep, tail = message.partition("Traceback (most recent call last):")
    if not sep:
        return message.strip()
    lines = [line for line in tail.splitlines() if line.strip()]
    return f"{head.strip()} {lines[-1].strip() if lines else ''}".strip()


def run(scene_path: str, out: str | None = None, variant: str | None = None, spp: int | None = None,
        defines: list[str] | None = None, progress: bool = True) -> tuple[str, str]:
    """The ``render`` command; raises ``RenderError`` for user errors. Returns the EXR and PNG paths."""
    if not os.path.isfile(scene_path):
        raise RenderError(f"scene file {scene_path!r} not found")
    params = parse_defines(defines)
    if spp is not None:
        split_passes(spp)  # checks spp before the (slow) load
    if out is None:
        out = os.path.join("out", os.path.splitext(os.path.basename(scene_path))[0] + ".exr")
    if not out.lower().endswith(".exr"):
        raise RenderError(f"-o {out!r}: the output must be an .exr file (the PNG is written beside it)")
    active = set_variant(variant)

    from ..plugins.scene import load_file

    t0 = time.perf_counter()
    try:
        scene = load_file(scene_path, **params)
    except (RuntimeError, ValueError) as e:  # the parser's errors, and the plugins' bad properties
        raise RenderError(f"could not load {scene_path}: {without_traceback(str(e))}") from None
    t1 = time.perf_counter()
    size = scene.sensors()[0].film().crop_size()
    if not (size[0] > 0 and size[1] > 0):
        raise RenderError(f"{scene_path}: the film is {size[0]}x{size[1]} pixels (-D res=...?); both must be positive")
    total_spp = spp or scene.sensors()[0].sampler().sample_count()  # mi.render(spp=...) changes it
    image, seconds, _ = render_passes(scene, total_spp, progress=progress, desc=os.path.basename(scene_path))
    png = write_outputs(image, out)
    h, w = image.shape[:2]
    print(f"{scene_path}: {w}x{h}, {total_spp} spp, {active}: loaded in {t1 - t0:.2f} s, rendered in "
          f"{seconds:.2f} s; wrote {out} and {png}")
    return out, png

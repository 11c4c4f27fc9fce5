"""Robust importance sampling of spherical harmonics, for Mitsuba 3.

The numpy API (``project_latlong``, ``band_energies``, ``eval_sh``, ``SHWarp``, ``ProductWarp``, ``kernel_isa``) needs only numpy; ``register()`` imports
Mitsuba and registers the plugins for the active variant; ``load_file``, ``load_dict`` and ``attach``
(from ``scene.py``, importing Mitsuba only when called) load scenes with the plugins registered and give
``sh_envmap`` emitters the scene's bounds.
"""

from .core import (
    LUMINANCE_WEIGHTS,
    MAX_DEPTH,
    MAX_ORDER,
    METHODS,
    ProductWarp,
    SHWarp,
    band_energies,
    eval_sh,
    kernel_isa,
    luminance,
    project_latlong,
)
from .plugins.scene import attach, load_dict, load_file

__all__ = [
    "LUMINANCE_WEIGHTS",
    "MAX_DEPTH",
    "MAX_ORDER",
    "METHODS",
    "ProductWarp",
    "SHWarp",
    "attach",
    "band_energies",
    "eval_sh",
    "kernel_isa",
    "load_dict",
    "load_file",
    "luminance",
    "project_latlong",
    "register",
]


def register() -> None:
    """Registers the Mitsuba plugins (``sh_envmap``, ``sh_bsdf``, ``sh_path``) for the active variant; call it after
    ``mitsuba.set_variant`` (and again after switching variants)."""
    import mitsuba as mi

    if mi.variant() is None:
        raise RuntimeError("register(): call mitsuba.set_variant(...) first; plugins are registered per variant")
    from .plugins.sh_bsdf import bsdf_class
    from .plugins.sh_envmap import emitter_class
    from .plugins.sh_path import make_integrator

    cls = emitter_class()
    mi.register_emitter("sh_envmap", lambda props: cls(props))
    bsdf_cls = bsdf_class()
    mi.register_bsdf("sh_bsdf", lambda props: bsdf_cls(props))
    mi.register_integrator("sh_path", make_integrator)

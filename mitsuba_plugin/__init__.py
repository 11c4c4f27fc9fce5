"""Robust importance sampling of spherical harmonics, for Mitsuba 3.

The numpy API (``project_latlong``, ``eval_sh``, ``SHWarp``) needs only numpy; ``register()`` imports
Mitsuba and registers the plugins for the active variant.
"""

from .core import (
    LUMINANCE_WEIGHTS,
    MAX_DEPTH,
    MAX_ORDER,
    METHODS,
    SHWarp,
    eval_sh,
    luminance,
    project_latlong,
)

__all__ = [
    "LUMINANCE_WEIGHTS",
    "MAX_DEPTH",
    "MAX_ORDER",
    "METHODS",
    "SHWarp",
    "eval_sh",
    "luminance",
    "project_latlong",
    "register",
]


def register() -> None:
    """Registers the Mitsuba plugins for the active variant (call after ``mi.set_variant``).

    The ``sh_envmap`` emitter is not written yet (its issue follows the core); until then this only checks
    that Mitsuba is importable and a variant is set, and says so rather than pretending.
    """
    import mitsuba as mi

    if mi.variant() is None:
        raise RuntimeError("register(): call mitsuba.set_variant(...) first; plugins are registered per variant")
    raise NotImplementedError("register(): the sh_envmap emitter is not implemented yet")

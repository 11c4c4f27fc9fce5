"""Scene loading with the plugins registered and attached.

Mitsuba hands a scene's bounding sphere to its emitters in ``set_scene``, which Python emitters cannot
override; ``attach`` does that step for ``sh_envmap`` (``set_bounds(scene.bbox())``). ``load_file`` and
``load_dict`` are ``mi.load_file`` and ``mi.load_dict`` with ``register()`` first (once per variant) and
``attach`` after.
"""

from __future__ import annotations

import os

_registered: set[str] = set()


def _ensure_registered() -> None:
    import mitsuba as mi

    from . import register

    variant = mi.variant()
    if variant not in _registered:
        register()  # raises if no variant is set
        _registered.add(variant)


def attach(scene):
    """Gives every ``sh_envmap`` emitter of ``scene`` the scene's bounding box; returns ``scene``."""
    bbox = scene.bbox()
    for emitter in scene.emitters():
        if hasattr(emitter, "set_bounds"):
            emitter.set_bounds(bbox)
    return scene


def load_file(path, **params):
    """``mi.load_file(path, **params)`` with the plugins registered for the active variant and the scene
    attached. ``params`` fill the scene's ``<default>`` parameters (``spp=4``, ``emitter="envmap"``, ...)."""
    import mitsuba as mi

    _ensure_registered()
    return attach(mi.load_file(os.fspath(path), **params))


def load_dict(d: dict, **kwargs):
    """``mi.load_dict(d)`` with the plugins registered; a scene is attached, any other object returned as
    it is."""
    import mitsuba as mi

    _ensure_registered()
    obj = mi.load_dict(d, **kwargs)
    return attach(obj) if isinstance(obj, mi.Scene) else obj

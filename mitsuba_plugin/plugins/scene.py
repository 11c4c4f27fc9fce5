"""Scene loading with the plugins registered and attached.

Mitsuba hands a scene's bounding sphere to its emitters in ``set_scene``, which Python emitters cannot
override; ``attach`` does that step for ``sh_envmap`` (``set_bounds(scene.bbox())``). ``load_file`` and
``load_dict`` are ``mi.load_file`` and ``mi.load_dict`` with ``register()`` first (once per variant) and
``attach`` after. ``load_file(path, bsdf_sampler="sh_bsdf")`` also wraps every BSDF of the scene in
``sh_bsdf`` (``wrap_bsdfs``: XML rewriting) before loading it.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET

_registered: set[str] = set()


def _ensure_registered() -> None:
    import mitsuba as mi

    from .. import register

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


#: BSDF samplers ``load_file`` can wrap a scene's BSDFs in.
BSDF_SAMPLERS = ("sh_bsdf",)


def _property_element(name: str, value) -> ET.Element:
    if isinstance(value, bool):
        tag, text = "boolean", "true" if value else "false"
    elif isinstance(value, int):
        tag, text = "integer", str(value)
    elif isinstance(value, float):
        tag, text = "float", repr(value)
    elif isinstance(value, str):
        tag, text = "string", value
    else:
        raise ValueError(f"bsdf_options: {name} = {value!r} is not a bool, int, float or string")
    return ET.Element(tag, {"name": name, "value": text})


def wrap_bsdfs(xml_text: str, sampler: str = "sh_bsdf", options: dict | None = None) -> str:
    """The scene XML with every BSDF that is a child of a ``<shape>`` or of the ``<scene>`` itself
    (one referenced by id) wrapped: ``<bsdf type="sampler" id="its id"> options <bsdf ...original.../>
    </bsdf>``. The id moves to the wrapper, so ``<ref>``s reach the wrapper; BSDFs nested in other BSDFs
    (``twosided``'s child, say) are wrapped only through their parent, and BSDFs of already wrapped
    ones, of other plugins' children and of included files are left alone."""
    if sampler not in BSDF_SAMPLERS:
        raise ValueError(f"bsdf_sampler: {sampler!r} is not one of {BSDF_SAMPLERS}")
    root = ET.fromstring(xml_text)
    parents = [root] + [e for e in root.iter("shape")]
    for parent in parents:
        for k, child in enumerate(list(parent)):
            if child.tag != "bsdf" or child.get("type") == sampler:
                continue
            wrapper = ET.Element("bsdf", {"type": sampler})
            if "id" in child.attrib:
                wrapper.set("id", child.attrib.pop("id"))
            for name, value in (options or {}).items():
                wrapper.append(_property_element(name, value))
            wrapper.append(child)
            parent.remove(child)
            parent.insert(k, wrapper)
    return ET.tostring(root, encoding="unicode")


def load_file(path, bsdf_sampler: str | None = None, bsdf_options: dict | None = None, **params):
    """``mi.load_file(path, **params)`` with the plugins registered for the active variant and the scene
    attached. ``params`` fill the scene's ``<default>`` parameters (``spp=4``, ``emitter="envmap"``, ...).

    ``bsdf_sampler="sh_bsdf"`` wraps every BSDF of the scene file in ``sh_bsdf`` (see ``wrap_bsdfs``),
    with ``bsdf_options`` (``{"order": 32}``, ...) as the wrapper's properties; the rewritten scene is
    loaded from a string with the scene's folder first on the file resolver, so includes and maps
    resolve as they do for the file itself."""
    import mitsuba as mi

    _ensure_registered()
    path = os.fspath(path)
    if bsdf_sampler is None:
        if bsdf_options:
            raise ValueError("bsdf_options: given without a bsdf_sampler")
        return attach(mi.load_file(path, **params))
    with open(path, encoding="utf-8") as f:
        text = wrap_bsdfs(f.read(), bsdf_sampler, bsdf_options)
    thread = mi.Thread.thread()
    saved = mi.FileResolver(mi.file_resolver())
    resolver = mi.FileResolver(saved)
    resolver.prepend(os.path.dirname(os.path.abspath(path)))
    thread.set_file_resolver(resolver)
    try:
        return attach(mi.load_string(text, **params))
    finally:
        thread.set_file_resolver(saved)


def load_dict(d: dict, **kwargs):
    """``mi.load_dict(d)`` with the plugins registered; a scene is attached, any other object returned as
    it is."""
    import mitsuba as mi

    _ensure_registered()
    obj = mi.load_dict(d, **kwargs)
    return attach(obj) if isinstance(obj, mi.Scene) else obj

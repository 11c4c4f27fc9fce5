"""Scene loading with the plugins registered and attached.

Mitsuba hands a scene's bounding sphere to its emitters in ``set_scene``, which Python emitters cannot
override; ``attach`` does that step for ``sh_envmap`` (``set_bounds(scene.bbox())``). ``load_file`` and
``load_dict`` are ``mi.load_file`` and ``mi.load_dict`` with ``register()`` first (once per variant) and
``attach`` after. ``load_file(path, bsdf_sampler="sh_bsdf")`` also wraps every BSDF of the scene in
``sh_bsdf`` (``wrap_bsdfs``: XML rewriting) before loading it. ``swap_environment`` and ``set_film_size``
rewrite any scene's environment emitter and film, so that the report can compare samplers on a scene
written without this project's ``<default>`` parameters (a user's own).
"""

from __future__ import annotations

import os
import re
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


#: The properties of Mitsuba's ``envmap`` that ``sh_envmap`` takes over: its radiance is a nested
#: ``envmap`` of the same map, scale and transform, and both are chosen by the scene's emitter sampling
#: with the same ``sampling_weight``.
ENVIRONMENT_SHARED = ("filename", "scale", "to_world", "sampling_weight")
#: Properties that only one of the two emitters has; a swap drops them.
ENVIRONMENT_OWN = ("mis_compensation", "method", "order", "depth", "epsilon", "product_bins", "product_cells",
                   "compensation", "bsphere_center", "bsphere_radius")
ENVIRONMENT_TYPES = ("envmap", "sh_envmap")


def _resolved(root: ET.Element, value: str, params: dict | None) -> str | None:
    """``value``, with a ``$name`` looked up in ``params`` (the scene's parameters as given) and then in
    the scene's ``<default>``s; ``None`` where neither has it."""
    if not value.startswith("$"):
        return value
    if value[1:] in (params or {}):
        return str(params[value[1:]])
    return next((d.get("value") for d in root.iter("default") if d.get("name") == value[1:]), None)


def _value_of(root: ET.Element, element: ET.Element, what: str, source: str, params: dict | None = None) -> str:
    """An element's ``value`` (``_resolved``); a ``ValueError`` naming ``what`` where a ``$name`` is unknown."""
    value = _resolved(root, element.get("value", ""), params)
    if value is None:
        raise ValueError(f"scene: {source}: {what} is {element.get('value')!r}, and the scene has no <default> for it")
    return value


def _snake_case(name: str) -> str:
    """A property name as Mitsuba 3 spells it: scenes of format versions before 3 write camelCase
    (``toWorld``), which Mitsuba upgrades on loading."""
    return re.sub(r"(?<=[a-z])([A-Z])", lambda m: "_" + m.group(1).lower(), name)


def _parse(xml_text: str, source: str) -> ET.Element:
    try:
        return ET.fromstring(xml_text)
    except ET.ParseError as e:
        raise ValueError(f"scene: {source} is not well-formed XML ({e}); Mitsuba's own parser may accept it, "
                         "the report's rewriting does not (a '--' inside a comment, say)") from None


def swap_environment(xml_text: str, emitter_type: str, properties: dict | None = None, source: str = "the scene") -> str:
    """The scene XML with its environment emitter (its one ``<emitter type="envmap">`` or
    ``"sh_envmap"``, in the file itself) replaced by one of ``emitter_type`` with the old one's
    ``ENVIRONMENT_SHARED`` properties (and ``id``) and ``properties`` (``{"mis_compensation": True}``,
    ``{"method": "product"}``, ...). A ``ValueError`` names ``source`` where the scene has no such
    emitter or several, or where the emitter has a property the other type would not render alike."""
    if emitter_type not in ENVIRONMENT_TYPES:
        raise ValueError(f"emitter_type: {emitter_type!r} is not one of {ENVIRONMENT_TYPES}")
    root = _parse(xml_text, source)
    found = [(parent, k, child) for parent in root.iter() for k, child in enumerate(list(parent))
             if child.tag == "emitter" and child.get("type") in ENVIRONMENT_TYPES]
    if len(found) != 1:
        where = " (an emitter in an <include>d file is not seen: move it into the scene file)" if (
            not found and any(True for _ in root.iter("include"))) else ""
        raise ValueError(f"scene: {source} has {len(found)} emitters of type envmap or sh_envmap{where}; "
                         "comparing environment samplers needs exactly one")
    parent, k, old = found[0]
    new = ET.Element("emitter", {"type": emitter_type, **({"id": old.get("id")} if old.get("id") else {})})
    for child in old:
        name = _snake_case(child.get("name") or "")
        if name in ENVIRONMENT_SHARED:
            new.append(child)
        elif name not in ENVIRONMENT_OWN:
            raise ValueError(f"scene: {source}: the environment emitter's property {name!r} has no counterpart in "
                             f"{emitter_type} (it takes {', '.join(ENVIRONMENT_SHARED)}); remove it to compare")
    if not any(c.get("name") == "filename" for c in new):
        raise ValueError(f"scene: {source}: the environment emitter has no filename")
    for name, value in (properties or {}).items():
        new.append(_property_element(name, value))
    parent.remove(old)
    parent.insert(k, new)
    return ET.tostring(root, encoding="unicode")


def set_film_size(xml_text: str, longest: int, source: str = "the scene", params: dict | None = None) -> str:
    """The scene XML with every sensor's film scaled so that its longer side is ``longest`` pixels (the
    aspect ratio kept; Mitsuba's default 768 x 576 where the film gives no size; a ``$name`` size read
    from ``params``, else from the scene's ``<default>``). A crop window is a ``ValueError`` naming
    ``source``: it would not scale with the film."""
    if isinstance(longest, bool) or not isinstance(longest, int) or longest < 1:
        raise ValueError(f"longest: {longest!r} must be a positive integer")
    root = _parse(xml_text, source)
    films = [f for sensor in root.iter("sensor") for f in sensor.iter("film")]
    if not films:
        raise ValueError(f"scene: {source} has no <sensor> with a <film>")
    for film in films:
        size = {"width": 768, "height": 576}
        for child in list(film):
            name = child.get("name", "")
            if name.startswith("crop_"):
                raise ValueError(f"scene: {source}: the film's {name} (a crop window) cannot be scaled; remove it to compare")
            if name in size:
                size[name] = int(_value_of(root, child, f"the film's {name}", source, params))
                film.remove(child)
        scale = longest / max(size.values())
        for name in ("width", "height"):
            film.append(ET.Element("integer", {"name": name, "value": str(max(1, round(size[name] * scale)))}))
    return ET.tostring(root, encoding="unicode")


def integrator_max_depth(xml_text: str, params: dict | None = None, source: str = "the scene") -> int:
    """The ``max_depth`` of the scene's own integrator (a ``$name`` read from ``params``, else from its
    ``<default>``); Mitsuba's default, -1 (no limit), where the scene names no integrator or no depth."""
    root = _parse(xml_text, source)
    for integrator in root.findall("integrator"):
        for child in integrator:
            if _snake_case(child.get("name") or "") == "max_depth":
                return int(_value_of(root, child, "the integrator's max_depth", source, params))
    return -1


def named_files(xml_text: str, folder: str, params: dict | None = None, source: str = "the scene") -> list[str]:
    """The existing files that the scene's ``filename`` properties name (maps, meshes, textures),
    relative to ``folder`` unless absolute, a ``$name`` read as ``_resolved`` does (left out where
    unknown), each once."""
    root = _parse(xml_text, source)
    names = [_resolved(root, e.get("value", ""), params) for e in root.iter("string") if e.get("name") == "filename"]
    paths = [n if os.path.isabs(n) else os.path.join(folder, n) for n in names if n]
    return list(dict.fromkeys(p for p in paths if os.path.isfile(p)))


def load_string(xml_text: str, folder: str, **params):
    """``mi.load_string(xml_text, **params)`` with ``folder`` first on the file resolver (so that a
    rewritten scene's maps, meshes and includes resolve as they do for its file), the plugins registered
    and the scene attached."""
    import mitsuba as mi

    _ensure_registered()
    thread = mi.Thread.thread()
    saved = mi.FileResolver(mi.file_resolver())
    resolver = mi.FileResolver(saved)
    resolver.prepend(os.path.abspath(folder))
    thread.set_file_resolver(resolver)
    try:
        return attach(mi.load_string(xml_text, **params))
    finally:
        thread.set_file_resolver(saved)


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
    return load_string(text, os.path.dirname(os.path.abspath(path)), **params)


def load_dict(d: dict, **kwargs):
    """``mi.load_dict(d)`` with the plugins registered; a scene is attached, any other object returned as
    it is."""
    import mitsuba as mi

    _ensure_registered()
    obj = mi.load_dict(d, **kwargs)
    return attach(obj) if isinstance(obj, mi.Scene) else obj

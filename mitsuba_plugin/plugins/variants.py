"""One Python plugin class per Mitsuba variant (``mi.Emitter`` and ``mi.BSDF`` differ per variant)."""

from __future__ import annotations

_classes: dict[tuple[str, str], type] = {}


def variant_class(name: str, base: type, methods: type) -> type:
    """The subclass ``name`` of ``base`` (the active variant's ``mi.Emitter`` or ``mi.BSDF``) with the
    methods of ``methods``, made once per variant. nanobind classes take a single base, so the methods
    are copied onto the subclass rather than inherited from ``methods``."""
    import mitsuba as mi

    key = (name, mi.variant())
    if key not in _classes:
        attrs = {k: v for k, v in vars(methods).items() if not k.startswith("__") or k == "__init__"}
        _classes[key] = type(name, (base,), attrs)
    return _classes[key]

"""Mitsuba's lat-long convention (``envmap``'s): directions of ``(theta, phi)`` and of texel centres,
and the lat-long coordinates of directions. Shared by the plugins, the numpy face and the tools."""

from __future__ import annotations

import numpy as np


def direction(theta, phi) -> np.ndarray:
    """Emitter-frame direction(s) ``(..., 3)`` of polar angle ``theta`` and azimuth ``phi`` (arrays
    broadcast): Mitsuba's ``envmap`` convention ``(sin phi sin theta, cos theta, -cos phi sin theta)``."""
    theta, phi = np.broadcast_arrays(theta, phi)
    st = np.sin(theta)
    return np.stack([np.sin(phi) * st, np.cos(theta), -np.cos(phi) * st], axis=-1)


def latlong_directions(height: int, width: int) -> np.ndarray:
    """Emitter-frame directions ``(H, W, 3)`` of texel centres (Mitsuba's ``envmap`` convention)."""
    v = (np.arange(height) + 0.5) / height
    u = (np.arange(width) + 0.5) / width
    return direction(v[:, None] * np.pi, u[None, :] * 2 * np.pi)


def directions_to_latlong(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lat-long ``(u, v)`` in ``[0,1]^2`` of emitter-frame directions ``(n, 3)``: the inverse of
    ``latlong_directions``' mapping (Mitsuba's ``envmap`` convention)."""
    theta = np.arccos(np.clip(d[:, 1], -1.0, 1.0))
    phi = np.mod(np.arctan2(d[:, 0], -d[:, 2]), 2 * np.pi)
    return phi / (2 * np.pi), theta / np.pi

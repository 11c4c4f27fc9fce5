"""Environment maps the project makes itself, in Mitsuba's lat-long layout (``(H, W, 3)`` float32 RGB).

* ``blocky_map``: the seed paper's test case (its Fig. 2): constant blocks with hard edges on a black
  background, so that a low-order SH reconstruction rings strongly negative.
* ``sun_sky_map``: a smooth sky with a small sun ``ratio`` times brighter than the sky's mean; the
  default ``ratio`` gives a dynamic range above 1e4.
"""

from __future__ import annotations

import numpy as np


def latlong_directions(height: int, width: int) -> np.ndarray:
    """Emitter-frame directions ``(H, W, 3)`` of texel centres (Mitsuba's ``envmap`` convention)."""
    v = (np.arange(height) + 0.5) / height
    u = (np.arange(width) + 0.5) / width
    theta = v[:, None] * np.pi
    phi = u[None, :] * 2 * np.pi
    st = np.sin(theta)
    return np.stack(
        [np.sin(phi) * st, np.broadcast_to(np.cos(theta), (height, width)), -np.cos(phi) * st], axis=-1
    )


def blocky_map(height: int = 64, width: int = 128) -> np.ndarray:
    """Blocks of constant radiance on black: hard discontinuities, zero over about half the sphere."""
    img = np.zeros((height, width, 3), np.float32)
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
    sun = np.array([np.sin(sun_phi) * np.sin(sun_theta), np.cos(sun_theta), -np.cos(sun_phi) * np.sin(sun_theta)])
    cos_sun = np.clip(d @ sun, -1.0, 1.0)
    sky = np.where(up > 0, 0.4 + 0.6 * (1 - up) ** 2 + 0.8 * np.exp(-(1 - cos_sun) * 8), 0.05)
    rgb = sky[..., None] * np.array([0.55, 0.75, 1.0])
    ground = up <= 0
    rgb[ground] = 0.03 * np.array([0.6, 0.5, 0.4])
    disk = np.arccos(cos_sun) < sun_radius
    rgb[disk] = ratio * sky.mean() * np.array([1.0, 0.95, 0.85])
    return rgb.astype(np.float32)

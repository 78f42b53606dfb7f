"""Colours of the synthetic world, each a pure function of where a ray lands.

* soil: hashed value noise in world coordinates (x, y), so it is the same from every viewpoint
  (on uneven ground also shaded by the ground's normal, :func:`soil_relief_shade`);
* plants: a function of the primitive's id and of the point on it (per-leaf shade, midrib and
  veins in the leaf's own coordinates, Lambert shading from a fixed sun on the surface normal);
* sky: a function of the ray direction only (with clouds on the plane at infinity).
"""

from __future__ import annotations

import numpy as np

from jaxcomp.data.synth.world import World

_SUN = np.array([0.45, -0.35, 0.82]) / np.linalg.norm([0.45, -0.35, 0.82])


def _hash01(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice hash to [0, 1) (uint32 arithmetic wraps by design)."""
    h = (ix.astype(np.int64) & 0xFFFFFFFF).astype(np.uint32) * np.uint32(0x8DA6B343)
    h ^= (iy.astype(np.int64) & 0xFFFFFFFF).astype(np.uint32) * np.uint32(0xD8163841)
    h ^= np.uint32((int(seed) * 0xCB1AB31F) & 0xFFFFFFFF)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0x5BD1E995)
    h ^= h >> np.uint32(15)
    return h.astype(np.float64) * (1.0 / 2**32)


def _value_noise(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] with unit lattice spacing (quintic interpolation)."""
    fx, fy = np.floor(x), np.floor(y)
    tx, ty = x - fx, y - fy
    tx = tx * tx * tx * (tx * (tx * 6 - 15) + 10)
    ty = ty * ty * ty * (ty * (ty * 6 - 15) + 10)
    ix, iy = fx.astype(np.int64), fy.astype(np.int64)
    a = _hash01(ix, iy, seed)
    b = _hash01(ix + 1, iy, seed)
    c = _hash01(ix, iy + 1, seed)
    d = _hash01(ix + 1, iy + 1, seed)
    return (a + (b - a) * tx) + ((c + (d - c) * tx) - (a + (b - a) * tx)) * ty


def soil_colour(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Soil colour at world points (x, y): a pure function of the point.

    Args:
      x: (...) float64 world x [m].
      y: (...) float64 world y [m].
      seed: texture seed.

    Returns:
      (..., 3) float64 RGB in [0, 1].
    """
    n1 = _value_noise(x / 0.9, y / 0.9, seed)
    n2 = _value_noise(x / 0.23 + 17.0, y / 0.23, seed + 1)
    n3 = _value_noise(x / 0.07, y / 0.07 + 5.0, seed + 2)
    moist = n1 * 0.6 + n2 * 0.4
    # Dry clods (light) versus moist soil (dark), plus fine grain.
    base = np.array([0.50, 0.39, 0.28])
    dark = np.array([0.30, 0.22, 0.15])
    t = np.clip(moist * 1.3 - 0.15, 0, 1)[..., None]
    col = base * (1 - t) + dark * t
    col = col * (0.88 + 0.24 * n3[..., None])
    # Occasional residue (straw) patches.
    straw = np.clip((_value_noise(x / 0.16, y / 0.09, seed + 3) - 0.86) * 5, 0, 1)[..., None]
    col = col * (1 - straw) + np.array([0.62, 0.55, 0.38]) * straw
    return np.clip(col, 0, 1)


def soil_relief_shade(normal: np.ndarray) -> np.ndarray:
    """Brightness factor of soil with upward unit normals (..., 3) under the fixed sun.

    Lambert with an ambient term, relative to flat ground so that the uneven world's soil is
    as bright on average as the flat one's: (0.35 + 0.65 max(n . sun, 0)) / (0.35 + 0.65 sun_z).
    Slopes facing the sun brighten, those facing away darken: the relief shows in the image.
    """
    lam = 0.35 + 0.65 * np.maximum(normal @ _SUN, 0.0)
    return lam / (0.35 + 0.65 * _SUN[2])


def sky_colour(d: np.ndarray, seed: int = 0) -> np.ndarray:
    """Sky colour for world ray directions d (..., 3): a function of direction only."""
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    e = np.clip(d[..., 2], 0, 1)
    horizon = np.array([0.82, 0.86, 0.90])
    zenith = np.array([0.32, 0.52, 0.84])
    t = np.sqrt(e)[..., None]
    col = horizon * (1 - t) + zenith * t
    # Clouds: noise on the plane at infinity (direction-only, like the sky itself).
    ez = np.maximum(d[..., 2], 0.05)
    u, v = d[..., 0] / ez, d[..., 1] / ez
    c = 0.65 * _value_noise(u * 1.3, v * 1.3, seed + 11)
    c = c + 0.35 * _value_noise(u * 4, v * 4, seed + 12)
    cloud = np.clip((c - 0.5) * 2.5, 0, 1)[..., None] * np.clip(e * 6, 0, 1)[..., None]
    return col * (1 - 0.8 * cloud) + 0.96 * 0.8 * cloud


def _prim_shading(world: World, prim: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Colours of hit points p (P, 3) on primitives prim (P,): a function of (id, point)."""
    ns = world.n_stalks
    col = world.prim_shade[prim].copy()
    is_stalk = prim < ns
    if np.any(is_stalk):
        i = prim[is_stalk]
        q = p[is_stalk]
        rel = q[:, :2] - world.stalk_xy[i]
        on_cap = q[:, 2] >= world.stalk_z[i, 1] - 1e-9
        n = np.concatenate([rel, np.zeros((len(i), 1))], -1)
        n[on_cap] = [0.0, 0.0, 1.0]
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        lam = 0.55 + 0.45 * np.abs(n @ _SUN)
        # Node rings along the stalk (a function of height only).
        ring = 1.0 - 0.1 * (np.cos(q[:, 2] * 2 * np.pi / 0.14 + i) > 0.95)
        col[is_stalk] *= (lam * ring)[:, None]
    if np.any(~is_stalk):
        i = prim[~is_stalk] - ns
        q = np.einsum("pij,pj->pi", world.leaf_M[i], p[~is_stalk] - world.leaf_center[i])
        # Ellipsoid normal: gradient of |M (p - c)|^2, i.e. M^T q.
        n = np.einsum("pji,pj->pi", world.leaf_M[i], q)
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        lam = 0.5 + 0.5 * np.abs(n @ _SUN)
        a, b = q[:, 0], q[:, 1]
        midrib = np.clip(1.0 - np.abs(b) / 0.09, 0, 1)
        veins = 0.5 + 0.5 * np.cos(2 * np.pi * (a * 6.0 - np.abs(b) * 2.0))
        tip = np.clip((a - 0.55) / 0.45, 0, 1)  # lighter, yellower tips
        shade = col[~is_stalk] * (0.9 + 0.1 * veins)[:, None]
        shade = shade + midrib[:, None] * np.array([0.14, 0.16, 0.08])
        shade = shade + tip[:, None] * np.array([0.10, 0.06, 0.0])
        col[~is_stalk] = shade * lam[:, None]
    return np.clip(col, 0, 1)

"""A synthetic crop-row world, rendered by exact analytic ray casting (the project's test world).

The world (world z up, metres):

* a flat soil plane z = 0 whose colour is a pure function of the world point (x, y) (hashed value
  noise in world coordinates), so it is the same from every viewpoint;
* plant rows along world +x at y = (k + 1/2) * 0.76 m, so the robot's row gap is centred on
  y = 0. Each plant is a vertical truncated cone (the stalk, with a top cap) and thin tilted
  ellipsoids (the leaves); their size and count grow with the crop stage. A primitive's colour
  is a pure function of its id and of the point on it (per-leaf shade, midrib and veins in the
  leaf's own coordinates, Lambert shading from a fixed sun on the surface normal);
* a sky whose colour is a function of the ray direction only (depth 0).

``render_view`` casts one ray per pixel centre (OpenCV camera axes, pixel centres at integer
coordinates) and intersects it exactly with the plane, the cones and the ellipsoids. Depth is
the z-depth along the optical axis; it is 0 for the sky and for anything outside
``depth_range`` (those pixels are still coloured). The renderer is vectorised numpy: primitives
are culled by their bounding sphere against the frustum, sorted front to back and processed in
chunks; each primitive is tested only against the pixels of its screen-space bounding box that
the z-buffer has not already closed nearer than the primitive's bounding sphere.

The robot drives along the row gap under the skid-steer model (REFERENCE.md)
x' = mu v cos(theta), y' = mu v sin(theta), theta' = eta omega, with the TRUE mu and eta of the
config. Commands (v, omega) are piecewise constant at 20 Hz, chosen by a small row-keeping
controller plus smooth random variation, and the state is integrated exactly (circular arcs).
Terrain roll, pitch and a vertical bob (smooth random, that no kinematic model predicts) are
added to the base pose. T_world_camera = T_world_base @ T_base_camera.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from jaxcomp.data.sequence import SequenceMeta, SequenceWriter

__all__ = [
    "ROW_SPACING",
    "STAGE_PARAMS",
    "StageParams",
    "World",
    "SynthConfig",
    "Trajectory",
    "make_world",
    "render_view",
    "synth_intrinsics",
    "synth_T_base_camera",
    "simulate_trajectory",
    "world_for",
    "integrate_skid_steer",
    "generate_sequence",
]

ROW_SPACING = 0.76  # m between crop rows
CMD_RATE_HZ = 20.0  # operator command rate (TerraSentia /motion_command)
# TerraSentia ZED 2 left camera at 832x468 (REFERENCE.md).
ZED_SIZE = (832, 468)
ZED_K = np.array([[342.686, 0.0, 407.893], [0.0, 342.686, 221.789], [0.0, 0.0, 1.0]])
_SUN = np.array([0.45, -0.35, 0.82]) / np.linalg.norm([0.45, -0.35, 0.82])
# Geometry nearer than this to the camera plane is not rendered (the clearance around the
# robot's path keeps every primitive much further away).
_NEAR = 0.01


@dataclass(frozen=True)
class StageParams:
    """Plant geometry of one crop stage (ranges are uniform (min, max) draws).

    Attributes:
      height: stalk height [m].
      n_leaves: leaves per plant (min, max inclusive).
      leaf_length: leaf length [m].
      leaf_width: leaf width [m].
      leaf_elevation_deg: angle of the leaf axis above horizontal [deg].
      stalk_radius: stalk base radius [m].
      spacing: mean distance between plants along a row [m].
    """

    height: tuple[float, float]
    n_leaves: tuple[int, int]
    leaf_length: tuple[float, float]
    leaf_width: tuple[float, float]
    leaf_elevation_deg: tuple[float, float]
    stalk_radius: tuple[float, float]
    spacing: float


STAGE_PARAMS: dict[str, StageParams] = {
    "early": StageParams((0.12, 0.25), (3, 5), (0.08, 0.18), (0.02, 0.035), (25, 60),
                         (0.004, 0.006), 0.17),
    "middle": StageParams((0.5, 0.9), (6, 8), (0.25, 0.45), (0.04, 0.06), (10, 45),
                          (0.008, 0.011), 0.18),
    "late": StageParams((1.6, 2.3), (10, 13), (0.45, 0.8), (0.06, 0.09), (-10, 35),
                        (0.012, 0.016), 0.18),
}  # fmt: skip


@dataclass(frozen=True, eq=False)
class World:
    """Analytic primitives of a crop field.

    Attributes:
      stage: crop stage.
      seed: the seed it was made from.
      stalk_xy: (S, 2) float64 stalk axis positions.
      stalk_z: (S, 2) float64 bottom and top heights.
      stalk_r: (S, 2) float64 bottom and top radii.
      leaf_center: (L, 3) float64 ellipsoid centres.
      leaf_M: (L, 3, 3) float64 maps (p - centre) to the unit sphere: diag(1/axes) @ R^T.
      leaf_axes: (L, 3) float64 semi-axes (length/2, width/2, thickness/2).
      sphere_center: (S + L, 3) float64 bounding spheres (stalks first, then leaves).
      sphere_radius: (S + L,) float64.
      prim_corners: (S + L, 8, 3) float64 corners of each primitive's oriented bounding box.
      prim_shade: (S + L, 3) float64 base colour of each primitive.
      soil_seed: seed of the soil texture hash.
    """

    stage: str
    seed: int
    stalk_xy: np.ndarray
    stalk_z: np.ndarray
    stalk_r: np.ndarray
    leaf_center: np.ndarray
    leaf_M: np.ndarray
    leaf_axes: np.ndarray
    sphere_center: np.ndarray
    sphere_radius: np.ndarray
    prim_corners: np.ndarray
    prim_shade: np.ndarray
    soil_seed: int

    @property
    def n_stalks(self) -> int:
        return len(self.stalk_xy)

    @property
    def n_leaves(self) -> int:
        return len(self.leaf_center)


def _segment_distance(p: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance in xy from points p (..., 2) to the polyline path (P, 2)."""
    if len(path) == 1:
        return np.linalg.norm(p - path[0], axis=-1)
    a, b = path[:-1], path[1:]
    ab = b - a
    ap = p[..., None, :] - a
    t = np.clip(np.sum(ap * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0, 1)
    d = np.linalg.norm(ap - t[..., None] * ab, axis=-1)
    return d.min(axis=-1)


def make_world(
    stage: str,
    seed: int = 0,
    x_range: tuple[float, float] = (-3.0, 40.0),
    rows_each_side: int = 8,
    clear_path: np.ndarray | None = None,
    clearance: float = 0.22,
    clear_height: float = 0.75,
    headlands: tuple[tuple[float, float], ...] = (),
) -> World:
    """Builds a deterministic crop field.

    Args:
      stage: "early", "middle" or "late".
      seed: world seed (same seed, same field).
      x_range: (min, max) extent of the rows along world x [m].
      rows_each_side: rows on each side of the gap centred at y = 0.
      clear_path: optional (P, 2) float xy polyline the robot drives along; stalks within
        ``clearance`` + 0.08 m of it are removed and leaves shortened so that no leaf below
        ``clear_height`` comes within ``clearance`` of it (the camera never enters a leaf).
        Default: the line y = 0.
      clearance: free half-width around the path [m].
      clear_height: height [m] above which leaves may reach over the path (late stage canopy).
      headlands: (x_min, x_max) intervals without plants (bare soil across all rows).

    Returns:
      The World.
    """
    if stage not in STAGE_PARAMS:
        raise ValueError(f"unknown stage {stage!r} (expected early, middle or late)")
    sp = STAGE_PARAMS[stage]
    rng = np.random.default_rng([int(seed), 1])
    x0, x1 = float(x_range[0]), float(x_range[1])
    if clear_path is None:
        clear_path = np.array([[x0 - 1.0, 0.0], [x1 + 1.0, 0.0]])
    clear_path = np.asarray(clear_path, dtype=np.float64)

    # Plants: jittered positions along each row.
    xs, ys = [], []
    for k in range(-rows_each_side, rows_each_side):
        y_row = (k + 0.5) * ROW_SPACING
        n = int((x1 - x0) / sp.spacing)
        x = x0 + (np.arange(n) + 0.5 + rng.uniform(-0.3, 0.3, n)) * sp.spacing
        xs.append(x)
        ys.append(y_row + rng.normal(0, 0.012, n))
    px, py = np.concatenate(xs), np.concatenate(ys)
    keep = _segment_distance(np.stack([px, py], -1), clear_path) > clearance + 0.08
    for h0, h1 in headlands:
        keep &= (px < h0) | (px > h1)
    px, py = px[keep], py[keep]
    n_pl = len(px)
    h = rng.uniform(*sp.height, n_pl)
    r0 = rng.uniform(*sp.stalk_radius, n_pl)
    stalk_xy = np.stack([px, py], -1)
    stalk_z = np.stack([np.full(n_pl, -0.02), h], -1)  # base below ground: no bottom cap seen
    stalk_r = np.stack([r0, 0.45 * r0], -1)

    # Leaves: alternate sides of the stalk (as in maize), attached between 0.12 h and 0.95 h.
    n_lv = rng.integers(sp.n_leaves[0], sp.n_leaves[1] + 1, n_pl)
    plant = np.repeat(np.arange(n_pl), n_lv)
    j = np.concatenate([np.arange(m) for m in n_lv])
    frac = (j + 0.5) / n_lv[plant]
    z_att = h[plant] * (0.12 + 0.83 * frac + rng.uniform(-0.03, 0.03, len(plant)))
    phi0 = rng.uniform(0, 2 * np.pi, n_pl)
    phi = phi0[plant] + np.pi * j + rng.normal(0, 0.35, len(plant))
    # Lower leaves are longer than the top ones, as on a real stalk.
    length = rng.uniform(*sp.leaf_length, len(plant)) * (1.15 - 0.45 * frac)
    width = rng.uniform(*sp.leaf_width, len(plant))
    elev = np.deg2rad(rng.uniform(*sp.leaf_elevation_deg, len(plant)))
    roll = rng.normal(0, 0.5, len(plant))
    att = np.stack([px[plant], py[plant], z_att], -1)
    axis = np.stack([np.cos(phi) * np.cos(elev), np.sin(phi) * np.cos(elev), np.sin(elev)], -1)
    # Shorten leaves until every point of the midrib below clear_height is clear of the path
    # (and above the ground).
    s = np.linspace(0.0, 1.0, 9)
    d_att = _segment_distance(att[:, :2], clear_path)
    near_path = d_att < length + clearance + width  # only these can reach the path
    bad = np.zeros(len(att), bool)
    for _ in range(12):
        cand = np.nonzero(near_path)[0]
        pts = att[cand, None, :] + (length[cand, None, None] * s[None, :, None]) * axis[cand, None]
        low = pts[..., 2] < clear_height
        d = _segment_distance(pts[..., :2], clear_path)
        bad[:] = False
        bad[cand] = np.any(low & (d < clearance + width[cand, None] / 2), axis=1)
        bad |= (att[:, 2] + length * axis[:, 2]) < 0.02
        if not np.any(bad):
            break
        length = np.where(bad, length * 0.8, length)
    keep_leaf = ~bad & (length > width)  # drop leaves shortened to stubs
    att, axis, length, width, roll = att[keep_leaf], axis[keep_leaf], length[keep_leaf], \
        width[keep_leaf], roll[keep_leaf]  # fmt: skip
    n_leaf = len(att)
    # Leaf frame: e1 along the leaf, e2 across it (horizontal-ish, rolled), e3 its normal.
    e1 = axis
    side = np.cross(np.array([0.0, 0.0, 1.0]), e1)
    side /= np.linalg.norm(side, axis=-1, keepdims=True)
    up = np.cross(e1, side)
    e2 = np.cos(roll)[:, None] * side + np.sin(roll)[:, None] * up
    e3 = np.cross(e1, e2)
    R = np.stack([e1, e2, e3], -1)  # columns: leaf axes in world
    axes = np.stack([length / 2, width / 2, np.full(n_leaf, 0.002)], -1)
    center = att + axis * (length / 2)[:, None]
    M = np.swapaxes(R, -1, -2) / axes[:, :, None]
    # Oriented bounding boxes (8 corners) give tight screen boxes for long thin primitives.
    sgn = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], np.float64)
    leaf_corners = center[:, None, :] + np.einsum("lij,lcj->lci", R, sgn * axes[:, None, :])
    r_max = stalk_r.max(-1)
    lo = np.stack([px - r_max, py - r_max, stalk_z[:, 0]], -1)
    hi = np.stack([px + r_max, py + r_max, stalk_z[:, 1]], -1)
    stalk_corners = lo[:, None, :] + (sgn[None] + 1) / 2 * (hi - lo)[:, None, :]

    s_center = np.concatenate(
        [np.stack([px, py, (stalk_z[:, 0] + stalk_z[:, 1]) / 2], -1), center], 0
    )
    s_radius = np.concatenate(
        [np.hypot((stalk_z[:, 1] - stalk_z[:, 0]) / 2, stalk_r.max(-1)), axes.max(-1)], 0
    )
    # Per-primitive base colours: stalks yellow-green, leaves a range of greens.
    stalk_col = np.stack([rng.uniform(0.42, 0.55, n_pl), rng.uniform(0.55, 0.65, n_pl),
                          rng.uniform(0.2, 0.28, n_pl)], -1)  # fmt: skip
    g = rng.uniform(0.0, 1.0, n_leaf)
    leaf_col = np.stack(
        [0.12 + 0.18 * g + rng.uniform(0, 0.06, n_leaf), 0.38 + 0.22 * g, 0.08 + 0.1 * g], -1
    )
    return World(
        stage=stage,
        seed=int(seed),
        stalk_xy=stalk_xy,
        stalk_z=stalk_z,
        stalk_r=stalk_r,
        leaf_center=center,
        leaf_M=M,
        leaf_axes=axes,
        sphere_center=s_center,
        sphere_radius=s_radius,
        prim_corners=np.concatenate([stalk_corners, leaf_corners], 0),
        prim_shade=np.concatenate([stalk_col, leaf_col], 0),
        soil_seed=int(rng.integers(0, 2**31 - 1)),
    )


# ------------------------------------------------------------------------------ textures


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


# ------------------------------------------------------------------------------- rendering


def _cone_hit(o: np.ndarray, d: np.ndarray, xy: np.ndarray, z: np.ndarray, r: np.ndarray):
    """Nearest positive hit of rays with capped vertical truncated cones.

    Side: (px - cx)^2 + (py - cy)^2 = (r0 + k (pz - z0))^2, z0 <= pz <= z1, k = (r1 - r0)/(z1 - z0),
    a quadratic in the ray parameter s; plus the top cap disc pz = z1, radius r1.

    Args:
      o: (3,) ray origin. d: (P, 3) ray directions. xy, z, r: (P, 2) per-pair cone parameters.

    Returns:
      (P,) float64 ray parameter of the nearest hit, inf where none.
    """
    k = (r[:, 1] - r[:, 0]) / (z[:, 1] - z[:, 0])
    ox, oy = o[0] - xy[:, 0], o[1] - xy[:, 1]
    R0 = r[:, 0] + k * (o[2] - z[:, 0])
    Rd = k * d[:, 2]
    A = d[:, 0] ** 2 + d[:, 1] ** 2 - Rd * Rd
    B = ox * d[:, 0] + oy * d[:, 1] - R0 * Rd
    C = ox * ox + oy * oy - R0 * R0
    disc = B * B - A * C
    ok = (disc >= 0) & (np.abs(A) > 1e-14)
    sq = np.sqrt(np.where(ok, disc, 0.0))
    A_safe = np.where(ok, A, 1.0)
    best = np.full(len(d), np.inf)
    for s in ((-B - sq) / A_safe, (-B + sq) / A_safe):
        pz = o[2] + s * d[:, 2]
        valid = ok & (s > 1e-9) & (pz >= z[:, 0]) & (pz <= z[:, 1]) & (R0 + Rd * s >= 0)
        best = np.where(valid & (s < best), s, best)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_cap = (z[:, 1] - o[2]) / d[:, 2]
    cx, cy = ox + s_cap * d[:, 0], oy + s_cap * d[:, 1]
    cap = np.isfinite(s_cap) & (s_cap > 1e-9) & (cx * cx + cy * cy <= r[:, 1] ** 2)
    return np.where(cap & (s_cap < best), s_cap, best)


def _ellipsoid_hit(o_local: np.ndarray, d_local: np.ndarray) -> np.ndarray:
    """Nearest positive hit of rays o + s d with the unit sphere (ellipsoid local coordinates).

    Args:
      o_local: (P, 3) origins, d_local: (P, 3) directions, both already mapped by leaf_M.

    Returns:
      (P,) float64 ray parameter, inf where none.
    """
    A = np.einsum("pi,pi->p", d_local, d_local)
    B = np.einsum("pi,pi->p", o_local, d_local)
    C = np.einsum("pi,pi->p", o_local, o_local) - 1.0
    disc = B * B - A * C
    ok = disc >= 0
    s = (-B - np.sqrt(np.where(ok, disc, 0.0))) / A
    return np.where(ok & (s > 1e-9), s, np.inf)


# The 12 edges of a box whose corners are indexed by sign bits (i, j, k) -> 4 i + 2 j + k.
_BOX_EDGES = np.array([(c, c | bit) for bit in (1, 2, 4) for c in range(8) if not c & bit])


def _bbox(corners_cam: np.ndarray, K: np.ndarray, W: int, H: int, near: float):
    """Conservative integer pixel bounding boxes of primitives from their box corners.

    A primitive lies inside its (convex) box, so its part at depth >= ``near`` lies inside the
    box clipped by the plane z = near, whose vertices are the corners in front of the plane and
    the points where box edges cross it. The extremes of their projections bound the image.

    Args:
      corners_cam: (P, 8, 3) box corners in camera coordinates.
      K: (3, 3) intrinsics. W, H: image size. near: clipping depth.

    Returns:
      u0, u1, v0, v1: (P,) int64 inclusive pixel bounds clipped to the image (u0 > u1 or
        v0 > v1: not visible), and z_min: (P,) float64 the smallest depth of the clipped box.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    z_c = corners_cam[..., 2]
    z_min = z_c.min(-1)
    u = fx * corners_cam[..., 0] / np.maximum(z_c, near) + cx
    v = fy * corners_cam[..., 1] / np.maximum(z_c, near) + cy
    u0, u1 = np.floor(u.min(-1)), np.ceil(u.max(-1))
    v0, v1 = np.floor(v.min(-1)), np.ceil(v.max(-1))
    clip = np.nonzero(z_min < near)[0]  # boxes crossing the near plane (few): clip them
    if len(clip):
        cc = corners_cam[clip]
        a, b = cc[:, _BOX_EDGES[:, 0]], cc[:, _BOX_EDGES[:, 1]]
        za, zb = a[..., 2], b[..., 2]
        cross = (za - near) * (zb - near) < 0
        t = np.where(cross, (near - za) / np.where(cross, zb - za, 1.0), 0.0)
        pts = np.concatenate([cc, a + t[..., None] * (b - a)], axis=1)  # (P, 20, 3)
        valid = np.concatenate([cc[..., 2] >= near, cross], axis=1)
        z = np.where(valid, np.maximum(pts[..., 2], near), 1.0)
        uc = fx * pts[..., 0] / z + cx
        vc = fy * pts[..., 1] / z + cy
        big = 1e9
        u0[clip] = np.floor(np.where(valid, uc, big).min(-1))
        u1[clip] = np.ceil(np.where(valid, uc, -big).max(-1))
        v0[clip] = np.floor(np.where(valid, vc, big).min(-1))
        v1[clip] = np.ceil(np.where(valid, vc, -big).max(-1))
        z_min[clip] = np.where(valid, pts[..., 2], np.inf).min(-1)
    u0, v0 = np.clip(u0, 0, W), np.clip(v0, 0, H)
    u1, v1 = np.clip(u1, -1, W - 1), np.clip(v1, -1, H - 1)
    return u0.astype(np.int64), u1.astype(np.int64), v0.astype(np.int64), v1.astype(np.int64), z_min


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


def render_view(
    world: World,
    K: np.ndarray,
    T_world_camera: np.ndarray,
    width: int,
    height: int,
    depth_range: tuple[float, float] = (0.2, 20.0),
    supersample: int = 1,
    pair_chunk: int = 100_000,
    cull: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Ray-casts one view of the world.

    Args:
      world: the World.
      K: (3, 3) float pinhole intrinsics (pixel centres at integer coordinates).
      T_world_camera: (4, 4) float camera-to-world pose, OpenCV camera axes.
      width: image width [px].
      height: image height [px].
      depth_range: (min, max) metres; depths outside it are reported as 0 (still coloured).
      supersample: odd factor s >= 1; colours are the mean of s x s samples per pixel (depth is
        the centre sample's, which is the pixel-centre ray). 1 = exact, no anti-aliasing.
      pair_chunk: work-size of one batch of (primitive, pixel) tests (memory bound).
      cull: False tests every primitive against every pixel (a slow brute-force reference for
        checking the culling; the image is identical).

    Returns:
      rgb: (H, W, 3) uint8.
      depth: (H, W) float32 z-depth [m]; 0 for sky and outside depth_range.
    """
    s = int(supersample)
    if s < 1 or s % 2 == 0:
        raise ValueError(f"supersample must be an odd integer >= 1, got {supersample}")
    K = np.asarray(K, dtype=np.float64)
    if s > 1:
        # Sample (i, j) of pixel u sits at u + (i - (s-1)/2)/s; its index is s*u + i.
        Ks = K.copy()
        Ks[0, 0] *= s
        Ks[1, 1] *= s
        Ks[0, 1] *= s
        Ks[0, 2] = s * K[0, 2] + (s - 1) / 2
        Ks[1, 2] = s * K[1, 2] + (s - 1) / 2
        col, z = _render(world, Ks, T_world_camera, width * s, height * s, pair_chunk, cull)
        col = col.reshape(height, s, width, s, 3).mean(axis=(1, 3))
        z = z[s // 2 :: s, s // 2 :: s]
    else:
        col, z = _render(world, K, T_world_camera, width, height, pair_chunk, cull)
    lo, hi = depth_range
    depth = np.where(np.isfinite(z) & (z >= lo) & (z <= hi), z, 0.0).astype(np.float32)
    rgb = np.clip(np.round(col * 255.0), 0, 255).astype(np.uint8)
    return rgb, depth


def _render(world: World, K: np.ndarray, T: np.ndarray, W: int, H: int, pair_chunk: int,
            cull: bool = True):  # fmt: skip
    """Returns colours (H, W, 3) float64 and z-depth (H, W) float64 (inf for sky)."""
    T = np.asarray(T, dtype=np.float64)
    Rwc, o = T[:3, :3], T[:3, 3]
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pix = np.stack([uu.ravel(), vv.ravel(), np.ones(W * H)], -1)
    d_cam = pix @ np.linalg.inv(K).T  # z component is exactly 1: ray parameter = z-depth
    d_cam[:, 2] = 1.0
    d = d_cam @ Rwc.T
    n_pix = W * H

    # Ground plane z = 0.
    zbuf = np.full(n_pix, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_g = -o[2] / d[:, 2]
    ground = (d[:, 2] < 0) & (s_g > 0) & (o[2] > 0)
    zbuf[ground] = s_g[ground]
    prim_id = np.full(n_pix, -1, dtype=np.int64)  # -1: ground or sky

    # Cull bounding spheres against the frustum.
    near = _NEAR
    c_cam = (world.sphere_center - o) @ Rwc
    rad = world.sphere_radius
    # Sphere entirely behind the camera or outside a side plane of the frustum (inward plane
    # normals in camera coordinates: u >= -0.5, u <= W - 0.5, v >= -0.5, v <= H - 0.5).
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    planes = np.array([
        [fx, 0, cx + 0.5], [-fx, 0, (W - 0.5) - cx], [0, fy, cy + 0.5], [0, -fy, (H - 0.5) - cy],
    ])  # fmt: skip
    planes /= np.linalg.norm(planes, axis=-1, keepdims=True)
    vis = (c_cam[:, 2] + rad > near) & np.all(c_cam @ planes.T > -rad[:, None], axis=-1)
    idx = np.nonzero(vis)[0]
    corners = (world.prim_corners[idx] - o) @ Rwc
    u0, u1, v0, v1, z_min = _bbox(corners, K, W, H, near)
    sel = (u0 <= u1) & (v0 <= v1)
    idx, u0, u1, v0, v1 = idx[sel], u0[sel], u1[sel], v0[sel], v1[sel]
    # Lower bound of the primitive's depth, for front-to-back order and occlusion pruning.
    z_near = np.maximum(z_min[sel], c_cam[idx, 2] - rad[idx])
    if not cull:
        idx = np.arange(len(rad))
        u0, v0 = np.zeros_like(idx), np.zeros_like(idx)
        u1, v1 = np.full_like(idx, W - 1), np.full_like(idx, H - 1)
        z_near = np.full(len(idx), -np.inf)
    order = np.argsort(z_near, kind="stable")
    idx, u0, u1, v0, v1, z_near = (a[order] for a in (idx, u0, u1, v0, v1, z_near))
    bw, bh = u1 - u0 + 1, v1 - v0 + 1
    area = bw * bh
    ns = world.n_stalks

    start = 0
    while start < len(idx):
        # A chunk of primitives (front to back) whose bounding boxes total ~pair_chunk pixels.
        csum = np.cumsum(area[start:])
        stop = start + max(1, int(np.searchsorted(csum, pair_chunk, side="right")))
        sl = slice(start, stop)
        start = stop
        n = area[sl]
        rep = np.repeat(np.arange(len(n)), n)
        local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        w_rep = bw[sl][rep]
        pu = u0[sl][rep] + local % w_rep
        pv = v0[sl][rep] + local // w_rep
        pp = pv * W + pu
        # Occlusion prune: the z-buffer is already nearer than anything on this primitive.
        keep = zbuf[pp] > z_near[sl][rep]
        rep, pp = rep[keep], pp[keep]
        if len(pp) == 0:
            continue
        prim = idx[sl][rep]
        s_hit = np.full(len(pp), np.inf)
        st = prim < ns
        if np.any(st):
            i = prim[st]
            s_hit[st] = _cone_hit(o, d[pp[st]], world.stalk_xy[i], world.stalk_z[i],
                                  world.stalk_r[i])  # fmt: skip
        if np.any(~st):
            i = prim[~st] - ns
            M = world.leaf_M[i]
            o_l = np.einsum("pij,pj->pi", M, o - world.leaf_center[i])
            d_l = np.einsum("pij,pj->pi", M, d[pp[~st]])
            s_hit[~st] = _ellipsoid_hit(o_l, d_l)
        hit = (s_hit < zbuf[pp]) & (s_hit >= near)
        pp, s_hit, prim = pp[hit], s_hit[hit], prim[hit]
        if len(pp) == 0:
            continue
        # Nearest hit per pixel within the chunk (ties broken by primitive id: deterministic).
        o2 = np.lexsort((prim, s_hit, pp))
        pp, s_hit, prim = pp[o2], s_hit[o2], prim[o2]
        first = np.r_[True, pp[1:] != pp[:-1]]
        pp, s_hit, prim = pp[first], s_hit[first], prim[first]
        zbuf[pp] = s_hit
        prim_id[pp] = prim

    col = np.empty((n_pix, 3))
    on_prim = prim_id >= 0
    if np.any(on_prim):
        p = o + zbuf[on_prim, None] * d[on_prim]
        col[on_prim] = _prim_shading(world, prim_id[on_prim], p)
    on_ground = ~on_prim & np.isfinite(zbuf)
    if np.any(on_ground):
        p = o + zbuf[on_ground, None] * d[on_ground]
        col[on_ground] = soil_colour(p[:, 0], p[:, 1], world.soil_seed)
    sky = ~np.isfinite(zbuf)
    if np.any(sky):
        col[sky] = sky_colour(d[sky], world.soil_seed)
    return col.reshape(H, W, 3), zbuf.reshape(H, W)


# ------------------------------------------------------------------------ camera and robot


def synth_intrinsics(width: int, height: int) -> np.ndarray:
    """The TerraSentia ZED 2 intrinsics (832x468) scaled to width x height.

    Pixel centres sit at integer coordinates, so a scale s maps u to (u + 0.5) s - 0.5.

    Returns:
      (3, 3) float64 K.
    """
    sx, sy = width / ZED_SIZE[0], height / ZED_SIZE[1]
    K = ZED_K.copy()
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K


def synth_T_base_camera(
    height: float = 0.35, forward: float = 0.10, pitch_down_deg: float = 6.0
) -> np.ndarray:
    """Camera pose in the robot base frame (REP 103 base: x forward, y left, z up).

    Optical z = base forward, optical x = -base y, optical y = -base z, then pitched down by
    ``pitch_down_deg`` about the optical x axis.

    Returns:
      (4, 4) float64 T_base_camera.
    """
    p = math.radians(pitch_down_deg)
    x_c = [0.0, -1.0, 0.0]
    y_c = [-math.sin(p), 0.0, -math.cos(p)]
    z_c = [math.cos(p), 0.0, -math.sin(p)]
    T = np.eye(4)
    T[:3, :3] = np.array([x_c, y_c, z_c]).T
    T[:3, 3] = [forward, 0.0, height]
    return T


@dataclass(frozen=True)
class SynthConfig:
    """Configuration of a synthetic sequence.

    Attributes:
      stage: "early", "middle" or "late".
      width: image width [px].
      height: image height [px].
      n_frames: number of frames.
      rate_hz: frame rate [Hz] (timestamps t0 + i / rate_hz).
      mu: TRUE skid-steer linear slip factor (x' = mu v cos theta).
      eta: TRUE skid-steer angular factor (theta' = eta omega).
      seed: seed of the world, the commands and the terrain.
      depth_range: (min, max) metres of valid depth.
      turning: from 30% of the drive the robot turns (towards +-90 deg) into a headland: the
        rows end there and a second block of rows starts HEADLAND_WIDTH further on.
      v_range: forward-speed command range [m/s].
      t0: timestamp of the first frame [s].
      camera_height: camera height above the base origin [m].
      camera_forward: camera offset ahead of the base origin [m].
      camera_pitch_deg: camera pitch below horizontal [deg].
      roll_deg: terrain roll amplitude [deg]; pitch_deg: terrain pitch amplitude [deg];
        bob_m: vertical bob amplitude [m]: smooth random motion no kinematic model predicts.
      supersample: odd anti-aliasing factor (1 = exact, the default).
      name: sequence name (default synth-<stage>-s<seed>).
    """

    stage: str = "middle"
    width: int = 320
    height: int = 180
    n_frames: int = 48
    rate_hz: float = 16.0
    mu: float = 0.9
    eta: float = 0.8
    seed: int = 0
    depth_range: tuple[float, float] = (0.2, 20.0)
    turning: bool = False
    v_range: tuple[float, float] = (0.3, 0.6)
    t0: float = 0.0
    camera_height: float = 0.35
    camera_forward: float = 0.10
    camera_pitch_deg: float = 6.0
    roll_deg: float = 2.0
    pitch_deg: float = 1.5
    bob_m: float = 0.01
    supersample: int = 1
    name: str | None = field(default=None)

    def __post_init__(self) -> None:
        if self.stage not in STAGE_PARAMS:
            raise ValueError(f"stage must be early, middle or late, got {self.stage!r}")
        if self.n_frames < 1 or self.width < 2 or self.height < 2 or self.rate_hz <= 0:
            raise ValueError("n_frames >= 1, width/height >= 2 and rate_hz > 0 are required")
        if not (self.mu > 0 and self.eta > 0):
            raise ValueError(f"mu and eta must be > 0, got {self.mu}, {self.eta}")


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A simulated drive.

    Attributes:
      cmd_times: (M,) float64 command timestamps (20 Hz).
      cmds: (M, 2) float64 (v, omega) commands, each in effect until the next.
      frame_times: (N,) float64 frame timestamps.
      frame_cmds: (N, 2) float64 command in effect at each frame.
      planar: (N, 3) float64 (x, y, theta) from the skid-steer model.
      terrain: (N, 3) float64 (roll, pitch, z) added to the base pose.
      T_world_base: (N, 4, 4) float64.
      path_xy: (P, 2) float64 densely sampled xy path (for clearing the world).
      x_row_end: end of the rows along x (turning) or None.
    """

    cmd_times: np.ndarray
    cmds: np.ndarray
    frame_times: np.ndarray
    frame_cmds: np.ndarray
    planar: np.ndarray
    terrain: np.ndarray
    T_world_base: np.ndarray
    path_xy: np.ndarray
    x_row_end: float | None


def _arc(state: np.ndarray, v: float, w: float, dt: float, mu: float, eta: float) -> np.ndarray:
    """Exact skid-steer step for constant (v, w) over dt (a circular arc or a line)."""
    x, y, th = state
    lin, ang = mu * v, eta * w
    th1 = th + ang * dt
    if abs(ang) < 1e-12:
        return np.array([x + lin * dt * math.cos(th), y + lin * dt * math.sin(th), th1])
    r = lin / ang
    return np.array([x + r * (math.sin(th1) - math.sin(th)), y - r * (math.cos(th1) - math.cos(th)),
                     th1])  # fmt: skip


def integrate_skid_steer(
    state0: np.ndarray,
    cmd_times: np.ndarray,
    cmds: np.ndarray,
    query: np.ndarray,
    mu: float,
    eta: float,
) -> np.ndarray:
    """Exactly integrates x' = mu v cos th, y' = mu v sin th, th' = eta w under zero-order-hold
    commands.

    Args:
      state0: (3,) float (x, y, theta) at cmd_times[0].
      cmd_times: (M,) float increasing command times.
      cmds: (M, 2) float (v, omega); command k holds on [cmd_times[k], cmd_times[k+1]).
      query: (N,) float increasing times >= cmd_times[0].
      mu: linear factor. eta: angular factor.

    Returns:
      (N, 3) float64 states at the query times.
    """
    out = np.zeros((len(query), 3))
    state = np.asarray(state0, dtype=np.float64)
    k, t = 0, float(cmd_times[0])
    for n, tq in enumerate(np.asarray(query, dtype=np.float64)):
        while k + 1 < len(cmd_times) and cmd_times[k + 1] <= tq:
            state = _arc(state, *cmds[k], cmd_times[k + 1] - t, mu, eta)
            t = float(cmd_times[k + 1])
            k += 1
        out[n] = _arc(state, *cmds[k], tq - t, mu, eta)
    return out


class _Smooth:
    """A smooth random signal in [-1, 1]: a normalised sum of random sinusoids."""

    def __init__(self, rng: np.random.Generator, f_lo: float, f_hi: float, n: int = 4):
        self.f = rng.uniform(f_lo, f_hi, n)
        self.ph = rng.uniform(0, 2 * np.pi, n)
        self.a = rng.uniform(0.5, 1.0, n)
        self.a /= self.a.sum()

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)[..., None]
        return np.sum(self.a * np.sin(2 * np.pi * self.f * t + self.ph), -1)


def _rpy_matrix(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), (N, 3, 3)."""
    cr, sr, cp, sp_, cy, sy = (np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch),
                               np.cos(yaw), np.sin(yaw))  # fmt: skip
    R = np.empty(np.shape(roll) + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp_ * sr - sy * cr
    R[..., 0, 2] = cy * sp_ * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp_ * sr + cy * cr
    R[..., 1, 2] = sy * sp_ * cr - cy * sr
    R[..., 2, 0] = -sp_
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def simulate_trajectory(config: SynthConfig) -> Trajectory:
    """Simulates the robot: 20 Hz controller commands, exact skid-steer motion, terrain motion.

    The controller does not know mu/eta: it steers omega = -(1.5 y + 2.0 theta) toward the gap
    centre (y = 0, theta = 0) plus smooth random variation; v follows a smooth random profile
    within ``v_range``. With ``turning``, from 30% of the drive it tracks a heading that ramps at
    0.45 rad/s to +-90 degrees, and the rows end where the turn starts.
    """
    rng = np.random.default_rng([int(config.seed), 2])
    dt_c = 1.0 / CMD_RATE_HZ
    frame_times = config.t0 + np.arange(config.n_frames) / config.rate_hz
    duration = frame_times[-1] - config.t0
    n_cmd = int(math.floor(duration / dt_c + 1e-9)) + 1
    cmd_times = config.t0 + np.arange(n_cmd) * dt_c
    v_sig, w_sig = _Smooth(rng, 0.05, 0.3), _Smooth(rng, 0.1, 0.6)
    v_lo, v_hi = config.v_range
    v_mid, v_amp = (v_lo + v_hi) / 2, (v_hi - v_lo) / 2
    state = np.array([0.0, rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03)])
    state0 = state.copy()
    turn_sign = float(rng.choice([-1.0, 1.0]))
    t_turn = config.t0 + 0.3 * duration
    cmds = np.zeros((n_cmd, 2))
    x_turn = None
    for k, tk in enumerate(cmd_times):
        rel = tk - config.t0
        v = v_mid + v_amp * v_sig(rel)
        if config.turning and tk >= t_turn:
            if x_turn is None:
                x_turn = float(state[0])
            th_des = turn_sign * min(0.45 * (tk - t_turn), np.pi / 2)
            w = 0.45 * turn_sign * (th_des < turn_sign * np.pi / 2) + 2.0 * (th_des - state[2])
        else:
            w = -(1.5 * state[1] + 2.0 * state[2]) + 0.15 * w_sig(rel)
        cmds[k] = [v, float(np.clip(w, -0.8, 0.8))]
        if k + 1 < n_cmd:
            state = _arc(state, v, cmds[k, 1], dt_c, config.mu, config.eta)
    planar = integrate_skid_steer(state0, cmd_times, cmds, frame_times, config.mu, config.eta)
    # The command in effect at a frame: the last one sent at or before its timestamp.
    k_idx = np.searchsorted(cmd_times, frame_times, side="right") - 1
    frame_cmds = cmds[k_idx]
    roll_s, pitch_s, bob_s = (_Smooth(rng, 0.3, 2.0) for _ in range(3))
    rel = frame_times - config.t0
    terrain = np.stack([
        np.deg2rad(config.roll_deg) * roll_s(rel),
        np.deg2rad(config.pitch_deg) * pitch_s(rel),
        config.bob_m * bob_s(rel),
    ], -1)  # fmt: skip
    T_wb = np.zeros((config.n_frames, 4, 4))
    T_wb[:, :3, :3] = _rpy_matrix(terrain[:, 0], terrain[:, 1], planar[:, 2])
    T_wb[:, :3, 3] = np.stack([planar[:, 0], planar[:, 1], terrain[:, 2]], -1)
    T_wb[:, 3, 3] = 1.0
    dense_t = config.t0 + np.linspace(0, duration, max(2, int(duration * 20) + 2))
    path = integrate_skid_steer(state0, cmd_times, cmds, dense_t, config.mu, config.eta)[:, :2]
    x_end = None
    if config.turning:
        x_end = (x_turn if x_turn is not None else float(path[-1, 0])) + 0.1
    return Trajectory(cmd_times, cmds, frame_times, frame_cmds, planar, terrain, T_wb, path,
                      x_end)  # fmt: skip


HEADLAND_WIDTH = 3.0  # m of bare soil between the two field blocks of a turning drive


def world_for(config: SynthConfig, traj: Trajectory) -> World:
    """The world of a simulated drive: rows from 3 m behind the start to 30 m past the end.

    The robot's path is kept clear (see make_world). For a turning drive the rows end where the
    turn starts, and a second block of rows begins HEADLAND_WIDTH further on.
    """
    x_lo = float(traj.path_xy[:, 0].min()) - 3.0
    x_hi = float(traj.path_xy[:, 0].max()) + 30.0
    # The clearance path extends the drive backwards and (straight) forwards along the gap.
    ext = [[x_lo - 1.0, traj.path_xy[0, 1]], *traj.path_xy.tolist()]
    headlands: tuple[tuple[float, float], ...] = ()
    if traj.x_row_end is None:
        ext.append([x_hi + 1.0, traj.path_xy[-1, 1]])
    else:
        headlands = ((traj.x_row_end, traj.x_row_end + HEADLAND_WIDTH),)
    return make_world(config.stage, config.seed, x_range=(x_lo, x_hi), clear_path=np.array(ext),
                      headlands=headlands)  # fmt: skip


def generate_sequence(
    config: SynthConfig,
    out_dir: str | os.PathLike,
    bag: str | os.PathLike | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> Path:
    """Renders a synthetic drive and writes it as a jaxcomp-sequence/1 (PNG, depth_scale 1000).

    commands.csv holds the 20 Hz commands; frames.csv the command in effect at each frame.
    ``sequence.json``'s ``source`` records the generator, the config and the true mu and eta.

    Args:
      config: the SynthConfig.
      out_dir: the sequence directory to write (atomically).
      bag: optionally also write a ROS 1 bag there (jaxcomp.data.bag.write_bag).
      progress: show a tqdm bar.
      overwrite: replace an existing out_dir (and bag).

    Returns:
      The sequence directory.
    """
    from tqdm import tqdm

    traj = simulate_trajectory(config)
    world = world_for(config, traj)
    K = synth_intrinsics(config.width, config.height)
    T_bc = synth_T_base_camera(config.camera_height, config.camera_forward,
                               config.camera_pitch_deg)  # fmt: skip
    cfg = asdict(config)
    cfg["depth_range"] = list(config.depth_range)
    cfg["v_range"] = list(config.v_range)
    meta = SequenceMeta(
        name=config.name or f"synth-{config.stage}-s{config.seed}",
        stage=config.stage,
        rate_hz=config.rate_hz,
        width=config.width,
        height=config.height,
        K=K,
        depth_scale=1000.0,
        depth_range=config.depth_range,
        T_base_camera=T_bc,
        source={"generator": "jaxcomp.data.synth", "mu": config.mu, "eta": config.eta,
                "config": cfg},
    )  # fmt: skip
    out_dir = Path(out_dir)
    with SequenceWriter(out_dir, meta, rgb_format="png", overwrite=overwrite) as w:
        for i in tqdm(range(config.n_frames), desc=f"synth {out_dir.name}", unit="frame",
                      disable=not progress):  # fmt: skip
            T_wc = traj.T_world_base[i] @ T_bc
            rgb, depth = render_view(world, K, T_wc, config.width, config.height,
                                     config.depth_range, config.supersample)  # fmt: skip
            w.add_frame(traj.frame_times[i], rgb, depth, T_wc, *traj.frame_cmds[i])
        for t, (v, om) in zip(traj.cmd_times, traj.cmds, strict=True):
            w.add_command(t, v, om)
    if bag is not None:
        from jaxcomp.data.bag import write_bag

        write_bag(out_dir, bag, ros2=False, storage="sqlite3", overwrite=overwrite)
    return out_dir


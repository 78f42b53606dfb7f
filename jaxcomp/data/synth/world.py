"""The synthetic crop field: soil, plant rows, stalks and leaves as analytic primitives (numpy).

The world (world z up, metres):

* a flat soil plane z = 0, or (``surface="uneven"``) the smooth height field of
  :mod:`jaxcomp.data.synth.surface`, furrows along the rows plus swells, with every plant
  standing on it (its stalk's base at the ground's height under the stalk);
* plant rows along world +x at y = (k + 1/2) * 0.76 m, so the robot's row gap is centred on
  y = 0. Each plant is a vertical truncated cone (the stalk, with a top cap) and thin tilted
  ellipsoids (the leaves); their size and count grow with the crop stage. Every primitive also
  carries a bounding sphere and an oriented bounding box for culling
  (:mod:`jaxcomp.data.synth.raycast`).

``world_for`` lays the field out around a simulated drive: the robot's path is kept clear of
plants, and a turning drive crosses a headland of bare soil between two blocks of rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from jaxcomp.data.synth.surface import Surface, make_surface
from jaxcomp.domains import check_memory

if TYPE_CHECKING:
    from jaxcomp.data.synth.config import SynthConfig
    from jaxcomp.data.synth.trajectory import Trajectory

ROW_SPACING = 0.76  # m between crop rows
HEADLAND_WIDTH = 3.0  # m of bare soil between the two field blocks of a turning drive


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
      surface: the ground's height field, or None for the plane z = 0.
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
    surface: Surface | None = None

    @property
    def n_stalks(self) -> int:
        return len(self.stalk_xy)

    @property
    def n_leaves(self) -> int:
        return len(self.leaf_center)


def _up(z: np.ndarray) -> np.ndarray:
    """(N, 3) vertical offsets (0, 0, z) for heights z (N,)."""
    return np.stack([np.zeros_like(z), np.zeros_like(z), z], -1)


# Peak bytes of _segment_distance per (point, segment) pair (its float64 temporaries, measured
# with tracemalloc), for the memory check before a world is built.
_PAIR_BYTES = 72


def _check_pairs(n_points: int, path: np.ndarray, x_range: tuple[float, float]) -> None:
    """Refuses (one line) a distance computation that cannot fit in the memory available.

    Raises:
      ConfigError: n_points x segments x _PAIR_BYTES exceeds the available memory.
    """
    need = float(n_points) * max(len(path) - 1, 1) * _PAIR_BYTES
    check_memory(need, f"the synthetic world along a {x_range[1] - x_range[0]:.0f} m drive",
                 "shorten the drive (fewer frames or a higher frame rate)")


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
    surface: Surface | None = None,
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
      surface: the ground (None: the plane z = 0). Each plant is built on flat ground and
        raised by the ground's height under its stalk; its leaves' tips are kept 2 cm above
        the ground under them. It draws nothing from the world's random stream, so the plants
        of a seed are the same on either ground.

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
    # The plants' distances, then their leaves' (at most n_leaves[1] a plant).
    _check_pairs(len(px) * max(1, sp.n_leaves[1]), clear_path, (x0, x1))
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
    # The ground under each stalk (the plants are built on flat ground, then raised by it).
    h_plant = None if surface is None else surface.height(px, py)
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
        _check_pairs(len(cand) * len(s), clear_path, (x0, x1))
        pts = att[cand, None, :] + (length[cand, None, None] * s[None, :, None]) * axis[cand, None]
        low = pts[..., 2] < clear_height
        d = _segment_distance(pts[..., :2], clear_path)
        bad[:] = False
        bad[cand] = np.any(low & (d < clearance + width[cand, None] / 2), axis=1)
        if surface is None:
            bad |= (att[:, 2] + length * axis[:, 2]) < 0.02
        else:  # the tip above the ground under it, the plant standing at h_plant
            tip = att + length[:, None] * axis
            bad |= tip[:, 2] + h_plant[plant] < surface.height(tip[:, 0], tip[:, 1]) + 0.02
        if not np.any(bad):
            break
        length = np.where(bad, length * 0.8, length)
    keep_leaf = ~bad & (length > width)  # drop leaves shortened to stubs
    att, axis, length, width, roll = att[keep_leaf], axis[keep_leaf], length[keep_leaf], \
        width[keep_leaf], roll[keep_leaf]  # fmt: skip
    leaf_plant = plant[keep_leaf]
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
    if surface is not None:  # stand every plant on the ground under its stalk
        h_leaf = h_plant[leaf_plant]
        stalk_z = stalk_z + h_plant[:, None]
        center = center + _up(h_leaf)
        s_center = s_center + _up(np.concatenate([h_plant, h_leaf]))
        stalk_corners = stalk_corners + _up(h_plant)[:, None, :]
        leaf_corners = leaf_corners + _up(h_leaf)[:, None, :]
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
        surface=surface,
    )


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
                      headlands=headlands, surface=surface_for(config))  # fmt: skip


def surface_for(config: SynthConfig) -> Surface | None:
    """The ground of ``config``'s world: None (flat) or its seed's height field of RMS
    ``config.relief_m`` (:func:`jaxcomp.data.synth.surface.make_surface`)."""
    return make_surface(config.surface, config.relief_m, config.seed, ROW_SPACING)

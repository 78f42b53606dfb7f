"""A ground memory built from the received frames, and a rigid robot placed on it.

Two pure functions at fixed shapes, jit- and grad-friendly:

* :func:`update` fuses one frame's depth into a scrolling height grid in the odometry (world)
  frame, the :class:`GroundMemory`;
* :func:`place` puts the robot's four wheel contacts on that grid and returns the base's
  height, roll and pitch from the least-squares plane through them, with a confidence per
  term; it is differentiable in the base's (x, y, theta).

("terrain" names a sequence's dynamics group elsewhere in jaxcomp; this module's word is
"ground".)

**The grid.** ``n = extent_m / cell_m`` cells per side, array axis 0 along world x and axis 1
along world y. Cell (i, j) spans world x in [(o_x + i) c, (o_x + i + 1) c) and likewise in y,
with c = ``cell_m`` and o = ``memory.origin`` the integer lattice index of cell (0, 0). Every
:func:`update` scrolls the grid so that the camera sits in its centre cell: cells that leave
the window are forgotten, cells that enter it start unseen. Continuous grid coordinates put
the cell centres at integers, g = p / c - o - 1/2 (float32 keeps g to about 1e-3 cell within
1 km of the world origin).

**The low statistic** (one frame, one cell). Plants stand above the ground, so a cell's height
is not the mean of its points. With z_min the lowest point that falls in the cell (a
scatter-min), the cell's observation is the mean of the points in the low band
[z_min, z_min + ``band_m``] and its count. A stalk standing in the cell adds points above the
band and is ignored as long as some ground or the stalk's own base is seen there (what is left
of it, its lowest band_m, raises a cell by less than band / 2, and only where its base
outnumbers the ground's points: far cells seen at a grazing angle). Depth noise biases the
band mean low only by the upper tail the band cuts off, little while the band is a few of the
noise's height sigmas wide. A cell whose only points lie on a leaf has a low band on the
leaf; it is rejected when it stands more than ``step_m`` above the lowest observation within
``radius_cells`` cells (ground is the lower envelope: it does not rise by a step within a few
cm).

**Registration.** Each frame's points are registered by that frame's own recorded pose, whose
error (a visual odometry's centimetre in z, a fifth of a degree in roll and pitch) would write
a different offset and tilt into the cells of every frame. By default the fusion averages
each cell over many frames (``frame_cap``), so that the errors, white from frame to frame,
average out. With ``align`` (off by default; see :class:`GroundConfig`), the plane by which the
frame's observation stands off the memory where both saw the ground is fitted before fusing
(weighted least squares, held towards 0 by a prior) and removed; what a caller needs from the
memory, the ground's change under the wheels, is unchanged by a common offset.

**Fusion over frames.** Each cell keeps an evidence weight w (an effective count of accepted
ground points, at most ``frame_cap`` per frame and ``max_weight`` in all) that decays as
exp(-dt / ``tau_s``), so odometry drift and old mistakes fade. A new observation h_obs meets
the old estimate h with weight w:

* |h_obs - h| <= ``gate_m``: the weighted mean, (w h + w_obs h_obs) / (w + w_obs);
* h_obs < h - gate: the old estimate stood above the ground (a leaf seen before the ground
  under it was): the new one replaces it ("lower wins");
* h_obs > h + gate: the new points stand on something above the ground seen before (a leaf
  moved into view): ignored while the old weight is at least the new one, accepted once it
  has decayed below it.

Cells never seen (w = 0) take their height from the seen ones by a push-pull fill
(:func:`jaxcomp.fill.push_pull`), so that the interpolation near the seen region's edge reads
plausible heights; their confidence stays 0. A cell's confidence is
1 - 2^(-w / ``half_weight``), in [0, 1).

**Under a late-stage canopy** little ground is visible: most cells see only leaves. Those
within ``radius_cells`` of a cell that sees ground lower down are rejected, isolated leaf
cells are accepted at the leaf's height until the ground under them is seen ("lower wins"), and
cells hidden behind the canopy stay unseen. The memory then holds fewer, sparser confident
cells; :func:`place`'s confidence falls where the wheels stand on them, and a caller blends its
prediction towards its fallback by that confidence (``tests/test_ground.py`` measures it on a
canopy of discs).

**Placement.** The heights at the four contacts (+-L/2, +-W/2) of the base (REP 103: x forward,
y left; L the wheelbase, W the track) are read with a uniform cubic B-spline over the cells
(C2, so that gradients are continuous across cell edges; it reproduces planes exactly). The
least-squares plane z = a + b x' + c y' through the four contacts, in the yaw-aligned frame,
has the closed form a = mean(h), b = ((h_fl + h_fr) - (h_rl + h_rr)) / (2 L),
c = ((h_fl + h_rl) - (h_fr + h_rr)) / (2 W). The base whose z axis is that plane's normal and
whose heading is theta has, in the convention R = Rz(theta) Ry(pitch) Rx(roll) of
:func:`jaxcomp.camera.pose_from_planar`, pitch = -atan(b) (positive pitch tips the nose down)
and roll = atan(c / sqrt(1 + b^2)).

This is a point-contact model: the synthetic world (``jaxcomp synth --surface uneven``) sets
its wheels of finite radius on the highest ground under their footprint instead, so that a
target never matches it by construction.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxcomp import camera, fill
from jaxcomp.domains import check_fields, setting
from jaxcomp.errors import ConfigError

Array = jnp.ndarray

__all__ = ["GroundConfig", "GroundMemory", "Robot", "init", "update", "place", "sample",
           "cell_confidence", "observe", "contacts_xy", "MAX_CELLS"]

MAX_CELLS = 1024  # cells per side: 4 MiB per float32 grid


@dataclasses.dataclass(frozen=True)
class GroundConfig:
    """Static settings of the ground memory (a jit static argument).

    Attributes:
      extent_m: side of the square grid [m].
      cell_m: side of a cell [m]; extent_m / cell_m must be a whole number of cells in
        [8, MAX_CELLS].
      tau_s: time constant [s] of the evidence decay, exp(-dt / tau_s).
      band_m: the low band's width [m] above a cell's lowest point (a few times the depth
        noise's height sigma).
      step_m: a cell is rejected when its observation stands more than this [m] above the
        lowest observation within ``radius_cells``.
      radius_cells: the neighbourhood radius of that test, in cells (0: no test).
      gate_m: how far [m] a new observation may differ from the old estimate and be averaged
        with it (see the module docstring).
      frame_cap: the most evidence weight one frame adds to a cell (in points). The default
        2 averages a cell over about max_weight / 2 = 32 frames: the frames' odometry errors
        (white, a centimetre and a fifth of a degree per frame) average out instead of the
        few nearest views of a cell deciding it.
      max_weight: the most evidence weight a cell holds (>= frame_cap): the estimate keeps
        following new frames within about max_weight / frame_cap of them.
      half_weight: the weight at which a cell's confidence is 1/2.
      align: before fusing a frame, remove the plane by which its observation stands off the
        memory where both saw the ground (the frame's pose error in z, roll and pitch); see
        ``_misalignment``. Off by default: each frame's plane is fitted where it overlaps the
        memory, mostly the far cells, and the fits' errors add up to a tilt across the
        memory that the placement reads as the ground's (issue 22: on a flat world with
        odometry noise it cost ``attitude="ground"`` its equality with ``hold``, while on
        uneven training drives the pitch and roll errors were the same without it); the
        averaging over frames (``frame_cap``) takes the noise instead.
      align_prior: the weight (in points) that holds that plane at 0 when the overlap is
        small.
    """

    extent_m: float = setting(4.0, gt=0.0, le=1000.0)
    cell_m: float = setting(0.04, gt=0.0, le=10.0)
    tau_s: float = setting(10.0, gt=0.0, le=1e6)
    band_m: float = setting(0.02, gt=0.0, le=10.0)
    step_m: float = setting(0.06, gt=0.0, le=10.0)
    radius_cells: int = setting(4, ge=0, le=16)
    gate_m: float = setting(0.03, gt=0.0, le=10.0)
    frame_cap: float = setting(2.0, gt=0.0, le=1e6)
    max_weight: float = setting(64.0, gt=0.0, le=1e9)
    half_weight: float = setting(2.0, gt=0.0, le=1e9)
    align: bool = False
    align_prior: float = setting(8.0, gt=0.0, le=1e9)

    def __post_init__(self) -> None:
        check_fields(self, prefix="ground: ")
        cells = self.extent_m / self.cell_m
        if abs(cells - round(cells)) > 1e-6 * cells or not 8 <= round(cells) <= MAX_CELLS:
            raise ConfigError(f"ground: extent_m / cell_m must be a whole number of cells in "
                              f"[8, {MAX_CELLS}], got {self.extent_m:g} / {self.cell_m:g} = "
                              f"{cells:g}")
        if self.max_weight < self.frame_cap:
            raise ConfigError(f"ground: max_weight ({self.max_weight:g}) must be at least "
                              f"frame_cap ({self.frame_cap:g})")

    @property
    def cells(self) -> int:
        """Cells per side of the grid."""
        return round(self.extent_m / self.cell_m)


class GroundMemory(NamedTuple):
    """The ground memory: a pytree of fixed shapes (n = ``config.cells``).

    Attributes:
      origin: (2,) int32 world lattice index (floor(x / cell), floor(y / cell)) of cell (0, 0).
      height: (n, n) float ground height [m] per cell (world z); in unseen cells the push-pull
        fill of the seen ones (their weight is 0).
      weight: (n, n) float evidence weight (effective count of accepted ground points,
        decayed to ``time``); the confidence is :func:`cell_confidence`.
      last_seen: (n, n) float time [s] the cell last accepted an observation (-inf: never).
      time: () float time [s] of the last update (the weights are decayed to it).
    """

    origin: Array
    height: Array
    weight: Array
    last_seen: Array
    time: Array


class Robot(NamedTuple):
    """The rigid base's wheel geometry (floats or () arrays; a pytree, so it may be traced).

    Attributes:
      wheelbase: L [m], between the front and rear axles (contacts at x = +-L/2).
      track: W [m], between the left and right wheels (contacts at y = +-W/2).
    """

    wheelbase: Array
    track: Array


def init(config: GroundConfig, origin_xy: Array, time: Array = 0.0, height: float = 0.0,
         dtype=jnp.float32) -> GroundMemory:
    """An empty memory centred on ``origin_xy``.

    Args:
      config: the grid's settings.
      origin_xy: (2,) world xy [m] of the grid's centre (e.g. the first camera's).
      time: () time [s] of the memory (the clock of later :func:`update` calls; keep it
        relative, e.g. to the stream's first frame: float32 holds absolute ROS times to
        only 128 s).
      height: the height [m] unseen cells start at.
      dtype: float dtype of the grids.

    Returns:
      A :class:`GroundMemory` with every cell unseen (weight 0, last_seen -inf).
    """
    n = config.cells
    origin = _origin_for(config, jnp.asarray(origin_xy, dtype))
    return GroundMemory(origin=origin, height=jnp.full((n, n), height, dtype),
                        weight=jnp.zeros((n, n), dtype),
                        last_seen=jnp.full((n, n), -jnp.inf, dtype),
                        time=jnp.asarray(time, dtype))


def _origin_for(config: GroundConfig, xy: Array) -> Array:
    """(2,) int32 origin of the grid whose centre cell holds world point ``xy`` (2,)."""
    return jnp.floor(xy / config.cell_m).astype(jnp.int32) - config.cells // 2


def cell_confidence(config: GroundConfig, memory: GroundMemory) -> Array:
    """(n, n) per-cell confidence 1 - 2^(-w / half_weight), in [0, 1); 0 where unseen.

    It saturates (a cell at a weight of 32 with half_weight 2 is at 1 - 2^-16), so that a
    well-seen contact is trusted fully and the product of four in :func:`place` stays near 1.
    """
    return -jnp.expm1(-memory.weight * (math.log(2.0) / config.half_weight))


def _scroll(config: GroundConfig, memory: GroundMemory, origin: Array) -> GroundMemory:
    """The memory re-indexed to ``origin``: new cell (i, j) is old cell (i + s_x, j + s_y),
    s = origin - memory.origin; cells from outside the old window start unseen."""
    n = config.cells
    s = origin - memory.origin
    ii, jj = jnp.arange(n) + s[0], jnp.arange(n) + s[1]
    inside = ((ii >= 0) & (ii < n))[:, None] & ((jj >= 0) & (jj < n))[None, :]
    ic, jc = jnp.clip(ii, 0, n - 1), jnp.clip(jj, 0, n - 1)

    def take(a, empty):
        return jnp.where(inside, a[ic][:, jc], empty)

    return GroundMemory(origin=origin, height=take(memory.height, memory.height.mean()),
                        weight=take(memory.weight, 0.0),
                        last_seen=take(memory.last_seen, -jnp.inf), time=memory.time)


def observe(config: GroundConfig, memory: GroundMemory, depth: Array, K: Array,
            T_world_cam: Array) -> tuple[Array, Array]:
    """One frame's low-statistic observation of each cell of ``memory``'s grid (no fusion).

    Args:
      config: the grid's settings.
      memory: the memory whose grid (origin) the points are binned into.
      depth: (H, W) float z-depth [m], 0 (or non-finite) unknown: the raw sensor or network
        depth, never a hole fill's invented depth.
      K: (3, 3) intrinsics.
      T_world_cam: (4, 4) the frame's camera-to-world pose.

    Returns:
      h_obs: (n, n) the mean height [m] of the points in each cell's low band (0 where none).
      count: (n, n) how many points that mean is of, 0 where the cell is unobserved or
        rejected by the neighbourhood test (see the module docstring).
    """
    n = config.cells
    dtype = memory.height.dtype
    depth = jnp.asarray(depth, dtype)
    valid = jnp.isfinite(depth) & (depth > 0)
    d = jnp.where(valid, depth, 0.0)
    p = camera.transform_points(jnp.asarray(T_world_cam, dtype),
                                camera.unproject(d, jnp.asarray(K, dtype)).reshape(-1, 3))
    ij = jnp.floor(p[:, :2] / config.cell_m).astype(jnp.int32) - memory.origin
    ok = valid.reshape(-1) & jnp.all((ij >= 0) & (ij < n), -1)
    flat = jnp.where(ok, ij[:, 0] * n + ij[:, 1], n * n)  # n * n: out of bounds, dropped
    z = p[:, 2]
    # The cell's lowest point (scatter-min), then the mean of the points in its low band.
    zmin = jnp.full((n * n,), jnp.inf, dtype).at[flat].min(z, mode="drop")
    low = ok & (z <= zmin[jnp.minimum(flat, n * n - 1)] + config.band_m)
    count = jnp.zeros((n * n,), dtype).at[flat].add(low.astype(dtype), mode="drop")
    total = jnp.zeros((n * n,), dtype).at[flat].add(jnp.where(low, z, 0.0), mode="drop")
    h_obs = (total / jnp.maximum(count, 1.0)).reshape(n, n)
    count = count.reshape(n, n)
    if config.radius_cells > 0:
        # Ground is the lower envelope: a cell standing a step above the lowest observation
        # around it lies on a plant.
        k = 2 * config.radius_cells + 1
        seen = jnp.where(count > 0, h_obs, jnp.inf)
        around = jax.lax.reduce_window(seen, jnp.asarray(jnp.inf, dtype), jax.lax.min, (k, k),
                                       (1, 1), "SAME")
        count = jnp.where(h_obs <= around + config.step_m, count, 0.0)
    return h_obs, count


def update(config: GroundConfig, memory: GroundMemory, depth: Array, K: Array,
           T_world_cam: Array, time: Array) -> GroundMemory:
    """Fuses one received frame into the memory (the rules are the module docstring's).

    The grid first scrolls so that the camera's xy lies in its centre cell, the old weights
    decay to ``time``, then the frame's :func:`observe` is fused cell by cell, and unseen
    cells are refilled from the seen ones. Fixed cost: O(H W + n^2) at static shapes.

    Args:
      config: the grid's settings (static).
      memory: the memory so far.
      depth: (H, W) float z-depth [m] of the frame, 0 unknown: raw valid sensor or network
        depth only (never the sky's or a hole fill's invented depth).
      K: (3, 3) intrinsics of ``depth``.
      T_world_cam: (4, 4) the frame's own recorded camera-to-world pose (odometry frame).
      time: () the frame's time [s], on ``memory.time``'s clock; a time before it decays
        nothing.

    Returns:
      The updated :class:`GroundMemory` (same shapes and dtypes).
    """
    dtype = memory.height.dtype
    T = jnp.asarray(T_world_cam, dtype)
    time = jnp.asarray(time, dtype)
    mem = _scroll(config, memory, _origin_for(config, T[:2, 3]))
    h_obs, count = observe(config, mem, depth, K, T)
    dt = jnp.maximum(time - mem.time, 0.0)
    w_old = mem.weight * jnp.exp(-dt / config.tau_s)
    w_obs = jnp.minimum(count, config.frame_cap)
    if config.align:
        h_obs = h_obs - _misalignment(config, mem, h_obs, w_obs, w_old, T[:2, 3])
    diff = h_obs - mem.height
    seen_before = w_old > 0
    # "Lower wins": the old estimate stood above the ground; "higher is doubted": the new
    # points stand on something above a better-supported ground estimate.
    w_old = jnp.where((w_obs > 0) & seen_before & (diff < -config.gate_m), 0.0, w_old)
    w_obs = jnp.where(seen_before & (diff > config.gate_m) & (w_old >= w_obs), 0.0, w_obs)
    w_sum = w_old + w_obs
    fused = jnp.where(w_sum > 0,
                      (w_old * mem.height + w_obs * h_obs) / jnp.where(w_sum > 0, w_sum, 1.0),
                      mem.height)
    weight = jnp.minimum(w_sum, config.max_weight)
    known = weight > 0
    height = jnp.where(known, fused, fill.push_pull(fused, known))
    # No seen cell at all: push-pull gives 0; keep the old heights instead.
    height = jnp.where(jnp.any(known), height, mem.height)
    last_seen = jnp.where(w_obs > 0, time, mem.last_seen)
    return GroundMemory(origin=mem.origin, height=height, weight=weight, last_seen=last_seen,
                        time=jnp.maximum(time, mem.time))


def _misalignment(config: GroundConfig, mem: GroundMemory, h_obs: Array, w_obs: Array,
                  w_old: Array, cam_xy: Array) -> Array:
    """(n, n) the plane e + a x + b y (x, y from the camera) by which this frame's observation
    stands off the memory where both saw the ground: the frame's pose error in z, roll and
    pitch, which the fusion would otherwise spread over the cells this frame sees.

    Weighted least squares of the residuals r = h_obs - h over the cells both saw (within
    ``gate_m``, weights min(w_obs, w_old)), with a prior of ``align_prior`` weight pulling
    (e, a, b) to 0 (a slope's prior is that weight at 1 m), so that a frame overlapping the
    memory little or along a strip only is corrected little:
    (sum w A A^T + prior I) (e, a, b) = sum w A r, A = (1, x, y).
    """
    n = config.cells
    dtype = h_obs.dtype
    centres = (mem.origin.astype(dtype)[:, None] + jnp.arange(n, dtype=dtype) + 0.5) \
        * config.cell_m - cam_xy.astype(dtype)[:, None]  # (2, n)
    gx, gy = jnp.broadcast_arrays(centres[0][:, None], centres[1][None, :])
    r = h_obs - mem.height
    w = jnp.where((w_obs > 0) & (w_old > 0) & (jnp.abs(r) <= config.gate_m),
                  jnp.minimum(w_obs, w_old), 0.0)
    A = jnp.stack([jnp.ones_like(gx), gx, gy], -1)  # (n, n, 3)
    M = jnp.einsum("ij,ijk,ijl->kl", w, A, A) + config.align_prior * jnp.eye(3, dtype=dtype)
    e, a, b = jnp.linalg.solve(M, jnp.einsum("ij,ijk,ij->k", w, A, r))
    return e + a * gx + b * gy


def _bspline_weights(t: Array) -> Array:
    """(..., 4) uniform cubic B-spline weights of the samples at offsets -1, 0, 1, 2 for the
    fraction t in [0, 1): b0 = (1-t)^3/6, b1 = (3t^3 - 6t^2 + 4)/6,
    b2 = (-3t^3 + 3t^2 + 3t + 1)/6, b3 = t^3/6. They sum to 1 and sum_k k b_k = t (planes are
    reproduced), and the spline is C2 across the integers."""
    t2, t3 = t * t, t * t * t
    s = 1.0 - t
    return jnp.stack([s * s * s, 3 * t3 - 6 * t2 + 4, -3 * t3 + 3 * t2 + 3 * t + 1, t3],
                     -1) / 6.0


def sample(config: GroundConfig, memory: GroundMemory, xy: Array) -> tuple[Array, Array]:
    """Height and confidence of the ground at world points, by cubic B-spline over the cells.

    Args:
      config: the grid's settings.
      memory: the memory.
      xy: (..., 2) world xy [m].

    Returns:
      (h, c): (...,) height [m] and confidence in [0, 1) (the same spline over
      :func:`cell_confidence`, with cells outside the grid at 0). Finite everywhere;
      differentiable in xy with continuous first and second derivatives.
    """
    n = config.cells
    dtype = memory.height.dtype
    g = jnp.asarray(xy, dtype) / config.cell_m - memory.origin.astype(dtype) - 0.5
    g0 = jnp.floor(jax.lax.stop_gradient(g))
    t = g - g0  # the gradient flows through t; floor is locally constant
    idx = g0.astype(jnp.int32)[..., None] + jnp.arange(-1, 3)  # (..., 2, 4)
    inside = (idx >= 0) & (idx < n)
    ic = jnp.clip(idx, 0, n - 1)
    w = _bspline_weights(t)  # (..., 2, 4)
    ix, iy = ic[..., 0, :, None], ic[..., 1, None, :]
    wxy = w[..., 0, :, None] * w[..., 1, None, :]  # (..., 4, 4)
    h = jnp.sum(wxy * memory.height[ix, iy], (-2, -1))
    conf_cells = cell_confidence(config, memory)[ix, iy]
    conf_cells = jnp.where(inside[..., 0, :, None] & inside[..., 1, None, :], conf_cells, 0.0)
    return h, jnp.sum(wxy * conf_cells, (-2, -1))


def contacts_xy(xy_theta: Array, robot: Robot) -> Array:
    """(..., 4, 2) world xy of the contacts front-left, front-right, rear-left, rear-right:
    (x, y) + Rz(theta) (+-L/2, +-W/2) for a base at ``xy_theta`` (..., 3)."""
    xy_theta = jnp.asarray(xy_theta)
    dtype = xy_theta.dtype
    half_l = 0.5 * jnp.asarray(robot.wheelbase, dtype)
    half_w = 0.5 * jnp.asarray(robot.track, dtype)
    fwd = jnp.stack([half_l, half_l, -half_l, -half_l])
    left = jnp.stack([half_w, -half_w, half_w, -half_w])
    c, s = jnp.cos(xy_theta[..., 2:3]), jnp.sin(xy_theta[..., 2:3])
    x = xy_theta[..., 0:1] + c * fwd - s * left
    y = xy_theta[..., 1:2] + s * fwd + c * left
    return jnp.stack([x, y], -1)


def place(config: GroundConfig, memory: GroundMemory, xy_theta: Array,
          robot: Robot) -> tuple[Array, Array, Array, Array]:
    """The base set on the ground: its height, roll and pitch, with their confidences.

    The four contacts (+-L/2, +-W/2) are read with :func:`sample`; the least-squares plane
    through them is the module docstring's closed form (the four contacts' design matrix is
    orthogonal in the yaw-aligned frame, so the fit needs no solve).

    Args:
      config: the grid's settings (static).
      memory: the memory.
      xy_theta: (..., 3) base (x [m], y [m], theta [rad]) in the world (odometry) frame.
      robot: the wheel geometry (L, W > 0).

    Returns:
      z: (...,) the plane's height [m] under the base origin (the mean contact height).
      roll, pitch: (...,) [rad] of the base whose z axis is the plane's normal, in the
        convention of :func:`jaxcomp.camera.pose_from_planar` (positive pitch: nose down).
      confidence: (..., 3) for (z, roll, pitch) in [0, 1): z's is the mean of the four
        contacts' confidences (an unknown contact spoils a quarter of the mean), roll's and
        pitch's their product (a slope is a difference over a short lever: one unknown
        contact spoils it). 0 where the contacts fall on unseen cells; the outputs stay
        finite there.
    """
    xy_theta = jnp.asarray(xy_theta, memory.height.dtype)
    dtype = xy_theta.dtype
    h, c = sample(config, memory, contacts_xy(xy_theta, robot))  # (..., 4): fl, fr, rl, rr
    L = jnp.asarray(robot.wheelbase, dtype)
    W = jnp.asarray(robot.track, dtype)
    a = jnp.mean(h, -1)
    b = ((h[..., 0] + h[..., 1]) - (h[..., 2] + h[..., 3])) / (2.0 * L)  # dz/dx' (forward)
    cy = ((h[..., 0] + h[..., 2]) - (h[..., 1] + h[..., 3])) / (2.0 * W)  # dz/dy' (left)
    pitch = -jnp.arctan(b)
    roll = jnp.arctan(cy / jnp.sqrt(1.0 + b * b))
    c_slope = jnp.prod(c, -1)
    conf = jnp.stack([jnp.mean(c, -1), c_slope, c_slope], -1)
    return a, roll, pitch, conf

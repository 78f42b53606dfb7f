"""In-graph filling of unknown depth and of render holes.

Sensor depth has holes of two kinds (45% of an early-stage ZED frame in the paper), and they
need opposite treatment:

* the sky and everything beyond range. Those pixels belong on a far plane: under rotation a far
  point moves with the camera's rotation alone, which is what the sky does. In an image they
  are the unknown regions connected to the top border, and (for a ground robot, with the
  camera pose known) every unknown pixel whose ray points above the horizon: sky seen through
  gaps in the canopy is not connected to the border, yet nothing there is within range;
* things closer than the minimum range (a leaf brushing the lens) and sensor dropouts. Sent to
  the far plane, a near leaf would barely move when it should sweep across the view; filled from
  its valid neighbours, it moves at least like the surface around it; set to the near limit, it
  moves like the nearest thing the sensor could have seen.

``fill_depth`` implements the documented policies (``DepthFill``); ``push_pull`` is the
pyramid fill used both for interior depth holes and, until the learned inpainter lands, for the
rendered image's holes. Everything runs inside jit at static shapes.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

Array = jnp.ndarray

INTERIOR_POLICIES = ("neighbors", "near", "far", "drop")


@dataclasses.dataclass(frozen=True)
class DepthFill:
    """How unknown (0) sensor depth is filled before lifting pixels to points.

    Attributes:
      sky: what happens to sky pixels (unknown and connected to the top border, or, with
        ``horizon``, unknown with a ray above the world's horizontal plane): "far" puts them on
        the far plane at ``far_depth``, "drop" leaves them out of the cloud.
      horizon: also count unknown pixels whose ray points upwards in the world (z up) as sky.
        Off by default: on the synthetic crop rows it cost 0.13 dB on average
        (eval/depth_fill.py), since canopy gaps it sends to the far plane are better filled
        from the leaves around them at these delays.
      interior: the other unknown pixels: "neighbors" (push-pull average of valid depth
        around them), "near" (the sensor's minimum range ``min_depth``), "far", or "drop".
      far_depth: depth of the far plane [m]. It must lie inside the renderer's depth range.
      min_depth, max_depth: the sensor's valid range [m]; depth outside it counts as unknown.
    """

    sky: str = "far"
    horizon: bool = False
    interior: str = "neighbors"
    far_depth: float = 50.0
    min_depth: float = 0.2
    max_depth: float = 20.0

    def __post_init__(self):
        if self.sky not in ("far", "drop"):
            raise ValueError(f"DepthFill.sky must be 'far' or 'drop', got {self.sky!r}")
        if self.interior not in INTERIOR_POLICIES:
            raise ValueError(f"DepthFill.interior must be one of {INTERIOR_POLICIES}, "
                             f"got {self.interior!r}")


def _runs_touching(mask: Array, reach: Array, axis: int) -> Array:
    """Pixels of ``mask`` whose run along ``axis`` contains a ``reach`` pixel.

    A run is a maximal segment of True pixels of ``mask`` along the axis; runs are labelled by
    a cumulative count of the False pixels before them, then ``segment_max`` spreads ``reach``
    over each run.
    """
    m = jnp.moveaxis(mask, axis, -1)
    r = jnp.moveaxis(reach, axis, -1)
    lanes, length = m.shape
    run = jnp.cumsum(~m, axis=-1)  # equal along a run of True pixels
    key = (jnp.arange(lanes)[:, None] * (length + 1) + run).reshape(-1)
    hit = jax.ops.segment_max((r & m).reshape(-1).astype(jnp.int32), key,
                              num_segments=lanes * (length + 1))
    out = (hit[key].reshape(lanes, length) > 0) & m
    return jnp.moveaxis(out, -1, axis)


def connected_to_top(mask: Array, max_rounds: int = 64) -> Array:
    """Pixels of ``mask`` 4-connected to the top row through ``mask``.

    Alternates whole-run propagation down columns and along rows until nothing changes (a few
    rounds for sky-like shapes; ``max_rounds`` bounds pathological spirals).

    Args:
      mask: (H, W) bool.
      max_rounds: bound on vertical+horizontal rounds.

    Returns:
      (H, W) bool.
    """
    seed = jnp.zeros_like(mask).at[0].set(mask[0])

    def cond(c):
        prev, cur, i = c
        return (i < max_rounds) & jnp.any(prev != cur)

    def body(c):
        _, cur, i = c
        nxt = _runs_touching(mask, cur, 0)
        nxt = _runs_touching(mask, nxt, 1)
        return cur, nxt, i + 1

    first = _runs_touching(mask, seed, 0)
    _, out, _ = jax.lax.while_loop(cond, body, (seed, first, jnp.int32(0)))
    return out


def push_pull(values: Array, valid: Array, levels: int | None = None) -> Array:
    """Fills invalid pixels from a pyramid of valid-weighted averages (push-pull).

    Push: average valid values over 2x2 blocks, level by level. Pull: from the coarsest level
    down, each invalid pixel takes the (nearest-upsampled) value of the level above. Valid
    pixels are returned unchanged.

    Args:
      values: (H, W, C) or (H, W) float.
      valid: (H, W) bool.
      levels: pyramid depth; default enough to reach 1 px.

    Returns:
      values with every pixel filled (0 where the image has no valid pixel at all).
    """
    squeeze = values.ndim == 2
    v = values[..., None] if squeeze else values
    h, w = valid.shape
    if levels is None:
        levels = max(1, math.ceil(math.log2(max(h, w))))
    wgt = valid.astype(v.dtype)
    pyr = [(v * wgt[..., None], wgt)]
    for _ in range(levels):
        sv, sw = pyr[-1]
        hh, ww = sw.shape
        ph, pw = hh % 2, ww % 2
        sv = jnp.pad(sv, ((0, ph), (0, pw), (0, 0)))
        sw = jnp.pad(sw, ((0, ph), (0, pw)))
        sv = sv.reshape(sv.shape[0] // 2, 2, sv.shape[1] // 2, 2, -1).sum((1, 3))
        sw = sw.reshape(sw.shape[0] // 2, 2, sw.shape[1] // 2, 2).sum((1, 3))
        pyr.append((sv, sw))
    # Normalise every level to a weighted mean (weights still marking where data was).
    means = [(sv / jnp.maximum(sw, 1e-12)[..., None], sw > 0) for sv, sw in pyr]
    filled, _ = means[-1]
    for mv, ok in reversed(means[:-1]):
        up = jnp.repeat(jnp.repeat(filled, 2, 0), 2, 1)[: mv.shape[0], : mv.shape[1]]
        filled = jnp.where(ok[..., None], mv, up)
    out = jnp.where(valid[..., None], v, filled)
    return out[..., 0] if squeeze else out


def rays_up(K: Array, R_world_camera: Array, height: int, width: int) -> Array:
    """(H, W) bool: pixels whose viewing ray points above the world's horizontal plane (z up)."""
    from jaxcomp import camera

    rays = camera.unproject(jnp.ones((height, width), R_world_camera.dtype), K)
    return jnp.einsum("j,hwj->hw", R_world_camera[2, :3], rays) > 0


def fill_depth(depth: Array, policy: DepthFill, K: Array | None = None,
               R_world_camera: Array | None = None) -> tuple[Array, Array]:
    """Applies a :class:`DepthFill` policy to a sensor depth map.

    Args:
      depth: (H, W) float metric z-depth, 0 (or anything outside [min_depth, max_depth], or
        non-finite) meaning unknown.
      policy: the fill policy.
      K: (3, 3) intrinsics and R_world_camera: (3, 3) camera-to-world rotation, needed for
        ``policy.horizon`` (ignored when either is None).

    Returns:
      (depth, keep): (H, W) filled depth and (H, W) bool of the pixels to lift to points
      (False only where a policy says "drop").
    """
    known = jnp.isfinite(depth) & (depth >= policy.min_depth) & (depth <= policy.max_depth)
    d = jnp.where(known, depth, 0.0)
    unknown = ~known
    sky = connected_to_top(unknown)
    if policy.horizon and K is not None and R_world_camera is not None:
        sky = sky | (unknown & rays_up(K, R_world_camera, *depth.shape))
    interior = unknown & ~sky
    keep = jnp.ones_like(known)
    if policy.sky == "far":
        d = jnp.where(sky, policy.far_depth, d)
    else:
        keep = keep & ~sky
    if policy.interior == "neighbors":
        # Average only the sensor's own valid depth, not the far plane: a dropout next to the
        # sky should not be pulled 50 m away.
        d = jnp.where(interior, push_pull(jnp.where(known, depth, 0.0), known), d)
        d = jnp.where(interior & ~jnp.any(known), policy.far_depth, d)
    elif policy.interior == "near":
        d = jnp.where(interior, policy.min_depth, d)
    elif policy.interior == "far":
        d = jnp.where(interior, policy.far_depth, d)
    else:
        keep = keep & ~interior
    return d, keep

"""Soft sphere rasterizer: every point is a coloured sphere, blended per pixel by Eq. (B5).

Two lowerings of the one blend of :mod:`jaxcomp.render.blend`, both at fixed shapes and made of
jax.lax primitives, so each jit-compiles into one XLA graph:

* ``scatter`` (the CPU default): each sphere writes a static ``window`` x ``window`` block of
  pixels around its projection. A scatter-max finds each pixel's largest logit, a gather and a
  scatter-add accumulate the shifted weights. XLA on the CPU runs scatters at near memory speed,
  so this is within a small factor of a plain numpy z-buffer splat.
* ``tiled`` (the GPU default): screen tiles of ``tile`` x ``tile`` px. Each sphere is binned to
  the tiles its footprint touches, the (tile, depth) keys are sorted, each tile keeps its
  ``capacity`` nearest candidates, and every pixel evaluates its tile's candidates densely. This
  is the shape that GPUs run well (no scatter contention), and wasteful on a CPU.

Neither silently drops work: a sphere whose footprint exceeds the scatter window, and every
(sphere, tile) pair beyond a tile's capacity or beyond ``tiles_per_axis``, is counted in the
returned ``overflow``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxcomp.render import blend

Array = jnp.ndarray

MIN_LOG_WEIGHT = -60.0  # see rasterize_scatter: flush shifted weights below e^-60 to zero


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Static settings of the rasterizer (hashable: used as a jit static argument).

    Attributes:
      height, width: output size [px].
      near, far: the depth range that normalises delta in (B3) [m]. The softness of a gamma
        scales with far - near: two surfaces blend when they are within ~gamma (far - near).
      bg_color: background colour (RGB in [0, 1]) seen through holes.
      bg_eps: Pulsar's background logit numerator, eps of (B4).
      tiny_rule: apply Pulsar's tiny-sphere rule (B2).
      lowering: "auto" (scatter on CPU, tiled elsewhere), "scatter" or "tiled".
      window: scatter lowering: pixels per axis of every sphere's block. A projected reach of
        up to window/2 px is exact.
      big_tiers: scatter lowering: wider blocks for the spheres that outgrow ``window``, as
        (block width, capacity divisor d), widths increasing: up to ceil(N / d) on-screen
        spheres get blocks of that width. Tiers not wider than ``window`` are not used.
        Spheres that fit no tier are clipped and counted as overflow.
      tile: tiled lowering: tile edge [px].
      capacity: tiled lowering: candidates kept per tile (nearest first).
      tiles_per_axis: tiled lowering: tiles per axis a sphere may be binned to.
      tile_batch: tiled lowering: tiles evaluated together (memory vs. parallelism).
      with_depth: also accumulate the expected depth.
    """

    height: int
    width: int
    near: float = 0.05
    far: float = 100.0
    bg_color: tuple[float, float, float] = (0.0, 0.0, 0.0)
    bg_eps: float = 1e-6
    tiny_rule: bool = True
    lowering: str = "auto"
    window: int = 2
    big_tiers: tuple[tuple[int, int], ...] = ((3, 16), (8, 256))
    tile: int = 16
    capacity: int = 768
    tiles_per_axis: int = 2
    tile_batch: int = 128
    with_depth: bool = True

    def resolved_lowering(self) -> str:
        if self.lowering != "auto":
            return self.lowering
        return "scatter" if jax.default_backend() == "cpu" else "tiled"


class RenderOutput(NamedTuple):
    """What the rasterizer returns for one image.

    Attributes:
      image: (H, W, 3) float32 blended colour.
      holes: (H, W) bool, True where no sphere covers the pixel.
      depth: (H, W) float32 expected z-depth of the covering spheres, 0 in holes.
      overflow: () int32 count of clipped footprints / dropped (sphere, tile) pairs.
    """

    image: Array
    holes: Array
    depth: Array
    overflow: Array


class Spheres(NamedTuple):
    """Spheres in the target camera frame, ready for rasterization (all leading axis N)."""

    center: Array  # (N, 3) camera-frame centre
    uv: Array  # (N, 2) projected centre [px]
    radius: Array  # (N,) world radius [m]
    radius_px: Array  # (N,) projected radius f r / z [px], as the tiny-sphere rule reads it
    reach: Array  # (N,) screen-space half extent of the footprint [px]
    color: Array  # (N, 3)
    valid: Array  # (N,) bool


def prepare(config: RenderConfig, centers_cam: Array, colors: Array, radii: Array,
            valid: Array, K: Array) -> Spheres:
    """Projects camera-frame sphere centres and radii into the target image.

    Args:
      config: render settings.
      centers_cam: (N, 3) centres in the target camera frame.
      colors: (N, 3) colours in [0, 1].
      radii: (N,) world radii [m].
      valid: (N,) bool mask of real points.
      K: (3, 3) target intrinsics.

    Returns:
      The spheres with projections; those behind ``near`` are marked invalid.
    """
    tiny_rule = config.tiny_rule
    z = centers_cam[:, 2]
    in_front = z > config.near
    zs = jnp.where(in_front, z, 1.0)
    u = K[0, 0] * centers_cam[:, 0] / zs + K[0, 1] * centers_cam[:, 1] / zs + K[0, 2]
    v = K[1, 1] * centers_cam[:, 1] / zs + K[1, 2]
    f = jnp.maximum(K[0, 0], K[1, 1])
    radius_px = f * radii / zs
    # Off the optical axis a sphere projects to an ellipse whose long (radial) semi-axis is
    # f r t / z^2 = radius_px / cos(theta), theta its angle off-axis; the window must hold it
    # (a 2% margin covers the second-order terms of small spheres).
    x, y = centers_cam[:, 0], centers_cam[:, 1]
    t = jnp.sqrt(x * x + y * y + z * z)
    reach = blend.reach_px(1.02 * radius_px * t / zs, tiny_rule)
    return Spheres(centers_cam, jnp.stack([u, v], -1), radii, radius_px, reach, colors,
                   valid & in_front & (radii > 0))


def _combine_and_pack(config, gamma, covered, sum_w, sum_wc, sum_wz, m):
    bg_w = jnp.exp(blend.background_logit(gamma, config.bg_eps) - m)
    rgb, depth = blend.normalise(sum_w, sum_wc, sum_wz, bg_w,
                                 jnp.asarray(config.bg_color, sum_wc.dtype), covered)
    if depth is None:
        depth = jnp.zeros_like(sum_w)
    return rgb, depth


def _materialize(gamma: Array, tree):
    """Returns ``tree`` unchanged, as buffers that later ops cannot fuse into.

    XLA's CPU backend fuses elementwise producers into consumers, also into the serial loop of
    a scatter and into several consumers at once, recomputing the producer in each. For the
    pair terms that costs several times their arithmetic. ``optimization_barrier`` is dropped
    before fusion on the CPU; a conditional is not, so the tree is passed through one whose
    predicate (gamma > 0, true for every valid temperature) is only known at run time.
    """
    if jax.default_backend() != "cpu":
        return tree
    return jax.lax.cond(jax.lax.stop_gradient(gamma) > 0, lambda t: t,
                        lambda t: jax.tree_util.tree_map(jnp.zeros_like, t), tree)


def _pair_block(config: RenderConfig, gamma: Array, s: Spheres, intr: blend.Intr, u0: Array,
                v0: Array, valid: Array, win: int):
    """Pair terms of spheres against their win x win pixel blocks, as (M, win^2) arrays."""
    h, w = config.height, config.width
    # Pairs as (M, win^2), one row per sphere: equal shapes let XLA compute every output of
    # the pair terms in one multi-output loop instead of once per output. (Evaluating each
    # block offset separately and stacking was measured 1.4x slower forward, no faster back.)
    u0 = jax.lax.stop_gradient(u0)
    v0 = jax.lax.stop_gradient(v0)
    oy, ox = jnp.divmod(jnp.arange(win * win), win)
    pu = u0[:, None] + ox.astype(u0.dtype)[None, :]
    pv = v0[:, None] + oy.astype(u0.dtype)[None, :]
    inside = (pu >= 0) & (pu <= w - 1) & (pv >= 0) & (pv <= h - 1)
    kappa, sl, zdepth = blend.pair_terms(
        pu, pv, s.center[:, None, :], s.uv[:, None, :], s.radius[:, None],
        s.radius_px[:, None], valid[:, None] & inside, intr, gamma, config.near,
        config.far, config.tiny_rule)
    pix = (jnp.clip(pv, 0, h - 1) * w + jnp.clip(pu, 0, w - 1)).astype(jnp.int32)
    # Without depth output the hit depths are not needed: leaving them out saves a write.
    return _materialize(gamma, (kappa, sl, zdepth if config.with_depth else None, pix))


def rasterize_scatter(config: RenderConfig, gamma: Array, s: Spheres, intr: blend.Intr
                      ) -> RenderOutput:
    """Scatter lowering: every sphere writes a block of pixels around its projection.

    Most spheres of a one-sphere-per-pixel cloud touch a couple of pixels, but those that the
    camera approaches grow. Blocks therefore come in tiers: every sphere gets a ``window``-wide
    block, and the largest ones are moved to a few static-capacity tiers of wider blocks
    (``big_tiers``: block width, capacity as a fraction 1/d of the spheres). A sphere that
    fits no tier with room left is clipped to its block and counted in ``overflow``.
    """
    h, w, win = config.height, config.width, config.window
    n = s.center.shape[0]
    reach = s.reach
    # The integer pixels strictly within `reach` of u run from floor(u - reach) + 1 to
    # ceil(u + reach) - 1; the block starts at the first of them.
    u0 = jnp.floor(s.uv[:, 0] - reach) + 1.0
    v0 = jnp.floor(s.uv[:, 1] - reach) + 1.0
    need = jnp.maximum(jnp.ceil(s.uv[:, 0] + reach) - u0, jnp.ceil(s.uv[:, 1] + reach) - v0)
    on_screen = ((s.uv[:, 0] + reach > -0.5) & (s.uv[:, 0] - reach < w - 0.5)
                 & (s.uv[:, 1] + reach > -0.5) & (s.uv[:, 1] - reach < h - 0.5))
    valid = s.valid & on_screen
    need = jax.lax.stop_gradient(need)

    blocks = []  # (kappa, s, zdepth, pix, colour) per tier
    placed = jnp.zeros((n,), bool)
    rendered_window = jnp.full((n,), win, jnp.float32)
    lower = win
    tiers = [t for t in config.big_tiers if t[0] > win]
    for i, (tw, divisor) in enumerate(tiers):
        cap = max(1, -(-n // divisor))
        # The last tier also takes the spheres too big for it: clipped, but drawn.
        fits = need <= tw if i < len(tiers) - 1 else jnp.ones_like(valid)
        members = valid & (need > lower) & fits
        rank = jnp.cumsum(members) - 1
        ok = members & (rank < cap)
        # Members fill slots 0.. in order; the rest write to a dump slot that is cut off.
        ids = jnp.zeros((cap + 1,), jnp.int32).at[jnp.where(ok, rank, cap)].set(
            jnp.arange(n, dtype=jnp.int32), mode="promise_in_bounds")[:cap]
        filled = jnp.arange(cap) < jnp.sum(ok)
        sub = Spheres(*(a[ids] for a in s))
        blocks.append(_pair_block(config, gamma, sub, intr, u0[ids], v0[ids], filled & sub.valid,
                                  tw) + (sub.color,))
        placed = placed | ok
        rendered_window = jnp.where(ok, tw, rendered_window)
        lower = tw
    blocks.insert(0, _pair_block(config, gamma, s, intr, u0, v0, valid & ~placed, win)
                  + (s.color,))
    overflow = jnp.sum(valid & (need > rendered_window)).astype(jnp.int32)

    m_sph = jnp.full((h * w,), -jnp.inf, s.center.dtype)
    for _, sl, _, pix, _ in blocks:
        m_sph = m_sph.at[pix.reshape(-1)].max(jax.lax.stop_gradient(sl.reshape(-1)),
                                              mode="promise_in_bounds")
    covered = m_sph > -jnp.inf
    # The shift m cancels in (B5); it only has to bound every logit, background included.
    m = jnp.maximum(m_sph, blend.background_logit(jax.lax.stop_gradient(gamma),
                                                  config.bg_eps))
    acc = jnp.zeros((h * w, 4), s.center.dtype)
    sum_wz = jnp.zeros((h * w,), s.center.dtype) if config.with_depth else None
    for kappa, sl, zdepth, pix, color in blocks:
        # Shifted weights below e^MIN_LOG_WEIGHT are flushed to 0: they are far below float32
        # resolution against the pixel's largest weight (>= KAPPA_FLOOR), and left alone they
        # become denormals, which x86 CPUs process ~100x slower (measured: 2x slower renders
        # at gamma = 1e-5, where most shifted logits are far below -87).
        d = sl - m[pix]
        e = jnp.where(d > MIN_LOG_WEIGHT, kappa * jnp.exp(jnp.maximum(d, MIN_LOG_WEIGHT)), 0.0)
        rgb1 = jnp.concatenate([jnp.ones_like(color[:, :1]), color], -1)  # (M, 4)
        upd = (e[..., None] * rgb1[:, None, :]).reshape(-1, 4)
        wz = e * zdepth if config.with_depth else None
        upd, wz = _materialize(gamma, (upd, wz))
        # Four-wide rows: XLA's CPU scatter-add runs them as one vector per update, while
        # other widths fall back to a much slower loop (measured: 5 columns cost ~10x 4).
        acc = acc.at[pix.reshape(-1)].add(upd, mode="promise_in_bounds")
        if config.with_depth:
            sum_wz = sum_wz.at[pix.reshape(-1)].add(wz.reshape(-1), mode="promise_in_bounds")
    rgb, depth = _combine_and_pack(config, gamma, covered, acc[:, 0], acc[:, 1:4], sum_wz, m)
    return RenderOutput(rgb.reshape(h, w, 3), ~covered.reshape(h, w), depth.reshape(h, w),
                        overflow)


def rasterize_tiled(config: RenderConfig, gamma: Array, s: Spheres, intr: blend.Intr
                    ) -> RenderOutput:
    """Tiled lowering: bin spheres to screen tiles, keep each tile's nearest ``capacity``."""
    h, w, ts, cap, tpa = config.height, config.width, config.tile, config.capacity, \
        config.tiles_per_axis
    nty, ntx = math.ceil(h / ts), math.ceil(w / ts)
    nt = nty * ntx
    n = s.center.shape[0]
    reach = jax.lax.stop_gradient(s.reach)
    uv = jax.lax.stop_gradient(s.uv)
    # Tiles overlapped by the footprint's bounding box, clipped to the screen.
    tx0 = jnp.floor((jnp.clip(uv[:, 0] - reach, -0.5, w - 0.5) + 0.5) / ts)
    tx1 = jnp.floor((jnp.clip(uv[:, 0] + reach, -0.5, w - 0.5) + 0.5) / ts)
    ty0 = jnp.floor((jnp.clip(uv[:, 1] - reach, -0.5, h - 0.5) + 0.5) / ts)
    ty1 = jnp.floor((jnp.clip(uv[:, 1] + reach, -0.5, h - 0.5) + 0.5) / ts)
    tx1 = jnp.minimum(tx1, ntx - 1)
    ty1 = jnp.minimum(ty1, nty - 1)
    on_screen = ((uv[:, 0] + reach > -0.5) & (uv[:, 0] - reach < w - 0.5)
                 & (uv[:, 1] + reach > -0.5) & (uv[:, 1] - reach < h - 0.5))
    valid = s.valid & on_screen
    off = jnp.arange(tpa, dtype=uv.dtype)
    tx = tx0[:, None, None] + off[None, None, :]
    ty = ty0[:, None, None] + off[None, :, None]
    use = valid[:, None, None] & (tx <= tx1[:, None, None]) & (ty <= ty1[:, None, None])
    clipped = jnp.sum(valid * ((tx1 - tx0 + 1) * (ty1 - ty0 + 1))) - jnp.sum(use)
    tile_id = jnp.where(use, ty * ntx + tx, nt).astype(jnp.int32).reshape(-1)
    # Sort key: the nearest possible hit, so a tile keeps its front-most candidates.
    t_near = jnp.linalg.norm(jax.lax.stop_gradient(s.center), axis=-1) - \
        jax.lax.stop_gradient(s.radius)
    key = jnp.broadcast_to(t_near[:, None, None], use.shape).reshape(-1)
    sid = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None, None], use.shape).reshape(-1)
    tile_sorted, _, sid_sorted = jax.lax.sort((tile_id, key, sid), num_keys=2)
    starts = jnp.searchsorted(tile_sorted, jnp.arange(nt + 1, dtype=jnp.int32), side="left")
    counts = starts[1:] - starts[:-1]
    overflow = (clipped + jnp.sum(jnp.maximum(counts - cap, 0))).astype(jnp.int32)
    k = jnp.arange(cap, dtype=jnp.int32)
    slot = starts[:-1, None] + k[None, :]
    cand = jnp.where(k[None, :] < counts[:, None],
                     sid_sorted[jnp.clip(slot, 0, sid_sorted.shape[0] - 1)], -1)  # (nt, cap)

    ly, lx = jnp.meshgrid(jnp.arange(ts, dtype=uv.dtype), jnp.arange(ts, dtype=uv.dtype),
                          indexing="ij")
    lx, ly = lx.reshape(-1), ly.reshape(-1)
    bg_logit = blend.background_logit(gamma, config.bg_eps)

    def one_tile(args):
        t, ids = args
        px = (t % ntx) * ts + lx  # (T^2,)
        py = (t // ntx) * ts + ly
        ok = ids >= 0
        j = jnp.where(ok, ids, 0)
        kappa, sl, zdepth = blend.pair_terms(
            px[:, None].astype(uv.dtype), py[:, None].astype(uv.dtype), s.center[j][None],
            s.uv[j][None], s.radius[j][None], s.radius_px[j][None], (ok & valid[j])[None],
            intr, gamma, config.near, config.far, config.tiny_rule)
        m_sph = jnp.max(sl, axis=-1)
        m = jax.lax.stop_gradient(jnp.maximum(m_sph, bg_logit))
        d = sl - m[:, None]
        e = jnp.where(d > MIN_LOG_WEIGHT, kappa * jnp.exp(jnp.maximum(d, MIN_LOG_WEIGHT)), 0.0)
        sum_w = e.sum(-1)
        sum_wc = e @ s.color[j]
        sum_wz = (e * zdepth).sum(-1) if config.with_depth else None
        rgb, depth = _combine_and_pack(config, gamma, m_sph > -jnp.inf, sum_w, sum_wc, sum_wz,
                                       m)
        return rgb, depth, m_sph > -jnp.inf

    rgb, depth, cov = jax.lax.map(one_tile, (jnp.arange(nt, dtype=jnp.int32), cand),
                                  batch_size=min(config.tile_batch, nt))

    def untile(a):
        a = a.reshape((nty, ntx, ts, ts) + a.shape[2:])
        a = jnp.swapaxes(a, 1, 2).reshape((nty * ts, ntx * ts) + a.shape[4:])
        return a[:h, :w]

    return RenderOutput(untile(rgb), ~untile(cov), untile(depth), overflow)


def rasterize(config: RenderConfig, gamma: Array, centers_cam: Array, colors: Array,
              radii: Array, valid: Array, K: Array) -> RenderOutput:
    """Renders camera-frame spheres with the configured lowering.

    Args:
      config: static render settings.
      gamma: scalar blending temperature (differentiable).
      centers_cam: (N, 3) sphere centres in the target camera frame.
      colors: (N, 3) float colours in [0, 1].
      radii: (N,) world radii [m].
      valid: (N,) bool, False for points to ignore.
      K: (3, 3) target intrinsics.

    Returns:
      RenderOutput for the (config.height, config.width) image.
    """
    centers_cam = jnp.asarray(centers_cam)
    dt = centers_cam.dtype
    colors, radii = jnp.asarray(colors, dt), jnp.asarray(radii, dt)
    valid, K = jnp.asarray(valid, bool), jnp.asarray(K, dt)
    gamma = jnp.asarray(gamma, dt)
    spheres = prepare(config, centers_cam, colors, radii, valid, K)
    intr = blend.Intr.from_K(jnp.asarray(K, centers_cam.dtype))
    if config.resolved_lowering() == "scatter":
        return rasterize_scatter(config, gamma, spheres, intr)
    if config.resolved_lowering() == "tiled":
        return rasterize_tiled(config, gamma, spheres, intr)
    raise ValueError(f"unknown lowering {config.lowering!r}")

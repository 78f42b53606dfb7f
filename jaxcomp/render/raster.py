"""Soft sphere rasterizer: every point is a coloured sphere, blended per pixel by Eq. (B5).

Two lowerings of the one blend of :mod:`jaxcomp.render.blend`, both at fixed shapes and made of
jax.lax primitives, so each jit-compiles into one XLA graph:

* ``scatter`` (the CPU default): each sphere writes a static ``window`` x ``window`` block of
  pixels around its projection. A scatter-max finds each pixel's largest log-weight, a gather and
  scatter-adds accumulate the shifted weights in pixel planes, one index per block row. XLA on
  the CPU runs such scatters at near memory speed, so this is within a small factor of a plain
  numpy z-buffer splat. Its reverse mode is written by hand (``_accumulate``).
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
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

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

    center: tuple[Array, Array, Array]  # (N,) x, y, z of the camera-frame centre
    uv: tuple[Array, Array]  # (N,) u, v of the projected centre [px]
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
    x, y, z = centers_cam[:, 0], centers_cam[:, 1], centers_cam[:, 2]
    in_front = z > config.near
    # One reciprocal, multiplied: XLA's CPU fusion will not duplicate a divide into several
    # consumers, so each of four divides by z was a buffer of its own.
    inv_z = 1.0 / jnp.where(in_front, z, 1.0)
    u = (K[0, 0] * x + K[0, 1] * y) * inv_z + K[0, 2]
    v = K[1, 1] * y * inv_z + K[1, 2]
    f = jnp.maximum(K[0, 0], K[1, 1])
    radius_px = f * radii * inv_z
    # Off the optical axis a sphere projects to an ellipse whose long (radial) semi-axis is
    # f r t / z^2 = radius_px / cos(theta), theta its angle off-axis; the window must hold it
    # (a 2% margin covers the second-order terms of small spheres).
    t = jnp.sqrt(x * x + y * y + z * z)
    reach = blend.reach_px(1.02 * radius_px * t * inv_z, tiny_rule)
    return Spheres((x, y, z), (u, v), radii, radius_px, reach, colors,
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


def _row_starts(config: RenderConfig, u0: Array, v0: Array, win: int, pad: int) -> Array:
    """Flat start index of each pixel row of every sphere's block, in the padded image.

    A sphere's win x win block is written as ``win`` rows of ``win`` contiguous pixels of the
    row-major image, padded by ``pad`` >= win - 1 pixels at both ends, so a row that starts
    left of the image (u0 < 0) or ends right of it stays in bounds. The pixels of such a row
    outside the image wrap onto neighbouring rows, and carry neutral updates there (their
    pairs are not covered: logit -inf, weight 0). Rows above or below the image hold only
    neutral updates and are parked at index 0.

    Args:
      u0, v0: (M,) float block corners [px].

    Returns:
      (M, win) int32 start indices into an array of H W + 2 pad pixels.
    """
    h, w = config.height, config.width
    v = v0[:, None] + jnp.arange(win, dtype=v0.dtype)[None, :]
    start = pad + v * w + u0[:, None]
    start = jnp.where((v >= 0) & (v <= h - 1), start, 0.0)
    # Only rows with no pixel inside the image can reach past the padding; clamping moves them.
    return jnp.clip(start, 0, h * w + 2 * pad - win).astype(jnp.int32)


def _scatter_rows(kind: str, operand: Array, starts: Array, rows: Array, channels: int = 1
                  ) -> Array:
    """Scatters rows of contiguous pixels into a flat padded image (max or add).

    One index per row of ``win`` pixels (times ``channels`` interleaved values) lets XLA's CPU
    scatter move each row as one contiguous window: measured 3x faster than one index per pixel
    for the 4-channel add and 2.8x for the max, at 1280x720.

    Args:
      kind: "max" or "add".
      operand: (P * channels,) flat padded image.
      starts: (R,) int32 pixel index of each row's first pixel.
      rows: (R, win * channels) values.
    """
    dn = jax.lax.ScatterDimensionNumbers(update_window_dims=(1,), inserted_window_dims=(),
                                         scatter_dims_to_operand_dims=(0,))
    op = jax.lax.scatter_max if kind == "max" else jax.lax.scatter_add
    return op(operand, (starts * channels)[:, None], rows, dn, mode="promise_in_bounds",
              indices_are_sorted=False, unique_indices=False)


def _gather_rows(flat: Array, starts: Array, win: int) -> Array:
    """(R, win) rows of ``win`` contiguous pixels of a flat padded image (one channel)."""
    dn = jax.lax.GatherDimensionNumbers(offset_dims=(1,), collapsed_slice_dims=(),
                                        start_index_map=(0,))
    return jax.lax.gather(flat, starts[:, None], dn, (win,), mode="promise_in_bounds")


class _Tier(NamedTuple):
    """The spheres of one block width, as the scatter core reads them (leading axis M)."""

    center: tuple[Array, Array, Array]  # (M,) each
    uv: tuple[Array, Array]
    radius: Array  # (M,)
    radius_px: Array  # (M,)
    color: Array  # (M, 3)
    ok: Array  # (M,) bool: drawn in this tier
    u0: Array  # (M,) block corner [px], no gradient
    v0: Array  # (M,)


def _tier_pixels(config: RenderConfig, win: int, t: _Tier):
    """Pixel centres (pu, pv) of every sphere's win x win block as (M, win^2), and which of
    them lie in the image.

    One row per sphere, its block's pixels row-major, so that (M, win^2) reshapes for free to
    the (M win, win) pixel rows that the scatters take. (A (M, win, win) layout was measured
    2.7x slower: XLA's CPU loops vectorise along the minor axis, and win = 2 is short.)
    """
    h, w = config.height, config.width
    # Host constants, not an iota and an integer divmod inside every fusion that reads them.
    oy, ox = np.divmod(np.arange(win * win), win)
    pu = t.u0[:, None] + jnp.asarray(ox, t.u0.dtype)[None, :]
    pv = t.v0[:, None] + jnp.asarray(oy, t.u0.dtype)[None, :]
    inside = (pu >= 0) & (pu <= w - 1) & (pv >= 0) & (pv <= h - 1)
    return pu, pv, inside


def _tier_pairs(config: RenderConfig, wins: tuple[int, ...], i: int, gamma: Array,
                intr: blend.Intr, t: _Tier):
    """Pair log-weights (and z-depths) of tier ``i`` against its blocks, as (M, win^2)."""
    pu, pv, inside = _tier_pixels(config, wins[i], t)
    return blend.pair_logits(
        pu, pv, tuple(c[:, None] for c in t.center), tuple(c[:, None] for c in t.uv),
        t.radius[:, None], t.radius_px[:, None], t.ok[:, None] & inside, intr, gamma,
        config.near, config.far, config.tiny_rule, config.with_depth)


def _shifted_weight(logit: Array, m_rows: Array) -> Array:
    """exp(logit - m), flushed to 0 below e^MIN_LOG_WEIGHT.

    Shifted weights that small are far below float32 resolution against the pixel's largest
    weight (1); left alone they become denormals, which x86 CPUs process ~100x slower
    (measured: 2x slower renders at gamma = 1e-5, where most shifted logits are far below -87).
    """
    d = logit - m_rows
    return jnp.where(d > MIN_LOG_WEIGHT, jnp.exp(jnp.maximum(d, MIN_LOG_WEIGHT)), 0.0)


def _planes(config: RenderConfig, e: Array, color: Array, zd: Array | None) -> list[Array]:
    """Per-pair values of the accumulated pixel planes: w, w r, w g, w b (and w z), (M, P)."""
    planes = [e] + [e * color[:, k:k + 1] for k in range(3)]
    if config.with_depth:
        planes.append(e * zd)
    return planes


def _accumulate_fwd(config: RenderConfig, wins: tuple[int, ...], gamma: Array,
                    intr: blend.Intr, tiers: tuple[_Tier, ...]):
    """The scatter core: per-pixel sums of (B5) over every tier's blocks.

    Returns:
      ((sum_w, sum_wc, sum_wz, m, covered), residuals): flat (H W,) sums of the shifted
      weights w exp(-m), times colour (H W, 3) and times z-depth (None without depth), the
      shift m (the pixel's largest log-weight, or the background's), coverage; and, for the
      backward pass, m padded as the rows read it, the row starts and the pair terms.
    """
    h, w = config.height, config.width
    hw, pad = h * w, max(wins)
    dt = tiers[0].radius.dtype
    pairs, starts = [], []
    for i, t in enumerate(tiers):
        st = _row_starts(config, t.u0, t.v0, wins[i], pad).reshape(-1)
        pairs.append(_materialize(gamma, _tier_pairs(config, wins, i, gamma, intr, t)))
        starts.append(_materialize(gamma, st))
    m_pad = jnp.full((hw + 2 * pad,), -jnp.inf, dt)
    for (lg, _), st, win in zip(pairs, starts, wins, strict=True):
        m_pad = _scatter_rows("max", m_pad, st, lg.reshape(-1, win))
    m_sph = m_pad[pad:pad + hw]
    covered = m_sph > -jnp.inf
    # The shift m cancels in (B5); it only has to bound every logit, background included.
    m = jnp.maximum(m_sph, blend.background_logit(gamma, config.bg_eps))
    m_pad = jnp.pad(m, (pad, pad))
    n_planes = 5 if config.with_depth else 4
    acc = [jnp.zeros((hw + 2 * pad,), dt) for _ in range(n_planes)]
    for (lg, zd), st, t, win in zip(pairs, starts, tiers, wins, strict=True):
        e = _materialize(gamma, _shifted_weight(lg, _gather_rows(m_pad, st, win).reshape(
            lg.shape)))
        # One plane per scatter: its updates have the pairs' own shape, so producing them is
        # one vectorised multiply (interleaved w, wr, wg, wb rows were measured 2.5x slower
        # to produce than to scatter).
        for k, plane in enumerate(_planes(config, e, t.color, zd)):
            acc[k] = _scatter_rows("add", acc[k], st, plane.reshape(-1, win))
    acc = [a[pad:pad + hw] for a in acc]
    sum_wz = acc[4] if config.with_depth else None
    return (acc[0], jnp.stack(acc[1:4], -1), sum_wz, m, covered), (m_pad, tuple(starts),
                                                                  tuple(pairs))


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _accumulate(config, wins, gamma, intr, tiers):
    return _accumulate_fwd(config, wins, gamma, intr, tiers)[0]


def _accumulate_vjp_fwd(config, wins, gamma, intr, tiers):
    out, (m_pad, starts, pairs) = _accumulate_fwd(config, wins, gamma, intr, tiers)
    return out, (gamma, intr, tiers, m_pad, starts, pairs)


def _row_sums(arrays: tuple[Array, ...]) -> tuple[Array, ...]:
    """Sums over the pair axis of several (M, P) arrays, as one variadic reduction.

    One reduction with several operands is one XLA fusion that evaluates their shared
    producers once per pair. Separate reductions each need their operand as a buffer, and XLA
    writes every divide and square root that they share to memory as an (M, P) array of its
    own, which dominated the backward pass.
    """
    zeros = tuple(jnp.zeros((), a.dtype) for a in arrays)
    return jax.lax.reduce(arrays, zeros, lambda x, y: tuple(a + b for a, b in zip(x, y,
                                                                               strict=True)),
                          (1,))


def _accumulate_vjp_bwd(config, wins, res, cot):
    """Backward of the scatter core, by hand: the transpose of a row scatter is a row gather.

    With e = exp(logit - m) per pair and g_W, g_C, g_Z the cotangents of the pixel sums,
    dL/de = g_W + g_C . colour + g_Z z, dL/dlogit = dL/de e, dL/dcolour = sum over the block
    of e g_C, dL/dz = e g_Z; :func:`blend.pair_logits_vjp` carries these to the sphere
    parameters. The shift m gets no cotangent: the (B5) ratio does not depend on it (it is
    ``stop_gradient`` in every lowering). Everything per pair ends in one variadic reduction
    (``_row_sums``), so this is one XLA fusion per tier.
    """
    gamma, intr, tiers, m_pad, starts, pairs = res
    pad = max(wins)
    dt = m_pad.dtype

    def padded(a):
        return jnp.pad(a.astype(dt), (pad, pad))

    g_planes = [padded(cot[0])] + [padded(cot[1][:, k]) for k in range(3)]
    if config.with_depth:
        g_planes.append(padded(cot[2]))
    # Padded once, not inside every gather that reads them.
    g_planes = _materialize(gamma, g_planes)
    g_gamma = jnp.zeros_like(gamma)
    g_intr = jax.tree_util.tree_map(jnp.zeros_like, intr)
    g_tiers = []
    for i, t in enumerate(tiers):
        win = wins[i]
        st = starts[i]
        # The forward's pair log-weights are kept (one (M, P) buffer), not recomputed.
        lg, zd = pairs[i]
        shape = lg.shape
        e = _shifted_weight(lg, _gather_rows(m_pad, st, win).reshape(shape))
        g = [_gather_rows(p, st, win).reshape(shape) for p in g_planes]
        col = t.color
        g_e = g[0] + g[1] * col[:, 0:1] + g[2] * col[:, 1:2] + g[3] * col[:, 2:3]
        g_zd = None
        if config.with_depth:
            g_e = g_e + g[4] * zd
            g_zd = e * g[4]
        g_logit = g_e * e
        pu, pv, inside = _tier_pixels(config, win, t)
        pc = blend.pair_logits_vjp(
            pu, pv, tuple(c[:, None] for c in t.center), tuple(c[:, None] for c in t.uv),
            t.radius[:, None], t.radius_px[:, None],
            t.ok[:, None] & inside, intr, gamma, config.near, config.far, config.tiny_rule,
            g_logit, g_zd)
        sums = _row_sums((*pc.center, pc.radius, pc.gamma, e * g[1], e * g[2], e * g[3]))
        g_gamma = g_gamma + jnp.sum(sums[4])
        # Apart from the one reduction: XLA drops these when K is a constant.
        g_intr = blend.Intr(*(gi + jnp.sum(pi) for gi, pi in zip(g_intr, pc.intr, strict=True)))
        g_uv = tuple(jnp.zeros_like(c) for c in t.uv)
        g_tiers.append(_Tier(tuple(sums[:3]), g_uv, sums[3], jnp.zeros_like(t.radius_px),
                             jnp.stack(sums[5:], -1), None, jnp.zeros_like(t.u0),
                             jnp.zeros_like(t.v0)))
    return g_gamma, g_intr, tuple(g_tiers)


_accumulate.defvjp(_accumulate_vjp_fwd, _accumulate_vjp_bwd)


def _inclusive_count(mask: Array, block: int = 32) -> Array:
    """cumsum of a (N,) bool mask as int32, by blocked triangular matmuls.

    XLA's CPU cumsum (a reduce-window) was measured 4x slower at N = 921600. Each level sums
    ``block`` entries with one small matmul and recurses on the block totals; float32 holds
    the counts exactly (N < 2^24).
    """
    tri = jnp.triu(jnp.ones((block, block), jnp.float32))  # out[j] = sum_{i <= j} in[i]

    def count(x):
        n = x.shape[0]
        if n <= 4 * block:
            return jnp.cumsum(x)
        rows = -(-n // block)
        within = jnp.dot(jnp.pad(x, (0, rows * block - n)).reshape(rows, block), tri,
                         precision=jax.lax.Precision.HIGHEST)
        total = within[:, -1]
        return (within + (count(total) - total)[:, None]).reshape(-1)[:n]

    return count(mask.astype(jnp.float32)).astype(jnp.int32)


def rasterize_scatter(config: RenderConfig, gamma: Array, s: Spheres, intr: blend.Intr
                      ) -> RenderOutput:
    """Scatter lowering: every sphere writes a block of pixels around its projection.

    Most spheres of a one-sphere-per-pixel cloud touch a couple of pixels, but those that the
    camera approaches grow. Blocks therefore come in tiers: every sphere gets a ``window``-wide
    block, and the largest ones are moved to a few static-capacity tiers of wider blocks
    (``big_tiers``: block width, capacity as a fraction 1/d of the spheres). A sphere that
    fits no tier with room left is clipped to its block and counted in ``overflow``.

    A scatter-max of the pair log-weights finds each pixel's shift m, a second pass
    scatter-adds the shifted weights (rows of contiguous pixels, see ``_scatter_rows``). The
    backward pass is written by hand (``_accumulate``): a gather per pixel plane, then
    :func:`blend.pair_logits_vjp` summed over each sphere's block in one reduction.
    """
    h, w, win = config.height, config.width, config.window
    n = s.radius.shape[0]
    # The blend reads the projected centre and radius only through the tiny rule's comparisons
    # (B2), so they carry no gradient (zero almost everywhere). Stopped here, autodiff does
    # not transpose prepare() and the tier gathers for them with zero cotangents.
    uv = jax.lax.stop_gradient(s.uv)
    radius_px = jax.lax.stop_gradient(s.radius_px)
    reach = jax.lax.stop_gradient(s.reach)
    su, sv = uv
    # The integer pixels strictly within `reach` of u run from floor(u - reach) + 1 to
    # ceil(u + reach) - 1; the block starts at the first of them.
    u0 = jnp.floor(su - reach) + 1.0
    v0 = jnp.floor(sv - reach) + 1.0
    need = jnp.maximum(jnp.ceil(su + reach) - u0, jnp.ceil(sv + reach) - v0)
    on_screen = ((su + reach > -0.5) & (su - reach < w - 0.5)
                 & (sv + reach > -0.5) & (sv - reach < h - 0.5))
    valid = s.valid & on_screen

    tiers, wins = [], [win]
    placed = jnp.zeros((n,), bool)
    rendered_window = jnp.full((n,), win, jnp.float32)
    lower = win
    big = [t for t in config.big_tiers if t[0] > win]
    for i, (tw, divisor) in enumerate(big):
        cap = max(1, -(-n // divisor))
        # The last tier also takes the spheres too big for it: clipped, but drawn.
        fits = need <= tw if i < len(big) - 1 else jnp.ones_like(valid)
        members = valid & (need > lower) & fits
        rank = _inclusive_count(members) - 1
        ok = members & (rank < cap)
        # Members fill slots 0.. in order; the rest write to a dump slot that is cut off.
        ids = jnp.zeros((cap + 1,), jnp.int32).at[jnp.where(ok, rank, cap)].set(
            jnp.arange(n, dtype=jnp.int32), mode="promise_in_bounds")[:cap]
        filled = jnp.arange(cap) < jnp.sum(ok)
        tiers.append(_Tier(tuple(c[ids] for c in s.center), tuple(c[ids] for c in uv),
                           s.radius[ids], radius_px[ids],
                           s.color[ids], filled & s.valid[ids], u0[ids], v0[ids]))
        wins.append(tw)
        placed = placed | ok
        rendered_window = jnp.where(ok, tw, rendered_window)
        lower = tw
    tiers.insert(0, _Tier(s.center, uv, s.radius, radius_px, s.color, valid & ~placed,
                          u0, v0))
    overflow = jnp.sum(valid & (need > rendered_window)).astype(jnp.int32)

    sum_w, sum_wc, sum_wz, m, covered = _accumulate(config, tuple(wins), gamma, intr,
                                                    tuple(tiers))
    m = jax.lax.stop_gradient(m)
    rgb, depth = _combine_and_pack(config, gamma, covered, sum_w, sum_wc, sum_wz, m)
    return RenderOutput(rgb.reshape(h, w, 3), ~covered.reshape(h, w), depth.reshape(h, w),
                        overflow)


def rasterize_tiled(config: RenderConfig, gamma: Array, s: Spheres, intr: blend.Intr
                    ) -> RenderOutput:
    """Tiled lowering: bin spheres to screen tiles, keep each tile's nearest ``capacity``."""
    h, w, ts, cap, tpa = config.height, config.width, config.tile, config.capacity, \
        config.tiles_per_axis
    nty, ntx = math.ceil(h / ts), math.ceil(w / ts)
    nt = nty * ntx
    n = s.radius.shape[0]
    reach = jax.lax.stop_gradient(s.reach)
    uv = jax.lax.stop_gradient(jnp.stack(s.uv, -1))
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
    cx, cy, cz = jax.lax.stop_gradient(s.center)
    t_near = jnp.sqrt(cx * cx + cy * cy + cz * cz) - jax.lax.stop_gradient(s.radius)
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
        lg, zdepth = blend.pair_logits(
            px[:, None].astype(uv.dtype), py[:, None].astype(uv.dtype),
            tuple(c[j][None] for c in s.center), tuple(c[j][None] for c in s.uv),
            s.radius[j][None], s.radius_px[j][None], (ok & valid[j])[None],
            intr, gamma, config.near, config.far, config.tiny_rule, config.with_depth)
        m_sph = jnp.max(lg, axis=-1)
        m = jax.lax.stop_gradient(jnp.maximum(m_sph, bg_logit))
        e = _shifted_weight(lg, m[:, None])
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

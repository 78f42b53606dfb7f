"""Soft sphere rasterizer: every point is a coloured sphere, blended per pixel by Eq. (B5).

Two lowerings of the one blend of :mod:`jaxcomp.render.blend`, both at fixed shapes and made of
jax.lax primitives, so each jit-compiles into one XLA graph:

* ``scatter`` (the CPU default): each sphere writes a static ``window`` x ``window`` block of
  pixels around its projection. A scatter-max finds each pixel's largest log-weight, a gather and
  scatter-adds accumulate the shifted weights in pixel planes, one index per block row. Its
  reverse mode is written by hand (``_accumulate``).
* ``tiled`` (the default elsewhere): screen tiles of ``tile`` x ``tile`` px. Each sphere is
  binned to the tiles its footprint touches, the (tile, depth) keys are sorted, each tile keeps
  its ``capacity`` nearest candidates, and every pixel evaluates its tile's candidates densely
  (no scatter, so no write contention between spheres).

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

MIN_LOG_WEIGHT = -60.0  # shifted weights below e^-60 are flushed to zero (_shifted_weight)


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
    reach: tuple[Array, Array]  # (N,) u and v half extents of the footprint [px]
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
    x, y, z = centers_cam[:, 0], centers_cam[:, 1], centers_cam[:, 2]
    in_front = z > config.near
    # One reciprocal, multiplied: XLA CPU gives each of four divides by z a buffer of its own.
    inv_z = 1.0 / jnp.where(in_front, z, 1.0)
    u = (K[0, 0] * x + K[0, 1] * y) * inv_z + K[0, 2]
    v = K[1, 1] * y * inv_z + K[1, 2]
    f = jnp.maximum(K[0, 0], K[1, 1])
    radius_px = f * radii * inv_z
    # The sphere's silhouette, a conic, spans u_c +- fx r (sqrt(x^2 + z^2 - r^2) + |x| r / z)
    # / (z^2 - r^2) about the projected centre u_c (the planes through the camera centre
    # tangent to the sphere and parallel to the image's v axis), and likewise in v with y:
    # exact, and per axis, so that an off-axis sphere, stretched along its radial line, is
    # not given a square block as wide as its long axis in both directions. The blend's
    # closeness (B1) covers a slightly smaller cone than the silhouette. A sphere that holds
    # the camera plane (z <= r) has no bounded silhouette: its reach is a large number.
    r2 = radii * radii
    denom = z * z - r2
    inv_d = 1.0 / jnp.where(denom > 0, denom, 1.0)

    def half_extent(a, fa):
        ext = fa * radii * (jnp.sqrt(jnp.maximum(a * a + denom, 0.0)) + jnp.abs(a) * radii
                            * inv_z) * inv_d
        return blend.reach_px(jnp.where(denom > 0, ext, 1e6), config.tiny_rule)

    reach = (half_extent(x, K[0, 0]), half_extent(y, K[1, 1]))
    return Spheres((x, y, z), (u, v), radii, radius_px, reach, colors,
                   valid & in_front & (radii > 0))


def _combine_and_pack(config, gamma, covered, sum_w, sum_wc, sum_wz, m):
    """(rgb, depth) of (B5) from the shifted sums; depth is zeros without ``with_depth``."""
    bg_w = jnp.exp(blend.background_logit(gamma, config.bg_eps) - m)
    rgb, depth = blend.normalise(sum_w, sum_wc, sum_wz, bg_w,
                                 jnp.asarray(config.bg_color, sum_wc.dtype), covered)
    if depth is None:
        depth = jnp.zeros_like(sum_w)
    return rgb, depth


def _fusion_barrier(gamma: Array, tree):
    """Returns ``tree``'s values unchanged, as buffers that later ops cannot fuse into.

    On the CPU the tree passes through a ``lax.cond`` on the run-time predicate gamma > 0 whose
    two branches both return it unchanged; off the CPU the tree is returned as it is.
    """
    if jax.default_backend() != "cpu":
        return tree
    # XLA CPU fuses a producer into every consumer, scatter loops included, recomputing it in
    # each; it drops optimization_barrier before fusion, but keeps a conditional. JAX drops a
    # cond whose branches both forward their operand, so one branch negates twice (exact).
    return jax.lax.cond(jax.lax.stop_gradient(gamma) > 0, lambda t: t,
                        lambda t: jax.tree_util.tree_map(_negate_twice, t), tree)


def _negate_twice(x: Array) -> Array:
    return jnp.negative(jnp.negative(x))


def _row_starts(config: RenderConfig, u0: Array, v0: Array, window: int, pad: int) -> Array:
    """Flat start index of each pixel row of every sphere's block, in the padded image.

    A sphere's window x window block is written as ``window`` rows of ``window`` contiguous
    pixels of the row-major image, padded by ``pad`` >= window - 1 pixels at both ends, so a row
    that starts left of the image (u0 < 0) or ends right of it stays in bounds. The pixels of
    such a row outside the image wrap onto neighbouring rows, and carry neutral updates there
    (their pairs are not covered: logit -inf, weight 0). Rows above or below the image hold only
    neutral updates and are parked at index 0.

    Args:
      u0, v0: (M,) float block corners [px].

    Returns:
      (M, window) int32 start indices into an array of H W + 2 pad pixels.
    """
    h, w = config.height, config.width
    v = v0[:, None] + jnp.arange(window, dtype=v0.dtype)[None, :]
    start = pad + v * w + u0[:, None]
    start = jnp.where((v >= 0) & (v <= h - 1), start, 0.0)
    # Only rows with no pixel inside the image can reach past the padding; clamping moves them.
    return jnp.clip(start, 0, h * w + 2 * pad - window).astype(jnp.int32)


def _scatter_rows(kind: str, operand: Array, starts: Array, rows: Array, channels: int = 1
                  ) -> Array:
    """Scatters rows of contiguous pixels into a flat padded image (max or add).

    Args:
      kind: "max" or "add".
      operand: (P * channels,) flat padded image.
      starts: (R,) int32 pixel index of each row's first pixel.
      rows: (R, window * channels) values.
    """
    # One index per row, not per pixel: XLA CPU moves a row as one window (add 3x, max 2.8x).
    dn = jax.lax.ScatterDimensionNumbers(update_window_dims=(1,), inserted_window_dims=(),
                                         scatter_dims_to_operand_dims=(0,))
    op = jax.lax.scatter_max if kind == "max" else jax.lax.scatter_add
    return op(operand, (starts * channels)[:, None], rows, dn, mode="promise_in_bounds",
              indices_are_sorted=False, unique_indices=False)


def _gather_rows(flat: Array, starts: Array, window: int) -> Array:
    """(R, window) rows of ``window`` contiguous pixels of a flat padded image (one channel)."""
    dn = jax.lax.GatherDimensionNumbers(offset_dims=(1,), collapsed_slice_dims=(),
                                        start_index_map=(0,))
    return jax.lax.gather(flat, starts[:, None], dn, (window,), mode="promise_in_bounds")


class _Tier(NamedTuple):
    """The spheres of one block width, as the scatter core reads them (leading axis M)."""

    center: tuple[Array, Array, Array]  # (M,) each
    uv: tuple[Array, Array]
    radius: Array  # (M,)
    radius_px: Array  # (M,)
    color: Array  # (M, 3)
    drawn: Array  # (M,) bool: drawn in this tier
    u0: Array  # (M,) block corner [px], no gradient
    v0: Array  # (M,)


def _tier_pixels(config: RenderConfig, window: int, tier: _Tier):
    """Pixel centres (pu, pv) of every sphere's window x window block as (M, window^2), and
    which of them lie in the image.

    One row per sphere, its block's pixels row-major, so that (M, window^2) reshapes for free
    to the (M window, window) pixel rows that the scatters take.
    """
    # (M, window^2), not (M, window, window): XLA CPU vectorises the minor axis (2.7x faster).
    h, w = config.height, config.width
    # Host constants, not an iota and an integer divmod inside every fusion that reads them.
    oy, ox = np.divmod(np.arange(window * window), window)
    pu = tier.u0[:, None] + jnp.asarray(ox, tier.u0.dtype)[None, :]
    pv = tier.v0[:, None] + jnp.asarray(oy, tier.u0.dtype)[None, :]
    inside = (pu >= 0) & (pu <= w - 1) & (pv >= 0) & (pv <= h - 1)
    return pu, pv, inside


def _tier_pairs(config: RenderConfig, window: int, gamma: Array, intr: blend.Intrinsics,
                tier: _Tier):
    """Pair log-weights (and z-depths) of a tier against its blocks, as (M, window^2)."""
    pu, pv, inside = _tier_pixels(config, window, tier)
    return blend.pair_logits(
        pu, pv, tuple(c[:, None] for c in tier.center), tuple(c[:, None] for c in tier.uv),
        tier.radius[:, None], tier.radius_px[:, None], tier.drawn[:, None] & inside, intr,
        gamma, config.near, config.far, config.tiny_rule, config.with_depth)


def _shifted_weight(logit: Array, m_rows: Array) -> Array:
    """exp(logit - m), flushed to 0 below e^MIN_LOG_WEIGHT.

    Shifted weights that small are far below float32 resolution against the pixel's largest
    weight (1).
    """
    d = logit - m_rows
    # Not left to underflow: denormals are ~100x slower on x86 (2x slower renders at 1e-5).
    return jnp.where(d > MIN_LOG_WEIGHT, jnp.exp(jnp.maximum(d, MIN_LOG_WEIGHT)), 0.0)


def _planes(config: RenderConfig, weight: Array, color: Array, zdepth: Array | None
            ) -> list[Array]:
    """Per-pair values of the accumulated pixel planes: w, w r, w g, w b (and w z), (M, P)."""
    planes = [weight] + [weight * color[:, k:k + 1] for k in range(3)]
    if config.with_depth:
        planes.append(weight * zdepth)
    return planes


def _accumulate_fwd(config: RenderConfig, windows: tuple[int, ...], gamma: Array,
                    intr: blend.Intrinsics, tiers: tuple[_Tier, ...]):
    """The scatter core: per-pixel sums of (B5) over every tier's blocks.

    Returns:
      ((sum_w, sum_wc, sum_wz, m, covered), residuals): flat (H W,) sums of the shifted
      weights w exp(-m), times colour (H W, 3) and times z-depth (None without depth), the
      shift m (the pixel's largest log-weight, or the background's), coverage; and, for the
      backward pass, m padded as the rows read it, the row starts and the pair terms.
    """
    h, w = config.height, config.width
    hw, pad = h * w, max(windows)
    dtype = tiers[0].radius.dtype
    pairs, starts = [], []
    for tier, window in zip(tiers, windows, strict=True):
        tier_starts = _row_starts(config, tier.u0, tier.v0, window, pad).reshape(-1)
        pairs.append(_fusion_barrier(gamma, _tier_pairs(config, window, gamma, intr, tier)))
        starts.append(_fusion_barrier(gamma, tier_starts))
    m_pad = jnp.full((hw + 2 * pad,), -jnp.inf, dtype)
    for (logit, _), tier_starts, window in zip(pairs, starts, windows, strict=True):
        m_pad = _scatter_rows("max", m_pad, tier_starts, logit.reshape(-1, window))
    m_sph = m_pad[pad:pad + hw]
    covered = m_sph > -jnp.inf
    # The shift m cancels in (B5); it only has to bound every logit, background included.
    m = jnp.maximum(m_sph, blend.background_logit(gamma, config.bg_eps))
    m_pad = jnp.pad(m, (pad, pad))
    n_planes = 5 if config.with_depth else 4
    acc = [jnp.zeros((hw + 2 * pad,), dtype) for _ in range(n_planes)]
    for (logit, zdepth), tier_starts, tier, window in zip(pairs, starts, tiers, windows,
                                                          strict=True):
        m_rows = _gather_rows(m_pad, tier_starts, window).reshape(logit.shape)
        weight = _fusion_barrier(gamma, _shifted_weight(logit, m_rows))
        # One plane per scatter: interleaved (w, wr, wg, wb) rows were 2.5x slower to produce.
        for k, plane in enumerate(_planes(config, weight, tier.color, zdepth)):
            acc[k] = _scatter_rows("add", acc[k], tier_starts, plane.reshape(-1, window))
    acc = [a[pad:pad + hw] for a in acc]
    sum_wz = acc[4] if config.with_depth else None
    return (acc[0], jnp.stack(acc[1:4], -1), sum_wz, m, covered), (m_pad, tuple(starts),
                                                                  tuple(pairs))


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _accumulate(config, windows, gamma, intr, tiers):
    return _accumulate_fwd(config, windows, gamma, intr, tiers)[0]


def _accumulate_vjp_fwd(config, windows, gamma, intr, tiers):
    out, (m_pad, starts, pairs) = _accumulate_fwd(config, windows, gamma, intr, tiers)
    return out, (gamma, intr, tiers, m_pad, starts, pairs)


def _row_sums(arrays: tuple[Array, ...]) -> tuple[Array, ...]:
    """Sums over the pair axis of several (M, P) arrays, as one variadic reduction."""
    # One reduction, one fusion: separate ones would each write the divides and square roots
    # they share to an (M, P) buffer, which dominated the backward pass.
    zeros = tuple(jnp.zeros((), a.dtype) for a in arrays)
    return jax.lax.reduce(arrays, zeros, lambda x, y: tuple(a + b for a, b in zip(x, y,
                                                                               strict=True)),
                          (1,))


def _accumulate_vjp_bwd(config, windows, res, cot):
    """Backward of the scatter core, by hand: the transpose of a row scatter is a row gather.

    With e = exp(logit - m) per pair and g_W, g_C, g_Z the cotangents of the pixel sums,
    dL/de = g_W + g_C . colour + g_Z z, dL/dlogit = dL/de e, dL/dcolour = sum over the block
    of e g_C, dL/dz = e g_Z; :func:`blend.pair_logits_vjp` carries these to the sphere
    parameters, summed over each sphere's block (``_row_sums``). The shift m gets no cotangent:
    the (B5) ratio does not depend on it (it is ``stop_gradient`` in every lowering).
    """
    gamma, intr, tiers, m_pad, starts, pairs = res
    pad = max(windows)
    dtype = m_pad.dtype

    def padded(a):
        return jnp.pad(a.astype(dtype), (pad, pad))

    g_planes = [padded(cot[0])] + [padded(cot[1][:, k]) for k in range(3)]
    if config.with_depth:
        g_planes.append(padded(cot[2]))
    # Padded once, not inside every gather that reads them.
    g_planes = _fusion_barrier(gamma, g_planes)
    g_gamma = jnp.zeros_like(gamma)
    g_intr = jax.tree_util.tree_map(jnp.zeros_like, intr)
    g_tiers = []
    for tier, window, tier_starts, (logit, zdepth) in zip(tiers, windows, starts, pairs,
                                                          strict=True):
        # The forward's pair log-weights are kept (one (M, P) buffer), not recomputed.
        shape = logit.shape
        weight = _shifted_weight(logit, _gather_rows(m_pad, tier_starts, window).reshape(shape))
        g = [_gather_rows(p, tier_starts, window).reshape(shape) for p in g_planes]
        col = tier.color
        g_weight = g[0] + g[1] * col[:, 0:1] + g[2] * col[:, 1:2] + g[3] * col[:, 2:3]
        g_zdepth = None
        if config.with_depth:
            g_weight = g_weight + g[4] * zdepth
            g_zdepth = weight * g[4]
        g_logit = g_weight * weight
        pu, pv, inside = _tier_pixels(config, window, tier)
        pair_cot = blend.pair_logits_vjp(
            pu, pv, tuple(c[:, None] for c in tier.center), tuple(c[:, None] for c in tier.uv),
            tier.radius[:, None], tier.radius_px[:, None],
            tier.drawn[:, None] & inside, intr, gamma, config.near, config.far,
            config.tiny_rule, g_logit, g_zdepth)
        # Everything per pair ends in this one reduction: one XLA fusion per tier.
        sums = _row_sums((*pair_cot.center, pair_cot.radius, pair_cot.gamma, weight * g[1],
                          weight * g[2], weight * g[3]))
        g_gamma = g_gamma + jnp.sum(sums[4])
        # Apart from the one reduction: XLA drops these when K is a constant.
        g_intr = blend.Intrinsics(*(gi + jnp.sum(pi)
                                    for gi, pi in zip(g_intr, pair_cot.intr, strict=True)))
        g_uv = tuple(jnp.zeros_like(c) for c in tier.uv)
        g_tiers.append(_Tier(tuple(sums[:3]), g_uv, sums[3], jnp.zeros_like(tier.radius_px),
                             jnp.stack(sums[5:], -1), None, jnp.zeros_like(tier.u0),
                             jnp.zeros_like(tier.v0)))
    return g_gamma, g_intr, tuple(g_tiers)


_accumulate.defvjp(_accumulate_vjp_fwd, _accumulate_vjp_bwd)


def _inclusive_count(mask: Array, block: int = 32) -> Array:
    """cumsum of a (N,) bool mask as int32, by blocked triangular matmuls.

    Each level sums ``block`` entries with one small matmul and recurses on the block totals;
    float32 holds the counts exactly (N < 2^24).
    """
    # Not jnp.cumsum: XLA CPU's cumsum (a reduce-window) was 4x slower at N = 921600.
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


def _clipped_corner(su: Array, sv: Array, u0: Array, v0: Array, need: Array, window: int
                    ) -> tuple[Array, Array]:
    """Block corners: the footprint's own, or, for a sphere that needs more than ``window``
    pixels (clipped), a block centred on its projection, so that the clipped sphere keeps
    its middle rather than its upper left corner."""
    half = (window - 1) / 2.0
    clipped = need > window
    return (jnp.where(clipped, jnp.round(su - half), u0),
            jnp.where(clipped, jnp.round(sv - half), v0))


def rasterize_scatter(config: RenderConfig, gamma: Array, spheres: Spheres, intr: blend.Intrinsics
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
    h, w, window = config.height, config.width, config.window
    n = spheres.radius.shape[0]
    # The blend reads the projected centre and radius only through the tiny rule's comparisons
    # (B2), so they carry no gradient (zero almost everywhere); stopped here, autodiff does not
    # transpose prepare() and the tier gathers for them.
    uv = jax.lax.stop_gradient(spheres.uv)
    radius_px = jax.lax.stop_gradient(spheres.radius_px)
    ru, rv = jax.lax.stop_gradient(spheres.reach)
    su, sv = uv
    # The integer pixels strictly within `reach` of u run from floor(u - reach) + 1 to
    # ceil(u + reach) - 1; the block starts at the first of them.
    u0 = jnp.floor(su - ru) + 1.0
    v0 = jnp.floor(sv - rv) + 1.0
    need = jnp.maximum(jnp.ceil(su + ru) - u0, jnp.ceil(sv + rv) - v0)
    on_screen = ((su + ru > -0.5) & (su - ru < w - 0.5)
                 & (sv + rv > -0.5) & (sv - rv < h - 0.5))
    valid = spheres.valid & on_screen

    tiers, windows = [], [window]
    placed = jnp.zeros((n,), bool)
    rendered_window = jnp.full((n,), window, jnp.float32)
    lower = window
    big = [t for t in config.big_tiers if t[0] > window]
    for i, (tier_window, divisor) in enumerate(big):
        capacity = max(1, -(-n // divisor))
        # The last tier also takes the spheres too big for it: clipped, but drawn.
        fits = need <= tier_window if i < len(big) - 1 else jnp.ones_like(valid)
        members = valid & (need > lower) & fits
        # Then the spheres that overflowed the narrower tiers, in the slots left: a full tier
        # spills upwards instead of clipping its spheres into a grid of pinholes.
        spill = valid & ~placed & (need > window) & (need <= lower)
        n_members = jnp.sum(members.astype(jnp.int32))
        rank = jnp.where(members, _inclusive_count(members) - 1,
                         n_members + _inclusive_count(spill) - 1)
        kept = (members | spill) & (rank < capacity)
        # Members fill slots 0.. in order; the rest write to a dump slot that is cut off.
        ids = jnp.zeros((capacity + 1,), jnp.int32).at[jnp.where(kept, rank, capacity)].set(
            jnp.arange(n, dtype=jnp.int32), mode="promise_in_bounds")[:capacity]
        filled = jnp.arange(capacity) < jnp.sum(kept)
        tiers.append(_Tier(tuple(c[ids] for c in spheres.center), tuple(c[ids] for c in uv),
                           spheres.radius[ids], radius_px[ids], spheres.color[ids],
                           filled & spheres.valid[ids],
                           *_clipped_corner(su[ids], sv[ids], u0[ids], v0[ids], need[ids],
                                            tier_window)))
        windows.append(tier_window)
        placed = placed | kept
        rendered_window = jnp.where(kept, tier_window, rendered_window)
        lower = tier_window
    tiers.insert(0, _Tier(spheres.center, uv, spheres.radius, radius_px, spheres.color,
                          valid & ~placed, *_clipped_corner(su, sv, u0, v0, need, window)))
    overflow = jnp.sum(valid & (need > rendered_window)).astype(jnp.int32)

    sum_w, sum_wc, sum_wz, m, covered = _accumulate(config, tuple(windows), gamma, intr,
                                                    tuple(tiers))
    m = jax.lax.stop_gradient(m)
    rgb, depth = _combine_and_pack(config, gamma, covered, sum_w, sum_wc, sum_wz, m)
    return RenderOutput(rgb.reshape(h, w, 3), ~covered.reshape(h, w), depth.reshape(h, w),
                        overflow)


def rasterize_tiled(config: RenderConfig, gamma: Array, spheres: Spheres, intr: blend.Intrinsics
                    ) -> RenderOutput:
    """Tiled lowering: bin spheres to screen tiles, keep each tile's nearest ``capacity``."""
    h, w, tile, capacity = config.height, config.width, config.tile, config.capacity
    # A sphere is binned to at most this many tiles along each axis, from its first one on;
    # the rest of its footprint's tiles are counted as overflow.
    sphere_tiles_per_axis = config.tiles_per_axis
    n_tiles_y, n_tiles_x = math.ceil(h / tile), math.ceil(w / tile)
    n_tiles = n_tiles_y * n_tiles_x
    n = spheres.radius.shape[0]
    ru, rv = jax.lax.stop_gradient(spheres.reach)
    uv = jax.lax.stop_gradient(jnp.stack(spheres.uv, -1))
    # Tiles overlapped by the footprint's bounding box, clipped to the screen.
    tx0 = jnp.floor((jnp.clip(uv[:, 0] - ru, -0.5, w - 0.5) + 0.5) / tile)
    tx1 = jnp.floor((jnp.clip(uv[:, 0] + ru, -0.5, w - 0.5) + 0.5) / tile)
    ty0 = jnp.floor((jnp.clip(uv[:, 1] - rv, -0.5, h - 0.5) + 0.5) / tile)
    ty1 = jnp.floor((jnp.clip(uv[:, 1] + rv, -0.5, h - 0.5) + 0.5) / tile)
    tx1 = jnp.minimum(tx1, n_tiles_x - 1)
    ty1 = jnp.minimum(ty1, n_tiles_y - 1)
    on_screen = ((uv[:, 0] + ru > -0.5) & (uv[:, 0] - ru < w - 0.5)
                 & (uv[:, 1] + rv > -0.5) & (uv[:, 1] - rv < h - 0.5))
    valid = spheres.valid & on_screen
    offsets = jnp.arange(sphere_tiles_per_axis, dtype=uv.dtype)
    tx = tx0[:, None, None] + offsets[None, None, :]
    ty = ty0[:, None, None] + offsets[None, :, None]
    use = valid[:, None, None] & (tx <= tx1[:, None, None]) & (ty <= ty1[:, None, None])
    clipped = jnp.sum(valid * ((tx1 - tx0 + 1) * (ty1 - ty0 + 1))) - jnp.sum(use)
    tile_id = jnp.where(use, ty * n_tiles_x + tx, n_tiles).astype(jnp.int32).reshape(-1)
    # Sort key: the nearest possible hit, so a tile keeps its front-most candidates.
    cx, cy, cz = jax.lax.stop_gradient(spheres.center)
    t_near = jnp.sqrt(cx * cx + cy * cy + cz * cz) - jax.lax.stop_gradient(spheres.radius)
    key = jnp.broadcast_to(t_near[:, None, None], use.shape).reshape(-1)
    sphere_id = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None, None],
                                 use.shape).reshape(-1)
    tile_sorted, _, sphere_sorted = jax.lax.sort((tile_id, key, sphere_id), num_keys=2)
    starts = jnp.searchsorted(tile_sorted, jnp.arange(n_tiles + 1, dtype=jnp.int32),
                              side="left")
    counts = starts[1:] - starts[:-1]
    overflow = (clipped + jnp.sum(jnp.maximum(counts - capacity, 0))).astype(jnp.int32)
    k = jnp.arange(capacity, dtype=jnp.int32)
    slot = starts[:-1, None] + k[None, :]
    candidates = jnp.where(k[None, :] < counts[:, None],
                           sphere_sorted[jnp.clip(slot, 0, sphere_sorted.shape[0] - 1)],
                           -1)  # (n_tiles, capacity), -1 for empty slots

    ly, lx = jnp.meshgrid(jnp.arange(tile, dtype=uv.dtype), jnp.arange(tile, dtype=uv.dtype),
                          indexing="ij")
    lx, ly = lx.reshape(-1), ly.reshape(-1)
    bg_logit = blend.background_logit(gamma, config.bg_eps)

    def one_tile(args):
        tile_index, tile_candidates = args
        px = (tile_index % n_tiles_x) * tile + lx  # (tile^2,)
        py = (tile_index // n_tiles_x) * tile + ly
        filled = tile_candidates >= 0
        j = jnp.where(filled, tile_candidates, 0)
        logit, zdepth = blend.pair_logits(
            px[:, None].astype(uv.dtype), py[:, None].astype(uv.dtype),
            tuple(c[j][None] for c in spheres.center), tuple(c[j][None] for c in spheres.uv),
            spheres.radius[j][None], spheres.radius_px[j][None], (filled & valid[j])[None],
            intr, gamma, config.near, config.far, config.tiny_rule, config.with_depth)
        m_sph = jnp.max(logit, axis=-1)
        m = jax.lax.stop_gradient(jnp.maximum(m_sph, bg_logit))
        weight = _shifted_weight(logit, m[:, None])
        sum_w = weight.sum(-1)
        sum_wc = weight @ spheres.color[j]
        sum_wz = (weight * zdepth).sum(-1) if config.with_depth else None
        rgb, depth = _combine_and_pack(config, gamma, m_sph > -jnp.inf, sum_w, sum_wc, sum_wz,
                                       m)
        return rgb, depth, m_sph > -jnp.inf

    rgb, depth, cov = jax.lax.map(one_tile, (jnp.arange(n_tiles, dtype=jnp.int32), candidates),
                                  batch_size=min(config.tile_batch, n_tiles))

    def untile(a):
        a = a.reshape((n_tiles_y, n_tiles_x, tile, tile) + a.shape[2:])
        a = jnp.swapaxes(a, 1, 2).reshape((n_tiles_y * tile, n_tiles_x * tile) + a.shape[4:])
        return a[:h, :w]

    return RenderOutput(untile(rgb), ~untile(cov), untile(depth), overflow)


def _check_gamma(gamma) -> None:
    """Raises ValueError for a concrete gamma that is not a finite number > 0."""
    if isinstance(gamma, jax.core.Tracer):
        return
    g = np.asarray(gamma)
    if g.shape != () or not (np.isfinite(g) and g > 0):
        raise ValueError(f"gamma must be a finite scalar > 0 (the Pulsar blend is undefined "
                         f"otherwise), got {gamma!r}")


def rasterize(config: RenderConfig, gamma: Array, centers_cam: Array, colors: Array,
              radii: Array, valid: Array, K: Array) -> RenderOutput:
    """Renders camera-frame spheres with the configured lowering.

    The blend (B4)-(B5) is defined for gamma > 0 only. A concrete gamma outside that (0,
    negative, inf or NaN) raises ValueError; a traced one (under jit, grad or vmap) cannot be
    checked, and gives an image and a depth map that are NaN everywhere.

    Args:
      config: static render settings.
      gamma: () blending temperature, finite and > 0 (differentiable).
      centers_cam: (N, 3) sphere centres in the target camera frame.
      colors: (N, 3) float colours in [0, 1].
      radii: (N,) world radii [m].
      valid: (N,) bool, False for points to ignore.
      K: (3, 3) target intrinsics.

    Returns:
      RenderOutput for the (config.height, config.width) image.

    Raises:
      ValueError: a concrete gamma is not a finite number > 0, or the lowering is unknown.
    """
    _check_gamma(gamma)
    centers_cam = jnp.asarray(centers_cam)
    dtype = centers_cam.dtype
    colors, radii = jnp.asarray(colors, dtype), jnp.asarray(radii, dtype)
    valid, K = jnp.asarray(valid, bool), jnp.asarray(K, dtype)
    gamma = jnp.asarray(gamma, dtype)
    spheres = prepare(config, centers_cam, colors, radii, valid, K)
    intr = blend.Intrinsics.from_K(K)
    lowering = config.resolved_lowering()
    if lowering == "scatter":
        out = rasterize_scatter(config, gamma, spheres, intr)
    elif lowering == "tiled":
        out = rasterize_tiled(config, gamma, spheres, intr)
    else:
        raise ValueError(f"unknown lowering {config.lowering!r}")
    # Loud, not plausible: outside gamma > 0 the lowerings give blank or depth-inverted images.
    gamma_ok = (gamma > 0) & jnp.isfinite(gamma)
    return out._replace(image=jnp.where(gamma_ok, out.image, jnp.nan),
                        depth=jnp.where(gamma_ok, out.depth, jnp.nan))

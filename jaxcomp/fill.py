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
import functools
import math

import jax
import jax.numpy as jnp

from jaxcomp import camera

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


# The sky's connectivity fill works on bit-packed masks: bit b of word j of row y is pixel
# (y, 32 j + b), so a propagation step is a few integer ops on H x W/32 words. The former run
# labelling (a cumsum and a segment_max scatter over every pixel, per pass) took 100 ms at 720p
# on the 2-core CPU, where this takes 5 ms (`jaxcomp bench`'s sky_fill).
_BITS = 32
_U32 = jnp.uint32


def _pack(mask: Array) -> Array:
    """(H, W) bool -> (H, ceil(W / 32)) uint32, bit b of word j = column 32 j + b (zeros past
    W)."""
    h, w = mask.shape
    nw = -(-w // _BITS)
    m = jnp.pad(mask, ((0, 0), (0, nw * _BITS - w))).reshape(h, nw, _BITS).astype(_U32)
    return jnp.sum(m << jnp.arange(_BITS, dtype=_U32), axis=-1, dtype=_U32)


def _unpack(words: Array, width: int) -> Array:
    """The inverse of :func:`_pack`: (H, nw) uint32 -> (H, width) bool."""
    h, nw = words.shape
    bits = (words[..., None] >> jnp.arange(_BITS, dtype=_U32)) & _U32(1)
    return bits.reshape(h, nw * _BITS)[:, :width].astype(bool)


def _shift_along(x: Array, k, axis: int, towards_high: bool) -> Array:
    """``x`` moved by ``k`` entries along ``axis``, zeros shifted in: out[i] = x[i - k]
    (``towards_high``) or x[i + k]. ``k`` is an int or a traced integer; dynamic_slice clamps
    its start, so k >= the length gives zeros."""
    n = x.shape[axis]
    if isinstance(k, int):
        pad = [(0, 0)] * x.ndim
        pad[axis] = (k, 0) if towards_high else (0, k)
        kept = (slice(0, n - k) if towards_high else slice(k, n))
        return jnp.pad(x[(slice(None),) * axis + (kept,)], pad)
    z = jnp.zeros_like(x)
    if towards_high:
        return jax.lax.dynamic_slice_in_dim(jnp.concatenate([z, x], axis), n - k, n, axis)
    return jax.lax.dynamic_slice_in_dim(jnp.concatenate([x, z], axis), k, n, axis)


def _down(x: Array, k: Array) -> Array:
    """Rows of a (2, H, nw) stack moved down by k: out[:, y] = x[:, y - k]."""
    return _shift_along(x, k, 1, True)


def _bits_over(x: Array, r: Array, right: bool) -> Array:
    """Packed rows (H, nw) moved by r columns, 0 < r < 32 (traced uint32): out[c] = x[c - r]
    (``right``) or x[c + r]; the bits that leave a word enter its neighbour."""
    nb = _shift_along(x, 1, 1, right)  # the neighbour word the bits cross from
    if right:
        return (x << r) | (nb >> (_U32(_BITS) - r))
    return (x >> r) | (nb << (_U32(_BITS) - r))


def _row_steps(width: int) -> tuple[Array, Array]:
    """The doubling steps along rows, split at a word: (r,) uint32 bit steps 1, 2, .., 16 and
    (m,) word steps 1, 2, 4, .. (each 32 columns), together spanning ``width``."""
    n = max(1, (width - 1).bit_length())
    nbits = min(n, 5)  # 2^5 = 32 columns: a whole word
    return (2 ** jnp.arange(nbits)).astype(_U32), 2 ** jnp.arange(n - nbits)


def _steps(length: int) -> Array:
    """The doubling steps 1, 2, 4, ... that span ``length``: (n,) ints with 2^n >= length.

    jax's default integer (int64 under x64): with int32 steps under x64, XLA CPU failed to
    compile the scan when run vmapped outside jit ("Failed to translate module to LLVM IR").
    """
    return 2 ** jnp.arange(max(1, (length - 1).bit_length()))


def _ladder(p: Array, shift, length: int) -> Array:
    """(n, ...) the runs' masks of each doubling step: q_0 = p and q_{i+1} = q_i & shift(q_i,
    2^i): q_i holds where the mask holds on the 2^i pixels that end at the pixel.

    They depend on the mask alone, so they are computed once, before the rounds.
    """
    def step(q, k):
        return q & shift(q, k), q

    return jax.lax.scan(step, p, _steps(length))[1]


def _spread(seed, ladder, shift, ks):
    """Hillis-Steele: ``seed`` spread forward through runs, out |= q_i & shift(out, 2^i).

    Each step is one iteration of a scan: unrolled, XLA fuses the steps into one another and
    recomputes each (``out`` is read twice per step), exponentially.
    """
    def step(out, kq):
        k, q = kq
        return out | (q & shift(out, k)), None

    return jax.lax.scan(step, seed, (ks, ladder))[0]


def connected_to_top(mask: Array, max_rounds: int = 64) -> Array:
    """Pixels of ``mask`` 4-connected to the top row through ``mask``.

    Alternates whole-run propagation down columns and along rows until nothing changes (a few
    rounds for sky-like shapes; ``max_rounds`` bounds pathological spirals). A run is a maximal
    segment of True pixels along a column or row; a pass marks every run that holds a marked
    pixel, in both directions at once. The masks are bit-packed (32 pixels a word) and a pass
    is a doubling (Hillis-Steele) scan over them: log2(H) steps down columns, log2(W) along rows.

    Args:
      mask: (H, W) bool.
      max_rounds: bound on vertical+horizontal rounds.

    Returns:
      (H, W) bool.
    """
    h, w = mask.shape
    p = _pack(mask)
    both = lambda x: jnp.stack([x, x[::-1]])  # noqa: E731  (down, and up as down upside down)
    kv = _steps(h)
    qv = _ladder(both(p), _down, h)
    # Along rows, rightwards and leftwards side by side: bit steps (1 to 16 columns, across
    # neighbouring words), then whole-word steps (32, 64, ... columns).
    row_ks = _row_steps(w)

    def row_shift(ab, k, words: bool):
        if words:
            return _shift_along(ab[0], k, 1, True), _shift_along(ab[1], k, 1, False)
        return _bits_over(ab[0], k, True), _bits_over(ab[1], k, False)

    def ladder_step(q, k, words):
        s = row_shift(q, k, words)
        return (q[0] & s[0], q[1] & s[1]), q

    q, qh = (p, p), []
    for words, ks in enumerate(row_ks):
        q, ys = jax.lax.scan(functools.partial(ladder_step, words=bool(words)), q, ks)
        qh.append(ys)

    def vertical(g):
        out = _spread(both(g), qv, _down, kv)
        return out[0] | out[1][::-1]

    def spread_step(ab, kq, words):
        k, q1, q2 = kq
        s = row_shift(ab, k, words)
        return (ab[0] | (q1 & s[0]), ab[1] | (q2 & s[1])), None

    def horizontal(g):
        ab = (g, g)
        for words, (ks, q) in enumerate(zip(row_ks, qh, strict=True)):
            ab = jax.lax.scan(functools.partial(spread_step, words=bool(words)), ab,
                              (ks, *q))[0]
        return ab[0] | ab[1]

    def cond(c):
        prev, cur, i = c
        return (i < max_rounds) & jnp.any(prev != cur)

    def body(c):
        _, cur, i = c
        return cur, horizontal(vertical(cur)), i + 1

    seed = jnp.zeros_like(p).at[0].set(p[0])
    first = vertical(seed)
    _, out, _ = jax.lax.while_loop(cond, body, (seed, first, jnp.int32(0)))
    return _unpack(out, w)


def push_pull(values: Array, valid: Array, levels: int | None = None,
              smooth: bool = False) -> Array:
    """Fills invalid pixels from a pyramid of valid-weighted averages (push-pull).

    Push: average valid values over 2x2 blocks, level by level. Pull: from the coarsest level
    down, each invalid pixel takes the upsampled value of the level above: nearest (each
    coarse cell a constant square), or with ``smooth`` bilinear (half-pixel centres), so that a
    wide hole shows a smooth gradient instead of the pyramid's square blocks (issue 23: the
    blocks are what the eye sees in the demo grid). Valid pixels are returned unchanged.

    Args:
      values: (H, W, C) or (H, W) float.
      valid: (H, W) bool.
      levels: pyramid depth; default enough to reach 1 px.
      smooth: bilinear pull (static).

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
    # Normalise every level to a weighted mean (weights still marking where data was). The
    # full-resolution level needs none: where it has data (valid) the output is v itself.
    means = [(sv / jnp.maximum(sw, 1e-12)[..., None], sw > 0) for sv, sw in pyr[1:]]
    up = _upsample2_linear if smooth else _upsample2
    filled, _ = means[-1]
    for mv, ok in reversed(means[:-1]):
        filled = jnp.where(ok[..., None], mv, up(filled, mv.shape[:2]))
    out = jnp.where(valid[..., None], v, up(filled, (h, w)))
    return out[..., 0] if squeeze else out


def _upsample2(x: Array, shape: tuple[int, int]) -> Array:
    """Nearest 2x upsampling of an (h, w, C) level, cropped to ``shape``."""
    return jnp.repeat(jnp.repeat(x, 2, 0), 2, 1)[: shape[0], : shape[1]]


def _upsample2_linear(x: Array, shape: tuple[int, int]) -> Array:
    """Bilinear 2x upsampling of an (h, w, C) level (half-pixel centres, edges clamped),
    cropped to ``shape``.

    Separable: along an axis, fine sample 2i is 3/4 x[i] + 1/4 x[i-1] and 2i+1 is
    3/4 x[i] + 1/4 x[i+1] (the linear interpolation at half-pixel centres), two shifted adds
    per axis instead of a general resize (the pull runs once per pyramid level)."""

    def along(x, axis):
        n = x.shape[axis]
        prev = jnp.concatenate([jax.lax.slice_in_dim(x, 0, 1, axis=axis),
                                jax.lax.slice_in_dim(x, 0, n - 1, axis=axis)], axis=axis)
        nxt = jnp.concatenate([jax.lax.slice_in_dim(x, 1, n, axis=axis),
                               jax.lax.slice_in_dim(x, n - 1, n, axis=axis)], axis=axis)
        even, odd = 0.75 * x + 0.25 * prev, 0.75 * x + 0.25 * nxt
        out = jnp.stack([even, odd], axis=axis + 1)
        return out.reshape(*x.shape[:axis], 2 * n, *x.shape[axis + 1:])

    return along(along(x, 0), 1)[: shape[0], : shape[1]]


def rays_up(K: Array, R_world_camera: Array, height: int, width: int) -> Array:
    """(H, W) bool: pixels whose viewing ray points above the world's horizontal plane (z up)."""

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
        # Without any valid depth there is nothing to average: those pixels go far (a guard:
        # every pixel is then sky). The branch also materialises the fill: XLA otherwise fuses
        # push-pull's pull chain into every consumer of the depth (the unprojection, the
        # radii, the rasterizer's passes) and recomputes it in each (3x push-pull's own time
        # at 720p on the CPU).
        d = jax.lax.cond(
            jnp.any(known),
            lambda d: jnp.where(interior, push_pull(jnp.where(known, depth, 0.0), known), d),
            lambda d: jnp.where(interior, jnp.asarray(policy.far_depth, d.dtype), d), d)
    elif policy.interior == "near":
        d = jnp.where(interior, policy.min_depth, d)
    elif policy.interior == "far":
        d = jnp.where(interior, policy.far_depth, d)
    else:
        keep = keep & ~interior
    return d, keep

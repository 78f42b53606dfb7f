"""Soft sphere rendering of coloured point clouds (Pulsar-style blending, tiled or scatter).

* :mod:`jaxcomp.render.blend`: the one definition of the blend, Eqs. (B1)-(B5);
* :mod:`jaxcomp.render.raster`: its scatter (CPU) and tiled (GPU) lowerings;
* this module: the sphere radii of a point cloud (footprint rules, Eq. (F1) at a display
  pose).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxcomp.render.raster import RenderConfig, RenderOutput, rasterize

__all__ = ["RenderConfig", "RenderOutput", "rasterize", "sphere_radii", "cover_radii", "PAPER_R",
           "DEFAULT_FOOTPRINT", "COVER_RULES", "DEFAULT_COVER_TOL", "DEFAULT_COVER_MAX"]

PAPER_R = 3e-3  # the paper's radius factor R at 1280 px
DEFAULT_FOOTPRINT = 0.7  # s of the "pixel" rule; measured in eval/footprint.py (docs/renderer.md)


def sphere_radii(points_cam: jnp.ndarray, K: jnp.ndarray, width: int, rule: str = "pixel",
                 scale: float = DEFAULT_FOOTPRINT, paper_R: float = PAPER_R) -> jnp.ndarray:
    """World radius of each point's sphere, measured from the camera that saw it.

    ``rule`` names how the radius is chosen (``PipelineConfig.radius_rule``); each rule has one
    parameter: ``scale`` for "pixel" (``PipelineConfig.footprint_px``), ``paper_R`` for "paper"
    (``PipelineConfig.paper_R``). The other one is ignored.

    Rules:
      * ``"pixel"``: r = s z^2 / (f ||p||), s times the world size of one source pixel at the
        point along its radial line, measured across its ray (a pixel spans z / f on a
        fronto-parallel plane, and cos(theta) = z / ||p|| of that across an off-axis ray).
        Re-rendered from the source view the sphere is s px in radius along the radial line
        everywhere in the image, and s cos(theta) across it (a wide lens' pixel is 1 /
        cos(theta) wider across than along: the gaps :func:`cover_radii` closes), and it
        grows as a camera approaches the point, as the surface it samples does.
      * ``"paper"``: r = R K_w ||P_src - p|| / (2 K_f) (paper, Sec. III-C), with Pulsar's sensor
        width K_w and focal length K_f; since f_px = K_f W / K_w this is R W ||p|| / (2 f_px):
        about R W / 2 px (2 px at 1280 px for R = 3e-3), scaling with the image width.

    Args:
      points_cam: (..., 3) float points p in the source camera frame [m].
      K: (3, 3) source intrinsics; f is the mean of fx and fy [px].
      width: source image width W [px] (read by the "paper" rule only).
      rule: "pixel" or "paper".
      scale: s of the "pixel" rule: the sphere's radius in source pixels, as seen from the
        source camera.
      paper_R: R of the "paper" rule (a fraction of the image width).

    Returns:
      (...,) float radii [m].

    Raises:
      ValueError: an unknown rule.
    """
    f = 0.5 * (K[0, 0] + K[1, 1])
    if rule == "pixel":
        z = points_cam[..., 2]
        t = jnp.linalg.norm(points_cam, axis=-1)
        return scale * z * z / (f * jnp.where(t > 0, t, 1.0))
    if rule == "paper":
        return paper_R * width * jnp.linalg.norm(points_cam, axis=-1) / (2.0 * f)
    raise ValueError(f"unknown radius rule {rule!r} (expected 'pixel' or 'paper')")


COVER_RULES = ("neighbors", "none")
DEFAULT_COVER_TOL = 0.1  # same-surface test of cover_radii: relative source-depth step
DEFAULT_COVER_MAX = 4.0  # cover_radii grows a sphere at most this many times
COVER_MARGIN = 0.02  # cover_radii: over half the cell diagonal, under the nearest centre

# The eight source-grid neighbours (dy, dx) of a pixel; the first four are the nearest.
_NEIGHBOURS = ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1))


def cover_radii(points_dst: jnp.ndarray, radii: jnp.ndarray, valid: jnp.ndarray,
                depth_src: jnp.ndarray, shape: tuple[int, int], tol: float = DEFAULT_COVER_TOL,
                max_growth: float = DEFAULT_COVER_MAX, margin: float = COVER_MARGIN
                ) -> jnp.ndarray:
    """Grows every sphere of a one-per-pixel cloud until it covers the gaps to its neighbours
    in the display view (``PipelineConfig.cover = "neighbors"``).

    The source view samples each surface on its pixel grid; a display camera sees those
    samples as a grid stretched by the local source-to-display warp: by the magnification
    z_src / z_dst, and, where the surface is slanted, by up to (z_src / z_dst)^2 along its
    slope (the ground before a camera that drives forward). A sphere has one radius in every
    direction, so the gaps of the stretched grid open wherever the stretch exceeds what the
    source-view radius holds (with the "pixel" rule's s = 0.7 < 1/sqrt(2), at any stretch,
    and off-axis already at 1: there a source pixel is 1/cos(theta) wider across than along
    its radial line), and every gap shows a hole or the surface behind: the render's
    pinholes. With e_i = c_i / |c_i| the display-frame ray of sphere i and alpha_ij =
    |e_i - e_j| (the angle between two samples, in radians), the radius at the display pose
    is

        r_i' = max(r_i, min(need_i, cap_i)),                                          (F1)
        need_i = (1 + margin) / 2 |c_i| max_{j in N8(i), same surface} alpha_ij,
        cap_i = min(max_growth r_i, (1 - margin) |c_i| min_{j in N4(i)} alpha_ij).

    need_i: every point of a parallelogram cell of the grid lies within half of the longest
    of its sides and diagonals of one of its corners, so each sphere takes half of the longest
    of its eight links (sides and diagonals) to neighbours on its own surface (valid, and
    source depths within ``tol`` of each other: a larger step is an occlusion edge, where a
    gap is a true disocclusion and stays a hole for the filler). cap_i keeps each sphere off
    its four nearest neighbours' rays (any surface), so that no sample overdraws another's
    centre (the source view re-renders exactly, and a magnified texture stays sharp), and
    bounds the growth (a cell stretched more than sqrt(3):1 cannot be covered by round
    spheres without it; what is left of such gaps stays open). It never shrinks a sphere.

    Differentiable (almost everywhere) in the points and the radii, with a hand-written
    reverse mode (``_cover_bwd``; the source depths and validity only select); O(N), fixed
    shapes. The longest and nearest links are found on integer keys that keep 20 of float32's
    23 mantissa bits, so a radius set by a link is within 2^-20 (float64: 2^-49) of (F1).

    Args:
      points_dst: (H W, 3) sphere centres in the display camera frame, row-major over the
        source pixel grid [m].
      radii: (H W,) source-view radii (:func:`sphere_radii`) [m].
      valid: (H W,) bool, spheres that exist.
      depth_src: (H W,) their source-view depths z [m] (the same-surface test).
      shape: (H, W) of the source grid.
      tol: relative depth step between neighbours still taken as one surface.
      max_growth: largest factor r_i' / r_i.
      margin: relative margin of need_i and of the neighbour cap.

    Returns:
      (H W,) radii at the display pose [m].
    """
    return _cover(points_dst, radii, valid, depth_src, tuple(shape), float(tol),
                  float(max_growth), float(margin))


class _Grid(NamedTuple):
    """A (H, W) grid laid out flat with one pixel of padding all round, so that each of a
    pixel's neighbours is a contiguous slice at a fixed offset. (F1) and its derivative work
    on the span of those slices, the "n-domain" from the first real pixel to the last (the
    padding columns between are carried along, neutral): each loop over the neighbours is one
    elementwise XLA loop. (XLA CPU fuses a slice into its consumer, but not a slice that is
    reshaped back to (H, W) first: that made the reverse pass 20x the forward; computing each
    link once and reading it at both ends was 2.5x slower than computing it at both.)"""

    h: int
    w: int

    @property
    def start(self) -> int:  # flat index of the first real pixel
        return self.w + 3

    @property
    def n(self) -> int:
        return (self.h - 1) * (self.w + 2) + self.w

    def pad(self, a: jnp.ndarray, value=0) -> jnp.ndarray:
        """(H, W) -> flat padded, (H + 2) (W + 2)."""
        return jnp.pad(a, 1, constant_values=value).reshape(-1)

    def at(self, a: jnp.ndarray, dy: int, dx: int) -> jnp.ndarray:
        """A flat padded array read at every pixel's (dy, dx) neighbour: the n-domain."""
        start = self.start + dy * (self.w + 2) + dx
        return a[start:start + self.n]

    def spread(self, a: jnp.ndarray, value=0) -> jnp.ndarray:
        """n-domain -> flat padded (the padding columns must hold ``value`` already)."""
        tail = (self.h + 2) * (self.w + 2) - self.start - self.n
        return jnp.pad(a, (self.start, tail), constant_values=value)

    def unpad(self, a: jnp.ndarray) -> jnp.ndarray:
        """n-domain -> (H, W)."""
        return jnp.pad(a, (0, 2)).reshape(self.h, self.w + 2)[:, :self.w]


def _materialize(flag: jnp.ndarray, tree):
    """``tree`` unchanged, as buffers that later XLA fusions read rather than recompute.

    On the CPU the tree passes through a ``lax.cond`` on the run-time ``flag`` (any traced
    boolean) whose branches both return it (the rasterizer's fusion barrier, see
    ``raster._fusion_barrier``): XLA CPU otherwise fuses a producer into each of the eight
    neighbours' slices that read it, recomputing it at each offset (50x slower backward).
    """
    if jax.default_backend() != "cpu":
        return tree
    return jax.lax.cond(flag, lambda x: x, lambda x: jax.tree_util.tree_map(
        lambda a: a if a.dtype == jnp.bool_ else jnp.negative(jnp.negative(a)), x), tree)


def _keyed(alpha2: jnp.ndarray, k: int) -> jnp.ndarray:
    """An integer key of a squared chord and its neighbour k: the float's bits (monotonic for
    floats >= 0) with k in the lowest three, so that one max (min) chain finds the longest
    (nearest) link and which one it is (the value keeps 20 of float32's 23 mantissa bits:
    only the choice of neighbour reads it)."""
    itype = jnp.int32 if alpha2.dtype == jnp.float32 else jnp.int64
    return (jax.lax.bitcast_convert_type(alpha2, itype) & ~7) | k


def _cover_forward(points_dst, radii, valid, depth_src, shape, tol, max_growth, margin):
    """(F1), and what its derivative needs (n-domain): the unit rays, ranges, the active
    branch of each sphere and the neighbour that sets it."""
    h, w = shape
    grid = _Grid(h, w)
    dtype = points_dst.dtype
    x, y, z = (grid.pad(points_dst[:, k].reshape(h, w)) for k in range(3))
    t_pad = jnp.sqrt(x * x + y * y + z * z)
    inv_t = 1.0 / jnp.where(t_pad > 0, t_pad, 1.0)
    # The barrier's predicate from the radii, the source cloud's: unbatched where the poses
    # are vmapped, so that it stays a conditional (a batched predicate makes it a select of
    # both branches, which XLA fuses through). Concrete radii (constants of the caller's jit)
    # would make it concrete, and JAX would drop it: then the points'.
    flag = jnp.isfinite(radii[0] if isinstance(radii, jax.core.Tracer) else points_dst[0, 2])
    # Flat padded, zero in the padding; materialised, not recomputed in every neighbour's read.
    e = _materialize(flag, tuple(a * inv_t for a in (x, y, z)))
    zs = grid.pad(depth_src.reshape(h, w).astype(dtype), 1.0)
    ok = grid.pad(valid.reshape(h, w), False)
    e0 = tuple(grid.at(a, 0, 0) for a in e)
    z0, ok0, t = grid.at(zs, 0, 0), grid.at(ok, 0, 0), grid.at(t_pad, 0, 0)
    r = grid.at(grid.pad(radii.reshape(h, w)), 0, 0)
    itype = _keyed(jnp.zeros((), dtype), 0).dtype
    none_long = jnp.full((grid.n,), -1, itype)  # below every key
    none_near = jnp.full((grid.n,), jnp.iinfo(itype).max, itype)  # above every key
    key_long, key_near = none_long, none_near
    for k, (dy, dx) in enumerate(_NEIGHBOURS):
        zj = grid.at(zs, dy, dx)
        both = ok0 & grid.at(ok, dy, dx)
        alpha2 = sum((a0 - grid.at(a, dy, dx)) ** 2 for a0, a in zip(e0, e, strict=True))
        same = both & (jnp.abs(z0 - zj) <= tol * jnp.minimum(z0, zj))
        key = _keyed(alpha2, k)
        key_long = jnp.maximum(key_long, jnp.where(same, key, none_long))
        if k < 4:  # the four nearest neighbours
            key_near = jnp.minimum(key_near, jnp.where(both, key, none_near))
    key_long, key_near = _materialize(flag, (key_long, key_near))

    def chord(key, none):  # the chord of a key (approximate), 0 or 2 without a link
        bits = jax.lax.bitcast_convert_type(key & ~7, dtype)
        return jnp.sqrt(jnp.maximum(jnp.where(key == none, 0.0, bits), 1e-30))

    linked_near = key_near != none_near
    approx_long = chord(key_long, none_long)
    approx_near = jnp.where(linked_near, chord(key_near, none_near), 2.0)
    c_need, c_cap = 0.5 * (1.0 + margin), 1.0 - margin
    need = c_need * t * approx_long
    link_cap = c_cap * t * approx_near
    cap = jnp.minimum(max_growth * r, link_cap)
    # The branch that sets each radius: 0 its own r, 1 need (its longest link), 2
    # max_growth r, 3 the nearest link; -1 (its own r) for the invalid ones and the padding.
    branch = jnp.where(r >= jnp.minimum(need, cap), 0, jnp.where(
        need <= cap, 1, jnp.where(max_growth * r <= link_cap, 2, 3)))
    branch = jnp.where(ok0, branch, -1)
    k_used = jnp.where(branch == 1, key_long & 7,
                       jnp.where((branch == 3) & linked_near, key_near & 7, -1)).astype(jnp.int32)
    coef = jnp.where(branch == 1, c_need, jnp.where(branch == 3, c_cap, 0.0)).astype(dtype)
    # The keys' chords (a relative 2^-20 off in float32, 2^-49 in float64): the exact one of
    # the link would take another pass over the eight neighbours (4x the forward on XLA CPU).
    out = jnp.where(branch <= 0, r, jnp.where(branch == 2, max_growth * r, jnp.where(
        branch == 1, need, link_cap)))
    res = _materialize(flag, (e, t, branch, k_used, coef))
    return grid.unpad(out).reshape(-1), (*res, flag)


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5, 6, 7))
def _cover(points_dst, radii, valid, depth_src, shape, tol, max_growth, margin):
    return _cover_forward(points_dst, radii, valid, depth_src, shape, tol, max_growth,
                          margin)[0]


def _cover_fwd(points_dst, radii, valid, depth_src, shape, tol, max_growth, margin):
    out, res = _cover_forward(points_dst, radii, valid, depth_src, shape, tol, max_growth,
                              margin)
    return out, (res, valid, depth_src)


def _cover_bwd(shape, tol, max_growth, margin, res, g):
    """Reverse mode of (F1), by hand (autodiff's was 20x the forward on XLA CPU).

    A radius set by a link is r' = C |c_i| |e_i - e_j| (C = (1 + margin)/2 or 1 - margin),
    e = c / |c|, so with D = e_i - e_j, d = |D|, u = D / d and de/dc = (1 - e e^T) / |c|:

        dr'/dc_i = C (e_i d + (1 - e_i e_i^T) u),   dr'/dc_j = -C |c_i| / |c_j| (1 - e_j e_j^T) u;

    r' = r passes g to the radius, r' = max_growth r passes max_growth g. The source depths
    and validity only select (no gradient). Each pixel gathers the terms of the pixels whose
    link ends at it (slices, as the forward), rather than scattering to its neighbours.
    """
    (e, t, branch, k_used, coef, flag), valid, depth_src = res
    h, w = shape
    grid = _Grid(h, w)
    g = grid.at(grid.pad(g.reshape(h, w).astype(t.dtype)), 0, 0)  # zero in the padding
    e0 = tuple(grid.at(a, 0, 0) for a in e)
    # e_j of the link that sets each radius (zero where none).
    ej = [jnp.zeros_like(t) for _ in range(3)]
    for k, (dy, dx) in enumerate(_NEIGHBOURS):
        here = k_used == k
        ej = [jnp.where(here, grid.at(e[c], dy, dx), ej[c]) for c in range(3)]
    ej = _materialize(flag, ej)
    linked = k_used >= 0
    dist = jnp.where(linked, jnp.sqrt(sum((e0[c] - ej[c]) ** 2 for c in range(3))), 2.0)
    inv_d = jnp.where(linked & (dist > 0), 1.0 / jnp.where(dist > 0, dist, 1.0), 0.0)
    u = [(e0[c] - ej[c]) * inv_d for c in range(3)]
    a = g * coef
    eu = sum(e0[c] * u[c] for c in range(3))
    # The own part; a cap without a neighbour (d = 2, a constant) has only e_i d.
    g_c = [a * (e0[c] * dist + u[c] - e0[c] * eu) for c in range(3)]
    # The partner's part, gathered: pixel p receives from i = p - offset_k where k_used_i = k.
    q, kp = _materialize(flag, ([grid.spread(a * t * u[c]) for c in range(3)],
                                grid.spread(k_used, -1)))
    v = [jnp.zeros_like(t) for _ in range(3)]
    for k, (dy, dx) in enumerate(_NEIGHBOURS):
        from_k = grid.at(kp, -dy, -dx) == k
        v = [v[c] + jnp.where(from_k, grid.at(q[c], -dy, -dx), 0.0) for c in range(3)]
    inv_t = 1.0 / jnp.where(t > 0, t, 1.0)
    ev = sum(e0[c] * v[c] for c in range(3))
    g_c = [g_c[c] - inv_t * (v[c] - e0[c] * ev) for c in range(3)]
    g_points = jnp.stack([grid.unpad(gc).reshape(-1) for gc in g_c], -1)
    g_radii = g * jnp.where(branch <= 0, 1.0, jnp.where(branch == 2, max_growth, 0.0))
    return (g_points.astype(t.dtype), grid.unpad(g_radii).reshape(-1).astype(t.dtype),
            np.zeros(valid.shape, jax.dtypes.float0), jnp.zeros_like(depth_src))


_cover.defvjp(_cover_fwd, _cover_bwd)

"""Soft sphere rendering of coloured point clouds (Pulsar-style blending, tiled or scatter).

* :mod:`jaxcomp.render.blend`: the one definition of the blend, Eqs. (B1)-(B5);
* :mod:`jaxcomp.render.raster`: its scatter (CPU) and tiled (GPU) lowerings;
* this module: the sphere radii of a point cloud (footprint rules, Eq. (F1) at a display
  pose).
"""

from __future__ import annotations

import jax.numpy as jnp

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
        point, measured across its ray (a pixel spans z / f on a fronto-parallel plane, and
        cos(theta) = z / ||p|| of that across an off-axis ray). Re-rendered from the source
        view the sphere is s px in radius everywhere in the image, also in the corners of a
        wide lens, and it grows as a camera approaches the point, as the surface it samples
        does.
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

    Differentiable (almost everywhere) in the points; O(N), fixed shapes.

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
    h, w = shape
    dtype = points_dst.dtype
    x, y, z = (points_dst[:, k].reshape(h, w) for k in range(3))
    t = jnp.sqrt(x * x + y * y + z * z)
    inv_t = 1.0 / jnp.where(t > 0, t, 1.0)
    # Components as flat planes of the grid padded by one pixel (invalid), so that every
    # neighbour is a contiguous slice at a fixed offset: elementwise work in one XLA loop.
    wp = w + 2

    def flat(a, value=0.0):
        return jnp.pad(a, 1, constant_values=value).reshape(-1)

    ex, ey, ez = (flat(a * inv_t) for a in (x, y, z))
    zs = flat(depth_src.reshape(h, w).astype(dtype), 1.0)
    ok = flat(valid.reshape(h, w), False)
    n = (h - 1) * wp + w  # from the first pixel to the last, padding columns between

    def at(a, dy, dx):
        start = (1 + dy) * wp + 1 + dx
        return a[start:start + n]

    # Each link is evaluated from both of its ends: recomputed, it fuses into one loop, where
    # computing it once and reading it at two offsets was 2.5x slower on XLA CPU.
    ex0, ey0, ez0, z0, ok0 = (at(a, 0, 0) for a in (ex, ey, ez, zs, ok))
    zero = jnp.zeros((), dtype)
    longest2 = jnp.zeros((n,), dtype)  # squared: one square root at the end
    # 4 = the largest squared chord of unit vectors: finite, so no inf meets a gradient.
    nearest2 = jnp.full((n,), 4.0, dtype)
    for k, (dy, dx) in enumerate(_NEIGHBOURS):
        zj = at(zs, dy, dx)
        both = ok0 & at(ok, dy, dx)
        alpha2 = ((ex0 - at(ex, dy, dx)) ** 2 + (ey0 - at(ey, dy, dx)) ** 2
                  + (ez0 - at(ez, dy, dx)) ** 2)
        same = both & (jnp.abs(z0 - zj) <= tol * jnp.minimum(z0, zj))
        longest2 = jnp.maximum(longest2, jnp.where(same, alpha2, zero))
        if k < 4:  # the four nearest neighbours
            nearest2 = jnp.minimum(nearest2, jnp.where(both, alpha2, 4.0))

    def grid(a):  # back to (H, W): drop the padding columns
        return jnp.pad(a, (0, wp - w)).reshape(h, wp)[:, :w]

    longest2, nearest2 = grid(longest2), grid(nearest2)
    r = radii.reshape(h, w)
    # Floored: the square root's derivative is infinite at 0 (coincident samples).
    need = 0.5 * (1.0 + margin) * t * jnp.sqrt(jnp.maximum(longest2, 1e-30))
    cap = jnp.minimum(max_growth * r, (1.0 - margin) * t * jnp.sqrt(jnp.maximum(nearest2, 1e-30)))
    return jnp.maximum(r, jnp.minimum(need, cap)).reshape(-1)

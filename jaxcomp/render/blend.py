"""The one definition of the sphere blend, shared by every lowering of the rasterizer.

This follows Pulsar (Lassner & Zollhoefer, CVPR 2021, Eq. 1) as its CPU/CUDA source computes
it. For a pixel with unit ray direction d and a sphere with camera-frame centre c and radius r:

* closeness  kappa = clamp(1 - ||c - d t|| / r, 0, 1), with t = ||c||;                (B1)
* a sphere whose projected radius is under 1 px also counts, with kappa = 1, where the
  pixel centre lies within 0.75 px of its projected centre ("tiny spheres");         (B2)
* hit distance  z = d.c - sqrt(r^2 - rho^2), rho the centre's distance from the ray, and the
  normalised depth  delta = (z - near) / (far - near)  (0 near, 1 far; ray distances);   (B3)
* weight  w = kappa o exp(o (1 - delta) / gamma), opacity o = 1 here; the background
  weighs exp(eps / gamma) with colour bg;                                              (B4)
* pixel = (sum_i w_i col_i + exp(eps/gamma) bg) / (sum_i w_i + exp(eps/gamma)).      (B5)

The blend is defined for gamma > 0. As gamma -> 0 the weights of all but the nearest sphere
vanish (a hard z-buffer); a large gamma averages the covering spheres weighted by kappa. The
sum (B5) is a softmax over the log-weights l = log kappa + (1 - delta)/gamma
(:func:`pair_logits`), evaluated stably as exp(l - m) with m the per-pixel maximum of l and of
the background logit; the shift cancels exactly in (B5), so it carries no gradient
(``stop_gradient``).

Pulsar itself uses fast approximate exp/log and stops early once the remaining spheres could
change a pixel by less than 1%; jaxcomp evaluates (B1)-(B5) exactly and has no early stop.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

Array = jnp.ndarray

TINY_RADIUS_PX = 1.0  # (B2) applies below this projected radius
TINY_REACH_PX = 0.75  # (B2) reach of a tiny sphere
# Covered pairs keep kappa >= this, so log kappa >= -13.8 stays finite (also in autodiff of the
# tiled lowering); it changes a weight only where kappa < 1e-6, by < 1e-6 of the pixel's total.
KAPPA_FLOOR = 1e-6


class Intrinsics(NamedTuple):
    """Intrinsics as scalars: the pixel -> ray map of the target camera (skew ignored)."""

    fx: Array  # () focal lengths [px]
    fy: Array
    cx: Array  # () principal point [px]
    cy: Array

    @classmethod
    def from_K(cls, K: Array) -> Intrinsics:
        return cls(K[0, 0], K[1, 1], K[0, 2], K[1, 2])


def reach_px(extent_px: Array, tiny_rule: bool) -> Array:
    """Screen-space reach of a sphere: its footprint's extent, or at least 0.75 px under (B2)."""
    if not tiny_rule:
        return extent_px
    return jnp.maximum(extent_px, TINY_REACH_PX)


def _geometry(pu: Array, pv: Array, center: tuple[Array, Array, Array], intr: Intrinsics):
    """The ray of each pixel against each centre, shared by (B1)-(B3) and their derivatives.

    Returns:
      rx, ry (the ray before normalisation), inv_n = 1 / |(rx, ry, 1)|, the unit ray d as
      (dx, dy, dz), |c|^2, t = |c|, d.c, E = c - d t as components, and |E|^2.
    """
    # Scalar reciprocals: XLA CPU gives every per-pair divide a buffer of its own.
    rx = (pu - intr.cx) * (1.0 / intr.fx)
    ry = (pv - intr.cy) * (1.0 / intr.fy)
    # 1 / max(n, 1), not 1 / n (n >= 1): XLA rewrites 1 / sqrt into rsqrt, 2x slower on CPU.
    inv_n = 1.0 / jnp.maximum(jnp.sqrt(rx * rx + ry * ry + 1.0), 1.0)
    dx, dy, dz = rx * inv_n, ry * inv_n, inv_n
    cx, cy, cz = center
    c2 = cx * cx + cy * cy + cz * cz
    t = jnp.sqrt(c2)
    dc = dx * cx + dy * cy + dz * cz
    # (B1): distance from the centre to the ray point at the centre's range t. Differences
    # of vectors, not 2 t (t - d.c), which cancels catastrophically in float32.
    ex, ey, ez = cx - dx * t, cy - dy * t, cz - dz * t
    dist2 = ex * ex + ey * ey + ez * ez
    return rx, ry, inv_n, (dx, dy, dz), c2, t, dc, (ex, ey, ez), dist2


def _tiny(pu: Array, pv: Array, center_uv: tuple[Array, Array], radius_px: Array) -> Array:
    """(B2): the pair counts as covered by a sub-pixel sphere's 0.75 px disc."""
    du = pu - center_uv[0]
    dv = pv - center_uv[1]
    return (radius_px < TINY_RADIUS_PX) & (du * du + dv * dv < TINY_REACH_PX**2)


def _pair_core(pu, pv, center, center_uv, radius, radius_px, valid, intr, gamma, near, far,
               tiny_rule):
    """(kappa, s, covered, hit, dz) of (B1)-(B4); kappa and s are only meaningful if covered."""
    rx, ry, inv_n, (dx, dy, dz), c2, t, dc, _, dist2 = _geometry(pu, pv, center, intr)
    r2 = radius * radius
    inside = dist2 < r2
    kappa = 1.0 - jnp.sqrt(jnp.where(inside, dist2, 0.0)) * (1.0 / radius)
    kappa = jnp.where(inside, kappa, 0.0)
    if tiny_rule:
        tiny = _tiny(pu, pv, center_uv, radius_px)
        kappa = jnp.where(tiny, 1.0, kappa)
    covered = valid & (kappa > 0)
    kappa = jnp.maximum(kappa, KAPPA_FLOOR)
    # (B3): rho^2 = |c|^2 - (d.c)^2; outside the silhouette (tiny spheres) the chord is 0.
    chord2 = r2 - (c2 - dc * dc)
    pos = chord2 > 0
    chord = jnp.where(pos, jnp.sqrt(jnp.where(pos, chord2, 1.0)), 0.0)
    hit = dc - chord
    # (B3)-(B4): 1 - delta = (far - hit) / (far - near), times 1 / gamma.
    s = (far - hit) * _inv_span(gamma, near, far)
    return kappa, s, covered, hit, dz


def _inv_span(gamma: Array, near: float, far: float) -> Array:
    """1 / ((far - near) gamma): ds/dhit = -this."""
    return 1.0 / ((far - near) * gamma)


def pair_logits(pu: Array, pv: Array, center: tuple[Array, Array, Array],
                center_uv: tuple[Array, Array], radius: Array, radius_px: Array,
                valid: Array, intr: Intrinsics, gamma: Array, near: float, far: float,
                tiny_rule: bool, with_depth: bool = True) -> tuple[Array, Array | None]:
    """Log-weight log w = log kappa + s of (B4) and hit z-depth of every (pixel, sphere) pair.

    The weight of (B4) is w = kappa exp(s) with s = (1 - delta) / gamma, Eqs. (B1)-(B4); kappa
    is floored at ``KAPPA_FLOOR`` on covered pairs, so log w >= s - 14 there. The lowerings
    blend log w, shifted by its per-pixel maximum (so the front-most weight is exactly 1).

    All arguments broadcast against each other over the pair axes.

    Args:
      pu, pv: pixel-centre coordinates (integers as floats).
      center: (x, y, z) components of the sphere centre in the target camera frame (OpenCV
        axes), each (...,): components rather than a (..., 3) array, so that no caller has to
        interleave them.
      center_uv: (u, v) components of its projection [px].
      radius: (...,) sphere radius [m].
      radius_px: (...,) its projected radius [px].
      valid: (...,) bool, False for padding and points behind the camera.
      intr: target intrinsics.
      gamma: scalar blending temperature (Pulsar's gamma, in [1e-5, 1]; must be > 0).
      near, far: the depth normalisation of (B3) [m].
      tiny_rule: whether (B2) applies.
      with_depth: also return the hit point's z-depth.

    Returns:
      (logit, zdepth): logit = log kappa + s on covered pairs and -inf elsewhere (in float32,
      at gamma = 1e-5, s ~ 1e5 carries an absolute rounding of ~4e-3, the resolution the
      weights have anyway); zdepth = the hit point's z coordinate [m] (camera z-depth), or None.
    """
    kappa, s, covered, hit, dz = _pair_core(pu, pv, center, center_uv, radius, radius_px,
                                            valid, intr, gamma, near, far, tiny_rule)
    # One value per pair, not (kappa, s): one XLA fusion and one buffer for the pair terms.
    logit = jnp.where(covered, jnp.log(kappa) + s, -jnp.inf)
    return logit, (hit * dz if with_depth else None)


class PairCotangents(NamedTuple):
    """Per-pair cotangents of :func:`pair_logits`' inputs (all broadcast to the pair shape)."""

    center: tuple[Array, Array, Array]  # x, y, z components
    radius: Array
    gamma: Array  # per pair; the scalar's cotangent is their sum
    intr: Intrinsics  # per pair; likewise


def pair_logits_vjp(pu: Array, pv: Array, center: tuple[Array, Array, Array],
                    center_uv: tuple[Array, Array], radius: Array, radius_px: Array,
                    valid: Array, intr: Intrinsics, gamma: Array, near: float, far: float,
                    tiny_rule: bool, g_logit: Array, g_zdepth: Array | None
                    ) -> PairCotangents:
    """Hand-written reverse mode of :func:`pair_logits` (same arguments, then cotangents).

    It recomputes the geometry and applies the closed-form derivatives of (B1)-(B4), with
    E = c - d t (t = |c|), dist = |E|, dc = d.c and the chord h = sqrt(r^2 - |c|^2 + dc^2):

    * log kappa, kappa = 1 - dist / r:  dlog(kappa) = dkappa / kappa and kappa r = r - dist;
      dkappa/dc = -(E - (E.d) c/t) / (r dist),  dkappa/dr = dist / r^2,
      dkappa/dd = t E / (r dist); zero where the tiny rule or the floor sets kappa;
    * hit = dc - h:  dhit/dc = d + (c - dc d) / h,  dhit/dr = -r / h,  dhit/dd = c (1 - dc / h)
      (h = 0 outside the silhouette: only the d.c terms remain);
    * s = (far - hit) / ((far - near) gamma):  ds/dhit = -1 / ((far - near) gamma),
      ds/dgamma = -s / gamma;  zdepth = hit d_z;
    * d = (rx, ry, 1) / n with rx = (u - cx) / fx, ry = (v - cy) / fy, n = |(rx, ry, 1)|.

    The logit's cotangent is only read where the pair is covered (elsewhere its weight is 0),
    g_zdepth anywhere. It is the same function as ``jax.vjp(pair_logits)`` (tested).

    Args:
      pu, pv, center, center_uv, radius, radius_px, valid, intr, gamma, near, far,
        tiny_rule: as :func:`pair_logits`.
      g_logit, g_zdepth: cotangents of the two outputs (g_zdepth None: no depth output).

    Returns:
      PairCotangents, per pair (reduce them over the pairs of each sphere and of the scalars).
    """
    # By hand: autodiff's per-pair buffers and broadcast reductions dominated the CPU backward.
    rx, ry, inv_n, (dx, dy, dz), c2, t, dc, (ex, ey, ez), dist2 = _geometry(pu, pv, center,
                                                                           intr)
    cx, cy, cz = center
    r2 = radius * radius
    inside = dist2 < r2
    dist = jnp.sqrt(dist2)
    kappa = jnp.where(inside, 1.0 - dist * (1.0 / radius), 0.0)
    live = inside
    if tiny_rule:
        tiny = _tiny(pu, pv, center_uv, radius_px)
        kappa = jnp.where(tiny, 1.0, kappa)
        live = live & ~tiny
    covered = valid & (kappa > 0)
    # kappa follows the geometry only where neither the tiny rule nor the floor sets it.
    live = covered & live & (kappa > KAPPA_FLOOR) & (dist > 0)
    chord2 = r2 - (c2 - dc * dc)
    pos = chord2 > 0
    chord = jnp.where(pos, jnp.sqrt(jnp.where(pos, chord2, 1.0)), 0.0)
    hit = dc - chord
    inv_span = _inv_span(gamma, near, far)
    g_s = jnp.where(covered, g_logit, 0.0)
    g_hit = -g_s * inv_span
    if g_zdepth is not None:
        g_hit = g_hit + g_zdepth * dz
    # dkappa terms, with a = g_kappa / (r dist) = g_logit / ((r - dist) dist) on live pairs.
    a = jnp.where(live, g_logit / jnp.where(live, (radius - dist) * dist, 1.0), 0.0)
    ed = ex * dx + ey * dy + ez * dz
    inv_t = 1.0 / jnp.where(t > 0, t, 1.0)
    # dhit terms, with b = g_hit / h where the ray meets the sphere.
    b = jnp.where(pos, g_hit / jnp.where(pos, chord, 1.0), 0.0)
    gcx = -a * (ex - ed * cx * inv_t) + g_hit * dx + b * (cx - dc * dx)
    gcy = -a * (ey - ed * cy * inv_t) + g_hit * dy + b * (cy - dc * dy)
    gcz = -a * (ez - ed * cz * inv_t) + g_hit * dz + b * (cz - dc * dz)
    g_r = a * dist2 * (1.0 / radius) - b * radius
    s = (far - hit) * inv_span
    g_gamma = -g_s * s * (1.0 / gamma)
    # Through the ray direction d, then n, rx, ry, to the intrinsics.
    f_hit = g_hit - b * dc  # dhit/dd = c (1 - dc / h)
    gdx = a * t * ex + f_hit * cx
    gdy = a * t * ey + f_hit * cy
    gdz = a * t * ez + f_hit * cz
    if g_zdepth is not None:
        gdz = gdz + g_zdepth * hit
    gdd = gdx * dx + gdy * dy + gdz * dz
    g_rx = (gdx - gdd * dx) * inv_n
    g_ry = (gdy - gdd * dy) * inv_n
    inv_fx, inv_fy = 1.0 / intr.fx, 1.0 / intr.fy
    g_intr = Intrinsics(fx=-g_rx * rx * inv_fx, fy=-g_ry * ry * inv_fy, cx=-g_rx * inv_fx,
                        cy=-g_ry * inv_fy)
    return PairCotangents((gcx, gcy, gcz), g_r, g_gamma, g_intr)


def background_logit(gamma: Array, eps: float) -> Array:
    """Log of the background weight exp(eps / gamma) of (B4)."""
    return eps / gamma


def normalise(sum_w: Array, sum_wc: Array, sum_wz: Array | None, bg_w: Array,
              bg_color: Array, covered: Array) -> tuple[Array, Array | None]:
    """Eq. (B5) from the accumulated sums.

    Args:
      sum_w: (...,) sum of the spheres' shifted weights exp(logit - m).
      sum_wc: (..., 3) the same weights times colour.
      sum_wz: (...,) weights times z-depth, or None.
      bg_w: (...,) the shifted background weight exp(eps/gamma - m).
      bg_color: (3,) background colour.
      covered: (...,) whether any sphere covers the pixel.

    Returns:
      (rgb, depth): (..., 3) the blended colour and (...,) the expected z-depth of the spheres
      (0 where no sphere covers the pixel), or None.
    """
    # Per channel: a colour-axis broadcast's transpose (a 3-wide reduction) is ~10x slower.
    inv = 1.0 / (sum_w + bg_w)
    rgb = jnp.stack([(sum_wc[..., k] + bg_w * bg_color[k]) * inv for k in range(3)], -1)
    depth = None
    if sum_wz is not None:
        # sum_w can underflow to 0 on a covered pixel when the background dominates (gamma
        # large and every sphere at the far plane), so guard on it rather than on coverage.
        ok = covered & (sum_w > 0)
        depth = jnp.where(ok, sum_wz / jnp.where(ok, sum_w, 1.0), 0.0)
    return rgb, depth

"""Exact analytic ray casting of the synthetic world (vectorised numpy).

``render_view`` casts one ray per pixel centre (OpenCV camera axes, pixel centres at integer
coordinates) and intersects it exactly with the ground (the plane z = 0, or the uneven
surface's height field: :func:`surface_hit`), the cones and the ellipsoids. Depth is
the z-depth along the optical axis; it is 0 for the sky and for anything outside
``depth_range`` (those pixels are still coloured). Primitives are culled by their bounding
sphere against the frustum, sorted front to back and processed in chunks; each primitive is
tested only against the pixels of its screen-space bounding box that the z-buffer has not
already closed nearer than the primitive's bounding sphere.
"""

from __future__ import annotations

import numpy as np

from jaxcomp.data.synth.surface import Surface
from jaxcomp.data.synth.textures import _prim_shading, sky_colour, soil_colour, soil_relief_shade
from jaxcomp.data.synth.world import World

# Geometry nearer than this to the camera plane is not rendered (the clearance around the
# robot's path keeps every primitive much further away).
_NEAR = 0.01
# Height-field rays: the hit is converged when the ray is this close above the ground [m];
# hits beyond SURFACE_FAR (z-depth, past every storable depth: 65.535 m) take the mean plane
# z = 0's, for their colour.
SURFACE_TOL = 1e-9
SURFACE_FAR = 70.0
_SURFACE_ITERS = 100  # safe steps per ray before the remaining rays take a minimum step
_MIN_STEP = 2e-4  # that minimum step, a fraction of the ray parameter (sub-pixel at any depth)


def _safe_step(f: np.ndarray, fp: np.ndarray, C: np.ndarray) -> np.ndarray:
    """The smallest positive root t of f + f' t - C t^2 / 2 (f >= 0, C >= 0), inf if none.

    Written without cancellation: t = 2 f / (sqrt(f'^2 + 2 C f) - f') for f' <= 0 (a Newton
    step f / |f'| when C = 0), t = (f' + sqrt(f'^2 + 2 C f)) / C for f' > 0.
    """
    f = np.maximum(f, 0.0)
    root = np.sqrt(fp * fp + 2.0 * C * f)
    with np.errstate(divide="ignore", invalid="ignore"):
        down = 2.0 * f / (root - fp)
        up = (fp + root) / C
    return np.where(fp <= 0, np.where(root - fp > 0, down, 0.0), np.where(C > 0, up, np.inf))


def surface_hit(surface: Surface, o: np.ndarray, d: np.ndarray, near: float = _NEAR,
                far: float = SURFACE_FAR) -> np.ndarray:
    """First intersection of rays o + s d with the height field z = h(x, y).

    f(s) = o_z + s d_z - h(o_xy + s d_xy) is the ray's height above the ground. Its second
    derivative is bounded, |f''| <= curv |d_xy|^2 = C (curv: the Hessian bound of h), so from
    a point with f > 0 the ray stays above the ground for every step shorter than the smallest
    positive root t of f + f' t - C t^2 / 2 (:func:`_safe_step`). Stepping by t never crosses
    the first root, and near a transversal root it is a Newton step from above, converging
    quadratically. The march starts where the ray enters the slab |z| <= h_max and ends where
    it leaves it below (it has hit by then) or passes ``far``. A ray still above the ground
    after ``_SURFACE_ITERS`` steps meets the ground at a grazing angle, where the safe step
    shrinks to sqrt(2 f / C); it goes on with steps of at least ``_MIN_STEP`` s (which could
    skip only a sliver of ground that the ray enters and leaves within 0.02% of its depth, far
    below a pixel's footprint), and its crossing is bisected to the same tolerance.

    Args:
      surface: the height field.
      o: (3,) ray origin (world).
      d: (P, 3) float64 ray directions; s is the ray parameter (the z-depth when the
        camera-frame direction has unit z).
      near: the smallest s a hit may have.
      far: a descending ray whose hit lies beyond this s takes the plane z = 0's hit
        instead, at least ``far`` (for its colour; its depth is out of range anyway).

    Returns:
      (P,) float64 s of the first hit (within SURFACE_TOL / |f'| of it), inf where none.
    """
    hmax, curv = surface.h_max, surface.curvature
    dz = d[:, 2]
    dxy2 = d[:, 0] ** 2 + d[:, 1] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        s_top = np.where(dz < 0, (hmax - o[2]) / dz, np.where(o[2] <= hmax, 0.0, np.inf))
        s_end = np.minimum(np.where(dz < 0, (-hmax - o[2]) / dz, np.inf), far)
    out = np.full(len(d), np.inf)
    active = np.nonzero(np.maximum(s_top, near) < s_end)[0]
    s = np.maximum(s_top, near)[active]

    def probe(idx, s_):
        p = o + s_[:, None] * d[idx]
        hx, hy = surface.gradient(p[:, 0], p[:, 1])
        f = p[:, 2] - surface.height(p[:, 0], p[:, 1])
        return f, dz[idx] - hx * d[idx, 0] - hy * d[idx, 1]

    lo = np.empty(0)  # the rays' last points above the ground
    brackets = []  # (rays, last s above, first s below) of the grazing rays that crossed
    for it in range(_SURFACE_ITERS + 100_000):  # the min step ends every ray well before
        if not len(active):
            break
        f, fp = probe(active, s)
        if it > _SURFACE_ITERS:  # a min step may have crossed the ground: bracket it
            crossed = f <= 0
            brackets.append((active[crossed], lo[crossed], s[crossed]))
            keep = ~crossed
            active, s, f, fp = active[keep], s[keep], f[keep], fp[keep]
        done = f <= SURFACE_TOL
        out[active[done]] = s[done]
        step = _safe_step(f, fp, curv * dxy2[active])
        lo = s
        if it < _SURFACE_ITERS:  # safe steps never cross the first root
            s = s + step
            stop = done | (s >= s_end[active])
        else:  # min steps may: each lands at most on s_end, where the next probe checks it
            s = np.minimum(s + np.maximum(step, _MIN_STEP * s), s_end[active])
            stop = done | (lo >= s_end[active])
        active, s, lo = active[~stop], s[~stop], lo[~stop]
    if brackets:
        idx, a, b = (np.concatenate(x) for x in zip(*brackets, strict=True))
        for _ in range(60):
            mid = 0.5 * (a + b)
            up = probe(idx, mid)[0] > 0
            a, b = np.where(up, mid, a), np.where(up, b, mid)
        out[idx] = b
    # Past `far`: the mean plane's hit, for the colour (the depth is beyond every range).
    beyond = ~np.isfinite(out) & (dz < 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        out[beyond] = np.maximum(-o[2] / dz[beyond], far)
    return out


def _cone_hit(o: np.ndarray, d: np.ndarray, xy: np.ndarray, z: np.ndarray, r: np.ndarray):
    """Nearest positive hit of rays with capped vertical truncated cones.

    Side: (px - cx)^2 + (py - cy)^2 = (r0 + k (pz - z0))^2, z0 <= pz <= z1, k = (r1 - r0)/(z1 - z0),
    a quadratic in the ray parameter s; plus the top cap disc pz = z1, radius r1.

    Args:
      o: (3,) ray origin. d: (P, 3) ray directions. xy, z, r: (P, 2) per-pair cone parameters.

    Returns:
      (P,) float64 ray parameter of the nearest hit, inf where none.
    """
    k = (r[:, 1] - r[:, 0]) / (z[:, 1] - z[:, 0])
    ox, oy = o[0] - xy[:, 0], o[1] - xy[:, 1]
    R0 = r[:, 0] + k * (o[2] - z[:, 0])
    Rd = k * d[:, 2]
    A = d[:, 0] ** 2 + d[:, 1] ** 2 - Rd * Rd
    B = ox * d[:, 0] + oy * d[:, 1] - R0 * Rd
    C = ox * ox + oy * oy - R0 * R0
    disc = B * B - A * C
    ok = (disc >= 0) & (np.abs(A) > 1e-14)
    sq = np.sqrt(np.where(ok, disc, 0.0))
    A_safe = np.where(ok, A, 1.0)
    best = np.full(len(d), np.inf)
    for s in ((-B - sq) / A_safe, (-B + sq) / A_safe):
        pz = o[2] + s * d[:, 2]
        valid = ok & (s > 1e-9) & (pz >= z[:, 0]) & (pz <= z[:, 1]) & (R0 + Rd * s >= 0)
        best = np.where(valid & (s < best), s, best)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_cap = (z[:, 1] - o[2]) / d[:, 2]
    cx, cy = ox + s_cap * d[:, 0], oy + s_cap * d[:, 1]
    cap = np.isfinite(s_cap) & (s_cap > 1e-9) & (cx * cx + cy * cy <= r[:, 1] ** 2)
    return np.where(cap & (s_cap < best), s_cap, best)


def _ellipsoid_hit(o_local: np.ndarray, d_local: np.ndarray) -> np.ndarray:
    """Nearest positive hit of rays o + s d with the unit sphere (ellipsoid local coordinates).

    Args:
      o_local: (P, 3) origins, d_local: (P, 3) directions, both already mapped by leaf_M.

    Returns:
      (P,) float64 ray parameter, inf where none.
    """
    A = np.einsum("pi,pi->p", d_local, d_local)
    B = np.einsum("pi,pi->p", o_local, d_local)
    C = np.einsum("pi,pi->p", o_local, o_local) - 1.0
    disc = B * B - A * C
    ok = disc >= 0
    s = (-B - np.sqrt(np.where(ok, disc, 0.0))) / A
    return np.where(ok & (s > 1e-9), s, np.inf)


# The 12 edges of a box whose corners are indexed by sign bits (i, j, k) -> 4 i + 2 j + k.
_BOX_EDGES = np.array([(c, c | bit) for bit in (1, 2, 4) for c in range(8) if not c & bit])


def _bbox(corners_cam: np.ndarray, K: np.ndarray, W: int, H: int, near: float):
    """Conservative integer pixel bounding boxes of primitives from their box corners.

    A primitive lies inside its (convex) box, so its part at depth >= ``near`` lies inside the
    box clipped by the plane z = near, whose vertices are the corners in front of the plane and
    the points where box edges cross it. The extremes of their projections bound the image.

    Args:
      corners_cam: (P, 8, 3) box corners in camera coordinates.
      K: (3, 3) intrinsics. W, H: image size. near: clipping depth.

    Returns:
      u0, u1, v0, v1: (P,) int64 inclusive pixel bounds clipped to the image (u0 > u1 or
        v0 > v1: not visible), and z_min: (P,) float64 the smallest depth of the clipped box.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    z_c = corners_cam[..., 2]
    z_min = z_c.min(-1)
    u = fx * corners_cam[..., 0] / np.maximum(z_c, near) + cx
    v = fy * corners_cam[..., 1] / np.maximum(z_c, near) + cy
    u0, u1 = np.floor(u.min(-1)), np.ceil(u.max(-1))
    v0, v1 = np.floor(v.min(-1)), np.ceil(v.max(-1))
    clip = np.nonzero(z_min < near)[0]  # boxes crossing the near plane (few): clip them
    if len(clip):
        cc = corners_cam[clip]
        a, b = cc[:, _BOX_EDGES[:, 0]], cc[:, _BOX_EDGES[:, 1]]
        za, zb = a[..., 2], b[..., 2]
        cross = (za - near) * (zb - near) < 0
        t = np.where(cross, (near - za) / np.where(cross, zb - za, 1.0), 0.0)
        pts = np.concatenate([cc, a + t[..., None] * (b - a)], axis=1)  # (P, 20, 3)
        valid = np.concatenate([cc[..., 2] >= near, cross], axis=1)
        z = np.where(valid, np.maximum(pts[..., 2], near), 1.0)
        uc = fx * pts[..., 0] / z + cx
        vc = fy * pts[..., 1] / z + cy
        big = 1e9
        u0[clip] = np.floor(np.where(valid, uc, big).min(-1))
        u1[clip] = np.ceil(np.where(valid, uc, -big).max(-1))
        v0[clip] = np.floor(np.where(valid, vc, big).min(-1))
        v1[clip] = np.ceil(np.where(valid, vc, -big).max(-1))
        z_min[clip] = np.where(valid, pts[..., 2], np.inf).min(-1)
    u0, v0 = np.clip(u0, 0, W), np.clip(v0, 0, H)
    u1, v1 = np.clip(u1, -1, W - 1), np.clip(v1, -1, H - 1)
    return u0.astype(np.int64), u1.astype(np.int64), v0.astype(np.int64), v1.astype(np.int64), z_min


def render_view(
    world: World,
    K: np.ndarray,
    T_world_camera: np.ndarray,
    width: int,
    height: int,
    depth_range: tuple[float, float] = (0.2, 20.0),
    supersample: int = 1,
    pair_chunk: int = 100_000,
    cull: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Ray-casts one view of the world.

    Args:
      world: the World.
      K: (3, 3) float pinhole intrinsics (pixel centres at integer coordinates).
      T_world_camera: (4, 4) float camera-to-world pose, OpenCV camera axes.
      width: image width [px].
      height: image height [px].
      depth_range: (min, max) metres; depths outside it are reported as 0 (still coloured).
      supersample: odd factor s >= 1; colours are the mean of s x s samples per pixel (depth is
        the centre sample's, which is the pixel-centre ray). 1 = exact, no anti-aliasing.
      pair_chunk: work-size of one batch of (primitive, pixel) tests (memory bound).
      cull: False tests every primitive against every pixel (a slow brute-force reference for
        checking the culling; the image is identical).

    Returns:
      rgb: (H, W, 3) uint8.
      depth: (H, W) float32 z-depth [m]; 0 for sky and outside depth_range.
    """
    s = int(supersample)
    if s < 1 or s % 2 == 0:
        raise ValueError(f"supersample must be an odd integer >= 1, got {supersample}")
    K = np.asarray(K, dtype=np.float64)
    if s > 1:
        # Sample (i, j) of pixel u sits at u + (i - (s-1)/2)/s; its index is s*u + i.
        Ks = K.copy()
        Ks[0, 0] *= s
        Ks[1, 1] *= s
        Ks[0, 1] *= s
        Ks[0, 2] = s * K[0, 2] + (s - 1) / 2
        Ks[1, 2] = s * K[1, 2] + (s - 1) / 2
        col, z = _render(world, Ks, T_world_camera, width * s, height * s, pair_chunk, cull)
        col = col.reshape(height, s, width, s, 3).mean(axis=(1, 3))
        z = z[s // 2 :: s, s // 2 :: s]
    else:
        col, z = _render(world, K, T_world_camera, width, height, pair_chunk, cull)
    lo, hi = depth_range
    depth = np.where(np.isfinite(z) & (z >= lo) & (z <= hi), z, 0.0).astype(np.float32)
    rgb = np.clip(np.round(col * 255.0), 0, 255).astype(np.uint8)
    return rgb, depth


def _render(world: World, K: np.ndarray, T: np.ndarray, W: int, H: int, pair_chunk: int,
            cull: bool = True):  # fmt: skip
    """Returns colours (H, W, 3) float64 and z-depth (H, W) float64 (inf for sky)."""
    T = np.asarray(T, dtype=np.float64)
    Rwc, o = T[:3, :3], T[:3, 3]
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pix = np.stack([uu.ravel(), vv.ravel(), np.ones(W * H)], -1)
    d_cam = pix @ np.linalg.inv(K).T  # z component is exactly 1: ray parameter = z-depth
    d_cam[:, 2] = 1.0
    d = d_cam @ Rwc.T
    n_pix = W * H

    # The ground: the plane z = 0, or the height field.
    zbuf = np.full(n_pix, np.inf)
    if world.surface is None:
        with np.errstate(divide="ignore", invalid="ignore"):
            s_g = -o[2] / d[:, 2]
        ground = (d[:, 2] < 0) & (s_g > 0) & (o[2] > 0)
        zbuf[ground] = s_g[ground]
    else:
        zbuf = surface_hit(world.surface, o, d)
    prim_id = np.full(n_pix, -1, dtype=np.int64)  # -1: ground or sky

    # Cull bounding spheres against the frustum.
    near = _NEAR
    c_cam = (world.sphere_center - o) @ Rwc
    rad = world.sphere_radius
    # Sphere entirely behind the camera or outside a side plane of the frustum (inward plane
    # normals in camera coordinates: u >= -0.5, u <= W - 0.5, v >= -0.5, v <= H - 0.5).
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    planes = np.array([
        [fx, 0, cx + 0.5], [-fx, 0, (W - 0.5) - cx], [0, fy, cy + 0.5], [0, -fy, (H - 0.5) - cy],
    ])  # fmt: skip
    planes /= np.linalg.norm(planes, axis=-1, keepdims=True)
    vis = (c_cam[:, 2] + rad > near) & np.all(c_cam @ planes.T > -rad[:, None], axis=-1)
    idx = np.nonzero(vis)[0]
    corners = (world.prim_corners[idx] - o) @ Rwc
    u0, u1, v0, v1, z_min = _bbox(corners, K, W, H, near)
    sel = (u0 <= u1) & (v0 <= v1)
    idx, u0, u1, v0, v1 = idx[sel], u0[sel], u1[sel], v0[sel], v1[sel]
    # Lower bound of the primitive's depth, for front-to-back order and occlusion pruning.
    z_near = np.maximum(z_min[sel], c_cam[idx, 2] - rad[idx])
    if not cull:
        idx = np.arange(len(rad))
        u0, v0 = np.zeros_like(idx), np.zeros_like(idx)
        u1, v1 = np.full_like(idx, W - 1), np.full_like(idx, H - 1)
        z_near = np.full(len(idx), -np.inf)
    order = np.argsort(z_near, kind="stable")
    idx, u0, u1, v0, v1, z_near = (a[order] for a in (idx, u0, u1, v0, v1, z_near))
    bw, bh = u1 - u0 + 1, v1 - v0 + 1
    area = bw * bh
    ns = world.n_stalks

    start = 0
    while start < len(idx):
        # A chunk of primitives (front to back) whose bounding boxes total ~pair_chunk pixels.
        csum = np.cumsum(area[start:])
        stop = start + max(1, int(np.searchsorted(csum, pair_chunk, side="right")))
        sl = slice(start, stop)
        start = stop
        n = area[sl]
        rep = np.repeat(np.arange(len(n)), n)
        local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        w_rep = bw[sl][rep]
        pu = u0[sl][rep] + local % w_rep
        pv = v0[sl][rep] + local // w_rep
        pp = pv * W + pu
        # Occlusion prune: the z-buffer is already nearer than anything on this primitive.
        keep = zbuf[pp] > z_near[sl][rep]
        rep, pp = rep[keep], pp[keep]
        if len(pp) == 0:
            continue
        prim = idx[sl][rep]
        s_hit = np.full(len(pp), np.inf)
        st = prim < ns
        if np.any(st):
            i = prim[st]
            s_hit[st] = _cone_hit(o, d[pp[st]], world.stalk_xy[i], world.stalk_z[i],
                                  world.stalk_r[i])  # fmt: skip
        if np.any(~st):
            i = prim[~st] - ns
            M = world.leaf_M[i]
            o_l = np.einsum("pij,pj->pi", M, o - world.leaf_center[i])
            d_l = np.einsum("pij,pj->pi", M, d[pp[~st]])
            s_hit[~st] = _ellipsoid_hit(o_l, d_l)
        hit = (s_hit < zbuf[pp]) & (s_hit >= near)
        pp, s_hit, prim = pp[hit], s_hit[hit], prim[hit]
        if len(pp) == 0:
            continue
        # Nearest hit per pixel within the chunk (ties broken by primitive id: deterministic).
        o2 = np.lexsort((prim, s_hit, pp))
        pp, s_hit, prim = pp[o2], s_hit[o2], prim[o2]
        first = np.r_[True, pp[1:] != pp[:-1]]
        pp, s_hit, prim = pp[first], s_hit[first], prim[first]
        zbuf[pp] = s_hit
        prim_id[pp] = prim

    col = np.empty((n_pix, 3))
    on_prim = prim_id >= 0
    if np.any(on_prim):
        p = o + zbuf[on_prim, None] * d[on_prim]
        col[on_prim] = _prim_shading(world, prim_id[on_prim], p)
    on_ground = ~on_prim & np.isfinite(zbuf)
    if np.any(on_ground):
        p = o + zbuf[on_ground, None] * d[on_ground]
        col[on_ground] = soil_colour(p[:, 0], p[:, 1], world.soil_seed)
        if world.surface is not None:  # relief made visible: Lambert on the field's normal
            col[on_ground] *= soil_relief_shade(world.surface.normal(p[:, 0], p[:, 1]))[:, None]
    sky = ~np.isfinite(zbuf)
    if np.any(sky):
        col[sky] = sky_colour(d[sky], world.soil_seed)
    return col.reshape(H, W, 3), zbuf.reshape(H, W)

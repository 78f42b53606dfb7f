"""Brute-force numpy reference of the sphere blend: every sphere against every pixel, float64.

It implements Eqs. (B1)-(B5) of ``jaxcomp.render.blend`` independently of jaxcomp's code (no
windows, tiles, sorting or scatters), so the lowerings can be checked against it. Pulsar's early
stopping is not part of the blend and not modelled.
"""

from __future__ import annotations

import numpy as np

KAPPA_FLOOR = 1e-6


def reference_render(centers, colors, radii, valid, K, height, width, gamma, near=0.05,
                     far=100.0, bg=(0.0, 0.0, 0.0), eps=1e-6, tiny_rule=True):
    """Returns (image (H, W, 3), holes (H, W), depth (H, W)) as float64 numpy arrays."""
    c = np.asarray(centers, np.float64)
    col = np.asarray(colors, np.float64)
    r = np.asarray(radii, np.float64)
    K = np.asarray(K, np.float64)
    ok = np.asarray(valid, bool) & (c[:, 2] > near) & (r > 0)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    z = np.where(ok, c[:, 2], 1.0)
    uc = fx * c[:, 0] / z + K[0, 1] * c[:, 1] / z + cx
    vc = fy * c[:, 1] / z + cy
    rpx = max(fx, fy) * r / z
    vv, uu = np.mgrid[0:height, 0:width].astype(np.float64)
    rx, ry = (uu - cx) / fx, (vv - cy) / fy
    n = np.sqrt(rx**2 + ry**2 + 1.0)
    d = np.stack([rx / n, ry / n, 1.0 / n], -1).reshape(-1, 1, 3)  # (P, 1, 3)
    t = np.linalg.norm(c, axis=-1)[None]  # (1, N)
    dc = (d * c[None]).sum(-1)  # (P, N)
    dist = np.linalg.norm(c[None] - d * t[..., None], axis=-1)
    kappa = np.where(dist < r[None], 1.0 - dist / np.where(r > 0, r, 1.0)[None], 0.0)
    if tiny_rule:
        du = uu.reshape(-1, 1) - uc[None]
        dv = vv.reshape(-1, 1) - vc[None]
        tiny = (rpx[None] < 1.0) & (du**2 + dv**2 < 0.75**2)
        kappa = np.where(tiny, 1.0, kappa)
    covered = ok[None] & (kappa > 0)
    kappa = np.where(covered, np.maximum(kappa, KAPPA_FLOOR), 0.0)
    chord2 = r[None] ** 2 - (t**2 - dc**2)
    hit = dc - np.sqrt(np.maximum(chord2, 0.0))
    s = np.where(covered, (1.0 - (hit - near) / (far - near)) / gamma, -np.inf)
    m = np.maximum(s.max(-1), eps / gamma)
    w = kappa * np.exp(s - m[:, None])
    bg_w = np.exp(eps / gamma - m)
    sw = w.sum(-1)
    img = (w @ col + bg_w[:, None] * np.asarray(bg, np.float64)) / (sw + bg_w)[:, None]
    zd = hit * d[..., 2]
    cov = covered.any(-1)
    depth = np.where(cov & (sw > 0), (w * zd).sum(-1) / np.where(sw > 0, sw, 1.0), 0.0)
    return (img.reshape(height, width, 3), ~cov.reshape(height, width),
            depth.reshape(height, width))


def zbuffer_render(centers, colors, radii, valid, K, height, width, near=0.05, tiny_rule=True):
    """Hard z-buffer of the same footprints: each pixel takes its nearest covering sphere.

    Returns (image, holes, gap): gap (H, W) is the hit-distance difference between the two
    nearest covering spheres (inf with fewer than two), to tell depth ties apart.
    """
    c = np.asarray(centers, np.float64)
    r = np.asarray(radii, np.float64)
    K = np.asarray(K, np.float64)
    ok = np.asarray(valid, bool) & (c[:, 2] > near) & (r > 0)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    z = np.where(ok, c[:, 2], 1.0)
    uc, vc = fx * c[:, 0] / z + cx, fy * c[:, 1] / z + cy
    rpx = max(fx, fy) * r / z
    vv, uu = np.mgrid[0:height, 0:width].astype(np.float64)
    rx, ry = (uu - cx) / fx, (vv - cy) / fy
    n = np.sqrt(rx**2 + ry**2 + 1.0)
    d = np.stack([rx / n, ry / n, 1.0 / n], -1).reshape(-1, 1, 3)
    t = np.linalg.norm(c, axis=-1)[None]
    dc = (d * c[None]).sum(-1)
    dist = np.linalg.norm(c[None] - d * t[..., None], axis=-1)
    cov = dist < r[None]
    if tiny_rule:
        cov |= (rpx[None] < 1) & ((uu.reshape(-1, 1) - uc) ** 2 + (vv.reshape(-1, 1) - vc) ** 2
                                  < 0.5625)
    cov &= ok[None]
    hit = dc - np.sqrt(np.maximum(r[None] ** 2 - (t**2 - dc**2), 0.0))
    hit = np.where(cov, hit, np.inf)
    j = hit.argmin(-1)
    img = np.asarray(colors, np.float64)[j]
    holes = ~cov.any(-1)
    img[holes] = 0.0
    two = np.sort(hit, -1)[:, :2]
    with np.errstate(invalid="ignore"):  # inf - inf where fewer than two spheres cover
        gap = np.where(np.isfinite(two[:, 1]), two[:, 1] - two[:, 0], np.inf)
    return img.reshape(height, width, 3), holes.reshape(height, width), gap.reshape(height, width)

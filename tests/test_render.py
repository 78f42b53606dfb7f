"""Correctness of the sphere rasterizer: brute force, limits, homography, gradients."""

from __future__ import annotations

import dataclasses
import functools

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxcomp import camera
from jaxcomp.render import RenderConfig, blend, cover_radii, rasterize, sphere_radii
from tests.helpers.render_reference import reference_render, zbuffer_render

H, W = 12, 16
K_SMALL = np.array([[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]], np.float32)
LOWERINGS = ["scatter", "tiled"]
# One jit of the whole rasterizer (the config static), as every caller runs it: run eagerly, op
# by op, it dispatched (and compiled) hundreds of small XLA ops, 5-10x slower than compiling
# the one graph. One wrapper for the module, so tests at the same config and shapes share it.
render = jax.jit(rasterize, static_argnums=0)


def random_scene(n=70, seed=0, rpx=(0.3, 2.5)):
    rng = np.random.default_rng(seed)
    z = rng.uniform(1.0, 3.0, n)
    u = rng.uniform(-1.5, W + 0.5, n)
    v = rng.uniform(-1.5, H + 0.5, n)
    x = (u - K_SMALL[0, 2]) / K_SMALL[0, 0] * z
    y = (v - K_SMALL[1, 2]) / K_SMALL[1, 1] * z
    centers = np.stack([x, y, z], -1).astype(np.float32)
    radii = (rng.uniform(*rpx, n) * z / K_SMALL[0, 0]).astype(np.float32)
    colors = rng.uniform(0, 1, (n, 3)).astype(np.float32)
    valid = rng.uniform(size=n) > 0.05
    return centers, colors, radii, valid


def small_config(lowering, **kw):
    base = dict(height=H, width=W, lowering=lowering, window=7, tile=4, capacity=96,
                tiles_per_axis=3, tile_batch=8, with_depth=True, bg_color=(0.2, 0.4, 0.6))
    base.update(kw)
    return RenderConfig(**base)


@pytest.mark.parametrize("lowering", LOWERINGS)
@pytest.mark.parametrize("gamma,tol", [(1.0, 1e-4), (0.1, 1e-4), (1e-2, 1e-4), (1e-5, 5e-3)])
def test_matches_brute_force(lowering, gamma, tol):
    centers, colors, radii, valid = random_scene()
    cfg = small_config(lowering)
    out = render(cfg, gamma, centers, colors, radii, valid, K_SMALL)
    assert int(out.overflow) == 0
    img, holes, depth = reference_render(centers, colors, radii, valid, K_SMALL, H, W, gamma,
                                         bg=cfg.bg_color)
    np.testing.assert_array_equal(np.asarray(out.holes), holes)
    assert 0.05 < holes.mean() < 0.6, "the scene should have both holes and cover"
    np.testing.assert_allclose(np.asarray(out.image), img, atol=tol, rtol=0)
    np.testing.assert_allclose(np.asarray(out.depth), depth, atol=max(tol, 1e-4) * 30, rtol=0)


def test_lowerings_agree():
    centers, colors, radii, valid = random_scene(seed=3)
    a = render(small_config("scatter"), 0.05, centers, colors, radii, valid, K_SMALL)
    b = render(small_config("tiled"), 0.05, centers, colors, radii, valid, K_SMALL)
    np.testing.assert_allclose(np.asarray(a.image), np.asarray(b.image), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(a.holes), np.asarray(b.holes))


@pytest.mark.slow
@pytest.mark.parametrize("lowering", LOWERINGS)
def test_overflow_is_counted(lowering):
    centers, colors, radii, valid = random_scene(rpx=(2.0, 3.0))
    cfg = small_config(lowering, window=2, capacity=3, tiles_per_axis=1)
    out = render(cfg, 1e-2, centers, colors, radii, valid, K_SMALL)
    assert int(out.overflow) > 0


def textured_image(h, w, seed=0):
    rng = np.random.default_rng(seed)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    chans = []
    for _ in range(3):
        a, b, c, d = rng.uniform(0, 2 * np.pi, 4)
        chans.append(0.5 + 0.2 * np.sin(2 * np.pi * uu / rng.uniform(18, 30) + a)
                     + 0.2 * np.cos(2 * np.pi * vv / rng.uniform(18, 30) + b)
                     + 0.05 * np.sin(2 * np.pi * (uu + vv) / 40 + c + d))
    return np.clip(np.stack(chans, -1), 0, 1).astype(np.float32)


@functools.partial(jax.jit, static_argnames="footprint")
def cloud(depth, K, rgb, footprint=0.7):
    pts = camera.unproject(jnp.asarray(depth), jnp.asarray(K)).reshape(-1, 3)
    radii = sphere_radii(pts, jnp.asarray(K), depth.shape[1], "pixel", footprint)
    return pts, jnp.asarray(rgb).reshape(-1, 3), radii, jnp.ones(pts.shape[0], bool)


def psnr(a, b):
    with np.errstate(divide="ignore"):  # an exact match is inf dB
        return float(10 * np.log10(1.0 / np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


@pytest.mark.parametrize("lowering", LOWERINGS)
def test_identity_reproduces_input(lowering):
    h, w = 48, 64
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]], np.float32)
    vv, uu = np.mgrid[0:h, 0:w]
    depth = (2.0 + 0.5 * np.sin(uu / 7.0) * np.cos(vv / 5.0)).astype(np.float32)
    rgb = np.random.default_rng(1).uniform(0, 1, (h, w, 3)).astype(np.float32)
    pts, cols, radii, valid = cloud(depth, K, rgb, footprint=0.5)
    cfg = RenderConfig(h, w, lowering=lowering, window=2, tile=16, capacity=384)
    out = render(cfg, 1e-5, pts, cols, radii, valid, K)
    cov = ~np.asarray(out.holes)
    assert cov.mean() >= 0.99
    assert psnr(np.asarray(out.image)[cov], rgb[cov]) > 40
    assert int(out.overflow) == 0


def test_plane_matches_homography():
    h, w = 72, 96
    K = np.array([[80.0, 0, 47.5], [0, 80.0, 35.5], [0, 0, 1]], np.float32)
    rgb = textured_image(h, w)
    depth = np.full((h, w), 2.0, np.float32)
    pts, cols, radii, valid = cloud(depth, K, rgb)
    # Target camera: forward 0.2 m, right 0.05 m, yawed 2 degrees.
    T_world_dst = np.asarray(camera.from_rotation_translation(
        camera.rot_y(jnp.float32(np.deg2rad(2.0))), jnp.asarray([0.05, -0.02, 0.2])))
    T_dst_src = np.linalg.inv(T_world_dst)
    out = render(RenderConfig(h, w, window=3), 1e-5,
                 jax.jit(camera.transform_points)(jnp.asarray(T_dst_src), pts), cols, radii,
                 valid, K)
    assert int(out.overflow) == 0
    # Plane n.X = d in the source frame: H = K (R + t n^T / d) K^-1 maps source to target pixels.
    R, t = T_dst_src[:3, :3], T_dst_src[:3, 3]
    n, d = np.array([0.0, 0.0, 1.0]), 2.0
    Hmat = K @ (R + np.outer(t, n) / d) @ np.linalg.inv(K)
    ref = cv2.warpPerspective(rgb, Hmat, (w, h), flags=cv2.INTER_LINEAR)
    m = 8
    got = np.asarray(out.image)[m:-m, m:-m]
    cov = ~np.asarray(out.holes)[m:-m, m:-m]
    assert cov.mean() > 0.99
    assert psnr(got[cov], ref[m:-m, m:-m][cov]) > 30


def zbuffer_in_strips(centers, colors, radii, valid, K, height, width, rows=16):
    """``zbuffer_render`` of the whole image, evaluated ``rows`` image rows at a time.

    Each strip is the image of a camera whose principal point sits ``y0`` rows higher, so its
    row v is row y0 + v of the full image (the offsets are exact in float64): the same numbers
    as one call, without its (H W, N, 3) temporaries, which made one call 10x slower at 48x64
    px and 1500 spheres.
    """
    parts = []
    for y0 in range(0, height, rows):
        k = np.array(K, np.float64)
        k[1, 2] -= y0
        parts.append(zbuffer_render(centers, colors, radii, valid, k, min(rows, height - y0),
                                    width))
    return tuple(np.concatenate(p, 0) for p in zip(*parts, strict=True))


@pytest.mark.slow
def test_small_gamma_is_a_zbuffer():
    # 48x64 px and 1500 spheres at random depths: exact depth ties (which may blend) are rare.
    h, w = 48, 64
    K = np.array([[80.0, 0, 31.5], [0, 80.0, 23.5], [0, 0, 1]], np.float32)
    rng = np.random.default_rng(5)
    n = 1500
    z = rng.uniform(1.0, 3.0, n)
    u, v = rng.uniform(-1, w, n), rng.uniform(-1, h, n)
    centers = np.stack([(u - 31.5) / 80 * z, (v - 23.5) / 80 * z, z], -1).astype(np.float32)
    radii = (rng.uniform(0.4, 2.0, n) * z / 80).astype(np.float32)
    colors = rng.uniform(0, 1, (n, 3)).astype(np.float32)
    valid = np.ones(n, bool)
    cfg = RenderConfig(h, w, window=5)
    out = render(cfg, 1e-5, centers, colors, radii, valid, K)
    assert int(out.overflow) == 0
    zimg, zholes, gap = zbuffer_in_strips(centers, colors, radii, valid, K, h, w)
    np.testing.assert_array_equal(np.asarray(out.holes), zholes)
    # A tie is two surfaces within 10 gamma (far - near) = 10 mm: there the blend may mix them.
    tie = gap < 10 * 1e-5 * (cfg.far - cfg.near)
    agree = np.all(np.abs(np.asarray(out.image) - zimg) < 1e-3, -1) | zholes | tie
    assert tie.mean() < 0.05
    assert agree.mean() >= 0.999


def test_large_gamma_averages():
    # Many spheres at nearly one depth cover every pixel: with gamma = 1 the depth factor is
    # flat, so the blend approaches the closeness-weighted mean (the background's weight 1 is
    # small against the sum of many spheres).
    rng = np.random.default_rng(2)
    n = 600
    u, v = rng.uniform(-1, W, n), rng.uniform(-1, H, n)
    z = 2.0 + rng.uniform(0, 1e-3, n)
    centers = np.stack([(u - 7.5) / 20 * z, (v - 5.5) / 20 * z, z], -1).astype(np.float32)
    radii = np.full(n, 3.0 * 2.0 / 20, np.float32)
    colors = rng.uniform(0, 1, (n, 3)).astype(np.float32)
    valid = np.ones(n, bool)
    cfg = small_config("scatter", window=8, bg_color=(0.5, 0.5, 0.5))
    # One compile: gamma is traced, the two renders differ in its value only.
    soft = np.asarray(render(cfg, 1.0, centers, colors, radii, valid, K_SMALL).image)
    hard = np.asarray(render(cfg, 1e-5, centers, colors, radii, valid, K_SMALL).image)
    # The closeness-weighted mean sum(kappa c) / sum(kappa): the brute force with a flat depth
    # factor (huge gamma) and the background weighted out (bg logit eps/gamma = -10).
    img_ref, _, _ = reference_render(centers, colors, radii, valid, K_SMALL, H, W, 1e6,
                                     eps=-1e7)
    err_soft = np.abs(soft - img_ref)
    assert err_soft.mean() < 0.01 and err_soft.max() < 0.03
    assert np.abs(hard - img_ref).mean() > 5 * err_soft.mean()


def _grad_scene():
    centers, colors, radii, valid = random_scene(n=25, seed=7, rpx=(1.3, 2.5))
    return (jnp.asarray(centers, jnp.float64), jnp.asarray(colors, jnp.float64),
            jnp.asarray(radii, jnp.float64), jnp.asarray(valid))


@pytest.mark.slow
@pytest.mark.parametrize("lowering", LOWERINGS)
def test_gradients_check(lowering):
    with jax.enable_x64(True):
        centers, colors, radii, valid = _grad_scene()
        cfg = small_config(lowering, tiny_rule=False)
        wimg = jnp.asarray(np.random.default_rng(0).normal(size=(H, W, 3)))
        K = jnp.asarray(K_SMALL, jnp.float64)

        # Jitted: check_grads evaluates the loss and its VJP repeatedly at the same shapes.
        @jax.jit
        def loss(gamma, centers, colors, twist):
            # Pose perturbation: small rotation about y and a translation.
            T = camera.from_rotation_translation(camera.rot_y(twist[0]), twist[1:])
            out = rasterize(cfg, gamma, camera.transform_points(T, centers), colors, radii,
                            valid, K)
            return jnp.sum(out.image * wimg) + jnp.sum(out.depth * wimg[..., 0])

        args = (jnp.float64(0.2), centers, colors, jnp.asarray([0.01, 0.02, -0.01, 0.03]))
        check_grads(loss, args, order=1, modes=("rev",), atol=2e-3, rtol=2e-3, eps=1e-6)
        g = jax.grad(loss, argnums=(0, 1, 2, 3))(*args)
        assert all(np.all(np.isfinite(np.asarray(x))) for x in g)
        assert float(jnp.abs(g[0])) > 0, "gamma must get a gradient"


def test_gradients_finite_at_small_gamma():
    centers, colors, radii, valid = random_scene(seed=9)
    cfg = small_config("scatter")

    def loss(gamma, c):
        return rasterize(cfg, gamma, c, colors, radii, valid, K_SMALL).image.sum()

    g = jax.jit(jax.grad(loss, argnums=(0, 1)))(jnp.float32(1e-5), jnp.asarray(centers))
    assert np.isfinite(np.asarray(g[0])) and np.all(np.isfinite(np.asarray(g[1])))


def test_config_is_hashable_and_static():
    cfg = small_config("scatter")
    assert hash(cfg) == hash(dataclasses.replace(cfg))
    with pytest.raises(ValueError, match="lowering"):
        rasterize(dataclasses.replace(cfg, lowering="magic"), 0.1, *random_scene(), K_SMALL)


@pytest.mark.parametrize("lowering", LOWERINGS)
def test_invalid_gamma_under_jit_gives_nan(lowering):
    """Outside gamma > 0 the blend is undefined: a traced gamma there gives NaN, not an image
    that looks plausible (gamma < 0 used to give a blank background in the scatter lowering
    and a depth-inverted one in the tiled lowering)."""
    centers, colors, radii, valid = random_scene()
    render = jax.jit(rasterize, static_argnums=0)
    cfg = small_config(lowering)
    for gamma in (0.0, -0.1, np.inf, np.nan):
        out = render(cfg, jnp.float32(gamma), centers, colors, radii, valid, K_SMALL)
        assert np.all(np.isnan(np.asarray(out.image))), gamma
        assert np.all(np.isnan(np.asarray(out.depth))), gamma
    out = render(cfg, jnp.float32(0.1), centers, colors, radii, valid, K_SMALL)
    assert np.all(np.isfinite(np.asarray(out.image)))


@pytest.mark.parametrize("gamma", [0.0, -1e-5, float("nan"), float("inf"), np.float32(0.0),
                                   jnp.float32(-1.0), np.array([0.1, 0.2])])
def test_concrete_invalid_gamma_raises(gamma):
    with pytest.raises(ValueError, match="gamma must be a finite scalar > 0"):
        rasterize(small_config("scatter"), gamma, *random_scene(), K_SMALL)


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the barrier exists on the CPU only")
def test_cpu_fusion_barrier_survives_compilation():
    """The scatter lowering's fusion barriers (conditionals) are still in the compiled graph:
    JAX or XLA removing them would not change a value, only make the renders slower."""
    centers, colors, radii, valid = random_scene()
    cfg = small_config("scatter", big_tiers=())

    def loss(gamma, centers):
        return rasterize(cfg, gamma, centers, colors, radii, valid, K_SMALL).image.sum()

    for fn in (loss, jax.grad(loss, argnums=(0, 1))):
        hlo = jax.jit(fn).lower(jnp.float32(0.1), jnp.asarray(centers)).compile().as_text()
        assert " conditional(" in hlo


@pytest.mark.slow
def test_hand_written_pair_vjp_matches_autodiff():
    """blend.pair_logits_vjp is jax.vjp(pair_logits): centres, radii, intrinsics and gamma."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(3)
        n = 3000
        K = jnp.asarray(K_SMALL, jnp.float64)
        intr = blend.Intrinsics.from_K(K)
        z = rng.uniform(1, 3, n)
        u, v = rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n)
        x, y = (u - K_SMALL[0, 2]) / K_SMALL[0, 0] * z, (v - K_SMALL[1, 2]) / K_SMALL[1, 1] * z
        center = tuple(jnp.asarray(a) for a in (x, y, z))
        uv = (jnp.asarray(u), jnp.asarray(v))
        rpx = jnp.asarray(rng.uniform(0.3, 2.5, n))
        radius = rpx * center[2] / K_SMALL[0, 0]
        pu = jnp.asarray(np.round(u) + rng.integers(-1, 2, n))
        pv = jnp.asarray(np.round(v) + rng.integers(-1, 2, n))
        valid = jnp.asarray(rng.uniform(size=n) > 0.05)
        gamma = jnp.float64(0.05)
        g_l, g_z = (jnp.asarray(rng.normal(size=n)) for _ in range(2))
        for tiny, depth in ((True, True), (False, True), (True, False)):
            def f(center, radius, intr, gamma, tiny=tiny, depth=depth):
                return blend.pair_logits(pu, pv, center, uv, radius, rpx, valid, intr, gamma,
                                         0.05, 100.0, tiny, depth)

            out, vjp = jax.vjp(f, center, radius, intr, gamma)
            covered = out[0] > -jnp.inf
            assert 0.3 < float(covered.mean()) < 0.9
            # The logit's cotangent is 0 where the pair is not covered (its weight is 0).
            cot = (jnp.where(covered, g_l, 0.0), g_z if depth else None)
            ref = vjp(cot)
            mine = blend.pair_logits_vjp(pu, pv, center, uv, radius, rpx, valid, intr, gamma,
                                         0.05, 100.0, tiny, *cot)
            for a, b in zip(mine.center, ref[0], strict=True):
                np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(mine.radius, ref[1], rtol=1e-9, atol=1e-9)
            for a, b in zip(mine.intr, ref[2], strict=True):
                np.testing.assert_allclose(jnp.sum(a), b, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(jnp.sum(mine.gamma), ref[3], rtol=1e-9)


@pytest.mark.slow
def test_scatter_vjp_matches_tiled_autodiff():
    """The scatter lowering's hand-written backward against autodiff of the tiled lowering,
    for every differentiable input: gamma, centres, colours, radii and the intrinsics."""
    with jax.enable_x64(True):
        centers, colors, radii, valid = _grad_scene()
        wimg = jnp.asarray(np.random.default_rng(1).normal(size=(H, W, 3)))
        K = jnp.asarray(K_SMALL, jnp.float64)

        def grads(lowering):
            cfg = small_config(lowering)

            def loss(gamma, centers, colors, radii, K):
                out = rasterize(cfg, gamma, centers, colors, radii, valid, K)
                return jnp.sum(out.image * wimg) + jnp.sum(out.depth * wimg[..., 1])

            return jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3, 4)))(jnp.float64(0.05), centers,
                                                                    colors, radii, K)

        for name, a, b in zip(("gamma", "centers", "colors", "radii", "K"), grads("scatter"),
                              grads("tiled"), strict=True):
            a, b = np.asarray(a), np.asarray(b)
            assert np.max(np.abs(b)) > 0, name
            np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-7 * np.max(np.abs(b)),
                                       err_msg=name)


# ---------------------------------------------------------------------------------------------
# Issue 23, "the render's own holes": spheres that cover the display's stretched source grid
# (cover_radii, Eq. (F1)), tiers that spill upwards, clipped spheres that keep their middle.

# A wide lens (77 degrees across), as the synthetic world's and the ZED's.
K_WIDE = np.array([[30.0, 0, 23.5], [0, 30.0, 17.5], [0, 0, 1]], np.float32)


def _tilted_plane(h, w, tilt_deg, K=K_WIDE):
    """z-depth of the plane n.X = 1 with its normal tilted by ``tilt_deg`` about the x axis."""
    a = np.deg2rad(tilt_deg)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    rx, ry = (uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1]
    return (1.0 / (np.cos(a) - np.sin(a) * ry + 0.0 * rx)).astype(np.float32)


@functools.partial(jax.jit, static_argnames=("cfg", "cover"))
def _forward_render(cfg, depth, K, forward, cover):
    """The one-sphere-per-pixel cloud of ``depth`` rendered from ``forward`` m ahead."""
    h, w = depth.shape
    pts = camera.unproject(depth, K).reshape(-1, 3)
    radii = sphere_radii(pts, K, w)
    valid = jnp.ones(h * w, bool)
    dst = pts - jnp.asarray([0.0, 0.0, 1.0], pts.dtype) * forward
    if cover:
        radii = cover_radii(dst, radii, valid, pts[:, 2], (h, w))
    return rasterize(cfg, jnp.float32(1e-5), dst, jnp.ones((h * w, 3)), radii, valid, K)


@pytest.mark.parametrize("lowering", LOWERINGS)
def test_magnified_plane_has_no_interior_holes(lowering):
    # Driving forward, the display sees only points the source saw, so the whole image (but a
    # 2 px border, where the source grid ends) must be covered. With the source-view radius
    # (the rule before issue 23) the stretched grid opens into pinholes; with (F1) it does not.
    h, w = 36, 48
    cfg = RenderConfig(h, w, lowering=lowering, window=12, tile=8, capacity=512,
                       tiles_per_axis=3)
    K = jnp.asarray(K_WIDE)
    today, covered = [], []
    for tilt in (0.0, 60.0):
        depth = jnp.asarray(_tilted_plane(h, w, tilt))
        for forward in (0.2, 0.35, 0.5):  # magnification up to 2 (the plane is 1 m away)
            for cover, got in ((False, today), (True, covered)):
                out = _forward_render(cfg, depth, K, jnp.float32(forward), cover)
                assert int(out.overflow) == 0
                got.append(np.asarray(out.holes)[2:-2, 2:-2].sum())
    assert sum(today) > 0, today  # the pinholes this fixes
    assert sum(covered) == 0, covered


def test_cover_keeps_the_source_view_exact():
    # At the source pose no sphere reaches another's ray (the neighbour cap of (F1)): the
    # re-render is the input, pixel for pixel, also across a depth step and in the corners.
    h, w = 36, 48
    depth = _tilted_plane(h, w, 50.0)
    depth[:, 20:30] *= 0.5  # a nearer strip: two occlusion edges
    rgb = np.random.default_rng(3).uniform(0, 1, (h, w, 3)).astype(np.float32)
    pts, cols, radii, valid = cloud(depth, K_WIDE, rgb)
    grown = cover_radii(pts, radii, valid, pts[:, 2], (h, w))
    assert float(jnp.max(grown / radii)) > 1.3  # the corners' spheres grow
    out = render(RenderConfig(h, w, window=4), 1e-5, pts, cols, grown, valid, K_WIDE)
    assert not np.asarray(out.holes).any()
    np.testing.assert_allclose(np.asarray(out.image), rgb, atol=1e-6)


def test_cover_radii_by_hand():
    # A fronto-parallel grid on the optical axis seen m times closer: every link is m source
    # pixels long, the diagonals sqrt(2) m, so (F1) gives r' = (1 + margin)/2 |c| sqrt(2) m
    # pixels of angle (the source-view radius was 0.7 of one). Across a depth step no sphere
    # grows from the far side, and a sphere never shrinks.
    h, w, f = 9, 9, 100.0
    K = np.array([[f, 0, 4.0], [0, f, 4.0], [0, 0, 1]], np.float32)
    depth = np.full((h, w), 2.0, np.float32)
    depth[:, 6:] = 4.0  # the far side of an occlusion edge
    pts = camera.unproject(jnp.asarray(depth), jnp.asarray(K)).reshape(-1, 3)
    radii = sphere_radii(pts, jnp.asarray(K), w)
    valid = jnp.ones(h * w, bool)
    m = 1.5
    dst = pts / jnp.asarray([1.0, 1.0, m])  # z / m: a camera m times closer, same rays x m
    grown = np.asarray(cover_radii(dst, radii, valid, pts[:, 2], (h, w))).reshape(h, w)
    t = np.asarray(jnp.linalg.norm(dst, axis=-1)).reshape(h, w)
    chord = np.linalg.norm(np.asarray(dst[4 * w + 4] / t[4, 4] - dst[5 * w + 5] / t[5, 5]))
    np.testing.assert_allclose(grown[4, 4], 0.5 * (1 + blend_margin()) * t[4, 4] * chord,
                               rtol=1e-5)
    np.testing.assert_allclose(chord, np.sqrt(2) * m / f, rtol=2e-3)
    r0 = np.asarray(radii).reshape(h, w)
    assert np.all(grown >= r0 * (1 - 1e-6))
    # The far side's first column has only far-side links to its right: it grows from those
    # alone (not from the 2 m step to its left).
    edge = grown[4, 6] / (t[4, 6] * np.sqrt(2) * m / f)
    assert 0.5 <= edge <= 0.52, edge
    # With the growth capped at 1 the radii are the source view's.
    np.testing.assert_allclose(np.asarray(cover_radii(dst, radii, valid, pts[:, 2], (h, w),
                                                      max_growth=1.0)), radii, rtol=1e-6)


def blend_margin():
    from jaxcomp.render import COVER_MARGIN

    return COVER_MARGIN


@pytest.mark.slow
def test_cover_gradients_check():
    # (F1) inside the graph: reverse mode through cover_radii and the rasterizer against
    # central differences, in the display pose and the source depths.
    with jax.enable_x64(True):
        h, w = 6, 8
        K = jnp.asarray([[10.0, 0, 3.5], [0, 10.0, 2.5], [0, 0, 1]], jnp.float64)
        vv, uu = np.mgrid[0:h, 0:w]
        depth = jnp.asarray(1.0 + 0.2 * np.sin(uu / 2.0) + vv / 20.0, jnp.float64)
        colors = jnp.asarray(np.random.default_rng(4).uniform(0, 1, (h * w, 3)))
        wimg = jnp.asarray(np.random.default_rng(5).normal(size=(h, w, 3)))
        valid = jnp.ones(h * w, bool)
        cfg = RenderConfig(h, w, lowering="scatter", window=6, big_tiers=(), tiny_rule=False)

        def spheres(depth, twist):
            pts = camera.unproject(depth, K).reshape(-1, 3)
            radii = sphere_radii(pts, K, w)
            T = camera.from_rotation_translation(camera.rot_y(twist[0]), twist[1:])
            dst = camera.transform_points(T, pts)
            return dst, radii, cover_radii(dst, radii, valid, pts[:, 2], (h, w))

        @jax.jit
        def loss(depth, twist):
            dst, _, grown = spheres(depth, twist)
            out = rasterize(cfg, jnp.float64(0.2), dst, colors, grown, valid, K)
            return jnp.sum(out.image * wimg)

        args = (depth, jnp.asarray([0.02, 0.01, -0.02, -0.3]))
        _, radii, grown = spheres(*args)
        assert float(jnp.max(grown / radii)) > 1.05  # the growth is active at this pose
        check_grads(loss, args, order=1, modes=("rev",), atol=2e-3, rtol=2e-3, eps=1e-6)


def test_full_tier_spills_into_wider_ones():
    # Spheres that need 3 px where the 3 px tier holds one: before, the rest were clipped to
    # 2 px blocks (the tiles' capacity as a cause of pinholes); now they take the 8 px tier's
    # free slots, and the render is the brute force's.
    centers, colors, radii, valid = random_scene(n=40, seed=11, rpx=(1.05, 1.3))
    cfg = small_config("scatter", window=2, big_tiers=((3, 40), (8, 1)))
    out = render(cfg, 1e-2, centers, colors, radii, valid, K_SMALL)
    assert int(out.overflow) == 0
    img, holes, _ = reference_render(centers, colors, radii, valid, K_SMALL, H, W, 1e-2,
                                     bg=cfg.bg_color)
    np.testing.assert_array_equal(np.asarray(out.holes), holes)
    np.testing.assert_allclose(np.asarray(out.image), img, atol=1e-4)


def test_clipped_sphere_keeps_its_middle():
    # One sphere 4 px in radius in 2 px blocks and no wider tier: it is clipped (and counted),
    # to the 2 x 2 pixels around its centre, not to the upper left corner of its footprint.
    u, v, z = 7.3, 5.6, 2.0
    centers = np.array([[(u - 7.5) / 20 * z, (v - 5.5) / 20 * z, z]], np.float32)
    radii = np.array([4.0 * z / 20], np.float32)
    out = render(small_config("scatter", window=2, big_tiers=()), 1e-2, centers,
                 np.ones((1, 3), np.float32), radii, np.ones(1, bool), K_SMALL)
    assert int(out.overflow) == 1
    covered = np.argwhere(~np.asarray(out.holes))
    np.testing.assert_array_equal(covered, [[5, 7], [5, 8], [6, 7], [6, 8]])


def test_reach_bounds_the_coverage_per_axis():
    # The per-axis reach of prepare() (the silhouette's exact extent) holds every pixel the
    # brute force covers, for large spheres far off-axis, where it is much narrower across the
    # radial line than along it.
    from jaxcomp.render import raster

    rng = np.random.default_rng(12)
    n = 60
    z = rng.uniform(0.5, 2.0, n)
    u, v = rng.uniform(-4, 52, n), rng.uniform(-4, 40, n)
    K = K_WIDE
    centers = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    radii = rng.uniform(0.5, 6.0, n) * z / K[0, 0]
    sph = raster.prepare(RenderConfig(36, 48), jnp.asarray(centers, jnp.float32),
                         jnp.zeros((n, 3)), jnp.asarray(radii, jnp.float32), jnp.ones(n, bool),
                         jnp.asarray(K))
    ru, rv = (np.asarray(r) for r in sph.reach)
    su, sv = (np.asarray(c) for c in sph.uv)
    assert np.mean(np.abs(ru - rv) > 0.2) > 0.3  # the axes differ
    for i in range(n):
        _, holes, _ = reference_render(centers[i:i + 1], np.ones((1, 3)), radii[i:i + 1],
                                       np.ones(1, bool), K, 36, 48, 1e-2)
        vv, uu = np.nonzero(~holes)
        assert np.all(np.abs(uu - su[i]) < ru[i]) and np.all(np.abs(vv - sv[i]) < rv[i]), i


def _cover_reference(points, radii, valid, depth_src, shape, tol=0.1, max_growth=4.0,
                     margin=0.02):
    """(F1) written plainly (every neighbour by padding and slicing), for jax.vjp."""
    h, w = shape
    c = points.reshape(h, w, 3)
    t = jnp.sqrt(jnp.sum(c * c, -1))
    e = jnp.pad(c / t[..., None], ((1, 1), (1, 1), (0, 0)))
    z = jnp.pad(depth_src.reshape(h, w), 1, constant_values=1.0)
    ok = jnp.pad(valid.reshape(h, w), 1)
    longest2, nearest2 = jnp.zeros((h, w)), jnp.full((h, w), 4.0)
    for k, (dy, dx) in enumerate(((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1),
                                  (-1, -1))):
        ej = e[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
        zj = z[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
        both = ok[1:-1, 1:-1] & ok[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
        a2 = jnp.sum((e[1:-1, 1:-1] - ej) ** 2, -1)
        z0 = z[1:-1, 1:-1]
        same = both & (jnp.abs(z0 - zj) <= tol * jnp.minimum(z0, zj))
        longest2 = jnp.maximum(longest2, jnp.where(same, a2, 0.0))
        if k < 4:
            nearest2 = jnp.minimum(nearest2, jnp.where(both, a2, 4.0))
    r = radii.reshape(h, w)
    need = 0.5 * (1 + margin) * t * jnp.sqrt(jnp.maximum(longest2, 1e-30))
    cap = jnp.minimum(max_growth * r, (1 - margin) * t * jnp.sqrt(jnp.maximum(nearest2, 1e-30)))
    return jnp.maximum(r, jnp.minimum(need, cap)).reshape(-1)


def test_cover_radii_vjp_matches_autodiff():
    # The hand-written reverse mode of (F1) against autodiff of a plain implementation, in
    # float64, on a slanted surface with an occlusion edge and an invalid patch, seen from a
    # moved camera (every branch: kept, grown to need, capped by max_growth and by the link).
    from jaxcomp.render import _cover_forward

    with jax.enable_x64(True):
        h, w = 10, 13
        K = jnp.asarray([[12.0, 0, 6.0], [0, 12.0, 4.5], [0, 0, 1]], jnp.float64)
        vv, uu = np.mgrid[0:h, 0:w]
        depth = 1.0 + 0.3 * np.sin(uu / 2.5) + vv / 15.0
        depth[:, 8:] += 1.5
        valid = np.ones((h, w), bool)
        valid[2:4, 2:4] = False
        pts = camera.unproject(jnp.asarray(depth), K).reshape(-1, 3)
        radii = sphere_radii(pts, K, w)
        T = camera.from_rotation_translation(camera.rot_y(jnp.float64(0.1)),
                                             jnp.asarray([0.05, 0.02, -0.4]))  # forward
        dst = camera.transform_points(T, pts)
        args = (dst, radii, jnp.asarray(valid).reshape(-1), pts[:, 2], (h, w))
        for cap, branches in ((4.0, {0, 1, 3}), (1.02, {0, 1, 2}), (1.0, {0})):
            branch = _cover_forward(*args, 0.1, cap, 0.02)[1][2]
            assert set(np.unique(np.asarray(branch)).tolist()) - {-1} == branches, cap
        ref, vjp_ref = jax.vjp(lambda p, r: _cover_reference(p, r, *args[2:]), dst, radii)
        got, vjp = jax.vjp(lambda p, r: cover_radii(p, r, *args[2:]), dst, radii)
        np.testing.assert_allclose(got, ref, rtol=1e-12)
        grown = np.asarray(got / radii)
        assert (grown == 1).any() and (grown > 1).any()
        cot = jnp.asarray(np.random.default_rng(6).normal(size=h * w))
        for name, a, b in zip(("points", "radii"), vjp(cot), vjp_ref(cot), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12, err_msg=name)
        for cap in (1.02, 1.0):  # the max_growth branch, and nothing grown
            f = functools.partial(cover_radii, valid=args[2], depth_src=args[3], shape=(h, w),
                                  max_growth=cap)
            fr = functools.partial(_cover_reference, valid=args[2], depth_src=args[3],
                                   shape=(h, w), max_growth=cap)
            for a, b in zip(jax.vjp(f, dst, radii)[1](cot), jax.vjp(fr, dst, radii)[1](cot),
                            strict=True):
                np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)

"""The ground memory and the robot placed on it (jaxcomp.ground)."""

from __future__ import annotations

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy import ndimage

from jaxcomp import camera, ground
from jaxcomp.errors import ConfigError

CFG = ground.GroundConfig(extent_m=2.0, cell_m=0.05)  # 40 x 40 cells
ROBOT = ground.Robot(0.29, 0.26)  # TerraSentia (REFERENCE.md)
H, W = 60, 80
K = np.array([[40.0, 0.0, (W - 1) / 2], [0.0, 40.0, (H - 1) / 2], [0.0, 0.0, 1.0]])
T_BC = np.asarray(camera.look_from_base(0.0, 0.0, 0.5, pitch_down=0.55), np.float64)
# Jitted once per dtype (eager dispatch of the many small ops is the slower path here).
_place = jax.jit(ground.place, static_argnums=0)


def _memory_with(height: np.ndarray, origin=(-20, -20), weight=32.0, dtype=jnp.float64):
    n = CFG.cells
    return ground.GroundMemory(origin=jnp.asarray(origin, jnp.int32),
                               height=jnp.asarray(height, dtype),
                               weight=jnp.full((n, n), weight, dtype),
                               last_seen=jnp.zeros((n, n), dtype), time=jnp.asarray(0.0, dtype))


def _cell_centres(origin=(-20, -20)) -> tuple[np.ndarray, np.ndarray]:
    n = CFG.cells
    i = np.arange(n)
    x = (origin[0] + i + 0.5) * CFG.cell_m
    y = (origin[1] + i + 0.5) * CFG.cell_m
    return np.meshgrid(x, y, indexing="ij")


def _attitude_on_plane(b_world: float, c_world: float, theta: float) -> tuple[float, float]:
    """Roll and pitch of a base with heading theta whose z axis is the normal of the plane
    z = a + b x + c y: built as a rotation matrix, read back by camera.planar_from_pose."""
    nrm = np.array([-b_world, -c_world, 1.0])
    nrm /= np.linalg.norm(nrm)
    # The body x axis: in the plane, straight above the heading.
    x_axis = np.array([np.cos(theta), np.sin(theta),
                       b_world * np.cos(theta) + c_world * np.sin(theta)])
    x_axis /= np.linalg.norm(x_axis)
    T = np.eye(4)
    T[:3, :3] = np.stack([x_axis, np.cross(nrm, x_axis), nrm], -1)
    st = np.asarray(camera.planar_from_pose(jnp.asarray(T)))
    np.testing.assert_allclose(st[2], theta, atol=1e-9)  # the heading is kept
    return float(st[4]), float(st[5])


# ----------------------------------------------------------------------------------- config
@pytest.mark.parametrize("kw,msg", [
    (dict(cell_m=0.0), "cell_m must be"),
    (dict(extent_m=4.0, cell_m=0.03), "whole number of cells"),
    (dict(extent_m=0.1, cell_m=0.05), "whole number of cells"),
    (dict(frame_cap=8.0, max_weight=4.0), "max_weight"),
    (dict(tau_s=float("nan")), "tau_s must be"),
])
def test_config_refuses_values_outside_their_domain(kw, msg):
    with pytest.raises(ConfigError, match=msg) as e:
        ground.GroundConfig(**kw)
    assert "\n" not in str(e.value) and str(e.value).startswith("ground: ")


def test_default_grid_is_4m_at_4cm():
    assert ground.GroundConfig().cells == 100


# -------------------------------------------------------------------------------- placement
@pytest.mark.parametrize("seed", range(4))
def test_place_is_exact_on_planar_ground_of_any_tilt_and_yaw(seed):
    rng = np.random.default_rng(seed)
    with jax.enable_x64(True):
        a, b, c = rng.normal(0, 0.1), *rng.uniform(-0.25, 0.25, 2)
        X, Y = _cell_centres()
        mem = _memory_with(a + b * X + c * Y)
        for _ in range(3):
            x, y = rng.uniform(-0.5, 0.5, 2)
            theta = rng.uniform(-np.pi, np.pi)
            z, roll, pitch, conf = _place(CFG, mem, jnp.asarray([x, y, theta]), ROBOT)
            roll_ref, pitch_ref = _attitude_on_plane(b, c, theta)
            np.testing.assert_allclose(float(z), a + b * x + c * y, atol=1e-12)
            np.testing.assert_allclose([float(roll), float(pitch)], [roll_ref, pitch_ref],
                                       atol=1e-12)
            c1 = -np.expm1(-32.0 * np.log(2.0) / CFG.half_weight)  # every cell at weight 32
            np.testing.assert_allclose(np.asarray(conf), [c1, c1 ** 4, c1 ** 4], rtol=1e-12)


def test_place_equals_a_brute_force_least_squares_fit():
    rng = np.random.default_rng(1)
    with jax.enable_x64(True):
        heights = rng.normal(0, 0.05, (CFG.cells, CFG.cells))
        mem = _memory_with(heights)
        poses = np.stack([rng.uniform(-0.6, 0.6, 8), rng.uniform(-0.6, 0.6, 8),
                          rng.uniform(-np.pi, np.pi, 8)], -1)
        z, roll, pitch, _ = _place(CFG, mem, jnp.asarray(poses), ROBOT)
        for k, (x, y, theta) in enumerate(poses):
            # The contacts, and the B-spline of the cells read independently (scipy's order-3
            # spline of the samples themselves, no prefilter; cell centres at integers).
            fwd = np.array([1, 1, -1, -1]) * ROBOT.wheelbase / 2
            left = np.array([1, -1, 1, -1]) * ROBOT.track / 2
            cx = x + np.cos(theta) * fwd - np.sin(theta) * left
            cy = y + np.sin(theta) * fwd + np.cos(theta) * left
            g = np.stack([cx / CFG.cell_m + 20 - 0.5, cy / CFG.cell_m + 20 - 0.5])
            h = ndimage.map_coordinates(heights, g, order=3, prefilter=False, mode="nearest")
            # The least-squares plane z = a + b x + c y through the four contacts (world xy).
            A = np.stack([np.ones(4), cx, cy], -1)
            (a0, b0, c0), *_ = np.linalg.lstsq(A, h, rcond=None)
            roll_ref, pitch_ref = _attitude_on_plane(b0, c0, theta)
            np.testing.assert_allclose(float(z[k]), a0 + b0 * x + c0 * y, atol=1e-12)
            np.testing.assert_allclose([float(roll[k]), float(pitch[k])], [roll_ref, pitch_ref],
                                       atol=1e-12)


def test_place_gradients_across_cell_edges():
    rng = np.random.default_rng(2)
    with jax.enable_x64(True):
        relief = ndimage.gaussian_filter(rng.normal(0, 1.0, (CFG.cells, CFG.cells)), 3.0)
        mem = _memory_with(0.03 * relief / relief.std())  # 3 cm RMS, swells of ~0.3 m

        @jax.jit
        def f(x, y, theta, L, W):
            z, roll, pitch, conf = ground.place(CFG, mem, jnp.stack([x, y, theta]),
                                                ground.Robot(L, W))
            return jnp.stack([z, roll, pitch, conf[0]])

        # The spline's pieces join at the cell centres (g integer): the front-left contact
        # exactly on one in x and in y, then a generic pose. The spline is C2: first
        # derivatives hold across a join, second ones inside the pieces (across a join the
        # third derivative jumps, which finite differences of the second one see).
        L, W = ROBOT
        at_join = (0.075 - L / 2, 0.025 - W / 2, 0.0)  # (21 + 0.5 - 20) * 0.05, (20.5 - 20)
        g = (np.asarray(ground.contacts_xy(jnp.asarray(at_join), ROBOT))[0] / CFG.cell_m
             + 20 - 0.5)
        np.testing.assert_allclose(g, np.round(g), atol=1e-12)
        check_grads(f, (*at_join, L, W), order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)
        check_grads(f, (0.137, -0.211, 0.83, L, W), order=2, modes=("fwd",), atol=1e-6,
                    rtol=1e-6)


def test_unseen_cells_give_confidence_zero_and_finite_outputs():
    mem = ground.init(CFG, jnp.zeros(2))
    pose = jnp.asarray([0.3, -0.2, 0.4])
    out = _place(CFG, mem, pose, ROBOT)
    assert all(np.all(np.isfinite(np.asarray(o))) for o in out)
    np.testing.assert_array_equal(np.asarray(out[3]), 0.0)
    far = _place(CFG, mem, jnp.asarray([50.0, 0.0, 0.0]), ROBOT)  # off the grid
    assert all(np.all(np.isfinite(np.asarray(o))) for o in far)
    np.testing.assert_array_equal(np.asarray(far[3]), 0.0)
    grads = jax.jit(jax.grad(
        lambda p: sum(jnp.sum(o) for o in ground.place(CFG, mem, p, ROBOT))))(pose)
    assert np.all(np.isfinite(np.asarray(grads)))


# ------------------------------------------------------------------ depth of analytic scenes
def _rays(T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Origin (3,) and world directions (H, W, 3) with unit optical z (ray parameter = depth)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    d_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    return T_world_cam[:3, 3], d_cam @ T_world_cam[:3, :3].T


def _camera(x: float, y: float, theta: float, z: float = 0.0) -> np.ndarray:
    T_wb = np.asarray(camera.pose_from_planar(x, y, theta, z, 0.0, 0.0), np.float64)
    return T_wb @ T_BC


def _plane_depth(T: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
    """Ray/plane intersection with z = a + b x + c y: s = (a + b o_x + c o_y - o_z) /
    (d_z - b d_x - c d_y)."""
    o, d = _rays(T)
    s = (a + b * o[0] + c * o[1] - o[2]) / (d[..., 2] - b * d[..., 0] - c * d[..., 1])
    return np.where(s > 0, s, 0.0)


def _field(x, y):
    """A smooth height field: 3 cm swells of 1.2 m and 0.8 m wavelength."""
    return 0.03 * np.sin(2 * np.pi * x / 1.2 + 0.3) * np.cos(2 * np.pi * y / 0.8) + 0.01 * x


def _field_depth(T: np.ndarray, s_max: float = 6.0) -> np.ndarray:
    """Ray/height-field intersection: the first sign change of f(s) = o_z + s d_z - h(o + s d)
    on a 5 mm march, refined by 50 bisections."""
    o, d = _rays(T)
    o, d = o.reshape(1, 3), d.reshape(-1, 3)

    def f(s):
        p = o + s[:, None] * d
        return p[:, 2] - _field(p[:, 0], p[:, 1])

    steps = np.arange(0.0, s_max, 0.005)
    vals = np.stack([f(np.full(len(d), s)) for s in steps])  # (S, P)
    below = vals <= 0
    first = np.argmax(below, 0)
    hit = below[first, np.arange(len(d))] & (first > 0)
    lo, hi = steps[np.maximum(first - 1, 0)], steps[first]
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        up = f(mid) > 0
        lo, hi = np.where(up, mid, lo), np.where(up, hi, mid)
    return np.where(hit, 0.5 * (lo + hi), 0.0).reshape(H, W)


def _posts_depth(T: np.ndarray, posts_xy: np.ndarray, radius: float, top: float) -> np.ndarray:
    """Flat ground z = 0 with vertical posts (radius, height ``top``) standing on it: ray/
    cylinder intersection |p_xy - c|^2 = r^2, 0 <= p_z <= top, nearest of it and the ground."""
    o, d = _rays(T)
    d = d.reshape(-1, 3)
    best = np.where(d[:, 2] < 0, -o[2] / np.where(d[:, 2] < 0, d[:, 2], -1.0), np.inf)
    A = d[:, 0] ** 2 + d[:, 1] ** 2
    for cx, cy in posts_xy:
        ox, oy = o[0] - cx, o[1] - cy
        B = ox * d[:, 0] + oy * d[:, 1]
        C = ox * ox + oy * oy - radius * radius
        disc = B * B - A * C
        s = (-B - np.sqrt(np.maximum(disc, 0.0))) / np.maximum(A, 1e-12)
        pz = o[2] + s * d[:, 2]
        ok = (disc >= 0) & (s > 0) & (pz >= 0) & (pz <= top)
        best = np.where(ok & (s < best), s, best)
    return np.where(np.isfinite(best), best, 0.0).reshape(H, W)


@functools.lru_cache(maxsize=1)
def _jitted_update():
    return jax.jit(functools.partial(ground.update, CFG))


def _drive(depth_of, frames: int = 6, step: float = 0.12, start: float = -0.9,
           theta: float = 0.0):
    """A memory built from a camera that drives forward along x."""
    upd = _jitted_update()
    mem = ground.init(CFG, jnp.asarray([start, 0.0]))
    for k in range(frames):
        T = _camera(start + k * step, 0.0, theta)
        mem = upd(mem, jnp.asarray(depth_of(T), jnp.float32), jnp.asarray(K, jnp.float32),
                  jnp.asarray(T, jnp.float32), jnp.float32(k / 16))
    return mem


def _confident(mem, level: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    conf = np.asarray(ground.cell_confidence(CFG, mem))
    o = np.asarray(mem.origin)
    n = CFG.cells
    X, Y = np.meshgrid((o[0] + np.arange(n) + 0.5) * CFG.cell_m,
                       (o[1] + np.arange(n) + 0.5) * CFG.cell_m, indexing="ij")
    ok = conf > level
    return np.asarray(mem.height)[ok], X[ok], Y[ok], ok


def test_update_recovers_a_known_plane():
    a, b, c = 0.04, 0.06, -0.05
    mem = _drive(lambda T: _plane_depth(T, a, b, c))
    h, X, Y, ok = _confident(mem)
    assert ok.sum() > 150
    # A cell's band mean sits at its points' mean xy, at most half a cell from its centre.
    np.testing.assert_allclose(h, a + b * X + c * Y, atol=0.003)
    # The base placed on the seen ground ahead of the last camera.
    x, y, theta = -0.1, 0.02, 0.2
    z, roll, pitch, conf = _place(CFG, mem, jnp.asarray([x, y, theta]), ROBOT)
    roll_ref, pitch_ref = _attitude_on_plane(b, c, theta)
    assert np.all(np.asarray(conf) > 0.5)
    np.testing.assert_allclose(float(z), a + b * x + c * y, atol=0.002)
    np.testing.assert_allclose([float(roll), float(pitch)], [roll_ref, pitch_ref], atol=0.005)


def test_update_recovers_a_smooth_height_field():
    mem = _drive(_field_depth)
    h, X, Y, ok = _confident(mem)
    assert ok.sum() > 150
    np.testing.assert_allclose(h, _field(X, Y), atol=0.004)


def _binned_mean_max(T: np.ndarray, depth: np.ndarray) -> float:
    """The largest per-cell mean height of one frame's points (what a mean would estimate)."""
    p = np.asarray(camera.transform_points(jnp.asarray(T), camera.unproject(
        jnp.asarray(depth), jnp.asarray(K)).reshape(-1, 3)))[depth.reshape(-1) > 0]
    cells = np.floor(p[:, :2] / CFG.cell_m).astype(np.int64)
    _, inv = np.unique(cells, axis=0, return_inverse=True)
    sums = np.bincount(inv.ravel(), p[:, 2])
    return float((sums / np.bincount(inv.ravel())).max())


def test_update_rejects_stalks():
    rng = np.random.default_rng(3)
    posts = np.stack([rng.uniform(-0.4, 1.2, 40), rng.uniform(-0.8, 0.8, 40)], -1)
    depth = functools.partial(_posts_depth, posts_xy=posts, radius=0.012, top=0.6)
    T = _camera(-0.9, 0.0, 0.0)
    assert _binned_mean_max(T, depth(T)) > 0.1  # a cell's mean would stand on a post
    mem = _drive(depth)
    h, _, _, ok = _confident(mem)
    assert ok.sum() > 150
    # The posts' points above the low band are ignored; what is left of them is the band's
    # own resolution, where a post's base dominates a far cell seen at a grazing angle.
    assert np.mean(np.abs(h) < 0.002) > 0.97
    assert np.abs(h).max() <= CFG.band_m / 2


def _disc_canopy_depth(T: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Flat ground z = 0 under horizontal discs ("leaves"): ray/disc and ray/plane hits."""
    o, d = _rays(T)
    d = d.reshape(-1, 3)
    best = np.where(d[:, 2] < 0, -o[2] / np.where(d[:, 2] < 0, d[:, 2], -1.0), np.inf)
    for (cx, cy, cz), r in zip(centres, radii, strict=True):
        s = (cz - o[2]) / np.where(d[:, 2] != 0, d[:, 2], 1e-12)
        p = o + s[:, None] * d
        ok = (s > 0) & ((p[:, 0] - cx) ** 2 + (p[:, 1] - cy) ** 2 <= r * r)
        best = np.where(ok & (s < best), s, best)
    return np.where(np.isfinite(best), best, 0.0).reshape(H, W)


def test_canopy_of_leaves():
    """Horizontal discs ("leaves") 0.15-0.4 m above a flat ground hide much of it: nearly every
    confident cell stays on the ground, and the leaves cost coverage. Without the neighbourhood
    test (radius_cells=0) the leaves' own low bands would be taken for ground."""
    rng = np.random.default_rng(4)
    n = 60
    centres = np.stack([rng.uniform(-0.6, 1.4, n), rng.uniform(-1.0, 1.0, n),
                        rng.uniform(0.15, 0.4, n)], -1)
    depth = functools.partial(_disc_canopy_depth, centres=centres,
                              radii=rng.uniform(0.1, 0.2, n))
    open_mem = _drive(lambda T: _plane_depth(T, 0.0, 0.0, 0.0))
    mem = _drive(depth)
    h, _, _, ok = _confident(mem)
    on_ground = np.mean(np.abs(h) < 0.01)
    assert on_ground > 0.85
    assert ok.sum() < 0.8 * _confident(open_mem)[3].sum()
    naive = jax.jit(functools.partial(ground.update, dataclasses.replace(CFG, radius_cells=0)))
    mem0 = ground.init(CFG, jnp.asarray([-0.9, 0.0]))
    for k in range(6):
        T = _camera(-0.9 + k * 0.12, 0.0, 0.0)
        mem0 = naive(mem0, jnp.asarray(depth(T), jnp.float32), jnp.asarray(K, jnp.float32),
                     jnp.asarray(T, jnp.float32), jnp.float32(k / 16))
    h0 = _confident(mem0)[0]
    assert np.mean(np.abs(h0) < 0.01) < on_ground - 0.05


def test_lower_wins_and_decay():
    upd = _jitted_update()
    T = _camera(-0.9, 0.0, 0.0)
    Kj, Tj = jnp.asarray(K, jnp.float32), jnp.asarray(T, jnp.float32)
    mem = ground.init(CFG, jnp.asarray([-0.9, 0.0]))
    # A sheet 0.2 m up seen first (as a leaf would be), then the ground under it.
    mem = upd(mem, jnp.asarray(_plane_depth(T, 0.2, 0.0, 0.0), jnp.float32), Kj, Tj, 0.0)
    w_first = np.asarray(mem.weight)
    assert np.asarray(mem.height)[w_first > 0].min() > 0.19
    ground_depth = jnp.asarray(_plane_depth(T, 0.0, 0.0, 0.0), jnp.float32)
    _, count = ground.observe(CFG, mem, ground_depth, Kj, Tj)
    both = (np.asarray(count) > 0) & (w_first > 0)
    assert both.sum() > 50
    mem = upd(mem, ground_depth, Kj, Tj, 1.0)
    np.testing.assert_allclose(np.asarray(mem.height)[both], 0.0, atol=1e-3)
    # A frame with no depth only decays the evidence, by exp(-dt / tau).
    w = np.asarray(mem.weight)
    mem2 = upd(mem, jnp.zeros((H, W), jnp.float32), Kj, Tj, 1.0 + CFG.tau_s)
    np.testing.assert_allclose(np.asarray(mem2.weight), w * np.exp(-1.0), rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(mem2.last_seen), np.asarray(mem.last_seen))


def test_a_frame_registered_with_a_pose_error_is_aligned_to_the_memory():
    """A frame whose recorded pose is 2 cm too high and 0.3 deg off in pitch sees the plane
    2 cm up and tilted; aligned, it leaves the memory's plane where it was (``align=False``
    writes the error into the cells it sees)."""
    a, b, c = 0.0, 0.05, 0.02
    mem = _drive(lambda T: _plane_depth(T, a, b, c))
    T_true = _camera(-0.3, 0.0, 0.0)
    T_rec = T_true.copy()
    T_rec[:3, :3] = np.asarray(camera.rot_y(jnp.asarray(np.deg2rad(0.3))), np.float64) \
        @ T_rec[:3, :3]
    T_rec[2, 3] += 0.02
    depth = jnp.asarray(_plane_depth(T_true, a, b, c), jnp.float32)
    args = (depth, jnp.asarray(K, jnp.float32), jnp.asarray(T_rec, jnp.float32),
            jnp.float32(1.0))
    _, count = ground.observe(CFG, mem, *args[:3])
    seen = np.asarray(count) > 0
    aligned = jax.jit(functools.partial(ground.update, dataclasses.replace(CFG, align=True)))(
        mem, *args)
    naive = jax.jit(functools.partial(ground.update, dataclasses.replace(CFG, align=False)))(
        mem, *args)
    both = seen & (np.asarray(mem.weight) > 0)
    before = np.asarray(mem.height)[both]
    assert both.sum() > 100
    assert np.abs(np.asarray(naive.height)[both] - before).max() > 0.005
    np.testing.assert_allclose(np.asarray(aligned.height)[both], before, atol=0.0015)
    h, X, Y, _ = _confident(aligned, 0.0)  # every cell seen, new ones included
    np.testing.assert_allclose(h, a + b * X + c * Y, atol=0.003)


def test_scrolling_keeps_heights_in_the_world_frame():
    mem = _drive(lambda T: _plane_depth(T, 0.0, 0.1, 0.0), frames=2)
    upd = _jitted_update()
    T = _camera(0.5, 0.3, 0.0)  # the camera 1.28 m and 0.3 m from the last one
    moved = upd(mem, jnp.zeros((H, W), jnp.float32), jnp.asarray(K, jnp.float32),
                jnp.asarray(T, jnp.float32), jnp.float32(1.0))
    s = np.asarray(moved.origin) - np.asarray(mem.origin)
    assert s.tolist() == [10 - (-16), 6 - 0]  # floor(x / 0.05) of the cameras' x, y
    n = CFG.cells
    old_w, new_w = np.asarray(mem.weight), np.asarray(moved.weight)
    decay = np.exp(-(1.0 - float(mem.time)) / CFG.tau_s)
    np.testing.assert_allclose(new_w[: n - s[0], : n - s[1]], old_w[s[0]:, s[1]:] * decay,
                               rtol=1e-5)
    np.testing.assert_array_equal(new_w[n - s[0]:], 0.0)
    h, X, _, _ = _confident(moved)
    np.testing.assert_allclose(h, 0.1 * X, atol=0.003)


def test_fixed_cost_under_jit():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def upd(mem, depth, T, t):
        return ground.update(CFG, mem, depth, jnp.asarray(K, jnp.float32), T, t)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def put(mem, pose):
        return ground.place(CFG, mem, pose, ROBOT)

    chex.clear_trace_counter()
    mem = ground.init(CFG, jnp.zeros(2))
    for k, (a, x) in enumerate([(0.0, -0.9), (0.05, 0.4), (-0.02, 3.0)]):
        T = _camera(x, 0.1 * k, 0.3 * k)
        mem = upd(mem, jnp.asarray(_plane_depth(T, a, 0.0, 0.0), jnp.float32),
                  jnp.asarray(T, jnp.float32), jnp.float32(k))
        jax.block_until_ready(put(mem, jnp.asarray([x, 0.0, 0.1 * k], jnp.float32)))

"""jaxcomp.data.synth.synth_frame: one rendered frame of a synthetic drive (benchmark input)."""

from __future__ import annotations

import numpy as np
import pytest

from jaxcomp.data import synth as S
from jaxcomp.errors import ConfigError

W, H = 64, 36


def _cfg(seed=0, n_frames=1, **kw):
    return S.SynthConfig(stage="middle", width=W, height=H, n_frames=n_frames, seed=seed, **kw)


def test_shapes_dtypes_and_ranges():
    f = S.synth_frame(_cfg(n_frames=3))
    assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == np.uint8
    assert f.depth.shape == (H, W) and f.depth.dtype == np.float32
    assert f.K.shape == (3, 3) and f.K.dtype == np.float64
    assert f.T_world_camera.shape == (4, 4) and f.T_world_camera.dtype == np.float64
    assert f.poses.shape == (3, 4, 4) and f.poses.dtype == np.float64
    np.testing.assert_array_equal(f.K, S.synth_intrinsics(W, H))
    np.testing.assert_array_equal(f.T_world_camera, f.poses[0])
    R = f.T_world_camera[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    # Depth is 0 (sky, out of range) or inside the config's depth range; both occur.
    lo, hi = _cfg().depth_range
    known = f.depth > 0
    assert 0 < known.mean() < 1
    assert np.all((f.depth[known] >= lo) & (f.depth[known] <= hi))
    assert f.rgb.std() > 5  # an image, not a constant


def test_index_renders_that_frame_of_the_drive():
    cfg = _cfg(n_frames=4)
    f = S.synth_frame(cfg, index=3)
    np.testing.assert_array_equal(f.T_world_camera, f.poses[3])
    # The drive's pose and the exact render, composed independently.
    traj = S.simulate_trajectory(cfg)
    T = traj.T_world_base[3] @ S.synth_T_base_camera(cfg.camera_height, cfg.camera_forward,
                                                     cfg.camera_pitch_deg)
    np.testing.assert_array_equal(f.T_world_camera, T)
    rgb, depth = S.render_view(S.world_for(cfg, traj), f.K, T, W, H)
    np.testing.assert_array_equal(f.rgb, rgb)
    np.testing.assert_array_equal(f.depth, depth)
    assert not np.array_equal(f.poses[0], f.poses[3])  # the robot moved


def test_deterministic_by_seed_and_seeds_differ():
    a, b = S.synth_frame(_cfg(seed=5), dropouts=10), S.synth_frame(_cfg(seed=5), dropouts=10)
    for name in ("rgb", "depth", "K", "T_world_camera", "poses"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    c = S.synth_frame(_cfg(seed=6), dropouts=10)
    assert not np.array_equal(a.rgb, c.rgb)
    assert not np.array_equal(a.depth, c.depth)


def test_dropouts_only_zero_depth():
    clean = S.synth_frame(_cfg(seed=2))
    holes = S.synth_frame(_cfg(seed=2), dropouts=8)
    np.testing.assert_array_equal(holes.rgb, clean.rgb)
    changed = holes.depth != clean.depth
    assert changed.any()
    assert np.all(holes.depth[changed] == 0)
    # Each rectangle is 1/40 of a side, at least 1 px: at most 8 such pixels here.
    bh, bw = max(1, H // 40), max(1, W // 40)
    assert changed.sum() <= 8 * bh * bw


@pytest.mark.parametrize("kw, match", [({"index": 1}, "index"), ({"index": -1}, "index"),
                                       ({"dropouts": -1}, "dropouts")])
def test_out_of_range_is_refused(kw, match):
    with pytest.raises(ConfigError, match=match):
        S.synth_frame(_cfg(), **kw)

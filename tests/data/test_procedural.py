"""Procedural room drives (jaxcomp.data.procedural): exact depth, occlusion, determinism,
a valid sequence, bad settings refused."""

from __future__ import annotations

import numpy as np
import pytest

from jaxcomp.data import load_sequence
from jaxcomp.data import procedural as pr
from jaxcomp.errors import ConfigError, SequenceError


def _view(cfg, objects):
    rng = np.random.default_rng(cfg.seed)
    K = pr.room_intrinsics(cfg, rng)
    pos, yaw, pitch = pr._trajectory(cfg, rng)
    scene = pr._scene(cfg, rng, pos)
    scene.boxes, scene.spheres = objects
    T = pr._pose(pos[0], yaw[0], pitch[0])
    return K, T, scene


def test_an_empty_rooms_depth_is_the_analytic_distance_to_its_walls():
    cfg = pr.RoomConfig(width=40, height=30, n_frames=2, seed=4, edge_dropout=0.0,
                        depth_range=(0.0, 60.0))
    K, T, scene = _view(cfg, ([], []))
    _, depth = pr.render_room(scene, K, T, 40, 30, cfg, np.random.default_rng(0))
    # Brute force: march each pixel's ray through the room's box in small steps.
    v, u = np.mgrid[0:30, 0:40]
    cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    d = cam @ T[:3, :3].T
    ts = np.arange(0.0, 30.0, 1e-3)
    for y, x in [(0, 0), (15, 20), (29, 39), (29, 0), (5, 33)]:
        p = T[:3, 3] + ts[:, None] * d[y, x]
        inside = np.all((p >= pr._ROOM[0]) & (p <= pr._ROOM[1]), axis=1)
        t_exit = ts[np.argmin(inside)]
        assert depth[y, x] == pytest.approx(t_exit, abs=2e-3), (y, x)


def test_a_box_occludes_the_wall_behind_it_and_a_sphere_has_its_depth():
    cfg = pr.RoomConfig(width=41, height=31, n_frames=2, seed=1, edge_dropout=0.0,
                        depth_range=(0.0, 60.0))
    K, T, scene = _view(cfg, ([], []))
    ahead = T[:3, 3] + 2.0 * T[:3, 2]  # 2 m along the optical axis
    tex = scene.room[0]
    scene.boxes = [(ahead - 0.2 + np.array([0, 0, 0]), ahead + 0.2, tex)]
    _, depth = pr.render_room(scene, K, T, 41, 31, cfg, np.random.default_rng(0))
    # The centre pixel's ray is the optical axis: it meets the box's near face.
    centre = depth[15, 20]
    assert 1.6 < centre < 2.0
    scene.boxes, scene.spheres = [], [(ahead, 0.5, tex)]
    _, depth = pr.render_room(scene, K, T, 41, 31, cfg, np.random.default_rng(0))
    assert depth[15, 20] == pytest.approx(1.5, abs=1e-6)


def test_a_drive_is_a_valid_sequence_and_reproducible(tmp_path):
    cfg = pr.RoomConfig(width=48, height=32, n_frames=3, seed=7, objects=(3, 5))
    a = pr.generate_room(cfg, tmp_path / "a", progress=False)
    b = pr.generate_room(cfg, tmp_path / "b", progress=False)
    sa, sb = load_sequence(a), load_sequence(b)
    assert len(sa) == 3 and sa.meta.width == 48
    for i in range(3):
        np.testing.assert_array_equal(sa.rgb(i), sb.rgb(i))
        np.testing.assert_array_equal(sa.depth(i), sb.depth(i))
    assert np.mean(sa.depth(0) > 0) > 0.5
    assert sa.meta.source["generator"] == "jaxcomp.data.procedural"
    # The camera moves between frames: a drive has parallax to disocclude.
    assert np.linalg.norm(sa.poses[2][:3, 3] - sa.poses[0][:3, 3]) > 1e-3


@pytest.mark.parametrize("kw, match", [({"width": 4}, "width"), ({"objects": (5, 2)}, "objects"),
                                       ({"edge_dropout": 2.0}, "edge_dropout")])
def test_bad_settings_are_refused_in_one_line(kw, match):
    with pytest.raises((ConfigError, SequenceError), match=match):
        pr.RoomConfig(**kw)


def test_a_script_can_tell_a_drive_made_with_its_settings(tmp_path):
    from jaxcomp.data.synth import generated_with

    cfg = pr.RoomConfig(width=32, height=24, n_frames=2, seed=5, objects=(1, 2))
    path = pr.generate_room(cfg, tmp_path / "r", progress=False)
    assert generated_with(path, cfg)
    assert not generated_with(path, pr.RoomConfig(width=32, height=24, n_frames=2, seed=6,
                                                  objects=(1, 2)))
    assert not generated_with(tmp_path / "missing", cfg)

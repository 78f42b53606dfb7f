"""The live runtime with ``attitude="ground"`` (issue 22): the ground memory kept across frames,
fused from every arriving frame (the skipped and overtaken ones included), read by every
display tick; and the runtime options that set it, refused in one line where they cannot run.

One 64x36 uneven synthetic drive (24 frames at 10 Hz, with a robot block), written once; each
jitted stage compiles once for the module.
"""

from __future__ import annotations

import json
import shutil
import threading

import numpy as np
import pytest

from jaxcomp import camera, pipeline
from jaxcomp.cli import main
from jaxcomp.data import synth
from jaxcomp.data.poses import interpolate_poses
from jaxcomp.data.sequence import load_sequence
from jaxcomp.errors import ConfigError
from jaxcomp.graph import GraphSpec, build
from jaxcomp.runtime import Runtime, RuntimeConfig, SequenceSource, decode_depth

W, H, N, RATE = 64, 36, 24, 10.0
DELAY = 0.3  # s, the link's: long enough a horizon for the ground ahead to matter


@pytest.fixture(scope="module")
def uneven(tmp_path_factory):
    """An early-stage drive on uneven ground (its sequence.json has a robot block)."""
    seq = tmp_path_factory.mktemp("ground") / "seq"
    synth.generate_sequence(synth.SynthConfig(stage="early", width=W, height=H, n_frames=N,
                                              rate_hz=RATE, seed=5, surface="uneven",
                                              relief_m=0.05), seq, progress=False)
    return seq


def _runtime(seq, attitude: str, sync: bool = True):
    src = SequenceSource(seq)
    graph = build(GraphSpec(inpaint="none", attitude=attitude), H, W, src.meta)
    rt = Runtime(src.camera, graph.config, graph.params,
                 RuntimeConfig(command_window=32, sync=sync), robot=graph.robot)
    for t, (v, w) in zip(*src.commands, strict=True):
        rt.on_command(t, v, w)
    return rt, list(src.frames()), graph


def _compiles() -> tuple[int, int, int]:
    return (pipeline.prepare_frame._cache_size(), pipeline.fuse_ground._cache_size(),
            pipeline.display_frame._cache_size())


def _wait_for(rt, index: int) -> None:
    for _ in range(3000):
        got = rt.receiver.newest(wait=False)
        if got is not None and got.index == index:
            return
        threading.Event().wait(0.01)
    raise AssertionError(f"frame {index} never prepared")


@pytest.mark.slow  # ~30 s on a loaded 2-core machine: it compiles the ground stages
def test_every_arriving_frame_is_fused_dropped_and_overtaken_ones_included(uneven):
    rt, frames, graph = _runtime(uneven, "ground", sync=False)
    gate, busy = threading.Event(), threading.Event()
    prepare = rt.receiver._prepare

    def slow(frame, arrival):
        if frame.index == 2:
            busy.set()
            gate.wait(30)
        return prepare(frame, arrival)

    rt.receiver._prepare = slow
    try:
        rt.warmup(frames[0])
        assert rt.ground_memory is None and rt.ground_updates == 0  # warm-up fuses nothing
        before = _compiles()
        rt.on_frame(frames[0], 0.3)
        _wait_for(rt, 0)
        rt.on_frame(frames[2], 0.5)
        assert busy.wait(30)  # frame 2 is being prepared: 3 and 4 wait behind 5
        for i in (3, 4, 5):
            rt.on_frame(frames[i], 0.3 + frames[i].stamp)
        gate.set()
        _wait_for(rt, 5)
        rt.on_frame(frames[1], 0.9)  # overtaken on the link: 5 is shown already
        rt.receiver.newest(wait=True)
        tick = rt.tick(1.0)
        assert tick.source_index == 5
        assert _compiles() == before  # fixed shapes: nothing compiled again
    finally:
        gate.set()
        rt.close()
    status = {r["index"]: r["status"] for r in rt.receiver.records}
    assert status == {0: "prepared", 2: "prepared", 3: "dropped", 4: "dropped", 5: "prepared",
                      1: "overtaken"}
    assert all(r["ground"] == "fused" for r in rt.receiver.records)
    assert all(r["ground_ms"] > 0 for r in rt.receiver.records if r["status"] != "prepared")
    assert rt.ground_updates == 6
    # The same memory, fused by hand in the order the frames were taken, each by its own
    # recorded pose, on a clock that starts at the first frame's stamp.
    cfg, K = graph.config, np.asarray(rt.camera.K, np.float32)
    seq_frames = {f.index: f for f in frames}
    t0 = seq_frames[0].stamp
    mem = pipeline.init_ground(cfg, seq_frames[0].T_world_camera)
    only_prepared = mem
    for i in (0, 2, 3, 4, 5, 1):
        f = seq_frames[i]
        T = np.asarray(f.T_world_camera, np.float32)
        depth = decode_depth(f.depth)
        t = np.float32(f.stamp - t0)
        mem = pipeline.fuse_ground(cfg, mem, depth, K, T, t)
        if i in (0, 2, 5):
            only_prepared = pipeline.fuse_ground(cfg, only_prepared, depth, K, T, t)
    got = rt.ground_memory
    np.testing.assert_array_equal(np.asarray(got.origin), np.asarray(mem.origin))
    for name in ("height", "weight", "last_seen", "time"):
        np.testing.assert_allclose(np.asarray(getattr(got, name)),
                                   np.asarray(getattr(mem, name)), atol=1e-4, err_msg=name)
    # The skipped frames added evidence that the prepared ones alone do not hold.
    assert float(np.asarray(got.weight).sum()) > float(np.asarray(only_prepared.weight).sum())


def _drive(rt, frames, ticks):
    """Hands each frame over at stamp + DELAY and ticks at ``ticks`` (simulated clock)."""
    out, k = [], 0
    rt.warmup(frames[0])
    for t in ticks:
        while k < len(frames) and frames[k].stamp + DELAY <= t + 1e-9:
            rt.on_frame(frames[k], frames[k].stamp + DELAY)
            k += 1
        out.append(rt.tick(float(t)))
    rt.close()
    return out


@pytest.mark.slow  # ~25 s alone (the compilations the test above shares)
def test_the_display_places_the_robot_on_the_memory(uneven):
    seq = load_sequence(uneven)
    ts = np.asarray(seq.timestamps)
    ticks = np.arange(ts[0] + DELAY, ts[-1], 1 / 30)
    rt, frames, _ = _runtime(uneven, "ground")
    shown = _drive(rt, frames, ticks)
    assert rt.ground_updates == len(rt.receiver.records) > N // 2
    assert all(r.get("ground") == "fused" for r in rt.receiver.records)
    inv_bc = np.linalg.inv(seq.meta.T_base_camera)

    def state(T):  # (x, y, theta, z, roll, pitch) of the base under a camera pose
        return np.asarray(camera.planar_from_pose(np.asarray(T @ inv_bc, np.float32)),
                          np.float64)

    got = np.stack([state(d.T_world_camera) for d in shown])
    # Without odometry messages the rollout starts from the shown frame's own pose: "hold"
    # keeps its z, roll and pitch (the display stage with attitude="hold" is
    # tests/runtime/test_runtime.py's).
    hold = np.stack([state(frames[d.source_index].T_world_camera)[3:] for d in shown])
    truth = np.stack([state(T) for T in interpolate_poses(ts, np.asarray(seq.poses), ticks)])
    assert np.isfinite(got).all() and all(np.isfinite(d.image).all() for d in shown)
    np.testing.assert_allclose(got[:, :2], truth[:, :2], atol=0.05)  # the planar rollout
    assert np.abs(got[:, 3:] - hold).max() > 1e-3  # the ground moved the attitude
    # ... towards the recorded one: 300-400 ms ahead, the ground under the future wheels was
    # seen by the frames received before (z, roll, pitch RMS [m, rad]).
    rms_ground = np.sqrt(np.mean((got[:, 3:] - truth[:, 3:]) ** 2, 0))
    rms_hold = np.sqrt(np.mean((hold - truth[:, 3:]) ** 2, 0))
    assert (rms_ground < rms_hold).all(), (rms_ground, rms_hold)


@pytest.mark.slow  # compiles the stages for replay's command window
def test_replay_with_attitude_ground(uneven, tmp_path):
    from jaxcomp.apps.replay import ReplayConfig, replay, summary_table

    stats = replay(ReplayConfig(graph=GraphSpec(attitude="ground", inpaint="none"),
                                delay_ms=DELAY * 1e3, skip=1, bag=False, videos=False,
                                score=False), uneven, tmp_path / "o", progress=False)
    g = stats["graph"]
    assert g["attitude"] == "ground"
    assert g["robot"] == {"wheelbase_m": 0.29, "track_m": 0.26, "from": "sequence.json"}
    frames = stats["per_frame"]
    assert frames and all(f["ground"] == "fused" for f in frames)
    assert stats["ground"]["updates"] == stats["ground"]["frames_fused"] == len(frames)
    assert "attitude ground" in summary_table(stats)
    rows = [r for r in stats["per_tick"] if r["source_index"] is not None]
    assert rows and all(r["holes"] is not None for r in rows)


# ---------------------------------------------------------------------------- refused inputs
def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    return err


def test_recorded_and_ground_without_a_robot_are_refused_in_one_line(uneven, tmp_path, capsys):
    src = SequenceSource(uneven)
    params = pipeline.default_params()
    with pytest.raises(ConfigError, match="'recorded' is the offline evaluation's oracle"):
        Runtime(src.camera, pipeline.PipelineConfig(H, W, attitude="recorded"), params)
    with pytest.raises(ConfigError, match="attitude 'ground' needs the robot's wheel geometry"):
        Runtime(src.camera, pipeline.PipelineConfig(H, W, attitude="ground"), params)
    out = tmp_path / "o"
    for cmd in (["replay", str(uneven)], ["demo"], ["ros", "--preset", "terrasentia"]):
        with pytest.raises(SystemExit) as e:
            main([*cmd, "--attitude", "recorded", "--out", str(out)])
        err = _one_line(capsys)
        assert e.value.code == 2 and "recorded is the offline evaluation's oracle" in err, err
    # A sequence without a robot block, and no --wheelbase/--track.
    bare = tmp_path / "bare"
    shutil.copytree(uneven, bare)
    meta = json.loads((bare / "sequence.json").read_text())
    meta.pop("robot")
    (bare / "sequence.json").write_text(json.dumps(meta))
    assert main(["replay", str(bare), "--attitude", "ground", "--out", str(out)]) == 2
    err = _one_line(capsys)
    assert "--attitude ground needs the robot's wheel geometry" in err, err
    assert "--wheelbase M --track M" in err
    assert main(["ros", "--preset", "terrasentia", "--attitude", "ground"]) == 2
    assert "give --wheelbase M --track M" in _one_line(capsys)
    for argv, word in (
            (["--attitude", "ground", "--wheelbase", "0.3"], "give --wheelbase and --track"),
            (["--ground-cell", "0.05"], "--ground-cell: the robot's placement on the ground"),
            (["--attitude", "rate", "--attitude-tau", "1"], "--attitude-tau is the time"),
            (["--attitude", "ground", "--ground-extent", "4", "--ground-cell", "0.3"],
             "--ground-extent / --ground-cell must be a whole number of cells")):
        assert main(["replay", str(uneven), *argv, "--out", str(out)]) == 2, argv
        err = _one_line(capsys)
        assert word in err, (argv, err)
    with pytest.raises(SystemExit) as e:
        main(["replay", str(uneven), "--ground-cell", "0", "--out", str(out)])
    assert e.value.code == 2 and "--ground-cell: must be" in _one_line(capsys)
    assert not out.exists()

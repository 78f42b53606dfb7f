"""``jaxcomp demo``: the display schedule, command knowledge, the plan, and a tiny end-to-end run.

The end-to-end run is 1 s of display at 96x64 (30 ticks). 5-scale MS-SSIM needs a short side
>= 161 px, so at this size demo.json reports it as null (with a note); PSNR and SSIM are
compared instead.
"""

from __future__ import annotations

import dataclasses
import json
import math

import cv2
import numpy as np
import pytest

from jaxcomp import camera, pipeline
from jaxcomp.cli import main
from jaxcomp.data import network
from jaxcomp.data.sequence import load_sequence
from jaxcomp.demo import DemoConfig, plan_display

W, H = 96, 64


def test_schedule_skip_and_delay():
    t = np.arange(40) / 30.0
    s = plan_display(t, network.NetworkConfig(delay_ms=250.0, skip=5))
    # Frame 0 arrives at 0.25 s, first shown at tick 8 (0.267 s); one frame in 6 is sent.
    assert s.ticks[0] == 8 and np.array_equal(s.ticks, np.arange(8, 40))
    assert np.all(s.shown % 6 == 0)
    np.testing.assert_allclose(s.horizon, t[s.ticks] - t[s.shown])
    assert s.horizon.min() == pytest.approx(8 / 30) and s.horizon.max() == pytest.approx(13 / 30)
    assert [g[0] for g in s.groups] == [0, 6, 12, 18, 24, 30] and s.max_group == 6
    assert np.array_equal(np.concatenate([g[1] for g in s.groups]), np.arange(len(s.ticks)))


def test_schedule_arrival_at_a_tick_is_shown_then():
    # 200 ms = 6 ticks exactly: frame 0 is shown at tick 6 with a 200 ms horizon.
    t = np.arange(20) / 30.0
    s = plan_display(t, network.NetworkConfig(delay_ms=200.0, skip=2))
    assert s.ticks[0] == 6 and s.shown[0] == 0
    assert s.horizon[0] == pytest.approx(0.2, abs=1e-12)
    with pytest.raises(ValueError, match="no frame arrives"):
        plan_display(t[:3], network.NetworkConfig(delay_ms=500.0))


@pytest.mark.parametrize("argv, word", [
    (["--size", "20x20"], "--size: width must be an integer in [32, 4096], got 20"),
    (["--skip", "-1"], "--skip: must be an integer >= 0, got -1"),
    (["--seconds", "nan"], "--seconds: must be a finite number in (0, 3600], got nan"),
    (["--gamma", "0"], "--gamma: must be a finite number > 0, got 0"),
    (["--mu", "x"], "--mu: must be a finite number > 0, got 'x'"),
    (["--odom-delay-ms", "-1"], "--odom-delay-ms: must be a finite number in [0, 60000], got -1"),
])
def test_bad_arguments_are_one_line_usage_errors(argv, word, capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        main(["demo", *argv, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and word in err, err
    assert not (tmp_path / "o").exists()
    with pytest.raises(ValueError, match="gamma must be a finite number > 0"):
        DemoConfig(gamma=0.0)


def test_schedule_with_an_odometry_stream():
    t = np.arange(40) / 30.0
    net = network.NetworkConfig(delay_ms=250.0, skip=5, odom_delay_ms=0.0)
    s = plan_display(t, net, odometry=True)
    base = plan_display(t, net)
    # Same images and horizons; the rollout starts from each tick's own odometry (no delay),
    # so every tick is its own group.
    assert np.array_equal(s.ticks, base.ticks) and np.array_equal(s.shown, base.shown)
    assert np.array_equal(s.odom, s.ticks) and s.max_group == 1
    assert [g[0] for g in s.groups] == s.shown.tolist()
    assert np.array_equal(base.odom, base.shown)
    # 100 ms: three frames of 30 Hz behind each tick, never older than the shown image (its
    # pose travels with it).
    s = plan_display(t, dataclasses.replace(net, odom_delay_ms=100.0), odometry=True)
    assert np.array_equal(s.odom, np.maximum(s.ticks - 3, s.shown))
    assert np.all(s.odom >= s.shown)


def test_dynamics_file_is_checked_before_work(tmp_path, capsys, monkeypatch):
    from jaxcomp.data import synth

    monkeypatch.setattr(synth, "generate_sequence", lambda *a, **k: pytest.fail("worked"))
    assert main(["demo", "--dynamics", "d.json", "--mu", "0.9", "--out",
                 str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--dynamics excludes --mu and --eta" in err
    bad = tmp_path / "dynamics.json"
    bad.write_text('{"format": "something-else"}')
    assert main(["demo", "--dynamics", str(bad), "--out", str(tmp_path / "o"),
                 "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a jaxcomp-dynamics/1 file" in err


def test_bad_output_is_refused_before_work(tmp_path, capsys, monkeypatch):
    from jaxcomp.data import synth

    monkeypatch.setattr(synth, "generate_sequence", lambda *a, **k: pytest.fail("worked"))
    (tmp_path / "file").write_text("x")
    assert main(["demo", "--out", str(tmp_path / "file"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "existing file (expected a folder)" in err
    assert (tmp_path / "file").read_text() == "x"


def test_interrupt_leaves_a_valid_incomplete_stream(tmp_path, capsys, monkeypatch):
    # Ctrl-C half way: exit 130, the video valid up to the last frame, demo.json incomplete.
    import jaxcomp.demo as demo_mod

    real, calls = demo_mod.compose_panels, []

    def compose(*a):
        calls.append(1)
        if len(calls) == 9:
            raise KeyboardInterrupt
        return real(*a)

    monkeypatch.setattr(demo_mod, "compose_panels", compose)
    out = tmp_path / "o"
    rc = main(["demo", "--seconds", "1", "--size", f"{W}x{H}", "--out", str(out),
               "--no-progress"])
    assert rc == 130
    res = json.loads((out / "demo.json").read_text())
    assert res["complete"] is False and res["stream"]["ticks_done"] == 8
    assert len(res["per_tick"]) == 8 and res["provenance"]["command"]
    cap = cv2.VideoCapture(str(out / "demo.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 8
    assert sorted(p.name for p in out.iterdir()) == ["demo.json", "demo.mp4", "demo_grid.png"]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    rc = main(["demo", "--seconds", "1", "--size", f"{W}x{H}", "--out", str(out),
               "--no-progress", "--keep-sequence"])  # fmt: skip
    assert rc == 0
    return out


def _finite_numbers(x):
    if isinstance(x, dict):
        for v in x.values():
            yield from _finite_numbers(v)
    elif isinstance(x, list):
        for v in x:
            yield from _finite_numbers(v)
    elif isinstance(x, int | float) and not isinstance(x, bool):
        yield x


def test_tiny_run_outputs(tiny_run, capsys):
    out = tiny_run
    for name in ("demo.mp4", "demo_grid.png", "demo.json"):
        assert (out / name).is_file(), name
    assert not list(out.glob(".*partial*")), "temporary files left behind"
    res = json.loads((out / "demo.json").read_text())
    assert res["complete"] is True and res["stream"]["ticks_done"] == res["stream"]["ticks"]
    assert all(math.isfinite(v) for v in _finite_numbers(res))
    s, st, m = res["settings"], res["stream"], res["metrics"]
    assert (s["width"], s["height"], s["delay_ms"], s["skip"]) == (W, H, 250.0, 5)
    assert st["ticks"] == 30 and len(res["per_tick"]) == 30
    assert st["future_frames_per_call"] == 6
    for name in ("received", "compensated"):
        assert m[name]["ms_ssim"] is None  # below 161 px
        assert m[name]["psnr"] > 5 and 0 < m[name]["ssim"] < 1
    assert "MS-SSIM is null" in res["metrics_note"]
    # The point of the project: the prediction beats showing the stale frame.
    assert m["compensated"]["psnr"] > m["received"]["psnr"] + 0.5
    assert m["compensated"]["ssim"] > m["received"]["ssim"]
    assert res["timing"]["compile_s"] > 0 and res["timing"]["frame_ms"] > 0
    # Without --dynamics, --odom-delay-ms and --adapt, demo.json keeps its layout.
    assert not {"dynamics", "adapt"} & set(res) and "odometry" not in st
    assert not {"dynamics", "odom_delay_ms", "adapt", "inpaint"} & set(s) and s["gamma"] is None
    # The default filler: the shipped network when the package has one, else push-pull.
    from jaxcomp.fillers import shipped_inpainter_path

    shipped = shipped_inpainter_path() is not None
    assert s["hole_fill"]["source"] == ("shipped" if shipped else "push-pull")
    assert not {"mu", "eta", "odom_frame"} & set(res["per_tick"][0])
    assert not (out / "adapt.png").exists()

    cap = cv2.VideoCapture(str(out / "demo.mp4"))
    assert cap.isOpened()
    n = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        assert frame.shape == (H + 12, 3 * W, 3)
        n += 1
    cap.release()
    assert n == st["ticks"]
    grid = cv2.imread(str(out / "demo_grid.png"))
    assert grid.shape == (4 * (H + 12), 3 * W, 3)


def test_plan_with_true_gains_reaches_the_true_pose(tiny_run):
    # Rolling out the sequence's commands with the world's own mu, eta from a received frame
    # lands on the true base position and heading of later frames (terrain motion aside).
    seq = load_sequence(tiny_run / "sequence")
    src = seq.meta.source
    j, later = 6, np.array([8, 11, 14])
    rel = seq.timestamps[later] - seq.timestamps[j]
    plan = pipeline.plan_from_sequence(seq, j, rel)
    cfg = pipeline.PipelineConfig(height=H, width=W)
    truth = pipeline.default_params(mu=src["mu"], eta=src["eta"])
    poses = np.asarray(pipeline.target_poses(truth, cfg, plan))
    T_cb = np.linalg.inv(seq.meta.T_base_camera)
    pred = np.asarray(camera.planar_from_pose(poses @ T_cb))
    true = np.asarray(camera.planar_from_pose(seq.poses[later] @ T_cb))
    np.testing.assert_allclose(pred[:, :3], true[:, :3], atol=2e-3)
    # With the predictor's default mu = eta = 1 the same rollout overshoots (model error).
    poses1 = np.asarray(pipeline.target_poses(pipeline.default_params(), cfg, plan))
    err1 = np.abs(np.asarray(camera.planar_from_pose(poses1 @ T_cb))[-1, 0] - true[-1, 0])
    assert err1 > 5e-3


def test_dynamics_odometry_and_adapt(tiny_run, tmp_path, capsys):
    # One run with all three options: the file's gains start the adapter, odometry without
    # delay starts every rollout at the tick's own pose, and each new frame updates the gains.
    from jaxcomp.dynamics import Dynamics, GroupDynamics, write_dynamics

    dyn = tmp_path / "dynamics.json"
    write_dynamics(dyn, Dynamics({"default": GroupDynamics(0.95, 0.85, 2e-5),
                                  "late": GroupDynamics(1.3, 1.3)}, "stage"))
    out = tmp_path / "o"
    rc = main(["demo", "--seconds", "1", "--size", f"{W}x{H}", "--out", str(out),
               "--no-progress", "--dynamics", str(dyn), "--odom-delay-ms", "0", "--adapt"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "group default: mu 0.95, eta 0.85, gamma 2e-05 (gamma dynamics)" in text
    assert "adapt: mu 0.950 -> " in text and "adapt.png" in text
    res = json.loads((out / "demo.json").read_text())
    assert res["complete"] is True
    d = res["dynamics"]
    assert (d["group"], d["mu"], d["eta"], d["gamma"], d["gamma_from"]) == (
        "default", 0.95, 0.85, 2e-5, "dynamics")
    s = res["settings"]
    assert s["dynamics"] == str(dyn) and s["gamma"] is None and s["odom_delay_ms"] == 0.0
    assert s["adapt"] is True
    ticks = res["per_tick"]
    assert all(r["odom_frame"] >= r["frame_shown"] for r in ticks)
    assert res["stream"]["odometry"]["lead_ms"]["min"] > 0
    assert res["stream"]["future_frames_per_call"] == 1
    # From the tick's own odometry the rollout is exact: far better than from the image's.
    base = json.loads((tiny_run / "demo.json").read_text())["metrics"]["compensated"]["psnr"]
    assert res["metrics"]["compensated"]["psnr"] > base + 1.0
    a = res["adapt"]
    assert a["start"] == {"mu": 0.95, "eta": 0.85} and a["truth"] == {"mu": 0.9, "eta": 0.8}
    assert a["updates"] == res["stream"]["received_frames_shown"] - 1 == 4
    assert pytest.approx(ticks[0]["mu"], rel=1e-6) == 0.95
    # The gains change exactly at the ticks that show a new frame.
    for prev, row in zip(ticks, ticks[1:], strict=False):
        if row["frame_shown"] == prev["frame_shown"]:
            assert (row["mu"], row["eta"]) == (prev["mu"], prev["eta"])
    assert [u["mu"] for u in a["per_update"]] == [
        r["mu"] for prev, r in zip(ticks, ticks[1:], strict=False)
        if r["frame_shown"] != prev["frame_shown"]]
    assert a["final"]["mu"] != 0.95 and "converged_time_s" in a
    assert a["update_ms_median"] > 0 and a["rejected"] == 0
    img = cv2.imread(str(out / "adapt.png"))
    assert img is not None and img.shape[0] > 100
    assert res["files"]["adapt_plot"] == "adapt.png"

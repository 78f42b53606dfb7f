"""``jaxcomp demo``: a synthetic drive written as a bag and replayed through the live runtime.

Every run is 1 s of display at 64x36 (30 ticks at 30 Hz), the size of the runtime's tests, so
that the runtime's two jitted stages compile once for the module. 5-scale MS-SSIM needs a short
side >= 161 px, so at this size demo.json reports it as null; the scoring helper is checked at
161 px on its own.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import re

import cv2
import numpy as np
import pytest

from jaxcomp import camera, metrics, pipeline
from jaxcomp.apps.demo import MS_SSIM_MIN_SIDE, DemoConfig, score_frames
from jaxcomp.cli import main
from jaxcomp.data.sequence import load_sequence
from jaxcomp.graph import GraphSpec

W, H = 64, 36
TINY = ["--seconds", "1", "--size", f"{W}x{H}", "--no-progress"]
STRIP = 12  # the label strip above the side-by-side panels at this width


def _video_frames(path, shape=None) -> int:
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened(), path
    n = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        if shape is not None:
            assert frame.shape == shape
        n += 1
    cap.release()
    return n


def _finite_numbers(x):
    if isinstance(x, dict):
        for v in x.values():
            yield from _finite_numbers(v)
    elif isinstance(x, list):
        for v in x:
            yield from _finite_numbers(v)
    elif isinstance(x, int | float) and not isinstance(x, bool):
        yield x


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """The default demo at 64x36 for 1 s, its sequence and bag kept; (out, stdout)."""
    out = tmp_path_factory.mktemp("demo")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["demo", *TINY, "--out", str(out), "--keep-sequence"])
    assert rc == 0
    return out, buf.getvalue()


# ------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("argv, word", [
    (["--size", "20x20"], "--size: width must be an integer in [32, 4096], got 20"),
    (["--skip", "-1"], "--skip: must be an integer >= 0, got -1"),
    (["--seconds", "nan"], "--seconds: must be a finite number in (0, 3600], got nan"),
    (["--gamma", "0"], "--gamma: must be a finite number in (0, 100], got 0"),
    (["--mu", "x"], "--mu: must be a finite number in (0, 10], got 'x'"),
    (["--delay-ms", "-5"], "--delay-ms: must be a finite number in [0, 60000], got -5"),
    (["--jitter-ms", "inf"], "--jitter-ms: must be a finite number in [0, 60000], got inf"),
    (["--odom-delay-ms", "-1"], "--odom-delay-ms: must be a finite number in [0, 60000], got -1"),
    (["--stage", "autumn"], "--stage: invalid choice: 'autumn'"),
])
def test_bad_arguments_are_one_line_usage_errors(argv, word, capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        main(["demo", *argv, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and word in err, err
    assert not (tmp_path / "o").exists()
    with pytest.raises(ValueError, match="gamma must be a finite number in"):
        DemoConfig(graph=GraphSpec(gamma=0.0))


@pytest.mark.parametrize("argv, word, rc", [
    (["--dynamics", "d.json", "--mu", "0.9"], "--dynamics excludes --mu and --eta", 2),
    (["--inpaint", "no/such/ckpt"], "--inpaint no/such/ckpt: no such checkpoint directory", 1),
    (["--depth", "net"], "depth 'net' has random weights", 1),
    (["--depth", "no/such/depth"], "--depth checkpoint not found", 1),
])
def test_bad_inputs_are_refused_before_work(argv, word, rc, tmp_path, capsys, monkeypatch):
    from jaxcomp.data import synth

    monkeypatch.setattr(synth, "generate_sequence", lambda *a, **k: pytest.fail("worked"))
    assert main(["demo", *argv, "--out", str(tmp_path / "o"), "--no-progress"]) == rc
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and word in err, err
    assert not (tmp_path / "o").exists()


def test_a_checkpoint_of_another_kind_as_depth_is_refused_before_work(tmp_path, capsys,
                                                                     monkeypatch):
    from jaxcomp.checkpoint import save_checkpoint
    from jaxcomp.data import synth

    ckpt = save_checkpoint(tmp_path / "inpaint", {"x": np.zeros(2, np.float32)},
                           {"kind": "inpaint"})
    monkeypatch.setattr(synth, "generate_sequence", lambda *a, **k: pytest.fail("rendered"))
    assert main(["demo", "--depth", str(ckpt), "--out", str(tmp_path / "o"),
                 "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "a 'inpaint' checkpoint, not a depth model" in err, err
    assert not (tmp_path / "o").exists()


def test_a_link_that_delivers_nothing_is_refused_before_work(tmp_path, capsys, monkeypatch):
    import jaxcomp.apps.demo as demo_mod
    from jaxcomp.data import synth

    real = demo_mod.emulated_schedule

    def lost(ts, net):  # every frame lost on the way
        s = real(ts, net)
        s.frame_arrival[:] = np.inf
        return s

    monkeypatch.setattr(demo_mod, "emulated_schedule", lost)
    monkeypatch.setattr(synth, "generate_sequence", lambda *a, **k: pytest.fail("worked"))
    assert main(["demo", "--out", str(tmp_path / "o"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "demo: no frame arrives within" in err, err
    assert not (tmp_path / "o").exists()


def test_bad_dynamics_and_output_are_refused_before_work(tmp_path, capsys, monkeypatch):
    from jaxcomp.data import synth

    monkeypatch.setattr(synth, "generate_sequence", lambda *a, **k: pytest.fail("worked"))
    bad = tmp_path / "dynamics.json"
    bad.write_text('{"format": "something-else"}')
    assert main(["demo", "--dynamics", str(bad), "--out", str(tmp_path / "o"),
                 "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a jaxcomp-dynamics/1 file" in err
    (tmp_path / "file").write_text("x")
    assert main(["demo", "--out", str(tmp_path / "file"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "existing file (expected a folder)" in err
    assert (tmp_path / "file").read_text() == "x"


# ------------------------------------------------------------------------------ the run
@pytest.mark.slow
def test_tiny_run_outputs(tiny_run):
    out, text = tiny_run
    names = {p.name for p in out.iterdir()}
    assert names == {"compensated.mp4", "side_by_side.mp4", "stats.json", "demo_grid.png",
                     "demo.json", "sequence", "demo-middle-s7.bag"}, names
    assert not list(out.glob(".*")), "temporary files left behind"
    res = json.loads((out / "demo.json").read_text())
    assert res["complete"] is True and res["interrupted"] is False
    assert all(math.isfinite(v) for v in _finite_numbers(res))
    s, st, m, g = res["settings"], res["stream"], res["metrics"], res["graph"]
    assert (s["width"], s["height"], s["delay_ms"], s["skip"], s["display_hz"]) == (
        W, H, 250.0, 5, 30.0)
    assert (s["mu"], s["eta"], s["true_mu"], s["true_eta"]) == (1.0, 1.0, 0.9, 0.8)
    # 30 ticks from the first arrival (frame 0 at 250 ms, shown from tick 8 at 267 ms on), all
    # showing a frame and scored against their own ground-truth frame.
    assert st["ticks"] == st["ticks_done"] == st["ticks_scored"] == len(res["per_tick"]) == 30
    assert st["first_tick_time_s"] == pytest.approx(8 / 30)
    rows = res["per_tick"]
    assert [r["gt_frame"] for r in rows] == list(range(8, 38))
    assert all(r["frame_shown"] % 6 == 0 for r in rows) and st["received_frames_shown"] == 5
    assert st["horizon_ms"]["min"] == pytest.approx(8 / 30 * 1e3)
    assert st["odometry"]["delay_ms"] == 250.0 and st["future_frames_per_call"] == 1
    # The graph it says it used: sensor depth, the default filler (push-pull), mu = eta = 1.
    assert g["depth"]["source"] == "sensor" and (g["mu"], g["eta"]) == (1.0, 1.0)
    assert g["hole_fill"]["source"] == s["hole_fill"]["source"] == "push-pull"
    assert not {"dynamics", "odom_delay_ms", "adapt", "inpaint"} & set(s) and s["gamma"] is None
    assert not {"dynamics", "adapt"} & set(res) and not (out / "adapt.png").exists()
    # The table: ours, last and cs, PSNR and SSIM; MS-SSIM null below 161 px.
    for name in ("received", "compensated", "cs"):
        assert m[name]["ms_ssim"] is None
        assert m[name]["psnr"] > 5 and 0 < m[name]["ssim"] < 1
    assert "MS-SSIM is null" in res["metrics_note"]
    # The point of the project: the prediction beats showing the stale frame.
    assert m["compensated"]["psnr"] > m["received"]["psnr"] + 0.5
    assert m["compensated"]["ssim"] > m["received"]["ssim"]
    assert m["cs"]["psnr"] > m["received"]["psnr"]  # C+S's zoom helps a forward drive too
    table = {}
    for line in text.splitlines():
        hit = re.match(r"\s+(ours|last|cs) \(.*?\)\s+([\d.]+)\s+([\d.]+)\s+n/a$", line)
        if hit:
            table[hit[1]] = (float(hit[2]), float(hit[3]))
    assert set(table) == {"ours", "last", "cs"}, text
    for label, key in (("ours", "compensated"), ("last", "received"), ("cs", "cs")):
        assert table[label] == (round(m[key]["psnr"], 2), round(m[key]["ssim"], 4))
    assert "depth sensor; hole filler push-pull" in text
    assert "dynamics mu 1, eta 1 (--mu/--eta)" in text
    t = res["timing"]
    assert t["compile_s"] > 0 and t["frame_ms"] > 0 and t["total_s"] >= t["replay_s"] > 0
    # The videos and the grid.
    assert _video_frames(out / "compensated.mp4", (H, W, 3)) == 30
    assert _video_frames(out / "side_by_side.mp4", (H + STRIP, 3 * W, 3)) == 30
    grid = cv2.imread(str(out / "demo_grid.png"))
    assert grid.shape == (4 * (H + STRIP), 3 * W, 3)
    assert json.loads((out / "stats.json").read_text())["complete"] is True


def test_demo_is_replay_of_its_bag(tiny_run, tmp_path):
    # One code path: replaying the demo's bag with its settings (and replay's own scoring)
    # gives the demo's frames and scores.
    import dataclasses

    from jaxcomp.apps.replay import replay

    out, _ = tiny_run
    res = json.loads((out / "demo.json").read_text())
    cfg = DemoConfig(width=W, height=H, seconds=1.0).replay_config(
        res["stream"]["first_tick_time_s"])
    stats = replay(dataclasses.replace(cfg, score=True, videos=False),
                   out / "demo-middle-s7.bag", tmp_path / "r", progress=False)
    rows = stats["per_tick"]
    assert len(rows) == len(res["per_tick"]) == 30
    for a, b in zip(res["per_tick"], rows, strict=True):
        assert a["frame_shown"] == b["source_index"] and a["gt_frame"] == b["gt_index"]
        assert a["psnr_compensated"] == pytest.approx(b["psnr_compensated"], abs=1e-4)
        assert a["psnr_received"] == pytest.approx(b["psnr_raw"], abs=1e-4)
        assert a["ssim_compensated"] == pytest.approx(b["ssim_compensated"], abs=1e-5)


def test_stats_json_and_demo_json_agree_on_the_scores(tiny_run):
    # The replay scores ours and last into stats.json and demo.json repeats those numbers.
    out, _ = tiny_run
    res = json.loads((out / "demo.json").read_text())
    stats = json.loads((out / "stats.json").read_text())
    assert stats["stream"]["ticks_scored"] == res["stream"]["ticks_scored"] == 30
    for ours, theirs in (("compensated", "compensated"), ("received", "raw")):
        assert stats["metrics"][theirs]["psnr"] == res["metrics"][ours]["psnr"] is not None
        assert stats["metrics"][theirs]["ssim"] == res["metrics"][ours]["ssim"] is not None
    for a, b in zip(res["per_tick"], stats["per_tick"], strict=True):
        assert (a["psnr_compensated"], a["ssim_received"]) == (b["psnr_compensated"],
                                                               b["ssim_raw"])


def test_cs_is_crop_and_scale_from_the_commands_known_at_the_tick(tiny_run):
    from jaxcomp import baselines
    from jaxcomp.apps.demo import _Ticks
    from jaxcomp.runtime.core import DisplayFrame

    out, _ = tiny_run
    seq = load_sequence(out / "sequence")
    ticks = (8 + np.arange(30)) / 30
    hook = _Ticks(seq, ticks, 30.0, 4)
    raw = seq.rgb(6)
    df = DisplayFrame(5, ticks[5], raw, raw=raw, source_index=6,
                      source_stamp=float(seq.timestamps[6]), mu=0.9, eta=0.8)
    got = hook.crop_and_scale(df)
    ct, cv = seq.commands()
    known = ct <= ticks[5] + 1e-9
    times, values = pipeline.command_window(ct[known], cv[known], seq.timestamps[6], ticks[5])
    motion = baselines.predicted_motion(times, values, [ticks[5] - seq.timestamps[6]], 0.9, 0.8)
    want = np.round(baselines.crop_and_scale(raw, seq.meta.K, motion)[0] * 255).astype(np.uint8)
    assert motion[0, 0] > 0.01  # it drives forward: the window zooms in
    # The same warp (the padded window integrates the same commands, up to rounding).
    assert np.abs(got.astype(int) - want).max() <= 1 and np.mean(got != want) < 0.01
    assert np.abs(got.astype(int) - raw).mean() > 2


@pytest.mark.slow
def test_ms_ssim_from_161_px():
    rng = np.random.default_rng(0)
    truth = rng.integers(0, 256, (MS_SSIM_MIN_SIDE, 170, 3), np.uint8)
    frames = np.stack([truth, np.clip(truth.astype(int) + rng.integers(-40, 40, truth.shape),
                                      0, 255).astype(np.uint8)])
    # SSIM and MS-SSIM in one pass: jaxcomp.metrics' own MS-SSIM.
    got = score_frames(frames, truth)
    assert got["ms_ssim"] is not None and got["ms_ssim"][0] == pytest.approx(1.0, abs=1e-5)
    assert 0 < got["ms_ssim"][1] < got["ms_ssim"][0]
    x, y = frames.astype(np.float32) / 255, np.stack([truth, truth]).astype(np.float32) / 255
    np.testing.assert_allclose(got["ms_ssim"], metrics.ms_ssim(x, y), atol=1e-6)
    assert got["psnr"][1] == pytest.approx(float(metrics.psnr(x, y)[1]), abs=1e-4)
    small = score_frames(frames[:, 1:, 1:], truth[1:, 1:])
    assert small["ms_ssim"] is None and small["ssim"][1] < 1


def test_plan_with_true_gains_reaches_the_true_pose(tiny_run):
    # Rolling out the drive's commands with the world's own mu, eta from a received frame
    # lands on the true base position and heading of later frames (terrain motion aside).
    seq = load_sequence(tiny_run[0] / "sequence")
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


def test_interrupt_leaves_a_valid_incomplete_stream(tmp_path, capsys, monkeypatch):
    # Ctrl-C at the 9th display tick: exit 130, the videos valid up to the 8 ticks done, the
    # grid of what was reached, demo.json incomplete and describing exactly those ticks.
    from jaxcomp.runtime import core

    real, calls = core.Runtime.tick, []

    def tick(self, *a, **k):
        calls.append(1)
        if len(calls) == 9:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(core.Runtime, "tick", tick)
    out = tmp_path / "o"
    assert main(["demo", "--seconds", "0.5", "--size", f"{W}x{H}", "--no-progress", "--out",
                 str(out)]) == 130
    res = json.loads((out / "demo.json").read_text())
    assert res["complete"] is False and res["interrupted"] is True
    assert res["stream"]["ticks_done"] == len(res["per_tick"]) == 8
    assert res["stream"]["ticks"] == 15 and res["provenance"]["command"]
    assert res["metrics"]["compensated"]["psnr"] is not None
    assert _video_frames(out / "compensated.mp4") == 8
    assert _video_frames(out / "side_by_side.mp4") == 8
    # The grid's ticks are 0, 5, 9 and 14: the two reached.
    assert cv2.imread(str(out / "demo_grid.png")).shape == (2 * (H + STRIP), 3 * W, 3)
    stats = json.loads((out / "stats.json").read_text())
    assert stats["complete"] is False and stats["interrupted"] is True
    assert sorted(p.name for p in out.iterdir()) == [
        "compensated.mp4", "demo.json", "demo_grid.png", "side_by_side.mp4", "stats.json"]


@pytest.mark.slow
def test_dynamics_odometry_and_adapt(tiny_run, tmp_path, capsys):
    # One run with all three options: the file's gains start the adapter, odometry without
    # delay starts every rollout at the tick's own pose, and each new frame updates the gains.
    from jaxcomp.data.gains import Dynamics, GroupDynamics, write_dynamics

    dyn = tmp_path / "dynamics.json"
    write_dynamics(dyn, Dynamics({"default": GroupDynamics(0.95, 0.85, 2e-5),
                                  "late": GroupDynamics(1.3, 1.3)}, "stage"))
    out = tmp_path / "o"
    # --inpaint none: the shipped inpainter's gamma would win over the file's.
    rc = main(["demo", *TINY, "--out", str(out), "--dynamics", str(dyn), "--odom-delay-ms", "0",
               "--adapt", "--inpaint", "none"])
    assert rc == 0
    cap = capsys.readouterr()
    text = cap.out
    assert "group default: mu 0.95, eta 0.85, gamma 2e-05 (gamma dynamics)" in text
    # The gains used, said once on stderr before the run.
    err = cap.err
    assert err.count(f"dynamics {dyn}: group default: mu 0.95, eta 0.85, gamma 2e-05 "
                     "(gamma dynamics)\n") == 1, err
    assert "adapt: mu 0.950 -> " in text and "adapt.png" in text
    res = json.loads((out / "demo.json").read_text())
    assert res["complete"] is True
    d = res["dynamics"]
    assert (d["group"], d["mu"], d["eta"], d["gamma"], d["gamma_from"]) == (
        "default", 0.95, 0.85, 2e-5, "dynamics")
    s = res["settings"]
    assert s["dynamics"] == str(dyn) and s["gamma"] is None and s["odom_delay_ms"] == 0.0
    assert s["adapt"] is True and res["graph"]["adapt"] is True
    ticks = res["per_tick"]
    # Odometry without delay: every rollout starts at the tick's own frame.
    assert all(r["odom_frame"] == r["gt_frame"] >= r["frame_shown"] for r in ticks)
    assert res["stream"]["odometry"]["lead_ms"]["min"] > 0
    # From the tick's own odometry the rollout is exact: better than from 250 ms before.
    base = json.loads((tiny_run[0] / "demo.json").read_text())["metrics"]["compensated"]
    # Better gains and fresh odometry beat the default run (whose filler, the shipped network
    # run at 5x below its training size, differs: the margin is smaller than the fill's).
    assert res["metrics"]["compensated"]["psnr"] > base["psnr"]
    assert res["metrics"]["compensated"]["psnr"] > res["metrics"]["received"]["psnr"] + 0.5
    a = res["adapt"]
    assert a["start"] == {"mu": 0.95, "eta": 0.85} and a["truth"] == {"mu": 0.9, "eta": 0.8}
    assert a["updates"] == res["stream"]["received_frames_shown"] - 1 == 4
    assert ticks[0]["mu"] == pytest.approx(0.95, rel=1e-6)
    # The gains change exactly at the ticks that show a new frame.
    for prev, row in zip(ticks, ticks[1:], strict=False):
        if row["frame_shown"] == prev["frame_shown"]:
            assert (row["mu"], row["eta"]) == (prev["mu"], prev["eta"])
    assert [u["mu"] for u in a["per_update"]] == pytest.approx([
        r["mu"] for prev, r in zip(ticks, ticks[1:], strict=False)
        if r["frame_shown"] != prev["frame_shown"]])
    assert a["final"]["mu"] != 0.95 and "converged_time_s" in a
    assert a["update_ms_median"] > 0 and a["rejected"] == 0
    img = cv2.imread(str(out / "adapt.png"))
    assert img is not None and img.shape[0] > 100
    assert res["files"]["adapt_plot"] == "adapt.png"

"""How a replay ends when it does not finish: Ctrl-C at its named moments, a full disk, and the
option mistakes refused before any work.

An interrupt (:mod:`jaxcomp.interrupts`, reached through ``JAXCOMP_TEST_SIGNAL_AT``) or a full
disk (``JAXCOMP_TEST_FREE_BYTES``, or :func:`jaxcomp.runtime.outputs.free_bytes` patched)
must leave stats.json saying ``complete: false``, no ``.partial`` file, and no video that
cannot be played; a later run into the same folder removes what a killed one left. The drive
is the runtime tests' (64x36, 45 frames at 30 Hz), so the compiled stages are shared.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from jaxcomp import interrupts
from jaxcomp.apps.replay import ReplayConfig, replay
from jaxcomp.cli import main
from jaxcomp.data import synth
from jaxcomp.data.bag import write_bag
from jaxcomp.data.gains import Dynamics, GroupDynamics, write_dynamics
from jaxcomp.graph import GraphSpec
from jaxcomp.runtime import outputs

W, H, N, RATE = 64, 36, 45, 30.0
FAST = ["--inpaint", "none", "--no-progress"]


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """(sequence folder, ROS 1 bag) of one synthetic middle-stage drive."""
    root = tmp_path_factory.mktemp("drive")
    seq = root / "seq"
    synth.generate_sequence(synth.SynthConfig(stage="middle", width=W, height=H, n_frames=N,
                                              rate_hz=RATE, seed=3), seq, progress=False)
    return seq, write_bag(seq, root / "drive.bag")


@pytest.fixture
def signal_at(monkeypatch):
    """Sets the test hook for an in-process run (its counts start again)."""

    def set_(spec: str) -> None:
        monkeypatch.setenv(interrupts.TEST_ENV, spec)
        monkeypatch.setattr(interrupts, "_counts", {})

    return set_


def _partials(root) -> list:
    return [p for p in root.rglob("*") if ".partial" in p.name]


def _frames(path) -> int:
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened(), path
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n


def _stats(out) -> dict:
    return json.loads((out / "stats.json").read_text())


def _cli(argv, env=None, timeout=240):
    return subprocess.run([sys.executable, "-m", "jaxcomp.cli", *map(str, argv)],
                          env={**os.environ, "JAXCOMP_PROGRESS_S": "0", **(env or {})},
                          capture_output=True, text=True, timeout=timeout)


# ---------------------------------------------------------------------------- interrupts
def test_an_interrupt_while_the_writers_open_leaves_nothing_but_the_record(drive, tmp_path,
                                                                           signal_at):
    # In-process (Python's own KeyboardInterrupt, raised inside the writer's constructor):
    # the videos' and the bag's temporary files are removed, stats.json says interrupted.
    out = tmp_path / "o"
    signal_at("writer")
    with pytest.raises(KeyboardInterrupt):
        replay(ReplayConfig(graph=GraphSpec(inpaint="none")), drive[0], out, progress=False)
    s = _stats(out)
    assert s["complete"] is False and s["interrupted"] is True
    assert s["stream"]["ticks_done"] == 0
    assert sorted(p.name for p in out.iterdir()) == ["stats.json"]


def test_an_interrupt_during_the_compilation_stops_before_the_first_tick(drive, tmp_path):
    # The console script: the signal only sets a flag; the run stops right after the
    # compilation (its next safe point), 130, one line, no traceback, no outputs but the
    # record.
    out = tmp_path / "o"
    r = _cli(["replay", drive[0], "--out", out, *FAST], {interrupts.TEST_ENV: "compile"})
    assert r.returncode == 130, r.stderr[-2000:]
    assert "Traceback" not in r.stderr and r.stderr.strip().splitlines()[-1] == \
        "jaxcomp: interrupted"
    s = _stats(out)
    assert s["complete"] is False and s["interrupted"] is True
    assert s["stream"]["ticks_handed_over"] == 0
    assert sorted(p.name for p in out.iterdir()) == ["stats.json"]


def test_an_interrupt_while_finalising_is_held_until_the_outputs_are_closed(drive, tmp_path,
                                                                            signal_at):
    out = tmp_path / "o"
    signal_at("finalise")
    with pytest.raises(KeyboardInterrupt):
        replay(ReplayConfig(graph=GraphSpec(inpaint="none"), bag=False), drive[0], out,
               progress=False)
    s = _stats(out)
    assert s["complete"] is False and s["interrupted"] is True
    ticks = s["stream"]["ticks_done"]
    assert ticks == s["stream"]["ticks"] and _frames(out / "compensated.mp4") == ticks
    assert not _partials(out)


def test_a_later_run_removes_what_an_interrupted_one_left(drive, tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    left = [out / ".compensated.partial.mp4", out / ".side_by_side.partial.mp4"]
    for p in left:
        p.write_bytes(b"half a video")
    bag_tmp = out / ".out.bag.partial-x1y2"
    bag_tmp.mkdir(mode=0o700)
    (bag_tmp / "out.bag").write_bytes(b"half a bag")
    (out / ".out_bag.partial-abc").mkdir(mode=0o700)
    (out / "mine.txt").write_text("not an output")
    s = replay(ReplayConfig(graph=GraphSpec(inpaint="none"), bag=False, videos=False,
                            score=False, seconds=0.5), drive[0], out, progress=False)
    assert s["complete"] is True
    assert not _partials(out)
    assert sorted(p.name for p in out.iterdir()) == ["mine.txt", "stats.json"]


# ---------------------------------------------------------------------------- a full disk
def test_a_full_disk_mid_replay_is_one_line_and_leaves_playable_videos(drive, tmp_path,
                                                                       monkeypatch, capsys):
    # A disk of RESERVE + 300 kB: the run stops while the outputs can still be closed, 1,
    # one line naming the file and the reason; the videos it closed play, up to the frames
    # stats.json counts; stats.json says incomplete, with the error.
    out = tmp_path / "o"
    monkeypatch.setenv(outputs.FREE_BYTES_ENV, str(outputs.RESERVE_BYTES + 300_000))
    assert main(["replay", str(drive[0]), "--out", str(out), *FAST]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and err[0].startswith("compiling"), err
    assert err[1].startswith(f"jaxcomp: error: {out}") and "no space left on device" in err[1]
    s = _stats(out)
    assert s["complete"] is False and s["interrupted"] is False
    assert "no space left on device" in s["error"]
    assert 0 < s["stream"]["ticks_done"] < s["stream"]["ticks"]
    for name in ("compensated.mp4", "side_by_side.mp4"):
        assert _frames(out / name) == s["counts"][name] >= s["stream"]["ticks_done"]
    assert not _partials(out)


def test_a_full_disk_before_the_first_frame_leaves_no_video(drive, tmp_path, monkeypatch):
    out = tmp_path / "o"
    monkeypatch.setattr(outputs, "free_bytes", lambda folder: outputs.RESERVE_BYTES)
    with pytest.raises(OSError, match="no space left on device") as e:
        replay(ReplayConfig(graph=GraphSpec(inpaint="none")), drive[0], out, progress=False)
    assert e.value.filename == str(out / "compensated.mp4")
    s = _stats(out)
    assert s["complete"] is False and s["error"].startswith(str(out / "compensated.mp4"))
    assert sorted(p.name for p in out.iterdir()) == ["stats.json"]


def test_a_video_that_cannot_be_read_back_is_removed(tmp_path, monkeypatch):
    sink = outputs.VideoSink(tmp_path / "v.mp4", 30.0, (W, H))
    for _ in range(3):
        sink.write(np.zeros((H, W, 3), np.uint8))
    monkeypatch.setattr(outputs, "_readable_video", lambda path: False)
    with pytest.raises(OSError, match="cannot be read back"):
        sink.close()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_a_full_disk_in_a_real_process_has_no_traceback(drive, tmp_path):
    out = tmp_path / "o"
    r = _cli(["replay", drive[1], "--preset", "terrasentia", "--out", out, *FAST],
             {outputs.FREE_BYTES_ENV: str(outputs.RESERVE_BYTES + 400_000)})
    assert r.returncode == 1, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith(f"jaxcomp: error: {out}") and "no space left on device" in last
    assert _stats(out)["complete"] is False and not _partials(out)
    if (out / "compensated.mp4").exists():
        assert _frames(out / "compensated.mp4") > 0


# ------------------------------------------------------------- refused before any work
def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_options_that_do_not_fit_together_are_usage_errors(drive, tmp_path, capsys):
    out = tmp_path / "o"
    trace = tmp_path / "t.csv"
    trace.write_text("send_time_s,delay_ms\n0,100\n")
    assert main(["replay", str(drive[0]), "--latency-trace", str(trace), "--jitter-ms", "5",
                 "--out", str(out)]) == 2
    assert "a latency trace replaces jitter" in _one_line(capsys)
    for argv, word in ((["--depth-short-side", "14"], "--depth-short-side is the depth "
                        "network's"),
                       (["--depth", "net", "--depth-short-side", "15"],
                        "--depth-short-side must be a multiple of 14")):
        assert main(["replay", str(drive[0]), *argv, "--out", str(out)]) == 2
        assert word in _one_line(capsys)
    assert not out.exists()


def test_a_latency_trace_shorter_than_the_source_is_refused(drive, tmp_path, capsys):
    out = tmp_path / "o"
    trace = tmp_path / "t.csv"
    trace.write_text("send_time_s,delay_ms\n0,100\n0.5,120\n")  # 1 s of the 1.43 s
    assert main(["replay", str(drive[0]), "--latency-trace", str(trace), "--out", str(out),
                 *FAST]) == 1
    line = _one_line(capsys)
    assert line == (f"jaxcomp: error: {trace}: the latency trace covers 1.000 s, less than "
                    "the 1.433 s of source replayed; record a longer trace or replay less of "
                    "the source")
    assert not (out / "stats.json").exists()
    # As long as what is replayed, it is used.
    assert main(["replay", str(drive[0]), "--latency-trace", str(trace), "--seconds", "0.9",
                 "--no-bag", "--no-videos", "--out", str(out), *FAST]) == 0
    assert _stats(out)["link"]["kind"] == "trace"


def _terrain_dynamics(path):
    g = GroupDynamics(mu=0.8, eta=0.7, steps=1)
    return write_dynamics(path, Dynamics({"default": GroupDynamics(mu=1.0, eta=1.0),
                                          "loam": g, "sand": g}, group_by="terrain"))


def test_an_unknown_terrain_is_refused_and_the_gains_used_are_said(drive, tmp_path, capsys):
    out = tmp_path / "o"
    dyn = _terrain_dynamics(tmp_path / "dynamics.json")
    base = ["replay", str(drive[1]), "--preset", "terrasentia", "--dynamics", str(dyn),
            "--out", str(out), *FAST]
    assert main([*base, "--terrain", "clay"]) == 1
    assert _one_line(capsys) == (
        f"jaxcomp: error: --terrain clay: {dyn} has no such group (it groups by terrain: "
        "loam, sand, and default); give one of them, or leave --terrain out for default")
    assert not out.exists()
    assert main([*base, "--terrain", "loam", "--seconds", "0.5", "--no-bag", "--no-videos",
                 "--no-score"]) == 0
    err = capsys.readouterr().err
    assert f"dynamics {dyn}: group loam: mu 0.8, eta 0.7, gamma " in err
    assert _stats(out)["graph"]["dynamics"]["group"] == "loam"


def test_an_interrupt_on_the_wall_clock_finalises_a_ros2_bag(drive, tmp_path, signal_at):
    # Realtime: the feeder and the output thread never see the signal; the main thread's
    # display loop stops at its safe point and the outputs (a ROS 2 bag, written by the
    # output thread) are finalised valid.
    from rosbags.highlevel import AnyReader

    out = tmp_path / "o"
    signal_at("work:6")
    with pytest.raises(KeyboardInterrupt):
        replay(ReplayConfig(graph=GraphSpec(inpaint="none"), realtime=True, ros2=True,
                            score=False), drive[0], out, progress=False)
    s = _stats(out)
    assert s["complete"] is False and s["interrupted"] is True
    assert s["stream"]["ticks_handed_over"] == 5
    assert _frames(out / "compensated.mp4") == s["counts"]["compensated.mp4"] == 5
    if (out / "out_bag").exists():  # none when no tick had a frame to publish
        with AnyReader([out / "out_bag"]) as r:
            assert sum(1 for _ in r.messages()) == s["counts"]["bag_messages"] > 0
    assert not _partials(out)

"""The live runtime and ``jaxcomp replay``: the two jitted stages, the display's clock and
staleness, the outputs (mp4, stats.json, out.bag read by rosbags and by Debian's rosbag),
interrupts, and one-line errors on bad input.

Everything runs on one 64x36 synthetic drive of 45 frames at 30 Hz (1.5 s, 44 display frames
at 30 FPS), written once as a sequence and as a ROS 1 bag; every replay uses the same graph
size, so each jitted stage compiles once for the module.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import subprocess
import threading
import time

import cv2
import jax
import numpy as np
import pytest

from jaxcomp import pipeline
from jaxcomp.apps.replay import ReplayConfig, replay
from jaxcomp.cli import main
from jaxcomp.data import synth
from jaxcomp.data.bag import write_bag
from jaxcomp.data.poses import interpolate_poses
from jaxcomp.data.sequence import load_sequence
from jaxcomp.graph import GraphSpec
from jaxcomp.runtime import core as rcore
from jaxcomp.runtime.link import ground_truth_ticks, load_latency_trace, trace_schedule
from jaxcomp.runtime.outputs import BAG_TOPICS

W, H, N, RATE = 64, 36, 45, 30.0
TICKS = 44  # round((N - 1) / RATE * 30 FPS)


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """(sequence folder, ROS 1 bag) of one synthetic middle-stage drive."""
    root = tmp_path_factory.mktemp("drive")
    seq = root / "seq"
    synth.generate_sequence(synth.SynthConfig(stage="middle", width=W, height=H, n_frames=N,
                                              rate_hz=RATE, seed=3), seq, progress=False)
    bag = write_bag(seq, root / "drive.bag")
    return seq, bag


@pytest.fixture(scope="module")
def seq_run(drive, tmp_path_factory):
    """The default replay of the sequence (250 ms, skip 5, simulated clock, push-pull)."""
    out = tmp_path_factory.mktemp("seq_run")
    stats = replay(ReplayConfig(graph=GraphSpec(inpaint="none")), drive[0], out, progress=False)
    return out, stats


def _strip(stats: dict) -> dict:
    """stats.json without what is measured (timings) or machine-specific (provenance)."""
    s = json.loads(json.dumps(stats))
    for k in ("timing", "provenance"):
        s.pop(k)
    for r in s["per_tick"]:
        r.pop("timing")
    for r in s["per_frame"]:
        for k in ("decode_ms", "prepare_ms", "adapt_ms"):
            r.pop(k, None)
    s["source"].pop("path")
    return s


def _video_frames(path) -> int:
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened(), path
    n = 0
    while cap.read()[0]:
        n += 1
    return n


def _bag_messages(path):
    from rosbags.highlevel import AnyReader

    out: dict[str, list] = {}
    with AnyReader([path]) as r:
        for conn, t, raw in r.messages():
            out.setdefault(conn.topic, []).append((t, r.deserialize(raw, conn.msgtype)))
    return out


# ---------------------------------------------------------------------------- the two stages
@pytest.mark.slow
def test_two_stages_equal_compensate(drive):
    # The runtime's stages, exactly as it calls them (one future frame, a 16-command window):
    # together they are compensate, bit for bit.
    seq = load_sequence(drive[0])
    cfg = pipeline.PipelineConfig(H, W)
    params = pipeline.default_params(mu=0.9, eta=1.1)
    rgb, depth = seq.rgb(3), seq.depth(3)
    K, T = np.asarray(seq.meta.K, np.float32), np.asarray(seq.poses[3], np.float32)
    plan = pipeline.plan_from_sequence(seq, 3, np.array([0.3]), window=16)
    want = pipeline.compensate(params, cfg, rgb, depth, K, T, plan)
    cloud = pipeline.prepare_frame(params, cfg, rgb, depth, K, T)
    got = pipeline.display_frame(params, cfg, cloud, plan)
    for a, b in zip(want, got, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert cloud.points.shape == (H * W, 3) and cloud.valid.dtype == bool
    np.testing.assert_allclose(np.asarray(cloud.colors).reshape(H, W, 3),
                               rgb.astype(np.float32) / 255, atol=1e-6)
    assert 0 < np.asarray(got.holes).mean() < 0.5


def test_runtime_plan_is_plan_from_sequence(drive):
    # The runtime rolls out from the newest odometry with the commands it has been sent:
    # the plan a recorded sequence gives for the same frame, odometry and display time.
    seq = load_sequence(drive[0])
    odo = rcore.Odometry(seq.meta.T_base_camera)
    cmds = rcore.Commands()
    ct, cv = seq.commands()
    for t, (v, w) in zip(ct, cv, strict=True):
        cmds.add(t, v, w)
    for i in range(8):
        odo.add(seq.timestamps[i], seq.poses[i], seq.timestamps[i])
    tau = seq.timestamps[7] + 0.21
    got = rcore.plan_from_odometry(odo.newest(), tau, cmds.snapshot(), 16, seq.meta.T_base_camera)
    want = pipeline.plan_from_sequence(seq, 2, np.array([tau - seq.timestamps[2]]), window=16,
                                       commands=(ct, cv), odom_frame=7, t_known=tau)
    for name, a, b in zip(got._fields, got, want, strict=True):
        if a is None or b is None:  # the attitude models' optional inputs (none for hold)
            assert a is b, name
            continue
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6, err_msg=name)


# ---------------------------------------------------------------------------------- replay
def test_replay_sequence_outputs(seq_run):
    out, s = seq_run
    rows = s["per_tick"]
    assert s["complete"] and not s["interrupted"]
    assert s["stream"]["ticks"] == s["stream"]["ticks_done"] == len(rows) == TICKS
    times = np.array([r["time_s"] for r in rows])
    np.testing.assert_allclose(np.diff(times), 1 / 30, atol=1e-9)  # fixed rate, monotonic
    assert [r["tick"] for r in rows] == list(range(TICKS))
    # Frame 0 arrives at 250 ms: ticks 0..7 show nothing, tick 8 (267 ms) shows it.
    first = next(r for r in rows if r["source_index"] is not None)
    assert first["tick"] == 8 and first["source_index"] == 0
    assert all(r["source_index"] is None for r in rows[:8])
    shown = rows[8:]
    assert all(r["source_index"] % 6 == 0 for r in shown)  # skip 5
    for r in shown:
        assert r["delay_ms"] == pytest.approx(250.0)
        assert r["horizon_ms"] == pytest.approx(r["delay_ms"] + r["age_ms"])
        assert 0 <= r["age_ms"] < 200 + 1e-6 and not r["stale"]
        assert r["time_s"] >= r["odom_stamp"] >= r["source_stamp"]
    # Skip drops images, not odometry: the rollout starts from the skipped frames' poses.
    assert {round(r["odom_stamp"] * RATE) % 6 for r in shown} == set(range(6))
    # Ground truth: at 30 Hz every tick is a source frame's time.
    assert [r["gt_index"] for r in rows] == list(range(TICKS))
    m = s["metrics"]
    assert m["ticks"] == len(shown) and m["psnr_gain_db"] > 0.3
    assert m["compensated"]["psnr"] > m["raw"]["psnr"]
    assert m["compensated"]["ssim"] > m["raw"]["ssim"]
    assert s["summary"]["age_ms"]["n"] == len(shown)
    assert s["timing"]["display_ms"]["p50"] > 0 and s["timing"]["prepare_ms"]["n"] == 6
    assert s["stream"]["frames_prepared"] == 6 and s["stream"]["frames_arrived_in_replay"] == 6
    assert json.loads((out / "stats.json").read_text())["complete"] is True
    assert _video_frames(out / "compensated.mp4") == TICKS
    assert _video_frames(out / "side_by_side.mp4") == TICKS
    assert not list(out.glob(".*partial*"))


def test_out_bag_has_the_node_topics_with_real_stamps(seq_run):
    out, s = seq_run
    shown = [r for r in s["per_tick"] if r["source_index"] is not None]
    msgs = _bag_messages(out / "out.bag")
    assert sorted(msgs) == sorted(BAG_TOPICS.values())
    for topic in BAG_TOPICS.values():
        assert len(msgs[topic]) == len(shown)
    cap = cv2.VideoCapture(str(out / "compensated.mp4"))
    for k, r in enumerate(shown):
        t_out, img = msgs[BAG_TOPICS["out"]][k]
        _, orig = msgs[BAG_TOPICS["orig"]][k]
        _, odom = msgs[BAG_TOPICS["odom"]][k]
        ns = round(r["time_s"] * 1e9)
        assert t_out == ns
        assert (img.header.stamp.sec, img.header.stamp.nanosec) == divmod(ns, 10**9)
        src_ns = round(r["source_stamp"] * 1e9)
        assert (orig.header.stamp.sec, orig.header.stamp.nanosec) == divmod(src_ns, 10**9)
        assert img.encoding == orig.encoding == "rgb8" and (img.width, img.height) == (W, H)
        assert odom.header.frame_id == "odom" and odom.child_frame_id == "base_link"
    # The published frame is the displayed one (the mp4 holds it lossily).
    _, img = msgs[BAG_TOPICS["out"]][5]
    pub = np.asarray(img.data, np.uint8).reshape(H, W, 3)
    cap.set(cv2.CAP_PROP_POS_FRAMES, shown[5]["tick"])
    ok, frame = cap.read()
    assert ok and np.abs(frame[:, :, ::-1].astype(int) - pub).mean() < 12
    # The raw feed is the source frame as sent (PNG: exact).
    _, orig = msgs[BAG_TOPICS["orig"]][5]
    src = load_sequence(s["source"]["path"]).rgb(shown[5]["source_index"])
    np.testing.assert_array_equal(np.asarray(orig.data, np.uint8).reshape(H, W, 3), src)


def test_out_bag_opens_in_debian_rosbag(seq_run):
    probe = subprocess.run(["/usr/bin/python3", "-c", "import rosbag"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip("/usr/bin/python3 cannot import rosbag: apt-get install -y python3-rosbag")
    out, s = seq_run
    script = r"""
import json, sys, rosbag
b = rosbag.Bag(sys.argv[1])
info = b.get_type_and_topic_info()
topics = {t: [v.msg_type, v.message_count] for t, v in info.topics.items()}
first = {}
for topic, msg, t in b.read_messages():  # every message deserialised by genpy
    if topic not in first:
        first[topic] = [msg.header.stamp.to_sec(), t.to_sec()] + (
            [msg.encoding, msg.width, msg.height, len(msg.data)] if hasattr(msg, "encoding")
            else [msg.child_frame_id])
print(json.dumps([topics, first]))
"""
    res = subprocess.run(["/usr/bin/python3", "-c", script, str(out / "out.bag")],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    topics, first = json.loads(res.stdout)
    n = sum(r["source_index"] is not None for r in s["per_tick"])
    assert topics == {BAG_TOPICS["out"]: ["sensor_msgs/Image", n],
                      BAG_TOPICS["orig"]: ["sensor_msgs/Image", n],
                      BAG_TOPICS["odom"]: ["nav_msgs/Odometry", n]}
    r0 = next(r for r in s["per_tick"] if r["source_index"] is not None)
    assert first[BAG_TOPICS["out"]][:2] == pytest.approx([r0["time_s"]] * 2, abs=1e-6)
    assert first[BAG_TOPICS["out"]][2:] == ["rgb8", W, H, W * H * 3]
    assert first[BAG_TOPICS["orig"]][0] == pytest.approx(r0["source_stamp"], abs=1e-6)
    assert first[BAG_TOPICS["odom"]][2] == "base_link"


def test_simulated_clock_is_deterministic_and_a_bag_replays_like_its_sequence(
        drive, seq_run, tmp_path):
    _, a = seq_run
    b = replay(ReplayConfig(graph=GraphSpec(inpaint="none")), drive[0], tmp_path / "again",
               progress=False)
    assert _strip(a) == _strip(b)
    c = replay(ReplayConfig(graph=GraphSpec(inpaint="none"), preset="terrasentia", stage="middle",
                            terrain="synth-field", bag=False, videos=False),
               drive[1], tmp_path / "bag", progress=False)
    assert c["source"]["kind"] == "ros1 bag" and c["complete"]
    assert (c["source"]["stage"], c["source"]["terrain"]) == ("middle", "synth-field")
    ra, rc = a["per_tick"], c["per_tick"]
    assert len(rc) == len(ra)
    for x, y in zip(ra, rc, strict=True):
        assert (x["source_index"], x["gt_index"], x["stale"]) == \
            (y["source_index"], y["gt_index"], y["stale"])
        for k in ("time_s", "age_ms", "horizon_ms"):
            assert x[k] == pytest.approx(y[k], abs=1e-6) if x[k] is not None else y[k] is None
        if x["psnr_compensated"] is not None:
            # The bag carries the same PNG pixels and depth; poses and command times pass
            # through odometry messages and nanosecond stamps.
            assert y["psnr_compensated"] == pytest.approx(x["psnr_compensated"], abs=0.05)
            assert y["psnr_raw"] == pytest.approx(x["psnr_raw"], abs=1e-6)
    assert not (tmp_path / "bag" / "out.bag").exists()
    assert not (tmp_path / "bag" / "compensated.mp4").exists()


def test_staleness_is_flagged_across_a_drop_out(drive, tmp_path):
    # A recorded link of 100 ms whose packets from 0.35 s to 0.95 s are lost.
    trace = tmp_path / "link.csv"
    rows = ["send_time_s,delay_ms"] + [f"{k * 0.05:.2f},{'' if 7 <= k < 19 else 100}"
                                       for k in range(30)]
    trace.write_text("\n".join(rows) + "\n")
    s = replay(ReplayConfig(graph=GraphSpec(inpaint="none"), latency_trace=str(trace), skip=2,
                            delay_ms=0.0, bag=False, videos=False), drive[0], tmp_path / "o",
               progress=False)
    rows = [r for r in s["per_tick"] if r["source_index"] is not None]
    limit = 1.5 * 3 / RATE * 1e3  # 1.5 x the expected 100 ms between arrivals
    assert s["stream"]["stale_after_ms"] == pytest.approx(limit)
    for r in rows:
        assert r["stale"] == (r["age_ms"] > limit + 1e-9)
    stale = [r for r in rows if r["stale"]]
    assert stale, "the drop-out must be flagged"
    # Frames 12..27 (0.4..0.9 s) are lost: the last one before the gap (frame 9, 0.3 s) is
    # shown until frame 30 (1.0 s) arrives at 1.1 s, flagged from 150 ms after its own
    # arrival at 0.4 s until then.
    assert {r["source_index"] for r in stale} == {9}
    assert stale[0]["time_s"] == pytest.approx(17 / 30)
    assert stale[-1]["time_s"] == pytest.approx(32 / 30)
    after = [r for r in rows if r["time_s"] > 1.1 - 1e-6]
    assert after and not any(r["stale"] for r in after)
    assert s["link"]["kind"] == "trace" and s["link"]["lost_rows"] == 12


def test_interrupt_leaves_valid_outputs_marked_incomplete(drive, tmp_path):
    out = tmp_path / "o"
    seen = []

    def hook(df):
        seen.append(df.tick)
        if len(seen) == 15:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        replay(ReplayConfig(graph=GraphSpec(inpaint="none")), drive[0], out, progress=False,
               on_tick=hook)
    s = json.loads((out / "stats.json").read_text())
    assert s["complete"] is False and s["interrupted"] is True
    assert s["stream"]["ticks_done"] == len(s["per_tick"]) == 15
    assert _video_frames(out / "compensated.mp4") == 15
    assert _video_frames(out / "side_by_side.mp4") == 15
    shown = sum(r["source_index"] is not None for r in s["per_tick"])
    msgs = _bag_messages(out / "out.bag")
    assert {t: len(v) for t, v in msgs.items()} == {t: shown for t in BAG_TOPICS.values()}
    assert not list(out.glob(".*partial*"))


def test_realtime_replay_to_a_ros2_bag(drive, tmp_path):
    out = tmp_path / "rt"
    s = replay(ReplayConfig(graph=GraphSpec(inpaint="none"), realtime=True, ros2=True,
                            bag_images="jpeg", score=False), drive[0], out, progress=False)
    rows = s["per_tick"]
    assert s["clock"]["kind"] == "realtime" and s["complete"]
    assert len(rows) == TICKS == _video_frames(out / "compensated.mp4")
    assert np.all(np.diff([r["time_s"] for r in rows]) > 0)
    emitted = [r for r in rows if not r["dropped"]]
    assert emitted and all(r["timing"]["latency_ms"] is not None for r in emitted)
    assert s["stream"]["dropped_ticks"] == sum(r["dropped"] for r in rows)
    assert s["timing"]["latency_ms"]["n"] == len(emitted)
    assert s["metrics"]["ticks"] == 0 and all(r["psnr_compensated"] is None for r in rows)
    msgs = _bag_messages(out / "out_bag")
    topics = {BAG_TOPICS["out"] + "/compressed", BAG_TOPICS["orig"] + "/compressed",
              BAG_TOPICS["odom"]}
    assert set(msgs) == topics
    _, m = msgs[BAG_TOPICS["out"] + "/compressed"][0]
    img = cv2.imdecode(np.asarray(m.data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (H, W, 3) and "jpeg" in m.format


# --------------------------------------------------------------------------- link and parts
def test_latency_trace_rules(tmp_path):
    p = tmp_path / "t.csv"
    p.write_text("send_time_s,delay_ms\n10.0,100\n10.2,\n10.4,50\n")  # from its 1st row
    tr = load_latency_trace(p)
    np.testing.assert_allclose(tr.send_time, [0.0, 0.2, 0.4])
    assert math.isnan(tr.delay[1])
    ts = np.arange(10) / 10.0
    sch = trace_schedule(ts, tr, skip=1)
    # Frames 0, 2, 4, 6, 8 are sent; frame 2 (0.2 s) is lost; later ones take 50 ms.
    assert np.isinf(sch.frame_arrival[[1, 2, 3, 5, 7, 9]]).all()
    np.testing.assert_allclose(sch.frame_arrival[[0, 4, 6, 8]], [0.1, 0.45, 0.65, 0.85])
    # Odometry is never lost: the lost row takes the delay before it.
    np.testing.assert_allclose(sch.odom_arrival[:4], [0.1, 0.2, 0.3, 0.4])
    for text, word in (("t,d\n0,1\n", "expected the header"),
                       ("send_time_s,delay_ms\n0,-1\n", "delay must be >= 0"),
                       ("send_time_s,delay_ms\n1,1\n0,1\n", "is before the previous"),
                       ("send_time_s,delay_ms\n0,\n", "every packet is lost")):
        p.write_text(text)
        with pytest.raises(Exception, match=word) as e:
            load_latency_trace(p)
        assert "\n" not in str(e.value)
    with pytest.raises(Exception, match=r"^frame 3: cannot decode the image \(12 bytes\)$"):
        rcore.decode_rgb(b"\xff\xd8not a jpeg", "frame 3")
    g = ground_truth_ticks(np.array([0.0, 0.0625, 0.125]), np.array([0.0, 1 / 30, 0.11]),
                           30.0)
    assert g.tolist() == [0, -1, 2]  # within 16.7 ms of a frame, else none


def test_receiver_skips_to_the_newest_frame_on_the_wall_clock():

    gate, busy = threading.Event(), threading.Event()

    def prepare(frame, arrival):
        busy.set()
        gate.wait(5)
        return rcore.Prepared(frame.index, frame.stamp, arrival, None, None, np.eye(4), None,
                              0.0, 0.0, 0.0)

    frames = [rcore.SourceFrame(i, i * 0.1, np.zeros((2, 2, 3), np.uint8), None, np.eye(4))
              for i in range(4)]
    rec = rcore.Receiver(prepare, sync=False)
    rec.submit(frames[0], 0.0)
    assert busy.wait(5)  # frame 0 is being prepared: 1..3 wait, and only 3 is taken next
    for f in frames[1:]:
        rec.submit(f, f.stamp)
    gate.set()
    got = None
    for _ in range(200):
        got = rec.newest(wait=False)
        if got is not None and got.index == 3:
            break
        threading.Event().wait(0.01)
    rec.close()
    assert got.index == 3
    status = {r["index"]: r["status"] for r in rec.records}
    assert status[0] == "prepared" and status[3] == "prepared"
    assert {status[1], status[2]} == {"dropped"}
    # Simulated time never skips: every frame is prepared before newest() returns.
    rec = rcore.Receiver(lambda f, a: rcore.Prepared(f.index, f.stamp, a, None, None,
                                                     np.eye(4), None, 0.0, 0.0, 0.0),
                         sync=True)
    for f in frames:
        rec.submit(f, f.stamp)
    assert rec.newest(wait=True).index == 3
    rec.close()
    assert [r["status"] for r in rec.records] == ["prepared"] * 4


# ------------------------------------------------------------------------------- bad input
def _copy_bag(src, dst, keep):
    """A copy of a ROS 1 bag with only the messages ``keep(topic, t_ns)`` accepts."""
    from rosbags.rosbag1 import Reader, Writer

    from jaxcomp.data.rosbag_msgs import typestore

    ts = typestore(False)
    with Reader(src) as r:
        w = Writer(dst)
        w.open()
        conns = {}
        for c, t, raw in r.messages():
            if not keep(c.topic, t):
                continue
            if c.topic not in conns:
                conns[c.topic] = w.add_connection(c.topic, c.msgtype, typestore=ts)
            w.write(conns[c.topic], t, raw)
        w.close()
    return dst


def _one_line_error(argv, capsys, code):
    assert main(argv) == code
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    return err


def test_bad_inputs_are_one_line_errors(drive, tmp_path, capsys):
    seq, bag = drive
    out = str(tmp_path / "o")
    from jaxcomp.data.bag import PRESETS

    topics = PRESETS["terrasentia"].topics
    no_image = _copy_bag(bag, tmp_path / "noimg.bag", lambda topic, t: topic != topics.image)
    err = _one_line_error(["replay", str(no_image), "--preset", "terrasentia", "--out", out],
                          capsys, 1)
    assert "missing required image topic" in err and topics.image in err
    t_cut = load_sequence(seq).timestamps[10] * 1e9
    short_odom = _copy_bag(bag, tmp_path / "odom.bag",
                           lambda topic, t: topic != topics.odom or t <= t_cut)
    err = _one_line_error(["replay", str(short_odom), "--out", out], capsys, 1)
    assert f"odometry topic {topics.odom} stops at" in err and "34 images after it" in err
    err = _one_line_error(["replay", str(seq), "--preset", "terrasentia", "--out", out], capsys,
                          1)
    assert "--preset applies to bags, not to a sequence" in err
    err = _one_line_error(["replay", str(seq), "--latency-trace", str(tmp_path / "x.csv"),
                           "--out", out], capsys, 1)
    assert "--latency-trace: no such file" in err
    for argv, word in ((["--preset", "husky"], "--preset: must be one of terrasentia"),
                       (["--fps", "0"], "--fps: must be a finite number in (0, 1000], got 0"),
                       (["--delay-ms", "-5"], "--delay-ms: must be a finite number in [0, "
                                              "60000], got -5"),
                       (["--odom-delay-ms", "-1"], "--odom-delay-ms: must be"),
                       (["--depth-short-side", "7"], "--depth-short-side: must be")):
        with pytest.raises(SystemExit) as e:
            main(["replay", str(bag), *argv, "--out", out])
        err = capsys.readouterr().err
        assert e.value.code == 2 and err.count("\n") == 1 and word in err, err
    assert main(["replay", str(seq), "--dynamics", "d.json", "--mu", "2", "--out", out]) == 2
    assert "--dynamics excludes --mu" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    shutil.rmtree(tmp_path / "o", ignore_errors=True)


def test_odometry_channel_and_online_adaptation(drive, tmp_path):
    s = replay(ReplayConfig(graph=GraphSpec(inpaint="none", adapt=True), odom_delay_ms=40.0,
                            bag=False, videos=False), drive[0], tmp_path / "o", progress=False)
    rows = [r for r in s["per_tick"] if r["source_index"] is not None]
    for r in rows:  # the newest pose that has arrived: 40 ms old, at most a frame more
        assert 0.04 - 1e-9 <= r["time_s"] - r["odom_stamp"] <= 0.04 + 1 / RATE + 1e-9
    got = [f for f in s["per_frame"] if f["status"] == "prepared"]
    assert "adapt_verdict" not in got[0] and all("adapt_verdict" in f for f in got[1:])
    assert [f["adapt_source"] for f in got[1:]] == [f["index"] for f in got[:-1]]
    # Each tick renders with the gains of the newest update before it.
    for r in rows:
        done = [f for f in got[1:] if f["index"] <= r["source_index"]]
        want = (done[-1]["mu"], done[-1]["eta"]) if done else (1.0, 1.0)
        assert (r["mu"], r["eta"]) == pytest.approx(want)
    assert s["adapt"]["updates"] == len(got) - 1
    assert s["adapt"]["final"]["mu"] == pytest.approx(got[-1]["mu"])


def _runtime(drive, **kw):
    from jaxcomp.runtime import Runtime, RuntimeConfig, SequenceSource

    src = SequenceSource(drive[0])
    cfg = kw.pop("pipeline_config", pipeline.PipelineConfig(H, W))
    params = kw.pop("params", pipeline.default_params())
    rt = Runtime(src.camera, cfg, params, RuntimeConfig(command_window=16, **kw),
                 use_sensor_depth=cfg.depth_model is None)
    for t, (v, w) in zip(*src.commands, strict=True):
        rt.on_command(t, v, w)
    return rt, list(src.frames())


def test_the_display_never_waits_for_the_receiver_on_the_wall_clock(drive):

    rt, frames = _runtime(drive, sync=False, expected_interval_s=0.2)
    gate = threading.Event()
    prepare = rt.receiver._prepare

    def slow(frame, arrival):
        if frame.index == 6:
            gate.wait(30)
        return prepare(frame, arrival)

    rt.receiver._prepare = slow
    try:
        assert set(rt.warmup(frames[0])) == {"receiver_s", "display_s"}
        rt.on_frame(frames[0], 0.25)
        while rt.receiver.newest(wait=False) is None:
            threading.Event().wait(0.01)
        rt.on_frame(frames[6], 0.45)  # stuck in the receiver
        t0 = time.perf_counter()
        a = rt.tick(0.5)
        b = rt.tick(0.6)
        assert time.perf_counter() - t0 < 5
        assert (a.source_index, b.source_index) == (0, 0)
        assert not a.stale and b.stale  # 350 ms since frame 0 arrived > 1.5 x 200 ms
        assert b.horizon_s == pytest.approx(0.6) and b.age_s == pytest.approx(0.35)
        assert not np.array_equal(a.image, b.image)  # rendered again with newer commands
        gate.set()
        while rt.receiver.newest(wait=False).index != 6:
            threading.Event().wait(0.01)
        assert rt.tick(0.65).source_index == 6
        # A live camera frame comes without a pose: it takes the odometry's at its stamp,
        # interpolated; before any odometry it is refused.
        f12 = dataclasses.replace(frames[12], T_world_camera=None)
        assert not rt.on_frame(f12, 0.7)
        assert rt.receiver.records[-1]["status"] == "no_odometry"
        ts = [f.stamp for f in frames]
        rt.on_odometry(ts[10], frames[10].T_world_camera, 0.5)
        rt.on_odometry(ts[14], frames[14].T_world_camera, 0.6)
        want = interpolate_poses(np.array([ts[10], ts[14]]),
                                 np.stack([frames[10].T_world_camera, frames[14].T_world_camera]),
                                 np.array([ts[12]]))[0]
        np.testing.assert_allclose(rt._odometry.pose_at(ts[12]), want)
        np.testing.assert_allclose(want, frames[12].T_world_camera, atol=2e-3)
        assert rt.on_frame(f12, 0.7)
        while rt.receiver.newest(wait=False).index != 12:
            threading.Event().wait(0.01)
        np.testing.assert_allclose(rt.receiver.newest(wait=False).T_world_camera, want)
    finally:
        gate.set()
        rt.close()


def test_wall_clock_runtimes_freeze_the_collector_while_they_run(drive):
    """A full garbage collection walks every tracked object (45-72 ms with jax loaded, two
    display ticks): a wall-clock runtime freezes what warmup left until its last close."""
    import gc

    assert gc.get_freeze_count() == 0
    sim, frames = _runtime(drive)
    try:
        sim.warmup(frames[0])
        assert gc.get_freeze_count() == 0  # simulated time has no deadline to protect
    finally:
        sim.close()
    a, _ = _runtime(drive, sync=False)
    b, _ = _runtime(drive, sync=False)
    try:
        a.warmup(frames[0])
        frozen = gc.get_freeze_count()
        assert frozen > 10_000  # jax, the graph and the test's own objects
        b.warmup(frames[0])
        a.close()
        assert gc.get_freeze_count() > frozen // 2  # b still runs (frozen objects can die)
        junk = [[] for _ in range(10)]
        for x in junk:
            x.append(x)  # cycles made after the freeze are still collected
        del junk, x
        assert gc.collect() >= 10
    finally:
        a.close()
        b.close()
    assert gc.get_freeze_count() == 0
    b.close()  # closing twice thaws nothing twice
    assert gc.get_freeze_count() == 0


def test_odometry_keeps_a_bounded_window(monkeypatch):
    """A node running for hours holds minutes of odometry, not all of it, and still finds,
    interpolates and orders what it keeps."""
    from jaxcomp.runtime import buffers

    monkeypatch.setattr(buffers, "ODOMETRY_KEEP_S", 1.0)
    odo = rcore.Odometry(np.eye(4))

    def pose(t):
        T = np.eye(4)
        T[0, 3] = t
        return T

    stamps = np.arange(500) / 100.0  # 5 s at 100 Hz
    for t in stamps[::2]:
        odo.add(t, pose(t), t)
    for t in stamps[1::2][-50:]:  # the last half second's odd messages arrive late
        odo.add(t, pose(t), t + 0.5)
    kept = np.asarray(odo._stamps)
    assert kept[-1] == stamps[-1] and odo.newest().stamp == stamps[-1]
    assert kept[-1] - kept[0] <= 2.0 + 1e-9 and len(kept) < 300  # not 300 messages
    assert np.all(np.diff(kept) > 0)
    assert [s.stamp for s in odo._samples] == list(kept)
    np.testing.assert_allclose(odo.pose_at(4.555)[0, 3], 4.555, atol=1e-9)
    # The late messages took their places: the last half second is complete, at 100 Hz.
    np.testing.assert_allclose(kept[-50:], stamps[-50:])
    assert odo.at_frame(4.955, pose(4.955), 5.2).stamp == 4.955


@pytest.mark.slow
def test_network_depth_in_the_receiver(drive, monkeypatch, tmp_path):
    from jaxcomp.models import depth as depth_model
    from jaxcomp.models.depth import DepthConfig, init_depth_params, predict_depth

    tiny = DepthConfig(embed_dim=32, depth=1, num_heads=2, mlp_dim=64, pos_grid=2,
                       intermediate_layers=(0, 0, 0, 0), features=8, out_channels=(4, 8, 8, 8),
                       head_hidden=4, input_size=28)
    dp = init_depth_params(tiny, 0)
    rt, frames = _runtime(drive, pipeline_config=pipeline.PipelineConfig(H, W, depth_model=tiny),
                          params=pipeline.default_params(depth_params=dp))
    try:
        rt.on_frame(frames[0], 0.1)
        out = rt.tick(0.2)
        got = rt.receiver.newest(wait=True)
        assert got.depth is None and out.source_index == 0 and out.image.shape == (H, W, 3)
        rgb = np.asarray(got.rgb, np.float32) / 255
        net = jax.jit(predict_depth, static_argnums=1)(dp, tiny, rgb)
        want = np.clip(np.asarray(net), 0.2, 20.0)
        np.testing.assert_allclose(np.asarray(got.cloud.depth), want, rtol=1e-5, atol=1e-5)
        assert np.asarray(got.cloud.valid).all()
    finally:
        rt.close()
    # --depth net: DAv2-S (random weights) at the given short side.
    from jaxcomp import graph

    def _depth_model(spec):
        ld = graph.load(spec, filler=False)
        return ld.depth_params, ld.depth_config, ld.depth_info

    monkeypatch.setattr(depth_model, "init_depth_params", lambda cfg, seed: {"for": cfg})
    p, cfg, info = _depth_model(GraphSpec(depth="net", depth_short_side=28))
    assert p == {"for": cfg} and cfg == depth_model.variant_config("vits", input_size=28)
    assert info["source"] == "net" and info["input_short_side"] == 28
    assert _depth_model(GraphSpec(depth="net"))[1].input_size == 518
    # A checkpoint: its own short side, or the one given.
    from jaxcomp.checkpoint import save_checkpoint

    ck = save_checkpoint(tmp_path / "ck", dp, {"kind": "depth", "model": tiny.to_dict()})
    assert _depth_model(GraphSpec(depth=str(ck)))[1] == tiny
    p, cfg, info = _depth_model(GraphSpec(depth=str(ck), depth_short_side=42))
    assert cfg == tiny.replace(input_size=42) and info["input_short_side"] == 42
    with pytest.raises(Exception, match="--depth checkpoint not found"):
        _depth_model(GraphSpec(depth=str(tmp_path / "nope")))


def test_graph_from_a_dynamics_file_and_the_filler(drive, tmp_path):
    from jaxcomp.apps.replay import load_graph
    from jaxcomp.graph import build
    from jaxcomp.runtime import SequenceSource

    dyn = tmp_path / "dynamics.json"
    dyn.write_text(json.dumps({
        "format": "jaxcomp-dynamics/1", "config": {"group_by": "stage"},
        "groups": {"default": {"mu": 1.0, "eta": 1.0},
                   "middle": {"mu": 0.8, "eta": 0.7, "gamma": 1e-4}}}))
    src = SequenceSource(drive[0])
    cam = src.camera
    g = build(GraphSpec(inpaint="none", dynamics=str(dyn)), cam.height, cam.width, src.meta)
    assert g.gains == pytest.approx((0.8, 0.7)) and g.use_sensor_depth
    prov = g.provenance
    assert prov["dynamics"]["group"] == "middle" and prov["gamma_from"] == "dynamics"
    assert float(pipeline.gamma_of(g.params)) == pytest.approx(1e-4)
    assert g.config.hole_fill == "push_pull" and "inpaint" not in g.params
    assert prov["hole_fill"]["filler"] == "push-pull"
    g = build(GraphSpec(inpaint="none", gamma=3e-5, mu=1.2), cam.height, cam.width, src.meta)
    assert g.gains == (1.2, 1.0) and g.provenance["gamma_from"] == "given"
    with pytest.raises(Exception, match="dynamics excludes mu and eta"):
        GraphSpec(dynamics=str(dyn), mu=0.5)
    # The old path still works for one release, with a warning.
    with pytest.warns(DeprecationWarning, match="jaxcomp.graph.build"):
        old = load_graph(ReplayConfig(graph=GraphSpec(inpaint="none", gamma=3e-5, mu=1.2)),
                         src.meta, cam)
    assert old.gains == g.gains and old.provenance == g.provenance

"""``jaxcomp ros``, the live ROS 1 node: against a real roscore and ``rosbag play``, and driven
on a simulated clock against ``jaxcomp replay``'s frames.

Both run on one 64x36 synthetic middle-stage drive of 17 frames at 4 Hz (4 s from t = 100 s),
written as a ROS 1 bag by ``jaxcomp bag``'s writer. They need Debian's ROS 1 (roscore, rosbag,
rospy and the message packages, for /usr/bin/python3; ``.ci/run`` installs them as root) and
skip without it; the checks of bad settings do not.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import xmlrpc.client

import numpy as np
import pytest

from jaxcomp.apps.replay import ReplayConfig, replay
from jaxcomp.data import synth
from jaxcomp.data.bag import PRESETS, write_bag
from jaxcomp.errors import ConfigError, JaxcompError
from jaxcomp.graph import GraphSpec
from jaxcomp.runtime import SimClock

W, H, N, RATE, T0 = 64, 36, 17, 4.0, 100.0
FPS = 30.0
SYS_PY = "/usr/bin/python3"
CLI = "import sys; from jaxcomp.cli import main; sys.exit(main())"


def _rospy_missing() -> str | None:
    """Why rospy and the message packages cannot be used here (None: they can)."""
    try:
        probe = subprocess.run([SYS_PY, "-c", "import rospy, sensor_msgs.msg, nav_msgs.msg, "
                                "geometry_msgs.msg"], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"{SYS_PY} cannot be run ({e})"
    if probe.returncode:
        return f"Debian's ROS 1 is not installed ({SYS_PY} cannot import rospy and the " \
               "message packages)"
    return None


def _tools_missing() -> str | None:
    """Why roscore and rosbag cannot be run here (None: they can)."""
    tools = [t for t in ("roscore", "rosbag") if shutil.which(t) is None]
    return f"Debian's ROS 1 tools are not installed ({', '.join(tools)} not on PATH)" \
        if tools else _rospy_missing()


_NO_ROSPY, _NO_TOOLS = _rospy_missing(), _tools_missing()
needs_rospy = pytest.mark.skipif(_NO_ROSPY is not None, reason=str(_NO_ROSPY))
needs_roscore = pytest.mark.skipif(_NO_TOOLS is not None, reason=str(_NO_TOOLS))


@pytest.fixture(scope="module")
def ros():
    """import_ros()'s namespace, with sys.path as it was (Debian's dist-packages appended
    for the import only, so that the other tests of this worker do not see it)."""
    from jaxcomp.apps.ros import import_ros

    saved = list(sys.path)
    try:
        return import_ros()
    finally:
        sys.path[:] = saved


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """(sequence folder, ROS 1 bag) of the drive."""
    root = tmp_path_factory.mktemp("ros_drive")
    synth.generate_sequence(synth.SynthConfig(stage="middle", width=W, height=H, n_frames=N,
                                              rate_hz=RATE, seed=5, t0=T0), root / "seq",
                            progress=False)
    return root / "seq", write_bag(root / "seq", root / "drive.bag")


# ------------------------------------------------------------------------- process helpers
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(cmd: list[str], env: dict, log) -> subprocess.Popen:
    # Its own process group, so that it and its children (roscore's rosmaster and rosout,
    # rosbag's player) end together by its PID.
    return subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, start_new_session=True)


def _stop(p: subprocess.Popen, interrupt: bool = True, timeout: float = 10.0) -> None:
    """Ends ``p``'s process group: SIGINT (unless sent already), a wait, then SIGKILL."""
    if interrupt and p.poll() is None:
        try:
            os.killpg(p.pid, signal.SIGINT)
        except ProcessLookupError:
            pass
    try:
        p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        pass
    # Whatever is left in the group (roscore's rosmaster and rosout after roscore ended).
    try:
        os.killpg(p.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    p.wait(timeout=5)


def _wait_for(what: str, ok, procs, logs, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if ok():
            return
        for p, log in zip(procs, logs, strict=True):
            if p.poll() is not None:
                pytest.fail(f"{what}: {p.args[0]} ended ({p.returncode}):\n{_tail(log)}")
        time.sleep(0.1)
    pytest.fail(f"{what}: not within {timeout:g} s:\n" + "\n".join(_tail(lg) for lg in logs))


def _tail(path, n: int = 3000) -> str:
    try:
        return open(path, errors="replace").read()[-n:]
    except OSError:
        return ""


_LISTENER = r"""
import json, sys, time
import rospy
from nav_msgs.msg import Odometry
from sensor_msgs.msg import Image

out = open(sys.argv[1], "w", buffering=1)
rospy.init_node("jaxcomp_test_listener", anonymous=True)

def cb(topic):
    def f(m):
        row = {"topic": topic, "wall": time.monotonic(), "stamp": m.header.stamp.to_nsec()}
        if topic == "odom":
            p = m.pose.pose.position
            row["xyz"] = [p.x, p.y, p.z]
        else:
            s = m.data[::7]
            row.update(w=m.width, h=m.height, encoding=m.encoding, step=m.step,
                       n=len(m.data), mean=sum(s) / max(len(s), 1))
        out.write(json.dumps(row) + "\n")
    return f

subs = [rospy.Subscriber("/pred/out_img", Image, cb("out"), queue_size=200),
        rospy.Subscriber("/pred/orig_img", Image, cb("orig"), queue_size=200),
        rospy.Subscriber("/pred/odom", Odometry, cb("odom"), queue_size=200)]
end = time.monotonic() + 60
while not rospy.is_shutdown() and time.monotonic() < end and \
        any(s.get_num_connections() == 0 for s in subs):
    time.sleep(0.05)
print("listening", flush=True)
rospy.spin()
"""


# ----------------------------------------------------------------------------- the live node
@pytest.mark.slow
@needs_roscore
def test_live_node_publishes_at_30_hz(drive, tmp_path):
    # roscore on loopback, the node on simulated time, `rosbag play --clock` of the drive,
    # and a subscriber: /pred/out_img at 30 Hz (+-10%) over the steady part, 64x36 rgb8, on
    # the display grid, /pred/orig_img the delayed source frames, /pred/odom with each.
    _, bag = drive
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROS_")}
    env.update(ROS_MASTER_URI=f"http://127.0.0.1:{port}", ROS_IP="127.0.0.1",
               ROS_HOME=str(tmp_path / "ros_home"), ROS_LOG_DIR=str(tmp_path / "ros_log"),
               PYTHONUNBUFFERED="1")
    logs = {k: tmp_path / f"{k}.log" for k in ("roscore", "node", "listener", "play")}
    rows_path, stats_path = tmp_path / "rows.jsonl", tmp_path / "node_stats.json"
    procs: list[subprocess.Popen] = []
    files = []
    try:
        def start(name, cmd):
            f = open(logs[name], "w")
            files.append(f)
            procs.append(_start(cmd, env, f))
            return procs[-1]

        core = start("roscore", ["roscore", "-p", str(port)])
        master = xmlrpc.client.ServerProxy(env["ROS_MASTER_URI"])

        def master_up():
            try:
                return master.getPid("/test_ros")[0] == 1
            except OSError:
                return False

        _wait_for("roscore", master_up, [core], [logs["roscore"]], 30)
        master.setParam("/test_ros", "/use_sim_time", True)
        # The console script (its interrupt handlers): Ctrl-C stops the node with 130.
        node = start("node", [sys.executable, "-m", "jaxcomp.cli", "ros", "--preset",
                              "terrasentia",
                              "--size", f"{W}x{H}", "--inpaint", "none", "--fps", f"{FPS:g}",
                              "--delay-ms", "250", "--skip", "1", "--stats", str(stats_path)])
        # The listener connects while the node compiles.
        listener = start("listener", [SYS_PY, "-c", _LISTENER, str(rows_path)])
        _wait_for("jaxcomp ros", lambda: "jaxcomp ros: ready" in _tail(logs["node"], 10**6),
                  [core, node, listener], [logs[k] for k in ("roscore", "node", "listener")],
                  120)
        _wait_for("the listener", lambda: "listening" in _tail(logs["listener"]),
                  [node, listener], [logs["node"], logs["listener"]], 30)
        play = start("play", ["rosbag", "play", "--clock", "--hz", "200", "-q", str(bag)])
        play.wait(timeout=60)
        assert play.returncode == 0, _tail(logs["play"])
        time.sleep(0.3)
        for p in (listener, node):  # both at once, then each waited for
            os.killpg(p.pid, signal.SIGINT)
        for p in (listener, node):
            _stop(p, interrupt=False)
        assert node.returncode == 130, _tail(logs["node"])
        assert "Traceback" not in _tail(logs["node"], 10**6), _tail(logs["node"])
    finally:
        for p in reversed(procs):
            _stop(p)
        for f in files:
            f.close()

    rows = [json.loads(line) for line in rows_path.read_text().splitlines()]
    out = [r for r in rows if r["topic"] == "out"]
    orig = [r for r in rows if r["topic"] == "orig"]
    odom = [r for r in rows if r["topic"] == "odom"]
    assert len(out) > 60, _tail(logs["node"])
    assert len(orig) == len(out) and abs(len(odom) - len(out)) <= 1
    for r in out + orig:
        assert (r["w"], r["h"], r["encoding"], r["step"], r["n"]) == (W, H, "rgb8", 3 * W,
                                                                      3 * W * H)
    assert all(r["mean"] > 5 for r in out), "black frames published"
    # The rate, on the listener's wall clock, over the steady part (after the first 0.5 s,
    # before the last 0.3 s).
    wall = np.array([r["wall"] for r in out])
    steady = wall[(wall >= wall[0] + 0.5) & (wall <= wall[-1] - 0.3)]
    rate = (steady.size - 1) / (steady[-1] - steady[0])
    assert abs(rate - FPS) <= 0.1 * FPS, f"/pred/out_img at {rate:.2f} Hz"
    # Real stamps: display times on the grid t0 + k / fps from the first image, within the
    # drive; each orig_img is a source frame (one in 2 sent), at least 250 ms older.
    stamps = np.array([r["stamp"] for r in out]) / 1e9
    k = (stamps - T0) * FPS
    np.testing.assert_allclose(k, np.round(k), atol=1e-6)
    assert np.all(np.diff(stamps) > 0) and stamps[0] >= T0 + 0.25
    assert stamps[-1] <= T0 + (N - 1) / RATE + 0.5
    src = np.array([r["stamp"] for r in orig]) / 1e9
    i = (src - T0) * RATE
    np.testing.assert_allclose(i, np.round(i), atol=1e-6)
    assert set(np.round(i).astype(int) % 2) == {0}
    assert np.all(stamps - src >= 0.25 - 1e-6)
    stats = json.loads(stats_path.read_text())
    c = stats["counts"]
    assert c["frames"] == N and c["frames_sent"] == (N + 1) // 2 and c["published"] >= len(out)
    assert stats["mount_from"].startswith("/tf_static")
    assert stats["interrupted"] is True


# ----------------------------------------------------------------- deterministic: = replay
def _bag_messages(bag, ros):
    """[(receive time [s], role, rospy message)] in the bag's order, as rosbag play sends."""
    from rosbags.rosbag1 import Reader

    topics = PRESETS["terrasentia"].topics
    roles = {getattr(topics, r): r for r in ("image", "depth", "camera_info", "odom", "cmd",
                                             "tf_static")}
    out = []
    with Reader(bag) as r:
        for conn, t, raw in r.messages():
            cls = ros.classes[conn.msgtype.replace("/msg/", "/")]
            out.append((t / 1e9, roles[conn.topic], cls().deserialize(raw)))
    return out


def _drive_node(node, clock, messages, ticks):
    """Hands each message over at its receive time and steps the display at each tick."""
    j = 0
    for tau in ticks:
        while j < len(messages) and messages[j][0] <= tau + 1e-9:
            clock.sleep_until(messages[j][0])
            node.handle(messages[j][1], messages[j][2], messages[j][0])
            j += 1
        clock.sleep_until(tau)
        node.step(float(tau))


@needs_rospy
def test_node_on_a_simulated_clock_publishes_replays_frames(drive, ros, tmp_path):
    # The same bag, link (250 ms, skip 2) and graph: the node's messages on a SimClock carry
    # exactly the frames jaxcomp replay computes, at the same display times.
    from jaxcomp.apps.ros import NodeConfig, RosNode

    _, bag = drive
    settings = dict(preset="terrasentia", delay_ms=250.0, skip=2, fps=FPS,
                    graph=GraphSpec(inpaint="none"))
    want = {}

    def keep(df):
        if df.source_stamp is not None:
            want[round(df.time * 1e9)] = df

    stats = replay(ReplayConfig(**settings, bag=False, videos=False, score=False), bag,
                   tmp_path / "replay", progress=False, on_tick=keep)
    messages = _bag_messages(bag, ros)
    images = [m for m in messages if m[1] == "image"]
    ticks = images[0][0] + np.arange(stats["stream"]["ticks"]) / FPS
    published = []
    clock = SimClock(messages[0][0])
    # Replay's command window: its compiled display stage serves the node too.
    window = stats["graph"]["command_window"]
    node = RosNode(NodeConfig(**settings, command_window=window),
                   lambda key, msg: published.append((key, msg)), clock, ros=ros)
    try:
        _drive_node(node, clock, messages, ticks)
    finally:
        node.close()
    assert node.anchor == images[0][0] and node.mount_from.startswith("/tf_static")
    by = {k: [m for kk, m in published if kk == k] for k in ("out", "orig", "odom")}
    assert len(by["out"]) == len(by["orig"]) == len(by["odom"]) == len(want) > 60
    inv_bc = None
    moved = 0
    for out, orig, odom in zip(by["out"], by["orig"], by["odom"], strict=True):
        ns = out.header.stamp.to_nsec()
        df = want[ns]
        assert (out.width, out.height, out.encoding, out.step) == (W, H, "rgb8", 3 * W)
        np.testing.assert_array_equal(np.frombuffer(out.data, np.uint8).reshape(H, W, 3),
                                      df.image)
        np.testing.assert_array_equal(np.frombuffer(orig.data, np.uint8).reshape(H, W, 3),
                                      df.raw)
        assert orig.header.stamp.to_nsec() == round(df.source_stamp * 1e9)
        assert odom.header.stamp.to_nsec() == ns
        if inv_bc is None:
            inv_bc = np.linalg.inv(node.camera.T_base_camera)
        p = odom.pose.pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], (df.T_world_camera @ inv_bc)[:3, 3],
                                   atol=1e-9)
        moved += not np.array_equal(df.image, df.raw)
    assert moved > 0.9 * len(want)  # the frames are predictions, not the raw feed again


def test_bad_settings_are_one_line_usage_errors(capsys):
    # No ROS needed: the settings are checked (replay's checks of the shared ones) before it.
    from jaxcomp.apps.ros import NodeConfig
    from jaxcomp.cli import main

    with pytest.raises(ConfigError, match="no topic for image, camera_info, odom, cmd, depth"):
        NodeConfig()
    with pytest.raises(ConfigError, match="delay_ms"):
        NodeConfig(preset="terrasentia", delay_ms=-1.0)
    with pytest.raises(ConfigError, match="preset"):
        NodeConfig(preset="nosuchrobot")
    with pytest.raises(SystemExit) as e:
        main(["ros", "--fps", "0"])
    assert e.value.code == 2 and "--fps" in capsys.readouterr().err
    assert main(["ros", "--topics", "image=/cam"]) == 2
    err = capsys.readouterr().err.strip()
    assert "no topic for camera_info, odom, cmd, depth" in err and len(err.splitlines()) == 1


@needs_rospy
def test_no_master_and_stamps_off_the_clock_are_one_line(drive, ros, capsys, monkeypatch):
    from jaxcomp.apps.ros import NodeConfig, RosNode
    from jaxcomp.cli import main

    messages = _bag_messages(drive[1], ros)
    clock = SimClock(messages[0][0] + 1000.0)  # a bag played without --clock
    node = RosNode(NodeConfig(preset="terrasentia", graph=GraphSpec(inpaint="none")),
                   lambda *_: None, clock, ros=ros)
    try:
        with pytest.raises(JaxcompError, match=r"from ROS time: .*rosbag play --clock"):
            for _, role, msg in messages[:12]:
                node.handle(role, msg)
        assert node.runtime is None and node.anchor is None
    finally:
        node.close()
    monkeypatch.setenv("ROS_MASTER_URI", f"http://127.0.0.1:{_free_port()}")
    saved = list(sys.path)
    try:
        assert main(["ros", "--preset", "terrasentia"]) == 1
    finally:
        sys.path[:] = saved
    err = capsys.readouterr().err.strip()
    assert err.startswith("jaxcomp: error: no ROS master at") and len(err.splitlines()) == 1


@needs_rospy
def test_the_display_loop_stops_on_a_signal(ros, monkeypatch):
    # rospy's own handling is off (the node would stop and exit 0): the loop polls the flag
    # the console script's handlers set and raises Interrupted, so the command exits 130.
    from jaxcomp import interrupts
    from jaxcomp.apps.ros import NodeConfig, RosNode

    node = RosNode(NodeConfig(preset="terrasentia", graph=GraphSpec(inpaint="none")),
                   lambda *_: None, SimClock(0.0), ros=ros)
    passes = []

    def is_shutdown():  # a bounded loop without the fix
        passes.append(1)
        return len(passes) > 20

    monkeypatch.setattr(interrupts, "_pending", int(signal.SIGINT))
    try:
        with pytest.raises(interrupts.Interrupted) as e:
            node.spin(is_shutdown)
    finally:
        node.close()
    assert e.value.exit_status == 130 and len(passes) == 1


@needs_rospy
def test_an_unknown_terrain_is_refused_before_ros(tmp_path, capsys, monkeypatch):
    from jaxcomp.cli import main
    from jaxcomp.data.gains import Dynamics, GroupDynamics, write_dynamics

    dyn = write_dynamics(tmp_path / "d.json", Dynamics(
        {"default": GroupDynamics(1.0, 1.0), "loam": GroupDynamics(0.9, 0.9)}, "terrain"))
    monkeypatch.setenv("ROS_MASTER_URI", f"http://127.0.0.1:{_free_port()}")
    saved = list(sys.path)
    try:
        assert main(["ros", "--preset", "terrasentia", "--terrain", "clay", "--dynamics",
                     str(dyn)]) == 1
    finally:
        sys.path[:] = saved
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"jaxcomp: error: --terrain clay: {dyn} has no such group (it groups by "
                   "terrain: loam, and default); give one of them, or leave --terrain out for "
                   "default"]


@needs_rospy
def test_messages_pairing_and_link_order(ros):
    # The conversions of the message kinds the bag test does not send (raw Image colour,
    # TwistStamped), depth pairing out of phase, skip, and the link's order at one instant.
    import cv2

    from jaxcomp.apps.ros import _FRAME, _ODOM, NodeConfig, RosNode, _Plane
    from jaxcomp.data import rosbag_msgs as rm
    from jaxcomp.runtime.core import CameraModel

    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)

    def stamped(m, t):
        m.header.stamp = ros.rospy.Time(int(t), round((t % 1) * 1e9))
        return m

    def image(t, enc="bgr8"):
        m = stamped(ros.Image(), t)
        m.height, m.width, m.encoding, m.step = H, W, enc, 3 * W
        m.data = (rgb[:, :, ::-1] if enc == "bgr8" else rgb).tobytes()
        return m

    def depth(t, value):
        m = stamped(ros.Image(), t)
        d = np.full((H, W), value, np.float32)
        d[0, 0] = np.nan
        m.height, m.width, m.encoding, m.step, m.data = H, W, "32FC1", 4 * W, d.tobytes()
        return m

    np.testing.assert_array_equal(rm.decode_color(_Plane(image(1.0)), rm.IMAGE, "x"), rgb)
    png = ros.CompressedImage(format="png", data=cv2.imencode(".png", rgb[:, :, ::-1])[1]
                              .tobytes())
    np.testing.assert_array_equal(rm.decode_color(_Plane(png), rm.COMPRESSED_IMAGE, "x"), rgb)
    tw = ros.TwistStamped()
    tw.twist.linear.x, tw.twist.angular.z = 0.7, -0.2
    assert rm.twist_values(tw, rm.TWIST_STAMPED) == (0.7, -0.2)

    node = RosNode(NodeConfig(preset="terrasentia", skip=1, delay_ms=100.0), lambda *_: None,
                   SimClock(0.0), ros=ros)
    node.camera = CameraModel(W, H, np.eye(3), np.eye(4))
    # Depth 4 ms after each image, except the third image's (30 ms late: no depth).
    feed = []
    for i in range(5):
        t = 10.0 + 0.1 * i
        feed.append((t, "image", image(t)))
        feed.append((t + (0.03 if i == 2 else 0.004), "depth", depth(t + (0.03 if i == 2
                                                                          else 0.004), 1 + i)))
    for recv, role, m in sorted(feed, key=lambda x: x[0]):
        node._process(role, m, m._type, recv, _stamp(m))
    c = node.counts
    assert (c["frames"], c["no_depth"], c["frames_skipped"], c["frames_sent"]) == (4, 1, 2, 2)
    events = node._link.pop_until(float("inf"))
    assert [e[1] for e in events] == [_FRAME, _FRAME]
    frames = [e[2] for e in events]
    assert [f.index for f in frames] == [0, 2] and [f.stamp for f in frames] == [10.0, 10.3]
    # A frame arrives delay_ms after its depth completed it; its depth is its own (1 + i).
    assert [round(e[0], 6) for e in events] == [10.104, 10.404]
    assert [float(f.depth[1, 1]) for f in frames] == [1.0, 4.0] and frames[0].depth[0, 0] == 0
    np.testing.assert_array_equal(frames[1].rgb, rgb)
    # At one instant odometry goes first, whatever the order it was pushed in.
    node._link.push(5.0, _FRAME, "f")
    node._link.push(5.0, _ODOM, "o")
    assert [e[2] for e in node._link.pop_until(5.0)] == ["o", "f"]
    node.close()


def _stamp(m):
    return (m.header.stamp.secs * 1_000_000_000 + m.header.stamp.nsecs) / 1e9

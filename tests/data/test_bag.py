"""Rosbag extraction (``jaxcomp extract``), bag writing (``jaxcomp bag``) and bad-input errors."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from jaxcomp.cli import main
from jaxcomp.data.bag import (
    PRESETS,
    TERRASENTIA_NODE_MATRIX,
    terrasentia_T_base_camera,
    write_bag,
)
from jaxcomp.data.sequence import SequenceMeta, SequenceWriter, load_sequence
from tests.helpers.bagtools import (
    T_BASE_CAMERA,
    TOPICS,
    BagSpec,
    H,
    K,
    T_odom_base,
    W,
    depth_image,
    rgb_image,
    write_test_bag,
)

POSE_TOL = 1e-4  # chord error of interpolating a 50 Hz circle linearly is ~2e-5 m


def _extract(bag: Path, out: Path, *extra: str) -> int:
    return main(["extract", str(bag), "--out", str(out), "--preset", "terrasentia", *extra])


def _check_sequence(seq_dir: Path, truth, *, rgb_exact=True, depth=True):
    seq = load_sequence(seq_dir)
    assert len(seq) == len(truth.times)
    np.testing.assert_allclose(seq.timestamps, truth.times, rtol=0, atol=1e-6)
    np.testing.assert_allclose(seq.poses, truth.T_world_camera, atol=POSE_TOL)
    np.testing.assert_allclose(seq.meta.K, K)
    assert (seq.meta.width, seq.meta.height) == (W, H)
    for i in range(len(seq)):
        if rgb_exact:
            np.testing.assert_array_equal(seq.rgb(i), truth.rgb[i])
        else:
            # Within JPEG error: the bag's JPEG plus one re-encode may cost at most about twice
            # one quality-95 JPEG pass.
            err = np.abs(seq.rgb(i).astype(int) - truth.rgb[i].astype(int)).mean()
            one = np.abs(_jpeg_once(truth.rgb[i]).astype(int) - truth.rgb[i].astype(int)).mean()
            assert err <= 2.0 * one + 0.5, f"frame {i}: JPEG error {err:.2f} (one pass {one:.2f})"
        if depth:
            np.testing.assert_array_equal(seq.depth(i), truth.depth[i])
    assert seq.has_depth == depth
    # Each frame's command is the last one issued at or before its stamp (zero-order hold).
    k = np.searchsorted(truth.cmd_times, truth.times + 1e-9, side="right") - 1
    np.testing.assert_allclose(seq.frame_commands, truth.cmd_values[k])
    ct, cv = seq.commands()
    np.testing.assert_allclose(ct, truth.cmd_times, atol=1e-6)
    np.testing.assert_allclose(cv, truth.cmd_values)
    return seq


def _jpeg_once(rgb: np.ndarray) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1]


# ------------------------------------------------------------------------------------------
# The TerraSentia camera mount


def test_terrasentia_mount_maps_optical_axes_to_a_forward_camera():
    M = np.asarray(TERRASENTIA_NODE_MATRIX)
    assert abs(np.linalg.norm(M[1, :3]) - 1) > 1e-5, "the node's matrix is not a rotation"
    T = terrasentia_T_base_camera()
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    # p_base = T_base_camera p_cam: the optical axes in base coordinates.
    x_opt, y_opt, z_opt = R[:, 0], R[:, 1], R[:, 2]
    assert z_opt[0] > 0.99 and z_opt[2] < 0, "optical z must look forward (+x), pitched down"
    assert y_opt[2] < -0.99, "optical y (down) must map to base -z"
    assert x_opt[1] < -0.99, "optical x (right) must map to base -y"
    # The camera sits ahead of, left of and above base_link.
    np.testing.assert_allclose(T[:3, 3], [0.160, 0.060, 0.255], atol=2e-3)
    # Read the other way round, the node's matrix would look sideways (base -y): rejected.
    assert M[:3, 2] @ np.array([0, -1, 0]) > 0.99
    np.testing.assert_allclose(np.asarray(PRESETS["terrasentia"].T_base_camera), T)


# ------------------------------------------------------------------------------------------
# Extraction


def test_extract_ros1_png_depth_tf_chain(tmp_path):
    bag = tmp_path / "run1.bag"
    truth = write_test_bag(bag, BagSpec(n=5))
    assert _extract(bag, tmp_path / "out") == 0
    seq = _check_sequence(tmp_path / "out" / "run1", truth)
    # T_base_camera chained through the intermediate tf_static frame, not the preset.
    np.testing.assert_allclose(seq.meta.T_base_camera, T_BASE_CAMERA, atol=1e-12)
    assert seq.meta.source["T_base_camera_from"].startswith("/tf_static")
    assert not list((tmp_path / "out").glob("*partial*"))


@pytest.mark.parametrize(
    "color, depth, cmd, ros2, storage",
    [
        ("rgb8", "16UC1", "twist", False, None),
        ("bgr8", "32FC1", "twist_stamped", True, "sqlite3"),
        ("rgba8", None, "twist", True, "mcap"),
        ("bgra8", "16UC1", "twist", False, None),
        ("mono8", None, "twist", True, "sqlite3"),
        ("jpeg", "32FC1", "twist", True, "mcap"),
    ],
)
def test_extract_encodings(tmp_path, color, depth, cmd, ros2, storage):
    name = f"b_{color}"
    bag = tmp_path / (name if ros2 else name + ".bag")
    truth = write_test_bag(bag, BagSpec(n=3, color=color, depth=depth, cmd=cmd), ros2, storage)
    if color == "mono8":
        truth.rgb = [np.repeat(r[:, :, :1], 3, axis=2) for r in truth.rgb]
    assert _extract(bag, tmp_path / "out") == 0
    seq = _check_sequence(tmp_path / "out" / name, truth, rgb_exact=color != "jpeg",
                          depth=depth is not None)  # fmt: skip
    if color == "jpeg":
        assert seq.meta.source["command_clock"] == "receive time (Twist has no header)"
        assert Path(seq.path / "frames.csv").read_text().count(".jpg") == 3
    if cmd == "twist_stamped":
        assert seq.meta.source["command_clock"] == "header stamp"


def test_rate_keeps_nearest_frame_per_tick(tmp_path):
    bag = tmp_path / "r.bag"
    truth = write_test_bag(bag, BagSpec(n=13, rate=30.0, depth=None))
    assert _extract(bag, tmp_path / "all") == 0
    assert len(load_sequence(tmp_path / "all" / "r")) == 13
    assert _extract(bag, tmp_path / "ten", "--rate", "10") == 0
    seq = load_sequence(tmp_path / "ten" / "r")
    np.testing.assert_allclose(seq.timestamps, truth.times[::3], atol=1e-6)
    assert seq.meta.rate_hz == 10.0


def test_K_flag_without_camera_info_and_T_flag(tmp_path):
    bag = tmp_path / "k.bag"
    truth = write_test_bag(bag, BagSpec(n=3, camera_info=False, tf_static=False))
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    tjson = tmp_path / "T.json"
    tjson.write_text(json.dumps(T.tolist()))
    K4 = f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"
    assert _extract(bag, tmp_path / "a", "--K", K4, "--T-base-camera", str(tjson)) == 0
    seq = load_sequence(tmp_path / "a" / "k")
    np.testing.assert_allclose(seq.meta.K, K)
    np.testing.assert_allclose(seq.meta.T_base_camera, T)
    np.testing.assert_allclose(seq.poses, T_odom_base(truth.times - 1000.0) @ T, atol=POSE_TOL)
    # No tf_static and no flag: the preset's mount; 16 numbers as a flag also work.
    assert _extract(bag, tmp_path / "b", "--K", *map(str, K.ravel())) == 0
    seq = load_sequence(tmp_path / "b" / "k")
    np.testing.assert_allclose(seq.meta.T_base_camera, terrasentia_T_base_camera())
    assert _extract(bag, tmp_path / "c", "--K", K4, "--T-base-camera", *map(str, T.ravel())) == 0
    np.testing.assert_allclose(load_sequence(tmp_path / "c" / "k").meta.T_base_camera, T)


def test_distortion_refused_unless_rectified_or_ignored(tmp_path, capsys):
    bag = tmp_path / "d.bag"
    raw = {"image": "/cam/image_raw/compressed", "camera_info": "/cam/camera_info"}
    write_test_bag(bag, BagSpec(n=2, D=(0.1, 0, 0, 0, 0), topics=raw, depth=None))
    args = ["--topics", "image=/cam/image_raw/compressed", "camera_info=/cam/camera_info"]
    assert _extract(bag, tmp_path / "o", *args) == 1
    err = capsys.readouterr().err
    assert "/cam/camera_info" in err and "distortion" in err
    assert _extract(bag, tmp_path / "o", *args, "--ignore-distortion") == 0
    # The preset's rectified image topic: the same distortion is accepted.
    bag2 = tmp_path / "d2.bag"
    write_test_bag(bag2, BagSpec(n=2, D=(0.1, 0, 0, 0, 0), depth=None))
    assert _extract(bag2, tmp_path / "o") == 0


def test_auto_detected_topics_without_preset(tmp_path):
    bag = tmp_path / "auto.bag"
    truth = write_test_bag(bag, BagSpec(n=3))
    assert main(["extract", str(bag), "--out", str(tmp_path / "o")]) == 0
    _check_sequence(tmp_path / "o" / "auto", truth)


def test_parallel_bags(tmp_path):
    truths = {}
    for name in ("p1", "p2"):
        truths[name] = write_test_bag(tmp_path / f"{name}.bag", BagSpec(n=2, t0=500.0))
    bags = [str(tmp_path / f"{n}.bag") for n in truths]
    assert main(["extract", *bags, "--out", str(tmp_path / "o"), "--preset", "terrasentia",
                 "--jobs", "2"]) == 0  # fmt: skip
    for name, truth in truths.items():
        _check_sequence(tmp_path / "o" / name, truth)


# ------------------------------------------------------------------------------------------
# Bad input: one line naming the file/topic/frame, exit 1, no sequence left behind


def _fails(capsys, bag: Path, out: Path, *needles: str, extra: tuple[str, ...] = ()) -> str:
    assert _extract(bag, out, *extra) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("jaxcomp: error: "), err
    for n in needles:
        assert n in err, f"{n!r} not in {err!r}"
    assert not (out / bag_name(bag)).exists()
    assert not list(out.glob("*partial*"))  # glob of a missing directory is empty too
    return err


def bag_name(bag: Path) -> str:
    return bag.stem if bag.suffix == ".bag" else bag.name


def test_corrupt_and_truncated_bags(tmp_path, capsys):
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 8)
    _fails(capsys, junk, tmp_path / "o", "junk.bag")
    good = tmp_path / "good.bag"
    write_test_bag(good, BagSpec(n=3))
    cut = tmp_path / "cut.bag"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    _fails(capsys, cut, tmp_path / "o", "cut.bag")
    # A ROS 2 bag whose database is truncated.
    r2 = tmp_path / "r2"
    write_test_bag(r2, BagSpec(n=3), ros2=True)
    db = next(r2.glob("*.db3"))
    db.write_bytes(db.read_bytes()[:3000])
    _fails(capsys, r2, tmp_path / "o", "r2")


def test_missing_required_topic_lists_bag_topics(tmp_path, capsys):
    bag = tmp_path / "m.bag"
    write_test_bag(bag, BagSpec(n=2, topics={"odom": "/other/odom"}))
    err = _fails(capsys, bag, tmp_path / "o", TOPICS.odom, "/other/odom", "m.bag")
    assert TOPICS.image in err  # the list of topics the bag has


def test_missing_camera_info_without_K(tmp_path, capsys):
    bag = tmp_path / "ci.bag"
    write_test_bag(bag, BagSpec(n=2, camera_info=False))
    _fails(capsys, bag, tmp_path / "o", TOPICS.camera_info, "--K")


@pytest.mark.parametrize("color, depth, needle", [("yuv422", "32FC1", "yuv422"),
                                                  ("png", "8UC3", "8UC3")])  # fmt: skip
def test_unsupported_encoding(tmp_path, capsys, color, depth, needle):
    bag = tmp_path / "enc.bag"
    write_test_bag(bag, BagSpec(n=2, color=color, depth=depth))
    _fails(capsys, bag, tmp_path / "o", needle, "unsupported", "enc.bag")


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_pose(tmp_path, capsys, value):
    bag = tmp_path / "pose.bag"
    write_test_bag(bag, BagSpec(n=2, bad_pose_at=3, bad_pose_value=value))
    _fails(capsys, bag, tmp_path / "o", TOPICS.odom, "non-finite", "message 3")


def test_image_stamps_out_of_order(tmp_path, capsys):
    bag = tmp_path / "ooo.bag"
    write_test_bag(bag, BagSpec(n=4, image_stamp_swap=1))
    _fails(capsys, bag, tmp_path / "o", TOPICS.image, "out of order", "message 2")


def test_undecodable_image_leaves_no_sequence(tmp_path, capsys):
    # Fails in the second pass, after frames were written: the partial directory must go.
    bag = tmp_path / "bad.bag"
    write_test_bag(bag, BagSpec(n=4, color="jpeg", corrupt_image_at=2))
    _fails(capsys, bag, tmp_path / "o", "frame 2", TOPICS.image)
    assert list((tmp_path / "o").iterdir()) == []


# ------------------------------------------------------------------------------------------
# Writing bags and the round trip sequence -> bag -> sequence


def _make_sequence(path: Path, rgb_format: str = "png", n: int = 4) -> Path:
    meta = SequenceMeta(
        name=path.name, stage="middle", rate_hz=16.0, width=W, height=H, K=K,
        depth_scale=1000.0, depth_range=(0.2, 20.0), T_base_camera=T_BASE_CAMERA,
    )  # fmt: skip
    times = 1.7e9 + np.arange(n) / 16.0
    poses = T_odom_base(np.arange(n) / 16.0) @ T_BASE_CAMERA
    with SequenceWriter(path, meta, rgb_format=rgb_format) as w:
        for c in range(3 * n):
            w.add_command(times[0] - 0.01 + c / 48.0, 0.1 * c, -0.05 * c)
        for i in range(n):
            k = int(np.floor((times[i] - times[0] + 0.01) * 48.0 + 1e-9))
            w.add_frame(times[i], rgb_image(i), depth_image(i), poses[i], 0.1 * k, -0.05 * k)
    return path


@pytest.mark.parametrize("ros2, storage, fmt", [(False, "sqlite3", "png"), (True, "sqlite3", "png"),
                                                (True, "mcap", "jpg")])  # fmt: skip
def test_round_trip_sequence_bag_sequence(tmp_path, ros2, storage, fmt):
    src = _make_sequence(tmp_path / "src", fmt)
    bag = tmp_path / ("rt" if ros2 else "rt.bag")
    args = ["bag", str(src), "--out", str(bag)] + (["--ros2", "--storage", storage] if ros2 else [])
    assert main(args) == 0
    assert _extract(bag, tmp_path / "o") == 0
    a, b = load_sequence(src), load_sequence(tmp_path / "o" / "rt")
    assert len(a) == len(b)
    np.testing.assert_allclose(b.timestamps, a.timestamps, rtol=0, atol=1e-6)
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-6)
    np.testing.assert_allclose(b.meta.K, a.meta.K)
    np.testing.assert_allclose(b.meta.T_base_camera, a.meta.T_base_camera, atol=1e-9)
    np.testing.assert_allclose(b.frame_commands, a.frame_commands)
    for x, y in zip(a.commands(), b.commands(), strict=True):
        np.testing.assert_allclose(y, x, atol=1e-6)
    for i in range(len(a)):
        np.testing.assert_array_equal(b.depth(i), a.depth(i))
        if fmt == "png":
            np.testing.assert_array_equal(b.rgb(i), a.rgb(i))
        else:
            # The bag carries the JPEG bytes; extraction re-encodes once (quality 95).
            err = np.abs(b.rgb(i).astype(int) - a.rgb(i).astype(int)).mean()
            one = np.abs(_jpeg_once(a.rgb(i)).astype(int) - a.rgb(i).astype(int)).mean()
            assert err <= one + 0.5, f"frame {i}: JPEG error {err:.2f} (one pass {one:.2f})"


def test_write_bag_refuses_existing_output(tmp_path):
    src = _make_sequence(tmp_path / "src", n=2)
    out = tmp_path / "x.bag"
    out.write_bytes(b"keep")
    assert main(["bag", str(src), "--out", str(out)]) == 1
    assert out.read_bytes() == b"keep"
    assert write_bag(src, out, overwrite=True) == out
    assert not list(tmp_path.glob(".x.bag.partial-*"))


_ROSBAG_PROBE = r"""
import json, sys, rosbag
b = rosbag.Bag(sys.argv[1])
info = b.get_type_and_topic_info()
print(json.dumps({t: [v.msg_type, v.message_count] for t, v in info.topics.items()}))
first = None
n = 0
for topic, msg, t in b.read_messages():  # deserialises every message with genpy
    n += 1
    if topic == sys.argv[2] and first is None:
        first = [msg.format, len(msg.data), msg.header.stamp.to_sec()]
    if topic == "/tf_static":
        tf = msg.transforms[0]
        assert (tf.header.frame_id, tf.child_frame_id) == ("base_link",
                                                           "zed2_left_camera_optical_frame")
print(json.dumps(first))
print(n)
"""


def test_ros1_bag_opens_in_debian_rosbag(tmp_path):
    probe = subprocess.run(["/usr/bin/python3", "-c", "import rosbag"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip("/usr/bin/python3 cannot import rosbag: apt-get install -y python3-rosbag")
    src = _make_sequence(tmp_path / "src", n=3)
    bag = write_bag(src, tmp_path / "deb.bag")
    res = subprocess.run(["/usr/bin/python3", "-c", _ROSBAG_PROBE, str(bag), TOPICS.image],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert res.returncode == 0, res.stderr
    lines = res.stdout.strip().splitlines()
    topics = json.loads(lines[0])
    assert topics[TOPICS.image] == ["sensor_msgs/CompressedImage", 3]
    assert topics[TOPICS.depth] == ["sensor_msgs/Image", 3]
    assert topics[TOPICS.camera_info] == ["sensor_msgs/CameraInfo", 3]
    assert topics[TOPICS.odom] == ["nav_msgs/Odometry", 3]
    assert topics[TOPICS.cmd] == ["geometry_msgs/Twist", 9]
    assert topics["/tf_static"] == ["tf2_msgs/TFMessage", 1]
    fmt, size, stamp = json.loads(lines[1])
    assert int(lines[2]) == 22
    assert "png" in fmt and size == (src / "rgb" / "000000.png").stat().st_size
    assert stamp == pytest.approx(load_sequence(src).timestamps[0], abs=1e-6)
    if shutil.which("rosbag"):
        info = subprocess.run(["rosbag", "info", str(bag)], capture_output=True, text=True,
                              timeout=60)  # fmt: skip
        assert info.returncode == 0, info.stderr
        assert "messages:    22" in info.stdout.replace("\t", " ")
        assert TOPICS.odom in info.stdout and "tf2_msgs/TFMessage" in info.stdout


def test_png_payload_in_bag_is_the_sequence_file(tmp_path):
    # CompressedImage carries the rgb file itself: decoding it gives the sequence's pixels.
    src = _make_sequence(tmp_path / "src", n=2)
    from rosbags.highlevel import AnyReader

    bag = write_bag(src, tmp_path / "p.bag")
    with AnyReader([bag]) as r:
        conns = [c for c in r.connections if c.topic == TOPICS.image]
        _, _, raw = next(r.messages(connections=conns))
        msg = r.deserialize(raw, conns[0].msgtype)
    rgb = cv2.imdecode(np.asarray(msg.data), cv2.IMREAD_COLOR)[:, :, ::-1]
    np.testing.assert_array_equal(rgb, load_sequence(src).rgb(0))


def test_robot_geometry_from_the_preset_or_the_options(tmp_path, capsys):
    """The TerraSentia preset writes its wheel geometry (sequence.json's robot block, read by
    --attitude ground); --wheelbase/--track override it; one without the other is refused;
    without a preset none is written."""
    bag = tmp_path / "r.bag"
    write_test_bag(bag, BagSpec(n=2, depth=None))
    assert _extract(bag, tmp_path / "a") == 0
    r = load_sequence(tmp_path / "a" / "r").meta.robot
    assert (r.wheelbase_m, r.track_m) == (0.29, 0.26)
    assert _extract(bag, tmp_path / "b", "--wheelbase", "0.5", "--track", "0.4") == 0
    r = load_sequence(tmp_path / "b" / "r").meta.robot
    assert (r.wheelbase_m, r.track_m) == (0.5, 0.4)
    capsys.readouterr()
    assert _extract(bag, tmp_path / "c", "--wheelbase", "0.5") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "wheelbase and track together" in err[0], err
    assert main(["extract", str(bag), "--out", str(tmp_path / "d"), "--topics",
                 *(f"{k}={getattr(TOPICS, k)}" for k in ("image", "camera_info", "odom",
                                                         "cmd"))]) == 0
    assert load_sequence(tmp_path / "d" / "r").meta.robot is None

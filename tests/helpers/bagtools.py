"""Small synthetic ROS 1/2 bags for the extraction tests, with their ground truth.

A robot drives a circle of radius ``RADIUS`` at yaw rate ``YAW_RATE`` (so odometry is known in
closed form at any time); a 64x48 camera publishes colour and depth at ``rate`` Hz, odometry
comes at ``odom_rate`` Hz with a phase offset (so poses must be interpolated), and commands at
20 Hz. Messages are built with rosbags' typestores through ``jaxcomp.data.rosbag_msgs``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from jaxcomp.data.bag import PRESETS
from jaxcomp.data.poses import pose_from_tq
from jaxcomp.data.rosbag_msgs import (
    CAMERA_INFO,
    COMPRESSED_IMAGE,
    IMAGE,
    ODOMETRY,
    TF_MESSAGE,
    TWIST,
    TWIST_STAMPED,
    MessageFactory,
)

W, H = 64, 48
K = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])
RADIUS = 4.0
YAW_RATE = 0.3  # rad/s
TOPICS = PRESETS["terrasentia"].topics

# base_link -> camera_center -> optical frame, so tf_static must be chained.
T_BASE_CENTER = pose_from_tq(np.array([0.16, 0.0, 0.25]), np.array([0.0, 0.0, 0.0, 1.0]))
# Optical (x right, y down, z forward) in a REP 103 body frame, pitched 0.1 rad down.
_c, _s = np.cos(0.1), np.sin(0.1)
_R_pitch = np.array([[_c, 0, _s], [0, 1, 0], [-_s, 0, _c]])
_R_opt = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_CENTER_OPTICAL = np.eye(4)
T_CENTER_OPTICAL[:3, :3] = _R_pitch @ _R_opt
T_CENTER_OPTICAL[:3, 3] = [0.0, 0.06, 0.0]
T_BASE_CAMERA = T_BASE_CENTER @ T_CENTER_OPTICAL


def T_odom_base(t: np.ndarray) -> np.ndarray:
    """(N, 4, 4) base pose on the circle at times t (s, relative to the bag start)."""
    t = np.asarray(t, dtype=np.float64)
    th = YAW_RATE * t
    yaw = th + np.pi / 2
    pos = np.stack([RADIUS * np.cos(th), RADIUS * np.sin(th), 0.05 * np.sin(t)], axis=-1)
    q = np.stack([np.zeros_like(t), np.zeros_like(t), np.sin(yaw / 2), np.cos(yaw / 2)], -1)
    return pose_from_tq(pos, q)


def rgb_image(i: int) -> np.ndarray:
    """(H, W, 3) uint8 frame i: smooth gradients plus a moving square (JPEG-friendly)."""
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.stack([(xx * 4 + i * 10) % 256, (yy * 5) % 256, (xx + yy + 30 * i) % 256], -1)
    img[10:20, 5 + i % 40: 15 + i % 40] = (255, 255, 0)
    return img.astype(np.uint8)


def depth_image(i: int) -> np.ndarray:
    """(H, W) float32 metres on a millimetre grid, with a few unknown (0) pixels."""
    yy, xx = np.mgrid[0:H, 0:W]
    d = (1000 + 37 * xx + 11 * yy + 50 * i).astype(np.float32) / np.float32(1000.0)
    d[0, :5] = 0.0
    return d


@dataclass
class BagSpec:
    """What to put into a test bag."""

    n: int = 5
    rate: float = 10.0
    t0: float = 1000.0  # bag start, seconds on the ROS clock
    color: str = "png"  # png | jpeg (CompressedImage) or an Image encoding (rgb8, bgr8, ...)
    depth: str | None = "32FC1"  # 32FC1 | 16UC1 | None, or another (unsupported) encoding
    odom_rate: float = 50.0
    odom_phase: float = 0.004  # odometry stamps are offset from image stamps by this (s)
    cmd: str = "twist"  # twist | twist_stamped
    camera_info: bool = True
    D: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    tf_static: bool = True
    topics: dict[str, str] = field(default_factory=dict)  # role -> topic overrides
    image_stamp_swap: int | None = None  # swap stamps of images k and k+1 (out of order)
    bad_pose_at: int | None = None  # odometry message index with a non-finite pose
    bad_pose_value: float = float("nan")
    corrupt_image_at: int | None = None  # CompressedImage index with garbage payload

    def topic(self, role: str) -> str:
        return self.topics.get(role, getattr(TOPICS, role))


@dataclass
class Truth:
    """Ground truth of a test bag: frames at image stamps (seconds, absolute)."""

    times: np.ndarray
    rgb: list[np.ndarray]
    depth: list[np.ndarray]
    T_world_camera: np.ndarray
    cmd_times: np.ndarray
    cmd_values: np.ndarray


def _color_payload(fac: MessageFactory, spec: BagSpec, ns: int, rgb: np.ndarray):
    frame = "zed2_left_camera_optical_frame"
    if spec.color in ("png", "jpeg"):
        ext = ".png" if spec.color == "png" else ".jpg"
        params = [cv2.IMWRITE_JPEG_QUALITY, 95] if ext == ".jpg" else []
        ok, buf = cv2.imencode(ext, rgb[:, :, ::-1], params)
        assert ok
        return COMPRESSED_IMAGE, fac.compressed_image(ns, frame, buf.tobytes(), spec.color)
    enc = spec.color
    arr = {
        "rgb8": rgb,
        "bgr8": rgb[:, :, ::-1],
        "rgba8": np.concatenate([rgb, np.full((H, W, 1), 7, np.uint8)], -1),
        "bgra8": np.concatenate([rgb[:, :, ::-1], np.full((H, W, 1), 7, np.uint8)], -1),
        "mono8": rgb[:, :, 0],
    }.get(enc, rgb)
    return IMAGE, fac.image(ns, frame, arr, enc)


def write_test_bag(path: Path, spec: BagSpec, ros2: bool = False, storage: str = "sqlite3"):
    """Writes a bag at ``path`` (a .bag file, or a directory for ROS 2) and returns its Truth."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    fac = MessageFactory(ros2)
    if ros2:
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=Writer2.VERSION_LATEST, storage_plugin=plugin)
    else:
        writer = Writer1(path)
    rel = np.arange(spec.n) / spec.rate + 0.05  # images start after odometry and commands
    stamps = spec.t0 + rel
    msgs: list[tuple[int, str, object]] = []  # (receive ns, topic, msg)

    def ns_of(t: float) -> int:
        return round(t * 1e9)

    img_stamps = stamps.copy()
    if spec.image_stamp_swap is not None:
        k = spec.image_stamp_swap
        img_stamps[[k, k + 1]] = img_stamps[[k + 1, k]]
    rgbs, depths = [], []
    for i, t in enumerate(stamps):
        ns = ns_of(t)
        rgb = rgb_image(i)
        rgbs.append(rgb)
        mt, m = _color_payload(fac, spec, ns_of(img_stamps[i]), rgb)
        if spec.corrupt_image_at == i:
            m.data = np.frombuffer(b"\xff\xd8garbage-not-a-jpeg", np.uint8)
        msgs.append((ns, spec.topic("image"), m))
        d = depth_image(i)
        depths.append(d)
        if spec.depth is not None:
            frame = "zed2_left_camera_optical_frame"
            if spec.depth == "32FC1":
                dd = np.where(d > 0, d, np.float32(np.nan)).astype(np.float32)
                dd[1, 0] = np.inf
                dm = fac.image(ns, frame, dd, "32FC1")
                depths[-1] = d.copy()
                depths[-1][1, 0] = 0.0
            elif spec.depth == "16UC1":
                dm = fac.image(ns, frame, np.round(d * 1000).astype(np.uint16), "16UC1")
            else:
                dm = fac.image(ns, frame, d, spec.depth)
            msgs.append((ns + 1000, spec.topic("depth"), dm))
        if spec.camera_info:
            msgs.append(
                (ns, spec.topic("camera_info"),
                 fac.camera_info(ns, "zed2_left_camera_optical_frame", K, W, H, np.array(spec.D)))
            )  # fmt: skip
    odo_rel = np.arange(0.0, rel[-1] + 0.2, 1.0 / spec.odom_rate) + spec.odom_phase
    odo = T_odom_base(odo_rel)
    for j, tr in enumerate(odo_rel):
        T = odo[j].copy()
        if spec.bad_pose_at == j:
            T[0, 3] = spec.bad_pose_value
        ns = ns_of(spec.t0 + tr)
        msgs.append((ns, spec.topic("odom"), fac.odometry(ns, "odom", "base_link", T)))
    cmd_rel = np.arange(0.0, rel[-1] + 0.2, 0.05)
    k = np.arange(cmd_rel.size)
    cmd_vals = np.stack([0.5 + 0.01 * k, 0.3 - 0.02 * k], -1)
    for j, tr in enumerate(cmd_rel):
        ns = ns_of(spec.t0 + tr)
        v, w = cmd_vals[j]
        if spec.cmd == "twist":
            msgs.append((ns, spec.topic("cmd"), fac.twist(v, w)))
        else:
            # The header stamp is the command time; the receive time lags it by 3 ms.
            m = fac.twist_stamped(ns, "base_link", v, w)
            msgs.append((ns + 3_000_000, spec.topic("cmd"), m))
    if spec.tf_static:
        t0 = ns_of(spec.t0)
        msgs.append((t0, "/tf_static", fac.tf_message([
            (t0, "base_link", "zed2_camera_center", T_BASE_CENTER),
            (t0, "zed2_camera_center", "zed2_left_camera_optical_frame", T_CENTER_OPTICAL),
        ])))  # fmt: skip
    msgs.sort(key=lambda m: m[0])
    types = {}
    for _, topic, m in msgs:
        types.setdefault(topic, m.__msgtype__)
    writer.open()
    conns = {}
    for topic, mt in types.items():
        conns[topic] = writer.add_connection(topic, mt, typestore=fac.ts)
    for ns, topic, m in msgs:
        writer.write(conns[topic], ns, fac.serialize(m))
    writer.close()
    t_rel = stamps - spec.t0
    return Truth(
        times=stamps,
        rgb=rgbs,
        depth=depths,
        T_world_camera=T_odom_base(t_rel) @ T_BASE_CAMERA,
        cmd_times=spec.t0 + cmd_rel,
        cmd_values=cmd_vals,
    )


__all__ = [
    "BagSpec",
    "Truth",
    "write_test_bag",
    "T_odom_base",
    "T_BASE_CAMERA",
    "K",
    "W",
    "H",
    "TOPICS",
    "CAMERA_INFO",
    "ODOMETRY",
    "TWIST",
    "TWIST_STAMPED",
    "TF_MESSAGE",
]

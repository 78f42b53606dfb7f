"""Rosbag extraction to ``jaxcomp-sequence/1`` and writing sequences back out as bags.

Extraction (:func:`extract_bag`) reads ROS 1 ``.bag`` files and ROS 2 bag directories (sqlite3 or
mcap storage) through ``rosbags.highlevel.AnyReader`` in two streaming passes, so a 50 GB bag
never has to fit in memory:

* **Pass 1** iterates the image, depth, camera_info, odometry, command and ``/tf_static`` topics,
  keeping only small things: image/depth header stamps (encodings are checked here, images are
  not decoded), odometry poses, commands, the first camera_info and the static transforms.
* **Sync.** A frame is one colour image, stamped with the image's own header stamp (images are
  never interpolated). It is kept when

  - odometry samples exist on both sides of the stamp (or exactly at it), at most
    ``odom_max_gap_s`` (default 0.2 s) apart; the base pose is interpolated between them
    (linear in translation, slerp in rotation);
  - if a depth topic is used, a depth image has a stamp within ``sync_tolerance_s`` (default
    10 ms, a third of a 30 Hz frame period) of the image stamp: the nearest one is taken;
  - at least one command was issued at or before the stamp: a frame's (v, omega) is the last
    command issued at or before it (zero-order hold, the command "in effect").

  With ``rate_hz`` set, of the synced frames only the one nearest each tick ``t0 + k / rate_hz``
  of a clock started at the first synced frame is kept (each frame at most once).
* **Pass 2** iterates the image and depth topics again, decodes only the chosen messages and
  writes each frame as soon as its colour and depth images have both been seen (a small buffer
  absorbs the arrival skew between the two topics). The :class:`SequenceWriter` writes into a
  ``.partial-*`` directory and renames it at the end, so a killed run never leaves a sequence
  that looks complete.

**Two clocks.** ``geometry_msgs/Twist`` has no header, so commands take the bag's *receive*
time, while images, depth and odometry carry their *header* stamps (sensor time).
``TwistStamped`` commands use their header stamp. On a robot whose recorder and sensors share
the clock this differs only by transport latency (milliseconds), but it mixes two clocks.

**Poses.** ``T_world_camera = T_odom_base(t) @ T_base_camera``, with world = the odometry's
frame. ``T_base_camera`` is taken, in this order of precedence, from

1. an explicit ``T_base_camera`` (the ``--T-base-camera`` flag);
2. ``/tf_static``, chained from the odometry's ``child_frame_id`` (the base) to the image's
   ``frame_id`` (the optical frame) through any intermediate frames;
3. the preset.

**The TerraSentia preset's camera mount.** The DeCompTeleop node's matrix ``M`` =
[[0, -1, 0, 0.06], [-0.05, 0, -0.9987, 0.2627], [0.9987, 0, -0.05, -0.147], [0, 0, 0, 1]] is
not an exact rotation (its rows have norm 0.99995). Its orthonormalised rotation (nearest
rotation by SVD, det +1) maps *base to camera*: read as p_cam = M p_base, its rows are the
optical axes expressed in the base frame: optical x (right) = (0, -1, 0) = base -y (the
robot's right), optical y (down) = (-0.05, 0, -0.9987) ~ base -z, and optical z (forward) =
(0.9987, 0, -0.05) ~ base +x, a forward camera pitched 2.9 degrees down. Read the other way
(p_base = M p_cam) the optical axis would point along base -y, sideways and level, which is
not a forward-looking ZED 2. So ``T_base_camera = inv(M)``: the left camera sits 0.16 m ahead
of, 0.06 m left of and 0.255 m above base_link (the 0.06 m is half the ZED 2's 12 cm
baseline). ``tests/test_bag.py`` checks these axes.

Writing (:func:`write_bag`) turns a sequence into a bag with the TerraSentia preset's topics.
"""

from __future__ import annotations

import csv
import os
import shutil
import struct
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from jaxcomp.data import rosbag_msgs as rm
from jaxcomp.data.poses import interpolate_poses, orthonormalize, pose_from_tq
from jaxcomp.errors import BagError, JaxcompError

__all__ = [
    "Topics",
    "Preset",
    "PRESETS",
    "TERRASENTIA_NODE_MATRIX",
    "terrasentia_T_base_camera",
    "ExtractConfig",
    "extract_bag",
    "bag_stem",
    "write_bag",
    "BAG_FRAMES",
]


@dataclass(frozen=True)
class Topics:
    """Topic names; None means "not set" (auto-detected by type when no preset is used)."""

    image: str | None = None
    depth: str | None = None
    camera_info: str | None = None
    odom: str | None = None
    cmd: str | None = None
    tf_static: str = "/tf_static"

    def merged(self, other: Topics) -> Topics:
        """``self`` with every name ``other`` sets replaced by ``other``'s."""
        return Topics(**{
            k: getattr(other, k) if getattr(other, k) is not None else getattr(self, k)
            for k in self.__dataclass_fields__
        })  # fmt: skip


TERRASENTIA_NODE_MATRIX = (
    (0.0, -1.0, 0.0, 0.06),
    (-0.05, 0.0, -0.9987, 0.2627),
    (0.9987, 0.0, -0.05, -0.147),
    (0.0, 0.0, 0.0, 1.0),
)


def terrasentia_T_base_camera() -> np.ndarray:
    """T_base_camera (4, 4) float64 of the TerraSentia's ZED 2 left optical frame.

    The node's matrix maps base to camera (see the module docstring), so its rotation is
    orthonormalised and the rigid transform inverted: T_base_camera = [R^T | -R^T t].
    """
    M = np.asarray(TERRASENTIA_NODE_MATRIX, dtype=np.float64)
    R = orthonormalize(M[:3, :3])
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ M[:3, 3]
    return T


@dataclass(frozen=True)
class Preset:
    """A robot's topic names and camera mount."""

    name: str
    topics: Topics
    T_base_camera: tuple[tuple[float, ...], ...] | None = None


PRESETS: dict[str, Preset] = {
    "terrasentia": Preset(
        name="terrasentia",
        topics=Topics(
            image="/terrasentia/zed2/zed_node/left/image_rect_color/compressed",
            depth="/terrasentia/zed2/zed_node/depth/depth_registered",
            camera_info="/terrasentia/zed2/zed_node/left/camera_info",
            odom="/terrasentia/zed2/zed_node/odom",
            cmd="/terrasentia/motion_command",
        ),
        T_base_camera=tuple(tuple(r) for r in terrasentia_T_base_camera().tolist()),
    ),
}

# Frame ids used by write_bag.
BAG_FRAMES = {
    "odom": "odom",
    "base": "base_link",
    "camera": "zed2_left_camera_optical_frame",
}


@dataclass(frozen=True)
class ExtractConfig:
    """Options of :func:`extract_bag`.

    Attributes:
      preset: a key of :data:`PRESETS`, or None.
      topics: topic names overriding the preset's (None entries keep the preset's / auto-detect).
      use_depth: read the depth topic if the bag has it (depth is optional).
      rate_hz: keep the frame nearest each tick of a clock at this rate; None keeps all.
      K: (3, 3) intrinsics overriding camera_info, as nested tuples; None uses camera_info.
      T_base_camera: (4, 4) camera mount overriding /tf_static and the preset.
      ignore_distortion: accept a camera_info with non-zero distortion.
      sync_tolerance_s: max |image stamp - depth stamp| for a frame to get that depth.
      odom_max_gap_s: max gap between the two odometry samples a pose is interpolated between.
      stage: growth stage written to sequence.json.
      depth_range: (min, max) metres written to sequence.json.
      depth_scale: depth PNG units per metre.
      rgb_format: "png", "jpg" or "auto" (jpg for a JPEG CompressedImage topic, else png).
      jpeg_quality: JPEG quality when rgb_format resolves to jpg.
      overwrite: replace an existing output sequence.
      name: sequence name (default: the bag's stem).
    """

    preset: str | None = None
    topics: Topics = field(default_factory=Topics)
    use_depth: bool = True
    rate_hz: float | None = None
    K: tuple[tuple[float, ...], ...] | None = None
    T_base_camera: tuple[tuple[float, ...], ...] | None = None
    ignore_distortion: bool = False
    sync_tolerance_s: float = 0.01
    odom_max_gap_s: float = 0.2
    stage: str = "unknown"
    depth_range: tuple[float, float] = (0.2, 20.0)
    depth_scale: float = 1000.0
    rgb_format: str = "auto"
    jpeg_quality: int = 95
    overwrite: bool = False
    name: str | None = None

    def __post_init__(self) -> None:
        if self.preset is not None and self.preset not in PRESETS:
            raise JaxcompError(f"unknown preset {self.preset!r} (known: {', '.join(PRESETS)})")
        if self.rate_hz is not None and not (self.rate_hz > 0 and np.isfinite(self.rate_hz)):
            raise JaxcompError(f"--rate must be a positive number, got {self.rate_hz}")
        if self.rgb_format not in ("auto", "png", "jpg"):
            raise JaxcompError(f"rgb_format must be auto, png or jpg, got {self.rgb_format!r}")


# ----------------------------------------------------------------------------------------------
# Reading


def bag_stem(path: str | os.PathLike) -> str:
    """Output name of a bag: the file stem of a ROS 1 bag, the directory name of a ROS 2 bag."""
    p = Path(path)
    return p.stem if p.suffix == ".bag" else p.name


def _reader_errors() -> tuple[type[BaseException], ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError as Reader2Error
    from rosbags.serde import SerdeError

    return (AnyReaderError, Reader1Error, Reader2Error, SerdeError, struct.error, EOFError,
            ValueError, KeyError, IndexError, AssertionError, OSError)  # fmt: skip


class _Bag:
    """An open AnyReader with errors turned into BagError naming the bag."""

    def __init__(self, path: Path):
        from rosbags.highlevel import AnyReader

        self.path = path
        self.errors = _reader_errors()
        if not path.exists():
            raise BagError(f"{path}: no such bag")
        try:
            self.reader = AnyReader([path], default_typestore=rm.typestore(path.suffix != ".bag"))
            self.reader.open()
        except self.errors as e:
            raise BagError(f"{path}: cannot open bag (corrupt or truncated?): {_msg(e)}") from None
        self.is2 = self.reader.is2

    def close(self) -> None:
        try:
            self.reader.close()
        except self.errors:
            pass  # a bag that failed mid-read may refuse to close; nothing is left to release

    def topic_types(self) -> dict[str, str]:
        return {c.topic: c.msgtype for c in self.reader.connections}

    def topic_list(self) -> str:
        tt = self.topic_types()
        return ", ".join(f"{t} ({ty})" for t, ty in sorted(tt.items())) or "none"

    def messages(self, topics: list[str]) -> Iterator[tuple[str, str, int, Any]]:
        """(topic, msgtype, receive time ns, deserialised message) in bag order."""
        conns = [c for c in self.reader.connections if c.topic in topics]
        if not conns:
            return
        it = self.reader.messages(connections=conns)
        while True:
            try:
                conn, t, raw = next(it)
            except StopIteration:
                return
            except self.errors as e:
                raise BagError(f"{self.path}: cannot read bag (corrupt or truncated?): "
                               f"{_msg(e)}") from None  # fmt: skip
            try:
                msg = self.reader.deserialize(raw, conn.msgtype)
            except self.errors as e:
                raise BagError(f"{self.path}: topic {conn.topic}: cannot deserialise "
                               f"{conn.msgtype} at receive time {rm.fmt_stamp(t)}: "
                               f"{_msg(e)}") from None  # fmt: skip
            yield conn.topic, conn.msgtype, int(t), msg


def _msg(e: BaseException) -> str:
    return " ".join(str(a) for a in e.args) or type(e).__name__


_ROLE_TYPES = {
    "image": (rm.COMPRESSED_IMAGE, rm.IMAGE),
    "depth": (rm.IMAGE,),
    "camera_info": (rm.CAMERA_INFO,),
    "odom": (rm.ODOMETRY,),
    "cmd": (rm.TWIST, rm.TWIST_STAMPED),
}
_ROLE_WORDS = {
    "image": "image",
    "depth": "depth",
    "camera_info": "camera_info",
    "odom": "odometry",
    "cmd": "command (Twist/TwistStamped)",
}


def _resolve_topics(bag: _Bag, config: ExtractConfig) -> Topics:
    """Topic per role: explicit > preset > the bag's only topic of the right type."""
    preset = PRESETS[config.preset].topics if config.preset else Topics()
    topics = preset.merged(config.topics)
    have = bag.topic_types()
    chosen: dict[str, str | None] = {}
    for role, types in _ROLE_TYPES.items():
        name = getattr(topics, role)
        if name is None and config.preset is None:
            cands = sorted(t for t, ty in have.items() if ty in types)
            if role == "image":
                cands = [t for t in cands if "depth" not in t.lower()]
            elif role == "depth":
                cands = [t for t in cands if "depth" in t.lower()]
            if len(cands) > 1:
                raise BagError(
                    f"{bag.path}: several {_ROLE_WORDS[role]} topics ({', '.join(cands)}); "
                    f"choose one with --topics {role}=TOPIC"
                )
            name = cands[0] if cands else None
        chosen[role] = name
    return Topics(**chosen, tf_static=topics.tf_static)


def _require_topics(bag: _Bag, topics: Topics, config: ExtractConfig) -> None:
    have = bag.topic_types()
    required = ["image", "odom", "cmd"] + ([] if config.K is not None else ["camera_info"])
    for role in required:
        name = getattr(topics, role)
        if name is None or name not in have:
            extra = " and no --K was given" if role == "camera_info" else ""
            what = f"topic {name}" if name else f"{_ROLE_WORDS[role]} topic"
            raise BagError(
                f"{bag.path}: missing required {_ROLE_WORDS[role]} {what}{extra}; "
                f"topics in the bag: {bag.topic_list()}"
            )
    for role, types in _ROLE_TYPES.items():
        name = getattr(topics, role)
        if name is not None and name in have and have[name] not in types:
            raise BagError(
                f"{bag.path}: topic {name} has type {have[name]}, expected "
                f"{' or '.join(types)} for the {_ROLE_WORDS[role]}"
            )


@dataclass
class _Pass1:
    image_stamps: list[int] = field(default_factory=list)
    image_frame_id: str | None = None
    image_type: str | None = None
    image_jpeg: bool = False
    depth_stamps: list[int] = field(default_factory=list)
    odom_stamps: list[int] = field(default_factory=list)
    odom_t: list[np.ndarray] = field(default_factory=list)
    odom_q: list[np.ndarray] = field(default_factory=list)
    odom_frame: str | None = None
    odom_child: str | None = None
    cmd_times: list[int] = field(default_factory=list)
    cmd_values: list[tuple[float, float]] = field(default_factory=list)
    camera_info: dict[str, Any] | None = None
    tf: list[tuple[str, str, np.ndarray]] = field(default_factory=list)


def _check_order(stamps: list[int], ns: int, topic: str, path: Path) -> None:
    if stamps and ns <= stamps[-1]:
        raise BagError(
            f"{path}: topic {topic}: timestamps out of order: message {len(stamps)} has stamp "
            f"{rm.fmt_stamp(ns)} s, not after the previous {rm.fmt_stamp(stamps[-1])} s"
        )


def _pass1(bag: _Bag, topics: Topics) -> _Pass1:
    p = _Pass1()
    wanted = [t for t in (topics.image, topics.depth, topics.camera_info, topics.odom,
                          topics.cmd, topics.tf_static) if t]  # fmt: skip
    for topic, msgtype, recv, msg in bag.messages(wanted):
        if topic == topics.image:
            ns = rm.stamp_ns(msg.header.stamp)
            where = f"{bag.path}: topic {topic} at stamp {rm.fmt_stamp(ns)} s"
            rm.check_color_format(msg, msgtype, where)
            _check_order(p.image_stamps, ns, topic, bag.path)
            p.image_stamps.append(ns)
            if p.image_frame_id is None:
                p.image_frame_id = str(msg.header.frame_id).lstrip("/")
                p.image_type = msgtype
                p.image_jpeg = msgtype == rm.COMPRESSED_IMAGE and (
                    bytes(np.asarray(msg.data[:2], dtype=np.uint8)) == b"\xff\xd8"
                )
        elif topic == topics.depth:
            ns = rm.stamp_ns(msg.header.stamp)
            where = f"{bag.path}: topic {topic} at stamp {rm.fmt_stamp(ns)} s"
            rm.check_depth_format(msg, msgtype, where)
            _check_order(p.depth_stamps, ns, topic, bag.path)
            p.depth_stamps.append(ns)
        elif topic == topics.odom:
            ns = rm.stamp_ns(msg.header.stamp)
            t, q = rm.odometry_tq(msg)
            if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
                raise BagError(
                    f"{bag.path}: topic {topic}: non-finite pose in odometry message "
                    f"{len(p.odom_stamps)} at stamp {rm.fmt_stamp(ns)} s: t={t.tolist()}, "
                    f"q={q.tolist()}"
                )
            if not 0.5 < float(np.linalg.norm(q)) < 1.5:
                raise BagError(
                    f"{bag.path}: topic {topic}: odometry message {len(p.odom_stamps)} at stamp "
                    f"{rm.fmt_stamp(ns)} s has a non-unit quaternion {q.tolist()}"
                )
            _check_order(p.odom_stamps, ns, topic, bag.path)
            p.odom_stamps.append(ns)
            p.odom_t.append(t)
            p.odom_q.append(q)
            if p.odom_child is None:
                p.odom_frame = str(msg.header.frame_id).lstrip("/")
                p.odom_child = str(msg.child_frame_id).lstrip("/")
        elif topic == topics.cmd:
            ns = recv if msgtype == rm.TWIST else rm.stamp_ns(msg.header.stamp)
            v, w = rm.twist_values(msg, msgtype)
            if not (np.isfinite(v) and np.isfinite(w)):
                raise BagError(
                    f"{bag.path}: topic {topic}: non-finite command (v={v}, omega={w}) at "
                    f"{rm.fmt_stamp(ns)} s"
                )
            p.cmd_times.append(ns)
            p.cmd_values.append((v, w))
        elif topic == topics.camera_info:
            if p.camera_info is None:
                p.camera_info = rm.camera_info_fields(msg)
        elif topic == topics.tf_static:
            p.tf.extend(rm.tf_edges(msg))
    return p


def _tf_chain(edges: list[tuple[str, str, np.ndarray]], src: str, dst: str) -> np.ndarray | None:
    """T_src_dst (4, 4) by breadth-first search over the static transforms, or None."""
    if src == dst:
        return np.eye(4)
    adj: dict[str, list[tuple[str, np.ndarray]]] = {}
    for parent, child, T in edges:
        adj.setdefault(parent, []).append((child, T))
        adj.setdefault(child, []).append((parent, np.linalg.inv(T)))
    seen = {src: np.eye(4)}
    frontier = [src]
    while frontier:
        nxt = []
        for f in frontier:
            for g, T in adj.get(f, []):
                if g not in seen:
                    seen[g] = seen[f] @ T  # T_src_g = T_src_f @ T_f_g
                    if g == dst:
                        return seen[g]
                    nxt.append(g)
        frontier = nxt
    return None


def _matrix(x: Any, n: int, what: str) -> np.ndarray:
    m = np.asarray(x, dtype=np.float64)
    if m.size != n * n:
        raise JaxcompError(f"{what} must have {n * n} numbers, got {m.size}")
    m = m.reshape(n, n)
    if not np.all(np.isfinite(m)):
        raise JaxcompError(f"{what} has non-finite entries: {m.tolist()}")
    return m


def _resolve_T_base_camera(
    p: _Pass1, config: ExtractConfig, bag: _Bag, topics: Topics
) -> tuple[np.ndarray, str]:
    if config.T_base_camera is not None:
        return _matrix(config.T_base_camera, 4, "--T-base-camera"), "flag"
    base, cam = p.odom_child or "", p.image_frame_id or ""
    if p.tf:
        T = _tf_chain(p.tf, base, cam)
        if T is not None:
            if not np.all(np.isfinite(T)):
                raise BagError(f"{bag.path}: topic {topics.tf_static}: non-finite transform "
                               f"from {base!r} to {cam!r}")  # fmt: skip
            return T, f"{topics.tf_static}: {base} -> {cam}"
    if config.preset and PRESETS[config.preset].T_base_camera is not None:
        return np.asarray(PRESETS[config.preset].T_base_camera), f"preset {config.preset}"
    frames = sorted({f for e in p.tf for f in e[:2]})
    raise BagError(
        f"{bag.path}: no camera mount: {topics.tf_static} has no chain from the odometry child "
        f"frame {base!r} to the image frame {cam!r} (frames: {', '.join(frames) or 'none'}), and "
        "no preset or --T-base-camera gives one"
    )


def _resolve_K(p: _Pass1, config: ExtractConfig, bag: _Bag, topics: Topics) -> np.ndarray:
    if config.K is not None:
        return _matrix(config.K, 3, "--K")
    ci = p.camera_info
    if ci is None:
        raise BagError(
            f"{bag.path}: camera_info topic {topics.camera_info} has no messages and no --K was "
            f"given; topics in the bag: {bag.topic_list()}"
        )
    K = ci["K"]
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
        raise BagError(f"{bag.path}: topic {topics.camera_info}: invalid K {K.tolist()}")
    rect = "rect" in (topics.camera_info or "") or "rect" in (topics.image or "")
    if np.any(ci["D"] != 0) and not (rect or config.ignore_distortion):
        raise BagError(
            f"{bag.path}: topic {topics.camera_info}: non-zero distortion D={ci['D'].tolist()} "
            f"({ci['distortion_model']}), and neither it nor the image topic {topics.image} is "
            "a rectified stream ('rect' in the name); jaxcomp needs rectified pinhole images. "
            "Pass --ignore-distortion to use the images as they are"
        )
    return K


def _select_rate(stamps_s: np.ndarray, rate_hz: float) -> np.ndarray:
    """Indices of the frames nearest each tick t0 + k / rate (each at most once), sorted."""
    t0, t1 = stamps_s[0], stamps_s[-1]
    ticks = t0 + np.arange(int(np.floor((t1 - t0) * rate_hz + 1e-9)) + 1) / rate_hz
    j = np.clip(np.searchsorted(stamps_s, ticks), 1, max(len(stamps_s) - 1, 1))
    if len(stamps_s) == 1:
        return np.zeros(1, dtype=np.int64)
    left = stamps_s[j - 1]
    right = stamps_s[j]
    nearest = np.where(ticks - left <= right - ticks, j - 1, j)
    return np.unique(nearest)


@dataclass
class _Plan:
    image_ns: np.ndarray  # (F,) int64
    depth_ns: np.ndarray | None  # (F,) int64
    times: np.ndarray  # (F,) float64 seconds
    T_odom_base: np.ndarray  # (F, 4, 4)
    commands: np.ndarray  # (F, 2)
    dropped: dict[str, int]


def _sync(p: _Pass1, config: ExtractConfig, bag: _Bag, topics: Topics) -> _Plan:
    img = np.asarray(p.image_stamps, dtype=np.int64)
    if img.size == 0:
        raise BagError(f"{bag.path}: image topic {topics.image} has no messages")
    if not p.odom_stamps:
        raise BagError(f"{bag.path}: odometry topic {topics.odom} has no messages")
    if not p.cmd_times:
        raise BagError(f"{bag.path}: command topic {topics.cmd} has no messages")
    keep = np.ones(img.size, bool)
    dropped = {}

    odo = np.asarray(p.odom_stamps, dtype=np.int64)
    j = np.searchsorted(odo, img, side="left")  # first odometry at or after the stamp
    exact = (j < odo.size) & (odo[np.minimum(j, odo.size - 1)] == img)
    inside = (j > 0) & (j < odo.size)
    gap = np.where(inside, odo[np.minimum(j, odo.size - 1)] - odo[np.maximum(j - 1, 0)], 0)
    ok = exact | (inside & (gap <= config.odom_max_gap_s * 1e9))
    dropped["no odometry around the stamp"] = int(np.sum(keep & ~ok))
    keep &= ok

    depth_ns = None
    if topics.depth and p.depth_stamps:
        dep = np.asarray(p.depth_stamps, dtype=np.int64)
        k = np.clip(np.searchsorted(dep, img), 1, max(dep.size - 1, 1))
        if dep.size == 1:
            nearest = np.zeros(img.size, dtype=np.int64)
        else:
            nearest = np.where(img - dep[k - 1] <= dep[k] - img, k - 1, k)
        depth_ns = dep[nearest]
        ok = np.abs(depth_ns - img) <= config.sync_tolerance_s * 1e9
        dropped[f"no depth within {config.sync_tolerance_s} s"] = int(np.sum(keep & ~ok))
        keep &= ok

    ct = np.asarray(p.cmd_times, dtype=np.int64)
    order = np.argsort(ct, kind="stable")
    ct = ct[order]
    cv = np.asarray(p.cmd_values, dtype=np.float64)[order]
    c = np.searchsorted(ct, img, side="right") - 1
    ok = c >= 0
    dropped["before the first command"] = int(np.sum(keep & ~ok))
    keep &= ok

    idx = np.flatnonzero(keep)
    if idx.size == 0:
        reasons = ", ".join(f"{n} {r}" for r, n in dropped.items() if n)
        raise BagError(
            f"{bag.path}: none of the {img.size} images on {topics.image} could be synced "
            f"({reasons}); see --sync-tolerance, --odom-max-gap and --no-depth"
        )
    times = img[idx] / 1e9
    if config.rate_hz is not None:
        sel = _select_rate(times, config.rate_hz)
        idx, times = idx[sel], times[sel]

    odo_s = odo / 1e9
    poses = pose_from_tq(np.stack(p.odom_t), np.stack(p.odom_q))
    if odo.size == 1:
        T_ob = np.repeat(poses, idx.size, axis=0)
    else:
        # Query exactly at sample times where they coincide (np.interp-style is exact there).
        T_ob = interpolate_poses(odo_s, poses, np.clip(times, odo_s[0], odo_s[-1]))
    return _Plan(
        image_ns=img[idx],
        depth_ns=None if depth_ns is None else depth_ns[idx],
        times=times,
        T_odom_base=T_ob,
        commands=cv[c[idx]],
        dropped=dropped,
    )


def extract_bag(
    bag_path: str | os.PathLike,
    out_dir: str | os.PathLike,
    config: ExtractConfig | None = None,
    progress: bool = False,
) -> Path:
    """Extracts one bag into ``out_dir/<bag stem>`` as a ``jaxcomp-sequence/1`` directory.

    Args:
      bag_path: a ROS 1 ``.bag`` file or a ROS 2 bag directory (sqlite3 or mcap).
      out_dir: parent directory of the output sequence.
      config: extraction options (topics, rate, K, camera mount, tolerances).
      progress: show a tqdm bar over the written frames.

    Returns:
      The sequence directory.

    Raises:
      BagError: unreadable bag, missing topic, unsupported encoding, non-finite pose, stamps out
        of order, missing camera_info, or nothing to sync.
    """
    from jaxcomp.data.sequence import SequenceMeta, SequenceWriter

    config = config or ExtractConfig()
    path = Path(bag_path)
    name = config.name or bag_stem(path)
    out = Path(out_dir) / name
    if out.exists() and not config.overwrite:
        raise BagError(f"{out}: output sequence exists already (use --overwrite)")
    bag = _Bag(path)
    try:
        topics = _resolve_topics(bag, config)
        _require_topics(bag, topics, config)
        if not config.use_depth:
            topics = replace(topics, depth=None)
        elif topics.depth is not None and topics.depth not in bag.topic_types():
            topics = replace(topics, depth=None)  # depth is optional
        p1 = _pass1(bag, topics)
        K = _resolve_K(p1, config, bag, topics)
        T_bc, T_src = _resolve_T_base_camera(p1, config, bag, topics)
        plan = _sync(p1, config, bag, topics)
        T_wc = plan.T_odom_base @ T_bc
        if not np.all(np.isfinite(T_wc)):
            raise BagError(f"{bag.path}: non-finite camera pose after interpolation")
        rgb_format = config.rgb_format
        if rgb_format == "auto":
            rgb_format = "jpg" if p1.image_jpeg else "png"
        rate = config.rate_hz
        if rate is None:
            rate = 1.0 / float(np.median(np.diff(plan.times))) if plan.times.size > 1 else 1.0
        ci = p1.camera_info
        source = {
            "bag": str(path),
            "preset": config.preset,
            "topics": {k: getattr(topics, k) for k in Topics.__dataclass_fields__},
            "odom_frame": p1.odom_frame,
            "base_frame": p1.odom_child,
            "camera_frame": p1.image_frame_id,
            "T_base_camera_from": T_src,
            "sync_tolerance_s": config.sync_tolerance_s,
            "odom_max_gap_s": config.odom_max_gap_s,
            "rate_hz": config.rate_hz,
            "images_in_bag": len(p1.image_stamps),
            "frames_dropped": {k: v for k, v in plan.dropped.items() if v},
            "command_clock": "receive time (Twist has no header)"
            if bag.topic_types().get(topics.cmd or "") == rm.TWIST
            else "header stamp",
        }
        state = {"writer": None, "meta": None}

        def make_writer(first_rgb: np.ndarray):
            h, w = first_rgb.shape[:2]
            if ci is not None and (ci["width"], ci["height"]) != (w, h) and config.K is None:
                raise BagError(
                    f"{bag.path}: topic {topics.image}: frame 0 is {w}x{h} but camera_info "
                    f"{topics.camera_info} says {ci['width']}x{ci['height']}"
                )
            meta = SequenceMeta(
                name=name, stage=config.stage, rate_hz=float(rate), width=int(w), height=int(h),
                K=K, depth_scale=float(config.depth_scale),
                depth_range=tuple(config.depth_range), T_base_camera=T_bc, source=source,
            )  # fmt: skip
            state["meta"] = meta
            state["writer"] = SequenceWriter(out, meta, rgb_format=rgb_format,
                                             jpeg_quality=config.jpeg_quality,
                                             overwrite=config.overwrite)  # fmt: skip
            return state["writer"]

        try:
            _pass2(bag, topics, plan, T_wc, make_writer, state, progress, name)
            writer = state["writer"]
            if writer is None:
                raise BagError(f"{bag.path}: topic {topics.image}: no chosen image found in "
                               "the second pass (bag changed while reading?)")  # fmt: skip
            for t_ns, (v, w) in sorted(zip(p1.cmd_times, p1.cmd_values, strict=True),
                                       key=lambda x: x[0]):  # fmt: skip
                writer.add_command(t_ns / 1e9, v, w)
            result = writer.close()
        except BaseException:
            # The writer's context-manager exit removes its partial directory on an exception.
            if state["writer"] is not None:
                state["writer"].__exit__(*sys.exc_info())
            raise
        return Path(result)
    finally:
        bag.close()


def _pass2(bag, topics, plan, T_wc, make_writer, state, progress, name) -> None:
    from tqdm import tqdm

    n = plan.image_ns.size
    frame_of_image = {int(ns): i for i, ns in enumerate(plan.image_ns)}
    depth_users: dict[int, int] = {}
    if plan.depth_ns is not None:
        for ns in plan.depth_ns:
            depth_users[int(ns)] = depth_users.get(int(ns), 0) + 1
    pending_rgb: dict[int, tuple[str, Any]] = {}
    pending_depth: dict[int, tuple[str, Any]] = {}
    nxt = 0
    wanted = [t for t in (topics.image, topics.depth if plan.depth_ns is not None else None) if t]
    bar = tqdm(total=n, desc=f"extract {name}", unit="frame", disable=not progress, leave=False)
    try:
        for topic, msgtype, _recv, msg in bag.messages(wanted):
            ns = rm.stamp_ns(msg.header.stamp)
            if topic == topics.image and ns in frame_of_image:
                pending_rgb[frame_of_image[ns]] = (msgtype, msg)
            elif topic == topics.depth and ns in depth_users:
                pending_depth[ns] = (msgtype, msg)
            else:
                continue
            while nxt < n and nxt in pending_rgb and (
                plan.depth_ns is None or int(plan.depth_ns[nxt]) in pending_depth
            ):
                _write_frame(bag, topics, plan, T_wc, nxt, pending_rgb.pop(nxt), pending_depth,
                             depth_users, make_writer, state)  # fmt: skip
                nxt += 1
                bar.update(1)
    finally:
        bar.close()
    if nxt < n:
        missing = "colour image" if nxt not in pending_rgb else "depth image"
        raise BagError(
            f"{bag.path}: frame {nxt} (stamp {rm.fmt_stamp(int(plan.image_ns[nxt]))} s): its "
            f"{missing} was not found in the second pass"
        )


def _write_frame(bag, topics, plan, T_wc, i, rgb_item, pending_depth, depth_users, make_writer,
                 state) -> None:  # fmt: skip
    ns = int(plan.image_ns[i])
    where = f"{bag.path}: topic {topics.image}, frame {i} at stamp {rm.fmt_stamp(ns)} s"
    rgb = rm.decode_color(rgb_item[1], rgb_item[0], where)
    writer = state["writer"] or make_writer(rgb)
    meta = state["meta"]
    if rgb.shape[:2] != (meta.height, meta.width):
        raise BagError(f"{where}: image is {rgb.shape[1]}x{rgb.shape[0]}, frame 0 was "
                       f"{meta.width}x{meta.height}")  # fmt: skip
    depth = None
    if plan.depth_ns is not None:
        dns = int(plan.depth_ns[i])
        dwhere = f"{bag.path}: topic {topics.depth}, frame {i} at stamp {rm.fmt_stamp(dns)} s"
        mt, dmsg = pending_depth[dns]
        depth = rm.decode_depth(dmsg, mt, dwhere)
        if depth.shape != (meta.height, meta.width):
            raise BagError(f"{dwhere}: depth is {depth.shape[1]}x{depth.shape[0]}, the colour "
                           f"images are {meta.width}x{meta.height}")  # fmt: skip
        depth_users[dns] -= 1
        if depth_users[dns] == 0:
            del pending_depth[dns]
    v, w = plan.commands[i]
    writer.add_frame(plan.times[i], rgb, depth, T_wc[i], float(v), float(w))


# ----------------------------------------------------------------------------------------------
# Writing


def _latched_qos() -> list:
    """ROS 2's equivalent of a latched ROS 1 topic (transient-local durability), for /tf_static."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    forever = QosTime(2147483647, 4294967295)
    return [Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL,
                forever, forever, QosLiveliness.AUTOMATIC, forever, False)]  # fmt: skip


def _rgb_files(seq_dir: Path) -> list[str]:
    with open(seq_dir / "frames.csv", newline="") as f:
        return [row["rgb"] for row in csv.DictReader(f)]


def write_bag(
    sequence_dir: str | os.PathLike,
    bag_path: str | os.PathLike,
    ros2: bool = False,
    storage: str = "sqlite3",
    overwrite: bool = False,
) -> Path:
    """Writes a sequence as a bag with the TerraSentia preset's topics.

    Topics: the rgb files' own bytes as CompressedImage (PNG stays PNG, so pixels round-trip
    exactly; JPEG stays JPEG, no re-encoding), depth as 32FC1 metres (NaN = unknown),
    CameraInfo (K, zero distortion), Odometry (T_odom_base = T_world_camera @ inv(T_base_camera),
    frame odom -> base_link), Twist at every commands.csv time (receive time, no header), and
    one latched ``/tf_static`` base_link -> optical frame. Every message's receive time is its
    stamp. The bag is written next to ``bag_path`` under a temporary name and renamed at the end.

    Args:
      sequence_dir: a jaxcomp-sequence/1 directory.
      bag_path: output ``.bag`` file (ROS 1) or bag directory (ROS 2).
      ros2: write a ROS 2 bag instead of ROS 1.
      storage: ROS 2 storage plugin, "sqlite3" or "mcap".
      overwrite: replace an existing bag.

    Returns:
      ``bag_path``.
    """
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    from jaxcomp.data.sequence import load_sequence

    seq_dir = Path(sequence_dir)
    out = Path(bag_path)
    if storage not in ("sqlite3", "mcap"):
        raise BagError(f"{out}: unknown ROS 2 storage {storage!r} (sqlite3 or mcap)")
    if not ros2 and out.suffix != ".bag":
        raise BagError(f"{out}: a ROS 1 bag's name must end in .bag")
    if out.exists() and not overwrite:
        raise BagError(f"{out}: exists already (use --overwrite)")
    seq = load_sequence(seq_dir)
    rgb_files = _rgb_files(seq_dir)
    meta = seq.meta
    preset = PRESETS["terrasentia"].topics
    fac = rm.MessageFactory(ros2)
    T_bc = np.asarray(meta.T_base_camera, dtype=np.float64)
    T_cb = np.linalg.inv(T_bc)
    f_odom, f_base, f_cam = BAG_FRAMES["odom"], BAG_FRAMES["base"], BAG_FRAMES["camera"]

    def to_ns(t: float, what: str) -> int:
        ns = round(float(t) * 1e9)
        if ns < 0:
            raise BagError(f"{seq_dir}: {what} has a negative timestamp {t}; ROS time cannot")
        return ns

    frame_ns = [to_ns(t, f"frame {i}") for i, t in enumerate(seq.timestamps)]
    cmd_t, cmd_v = seq.commands()
    cmd_ns = [to_ns(t, f"command {i}") for i, t in enumerate(cmd_t)]

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_parent = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    tmp = tmp_parent / out.name
    try:
        if ros2:
            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            writer = Writer2(tmp, version=Writer2.VERSION_LATEST, storage_plugin=plugin)
        else:
            writer = Writer1(tmp)
        writer.open()
        try:

            def conn(topic: str, msgtype: str, latching: bool = False):
                if ros2:
                    qos = _latched_qos() if latching else ()
                    return writer.add_connection(topic, msgtype, typestore=fac.ts,
                                                 offered_qos_profiles=qos)  # fmt: skip
                return writer.add_connection(topic, msgtype, typestore=fac.ts,
                                             latching=1 if latching else None)  # fmt: skip

            c_tf = conn("/tf_static", rm.TF_MESSAGE, latching=True)
            c_info = conn(preset.camera_info, rm.CAMERA_INFO)
            c_rgb = conn(preset.image, rm.COMPRESSED_IMAGE)
            c_depth = conn(preset.depth, rm.IMAGE) if seq.has_depth else None
            c_odom = conn(preset.odom, rm.ODOMETRY)
            c_cmd = conn(preset.cmd, rm.TWIST)

            def put(c, ns: int, msg) -> None:
                writer.write(c, ns, fac.serialize(msg))

            t0 = min(frame_ns[:1] + cmd_ns[:1])
            put(c_tf, t0, fac.tf_message([(t0, f_base, f_cam, T_bc)]))
            ci = 0
            for i, ns in enumerate(frame_ns):
                while ci < len(cmd_ns) and cmd_ns[ci] <= ns:
                    put(c_cmd, cmd_ns[ci], fac.twist(*cmd_v[ci]))
                    ci += 1
                put(c_info, ns, fac.camera_info(ns, f_cam, meta.K, meta.width, meta.height))
                rgb_path = seq_dir / rgb_files[i]
                kind = "png" if rgb_path.suffix.lower() == ".png" else "jpeg"
                put(c_rgb, ns, fac.compressed_image(ns, f_cam, rgb_path.read_bytes(), kind))
                if c_depth is not None:
                    d = seq.depth(i).astype(np.float32)
                    d = np.where(d > 0, d, np.float32(np.nan)).astype(np.float32)
                    put(c_depth, ns, fac.image(ns, f_cam, d, "32FC1"))
                T_ob = seq.poses[i] @ T_cb
                put(c_odom, ns, fac.odometry(ns, f_odom, f_base, T_ob))
            while ci < len(cmd_ns):
                put(c_cmd, cmd_ns[ci], fac.twist(*cmd_v[ci]))
                ci += 1
        finally:
            writer.close()
        if out.exists():
            if out.is_dir():
                shutil.rmtree(out)
            else:
                out.unlink()
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp_parent, ignore_errors=True)
    return out

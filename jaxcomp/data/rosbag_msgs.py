"""ROS message decoding and encoding for bag extraction and writing (through ``rosbags``).

Deserialised messages come from ``rosbags`` as dataclasses; ROS 1 and ROS 2 spell a few fields
differently (``CameraInfo.K`` vs ``CameraInfo.k``, ``Header.seq`` only in ROS 1), which
:func:`field` hides. Decoders raise :class:`jaxcomp.errors.BagError` naming the topic and stamp.

Supported encodings:

* colour ``sensor_msgs/Image``: rgb8, bgr8, rgba8, bgra8, mono8 (grey replicated to RGB);
* depth ``sensor_msgs/Image``: 32FC1 in metres (NaN, inf and values <= 0 become 0 = unknown) and
  16UC1 in millimetres (0 = unknown);
* ``sensor_msgs/CompressedImage``: JPEG or PNG colour images (as written by image_transport's
  ``compressed`` plugin: the payload is a standard image file whose decoded channels are BGR).
"""

from __future__ import annotations

import functools
from typing import Any

import cv2
import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from jaxcomp.data.poses import matrix_to_quat, pose_from_tq
from jaxcomp.data.sequence.reader import imdecode
from jaxcomp.errors import BagError

__all__ = [
    "IMAGE",
    "COMPRESSED_IMAGE",
    "CAMERA_INFO",
    "ODOMETRY",
    "TWIST",
    "TWIST_STAMPED",
    "TF_MESSAGE",
    "COLOR_ENCODINGS",
    "DEPTH_ENCODINGS",
    "typestore",
    "field",
    "stamp_ns",
    "fmt_stamp",
    "check_color_format",
    "check_depth_format",
    "decode_color",
    "decode_depth",
    "camera_info_fields",
    "odometry_tq",
    "twist_values",
    "tf_edges",
    "MessageFactory",
]

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
ODOMETRY = "nav_msgs/msg/Odometry"
TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"

# encoding -> (channels, channel order to get RGB from the stored channels)
COLOR_ENCODINGS: dict[str, tuple[int, tuple[int, ...]]] = {
    "rgb8": (3, (0, 1, 2)),
    "bgr8": (3, (2, 1, 0)),
    "rgba8": (4, (0, 1, 2)),
    "bgra8": (4, (2, 1, 0)),
    "mono8": (1, (0, 0, 0)),
}
# encoding -> (numpy little-endian dtype, metres per unit)
DEPTH_ENCODINGS: dict[str, tuple[str, float]] = {
    "32FC1": ("<f4", 1.0),
    "16UC1": ("<u2", 1e-3),
}

_TF_MESSAGE_MSG = "geometry_msgs/TransformStamped[] transforms"


@functools.cache
def typestore(ros2: bool):
    """The rosbags typestore for ROS 2 Humble or ROS 1 Noetic (plus tf2_msgs/TFMessage).

    rosbags' Noetic store lacks ``tf2_msgs``; its one-line definition is registered here (the
    generated ROS 1 md5sum is the official 94810edda583a504dfda3829e70d7eec).
    """

    if ros2:
        return get_typestore(Stores.ROS2_HUMBLE)
    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg(_TF_MESSAGE_MSG, TF_MESSAGE))
    return ts


def field(msg: Any, *names: str) -> Any:
    """The first of ``names`` that ``msg`` has (ROS 1 ``K`` vs ROS 2 ``k`` and the like)."""
    for n in names:
        if hasattr(msg, n):
            return getattr(msg, n)
    raise AttributeError(f"{type(msg).__name__} has none of the fields {names}")


def stamp_ns(stamp: Any) -> int:
    """A ``builtin_interfaces/Time`` (sec, nanosec) as integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def fmt_stamp(ns: int) -> str:
    """Nanoseconds as a seconds string for error messages."""
    return f"{ns / 1e9:.9f}"


def check_color_format(msg: Any, msgtype: str, where: str) -> None:
    """Raises BagError unless ``msg`` is a colour image this module can decode."""
    if msgtype == IMAGE:
        if msg.encoding not in COLOR_ENCODINGS:
            raise BagError(
                f"{where}: unsupported colour Image encoding {msg.encoding!r} "
                f"(supported: {', '.join(COLOR_ENCODINGS)})"
            )
    elif msgtype == COMPRESSED_IMAGE:
        _compressed_kind(msg, where)
    else:
        raise BagError(f"{where}: message type {msgtype} is not an image")


def check_depth_format(msg: Any, msgtype: str, where: str) -> None:
    """Raises BagError unless ``msg`` is a depth image this module can decode."""
    if msgtype != IMAGE:
        raise BagError(
            f"{where}: depth must be a sensor_msgs/Image with encoding "
            f"{' or '.join(DEPTH_ENCODINGS)}, got {msgtype}"
        )
    if msg.encoding not in DEPTH_ENCODINGS:
        raise BagError(
            f"{where}: unsupported depth Image encoding {msg.encoding!r} "
            f"(supported: {', '.join(DEPTH_ENCODINGS)})"
        )


def _compressed_kind(msg: Any, where: str) -> str:
    """'png' or 'jpeg', from the payload's magic bytes, checked against the format string."""
    fmt = str(msg.format).lower()
    head = bytes(np.asarray(msg.data[:8], dtype=np.uint8))
    if "compresseddepth" in fmt:
        raise BagError(f"{where}: unsupported CompressedImage format {msg.format!r}")
    if head.startswith(b"\x89PNG"):
        return "png"
    if head.startswith(b"\xff\xd8"):
        return "jpeg"
    raise BagError(
        f"{where}: unsupported CompressedImage format {msg.format!r} (payload is neither JPEG "
        "nor PNG)"
    )


def _plane(msg: Any, dtype: np.dtype, channels: int, where: str) -> np.ndarray:
    """The (H, W, C) array of a sensor_msgs/Image, honouring ``step`` row padding."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row = w * channels * dtype.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if h <= 0 or w <= 0 or step < row or data.size < h * step:
        raise BagError(
            f"{where}: Image of {w}x{h} {msg.encoding} has step {step} and {data.size} bytes, "
            f"expected step >= {row} and >= {h * step} bytes"
        )
    rows = data[: h * step].reshape(h, step)[:, :row]
    return np.ascontiguousarray(rows).view(dtype).reshape(h, w, channels)


def decode_color(msg: Any, msgtype: str, where: str) -> np.ndarray:
    """Decodes a colour Image or CompressedImage.

    Args:
      msg: deserialised ``sensor_msgs/Image`` or ``sensor_msgs/CompressedImage``.
      msgtype: its rosbags type name.
      where: "topic at stamp" for error messages.

    Returns:
      (H, W, 3) uint8 RGB.
    """
    check_color_format(msg, msgtype, where)
    if msgtype == COMPRESSED_IMAGE:
        buf = np.asarray(msg.data, dtype=np.uint8)
        bgr = imdecode(buf, cv2.IMREAD_COLOR)
        if bgr is None:
            raise BagError(f"{where}: cannot decode the {_compressed_kind(msg, where)} payload")
        return np.ascontiguousarray(bgr[:, :, ::-1])
    channels, order = COLOR_ENCODINGS[msg.encoding]
    img = _plane(msg, np.dtype(np.uint8), channels, where)
    return np.ascontiguousarray(img[:, :, list(order)])


def decode_depth(msg: Any, msgtype: str, where: str) -> np.ndarray:
    """Decodes a depth Image to metres.

    Args:
      msg: deserialised ``sensor_msgs/Image`` (32FC1 metres or 16UC1 millimetres).
      msgtype: its rosbags type name.
      where: "topic at stamp" for error messages.

    Returns:
      (H, W) float32 metres; NaN, inf and non-positive values become 0 (unknown).
    """
    check_depth_format(msg, msgtype, where)
    code, scale = DEPTH_ENCODINGS[msg.encoding]
    dtype = np.dtype(code)
    if int(msg.is_bigendian):
        dtype = dtype.newbyteorder(">")
    d = _plane(msg, dtype, 1, where)[:, :, 0].astype(np.float32) * np.float32(scale)
    return np.where(np.isfinite(d) & (d > 0), d, np.float32(0)).astype(np.float32)


def camera_info_fields(msg: Any) -> dict[str, Any]:
    """K (3x3 float64), D (n,), width, height, distortion model and frame of a CameraInfo."""
    return {
        "K": np.asarray(field(msg, "K", "k"), dtype=np.float64).reshape(3, 3),
        "D": np.asarray(field(msg, "D", "d"), dtype=np.float64).reshape(-1),
        "width": int(msg.width),
        "height": int(msg.height),
        "distortion_model": str(msg.distortion_model),
        "frame_id": str(msg.header.frame_id).lstrip("/"),
    }


def odometry_tq(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """Position (3,) and quaternion (4,) xyzw float64 of an Odometry's pose (T_odom_child)."""
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    return (
        np.array([p.x, p.y, p.z], dtype=np.float64),
        np.array([o.x, o.y, o.z, o.w], dtype=np.float64),
    )


def twist_values(msg: Any, msgtype: str) -> tuple[float, float]:
    """(v, omega): linear.x [m/s] and angular.z [rad/s] of a Twist or TwistStamped."""
    tw = msg.twist if msgtype == TWIST_STAMPED else msg
    return float(tw.linear.x), float(tw.angular.z)


def tf_edges(msg: Any) -> list[tuple[str, str, np.ndarray]]:
    """(parent, child, T_parent_child (4,4) float64) for each transform of a TFMessage."""
    out = []
    for tr in msg.transforms:
        t, r = tr.transform.translation, tr.transform.rotation
        T = pose_from_tq(np.array([t.x, t.y, t.z]), np.array([r.x, r.y, r.z, r.w]))
        out.append((str(tr.header.frame_id).lstrip("/"), str(tr.child_frame_id).lstrip("/"), T))
    return out


class MessageFactory:
    """Builds and serialises the messages ``write_bag`` and the test bags need.

    Args:
      ros2: build ROS 2 (CDR) messages if True, else ROS 1.
    """

    def __init__(self, ros2: bool):
        self.ros2 = ros2
        self.ts = typestore(ros2)
        self.T = self.ts.types

    def serialize(self, msg: Any) -> bytes:
        """Serialises a message for the bag's format."""
        if self.ros2:
            return bytes(self.ts.serialize_cdr(msg, msg.__msgtype__))
        return bytes(self.ts.serialize_ros1(msg, msg.__msgtype__))

    def _new(self, name: str, **kw: Any) -> Any:
        cls = self.T[name]
        fields = cls.__dataclass_fields__
        return cls(**{k: v for k, v in kw.items() if k in fields})

    def _cap(self, name: str) -> str:
        # ROS 1 CameraInfo spells D, K, R, P in capitals.
        return name.lower() if self.ros2 else name

    def time(self, ns: int) -> Any:
        if ns < 0:
            raise BagError(f"ROS time cannot be negative: {ns} ns")
        return self._new("builtin_interfaces/msg/Time", sec=ns // 1_000_000_000,
                         nanosec=ns % 1_000_000_000)  # fmt: skip

    def header(self, ns: int, frame_id: str, seq: int = 0) -> Any:
        return self._new("std_msgs/msg/Header", seq=seq, stamp=self.time(ns), frame_id=frame_id)

    def vector3(self, x: float, y: float, z: float) -> Any:
        return self._new("geometry_msgs/msg/Vector3", x=float(x), y=float(y), z=float(z))

    def compressed_image(self, ns: int, frame_id: str, data: bytes, fmt: str) -> Any:
        """CompressedImage with ``data`` (a PNG/JPEG file's bytes) and e.g. fmt="png"."""
        return self._new(
            COMPRESSED_IMAGE,
            header=self.header(ns, frame_id),
            format=f"bgr8; {fmt} compressed bgr8",
            data=np.frombuffer(data, dtype=np.uint8),
        )

    def image(self, ns: int, frame_id: str, array: np.ndarray, encoding: str) -> Any:
        """Image from an (H, W) or (H, W, C) array already in ``encoding``'s layout/dtype."""
        a = np.ascontiguousarray(array)
        h, w = a.shape[:2]
        step = a.nbytes // h
        return self._new(
            IMAGE,
            header=self.header(ns, frame_id),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=step,
            data=a.view(np.uint8).reshape(-1),
        )

    def camera_info(
        self, ns: int, frame_id: str, K: np.ndarray, width: int, height: int,
        D: np.ndarray | None = None,
    ) -> Any:  # fmt: skip
        """CameraInfo for a pinhole camera with ``K`` (3, 3) and distortion ``D`` (zeros)."""
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        P = np.concatenate([K, np.zeros((3, 1))], axis=1)
        D = np.zeros(5) if D is None else np.asarray(D, dtype=np.float64)
        roi = self._new(
            "sensor_msgs/msg/RegionOfInterest",
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False,
        )  # fmt: skip
        return self._new(
            CAMERA_INFO,
            header=self.header(ns, frame_id),
            height=int(height),
            width=int(width),
            distortion_model="plumb_bob",
            **{
                self._cap("D"): D,
                self._cap("K"): K.reshape(-1),
                self._cap("R"): np.eye(3).reshape(-1),
                self._cap("P"): P.reshape(-1),
            },
            binning_x=0,
            binning_y=0,
            roi=roi,
        )

    def _pose(self, T: np.ndarray) -> Any:
        T = np.asarray(T, dtype=np.float64)
        q = matrix_to_quat(T[:3, :3])
        return self._new(
            "geometry_msgs/msg/Pose",
            position=self._new("geometry_msgs/msg/Point", x=T[0, 3], y=T[1, 3], z=T[2, 3]),
            orientation=self._new(
                "geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]
            ),
        )

    def twist(self, v: float, omega: float) -> Any:
        return self._new(
            TWIST, linear=self.vector3(v, 0.0, 0.0), angular=self.vector3(0.0, 0.0, omega)
        )

    def twist_stamped(self, ns: int, frame_id: str, v: float, omega: float) -> Any:
        header = self.header(ns, frame_id)
        return self._new(TWIST_STAMPED, header=header, twist=self.twist(v, omega))

    def odometry(self, ns: int, frame_id: str, child_frame_id: str, T: np.ndarray) -> Any:
        """Odometry whose pose is ``T`` = T_frame_child (4, 4); zero twist and covariances."""
        cov = np.zeros(36, dtype=np.float64)
        return self._new(
            ODOMETRY,
            header=self.header(ns, frame_id),
            child_frame_id=child_frame_id,
            pose=self._new(
                "geometry_msgs/msg/PoseWithCovariance", pose=self._pose(T), covariance=cov
            ),
            twist=self._new(
                "geometry_msgs/msg/TwistWithCovariance", twist=self.twist(0.0, 0.0),
                covariance=cov.copy(),
            ),  # fmt: skip
        )

    def tf_message(self, transforms: list[tuple[int, str, str, np.ndarray]]) -> Any:
        """TFMessage from (stamp ns, parent, child, T_parent_child (4,4)) tuples."""
        items = []
        for ns, parent, child, T in transforms:
            T = np.asarray(T, dtype=np.float64)
            q = matrix_to_quat(T[:3, :3])
            tr = self._new(
                "geometry_msgs/msg/Transform",
                translation=self.vector3(*T[:3, 3]),
                rotation=self._new(
                    "geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]
                ),
            )
            items.append(
                self._new(
                    "geometry_msgs/msg/TransformStamped",
                    header=self.header(ns, parent),
                    child_frame_id=child,
                    transform=tr,
                )
            )
        return self._new(TF_MESSAGE, transforms=items)

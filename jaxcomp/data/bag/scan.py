"""Pass 1 of an extraction: everything small a bag holds (images are not decoded).

It iterates the image, depth, camera_info, odometry, command and ``/tf_static`` topics, keeping
only small things: image/depth header stamps (encodings are checked here), odometry poses,
commands, the first camera_info and the static transforms.

**Two clocks.** ``geometry_msgs/Twist`` has no header, so commands take the bag's *receive*
time, while images, depth and odometry carry their *header* stamps (sensor time).
``TwistStamped`` commands use their header stamp. On a robot whose recorder and sensors share
the clock this differs only by transport latency (milliseconds), but it mixes two clocks.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from jaxcomp.data import rosbag_msgs as rm
from jaxcomp.data.bag.config import Topics
from jaxcomp.data.bag.reader import Bag
from jaxcomp.errors import BagError


@dataclass
class Pass1:
    """What pass 1 keeps of a bag (stamps in integer nanoseconds), for sync and calibration.

    Attributes:
      image_stamps, depth_stamps, odom_stamps: header stamps [ns] of each image, depth image
        and odometry message, in bag order (strictly increasing).
      image_frame_id: the first image's ``frame_id`` (the optical frame), leading "/" removed.
      image_jpeg: the first image is a JPEG ``CompressedImage``.
      odom_t, odom_q: each odometry message's (3,) translation and (4,) quaternion (x, y, z, w).
      odom_frame, odom_child: the first odometry message's frame and child frame (the base).
      cmd_times: each command's time [ns]: the receive time of a Twist, the header stamp of a
        TwistStamped; cmd_values: its (v [m/s], omega [rad/s]).
      camera_info: the first camera_info's fields (:func:`jaxcomp.data.rosbag_msgs.
        camera_info_fields`), or None.
      tf: the static transforms, (parent, child, (4, 4) T_parent_child).
    """

    image_stamps: list[int] = field(default_factory=list)
    image_frame_id: str | None = None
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


def pass1(bag: Bag, topics: Topics) -> Pass1:
    """Pass 1: reads the small messages of ``topics`` (images only for their headers).

    Args:
      bag: the open bag.
      topics: the roles' topics (None or absent topics are skipped).

    Returns:
      The :class:`Pass1` of the bag.

    Raises:
      BagError: an unsupported image or depth encoding, stamps out of order, a non-finite or
        non-unit odometry pose, or a non-finite command (naming the topic and stamp).
    """
    p = Pass1()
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

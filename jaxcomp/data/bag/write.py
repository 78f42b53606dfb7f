"""``write_bag``: a sequence written as a ROS 1 or ROS 2 bag with the TerraSentia topics."""

from __future__ import annotations

import os
import shutil
import sqlite3
import tempfile
from pathlib import Path

import numpy as np
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2

from jaxcomp._io import check_output, partial_prefix, usual_mode
from jaxcomp.data import rosbag_msgs as rm
from jaxcomp.data.bag.config import PRESETS
from jaxcomp.data.sequence import load_sequence
from jaxcomp.data.sequence.reader import image_kind, read_image
from jaxcomp.errors import BagError

# Frame ids used by write_bag.
BAG_FRAMES = {
    "odom": "odom",
    "base": "base_link",
    "camera": "zed2_left_camera_optical_frame",
}


def _latched_qos() -> list:
    """ROS 2's equivalent of a latched ROS 1 topic (transient-local durability), for /tf_static."""

    forever = QosTime(2147483647, 4294967295)
    return [Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL,
                forever, forever, QosLiveliness.AUTOMATIC, forever, False)]  # fmt: skip


# builtin_interfaces/Time.sec is an int32 in ROS 2 (a uint32 in ROS 1): both hold [0, 2^31) s.
_ROS_TIME_END_S = 2**31


def check_bag_output(path: str | os.PathLike, ros2: bool = False, overwrite: bool = False,
                     what: str = "bag") -> Path:
    """Refuses, before any work, a bag output path that :func:`write_bag` would refuse.

    A ROS 1 bag is a file whose name ends in ``.bag``, a ROS 2 bag a folder; an existing one
    is replaced only with ``overwrite``; its parent must be a folder that can be written.

    Raises:
      JaxcompError: naming ``what`` (e.g. "--bag") and the path.
    """
    path = Path(path)
    check_output(path, "dir" if ros2 else "file", suffixes=() if ros2 else (".bag",),
                 what=what)  # fmt: skip
    if path.exists() and not overwrite:
        raise BagError(f"{path}: {what} exists already (use --overwrite)")
    return path


def _usual_modes(path: Path) -> None:
    """The usual permissions for a bag file, or a bag folder and its files (they are written
    under a 0700 temporary folder, and rosbags makes a ROS 2 bag folder 0755 whatever the
    umask)."""
    if path.is_dir():
        usual_mode(path, directory=True)
        for f in path.iterdir():
            usual_mode(f)
    else:
        usual_mode(path)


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
    stamp. The bag is written next to ``bag_path`` under a temporary name and renamed at the end,
    with the usual permissions under the umask: a failure leaves no bag (and an existing one, with
    ``overwrite``, in place).

    What it packs is checked as it goes: every colour image must decode as a complete PNG or
    JPEG of the size sequence.json gives (and depth images likewise), so that a bag that
    ``jaxcomp extract`` would refuse is never written.

    Args:
      sequence_dir: a jaxcomp-sequence/1 directory.
      bag_path: output ``.bag`` file (ROS 1) or bag directory (ROS 2).
      ros2: write a ROS 2 bag instead of ROS 1.
      storage: ROS 2 storage plugin, "sqlite3" or "mcap".
      overwrite: replace an existing bag.

    Returns:
      ``bag_path``.

    Raises:
      BagError: the output exists (without ``overwrite``), a timestamp is outside ROS time, or
        the sequence has no commands (``has_commands`` false).
      SequenceError: the sequence is invalid, or an image is missing, undecodable, truncated or
        of the wrong size (naming the file and frame).
      JaxcompError: the output path is of the wrong kind or lies under a file.
    """

    seq_dir = Path(sequence_dir)
    out = Path(bag_path)
    if storage not in ("sqlite3", "mcap"):
        raise BagError(f"{out}: unknown ROS 2 storage {storage!r} (sqlite3 or mcap)")
    check_bag_output(out, ros2, overwrite)
    seq = load_sequence(seq_dir)
    if not seq.has_commands:
        raise BagError(f"{seq_dir}: the sequence has no commands (sequence.json: has_commands "
                       "false); a bag needs the command topic that extract and replay read")
    meta = seq.meta
    preset = PRESETS["terrasentia"].topics
    fac = rm.MessageFactory(ros2)
    T_bc = np.asarray(meta.T_base_camera, dtype=np.float64)
    T_cb = np.linalg.inv(T_bc)
    f_odom, f_base, f_cam = BAG_FRAMES["odom"], BAG_FRAMES["base"], BAG_FRAMES["camera"]

    def to_ns(t: float, what: str) -> int:
        if not 0 <= float(t) < _ROS_TIME_END_S:
            raise BagError(f"{seq_dir}: {what} has timestamp {float(t)!r} s, outside ROS time "
                           f"[0, 2^31) s")  # fmt: skip
        return round(float(t) * 1e9)

    frame_ns = [to_ns(t, f"frame {i}") for i, t in enumerate(seq.timestamps)]
    cmd_t, cmd_v = seq.commands()
    cmd_ns = [to_ns(t, f"command {i}") for i, t in enumerate(cmd_t)]

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_parent = Path(tempfile.mkdtemp(prefix=partial_prefix(out), dir=out.parent))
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
                # The file's own bytes go into the bag, once decoded here: extract decodes them.
                data, _ = read_image(seq.rgb_path(i), "rgb", i, meta)
                put(c_rgb, ns, fac.compressed_image(ns, f_cam, data, image_kind(data)))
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
        _usual_modes(tmp)
        if out.exists():
            # Moved aside, not deleted, until the new bag is in place.
            os.replace(out, tmp_parent / f"{out.name}.old")
        os.replace(tmp, out)
    except sqlite3.Error as e:  # ROS 2's sqlite3 storage: "database or disk is full", ...
        raise BagError(f"{out}: cannot write the bag ({e})") from None
    finally:
        shutil.rmtree(tmp_parent, ignore_errors=True)
    return out

"""``write_bag``: a sequence written as a ROS 1 or ROS 2 bag with the TerraSentia topics."""

from __future__ import annotations

import csv
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from jaxcomp.data import rosbag_msgs as rm
from jaxcomp.data.bag.config import PRESETS
from jaxcomp.errors import BagError

# Frame ids used by write_bag.
BAG_FRAMES = {
    "odom": "odom",
    "base": "base_link",
    "camera": "zed2_left_camera_optical_frame",
}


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

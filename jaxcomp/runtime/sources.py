"""Recorded streams to replay: a ``jaxcomp-sequence/1`` directory, or a ROS 1 / ROS 2 bag.

Both give what the robot would send, without extracting anything to disk first:

* ``meta``: a :class:`jaxcomp.data.sequence.SequenceMeta` (name, stage, terrain for the
  dynamics groups; size, K, camera mount), and ``camera``, the :class:`CameraModel`;
* ``timestamps`` (N,) and ``poses`` (N, 4, 4) T_world_camera of every frame (its odometry),
  ``commands`` (times (M,), values (M, 2)) and ``has_depth``;
* ``frames()``: the frames in stamp order as :class:`SourceFrame` s, read one at a time: the
  colour image as its JPEG/PNG bytes where it is compressed (the receiver decodes it), and the
  depth.

A bag is read as ``jaxcomp extract`` reads it (:mod:`jaxcomp.data.bag`: the same topic
selection, presets, calibration and sync rules, so a frame is a colour image at its own stamp
with odometry interpolated there), in two streaming passes: pass 1 for the stamps, poses,
commands and calibration, pass 2 (``frames()``, through
:func:`jaxcomp.data.bag.extract.pair_frames`) for the images. Beyond extraction it refuses a
bag whose odometry stops more than ``ODOM_END_TOLERANCE_S`` before its last image (the replay
would silently lose its end).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from jaxcomp.data import rosbag_msgs as rm
from jaxcomp.data.bag.config import ExtractConfig, Topics
from jaxcomp.data.bag.extract import bag_stem, pair_frames, plan_bag, select_topics
from jaxcomp.data.bag.reader import Bag
from jaxcomp.data.bag.scan import pass1
from jaxcomp.data.sequence import SequenceMeta, load_sequence
from jaxcomp.errors import BagError, JaxcompError, SequenceError
from jaxcomp.runtime.core import CameraModel, EncodedDepth, SourceFrame

__all__ = [
    "ReplaySource",
    "SequenceSource",
    "BagSource",
    "open_source",
    "ODOM_END_TOLERANCE_S",
]

ODOM_END_TOLERANCE_S = 0.5


class ReplaySource:
    """What every source gives (see the module docstring)."""

    path: Path
    kind: str
    meta: Any
    camera: CameraModel
    timestamps: np.ndarray
    poses: np.ndarray
    commands: tuple[np.ndarray, np.ndarray]
    has_depth: bool

    def frames(self) -> Iterator[SourceFrame]:
        raise NotImplementedError

    def describe(self) -> dict[str, Any]:
        """A JSON-able description (for stats.json)."""
        t = self.timestamps
        return {"path": str(self.path), "kind": self.kind, "name": self.meta.name,
                "stage": self.meta.stage, "terrain": getattr(self.meta, "terrain", None),
                "frames": int(t.size), "duration_s": float(t[-1] - t[0]) if t.size else 0.0,
                "first_stamp": float(t[0]) if t.size else None,
                "width": self.camera.width, "height": self.camera.height,
                "depth": bool(self.has_depth), "commands": int(len(self.commands[0]))}

    def close(self) -> None:
        """Releases what the source holds open."""


def _camera(meta) -> CameraModel:
    return CameraModel(int(meta.width), int(meta.height), np.asarray(meta.K, np.float64),
                       np.asarray(meta.T_base_camera, np.float64))


class SequenceSource(ReplaySource):
    """A ``jaxcomp-sequence/1`` directory: its rgb files' bytes are what the robot sends; depth
    travels as its 16-bit PNG."""

    kind = "sequence"

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.seq = load_sequence(self.path)
        self.meta = self.seq.meta
        self.camera = _camera(self.meta)
        self.timestamps = np.asarray(self.seq.timestamps, np.float64)
        self.poses = np.asarray(self.seq.poses, np.float64)
        self.commands = self.seq.commands()
        self.has_depth = bool(self.seq.has_depth)
        if not self.seq.has_commands:
            raise SequenceError(f"{self.path}: the sequence has no commands (sequence.json: "
                                "has_commands false); a replay rolls the robot forward with "
                                "them")
        if len(self.commands[0]) == 0:
            raise SequenceError(f"{self.path}: no commands to roll the robot forward with")

    def frames(self) -> Iterator[SourceFrame]:
        scale = float(self.meta.depth_scale)
        for i in range(len(self.timestamps)):
            try:
                rgb = self.seq.rgb_path(i).read_bytes()
                dpath = self.seq.depth_path(i)
                depth = EncodedDepth(dpath.read_bytes(), scale) if dpath is not None else None
            except OSError as e:
                raise SequenceError(f"{self.path}: frame {i}: cannot read: "
                                    f"{e.strerror or e}") from None
            yield SourceFrame(i, float(self.timestamps[i]), rgb, depth, self.poses[i])


class BagSource(ReplaySource):
    """A ROS 1 ``.bag`` file or a ROS 2 bag folder, read as ``jaxcomp extract`` reads it.

    Args:
      path: the bag.
      preset: a :data:`jaxcomp.data.bag.PRESETS` name, or None (each role: the bag's only
        topic of its type).
      topics: topic names overriding the preset's.
      use_depth: read the depth topic if there is one.
      stage, terrain: the crop stage and terrain name of the drive (its dynamics group; a
        bag records neither): "unknown" and none by default.

    Raises:
      BagError: not a bag, a required topic missing (the image, odometry, commands,
        camera_info), nothing to sync, odometry that stops before the images do, ... (one
        line naming the bag).
      ConfigError: an unknown preset.
    """

    def __init__(self, path: str | os.PathLike, preset: str | None = None, topics=None,
                 use_depth: bool = True, stage: str | None = None,
                 terrain: str | None = None) -> None:
        self.path = Path(path)
        config = ExtractConfig(preset=preset, topics=topics or Topics(), use_depth=use_depth,
                               stage=stage or "unknown", terrain=terrain)
        self._bag = bag = Bag(self.path)
        try:
            self.kind = "ros2 bag" if bag.is2 else "ros1 bag"
            self.topics = topics = select_topics(bag, config)
            p1 = pass1(bag, topics)
            self._check_odometry_span(p1, topics)
            bp = plan_bag(bag, topics, p1, config)
            self._plan = plan = bp.plan
            ci = p1.camera_info
            w, h = (ci["width"], ci["height"]) if ci is not None else self._first_size()
            self.source = {"bag": str(self.path), "preset": preset,
                           "topics": {k: getattr(topics, k) for k in Topics.__dataclass_fields__},
                           "T_base_camera_from": bp.T_base_camera_from,
                           "images_in_bag": len(p1.image_stamps),
                           "frames_dropped": {k: v for k, v in plan.dropped.items() if v}}
            self.meta = SequenceMeta(name=bag_stem(self.path), stage=config.stage,
                                     rate_hz=bp.rate_hz, width=int(w), height=int(h), K=bp.K,
                                     depth_scale=1000.0, depth_range=(0.2, 20.0),
                                     T_base_camera=bp.T_base_camera, source=self.source,
                                     terrain=config.terrain)
            self.camera = _camera(self.meta)
            self.timestamps = np.asarray(plan.times, np.float64)
            self.poses = bp.T_world_camera
            ct = np.asarray(p1.cmd_times, np.int64)
            order = np.argsort(ct, kind="stable")
            self.commands = (ct[order] / 1e9,
                             np.asarray(p1.cmd_values, np.float64).reshape(-1, 2)[order])
            self.has_depth = plan.depth_ns is not None
        except BaseException:
            bag.close()
            raise

    def _check_odometry_span(self, p1, topics) -> None:
        if not p1.image_stamps or not p1.odom_stamps:
            return  # sync names the empty topic
        img_end, odo_end = p1.image_stamps[-1], p1.odom_stamps[-1]
        gap = (img_end - odo_end) / 1e9
        if gap > ODOM_END_TOLERANCE_S:
            after = int(np.sum(np.asarray(p1.image_stamps) > odo_end))
            raise BagError(f"{self.path}: odometry topic {topics.odom} stops at "
                           f"{odo_end / 1e9:.3f} s, {gap:.2f} s before the last image on "
                           f"{topics.image} ({after} images after it); the replay needs "
                           "odometry to the end")

    def _first_size(self) -> tuple[int, int]:
        for topic, msgtype, _t, msg in self._bag.messages([self.topics.image]):
            img = rm.decode_color(msg, msgtype, f"{self.path}: topic {topic}")
            return img.shape[1], img.shape[0]
        raise BagError(f"{self.path}: image topic {self.topics.image} has no messages")

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), **self.source}

    def frames(self) -> Iterator[SourceFrame]:
        """Pass 2: each synced frame's image (and depth) in stamp order."""

        for i, rgb_item, depth_item in pair_frames(self._bag, self.topics, self._plan):
            yield self._frame(i, rgb_item, depth_item)

    def _frame(self, i: int, rgb_item, depth_item) -> SourceFrame:
        plan = self._plan
        ns = int(plan.image_ns[i])
        where = f"{self.path}: topic {self.topics.image}, frame {i} at stamp {rm.fmt_stamp(ns)} s"
        msgtype, msg = rgb_item
        if msgtype == rm.COMPRESSED_IMAGE:
            rgb: bytes | np.ndarray = bytes(np.asarray(msg.data, np.uint8))  # decoded on arrival
        else:
            rgb = rm.decode_color(msg, msgtype, where)
        depth = None
        if depth_item is not None:
            dns = int(plan.depth_ns[i])
            mt, dmsg = depth_item
            depth = rm.decode_depth(dmsg, mt, f"{self.path}: topic {self.topics.depth}, frame "
                                              f"{i} at stamp {rm.fmt_stamp(dns)} s")
        return SourceFrame(i, float(self.timestamps[i]), rgb, depth, self.poses[i])

    def close(self) -> None:
        self._bag.close()


def open_source(path: str | os.PathLike, preset: str | None = None, topics=None,
                use_depth: bool = True, stage: str | None = None,
                terrain: str | None = None) -> ReplaySource:
    """A sequence directory (it holds ``sequence.json``) or a bag, opened for replay.

    Args:
      path: the source.
      preset, topics, use_depth, stage, terrain: a bag's (see :class:`BagSource`); a
        sequence has its own topics-free frames and its own stage and terrain.

    Raises:
      SequenceError, BagError: not a sequence or a bag, or one that cannot be replayed.
      JaxcompError: a bag's options given for a sequence.
    """
    p = Path(path)
    if p.is_dir() and (p / "sequence.json").exists():
        given = [name for name, v in (("--preset", preset), ("--stage", stage),
                                      ("--terrain", terrain)) if v is not None]
        if topics is not None and any(v is not None for k, v in vars(topics).items()
                                      if k != "tf_static"):
            given.insert(1, "--topics")
        if given:
            verb = "applies" if len(given) == 1 else "apply"
            raise JaxcompError(f"{p}: {', '.join(given)} {verb} to bags, not to a sequence "
                               "(it has its own)")
        return SequenceSource(p)
    if not p.exists():
        raise JaxcompError(f"{p}: no such sequence folder or bag")
    return BagSource(p, preset=preset, topics=topics, use_depth=use_depth, stage=stage,
                     terrain=terrain)

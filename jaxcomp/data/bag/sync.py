"""Which colour images of a bag become frames, with which pose, depth and command.

A frame is one colour image, stamped with the image's own header stamp (images are never
interpolated). It is kept when

- odometry samples exist on both sides of the stamp (or exactly at it), at most
  ``odom_max_gap_s`` (default 0.2 s) apart; the base pose is interpolated between them
  (linear in translation, slerp in rotation);
- if a depth topic is used, a depth image has a stamp within ``sync_tolerance_s`` (default
  10 ms, a third of a 30 Hz frame period) of the image stamp: the nearest one is taken;
- at least one command was issued at or before the stamp: a frame's (v, omega) is the last
  command issued at or before it (zero-order hold, the command "in effect").

With ``rate_hz`` set, of the synced frames only the one nearest each tick ``t0 + k / rate_hz``
of a clock started at the first synced frame is kept (each frame at most once).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jaxcomp.data.bag.config import ExtractConfig, Topics
from jaxcomp.data.bag.reader import Bag
from jaxcomp.data.bag.scan import Pass1
from jaxcomp.data.poses import interpolate_poses, pose_from_tq
from jaxcomp.data.stamps import nearest_index, select_rate
from jaxcomp.errors import BagError


@dataclass
class Plan:
    """The frames of a bag: which images, with which depth image, pose and command.

    Attributes:
      image_ns: (F,) int64 header stamp [ns] of each frame's colour image.
      depth_ns: (F,) int64 header stamp [ns] of each frame's depth image, or None (no depth).
      times: (F,) float64 frame times [s] (the image stamps).
      T_odom_base: (F, 4, 4) float64 base pose in the odometry frame, interpolated at each frame.
      commands: (F, 2) float64 (v [m/s], omega [rad/s]) in effect at each frame.
      dropped: images dropped, by reason (zero counts included).
    """

    image_ns: np.ndarray
    depth_ns: np.ndarray | None
    times: np.ndarray
    T_odom_base: np.ndarray
    commands: np.ndarray
    dropped: dict[str, int]


def sync(p: Pass1, config: ExtractConfig, bag: Bag, topics: Topics) -> Plan:
    """Chooses the frames by the rules of the module docstring.

    Args:
      p: pass 1 of the bag.
      config: the extraction settings (``odom_max_gap_s``, ``sync_tolerance_s``, ``rate_hz``).
      bag: the bag (for its path in errors).
      topics: the roles' topics (``depth`` None: no depth).

    Returns:
      The :class:`Plan`, F >= 1 frames in stamp order.

    Raises:
      BagError: no images, odometry or commands, or none of the images could be synced.
    """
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
        depth_ns = dep[nearest_index(dep, img)]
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
        sel = select_rate(times, config.rate_hz)
        idx, times = idx[sel], times[sel]

    odo_s = odo / 1e9
    poses = pose_from_tq(np.stack(p.odom_t), np.stack(p.odom_q))
    if odo.size == 1:
        T_ob = np.repeat(poses, idx.size, axis=0)
    else:
        # Query exactly at sample times where they coincide (np.interp-style is exact there).
        T_ob = interpolate_poses(odo_s, poses, np.clip(times, odo_s[0], odo_s[-1]))
    return Plan(
        image_ns=img[idx],
        depth_ns=None if depth_ns is None else depth_ns[idx],
        times=times,
        T_odom_base=T_ob,
        commands=cv[c[idx]],
        dropped=dropped,
    )

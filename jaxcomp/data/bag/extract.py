"""``extract_bag``: one bag to one ``jaxcomp-sequence/1`` directory, in two streaming passes.

Each role's topic (image, depth, camera_info, odometry, command) is the explicit one, else the
preset's, else (without a preset) the bag's only topic of the right type.

* **Pass 1** (:mod:`~jaxcomp.data.bag.scan`) keeps only stamps, poses, commands, the
  camera_info and the static transforms;
* **Sync** (:mod:`~jaxcomp.data.bag.sync`) chooses the frames, and
  :mod:`~jaxcomp.data.bag.calib` gives K and the camera mount (:func:`plan_bag`, both);
* **Pass 2** (:func:`pair_frames`) iterates the image and depth topics again and gives each
  chosen frame as soon as its colour and depth images have both been seen (a small buffer
  absorbs the arrival skew between the two topics); only these messages are decoded and written.
  The :class:`SequenceWriter` writes into a ``.partial-*`` directory and renames it at the end,
  so a killed run never leaves a sequence that looks complete.

The replay's :class:`jaxcomp.runtime.sources.BagSource` reads a bag through the same
:func:`select_topics`, :func:`~jaxcomp.data.bag.scan.pass1`, :func:`plan_bag` and
:func:`pair_frames`.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from jaxcomp import interrupts
from jaxcomp._io import check_output
from jaxcomp._progress import tqdm
from jaxcomp.data import rosbag_msgs as rm
from jaxcomp.data.bag.calib import resolve_K, resolve_T_base_camera
from jaxcomp.data.bag.config import PRESETS, ExtractConfig, Topics, robot_geometry
from jaxcomp.data.bag.reader import Bag, check_bag_input
from jaxcomp.data.bag.scan import Pass1, pass1
from jaxcomp.data.bag.sync import Plan, sync
from jaxcomp.data.sequence import SequenceMeta, SequenceWriter
from jaxcomp.errors import BagError, JaxcompError


def bag_stem(path: str | os.PathLike) -> str:
    """Output name of a bag: the file stem of a ROS 1 bag, the directory name of a ROS 2 bag."""
    p = Path(path)
    return p.stem if p.suffix == ".bag" else p.name


def check_extract_paths(bag_path: str | os.PathLike, out_dir: str | os.PathLike,
                        config: ExtractConfig) -> Path:
    """Refuses, before any work, a bag that is not one or an output :func:`extract_bag` cannot
    write.

    Returns:
      The output sequence folder, ``out_dir/<name or bag stem>``.

    Raises:
      BagError: the bag is missing or not a bag (:func:`~jaxcomp.data.bag.reader.check_bag_input`),
        or the output sequence exists and ``config.overwrite`` is not set.
      JaxcompError: ``out_dir`` or the output sequence is a file or lies under one.
    """
    path = Path(bag_path)
    check_bag_input(path)
    out = Path(out_dir) / (config.name or bag_stem(path))
    check_output(out_dir, "dir", what="output folder")
    check_output(out, "dir", what="output sequence")
    if out.exists() and not config.overwrite:
        raise BagError(f"{out}: output sequence exists already (use --overwrite)")
    return out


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


def _resolve_topics(bag: Bag, config: ExtractConfig) -> Topics:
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


def _require_topics(bag: Bag, topics: Topics, config: ExtractConfig) -> None:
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


def select_topics(bag: Bag, config: ExtractConfig) -> Topics:
    """Each role's topic, checked against the bag.

    Explicit (``config.topics``) > preset > the bag's only topic of the right type. The depth
    topic is dropped (None) when ``config.use_depth`` is off or the bag lacks it: depth is
    optional.

    Args:
      bag: the open bag.
      config: the extraction settings (``preset``, ``topics``, ``use_depth``, ``K``).

    Returns:
      The Topics to read.

    Raises:
      BagError: several candidate topics for a role, a required topic (image, odometry,
        commands, camera_info without ``--K``) missing, or a topic of the wrong type.
    """
    topics = _resolve_topics(bag, config)
    _require_topics(bag, topics, config)
    if not config.use_depth or (topics.depth is not None
                                and topics.depth not in bag.topic_types()):
        topics = replace(topics, depth=None)
    return topics


@dataclass(frozen=True)
class BagPlan:
    """What calibration and sync make of a bag's pass 1: everything but the images.

    Attributes:
      K: (3, 3) float64 intrinsics.
      T_base_camera: (4, 4) float64 camera mount.
      T_base_camera_from: where the mount came from ("flag", the /tf_static chain, a preset).
      plan: the synced frames (:class:`~jaxcomp.data.bag.sync.Plan`).
      T_world_camera: (F, 4, 4) float64 camera pose of each frame, world = the odometry frame.
      rate_hz: ``config.rate_hz``, else 1 / the median frame interval (1.0 for one frame).
    """

    K: np.ndarray
    T_base_camera: np.ndarray
    T_base_camera_from: str
    plan: Plan
    T_world_camera: np.ndarray
    rate_hz: float


def plan_bag(bag: Bag, topics: Topics, p1: Pass1, config: ExtractConfig) -> BagPlan:
    """K, the camera mount (:mod:`~jaxcomp.data.bag.calib`) and the frames
    (:mod:`~jaxcomp.data.bag.sync`) of a bag after pass 1.

    Args:
      bag: the open bag.
      topics: the topics read (:func:`select_topics`).
      p1: pass 1 of the bag (:func:`~jaxcomp.data.bag.scan.pass1`).
      config: the extraction settings.

    Returns:
      The :class:`BagPlan`.

    Raises:
      BagError: no usable K or camera mount, nothing to sync, or a non-finite camera pose.
      ConfigError: an invalid ``--K`` or ``--T-base-camera``.
    """
    K = resolve_K(p1, config, bag, topics)
    T_bc, T_src = resolve_T_base_camera(p1, config, bag, topics)
    plan = sync(p1, config, bag, topics)
    T_wc = plan.T_odom_base @ T_bc
    if not np.all(np.isfinite(T_wc)):
        raise BagError(f"{bag.path}: non-finite camera pose after interpolation")
    rate = config.rate_hz
    if rate is None:
        rate = 1.0 / float(np.median(np.diff(plan.times))) if plan.times.size > 1 else 1.0
    return BagPlan(K, T_bc, T_src, plan, T_wc, float(rate))


def pair_frames(bag: Bag, topics: Topics, plan: Plan
                ) -> Iterator[tuple[int, tuple[str, Any], tuple[str, Any] | None]]:
    """Pass 2: each planned frame's colour (and depth) message, in frame order, undecoded.

    A frame is given as soon as both of its messages have been read; those that arrive early
    wait in a buffer, and a depth message shared by several frames is kept until its last one.

    Args:
      bag: the open bag.
      topics: the topics read.
      plan: the synced frames.

    Yields:
      (frame index i, (msgtype, colour message), (msgtype, depth message) or None without
      depth).

    Raises:
      BagError: a frame's colour or depth image is not in the bag on this pass.
    """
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
            depth_item = None
            if plan.depth_ns is not None:
                dns = int(plan.depth_ns[nxt])
                depth_item = pending_depth[dns]
                depth_users[dns] -= 1
                if depth_users[dns] == 0:
                    del pending_depth[dns]
            yield nxt, pending_rgb.pop(nxt), depth_item
            nxt += 1
    if nxt < n:
        missing = "colour image" if nxt not in pending_rgb else "depth image"
        raise BagError(
            f"{bag.path}: frame {nxt} (stamp {rm.fmt_stamp(int(plan.image_ns[nxt]))} s): its "
            f"{missing} was not found in the second pass"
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
        of order, missing camera_info, nothing to sync, or an existing output sequence (without
        ``config.overwrite``); nothing is left in ``out_dir`` then.
    """

    config = config or ExtractConfig()
    path = Path(bag_path)
    out = check_extract_paths(path, out_dir, config)
    name = out.name
    bag = Bag(path)
    try:
        topics = select_topics(bag, config)
        p1 = pass1(bag, topics)
        bp = plan_bag(bag, topics, p1, config)
        K, T_bc, plan = bp.K, bp.T_base_camera, bp.plan
        rgb_format = config.rgb_format
        if rgb_format == "auto":
            rgb_format = "jpg" if p1.image_jpeg else "png"
        ci = p1.camera_info
        source = {
            "bag": str(path),
            "preset": config.preset,
            "topics": {k: getattr(topics, k) for k in Topics.__dataclass_fields__},
            "odom_frame": p1.odom_frame,
            "base_frame": p1.odom_child,
            "camera_frame": p1.image_frame_id,
            "T_base_camera_from": bp.T_base_camera_from,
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
                name=name, stage=config.stage, rate_hz=bp.rate_hz, width=int(w), height=int(h),
                K=K, depth_scale=float(config.depth_scale),
                depth_range=tuple(config.depth_range), T_base_camera=T_bc, source=source,
                terrain=config.terrain, robot=robot_geometry(config),
            )  # fmt: skip
            state["meta"] = meta
            state["writer"] = SequenceWriter(out, meta, rgb_format=rgb_format,
                                             jpeg_quality=config.jpeg_quality,
                                             overwrite=config.overwrite)  # fmt: skip
            return state["writer"]

        try:
            _pass2(bag, topics, plan, bp.T_world_camera, make_writer, state, progress, name)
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
    bar = tqdm(total=plan.image_ns.size, desc=f"extract {name}", unit="frame",
               disable=not progress, leave=False)  # fmt: skip
    try:
        for i, rgb_item, depth_item in pair_frames(bag, topics, plan):
            interrupts.checkpoint("work")
            _write_frame(bag, topics, plan, T_wc, i, rgb_item, depth_item, make_writer, state)
            bar.update(1)
    finally:
        bar.close()


def _write_frame(bag, topics, plan, T_wc, i, rgb_item, depth_item, make_writer, state) -> None:
    ns = int(plan.image_ns[i])
    where = f"{bag.path}: topic {topics.image}, frame {i} at stamp {rm.fmt_stamp(ns)} s"
    rgb = rm.decode_color(rgb_item[1], rgb_item[0], where)
    writer = state["writer"] or make_writer(rgb)
    meta = state["meta"]
    if rgb.shape[:2] != (meta.height, meta.width):
        raise BagError(f"{where}: image is {rgb.shape[1]}x{rgb.shape[0]}, frame 0 was "
                       f"{meta.width}x{meta.height}")  # fmt: skip
    depth = None
    if depth_item is not None:
        dns = int(plan.depth_ns[i])
        dwhere = f"{bag.path}: topic {topics.depth}, frame {i} at stamp {rm.fmt_stamp(dns)} s"
        depth = rm.decode_depth(depth_item[1], depth_item[0], dwhere)
        if depth.shape != (meta.height, meta.width):
            raise BagError(f"{dwhere}: depth is {depth.shape[1]}x{depth.shape[0]}, the colour "
                           f"images are {meta.width}x{meta.height}")  # fmt: skip
    v, w = plan.commands[i]
    writer.add_frame(plan.times[i], rgb, depth, T_wc[i], float(v), float(w))


def _extract_one(bag: str, out: str, config: ExtractConfig) -> str:
    return str(extract_bag(bag, out, config, progress=False))


def extract_bags(bags, out_dir, config: ExtractConfig, jobs: int | None = None,
                 progress: bool = True, report=print) -> list[str]:
    """Extracts several bags into ``out_dir``, one process per bag (``jobs`` at a time).

    A bag that fails does not stop the others: its one-line error is collected.

    Args:
      bags: bag paths (ROS 1 files or ROS 2 folders).
      out_dir: the folder the sequences go into (``out_dir/<bag stem>``).
      config: the extraction settings.
      jobs: processes (default: min(bags, CPUs)).
      progress: show a bar (per frame for one bag, per bag for several).
      report: called with each written sequence's path.

    Returns:
      The error messages of the bags that failed (empty: all written).
    """

    bags = list(bags)
    failures: list[str] = []
    if len(bags) == 1:
        report(extract_bag(bags[0], out_dir, config, progress=progress))
        return failures
    jobs = min(jobs or os.cpu_count() or 1, len(bags))
    if jobs == 1:
        for b in tqdm(bags, desc="bags", unit="bag", disable=not progress):
            try:
                report(extract_bag(b, out_dir, config, progress=False))
            except JaxcompError as e:
                failures.append(str(e))
        return failures
    # spawn, not fork: the parent may hold threads (JAX, tqdm) that fork would copy mid-state.
    with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as pool:
        futures = {pool.submit(_extract_one, str(b), str(out_dir), config): b for b in bags}
        for fut in tqdm(as_completed(futures), total=len(futures), desc="bags", unit="bag",
                        disable=not progress):  # fmt: skip
            try:
                report(fut.result())
            except JaxcompError as e:
                failures.append(str(e))
    return failures

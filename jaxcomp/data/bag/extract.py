"""``extract_bag``: one bag to one ``jaxcomp-sequence/1`` directory, in two streaming passes.

Each role's topic (image, depth, camera_info, odometry, command) is the explicit one, else the
preset's, else (without a preset) the bag's only topic of the right type.

* **Pass 1** (:mod:`~jaxcomp.data.bag.scan`) keeps only stamps, poses, commands, the
  camera_info and the static transforms;
* **Sync** (:mod:`~jaxcomp.data.bag.sync`) chooses the frames, and
  :mod:`~jaxcomp.data.bag.calib` gives K and the camera mount;
* **Pass 2** iterates the image and depth topics again, decodes only the chosen messages and
  writes each frame as soon as its colour and depth images have both been seen (a small buffer
  absorbs the arrival skew between the two topics). The :class:`SequenceWriter` writes into a
  ``.partial-*`` directory and renames it at the end, so a killed run never leaves a sequence
  that looks complete.
"""

from __future__ import annotations

import os
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from jaxcomp._io import check_output
from jaxcomp.data import rosbag_msgs as rm
from jaxcomp.data.bag.calib import _resolve_K, _resolve_T_base_camera
from jaxcomp.data.bag.config import PRESETS, ExtractConfig, Topics
from jaxcomp.data.bag.reader import _Bag, check_bag_input
from jaxcomp.data.bag.scan import _pass1
from jaxcomp.data.bag.sync import _sync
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
    from jaxcomp.data.sequence import SequenceMeta, SequenceWriter

    config = config or ExtractConfig()
    path = Path(bag_path)
    out = check_extract_paths(path, out_dir, config)
    name = out.name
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
                terrain=config.terrain,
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
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from multiprocessing import get_context

    from tqdm import tqdm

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

"""The intrinsics and the camera mount of an extraction.

``K`` is the explicit one (``--K``), else the first camera_info's; a camera_info with non-zero
distortion is refused unless it or the image topic is a rectified stream (``rect`` in the name)
or ``ignore_distortion`` is set.

**Poses.** ``T_world_camera = T_odom_base(t) @ T_base_camera``, with world = the odometry's
frame. ``T_base_camera`` is taken, in this order of precedence, from

1. an explicit ``T_base_camera`` (the ``--T-base-camera`` flag);
2. ``/tf_static``, chained from the odometry's ``child_frame_id`` (the base) to the image's
   ``frame_id`` (the optical frame) through any intermediate frames;
3. the preset.
"""

from __future__ import annotations

import numpy as np

from jaxcomp.data.bag.config import (
    PRESETS,
    ExtractConfig,
    Topics,
    intrinsics_matrix,
    rigid_matrix,
)
from jaxcomp.data.bag.reader import Bag
from jaxcomp.data.bag.scan import Pass1
from jaxcomp.data.sequence.schema import K_problem
from jaxcomp.errors import BagError


def tf_chain(edges: list[tuple[str, str, np.ndarray]], src: str, dst: str) -> np.ndarray | None:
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


def resolve_T_base_camera(
    p: Pass1, config: ExtractConfig, bag: Bag, topics: Topics
) -> tuple[np.ndarray, str]:
    """The camera mount, by the precedence of the module docstring: flag, /tf_static, preset.

    Args:
      p: pass 1 of the bag (its static transforms and frame names).
      config: the extraction settings (``T_base_camera``, ``preset``).
      bag: the bag (for its path in errors).
      topics: the roles' topics (``tf_static``).

    Returns:
      (T_base_camera (4, 4) float64, where it came from: "flag", "<tf topic>: base -> camera"
      or "preset <name>").

    Raises:
      BagError: a non-finite /tf_static chain, or no source of the mount at all.
      ConfigError: an invalid ``--T-base-camera`` matrix.
    """
    if config.T_base_camera is not None:
        return rigid_matrix(config.T_base_camera, "--T-base-camera"), "flag"
    base, cam = p.odom_child or "", p.image_frame_id or ""
    if p.tf:
        T = tf_chain(p.tf, base, cam)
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


def resolve_K(p: Pass1, config: ExtractConfig, bag: Bag, topics: Topics) -> np.ndarray:
    """The intrinsics: ``config.K`` if given, else the first camera_info's.

    Args:
      p: pass 1 of the bag (its first camera_info).
      config: the extraction settings (``K``, ``ignore_distortion``).
      bag: the bag (for its path and topic list in errors).
      topics: the roles' topics (``camera_info``, ``image``: "rect" in either name marks a
        rectified stream).

    Returns:
      (3, 3) float64 K.

    Raises:
      BagError: no camera_info and no ``--K``, an invalid K, or non-zero distortion on a stream
        not marked rectified (without ``ignore_distortion``).
      ConfigError: an invalid ``--K``.
    """
    if config.K is not None:
        return intrinsics_matrix(config.K, "--K")
    ci = p.camera_info
    if ci is None:
        raise BagError(
            f"{bag.path}: camera_info topic {topics.camera_info} has no messages and no --K was "
            f"given; topics in the bag: {bag.topic_list()}"
        )
    K = ci["K"]
    why = K_problem(K) if np.all(np.isfinite(K)) else "not finite"
    if why is not None:
        raise BagError(f"{bag.path}: topic {topics.camera_info}: invalid K {K.tolist()}: {why}")
    rect = "rect" in (topics.camera_info or "") or "rect" in (topics.image or "")
    if np.any(ci["D"] != 0) and not (rect or config.ignore_distortion):
        raise BagError(
            f"{bag.path}: topic {topics.camera_info}: non-zero distortion D={ci['D'].tolist()} "
            f"({ci['distortion_model']}), and neither it nor the image topic {topics.image} is "
            "a rectified stream ('rect' in the name); jaxcomp needs rectified pinhole images. "
            "Pass --ignore-distortion to use the images as they are"
        )
    return K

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
from jaxcomp.data.bag.reader import _Bag
from jaxcomp.data.bag.scan import _Pass1
from jaxcomp.data.sequence.schema import K_problem
from jaxcomp.errors import BagError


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


def _resolve_T_base_camera(
    p: _Pass1, config: ExtractConfig, bag: _Bag, topics: Topics
) -> tuple[np.ndarray, str]:
    if config.T_base_camera is not None:
        return rigid_matrix(config.T_base_camera, "--T-base-camera"), "flag"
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

"""Small random jaxcomp-sequence/1 directories written through SequenceWriter."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxcomp.data.poses import pose_from_tq
from jaxcomp.data.sequence import SequenceMeta, SequenceWriter


def small_meta(width: int = 32, height: int = 24, **kw) -> SequenceMeta:
    """A valid SequenceMeta for a tiny test sequence."""
    K = [[40.0, 0.0, (width - 1) / 2], [0.0, 40.0, (height - 1) / 2], [0.0, 0.0, 1.0]]
    T_base_camera = np.array(
        [[0, 0, 1, 0.1], [-1, 0, 0, 0], [0, -1, 0, 0.35], [0, 0, 0, 1]], dtype=np.float64
    )
    args = dict(
        name="tiny",
        stage="middle",
        rate_hz=16.0,
        width=width,
        height=height,
        K=K,
        depth_scale=1000.0,
        depth_range=(0.2, 20.0),
        T_base_camera=T_base_camera,
        source={"kind": "test"},
    )
    args.update(kw)
    return SequenceMeta(**args)


def random_frames(n: int, width: int, height: int, seed: int = 0, t0: float = 1.7e9):
    """n random frames: (timestamp, rgb, depth in whole mm, pose, v, omega) tuples."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        rgb = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
        depth = (rng.integers(0, 20000, (height, width)) / 1000.0).astype(np.float32)
        q = rng.normal(size=4)
        pose = pose_from_tq(rng.normal(size=3) * 10, q)
        ts = t0 + i * 0.0625 + rng.uniform(0, 0.01)
        out.append((ts, rgb, depth, pose, float(rng.uniform(0, 0.6)), float(rng.normal())))
    return out


def write_sequence(
    path: Path,
    n: int = 4,
    width: int = 32,
    height: int = 24,
    depth: bool = True,
    commands: bool = True,
    rgb_format: str = "png",
    seed: int = 0,
) -> tuple[Path, list]:
    """Writes a small random sequence; returns (path, the frames written)."""
    frames = random_frames(n, width, height, seed)
    with SequenceWriter(path, small_meta(width, height), rgb_format=rgb_format) as w:
        for ts, rgb, d, pose, v, om in frames:
            w.add_frame(ts, rgb, d if depth else None, pose, v, om)
        if commands:
            for k in range(3 * n):
                w.add_command(frames[0][0] + k * 0.05, 0.1 * k, -0.01 * k)
    return path, frames

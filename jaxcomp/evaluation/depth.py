"""The paper's Table I: metric depth of a network against the sequences' depth.

For every evaluated frame t of every sequence (every ``stride`` frames, while t + delay is in
the sequence) the network predicts metric depth from frame t's RGB alone, and

* ``absrel`` = mean |pred - gt| / gt and ``delta1`` = fraction of max(pred/gt, gt/pred) < 1.25,
  over the frame's valid ground-truth pixels (gt > 0 and inside the sequence's depth_range);
* ``psnr_t5``: frame t is reprojected with the predicted depth from its recorded pose to the
  recorded pose of frame t + delay (``jaxcomp.pipeline.reproject``, delay 5 by default) and
  compared with frame t + delay over the covered pixels;
* ``fps``: 1 / mean wall time of the jitted depth forward (after one warm-up call; batch 1).

Per-frame values are averaged per sequence (``n`` = frames; a frame without a valid pixel is
left out of that metric's mean). The results object (``jaxcomp eval depth --out``)::

    {"kind": "depth_eval", "ckpt": ..., "delay": 5, "stride": 1,
     "results": [{"sequence", "stage", "absrel", "delta1", "psnr_t5", "fps", "n"}, ...],
     "provenance": {"commit", "dirty", "command", "data"}}

with, after the per-sequence rows, one row per stage with ``"sequence": "*"`` (equal-weight
mean over that stage's sequences, ``n`` summed) and a ``"stage": "all"`` row (mean of the stage
rows), by :func:`jaxcomp.evaluation.aggregate` with every metric :data:`~.rows.FINITE` (a
sequence without a value does not void its stage).
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Sequence as SequenceT
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxcomp import data
from jaxcomp._io import provenance
from jaxcomp._progress import tqdm
from jaxcomp.domains import check_fields, setting
from jaxcomp.errors import CheckpointError, SequenceError
from jaxcomp.evaluation.rows import FINITE, aggregate
from jaxcomp.metrics import psnr
from jaxcomp.pipeline import reproject

DEPTH_METRICS = {"absrel": FINITE, "delta1": FINITE, "psnr_t5": FINITE, "fps": FINITE}


@dataclasses.dataclass(frozen=True)
class DepthEvalConfig:
    """Settings of a Table I run (``jaxcomp eval depth`` derives its options' checks from
    these domains).

    Attributes:
      delay: frames ahead of t for psnr_t5 (>= 1).
      stride: evaluate every ``stride``-th frame t (>= 1).
    """

    delay: int = setting(5, ge=1)
    stride: int = setting(1, ge=1)

    def __post_init__(self):
        check_fields(self, prefix="eval depth: ")


def depth_metrics(pred: np.ndarray, gt: np.ndarray, depth_range=(0.0, np.inf)) -> dict:
    """AbsRel and delta1 over valid ground-truth pixels.

    Args:
        pred: float (H, W) predicted metres.
        gt: float (H, W) ground-truth metres, 0 = unknown.
        depth_range: (min, max) metres of valid ground truth.

    Returns:
        {"absrel", "delta1", "valid_px"}; NaN metrics when no pixel is valid.
    """
    gt = np.asarray(gt, np.float64)
    pred = np.asarray(pred, np.float64)
    valid = np.isfinite(gt) & (gt > 0) & (gt >= depth_range[0]) & (gt <= depth_range[1])
    if not valid.any():
        return {"absrel": float("nan"), "delta1": float("nan"), "valid_px": 0}
    g, p = gt[valid], np.maximum(pred[valid], 1e-6)
    ratio = np.maximum(p / g, g / p)
    return {
        "absrel": float(np.mean(np.abs(p - g) / g)),
        "delta1": float(np.mean(ratio < 1.25)),
        "valid_px": int(valid.sum()),
    }


def depth_jobs(paths: SequenceT[str | os.PathLike], delay: int, stride: int) -> list[tuple]:
    """The sequences of a Table I run and their evaluated frames, every one checked first.

    Returns:
      [(Sequence, [t, ...]), ...] in :func:`jaxcomp.data.resolve_sequences` order.

    Raises:
      ConfigError: delay or stride outside :class:`DepthEvalConfig`'s domains.
      SequenceError: a path holds no sequence, or a sequence is invalid, lacks depth or is too
        short for the delay.
    """

    DepthEvalConfig(delay, stride)
    jobs = []
    for p in data.resolve_sequences(paths):
        s = data.load_sequence(p)
        frames = list(range(0, len(s) - delay, stride))
        if not frames:
            raise SequenceError(f"{s.path}: {len(s)} frames, too short for a delay of {delay} "
                                f"frames (needs at least {delay + 1})")
        if not s.has_depth:
            missing = next(i for i in range(len(s)) if s.depth_path(i) is None)
            raise SequenceError(f"{s.path}: frame {missing} has no depth image; Table I needs "
                                "ground-truth depth for every frame")
        jobs.append((s, frames))
    return jobs


def _sequence_row(seq, per: dict[str, list[float]], n: int) -> dict:
    row = {"sequence": seq.meta.name, "stage": seq.meta.stage}
    for k in DEPTH_METRICS:
        v = [x for x in per.get(k, ()) if np.isfinite(x)]
        row[k] = float(np.mean(v)) if v else None
    row["n"] = n
    return row


def evaluate_depth(paths, params, config, delay: int = 5, stride: int = 1,
                   progress: bool = True, jobs: list[tuple] | None = None) -> list[dict]:
    """Table I rows of a depth network for the given sequences.

    Args:
        paths: sequence directories (or folders of them).
        params: depth network parameters.
        config: its DepthConfig (metric head).
        delay: frames ahead for psnr_t5.
        stride: frame stride.
        progress: tqdm bar.
        jobs: :func:`depth_jobs` of ``paths`` if already checked (None: checked here).

    Returns:
        The per-sequence rows (see the module docstring), before :func:`aggregate_depth`.

    Raises:
        SequenceError / ConfigError: see :func:`depth_jobs`.
    """
    # local: start-up time (flax: the eval parsers import jaxcomp.evaluation)
    from jaxcomp.models.depth import predict_depth

    jobs = depth_jobs(paths, delay, stride) if jobs is None else jobs
    predict = jax.jit(predict_depth, static_argnums=1)
    params = jax.device_put(params)
    rows = []
    bar = tqdm(total=sum(len(f) for _, f in jobs), desc="eval depth", unit="frame",
               disable=not progress)  # fmt: skip
    for s, frames in jobs:
        K = np.asarray(s.meta.K, np.float32)
        warm = False
        per = {k: [] for k in ("absrel", "delta1", "psnr_t5", "time")}
        for t in frames:
            rgb = s.rgb(t).astype(np.float32) / 255.0
            x = jnp.asarray(rgb)
            if not warm:  # compile outside the timing
                predict(params, config, x).block_until_ready()
                warm = True
            t0 = time.perf_counter()
            pred = predict(params, config, x).block_until_ready()
            per["time"].append(time.perf_counter() - t0)
            pred = np.asarray(pred)
            m = depth_metrics(pred, s.depth(t), s.meta.depth_range)
            per["absrel"].append(m["absrel"])
            per["delta1"].append(m["delta1"])
            image, holes = reproject(rgb, pred, K, s.poses[t], s.poses[t + delay])
            target = s.rgb(t + delay).astype(np.float32) / 255.0
            covered = ~np.asarray(holes)
            per["psnr_t5"].append(
                float(psnr(np.asarray(image, np.float32), target, covered)) if covered.any()
                else float("nan")
            )  # fmt: skip
            bar.update(1)
        per["fps"] = [float(1.0 / np.mean(per["time"]))]
        rows.append(_sequence_row(s, per, len(frames)))
    bar.close()
    return rows


def constant_depth_rows(paths, value: float, delay: int = 5, stride: int = 1) -> list[dict]:
    """Table I rows of a constant prediction: the same frames, metrics and row layout as
    :func:`evaluate_depth`, with no psnr_t5 or fps (None).

    Args:
        paths: sequence directories (or folders of them).
        value: the predicted depth [m] of every pixel.
        delay, stride: as for :func:`evaluate_depth` (they pick the frames).

    Returns:
        The per-sequence rows, before :func:`aggregate_depth`.
    """
    rows = []
    for s, frames in depth_jobs(paths, delay, stride):
        per = {"absrel": [], "delta1": []}
        for t in frames:
            gt = s.depth(t)
            m = depth_metrics(np.full(gt.shape, value, np.float64), gt, s.meta.depth_range)
            per["absrel"].append(m["absrel"])
            per["delta1"].append(m["delta1"])
        rows.append(_sequence_row(s, per, len(frames)))
    return rows


def aggregate_depth(rows: list[dict]) -> list[dict]:
    """Per-sequence Table I rows, then stage means ("sequence": "*"), then the "all" row."""
    return aggregate(rows, DEPTH_METRICS, keys=())


def depth_table(ckpt: str | os.PathLike, paths: SequenceT[str | os.PathLike], delay: int = 5,
                stride: int = 1, progress: bool = True,
                argv: SequenceT[str] | None = None) -> dict:
    """Table I of a checkpoint: checks the sequences, loads it, evaluates it and returns the
    results object.

    Args:
        ckpt: a converted checkpoint or a training workdir (its latest step).
        paths: sequence directories (or folders of them).
        delay, stride: see :func:`evaluate_depth`.
        progress: tqdm bar.
        argv: the command line recorded in ``provenance`` (default: ``sys.argv``).

    Returns:
        The results object of the module docstring.

    Raises:
        CheckpointError: the checkpoint cannot be loaded or predicts relative depth.
        SequenceError / ConfigError: see :func:`depth_jobs`.
    """
    # local: start-up time (flax: the eval parsers import jaxcomp.evaluation)
    from jaxcomp.models.depth import load_depth_model

    # The sequences first (cheap), then the checkpoint: every refusal before the first frame.
    jobs = depth_jobs(paths, delay, stride)
    params, config = load_depth_model(ckpt)
    if config.head != "metric":
        raise CheckpointError(f"{ckpt}: a relative-depth model; Table I needs metric depth")
    rows = aggregate_depth(evaluate_depth(paths, params, config, delay, stride, progress,
                                          jobs=jobs))
    inputs = [*(s.path for s, _ in jobs), ckpt]
    return {"kind": "depth_eval", "ckpt": str(Path(ckpt).resolve()), "delay": delay,
            "stride": stride, "results": rows, "provenance": provenance(argv, inputs)}


def format_depth_table(rows: list[dict], delay: int) -> str:
    """Table I rows as the text table ``jaxcomp eval depth`` prints (no final newline)."""
    fmt = lambda v, f: "-" if v is None else f.format(v)  # noqa: E731
    lines = [f"{'sequence':<24} {'stage':<8} {'AbsRel':>7} {'d1':>6} "
             f"{'PSNR_t+' + str(delay):>9} {'FPS':>6} {'n':>5}"]
    for r in rows:
        lines.append(f"{r['sequence'][:24]:<24} {r['stage']:<8} {fmt(r['absrel'], '{:.3f}'):>7} "
                     f"{fmt(r['delta1'], '{:.3f}'):>6} {fmt(r['psnr_t5'], '{:.2f}'):>9} "
                     f"{fmt(r['fps'], '{:.2f}'):>6} {r['n']:>5}")
    return "\n".join(lines)

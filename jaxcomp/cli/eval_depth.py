"""``jaxcomp eval depth --data SEQ... --ckpt CKPT [--out results.json]``: the paper's Table I.

For every evaluated frame t of every sequence (every ``--stride`` frames, while t + delay is in
the sequence) the network predicts metric depth from frame t's RGB alone, and

* ``absrel`` = mean |pred - gt| / gt and ``delta1`` = fraction of max(pred/gt, gt/pred) < 1.25,
  over the frame's valid ground-truth pixels (gt > 0 and inside the sequence's depth_range);
* ``psnr_t5``: frame t is reprojected with the predicted depth from its recorded pose to the
  recorded pose of frame t + delay (``jaxcomp.pipeline.reproject``, delay 5 by default) and
  compared with frame t + delay over the covered pixels;
* ``fps``: 1 / mean wall time of the jitted depth forward (after one warm-up call; batch 1).

Per-frame values are averaged per sequence (``n`` = frames). results.json::

    {"kind": "depth_eval", "ckpt": ..., "delay": 5, "stride": 1,
     "results": [{"sequence", "stage", "absrel", "delta1", "psnr_t5", "fps", "n"}, ...]}

with, after the per-sequence rows, one row per stage with ``"sequence": "*"`` (equal-weight
mean over that stage's sequences, ``n`` summed) and a ``"stage": "all"`` row (mean of the stage
rows), as in ``jaxcomp eval offline``.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from jaxcomp.errors import JaxcompError

METRICS = ("absrel", "delta1", "psnr_t5", "fps")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", nargs="+", required=True, metavar="SEQ",
                        help="sequence directories (or folders of them)")  # fmt: skip
    parser.add_argument("--ckpt", required=True, help="converted checkpoint or training workdir")
    parser.add_argument("--out", help="results.json to write")
    parser.add_argument("--delay", type=int, default=5, help="frames ahead for PSNR (default 5)")
    parser.add_argument("--stride", type=int, default=1, help="evaluate every S-th frame")
    parser.add_argument("--no-progress", action="store_true")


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


def _mean(rows: list[dict], sequence: str, stage: str) -> dict:
    out = {"sequence": sequence, "stage": stage}
    for k in METRICS:
        vals = [r[k] for r in rows if r[k] is not None and np.isfinite(r[k])]
        out[k] = float(np.mean(vals)) if vals else None
    out["n"] = int(sum(r["n"] for r in rows))
    return out


def aggregate(rows: list[dict]) -> list[dict]:
    """Per-sequence rows, then stage means ("sequence": "*"), then the "all" row."""
    from jaxcomp.evaluation import STAGE_ORDER

    stages = [s for s in STAGE_ORDER if any(r["stage"] == s for r in rows)]
    stages += sorted({r["stage"] for r in rows} - set(stages))
    stage_rows = [_mean([r for r in rows if r["stage"] == s], "*", s) for s in stages]
    return rows + stage_rows + ([_mean(stage_rows, "*", "all")] if stage_rows else [])


def evaluate_depth(paths, params, config, delay: int = 5, stride: int = 1, progress: bool = True):
    """Table I rows for the given sequences.

    Args:
        paths: sequence directories (or folders of them).
        params: depth network parameters.
        config: its DepthConfig (metric head).
        delay: frames ahead for psnr_t5.
        stride: frame stride.
        progress: tqdm bar.

    Returns:
        The per-sequence rows (see the module docstring), before ``aggregate``.

    Raises:
        SequenceError / JaxcompError: unreadable sequences, or a sequence without depth or too
        short for the delay.
    """
    import jax
    import jax.numpy as jnp
    from tqdm import tqdm

    from jaxcomp.data.sequence import load_sequence
    from jaxcomp.evaluation import resolve_sequences
    from jaxcomp.metrics import psnr
    from jaxcomp.models.depth import predict_depth
    from jaxcomp.pipeline import reproject

    if delay < 1 or stride < 1:
        raise JaxcompError(f"--delay ({delay}) and --stride ({stride}) must be >= 1")
    seqs = [load_sequence(p) for p in resolve_sequences(paths)]
    jobs = []
    for s in seqs:
        if not s.has_depth:
            raise JaxcompError(f"{s.path}: Table I needs ground-truth depth for every frame")
        frames = list(range(0, len(s) - delay, stride))
        if not frames:
            raise JaxcompError(f"{s.path}: {len(s)} frames, too short for delay {delay}")
        jobs.append((s, frames))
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
        finite = lambda v: [x for x in v if np.isfinite(x)]  # noqa: E731
        rows.append({
            "sequence": s.meta.name,
            "stage": s.meta.stage,
            "absrel": float(np.mean(finite(per["absrel"]))) if finite(per["absrel"]) else None,
            "delta1": float(np.mean(finite(per["delta1"]))) if finite(per["delta1"]) else None,
            "psnr_t5": float(np.mean(finite(per["psnr_t5"]))) if finite(per["psnr_t5"]) else None,
            "fps": float(1.0 / np.mean(per["time"])),
            "n": len(frames),
        })  # fmt: skip
    bar.close()
    return rows


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from jaxcomp.checkpoint import load_depth_model
    from jaxcomp.errors import CheckpointError
    from jaxcomp.evaluation import write_json

    params, config = load_depth_model(args.ckpt)
    if config.head != "metric":
        raise CheckpointError(f"{args.ckpt}: a relative-depth model; Table I needs metric depth")
    rows = aggregate(evaluate_depth(args.data, params, config, args.delay, args.stride,
                                    progress=not args.no_progress))  # fmt: skip
    result = {"kind": "depth_eval", "ckpt": str(Path(args.ckpt).resolve()), "delay": args.delay,
              "stride": args.stride, "results": rows}  # fmt: skip
    fmt = lambda v, f: "-" if v is None else f.format(v)  # noqa: E731
    print(f"{'sequence':<24} {'stage':<8} {'AbsRel':>7} {'d1':>6} {'PSNR_t+' + str(args.delay):>9}"
          f" {'FPS':>6} {'n':>5}")  # fmt: skip
    for r in rows:
        print(f"{r['sequence'][:24]:<24} {r['stage']:<8} {fmt(r['absrel'], '{:.3f}'):>7} "
              f"{fmt(r['delta1'], '{:.3f}'):>6} {fmt(r['psnr_t5'], '{:.2f}'):>9} "
              f"{fmt(r['fps'], '{:.2f}'):>6} {r['n']:>5}")  # fmt: skip
    if args.out:
        write_json(args.out, result)
        print(f"wrote {args.out}", file=sys.stderr)
    return 0

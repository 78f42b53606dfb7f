"""The offline protocol: which frames and delays are scored, and the :func:`evaluate` loop."""

from __future__ import annotations

import dataclasses
import os
import sys
from collections.abc import Sequence as SequenceT

import numpy as np

from jaxcomp.errors import JaxcompError, SequenceError
from jaxcomp.evaluation.config import PSNR_CAP, EvalConfig
from jaxcomp.evaluation.predictors import Predictor, run_methods
from jaxcomp.evaluation.rows import aggregate
from jaxcomp.evaluation.scoring import as_float, score_predictions


@dataclasses.dataclass
class GridFrame:
    """One frame kept for a qualitative grid.

    Attributes:
      sequence: sequence name; t: frame index.
      source: (H, W, 3) float32 I_t.
      targets: (F, H, W, 3) float32 recorded I_{t+k}.
      predictions: method -> (F, H, W, 3) float32 predictions.
    """

    sequence: str
    t: int
    source: np.ndarray
    targets: np.ndarray
    predictions: dict[str, np.ndarray]


@dataclasses.dataclass
class EvalOutput:
    """What :func:`evaluate` returns.

    Attributes:
      results: the results.json object ({"config", "results"}).
      grids: frames for :func:`jaxcomp.evaluation.write_report`'s qualitative grids.
    """

    results: dict
    grids: list[GridFrame]


def evaluated_frames(n_frames: int, delays: SequenceT[int], stride: int) -> list[int]:
    """Frames t that are evaluated: every ``stride``-th one with t + max(delays) < n_frames."""
    return list(range(0, n_frames - max(delays), stride))


def window_size(seq, frames: list[int], kmax: int) -> int:
    """The static command-window size that holds every evaluated frame's window."""
    from jaxcomp.pipeline import command_window_size

    ts = seq.timestamps
    return command_window_size(seq.commands()[0], [(ts[t], ts[t + kmax]) for t in frames])


def pick_scales(config: EvalConfig, sizes: list[tuple[int, int]]) -> int:
    """MS-SSIM scales: the configured number if it fits every (H, W) in ``sizes``, else 5 or
    the documented fallback for the smallest sequence (with a warning on stderr).

    Raises:
      JaxcompError: the configured number does not fit, or the images are too small for SSIM.
    """
    from jaxcomp import metrics

    fits = min(metrics.ms_ssim_max_scales(h, w) for h, w in sizes)
    smallest = min(sizes, key=min)
    if config.ms_ssim_scales is not None:
        if not 1 <= config.ms_ssim_scales <= fits:
            raise JaxcompError(
                f"eval: --ms-ssim-scales {config.ms_ssim_scales} does not fit "
                f"{smallest[1]}x{smallest[0]} images (at most {fits})")
        return int(config.ms_ssim_scales)
    if fits < 1:
        raise JaxcompError(f"eval: {smallest[1]}x{smallest[0]} images are too small for SSIM "
                           "(both sides must be >= 11 px)")
    if fits < len(metrics.MS_SSIM_WEIGHTS):
        print(f"MS-SSIM: {smallest[1]}x{smallest[0]} images are too small for 5 scales (need "
              f">= 161 px on the short side); using the documented {fits}-scale fallback "
              "(renormalised weights), not comparable with 5-scale numbers", file=sys.stderr)
    return fits


def unique_names(seqs) -> list[str]:
    """The sequences' names, or their directory paths where sequence.json names collide."""
    names = [s.meta.name for s in seqs]
    if len(set(names)) == len(names):
        return names
    return [str(s.path) for s in seqs]


def _frame_mean(values: list, j: int) -> float | None:
    """Mean over frames of delay j's finite values (a frame with no covered pixel has no
    covered-pixel PSNR); None when no method value exists or none is finite."""
    if not values or values[0] is None:
        return None
    col = np.stack(values)[:, j]
    col = col[np.isfinite(col)]
    return float(col.mean()) if col.size else None


def evaluate(paths: SequenceT[str | os.PathLike], config: EvalConfig, progress: bool = True,
             depth_model=None, argv: SequenceT[str] | None = None) -> EvalOutput:
    """Runs the offline evaluation.

    Args:
      paths: sequence directories (or folders of them, see
        :func:`jaxcomp.data.resolve_sequences`).
      config: the settings.
      progress: show a tqdm bar.
      depth_model: (params, DepthConfig) of a depth network already loaded; None loads
        ``config.depth`` unless it is "sensor".
      argv: the command line recorded in ``config.provenance`` (default: ``sys.argv``).

    Returns:
      An :class:`EvalOutput`: the results.json object and the qualitative-grid frames.

    Raises:
      SequenceError: a sequence is invalid, too short for the delays, or lacks depth.
      CheckpointError: the depth checkpoint or LPIPS weights cannot be loaded.
    """
    from tqdm import tqdm

    from jaxcomp import __version__, metrics
    from jaxcomp._io import provenance, repo_relative
    from jaxcomp.data import load_sequence, resolve_sequences

    seq_paths = resolve_sequences(paths)
    seqs = [load_sequence(p) for p in seq_paths]
    kmax = max(config.delays)
    frames = []
    for seq in seqs:
        f = evaluated_frames(len(seq), config.delays, config.stride)
        if not f:
            raise SequenceError(f"{seq.path}: {len(seq)} frames, too short for a delay of "
                                f"{kmax} frames (needs at least {kmax + 1})")
        frames.append(f)
    names = unique_names(seqs)
    uses_network = config.depth != "sensor" and any(m.startswith("ours") for m in config.methods)
    if depth_model is None and uses_network:
        from jaxcomp.checkpoint import load_depth_model

        depth_model = load_depth_model(config.depth)
    scales = pick_scales(config, [(s.meta.height, s.meta.width) for s in seqs])
    lpips_metric = metrics.LpipsMetric.from_file(config.lpips_weights)
    window = max(window_size(s, f, kmax) for s, f in zip(seqs, frames, strict=True))
    rng = np.random.default_rng(config.seed)
    methods = config.methods
    rows: list[dict] = []
    grids: list[GridFrame] = []
    total = sum(len(f) for f in frames)
    with tqdm(total=total, desc="eval offline", unit="frame", disable=not progress) as bar:
        for seq, name, fr in zip(seqs, names, frames, strict=True):
            pred = Predictor(config, seq, depth_model, window)
            n_grid = min(config.grid_frames, len(fr))
            grid_ts = set(rng.choice(fr, size=n_grid, replace=False).tolist()) if n_grid else set()
            run_methods(pred, pred.inputs(fr[0]), methods)  # warm-up: compile, untimed
            keys = ("psnr", "ms_ssim", "lpips", "psnr_covered", "coverage")
            scores = {m: {k: [] for k in keys} for m in methods}
            seconds = dict.fromkeys(methods, 0.0)
            for t in fr:
                inp = pred.inputs(t)
                images, holes, secs = run_methods(pred, inp, methods)
                gt = np.stack([as_float(seq.rgb(t + k)) for k in config.delays])
                for m in methods:
                    seconds[m] += secs[m]
                    s = scores[m]
                    p, pc, cov = score_predictions(images[m], gt, holes[m])
                    s["psnr"].append(p)
                    s["psnr_covered"].append(pc)
                    s["coverage"].append(cov)
                    s["ms_ssim"].append(np.asarray(metrics.ms_ssim(images[m], gt, scales=scales),
                                                   np.float64))
                    if lpips_metric is not None:
                        s["lpips"].append(np.asarray(lpips_metric(images[m], gt), np.float64))
                if t in grid_ts:
                    grids.append(GridFrame(name, t, as_float(inp["rgb"]), gt, images))
                bar.update(1)
            ts = seq.timestamps
            fr_a = np.asarray(fr)
            for m in methods:
                fps = len(fr) * len(config.delays) / max(seconds[m], 1e-12)
                s = scores[m]
                for j, k in enumerate(config.delays):
                    rows.append({
                        "sequence": name, "stage": seq.meta.stage, "method": m, "delay": k,
                        "delay_ms": float(np.median(ts[fr_a + k] - ts[fr_a]) * 1000.0),
                        "psnr": float(np.stack(s["psnr"])[:, j].mean()),
                        "ms_ssim": float(np.stack(s["ms_ssim"])[:, j].mean()),
                        "lpips": float(np.stack(s["lpips"])[:, j].mean()) if s["lpips"]
                        else None,
                        "psnr_covered": _frame_mean(s["psnr_covered"], j),
                        "coverage": _frame_mean(s["coverage"], j),
                        "fps": float(fps), "n": len(fr),
                    })  # fmt: skip
    import jax

    data = list(seq_paths) + ([config.depth] if uses_network else [])
    data += [config.lpips_weights] if config.lpips_weights else []
    cfg = config.to_json()
    cfg.update({
        "data": [repo_relative(p) for p in seq_paths], "sequences": names,
        "ms_ssim_scales": scales, "psnr_cap_db": PSNR_CAP,
        "lpips": "null: no weights" if lpips_metric is None else lpips_metric.path,
        "frames_evaluated": {n: len(f) for n, f in zip(names, frames, strict=True)},
        "jaxcomp_version": __version__, "jax_backend": jax.default_backend(),
        "device": str(jax.devices()[0]),
        "provenance": provenance(argv, data),
    })  # fmt: skip
    return EvalOutput({"config": cfg, "results": aggregate(rows)}, grids)


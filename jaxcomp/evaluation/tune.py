"""Grid search of crop-and-scale's one free parameter, its reference depth Z_ref."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence as SequenceT

import numpy as np

from jaxcomp import baselines, data, pipeline
from jaxcomp._progress import tqdm
from jaxcomp.domains import check_value, domain_of
from jaxcomp.errors import SequenceError
from jaxcomp.evaluation.config import EvalConfig
from jaxcomp.evaluation.predictors import require_commands
from jaxcomp.evaluation.protocol import evaluated_frames, window_size
from jaxcomp.evaluation.scoring import as_float, score_predictions
from jaxcomp.graph import GraphSpec


def tune_cs(paths: SequenceT[str | os.PathLike], delays: SequenceT[int] = (1, 5, 10),
            grid: SequenceT[float] = baselines.CS_ZREF_GRID, stride: int = 3, mu: float = 1.0,
            eta: float = 1.0, progress: bool = True) -> tuple[float, list[tuple[float, float]]]:
    """Grid search of crop-and-scale's reference depth on training sequences.

    Each candidate Z_ref is scored by the mean PSNR of its predictions over every evaluated
    frame and delay of every sequence (sequences weigh by their frame counts).

    Args:
      paths: training sequence directories (keep them disjoint from the evaluation data).
      delays: delays k [frames].
      grid: candidate Z_ref values [m].
      stride: evaluate every stride-th frame.
      mu, eta: slip gains of the command rollout.
      progress: show a tqdm bar.

    Returns:
      (best Z_ref, [(Z_ref, mean PSNR), ...] in grid order).

    Raises:
      ConfigError: a setting outside its domain (those of :class:`EvalConfig`, grid values > 0).
      SequenceError: a sequence is invalid, too short for the delays or has no commands
        (every sequence is checked before the search starts).
    """

    for cls, name, value in ((EvalConfig, "delays", delays), (EvalConfig, "stride", stride),
                             (GraphSpec, "mu", mu), (GraphSpec, "eta", eta)):
        check_value(f"tune cs: {name}", domain_of(cls, name), value)
    grid = tuple(grid)
    check_value("tune cs: grid", dataclasses.replace(domain_of(EvalConfig, "cs_zref"),
                                                     sequence=True), grid)
    delays = tuple(sorted({int(k) for k in delays}))
    seqs = [data.load_sequence(p) for p in data.resolve_sequences(paths)]
    frames = []
    for seq in seqs:
        f = evaluated_frames(len(seq), delays, stride)
        if not f:
            raise SequenceError(f"{seq.path}: {len(seq)} frames, too short for a delay of "
                                f"{delays[-1]} frames (needs at least {delays[-1] + 1})")
        require_commands(seq, seq.commands())
        frames.append(f)
    window = max(window_size(s, f, delays[-1]) for s, f in zip(seqs, frames, strict=True))
    sums = np.zeros(len(grid))
    count = 0
    with tqdm(total=sum(map(len, frames)), desc="tune cs", unit="frame",
              disable=not progress) as bar:  # fmt: skip
        for seq, fr in zip(seqs, frames, strict=True):
            ctimes, cvals = seq.commands()
            ts = seq.timestamps
            for t in fr:
                idx = [t + k for k in delays]
                wt, wv = pipeline.command_window(ctimes, cvals, ts[t], ts[idx[-1]], window)
                motion = baselines.predicted_motion(wt, wv, ts[idx] - ts[t], mu, eta)
                rgb = seq.rgb(t)
                gt = np.stack([as_float(seq.rgb(i)) for i in idx])
                for j, z in enumerate(grid):
                    pred = baselines.crop_and_scale(rgb, seq.meta.K, motion, float(z))
                    sums[j] += score_predictions(pred, gt)[0].sum()
                count += len(delays)
                bar.update(1)
    means = sums / count
    table = [(float(z), float(v)) for z, v in zip(grid, means, strict=True)]
    return float(grid[int(np.argmax(means))]), table

"""Offline evaluation of delay-compensation methods on ``jaxcomp-sequence/1`` data (paper Sec. IV).

For every evaluated frame t (every ``stride`` frames, with t + max(delays) inside the sequence)
and every delay k, each method predicts I_{t+k} from frame t alone plus its pose, the commands
and the timestamps; the prediction is scored against the recorded I_{t+k} with PSNR, MS-SSIM
and LPIPS (:mod:`jaxcomp.metrics`). A delay k is k frames at the sequence's own rate, as in the
paper; each result row also reports ``delay_ms``, the median of t_{t+k} - t_t.

Methods (:data:`METHODS`, :mod:`~jaxcomp.evaluation.predictors`): the baselines ``last``,
``cs``, ``homography`` and the pipeline ``ours`` with its default filler (the learned network
when one is shipped or given, else push-pull), ``ours-pushpull``, ``ours-telea`` (the holes
inpainted by OpenCV) and ``ours-holes`` (the holes left green).

Target poses (``poses``): ``"gt"`` renders at the recorded pose of frame t + k (the paper's
offline evaluation); ``"kinematics"`` rolls the skid-steer model forward from the base pose at t
with the commands (slip gains mu, eta), inside the compensation graph for ``ours`` and with the
same rollout for ``homography``.

All delays of one t go through one call per method (F = number of delays), so ``compensate``
compiles once per image size. ``fps`` is predictions per second of each method measured in the
run, after one untimed warm-up call per sequence (compilation excluded). Every method is
deterministic, so the same inputs give the same metrics; ``seed`` only picks the frames of the
qualitative grids.

``results.json``::

    {"config": {..., "data": [repo-relative sequence paths], ...,
                "params_used": {sequence: {"group", "mu", "eta", "gamma", "gamma_from"}},
                "provenance": {"commit", "dirty", "command", "data", "machine"}},
     "results": [{"sequence", "stage", "method", "delay", "delay_ms", "psnr", "ms_ssim",
                  "lpips", "psnr_covered", "coverage", "fps", "n"}, ...]}

with one row per sequence x method x delay (means over the n predictions), rows with
``"sequence": "*"`` holding equal-weight means over a stage's sequences, and rows with
``"stage": "all"`` the equal-weight mean over the stages (the paper's "Average"), by
:func:`aggregate`. ``psnr_covered`` is the PSNR over the pixels the method predicted from frame
t (ours*: outside the render's holes, whatever filled them; ``last``: every pixel), averaged
over the frames with such pixels, and ``coverage`` the fraction of those pixels; both are null
for ``cs`` and ``homography``, whose replicated borders are not tracked. Every PSNR is capped at
:data:`PSNR_CAP` per frame.

Layout: :mod:`~.config` (settings, constants), :mod:`~.scoring` (per-frame scores),
:mod:`~.predictors` (the methods), :mod:`~.protocol` (frames, windows, :func:`prepare`, which
loads and checks everything before any frame is scored, :func:`run` and :func:`evaluate`),
:mod:`~.rows` (the one row aggregator), :mod:`~.tune` (:func:`tune_cs`), :mod:`~.report`
(table, plot, grids), :mod:`~.depth` (Table I, ``jaxcomp eval depth``) and :mod:`~.synthetic`
(the synthetic-world measurements of ``eval/``).
"""

from jaxcomp.evaluation.config import HOLE_COLOR, METHODS, PSNR_CAP, TELEA_RADIUS, EvalConfig
from jaxcomp.evaluation.depth import (
    DEPTH_METRICS,
    DepthEvalConfig,
    aggregate_depth,
    constant_depth_rows,
    depth_metrics,
    depth_table,
    evaluate_depth,
    format_depth_table,
)
from jaxcomp.evaluation.protocol import (
    EvalOutput,
    EvalPlan,
    GridFrame,
    evaluate,
    evaluated_frames,
    prepare,
    run,
)
from jaxcomp.evaluation.report import (
    LABEL_HEIGHT,
    check_report_dir,
    format_table,
    grid_image,
    write_report,
)
from jaxcomp.evaluation.rows import (
    FINITE,
    OFFLINE_KEYS,
    OFFLINE_METRICS,
    STAGE_ORDER,
    STRICT,
    aggregate,
)
from jaxcomp.evaluation.scoring import score_predictions
from jaxcomp.evaluation.tune import tune_cs

__all__ = [
    "METHODS",
    "PSNR_CAP",
    "HOLE_COLOR",
    "TELEA_RADIUS",
    "STAGE_ORDER",
    "STRICT",
    "FINITE",
    "OFFLINE_KEYS",
    "OFFLINE_METRICS",
    "DEPTH_METRICS",
    "EvalConfig",
    "DepthEvalConfig",
    "EvalPlan",
    "EvalOutput",
    "GridFrame",
    "LABEL_HEIGHT",
    "evaluated_frames",
    "prepare",
    "run",
    "evaluate",
    "score_predictions",
    "aggregate",
    "tune_cs",
    "write_report",
    "check_report_dir",
    "format_table",
    "grid_image",
    "depth_metrics",
    "evaluate_depth",
    "constant_depth_rows",
    "aggregate_depth",
    "depth_table",
    "format_depth_table",
]

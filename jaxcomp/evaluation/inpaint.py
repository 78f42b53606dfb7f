"""The paper's Table II: hole fillers on the graph's renders (``jaxcomp eval inpaint``).

For every evaluated frame t of every sequence (every ``stride`` frames, while t + max(delays)
is in the sequence) frame t is lifted with its sensor depth and rendered by
:func:`jaxcomp.pipeline.compensate` at the recorded poses of frames t + k, k in ``delays``
(:class:`~jaxcomp.pipeline.PoseTarget`, holes left open: exactly the renders
:mod:`jaxcomp.tasks.inpaint` trains on), and each filler fills that render's holes:

* ``telea``: OpenCV's INPAINT_TELEA (:func:`jaxcomp.evaluation.predictors.telea`, on the host);
* ``push-pull``: the graph's pyramid fill (``hole_fill="push_pull"``,
  :func:`jaxcomp.pipeline.fill_holes`);
* each checkpoint (named by its directory): the learned filler as the graph runs it
  (:func:`jaxcomp.pipeline.net_fill`, with the ``refine_band`` it was trained with), on renders
  at the gamma it was trained with (learned or fixed; the baselines use ``gamma``, default the
  graph's 1e-5).

Scores per frame against the recorded frame t + k: ``psnr`` (whole image,
:func:`jaxcomp.evaluation.scoring.score_predictions`), ``ms_ssim`` (5 scales, or the
documented fallback for images under 161 px), ``psnr_holes`` (the render's hole pixels only;
frames without a hole are left out), ``holes`` (the hole fraction) and ``blend`` (a ``refine``
network's mean confidence in the holes, the weight of its own image against push-pull's fill,
so that a filler that switches itself off is seen; None for the others); every PSNR capped at
:data:`~jaxcomp.evaluation.config.PSNR_CAP`. ``fps``: renders filled per second by the fill
alone (all delays of a frame in one call, after an untimed warm-up per sequence; the render
excluded) at the evaluated size. Per-sequence rows are the frame means, aggregated by
:func:`jaxcomp.evaluation.rows.aggregate` (stage rows, then the ``"all"`` rows), every metric
:data:`~jaxcomp.evaluation.rows.FINITE`. The results object (``jaxcomp eval inpaint --out``)::

    {"kind": "inpaint_eval",
     "config": {"delays", "stride", "size": [W, H], "gamma", "ms_ssim_scales", "psnr_cap_db",
                "methods": [{"method", "ckpt", "model", "gamma", "refine_band",
                             "trained_size", "step"}, ...], "data"},
     "results": [{"sequence", "stage", "method", "delay", "psnr", "ms_ssim", "psnr_holes",
                  "holes", "blend", "fps", "n"}, ...],
     "provenance": {"commit", "dirty", "command", "data", "machine"}}
"""

from __future__ import annotations

import dataclasses
import functools
import os
import sys
import time
from collections.abc import Sequence as SequenceT
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxcomp import data, metrics, pipeline
from jaxcomp._io import provenance, repo_relative
from jaxcomp._progress import tqdm
from jaxcomp.domains import check_fields, setting
from jaxcomp.errors import CheckpointError, ConfigError, JaxcompError, SequenceError
from jaxcomp.evaluation.config import PSNR_CAP
from jaxcomp.evaluation.predictors import telea
from jaxcomp.evaluation.rows import FINITE, aggregate
from jaxcomp.evaluation.scoring import score_predictions
from jaxcomp.graph import inpaint_scale_for, resolve_gamma
from jaxcomp.metrics import ms_ssim_max_scales
from jaxcomp.models.inpaint import load_inpainter
from jaxcomp.tasks.inpaint import check_delays, load_frames, render_config

__all__ = ["InpaintEvalConfig", "INPAINT_METRICS", "BASELINES", "inpaint_jobs",
           "load_fillers", "evaluate_inpaint", "inpaint_table", "format_inpaint_table"]

INPAINT_METRICS = {m: FINITE for m in ("psnr", "ms_ssim", "psnr_holes", "holes", "blend", "fps")}
BASELINES = ("telea", "push-pull")


@dataclasses.dataclass(frozen=True)
class InpaintEvalConfig:
    """Settings of a Table II run (``jaxcomp eval inpaint`` derives its options' checks from
    these domains).

    Attributes:
      delays: frames ahead of t whose recorded poses the renders are made at.
      stride: evaluate every ``stride``-th frame t.
      gamma: the baselines' render temperature (None: the graph's default).
      size: (width, height) to evaluate at (frames, depth and K resized); None: the
        sequences'.
      inpaint_scale: the networks run at 1/s of the size (``PipelineConfig.inpaint_scale``);
        None: as the graph runs them (:func:`jaxcomp.graph.inpaint_scale_for` of the size
        each was trained at).
    """

    delays: tuple[int, ...] = setting((5, 10), ge=1, sequence=True)
    stride: int = setting(1, ge=1)
    gamma: float | None = setting(None, gt=0.0)
    size: tuple[int, int] | None = None
    inpaint_scale: int | None = setting(None, ge=1, le=16)

    def __post_init__(self):
        object.__setattr__(self, "delays", tuple(sorted({int(k) for k in self.delays})))
        check_fields(self, prefix="eval inpaint: ")
        if self.size is not None:
            size = tuple(int(x) for x in self.size)
            if len(size) != 2 or min(size) < 11:
                raise ConfigError(f"eval inpaint: size must be (width, height) >= 11 px, got "
                                  f"{self.size}")
            object.__setattr__(self, "size", size)


def inpaint_jobs(paths: SequenceT[str | os.PathLike], config: InpaintEvalConfig
                 ) -> tuple[list[tuple], tuple[int, int]]:
    """The sequences of a run, their evaluated frames and the evaluated size, checked first.

    Returns:
      ([(Sequence, [t, ...]), ...], (width, height)).

    Raises:
      SequenceError: a path without sequences, a sequence too short for the delays, an
        evaluated frame (or its target) without depth... (one line); sequences of different
        sizes without ``size``.
    """

    jobs = []
    for p in data.resolve_sequences(paths):
        s = data.load_sequence(p)
        check_delays(s, config.delays)
        frames = list(range(0, len(s) - max(config.delays), config.stride))
        missing = [t for t in frames if s.depth_path(t) is None]
        if missing:
            raise SequenceError(f"{s.path}: frame {missing[0]} has no depth image; the renders "
                                "lift frames with the sensor depth")
        jobs.append((s, frames))
    sizes = {config.size or (s.meta.width, s.meta.height) for s, _ in jobs}
    if len(sizes) > 1:
        shown = ", ".join(f"{w}x{h}" for w, h in sorted(sizes))
        raise SequenceError(f"eval inpaint: sequences of different sizes ({shown}); give "
                            "--size WxH")
    (size,) = sizes
    return jobs, size


def _method_names(ckpts: SequenceT[str | os.PathLike]) -> list[str]:
    names = [Path(c).absolute().name for c in ckpts]
    if len(set(names)) == len(names) and not set(names) & set(BASELINES):
        return names
    return [str(c) for c in ckpts]


def load_fillers(ckpts: SequenceT[str | os.PathLike], size: tuple[int, int],
                 size_given: bool) -> list[tuple[str, object]]:
    """Loads each checkpoint and checks it against the evaluated size.

    Args:
      ckpts: inpaint checkpoints or training workdirs.
      size: the evaluated (width, height).
      size_given: the size was asked for (``--size``): a model trained at another size is
        then evaluated at it.

    Returns:
      [(method name, :class:`jaxcomp.tasks.inpaint.Inpainter`), ...].

    Raises:
      CheckpointError: not an inpaint checkpoint (e.g. a depth one), or unreadable.
      JaxcompError: the model was trained at another size and ``size_given`` is false, or
        the size is too small for its reflect padding (one line each).
    """

    out = []
    w, h = size
    for name, ckpt in zip(_method_names(ckpts), ckpts, strict=True):
        if not Path(ckpt).exists():
            raise CheckpointError(f"{ckpt}: --ckpt checkpoint not found")
        inp = load_inpainter(ckpt)
        m = inp.model.multiple
        if -h % m > h - 1 or -w % m > w - 1:
            raise JaxcompError(f"{ckpt}: {w}x{h} is too small for this model (it reflect-pads "
                               f"each side to a multiple of {m}; give --size WxH with sides "
                               f">= {m // 2 + 1})")
        if inp.image_size is not None and tuple(inp.image_size) != (w, h) and not size_given:
            tw, th = inp.image_size
            raise JaxcompError(f"{ckpt}: trained at {tw}x{th}, the sequences are {w}x{h} (its "
                               f"receptive field is in pixels); give --size {tw}x{th} to "
                               f"resize the frames, or --size {w}x{h} to evaluate it at this "
                               "size anyway")
        out.append((name, inp))
    return out


def _scales(size: tuple[int, int]) -> int:
    w, h = size
    fits = metrics.ms_ssim_max_scales(h, w)
    if fits < 1:
        raise JaxcompError(f"eval inpaint: {w}x{h} images are too small for SSIM (both sides "
                           "must be >= 11 px)")
    if fits < len(metrics.MS_SSIM_WEIGHTS):
        print(f"MS-SSIM: {w}x{h} images are too small for 5 scales (need >= 161 px on the short "
              f"side); using the documented {fits}-scale fallback (renormalised weights), not "
              "comparable with 5-scale numbers", file=sys.stderr)
    return fits


def _frame_scores(pred, gt, holes, scales: int) -> dict[str, np.ndarray]:
    """(F,) psnr, ms_ssim, psnr_holes (NaN without holes) and holes of F predictions."""

    pred = np.clip(np.asarray(pred, np.float32), 0.0, 1.0)
    psnr, _, _ = score_predictions(pred, gt)
    in_holes = np.minimum(np.asarray(metrics.psnr(pred, gt, mask=holes), np.float64), PSNR_CAP)
    any_hole = holes.any(axis=(1, 2))
    return {"psnr": psnr,
            "ms_ssim": np.asarray(metrics.ms_ssim(pred, gt, scales=scales), np.float64),
            "psnr_holes": np.where(any_hole, in_holes, np.nan),
            "holes": holes.mean(axis=(1, 2), dtype=np.float64)}


def _mean(values: list[float]) -> float | None:
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else None


def evaluate_inpaint(jobs: list[tuple], size: tuple[int, int], fillers: list[tuple],
                     config: InpaintEvalConfig, progress: bool = True) -> list[dict]:
    """Table II rows of the baselines and the fillers on checked jobs.

    Args:
      jobs: :func:`inpaint_jobs`'s sequences and frames.
      size: the evaluated (width, height).
      fillers: :func:`load_fillers`'s (name, Inpainter) pairs.
      config: the settings.
      progress: tqdm bar.

    Returns:
      The per-sequence rows (see the module docstring), before :func:`aggregate`.
    """

    w, h = size
    scales = _scales(size)
    rcfg = render_config(h, w)
    gamma0 = resolve_gamma(config.gamma)[0]
    pp_cfg = dataclasses.replace(rcfg, hole_fill="push_pull")
    push_pull = jax.jit(pipeline.fill_holes, static_argnums=0)
    net_fill = jax.jit(functools.partial(pipeline.net_fill, return_aux=True),
                       static_argnums=1)

    def blend(aux) -> np.ndarray:
        # A refine network's confidence a, meaned over the holes it saw, per render: how much
        # of its own image the fill uses (0: push-pull's fill unchanged); NaN without one.
        if aux is None or aux["blend"] is None:
            return np.full(F, np.nan)
        m = np.asarray(aux["holes"], np.float64)
        n = m.sum(axis=(1, 2))
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(n > 0, (np.asarray(aux["blend"]) * m).sum(axis=(1, 2)) / n, np.nan)
    nets = []
    for name, inp in fillers:
        # As the graph runs it (jaxcomp.graph.with_filler): at its trained scale.
        cfg = dataclasses.replace(rcfg, hole_fill="net", inpaint_model=inp.model,
                                  refine_band=inp.refine_band,
                                  inpaint_scale=config.inpaint_scale
                                  or inpaint_scale_for(inp.image_size, w, h))
        nets.append((name, {"inpaint": jax.device_put(inp.variables)}, cfg,
                     gamma0 if inp.gamma is None else inp.gamma))
    gammas = sorted({gamma0, *(g for *_, g in nets)})
    params = {g: pipeline.default_params(g) for g in gammas}
    methods = [*BASELINES, *(n for n, *_ in nets)]
    with_depth = any(c.inpaint_model.depth_input for _, _, c, _ in nets)

    rows = []
    bar = tqdm(total=sum(len(f) for _, f in jobs), desc="eval inpaint", unit="frame",
               disable=not progress)
    F = len(config.delays)
    for seq, frames in jobs:
        rgb, _, K = load_frames(seq, config.size, need_depth=False)
        per = {m: {k: [] for k in ("psnr", "ms_ssim", "psnr_holes", "holes", "blend")}
               for m in methods}
        seconds = dict.fromkeys(methods, 0.0)
        for n_frame, t in enumerate(frames):
            d = seq.depth(t)
            if d.shape != (h, w):  # nearest: no depth mixed across an edge
                d = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST)
            idx = [t + k for k in config.delays]
            gt = rgb[idx].astype(np.float32) / 255.0
            target = pipeline.PoseTarget(jnp.asarray(seq.poses[idx], jnp.float32))
            renders = {}
            for g in gammas:
                out, info = pipeline.compensate(params[g], rcfg, rgb[t], d, K,
                                                np.asarray(seq.poses[t], np.float32), target,
                                                return_info=True)
                renders[g] = (out.images, out.holes, info.depth if with_depth else None)
            src = jnp.asarray(rgb[t], jnp.float32) / 255.0

            raw, holes = renders[gamma0][:2]
            raw_np, holes_np = np.asarray(raw), np.asarray(holes)
            fills = [("telea", functools.partial(telea, raw_np, holes_np), holes_np),
                     ("push-pull", functools.partial(push_pull, pp_cfg, raw, holes), holes_np)]
            for name, p, cfg, g in nets:
                raw_g, holes_g, depth_g = renders[g]
                fills.append((name, functools.partial(net_fill, p, cfg, src, raw_g, holes_g,
                                                      depth_g), np.asarray(holes_g)))
            for name, fn, holes in fills:
                if n_frame == 0:  # compile (and warm) outside the timing
                    jax.block_until_ready(fn())
                t0 = time.perf_counter()
                pred = jax.block_until_ready(fn())
                seconds[name] += time.perf_counter() - t0
                pred, aux = pred if isinstance(pred, tuple) else (pred, None)
                for k, v in _frame_scores(np.asarray(pred), gt, holes, scales).items():
                    per[name][k].append(v)
                per[name]["blend"].append(blend(aux))
            bar.update(1)
        for name in methods:
            fps = F * len(frames) / max(seconds[name], 1e-9)
            for j, k in enumerate(config.delays):
                row = {"sequence": seq.meta.name, "stage": seq.meta.stage, "method": name,
                       "delay": int(k)}
                row.update({m: _mean([v[j] for v in per[name][m]]) for m in per[name]})
                row["fps"] = float(fps)
                row["n"] = len(frames)
                rows.append({key: row[key] for key in ("sequence", "stage", "method", "delay",
                                                       *INPAINT_METRICS, "n")})
    bar.close()
    return rows


def inpaint_table(paths: SequenceT[str | os.PathLike], ckpts: SequenceT[str | os.PathLike],
                  config: InpaintEvalConfig, progress: bool = True,
                  argv: SequenceT[str] | None = None) -> dict:
    """Table II of checkpoints on sequences: checks everything, evaluates, aggregates.

    Args:
      paths: sequence directories (or folders of them).
      ckpts: inpaint checkpoints or training workdirs (at least one).
      config: the settings.
      progress: tqdm bar.
      argv: the command line recorded in ``provenance`` (default ``sys.argv``).

    Returns:
      The results object of the module docstring.

    Raises:
      SequenceError, CheckpointError, JaxcompError: see :func:`inpaint_jobs` and
        :func:`load_fillers`; all before the first frame.
    """

    if not ckpts:
        raise JaxcompError("eval inpaint: give at least one --ckpt")
    # The sequences first (cheap), then the checkpoints: every refusal before the first frame.
    jobs, size = inpaint_jobs(paths, config)
    fillers = load_fillers(ckpts, size, config.size is not None)
    rows = aggregate(evaluate_inpaint(jobs, size, fillers, config, progress),
                     INPAINT_METRICS, keys=("method", "delay"))

    gamma0 = resolve_gamma(config.gamma)[0]
    methods = [{"method": m, "ckpt": None, "model": None, "gamma": gamma0, "refine_band": None,
                "trained_size": None, "step": None} for m in BASELINES]
    for (name, inp), ckpt in zip(fillers, ckpts, strict=True):
        scale = config.inpaint_scale or inpaint_scale_for(inp.image_size, *size)
        methods.append({"method": name, "ckpt": repo_relative(ckpt), "model": inp.model.to_dict(),
                        "inpaint_scale": scale,
                        "gamma": gamma0 if inp.gamma is None else inp.gamma,
                        "refine_band": inp.refine_band,
                        "trained_size": None if inp.image_size is None else list(inp.image_size),
                        "step": inp.step})
    inputs = [str(s.path) for s, _ in jobs]
    return {"kind": "inpaint_eval",
            "config": {"delays": list(config.delays), "stride": config.stride,
                       "size": list(size), "gamma": gamma0,
                       "ms_ssim_scales": ms_ssim_max_scales(size[1], size[0]),
                       "psnr_cap_db": PSNR_CAP, "methods": methods,
                       "data": [repo_relative(p) for p in inputs]},
            "results": rows,
            "provenance": provenance(argv, [*inputs, *map(str, ckpts)])}


def format_inpaint_table(rows: list[dict]) -> str:
    """Table II rows as the text table ``jaxcomp eval inpaint`` prints (no final newline)."""
    fmt = lambda v, f: "-" if v is None else f.format(v)  # noqa: E731
    lines = [f"{'sequence':<22} {'stage':<7} {'method':<26} {'k':>3} {'PSNR':>7} "
             f"{'MS-SSIM':>8} {'PSNR_hole':>9} {'holes':>6} {'FPS':>7} {'n':>4}"]
    for r in rows:
        lines.append(f"{r['sequence'][:22]:<22} {r['stage']:<7} {r['method'][:26]:<26} "
                     f"{r['delay']:>3} {fmt(r['psnr'], '{:.2f}'):>7} "
                     f"{fmt(r['ms_ssim'], '{:.4f}'):>8} {fmt(r['psnr_holes'], '{:.2f}'):>9} "
                     f"{fmt(r['holes'], '{:.3f}'):>6} {fmt(r['fps'], '{:.1f}'):>7} "
                     f"{r['n']:>4}")
    return "\n".join(lines)

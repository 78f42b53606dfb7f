"""Offline evaluation of delay-compensation methods on ``jaxcomp-sequence/1`` data (paper Sec. IV).

For every evaluated frame t (every ``stride`` frames, with t + max(delays) inside the sequence)
and every delay k, each method predicts I_{t+k} from frame t alone plus its pose, the commands
and the timestamps; the prediction is scored against the recorded I_{t+k} with PSNR, MS-SSIM
and LPIPS (:mod:`jaxcomp.metrics`). A delay k is k frames at the sequence's own rate, as in the
paper; each result row also reports ``delay_ms``, the median of t_{t+k} - t_t.

Methods (:data:`METHODS`):

* ``last``, ``cs``, ``homography``: the baselines of :mod:`jaxcomp.baselines`. ``cs`` always
  predicts its window from the commands (that is the method), whatever ``poses`` says;
* ``ours``: :func:`jaxcomp.pipeline.compensate` with its push-pull hole filler;
* ``ours-telea``: the same renders with holes left open, filled on the host by OpenCV's
  ``INPAINT_TELEA`` (radius 3) on the holes mask;
* ``ours-holes``: the raw renders, holes left in the background colour (green, as in the paper's
  renders), for inspection.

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

    {"config": {...}, "results": [{"sequence", "stage", "method", "delay", "delay_ms", "psnr",
                                    "ms_ssim", "lpips", "fps", "n"}, ...]}

with one row per sequence x method x delay (means over the n predictions), rows with
``"sequence": "*"`` holding equal-weight means over a stage's sequences, and rows with
``"stage": "all"`` the equal-weight mean over the stages (the paper's "Average").
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import sys
import time
from collections.abc import Sequence as SequenceT
from pathlib import Path
from typing import Any

import numpy as np

from jaxcomp import baselines
from jaxcomp._io import atomic_write_bytes
from jaxcomp.errors import JaxcompError, SequenceError

__all__ = [
    "METHODS",
    "PSNR_CAP",
    "EvalConfig",
    "EvalOutput",
    "GridFrame",
    "LABEL_HEIGHT",
    "resolve_sequences",
    "evaluated_frames",
    "evaluate",
    "aggregate",
    "tune_cs",
    "write_json",
    "write_report",
    "format_table",
    "grid_image",
]

METHODS = ("last", "cs", "homography", "ours", "ours-telea", "ours-holes")
STAGE_ORDER = ("early", "middle", "late", "unknown")
# PSNR of identical images is +inf; per-frame values are capped at 100 dB (MSE floored at
# 1e-10) so that one static frame cannot make a sequence mean infinite (or the JSON invalid).
PSNR_CAP = 100.0
HOLE_COLOR = (0.0, 1.0, 0.0)  # the paper's hole colour, for ours-holes
TELEA_RADIUS = 3


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Settings of an offline evaluation.

    Attributes:
      delays: delays k [frames], evaluated in increasing order.
      methods: names from :data:`METHODS`.
      depth: "sensor" (the recorded depth, filled by ``depth_fill``) or the path of a depth
        checkpoint (converted, or a training workdir: its latest step) for ``ours``.
      poses: "gt" or "kinematics".
      mu, eta: slip gains of the kinematic model (``poses="kinematics"`` and ``cs``).
      stride: evaluate every ``stride``-th frame t.
      seed: picks the frames of the qualitative grids (every method is deterministic).
      cs_zref: Z_ref [m] of crop-and-scale.
      ground: the homography's plane, "base" or "world" (:func:`jaxcomp.baselines.ground_plane`).
      gamma: blending temperature of ``ours``.
      radius, footprint: the renderer's sphere-radius rule and its s (see PipelineConfig).
      depth_fill: a :class:`jaxcomp.fill.DepthFill`, None for the pipeline default.
      ms_ssim_scales: MS-SSIM scales; None picks 5, or the largest that the smallest sequence
        allows (the documented fallback of :func:`jaxcomp.metrics.ms_ssim`, with a warning).
      lpips_weights: LPIPS weights file (``jaxcomp convert lpips``), or None for null LPIPS.
      grid_frames: frames per sequence kept for the qualitative grids.
    """

    delays: tuple[int, ...] = (1, 5, 10)
    methods: tuple[str, ...] = ("last", "cs", "homography", "ours")
    depth: str = "sensor"
    poses: str = "gt"
    mu: float = 1.0
    eta: float = 1.0
    stride: int = 1
    seed: int = 0
    cs_zref: float = baselines.CS_ZREF_DEFAULT
    ground: str = "base"
    gamma: float | None = None
    radius: str = "pixel"
    footprint: float | None = None
    depth_fill: Any = None
    ms_ssim_scales: int | None = None
    lpips_weights: str | None = None
    grid_frames: int = 1

    def __post_init__(self):
        delays = tuple(sorted({int(k) for k in self.delays}))
        if not delays or delays[0] < 1:
            raise JaxcompError(f"eval: delays must be positive frame counts, got {self.delays}")
        object.__setattr__(self, "delays", delays)
        bad = [m for m in self.methods if m not in METHODS]
        if bad or not self.methods:
            raise JaxcompError(f"eval: unknown method(s) {', '.join(bad) or '(none given)'} "
                               f"(choose from {', '.join(METHODS)})")
        if len(set(self.methods)) != len(self.methods):
            raise JaxcompError(f"eval: a method is listed twice in {','.join(self.methods)}")
        if self.poses not in ("gt", "kinematics"):
            raise JaxcompError(f"eval: poses must be gt or kinematics, got {self.poses!r}")
        if self.stride < 1:
            raise JaxcompError(f"eval: stride must be >= 1, got {self.stride}")
        if not self.cs_zref > 0:
            raise JaxcompError(f"eval: the cs reference depth must be > 0, got {self.cs_zref}")
        if self.ground not in ("base", "world"):
            raise JaxcompError(f"eval: ground must be base or world, got {self.ground!r}")
        if self.radius not in ("pixel", "paper"):
            raise JaxcompError(f"eval: radius must be pixel or paper, got {self.radius!r}")

    def to_json(self) -> dict:
        """The settings as a JSON object (recorded in results.json)."""
        d = dataclasses.asdict(self)
        d["delays"] = list(self.delays)
        d["methods"] = list(self.methods)
        d["depth_fill"] = None if self.depth_fill is None else dataclasses.asdict(self.depth_fill)
        return d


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
      grids: frames for :func:`write_report`'s qualitative grids.
    """

    results: dict
    grids: list[GridFrame]


def resolve_sequences(paths: SequenceT[str | os.PathLike]) -> list[Path]:
    """Sequence directories: each path itself, or the sequences directly inside it.

    Args:
      paths: sequence directories, or directories holding sequence directories.

    Returns:
      The sequence directories, in the given order (folders expanded in sorted order).

    Raises:
      SequenceError: a path is missing or holds no sequence.
    """
    out: list[Path] = []
    for p in map(Path, paths):
        if (p / "sequence.json").is_file():
            out.append(p)
            continue
        if not p.is_dir():
            raise SequenceError(f"{p}: missing sequence directory")
        inner = sorted(q for q in p.iterdir() if (q / "sequence.json").is_file())
        if not inner:
            raise SequenceError(f"{p}: no sequence.json in it or in its sub-directories")
        out.extend(inner)
    return out


def evaluated_frames(n_frames: int, delays: SequenceT[int], stride: int) -> list[int]:
    """Frames t that are evaluated: every ``stride``-th one with t + max(delays) < n_frames."""
    return list(range(0, n_frames - max(delays), stride))


def _window_size(seq, frames: list[int], kmax: int) -> int:
    from jaxcomp.pipeline import command_window_size

    ts = seq.timestamps
    return command_window_size(seq.commands()[0], [(ts[t], ts[t + kmax]) for t in frames])


def _as_float(rgb: np.ndarray) -> np.ndarray:
    return rgb.astype(np.float32) / 255.0


def _telea(images: np.ndarray, holes: np.ndarray) -> np.ndarray:
    """OpenCV INPAINT_TELEA (radius 3) of each image's holes; (F, H, W, 3) float32 in [0, 1]."""
    import cv2

    out = np.empty_like(images)
    for i, (im, ho) in enumerate(zip(images, holes, strict=True)):
        im8 = np.round(np.clip(im, 0.0, 1.0) * 255.0).astype(np.uint8)
        filled = cv2.inpaint(im8, ho.astype(np.uint8) * 255, TELEA_RADIUS, cv2.INPAINT_TELEA)
        out[i] = np.where(ho[..., None], filled.astype(np.float32) / 255.0, im)
    return out


@functools.cache
def _jitted_target_poses():
    import jax

    from jaxcomp import pipeline

    return jax.jit(pipeline.target_poses, static_argnums=1)


def _rollout_poses(params, config, plan):
    """(F, 4, 4) camera poses of a KinematicPlan, the same rollout ``compensate`` runs."""
    return _jitted_target_poses()(params, config, plan)


class _Predictor:
    """Runs the methods on one frame of one sequence; holds the per-sequence static settings."""

    def __init__(self, config: EvalConfig, seq, depth_model, window: int):
        from jaxcomp import pipeline

        self.config = config
        self.seq = seq
        self.meta = seq.meta
        self.K = np.asarray(seq.meta.K, np.float32)
        self.T_bc = np.asarray(seq.meta.T_base_camera, np.float64)
        self.cmd_times, self.cmd_values = seq.commands()
        self.window = window
        h, w = seq.meta.height, seq.meta.width
        gamma = pipeline.DEFAULT_GAMMA if config.gamma is None else config.gamma
        depth_params, depth_cfg = depth_model if depth_model is not None else (None, None)
        self.params = pipeline.default_params(gamma, depth_params, config.mu, config.eta)
        common: dict[str, Any] = {"height": h, "width": w, "radius": config.radius,
                                  "depth_model": depth_cfg}
        if config.footprint is not None:
            common["footprint"] = float(config.footprint)
        if config.depth_fill is not None:
            common["depth_fill"] = config.depth_fill
        self.cfg_fill = pipeline.PipelineConfig(hole_fill="push_pull", **common)
        self.cfg_raw = pipeline.PipelineConfig(hole_fill="none", bg_color=HOLE_COLOR, **common)
        self.pipeline = pipeline
        self.uses_sensor = depth_model is None

    # ---------------------------------------------------------------------------- inputs
    def inputs(self, t: int) -> dict:
        cfg = self.config
        ts = self.seq.timestamps
        idx = [t + k for k in cfg.delays]
        rgb = self.seq.rgb(t)
        depth = None
        if self.uses_sensor and any(m.startswith("ours") for m in cfg.methods):
            depth = self.seq.depth(t)
            if depth is None:
                raise SequenceError(f"{self.seq.path}: frame {t} has no depth image "
                                    "(use --depth CKPT for a depth network)")
        ctimes, cvals = self.pipeline.command_window(self.cmd_times, self.cmd_values, ts[t],
                                                ts[idx[-1]], self.window)
        return {"t": t, "rgb": rgb, "depth": depth, "pose": self.seq.poses[t],
                "gt_poses": self.seq.poses[idx], "cmd_times": ctimes, "cmd_values": cvals,
                "display": ts[idx] - ts[t]}

    def _plan(self, inp: dict):
        return self.pipeline.plan_from_sequence(
            self.seq, inp["t"], inp["display"], window=self.window,
            commands=(self.cmd_times, self.cmd_values))

    def _target(self, inp: dict):
        if self.config.poses == "gt":
            return self.pipeline.PoseTarget(np.asarray(inp["gt_poses"], np.float32))
        return self._plan(inp)

    def _target_poses(self, inp: dict) -> np.ndarray:
        if self.config.poses == "gt":
            return inp["gt_poses"]
        return np.asarray(_rollout_poses(self.params, self.cfg_raw, self._plan(inp)), np.float64)

    # --------------------------------------------------------------------------- methods
    def last(self, inp: dict) -> np.ndarray:
        return baselines.last_frame(inp["rgb"], len(self.config.delays))

    def cs(self, inp: dict) -> np.ndarray:
        # Crop-and-scale works from the commands whatever the pose source: that is the method.
        motion = baselines.predicted_motion(inp["cmd_times"], inp["cmd_values"], inp["display"],
                                            self.config.mu, self.config.eta)
        return baselines.crop_and_scale(inp["rgb"], self.meta.K, motion, self.config.cs_zref)

    def homography(self, inp: dict) -> np.ndarray:
        return baselines.homography_warp(inp["rgb"], self.meta.K, inp["pose"],
                                         self._target_poses(inp), self.T_bc, self.config.ground)

    def _compensate(self, inp: dict, cfg):
        out = self.pipeline.compensate(self.params, cfg, inp["rgb"], inp["depth"], self.K,
                                       np.asarray(inp["pose"], np.float32), self._target(inp))
        return np.asarray(out.images), np.asarray(out.holes)

    def ours(self, inp: dict) -> np.ndarray:
        return self._compensate(inp, self.cfg_fill)[0]

    def raw(self, inp: dict) -> tuple[np.ndarray, np.ndarray]:
        return self._compensate(inp, self.cfg_raw)


def _run_methods(pred: _Predictor, inp: dict, methods: tuple[str, ...]
                 ) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """Predictions and seconds spent, per method, for one frame (all delays at once)."""
    images: dict[str, np.ndarray] = {}
    seconds: dict[str, float] = {}
    for m in ("last", "cs", "homography", "ours"):
        if m in methods:
            t0 = time.perf_counter()
            images[m] = getattr(pred, m)(inp)
            seconds[m] = time.perf_counter() - t0
    if "ours-telea" in methods or "ours-holes" in methods:
        # One raw render serves both variants; each is charged the render plus its own fill.
        t0 = time.perf_counter()
        raw, holes = pred.raw(inp)
        t_raw = time.perf_counter() - t0
        if "ours-holes" in methods:
            images["ours-holes"] = raw
            seconds["ours-holes"] = t_raw
        if "ours-telea" in methods:
            t0 = time.perf_counter()
            images["ours-telea"] = _telea(raw, holes)
            seconds["ours-telea"] = t_raw + time.perf_counter() - t0
    return {m: images[m] for m in methods}, seconds


def _pick_scales(config: EvalConfig, sizes: list[tuple[int, int]]) -> int:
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


def evaluate(paths: SequenceT[str | os.PathLike], config: EvalConfig, progress: bool = True,
             depth_model=None) -> EvalOutput:
    """Runs the offline evaluation.

    Args:
      paths: sequence directories (or folders of them, see :func:`resolve_sequences`).
      config: the settings.
      progress: show a tqdm bar.
      depth_model: (params, DepthConfig) of a depth network already loaded; None loads
        ``config.depth`` unless it is "sensor".

    Returns:
      An :class:`EvalOutput`: the results.json object and the qualitative-grid frames.

    Raises:
      SequenceError: a sequence is invalid, too short for the delays, or lacks depth.
      CheckpointError: the depth checkpoint or LPIPS weights cannot be loaded.
    """
    from tqdm import tqdm

    from jaxcomp import __version__, metrics
    from jaxcomp.data.sequence import load_sequence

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
    names = _unique_names(seqs)
    if depth_model is None and config.depth != "sensor" and any(
            m.startswith("ours") for m in config.methods):
        from jaxcomp.checkpoint import load_depth_model

        depth_model = load_depth_model(config.depth)
    scales = _pick_scales(config, [(s.meta.height, s.meta.width) for s in seqs])
    lpips_metric = metrics.LpipsMetric.from_file(config.lpips_weights)
    window = max(_window_size(s, f, kmax) for s, f in zip(seqs, frames, strict=True))
    rng = np.random.default_rng(config.seed)
    methods = config.methods
    rows: list[dict] = []
    grids: list[GridFrame] = []
    total = sum(len(f) for f in frames)
    with tqdm(total=total, desc="eval offline", unit="frame", disable=not progress) as bar:
        for seq, name, fr in zip(seqs, names, frames, strict=True):
            pred = _Predictor(config, seq, depth_model, window)
            n_grid = min(config.grid_frames, len(fr))
            grid_ts = set(rng.choice(fr, size=n_grid, replace=False).tolist()) if n_grid else set()
            _run_methods(pred, pred.inputs(fr[0]), methods)  # warm-up: compile, untimed
            scores = {m: {"psnr": [], "ms_ssim": [], "lpips": []} for m in methods}
            seconds = dict.fromkeys(methods, 0.0)
            for t in fr:
                inp = pred.inputs(t)
                images, secs = _run_methods(pred, inp, methods)
                gt = np.stack([_as_float(seq.rgb(t + k)) for k in config.delays])
                for m in methods:
                    seconds[m] += secs[m]
                    s = scores[m]
                    p = np.asarray(metrics.psnr(images[m], gt), np.float64)
                    s["psnr"].append(np.minimum(p, PSNR_CAP))
                    s["ms_ssim"].append(np.asarray(metrics.ms_ssim(images[m], gt, scales=scales),
                                                   np.float64))
                    if lpips_metric is not None:
                        s["lpips"].append(np.asarray(lpips_metric(images[m], gt), np.float64))
                if t in grid_ts:
                    grids.append(GridFrame(name, t, _as_float(inp["rgb"]), gt, images))
                bar.update(1)
            ts = seq.timestamps
            fr_a = np.asarray(fr)
            for m in methods:
                fps = len(fr) * len(config.delays) / max(seconds[m], 1e-12)
                stacked = {k: np.stack(v) if v else None for k, v in scores[m].items()}
                for j, k in enumerate(config.delays):
                    rows.append({
                        "sequence": name, "stage": seq.meta.stage, "method": m, "delay": k,
                        "delay_ms": float(np.median(ts[fr_a + k] - ts[fr_a]) * 1000.0),
                        "psnr": float(stacked["psnr"][:, j].mean()),
                        "ms_ssim": float(stacked["ms_ssim"][:, j].mean()),
                        "lpips": None if stacked["lpips"] is None
                        else float(stacked["lpips"][:, j].mean()),
                        "fps": float(fps), "n": len(fr),
                    })  # fmt: skip
    import jax

    cfg = config.to_json()
    cfg.update({
        "data": [str(p) for p in seq_paths], "sequences": names,
        "ms_ssim_scales": scales, "psnr_cap_db": PSNR_CAP,
        "lpips": "null: no weights" if lpips_metric is None else lpips_metric.path,
        "frames_evaluated": {n: len(f) for n, f in zip(names, frames, strict=True)},
        "jaxcomp_version": __version__, "jax_backend": jax.default_backend(),
        "device": str(jax.devices()[0]),
    })  # fmt: skip
    return EvalOutput({"config": cfg, "results": aggregate(rows)}, grids)


def _unique_names(seqs) -> list[str]:
    names = [s.meta.name for s in seqs]
    if len(set(names)) == len(names):
        return names
    # Fall back to the directory paths, which are unique, when sequence.json names collide.
    return [str(s.path) for s in seqs]


def _mean_rows(rows: list[dict], sequence: str, stage: str) -> dict:
    lp = [r["lpips"] for r in rows]
    return {
        "sequence": sequence, "stage": stage, "method": rows[0]["method"],
        "delay": rows[0]["delay"],
        "delay_ms": float(np.mean([r["delay_ms"] for r in rows])),
        "psnr": float(np.mean([r["psnr"] for r in rows])),
        "ms_ssim": float(np.mean([r["ms_ssim"] for r in rows])),
        "lpips": None if any(v is None for v in lp) else float(np.mean(lp)),
        "fps": float(np.mean([r["fps"] for r in rows])),
        "n": int(sum(r["n"] for r in rows)),
    }  # fmt: skip


def aggregate(rows: list[dict]) -> list[dict]:
    """Adds the stage means and the all-stage average to per-sequence rows.

    Args:
      rows: one dict per sequence x method x delay (the results.json row keys).

    Returns:
      ``rows``, then per stage present (early, middle, late, unknown order) and method x delay a
      row with ``"sequence": "*"`` (equal-weight mean over that stage's sequences; ``n`` sums),
      then rows with ``"stage": "all"`` (equal-weight mean over the stage rows). LPIPS stays null
      if any contributing row has none.
    """
    per = [r for r in rows if r["sequence"] != "*"]
    methods = list(dict.fromkeys(r["method"] for r in per))
    delays = sorted({r["delay"] for r in per})
    stages = [s for s in STAGE_ORDER if any(r["stage"] == s for r in per)]
    stages += sorted({r["stage"] for r in per} - set(stages))
    stage_rows = []
    for s in stages:
        for m in methods:
            for k in delays:
                group = [r for r in per if r["stage"] == s and r["method"] == m and r["delay"] == k]
                if group:
                    stage_rows.append(_mean_rows(group, "*", s))
    all_rows = []
    for m in methods:
        for k in delays:
            group = [r for r in stage_rows if r["method"] == m and r["delay"] == k]
            if group:
                all_rows.append(_mean_rows(group, "*", "all"))
    return per + stage_rows + all_rows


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
    """
    from tqdm import tqdm

    from jaxcomp import metrics, pipeline
    from jaxcomp.data.sequence import load_sequence

    delays = tuple(sorted({int(k) for k in delays}))
    seqs = [load_sequence(p) for p in resolve_sequences(paths)]
    frames = [evaluated_frames(len(s), delays, stride) for s in seqs]
    if not any(frames):
        raise SequenceError(f"tune cs: every sequence is too short for a delay of {delays[-1]}")
    window = max(_window_size(s, f, delays[-1]) for s, f in zip(seqs, frames, strict=True) if f)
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
                gt = np.stack([_as_float(seq.rgb(i)) for i in idx])
                for j, z in enumerate(grid):
                    pred = baselines.crop_and_scale(rgb, seq.meta.K, motion, float(z))
                    p = np.minimum(np.asarray(metrics.psnr(pred, gt), np.float64), PSNR_CAP)
                    sums[j] += p.sum()
                count += len(delays)
                bar.update(1)
    means = sums / count
    table = [(float(z), float(v)) for z, v in zip(grid, means, strict=True)]
    return float(grid[int(np.argmax(means))]), table


# ------------------------------------------------------------------------------------ output


def _finite(obj):
    """obj with every NaN/inf float replaced by None (JSON has no such numbers)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def write_json(path: str | os.PathLike, obj: dict) -> None:
    """Writes results.json atomically (temp file + rename), keys in the order given.

    A metric that came out NaN or infinite is written as null rather than as invalid JSON.
    """
    import json

    text = json.dumps(_finite(obj), indent=2, allow_nan=False) + "\n"
    atomic_write_bytes(Path(path), text.encode())


_METRICS = (("psnr", "PSNR ↑", True, "{:.2f}"), ("ms_ssim", "MS-SSIM ↑", True, "{:.3f}"),
            ("lpips", "LPIPS ↓", False, "{:.3f}"), ("fps", "FPS ↑", True, "{:.1f}"))


def format_table(results: dict) -> str:
    """The results as a Markdown table laid out like the paper's Table III.

    Rows are metric x method, columns stage x delay plus the average over stages; per column and
    metric the best value is bold and the second underlined.

    Args:
      results: the results.json object.

    Returns:
      Markdown text.
    """
    rows = [r for r in results["results"] if r["sequence"] == "*"]
    methods = list(dict.fromkeys(r["method"] for r in rows))
    delays = sorted({r["delay"] for r in rows})
    stages = list(dict.fromkeys(r["stage"] for r in rows if r["stage"] != "all"))
    cols = [(s, k) for s in stages for k in delays] + [("all", k) for k in delays]
    look = {(r["stage"], r["method"], r["delay"]): r for r in rows}
    head = ["metric", "method"] + [
        f"{'Average' if s == 'all' else s} t+{k}" for s, k in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * 2 + "---:|" * len(cols)]
    for key, label, higher, fmt in _METRICS:
        rank: dict[tuple, list] = {}
        for c in cols:
            vals = [look[(c[0], m, c[1])][key] for m in methods if (c[0], m, c[1]) in look]
            vals = sorted({v for v in vals if v is not None}, reverse=higher)
            rank[c] = vals
        for m in methods:
            cells = [label, m]
            for c in cols:
                r = look.get((c[0], m, c[1]))
                v = None if r is None else r[key]
                if v is None:
                    cells.append("–")
                    continue
                text = fmt.format(v)
                order = rank[c]
                if len(order) > 1 and v == order[0]:
                    text = f"**{text}**"
                elif len(order) > 2 and v == order[1]:
                    text = f"<u>{text}</u>"
                cells.append(text)
            lines.append("| " + " | ".join(cells) + " |")
    cfg = results.get("config", {})
    ms = {k: np.mean([r["delay_ms"] for r in rows if r["stage"] == "all" and r["delay"] == k])
          for k in delays}
    notes = [
        "",
        "Delays t+k are k frames at each sequence's rate (median delay: "
        + ", ".join(f"t+{k} = {ms[k]:.0f} ms" for k in delays) + ").",
        f"Poses: {cfg.get('poses', '?')}; depth: {cfg.get('depth', '?')}; stride "
        f"{cfg.get('stride', '?')}; MS-SSIM with {cfg.get('ms_ssim_scales', '?')} scales; "
        f"FPS measured on {cfg.get('device', '?')} (predictions per second, compile excluded).",
    ]
    if all(r["lpips"] is None for r in rows):
        notes.append("LPIPS: null (no AlexNet weights given; see `jaxcomp convert lpips`).")
    return "\n".join(lines + notes) + "\n"


def _png_bytes(image: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    if not ok:
        raise JaxcompError("eval: cannot encode a report image")
    return buf.tobytes()


LABEL_HEIGHT = 16  # px of the caption band above each grid tile


def _label(tile: np.ndarray, text: str) -> np.ndarray:
    """The tile under a black caption band with ``text`` in white."""
    import cv2

    band = np.zeros((LABEL_HEIGHT, tile.shape[1], 3), np.uint8)
    scale = 0.4
    while scale > 0.2 and cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] > \
            tile.shape[1] - 4:
        scale -= 0.05
    cv2.putText(band, text, (3, LABEL_HEIGHT - 4), cv2.FONT_HERSHEY_SIMPLEX, scale,
                (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([band, tile], axis=0)


def grid_image(frame: GridFrame, delays: SequenceT[int]) -> np.ndarray:
    """One qualitative grid: a row per delay with input, ground truth and each method.

    Args:
      frame: the kept frame.
      delays: the delays of its (F,) axis.

    Returns:
      (F (H + LABEL_HEIGHT), (2 + methods) W, 3) uint8 RGB.
    """
    to8 = lambda x: np.round(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)
    rows = []
    for j, k in enumerate(delays):
        tiles = [_label(to8(frame.source), f"input t={frame.t}"),
                 _label(to8(frame.targets[j]), f"GT t+{k}")]
        tiles += [_label(to8(p[j]), f"{m} t+{k}") for m, p in frame.predictions.items()]
        rows.append(np.concatenate(tiles, axis=1))
    return np.concatenate(rows, axis=0)


def _plot(results: dict) -> bytes:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in results["results"] if r["sequence"] == "*"]
    methods = list(dict.fromkeys(r["method"] for r in rows))
    stages = list(dict.fromkeys(r["stage"] for r in rows if r["stage"] != "all")) + ["all"]
    fig, axes = plt.subplots(1, len(stages), figsize=(3.6 * len(stages), 3.2), sharey=True,
                             squeeze=False)
    for ax, s in zip(axes[0], stages, strict=True):
        for m in methods:
            pts = sorted((r["delay"], r["psnr"]) for r in rows if r["stage"] == s
                         and r["method"] == m)
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=m)
        ax.set_title("Average" if s == "all" else s)
        ax.set_xlabel("delay k [frames]")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("PSNR [dB]")
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def write_report(report_dir: str | os.PathLike, output: EvalOutput) -> list[Path]:
    """Writes table.md, psnr_vs_delay.png and grid_*.png (each atomically).

    Args:
      report_dir: the report directory (created).
      output: what :func:`evaluate` returned.

    Returns:
      The files written.
    """
    d = Path(report_dir)
    written = []
    atomic_write_bytes(d / "table.md", format_table(output.results).encode())
    written.append(d / "table.md")
    atomic_write_bytes(d / "psnr_vs_delay.png", _plot(output.results))
    written.append(d / "psnr_vs_delay.png")
    delays = output.results["config"]["delays"]
    for g in output.grids:
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in g.sequence)
        p = d / f"grid_{safe}_t{g.t:04d}.png"
        atomic_write_bytes(p, _png_bytes(grid_image(g, delays)))
        written.append(p)
    return written

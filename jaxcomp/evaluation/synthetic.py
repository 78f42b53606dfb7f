"""Measurements on the synthetic world: exact depth and poses, one pipeline setting per row.

The renderer measurements of ``eval/`` (``footprint.py``, ``depth_fill.py``) render short drives
of the synthetic crop-row world (:mod:`jaxcomp.data.synth`), lift frame t with a given depth
map, render it at the exact recorded poses of frames t + k (:class:`jaxcomp.pipeline.PoseTarget`,
all k in one ``compensate`` call, so one compile per setting) and score the prediction against
the true frame t + k with the offline evaluation's per-frame scores
(:func:`jaxcomp.evaluation.scoring.score_predictions`):

* ``psnr``: the whole image, the render's holes filled by push-pull (the pipeline's default);
* ``psnr_covered``: only the pixels some sphere covered (holes excluded);
* ``coverage``: the fraction of covered pixels.

Both are capped at :data:`~jaxcomp.evaluation.config.PSNR_CAP` like every PSNR of the offline
evaluation. The ``last`` baseline (:func:`jaxcomp.baselines.last_frame`) shows frame t whole:
coverage 1, psnr_covered = psnr.

:func:`summarize` averages through :func:`jaxcomp.evaluation.aggregate`: each drive (clip) is a
"sequence", its frame mean per k a row; a stage's cell is the mean over its clips, and the
per-k mean over stages and the mean over k >= 1 are None unless every stage has a value (k = 0,
the re-rendered source view, is reported but not averaged in).

"Exact" depth is the world's true z-depth of all geometry nearer than ``EXACT_MAX_DEPTH``; the
sky and anything further lie on the far plane (``EXACT_FILL``). The far plane has to stay
inside the renderer's depth normalisation along the ray, not just along z: at the image corners
the ray to a plane at z is ~1.2 z long, and a sphere whose ray depth exceeds the renderer's
``far`` loses to the background. 50 m (the DepthFill default) is safe with far = 100 m.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import numpy as np

from jaxcomp import baselines, fill, pipeline
from jaxcomp._progress import tqdm
from jaxcomp.data import synth
from jaxcomp.domains import parse_ints, parse_size
from jaxcomp.evaluation.rows import FINITE, aggregate
from jaxcomp.evaluation.scoring import as_float, score_predictions

STAGES = ("early", "middle", "late")
EXACT_MAX_DEPTH = 45.0  # m; geometry beyond it joins the sky on the far plane
EXACT_FILL = fill.DepthFill(sky="far", interior="neighbors", far_depth=50.0, min_depth=1e-3,
                            max_depth=EXACT_MAX_DEPTH)
SCORES = ("psnr", "psnr_covered", "coverage")


@dataclasses.dataclass(frozen=True)
class EvalSpec:
    """Which synthetic drives and frame pairs to score.

    Attributes:
      stages: crop stages.
      seeds: world/drive seeds per stage.
      width, height: image size [px].
      rate_hz: frame rate [Hz].
      t_starts: source frame indices t.
      ks: frame offsets k; the prediction of frame t + k is scored (k = 0: the source view).
    """

    stages: tuple[str, ...] = STAGES
    seeds: tuple[int, ...] = (0, 1)
    width: int = 320
    height: int = 180
    rate_hz: float = 16.0
    t_starts: tuple[int, ...] = (0, 8, 16)
    ks: tuple[int, ...] = (1, 5, 10)

    @property
    def n_frames(self) -> int:
        return max(self.t_starts) + max(self.ks) + 1

    def to_json(self) -> dict:
        """The spec as a JSON object (recorded in the measurements' results files)."""
        return {"stages": list(self.stages), "seeds": list(self.seeds), "width": self.width,
                "height": self.height, "rate_hz": self.rate_hz,
                "t_starts": list(self.t_starts), "ks": list(self.ks)}


@dataclasses.dataclass(frozen=True, eq=False)
class Clip:
    """The frames of one synthetic drive that an EvalSpec needs.

    Attributes:
      stage, seed: what was generated.
      K: (3, 3) float32 intrinsics.
      rgb: dict frame index -> (H, W, 3) uint8 image.
      depth: dict frame index -> (H, W) float32 exact z-depth [m] (0: sky or beyond
        EXACT_MAX_DEPTH).
      poses: (N, 4, 4) float32 camera-to-world poses of every frame of the drive.
    """

    stage: str
    seed: int
    K: np.ndarray
    rgb: dict
    depth: dict
    poses: np.ndarray


def make_clips(spec: EvalSpec, progress: bool = True) -> list[Clip]:
    """Simulates and ray-casts the drives of ``spec`` (only the frames it scores).

    Args:
      spec: the EvalSpec.
      progress: show a tqdm bar.

    Returns:
      One Clip per (stage, seed), stages outermost.
    """

    needed = sorted({t + k for t in spec.t_starts for k in (0, *spec.ks)})
    K = synth.synth_intrinsics(spec.width, spec.height)
    clips = []
    todo = [(st, sd) for st in spec.stages for sd in spec.seeds]
    bar = tqdm(total=len(todo) * len(needed), desc="synth frames", unit="frame",
               disable=not progress)
    for stage, seed in todo:
        cfg = synth.SynthConfig(stage=stage, seed=seed, width=spec.width, height=spec.height,
                                n_frames=spec.n_frames, rate_hz=spec.rate_hz)
        traj = synth.simulate_trajectory(cfg)
        world = synth.world_for(cfg, traj)
        T_bc = synth.synth_T_base_camera(cfg.camera_height, cfg.camera_forward,
                                         cfg.camera_pitch_deg)
        poses = traj.T_world_base @ T_bc
        rgb, depth = {}, {}
        for i in needed:
            rgb[i], d = synth.render_view(world, K, poses[i], spec.width, spec.height,
                                          (1e-3, EXACT_MAX_DEPTH))
            depth[i] = d.astype(np.float32)
            bar.update(1)
        clips.append(Clip(stage, seed, K.astype(np.float32), rgb, depth,
                          poses.astype(np.float32)))
    bar.close()
    return clips


def window_for(radius: str, footprint: float, paper_R: float, width: int, extra: int = 0,
               window: int = 0) -> int:
    """Scatter window: ``window`` if given, else the pipeline's default for the rule + ``extra``.

    The default (``pipeline.default_window``) holds a source-view footprint grown 1.4x; the
    renderer's wider block tiers take the spheres that outgrow it (a camera approaching near
    points), and whatever fits no tier is clipped and counted in the overflow, which the
    scripts report. ``extra`` widens the base block for every sphere.
    """
    if window:
        return int(window)
    return pipeline.default_window(radius, footprint, paper_R, width) + extra


@dataclasses.dataclass(frozen=True)
class Setting:
    """One row of a table: a pipeline configuration, a gamma, and the depth it is given.

    Attributes:
      name: row label.
      config: the static PipelineConfig.
      gamma: blending temperature.
      depth: name of the depth input (a key of the ``depth_fns`` given to
        :func:`evaluate_setting`): the hook through which a measurement feeds degraded or
        predicted depth instead of the exact one.
      meta: extra JSON-able (key, value) pairs describing the row.
    """

    name: str
    config: pipeline.PipelineConfig
    gamma: float
    depth: str = "exact"
    meta: tuple = ()


DepthFn = Callable[[Clip, int], np.ndarray]


def exact_depth(clip: Clip, t: int) -> np.ndarray:
    """The clip's exact depth of frame t (the ``"exact"`` depth input)."""
    return clip.depth[t]


def _num(x) -> float | None:
    """A float for JSON: None for NaN (nothing covered)."""
    x = float(x)
    return x if math.isfinite(x) else None


def evaluate_setting(clips: Sequence[Clip], spec: EvalSpec, setting: Setting,
                     depth_fns: dict[str, DepthFn]) -> list[dict]:
    """Scores one setting on every clip and source frame (one compensate call per frame).

    Args:
      clips: from :func:`make_clips`.
      spec: the EvalSpec the clips were made for.
      setting: what to run.
      depth_fns: depth name -> function (clip, t) -> (H, W) float32 depth given to the pipeline.

    Returns:
      One record per (clip, t, k): stage, seed, t, k, psnr, psnr_covered, coverage, overflow
      (clipped sphere footprints) and n_spheres (pixels with depth, an upper bound on them).
    """
    params = pipeline.default_params(setting.gamma)
    ks = np.asarray(spec.ks)
    depth_fn = depth_fns[setting.depth]
    out = []
    for clip in clips:
        for t in spec.t_starts:
            d = depth_fn(clip, t)
            target = pipeline.PoseTarget(clip.poses[t + ks])
            res, info = pipeline.compensate(params, setting.config, clip.rgb[t], d, clip.K,
                                            clip.poses[t], target, return_info=True)
            gt = as_float(np.stack([clip.rgb[t + k] for k in spec.ks]))
            p, pc, cov = score_predictions(np.asarray(res.images), gt, np.asarray(res.holes))
            ovf = np.asarray(info.overflow)
            for j, k in enumerate(spec.ks):
                out.append({"stage": clip.stage, "seed": clip.seed, "t": t, "k": int(k),
                            "psnr": _num(p[j]), "psnr_covered": _num(pc[j]),
                            "coverage": float(cov[j]), "overflow": int(ovf[j]),
                            "n_spheres": int(d.size)})
    return out


def evaluate_last(clips: Sequence[Clip], spec: EvalSpec) -> list[dict]:
    """The ``last`` baseline: frame t shown as is at t + k (k = 0 is skipped: identical)."""
    ks = [int(k) for k in spec.ks if k != 0]
    out = []
    if not ks:
        return out
    for clip in clips:
        for t in spec.t_starts:
            pred = baselines.last_frame(clip.rgb[t], len(ks))
            gt = as_float(np.stack([clip.rgb[t + k] for k in ks]))
            p, pc, cov = score_predictions(pred, gt, np.zeros(pred.shape[:3], bool))
            for j, k in enumerate(ks):
                out.append({"stage": clip.stage, "seed": clip.seed, "t": t, "k": k,
                            "psnr": _num(p[j]), "psnr_covered": _num(pc[j]),
                            "coverage": float(cov[j]), "overflow": 0, "n_spheres": 0})
    return out


def _clip_rows(records: Sequence[dict]) -> list[dict]:
    """Records -> one row per (clip, k): the finite mean over source frames of each score."""
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        groups.setdefault((r["stage"], r["seed"], r["k"]), []).append(r)
    rows = []
    for (stage, seed, k), group in groups.items():
        row = {"sequence": f"{stage}-s{seed}", "stage": stage, "k": k}
        for key in SCORES:
            v = [r[key] for r in group if r[key] is not None and math.isfinite(r[key])]
            row[key] = float(np.mean(v)) if v else None
        row["n"] = len(group)
        rows.append(row)
    return rows


def summarize(records: Sequence[dict], spec: EvalSpec) -> dict:
    """Per-stage/per-k means of a setting's records, and the means over stages.

    Returns:
      {"psnr": {stage: {k: dB}}, "psnr_covered": ..., "coverage": ..., "mean_k": {metric:
      {k: mean over stages}}, "mean": {metric: mean over stages and k >= 1}, "overflow_max":
      int, "overflow_frac_max": float}. Keys k are strings (JSON). Cells with no records are
      None; so are means over stages where a stage has no value.
    """
    rows = aggregate(_clip_rows(records), dict.fromkeys(SCORES, FINITE), keys=("k",))
    cell = {(r["stage"], r["k"]): r for r in rows if r["sequence"] == "*"}
    ks = list(spec.ks)
    out: dict = {}
    for key in SCORES:
        out[key] = {st: {str(k): cell[(st, k)][key] if (st, k) in cell else None for k in ks}
                    for st in spec.stages}
    out["mean_k"] = {}
    out["mean"] = {}
    for key in SCORES:
        per_k = {}
        for k in ks:
            complete = all(out[key][st][str(k)] is not None for st in spec.stages)
            per_k[str(k)] = cell[("all", k)][key] if complete else None
        out["mean_k"][key] = per_k
        moving = [per_k[str(k)] for k in ks if k > 0]
        out["mean"][key] = (None if not moving or any(c is None for c in moving)
                            else float(np.mean(moving)))
    out["overflow_max"] = int(max((r["overflow"] for r in records), default=0))
    out["overflow_frac_max"] = float(max((r["overflow"] / r["n_spheres"] for r in records
                                          if r["n_spheres"]), default=0.0))
    return out


def format_summary(rows: Sequence[tuple[str, dict]], spec: EvalSpec, key: str = "psnr",
                   title: str = "") -> str:
    """Text table: one row per setting, columns stage x k, the per-k means and the mean.

    Args:
      rows: (name, summary from :func:`summarize`) pairs.
      spec: the EvalSpec (stages and ks give the columns).
      key: "psnr", "psnr_covered" or "coverage".
      title: printed above the table.
    """
    fmt = "{:7.2f}" if key != "coverage" else "{:7.3f}"
    cols = [(st[:3], st, str(k)) for st in spec.stages for k in spec.ks]
    head = [f"{a}+{k}" for a, _, k in cols] + [f"all+{k}" for k in spec.ks] + ["mean"]
    width = max(12, max(len(n) for n, _ in rows) + 1)
    lines = [title] if title else []
    lines.append(" " * width + "".join(f"{h:>8}" for h in head))

    def cell(v):
        return f"{'-':>7} " if v is None else fmt.format(v) + " "

    for name, s in rows:
        vals = [s[key][st][k] for _, st, k in cols]
        vals += [s["mean_k"][key][str(k)] for k in spec.ks]
        vals.append(s["mean"][key])
        lines.append(f"{name:<{width}}" + "".join(cell(v) for v in vals))
    return "\n".join(lines)


def summary_tables(rows: Sequence[tuple[str, dict]], spec: EvalSpec) -> list[str]:
    """The three text tables every measurement prints: full-image PSNR, covered-pixel PSNR and
    coverage."""
    return [format_summary(rows, spec, "psnr", "PSNR [dB], full image (holes push-pull filled)"),
            format_summary(rows, spec, "psnr_covered", "PSNR [dB], covered pixels only"),
            format_summary(rows, spec, "coverage", "coverage (fraction of pixels)")]


def add_spec_arguments(parser, ks: str) -> None:
    """Adds the options that pick an :class:`EvalSpec` (stages, seeds, size, rate, source
    frames and offsets) to a measurement script's parser; ``ks`` is the offsets' default."""

    parser.add_argument("--stages", default="early,middle,late")
    parser.add_argument("--seeds", type=parse_ints, default="0,1", help="drive seeds per stage")
    parser.add_argument("--size", type=parse_size, default="320x180", help="WxH")
    parser.add_argument("--rate", type=float, default=16.0, help="frame rate [Hz]")
    parser.add_argument("--t-starts", type=parse_ints, default="0,8,16",
                        help="source frames t")
    parser.add_argument("--ks", type=parse_ints, default=ks,
                        help="offsets k (0: the source view)")


def spec_from_args(args) -> EvalSpec:
    """The :class:`EvalSpec` of the options :func:`add_spec_arguments` added."""
    width, height = args.size
    return EvalSpec(stages=tuple(args.stages.split(",")), seeds=args.seeds, width=width,
                    height=height, rate_hz=args.rate, t_starts=args.t_starts, ks=args.ks)

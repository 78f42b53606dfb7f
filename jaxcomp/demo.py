"""The end-to-end demo: a delayed synthetic drive, compensated tick by tick on a 30 Hz display.

What :func:`run_demo` does, with nothing precomputed or faked:

1. Renders a synthetic crop-row drive with :mod:`jaxcomp.data.synth` *at the display rate*
   (30 Hz by default), so that every display tick ``tau_i = t_i`` has an exact ground-truth
   frame: frame ``i`` of the sequence is what the camera sees at display tick ``i``.
2. Emulates the slow link with :mod:`jaxcomp.data.network` (``skip`` frames dropped at the
   sender, ``delay_ms`` latency): at tick ``i`` the operator holds the newest frame ``j`` that
   has arrived, captured ``tau_i - t_j`` seconds ago. The demo starts at the first tick that has
   a frame (before it the operator's screen is empty).
3. Predicts the current view from frame ``j`` with :func:`jaxcomp.pipeline.compensate`: the
   sequence's sensor depth, the camera pose of frame ``j``, and a :class:`KinematicPlan` rolled
   out from the operator's commands (commands.csv), built by
   :func:`jaxcomp.pipeline.plan_from_sequence`. Commands are not delayed: at tick ``tau`` the
   operator knows every command sent at or before ``tau`` (the rollout never reads later ones).
   The slip gains (``params["dynamics"]``) default to mu = eta = 1 (the paper's Dubins car)
   while the world's true ones are 0.9 and 0.8, so the prediction carries a realistic model
   error.
4. The ticks that share a received frame are predicted by one compensate call (the graph is
   vmapped over future poses), padded to a fixed F (the most ticks any frame is shown for) so
   the graph compiles once; it is compiled ahead of time, which also gives the compile time.
5. Scores "last received frame" and "compensated" against the ground truth of each tick with
   :mod:`jaxcomp.metrics` (PSNR, SSIM, and MS-SSIM when the short side is >= 161 px; null
   below, since 5-scale MS-SSIM is undefined there), on the uint8 frames that are displayed.

Options (each off by default, when the demo runs as described above):

* ``dynamics``: a ``dynamics.json`` of ``jaxcomp train dynamics``; the predictor's mu, eta (and
  gamma, unless one is given) are its group's for the demo sequence (by its name, stage or
  terrain, else ``default``: :func:`jaxcomp.dynamics.params_for`). demo.json's ``dynamics``
  says which values were used and from where.
* ``odom_delay_ms``: odometry arrives as its own stream (:func:`jaxcomp.data.network.
  odometry_arrivals`: one message per frame, skipped frames included) with this latency. At
  each tick the rollout starts from the newest odometry that has arrived (or the shown
  image's own, which travels with it, if that is newer): the plan's ``state0`` is the base
  pose at that odometry frame and its commands start there; the point cloud, and
  ``compensate``'s source pose, stay those of the newest image. Ticks are then grouped by
  (image, odometry) pairs, so a call holds fewer future frames.
* ``adapt``: :mod:`jaxcomp.adapt` runs online. Each arriving frame updates (mu, eta), its
  prediction made from the frame shown before it, before the ticks that show it; demo.json
  records mu and eta per tick and the time the gains take to come within 5% of the world's
  truth and stay there, and ``adapt.png`` plots them against time (the truth dashed).

Outputs (written atomically: temp file, then rename): ``demo.mp4`` (mp4v, display rate,
panels "received (delayed)" | "jaxcomp (compensated)" | "ground truth"), ``demo_grid.png``
(a few ticks stacked), ``demo.json`` (settings, network statistics, mean metrics, timing
and a per-tick table) and, with ``adapt``, ``adapt.png``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxcomp import adapt, metrics, pipeline
from jaxcomp._io import atomic_write_bytes, check_output, provenance, usual_mode, write_json
from jaxcomp.data import network, synth
from jaxcomp.data.sequence import Sequence, load_sequence
from jaxcomp.domains import check_fields, setting
from jaxcomp.errors import ConfigError, JaxcompError

__all__ = [
    "DemoConfig",
    "DisplaySchedule",
    "PANEL_LABELS",
    "MS_SSIM_MIN_SIDE",
    "plan_display",
    "compose_panels",
    "run_demo",
    "summary_table",
]

PANEL_LABELS = ("received (delayed)", "jaxcomp (compensated)", "ground truth")
# 5-scale MS-SSIM needs the short side > (11 - 1) * 2**4 (see jaxcomp.metrics.ms_ssim).
MS_SSIM_MIN_SIDE = (metrics.WIN_SIZE - 1) * 2 ** (len(metrics.MS_SSIM_WEIGHTS) - 1) + 1
# A frame that arrives exactly at a display tick is shown at that tick; timestamps are sums of
# float64 multiples of 1/rate, so exact ties can come out a few ulps late.
_TIE_S = 1e-9


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """Settings of a demo run.

    Attributes:
      stage: crop stage of the synthetic world ("early", "middle", "late").
      width, height: image size [px].
      seconds: display time to show [s] (ticks at ``display_hz``).
      display_hz: display (and camera) rate [Hz].
      delay_ms: one-way network latency [ms].
      skip: frames skipped between two sent frames (1 of every skip + 1 is sent).
      jitter_ms: latency jitter standard deviation [ms] (Gaussian; 0 = none).
      seed: seed of the world, the drive and the link.
      gamma: blending temperature of the renderer; None: the inpainter's (the gamma its
        training renders used), else the ``dynamics`` file's, else the default.
      mu, eta: slip gains of the kinematic plan (the predictor's model; with ``adapt``, where
        the adapter starts).
      true_mu, true_eta: slip gains of the simulated robot (the world's truth).
      grid_ticks: ticks shown in demo_grid.png.
      dynamics: a dynamics.json (or a training workdir holding one) giving mu, eta (and gamma)
        instead; excludes ``mu`` and ``eta``.
      odom_delay_ms: latency [ms] of the odometry stream; None: no separate stream (the
        rollout starts from the shown image's pose).
      adapt: adapt (mu, eta) online from the arriving frames (:mod:`jaxcomp.adapt`).
      inpaint: the hole filler (:func:`jaxcomp.fillers.resolve_inpainter`): None for the
        network shipped in the package (push-pull when there is none), "none" for push-pull,
        or an inpaint checkpoint.
    """

    stage: str = setting("middle", choices=tuple(synth.STAGE_PARAMS))
    width: int = setting(320, ge=32, le=4096)
    height: int = setting(180, ge=32, le=4096)
    seconds: float = setting(4.0, gt=0.0, le=3600.0)
    display_hz: float = setting(30.0, gt=0.0, le=1000.0)
    delay_ms: float = setting(250.0, ge=0.0, le=60000.0)
    skip: int = setting(5, ge=0)
    jitter_ms: float = setting(0.0, ge=0.0, le=60000.0)
    seed: int = setting(0, ge=0)
    gamma: float | None = setting(None, gt=0.0, optional=True)
    mu: float = setting(1.0, gt=0.0)
    eta: float = setting(1.0, gt=0.0)
    true_mu: float = setting(0.9, gt=0.0)
    true_eta: float = setting(0.8, gt=0.0)
    grid_ticks: int = setting(4, ge=1)
    dynamics: str | None = setting(None, kind="str")
    odom_delay_ms: float | None = setting(None, ge=0.0, le=60000.0)
    adapt: bool = False
    inpaint: str | None = setting(None, kind="str")

    def __post_init__(self) -> None:
        check_fields(self, prefix="demo: ")
        if self.inpaint is not None:
            object.__setattr__(self, "inpaint", os.fspath(self.inpaint))
        if self.dynamics is not None:
            object.__setattr__(self, "dynamics", os.fspath(self.dynamics))
            if (self.mu, self.eta) != (1.0, 1.0):
                raise ConfigError("demo: dynamics excludes mu and eta (the file gives them)")
        self.network()  # the link's own checks

    @property
    def n_ticks(self) -> int:
        """Display ticks requested."""
        return max(1, int(round(self.seconds * self.display_hz)))

    def network(self) -> network.NetworkConfig:
        """The emulated link."""
        return network.NetworkConfig(
            delay_ms=float(self.delay_ms), skip=int(self.skip), jitter_ms=float(self.jitter_ms),
            seed=int(self.seed),
            odom_delay_ms=None if self.odom_delay_ms is None else float(self.odom_delay_ms))


@dataclasses.dataclass(frozen=True)
class DisplaySchedule:
    """Which frame the operator holds at each display tick.

    Attributes:
      ticks: (T,) int64 sequence index of each displayed tick (its ground-truth frame).
      shown: (T,) int64 index of the newest received frame at that tick.
      horizon: (T,) float64 seconds from the shown frame's capture to the tick.
      groups: consecutive runs of ticks that show the same frame and start their rollout
        from the same odometry, as (frame, tick positions into ``ticks``) pairs (the
        odometry frame of a group is ``odom[positions[0]]``).
      n_sent: frames that passed the skip filter.
      n_arrived: frames that arrived before the last tick.
      odom: (T,) int64 the frame whose odometry the rollout starts from at each tick
        (``shown`` without an odometry stream).
    """

    ticks: np.ndarray
    shown: np.ndarray
    horizon: np.ndarray
    groups: tuple[tuple[int, np.ndarray], ...]
    n_sent: int
    n_arrived: int
    odom: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.odom is None:
            object.__setattr__(self, "odom", self.shown)

    @property
    def max_group(self) -> int:
        """F: the most ticks any received frame is shown for (the static batch size)."""
        return max(len(g) for _, g in self.groups)


def plan_display(timestamps: np.ndarray, net: network.NetworkConfig,
                 odometry: bool = False) -> DisplaySchedule:
    """Emulates the link over a stream whose frames double as the display ticks.

    Args:
      timestamps: (N,) float64 capture times [s]; tick i is displayed at ``timestamps[i]``.
      net: the link.
      odometry: odometry has its own stream (``net.odom_delay_ms``): each tick's rollout
        starts from the newest odometry that has arrived, or the shown image's own pose if
        that is newer (it travels with the image).

    Returns:
      The schedule of the ticks from the first one that has a frame.

    Raises:
      ValueError: if no frame arrives before the last tick.
    """
    t = np.asarray(timestamps, np.float64)
    arrivals = network.emulate(t, net)
    shown, horizon = network.replay_schedule(arrivals, t, t + _TIE_S)
    ticks = np.flatnonzero(shown >= 0)
    if ticks.size == 0:
        raise ValueError(f"no frame arrives within the {t[-1] - t[0]:.3f} s stream "
                         f"(delay {net.delay_ms} ms)")
    shown, horizon = shown[ticks], np.maximum(horizon[ticks] - _TIE_S, 0.0)
    odom = shown
    if odometry:
        newest = network.latest_odometry(network.odometry_arrivals(t, net), t + _TIE_S)
        odom = np.maximum(newest[ticks], shown)
    change = (shown[1:] != shown[:-1]) | (odom[1:] != odom[:-1])
    starts = np.flatnonzero(np.r_[True, change])
    ends = np.r_[starts[1:], len(shown)]
    groups = tuple((int(shown[s]), np.arange(s, e)) for s, e in zip(starts, ends, strict=True))
    n_arrived = int(np.sum(arrivals.receive_time <= t[-1] + _TIE_S))
    return DisplaySchedule(ticks.astype(np.int64), shown.astype(np.int64), horizon, groups,
                           arrivals.n_sent, n_arrived, odom.astype(np.int64))


def _fit_text(text: str, max_width: int, max_height: int) -> tuple[float, int]:
    """Largest Hershey font scale (<= 0.5) whose rendering fits the box; and its thickness."""
    scale = 0.5
    while scale > 0.2:
        (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        if w <= max_width and h + base <= max_height:
            break
        scale -= 0.05
    return scale, 1


def label_height(width: int) -> int:
    """Height [px] of the label strip above each panel (even, so the video size stays even)."""
    return 16 if width >= 200 else 12


def compose_panels(images: tuple[np.ndarray, ...], labels: tuple[str, ...]) -> np.ndarray:
    """Side-by-side panels with a text label strip above each.

    Args:
      images: equally sized (H, W, 3) uint8 RGB images.
      labels: one label per image.

    Returns:
      (H + strip, n W, 3) uint8 RGB.
    """
    h, w = images[0].shape[:2]
    strip = label_height(w)
    out = np.zeros((h + strip, w * len(images), 3), np.uint8)
    for k, (im, text) in enumerate(zip(images, labels, strict=True)):
        out[strip:, k * w:(k + 1) * w] = im
        scale, thick = _fit_text(text, w - 4, strip)
        (_, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
        y = (strip + th) // 2
        cv2.putText(out, text, (k * w + 2, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255),
                    thick, cv2.LINE_AA)
    return out


def _tmp_path(path: Path) -> Path:
    """A temp name next to ``path`` that keeps its extension (cv2 picks writers by it)."""
    return path.with_name(f".{path.stem}.partial{path.suffix}")


def _to_uint8(x: jax.Array) -> np.ndarray:
    return np.asarray(jnp.round(jnp.clip(x, 0.0, 1.0) * 255.0).astype(jnp.uint8))


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _mean(values: list[float]) -> float | None:
    return _finite_or_none(float(np.mean(values))) if values else None


@jax.jit
def _score(pred: jax.Array, truth: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(F,) PSNR and SSIM of uint8 batches (F, H, W, 3)."""
    x = pred.astype(jnp.float32) / 255.0
    y = truth.astype(jnp.float32) / 255.0
    return metrics.psnr(x, y), metrics.ssim(x, y)


@jax.jit
def _score_ms(pred: jax.Array, truth: jax.Array) -> jax.Array:
    """(F,) 5-scale MS-SSIM of uint8 batches (F, H, W, 3)."""
    return metrics.ms_ssim(pred.astype(jnp.float32) / 255.0, truth.astype(jnp.float32) / 255.0)


def _pad(x: np.ndarray, n: int) -> np.ndarray:
    """Pads the leading axis to n by repeating the last entry."""
    if len(x) == n:
        return x
    return np.concatenate([x, np.repeat(x[-1:], n - len(x), axis=0)], 0)


def run_demo(config: DemoConfig, out_dir: str | os.PathLike, progress: bool = True,
             sequence_dir: str | os.PathLike | None = None,
             log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Runs the demo and writes demo.mp4, demo_grid.png and demo.json into ``out_dir``.

    The outputs are a stream: demo.json is written first with ``"complete": false``, and again
    at the end with ``"complete": true``. If the run is interrupted (Ctrl-C) or fails half way,
    the video is finalised valid up to the last frame written and demo.json keeps
    ``"complete": false`` with the ticks done so far; a killed run leaves it so as well.

    Args:
      config: the settings.
      out_dir: output directory (created).
      progress: show tqdm bars.
      sequence_dir: keep the synthetic sequence there (default: a hidden temporary folder in
        ``out_dir``, removed at the end; a leftover of a killed run is removed by the next).
      log: where to send one-line progress notes (default: nowhere).

    Returns:
      The contents of demo.json.

    Raises:
      JaxcompError: if no frame arrives within the requested time, an output cannot be
        written, or the dynamics file is bad (all checked before any work).
    """
    from tqdm import tqdm

    t_start = time.perf_counter()
    say = log or (lambda _msg: None)
    out = check_output(Path(out_dir), "dir", what="--out")
    if sequence_dir is not None:
        check_output(sequence_dir, "dir", what="the sequence folder")
    dyn = None
    if config.dynamics is not None:
        from jaxcomp.dynamics import load_dynamics

        dyn = load_dynamics(config.dynamics)
    from jaxcomp.fillers import resolve_inpainter

    inpainter = resolve_inpainter(config.inpaint)
    net = config.network()
    rate = float(config.display_hz)
    # Lead frames before the first arrival (delay, plus 4 sigma of jitter), then the ticks.
    lead = int(math.ceil((config.delay_ms + 4.0 * config.jitter_ms) * 1e-3 * rate - 1e-6))
    n_frames = lead + config.n_ticks
    timestamps = np.arange(n_frames, dtype=np.float64) / rate
    try:
        schedule = plan_display(timestamps, net, odometry=config.odom_delay_ms is not None)
    except ValueError as e:
        raise JaxcompError(f"demo: {e}") from None

    out.mkdir(parents=True, exist_ok=True)
    usual_mode(out, directory=True)
    result: dict[str, Any] = {"format": "jaxcomp-demo/1", "complete": False,
                              "settings": _settings(config, inpainter),
                              "provenance": provenance()}
    write_json(out / "demo.json", result)
    scratch = out / ".demo-sequence.tmp"
    shutil.rmtree(scratch, ignore_errors=True)  # a killed run's leftover
    try:
        seq_path = Path(sequence_dir) if sequence_dir is not None else scratch
        scfg = synth.SynthConfig(
            stage=config.stage, width=config.width, height=config.height, n_frames=n_frames,
            rate_hz=rate, mu=config.true_mu, eta=config.true_eta, seed=config.seed,
            name=f"demo-{config.stage}-s{config.seed}")  # fmt: skip
        say(f"rendering the synthetic drive: {n_frames} frames at {rate:g} Hz, "
            f"{config.width}x{config.height}, stage {config.stage}")
        t0 = time.perf_counter()
        synth.generate_sequence(scfg, seq_path, progress=progress, overwrite=True)
        synth_s = time.perf_counter() - t0
        seq = load_sequence(seq_path)
        _replay(config, seq, schedule, out, progress, tqdm, say, result, dyn, inpainter)
        result["complete"] = True
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
        if "timing" in result:
            result["timing"]["synth_s"] = synth_s
            result["timing"]["total_s"] = time.perf_counter() - t_start
        write_json(out / "demo.json", result)
    return result


_OPTIONAL_SETTINGS = {"dynamics": None, "odom_delay_ms": None, "adapt": False,
                      "inpaint": None}


def _settings(config: DemoConfig, inpainter=None) -> dict[str, Any]:
    from jaxcomp.fillers import describe

    # The options of the dynamics issue appear only when used: the default demo's demo.json
    # keeps its layout.
    d = {k: v for k, v in dataclasses.asdict(config).items()
         if k not in _OPTIONAL_SETTINGS or v != _OPTIONAL_SETTINGS[k]}
    return {**d, "depth": "sensor", "hole_fill": describe(config.inpaint, inpainter)}


def _replay(config: DemoConfig, seq: Sequence, schedule: DisplaySchedule, out: Path,
            progress: bool, tqdm, say, result: dict[str, Any], dyn=None,
            inpainter=None) -> dict[str, Any]:
    """Compensates every tick, writes the video and the grid; fills ``result`` (the JSON
    contents), also when interrupted, and returns it."""
    w, h = config.width, config.height
    F = schedule.max_group
    from jaxcomp.fillers import describe, filler_gamma, with_filler

    pcfg = pipeline.PipelineConfig(height=h, width=w)
    used = None
    # gamma: an explicit one, else the inpainter's, else the dynamics file's, else the default.
    gamma, gamma_from = filler_gamma(config.gamma, inpainter)
    if dyn is not None:
        from jaxcomp.dynamics import params_for

        params, used = params_for(dyn, seq.meta, gamma=gamma, gamma_from=gamma_from)
        used = {"file": dyn.path, **used}
        say(f"dynamics {dyn.path}: group {used['group']}, mu {used['mu']:.4g}, eta "
            f"{used['eta']:.4g}, gamma {used['gamma']:.3g} ({used['gamma_from']})")
    else:
        gamma = pipeline.DEFAULT_GAMMA if gamma is None else gamma
        params = pipeline.default_params(gamma, mu=config.mu, eta=config.eta)
    pcfg, params = with_filler(pcfg, params, inpainter, size=(w, h), warn=say)
    fill = describe(config.inpaint, inpainter)
    say(f"hole filler: {fill['source']}" + (f" ({fill['model']} network)" if inpainter else ""))
    K = jnp.asarray(seq.meta.K, jnp.float32)
    commands = seq.commands()
    ts = seq.timestamps
    window = pipeline.command_window_size(commands[0], [
        (ts[schedule.odom[pos[0]]], ts[schedule.ticks[pos[-1]]]) for _, pos in schedule.groups])
    use_ms = min(w, h) >= MS_SSIM_MIN_SIDE
    n_ticks = len(schedule.ticks)
    grid_at = set(np.unique(np.linspace(0, n_ticks - 1, min(config.grid_ticks, n_ticks))
                            .round().astype(int)).tolist())

    def group_args(frame: int, pos: np.ndarray, params):
        odom = int(schedule.odom[pos[0]])
        # The horizon is shortened by the tie tolerance; odometry that arrived exactly at the
        # tick must still lie at or before it.
        rel = np.maximum(_pad(schedule.horizon[pos], F), ts[odom] - ts[frame])
        tau_last = float(ts[schedule.ticks[pos[-1]]])
        plan = pipeline.plan_from_sequence(seq, frame, rel, t_known=tau_last, window=window,
                                           commands=commands, odom_frame=odom)
        rgb = seq.rgb(frame)
        depth = seq.depth(frame)
        if depth is None:
            raise JaxcompError(f"{seq.path}: frame {frame} has no depth")
        T = jnp.asarray(seq.poses[frame], jnp.float32)
        return rgb, (params, jnp.asarray(rgb), jnp.asarray(depth), K, T, plan)

    frame0, pos0 = schedule.groups[0]
    _, args0 = group_args(frame0, pos0, params)
    say(f"compiling the compensation graph ({F} future frames per call, {w}x{h})")
    t0 = time.perf_counter()
    compiled = pipeline.compensate.lower(args0[0], pcfg, *args0[1:]).compile()
    compile_s = time.perf_counter() - t0
    start = (used["mu"], used["eta"]) if used is not None else (config.mu, config.eta)
    online = (_Online(config, seq, schedule, params, start, commands, say) if config.adapt
              else None)

    video_path = out / "demo.mp4"
    video_tmp = _tmp_path(video_path)
    strip = label_height(w)
    size = (3 * w, h + strip)
    writer = cv2.VideoWriter(str(video_tmp), cv2.VideoWriter_fourcc(*"mp4v"),
                             float(config.display_hz), size)
    if not writer.isOpened():
        raise JaxcompError(f"{video_tmp}: cannot open an mp4v video writer")
    call_ms: list[float] = []
    per_tick: list[dict[str, Any]] = []
    scores: dict[str, dict[str, list[float]]] = {
        k: {"psnr": [], "ssim": [], "ms_ssim": []} for k in ("received", "compensated")}
    grid_rows: list[np.ndarray] = []
    horizon_ms = schedule.horizon * 1e3

    def summary() -> dict[str, Any]:
        # The first call is excluded from the steady-state time: it pays for buffer allocation.
        steady = call_ms[1:] if len(call_ms) > 1 else call_ms
        call_median = float(np.median(steady)) if steady else None
        stream = {
            "frames_rendered": len(seq), "frames_sent": schedule.n_sent,
            "frames_arrived": schedule.n_arrived, "ticks": n_ticks,
            "ticks_done": len(per_tick),
            "first_tick_time_s": float(seq.timestamps[schedule.ticks[0]]),
            "received_frames_shown": len({f for f, _ in schedule.groups}),
            "future_frames_per_call": F,
            "horizon_ms": {"min": float(horizon_ms.min()),
                           "mean": float(horizon_ms.mean()),
                           "max": float(horizon_ms.max())},
        }
        if config.odom_delay_ms is not None:
            lead = (ts[schedule.odom] - ts[schedule.shown]) * 1e3
            stream["odometry"] = {
                "delay_ms": float(config.odom_delay_ms),
                "lead_ms": {"min": float(lead.min()), "mean": float(lead.mean()),
                            "max": float(lead.max())},
                "note": "odometry ahead of the shown image: the rollout starts from it"}
        files = {"video": "demo.mp4", "grid": "demo_grid.png", "json": "demo.json"}
        extra: dict[str, Any] = {}
        if used is not None:
            extra["dynamics"] = used
        if online is not None:
            files["adapt_plot"] = "adapt.png"
            extra["adapt"] = online.summary(per_tick)
        return {
            "stream": stream,
            "metrics": {name: {key: _mean(v) for key, v in d.items()}
                        for name, d in scores.items()},
            "metrics_note": (
                "means over ticks of the displayed uint8 frames against the ground-truth frame "
                "of each tick; " + ("MS-SSIM is 5-scale" if use_ms else
                                    f"MS-SSIM is null: it needs a short side >= "
                                    f"{MS_SSIM_MIN_SIDE} px")),
            "timing": {
                "compile_s": compile_s, "calls": len(call_ms), "call_ms_median": call_median,
                "frame_ms": None if call_median is None else call_median / F,
                "frame_ms_note": f"median compensate call / {F} future frames (padded batch)",
            },
            **extra,
            "files": files,
            "per_tick": per_tick,
        }  # fmt: skip

    try:
        bar = tqdm(total=n_ticks, desc="demo", unit="tick", disable=not progress)
        for frame, pos in schedule.groups:
            if online is not None:
                params = online.arrive(frame)
            rgb, args = group_args(frame, pos, params)
            t0 = time.perf_counter()
            res = compiled(*args)
            images = jax.block_until_ready(res.images)
            call_ms.append((time.perf_counter() - t0) * 1e3)
            pred = _to_uint8(images)
            truth = np.stack([seq.rgb(int(i)) for i in schedule.ticks[pos]])
            truth_p = _pad(truth, F)
            recv_p = np.broadcast_to(rgb, truth_p.shape)
            named = {"received": recv_p, "compensated": pred}
            got = {}
            for name, x in named.items():
                p, s = _score(jnp.asarray(x), jnp.asarray(truth_p))
                m = _score_ms(jnp.asarray(x), jnp.asarray(truth_p)) if use_ms else None
                got[name] = (np.asarray(p), np.asarray(s), None if m is None else np.asarray(m))
            for k, p_ in enumerate(pos):
                tick = int(schedule.ticks[p_])
                row: dict[str, Any] = {"tick": int(p_), "frame_shown": frame,
                                       "time_s": float(seq.timestamps[tick]),
                                       "horizon_ms": float(schedule.horizon[p_] * 1e3)}
                if config.odom_delay_ms is not None:
                    row["odom_frame"] = int(schedule.odom[p_])
                if online is not None:
                    row["mu"], row["eta"] = online.gains
                panel = compose_panels(
                    (rgb, pred[k], truth[k]),
                    (f"{PANEL_LABELS[0]} {row['horizon_ms']:.0f} ms", PANEL_LABELS[1],
                     PANEL_LABELS[2]))
                writer.write(cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))
                if int(p_) in grid_at:
                    grid_rows.append(panel)
                # Recorded once the tick is in the video, so that an interrupted run's
                # demo.json describes exactly the frames the video holds.
                for name, (p, s, m) in got.items():
                    vals = {"psnr": float(p[k]), "ssim": float(s[k]),
                            "ms_ssim": None if m is None else float(m[k])}
                    for key, v in vals.items():
                        if v is not None:
                            scores[name][key].append(v)
                        row[f"{key}_{name}"] = None if v is None else _finite_or_none(v)
                per_tick.append(row)
            bar.update(len(pos))
        bar.close()
    except BaseException:
        # A stream: the video stays valid up to the last frame, demo.json says incomplete.
        _finish_files(writer, video_tmp, video_path, grid_rows, out)
        result.update(summary())
        if online is not None:
            online.plot(out / "adapt.png", per_tick)
        raise
    _finish_files(writer, video_tmp, video_path, grid_rows, out)
    result.update(summary())
    if online is not None:
        online.plot(out / "adapt.png", per_tick)
    return result


class _Online:
    """The demo's online adapter: one :func:`jaxcomp.adapt.adapt_step` per arriving frame."""

    def __init__(self, config: DemoConfig, seq: Sequence, schedule: DisplaySchedule,
                 params: dict, start: tuple[float, float], commands, say) -> None:
        self.seq, self.commands, self.params = seq, commands, params
        mu, eta = self.start = (float(start[0]), float(start[1]))
        self.truth = (float(config.true_mu), float(config.true_eta))
        self.cfg = adapt.AdaptConfig(height=config.height, width=config.width,
                                     gamma=float(pipeline.gamma_of(params)))
        self.state = adapt.init_state(self.cfg, mu, eta)
        frames = list(dict.fromkeys(f for f, _ in schedule.groups))
        ts = seq.timestamps
        pairs = list(zip(frames[:-1], frames[1:], strict=True))
        self.window = pipeline.command_window_size(commands[0],
                                                   [(ts[i], ts[j]) for i, j in pairs])
        self.updates: list[dict[str, Any]] = []
        self.last: int | None = None
        self.ms: list[float] = []
        self.compiled = None
        self.compile_s = 0.0
        if pairs:
            obs, inp = adapt.inputs_from_sequence(seq, *pairs[0], self.window, commands)
            say(f"compiling the online adapter ({self.cfg.size[1]}x{self.cfg.size[0]}, "
                f"{self.cfg.steps} step(s) per frame)")
            t0 = time.perf_counter()
            self.compiled = adapt.adapt_step.lower(self.cfg, self.state, obs, inp).compile()
            self.compile_s = time.perf_counter() - t0

    @property
    def gains(self) -> tuple[float, float]:
        return adapt.gains(self.state)

    def arrive(self, frame: int) -> dict:
        """Updates the gains with ``frame`` (if it is new), predicted from the frame before;
        returns the pipeline params to show it with."""
        if frame != self.last and self.last is not None and self.compiled is not None:
            obs, inp = adapt.inputs_from_sequence(self.seq, self.last, frame, self.window,
                                                  self.commands)
            t0 = time.perf_counter()
            self.state = self.compiled(self.state, obs, inp)
            jax.block_until_ready(self.state.params)
            ms = (time.perf_counter() - t0) * 1e3
            self.ms.append(ms)
            mu, eta = self.gains
            ts = self.seq.timestamps
            self.updates.append({"frame": int(frame), "source": int(self.last),
                                 "drive_s": float(ts[frame] - ts[0]), "mu": mu, "eta": eta,
                                 "loss": _finite_or_none(float(self.state.loss)),
                                 "verdict": adapt.VERDICTS[int(self.state.verdict)],
                                 "ms": ms})
        if frame != self.last:
            self.last = frame
        return {**self.params, "dynamics": self.state.params}

    def summary(self, per_tick: list[dict[str, Any]]) -> dict[str, Any]:
        mus = np.array([r["mu"] for r in per_tick])
        etas = np.array([r["eta"] for r in per_tick])
        k = adapt.converged_at(mus, etas, *self.truth) if per_tick else None
        steady = self.ms[1:] if len(self.ms) > 1 else self.ms
        return {
            "config": dataclasses.asdict(self.cfg),
            "start": {"mu": self.start[0], "eta": self.start[1]},
            "truth": {"mu": self.truth[0], "eta": self.truth[1]},
            "final": {"mu": float(mus[-1]), "eta": float(etas[-1])} if per_tick else None,
            "converged_time_s": None if k is None else per_tick[k]["time_s"],
            "converged_note": "display time of the first tick from which mu and eta both stay "
                              "within 5% of the world's truth to the end (null: not at the end)",
            "updates": len(self.updates),
            "rejected": sum(u["verdict"] != "accepted" for u in self.updates),
            "compile_s": self.compile_s,
            "update_ms_median": float(np.median(steady)) if steady else None,
            "update_ms_p95": float(np.percentile(steady, 95)) if steady else None,
            "per_update": self.updates,
        }

    def plot(self, path: Path, per_tick: list[dict[str, Any]]) -> None:
        if not per_tick:
            return
        adapt.plot_gains(path, [{"t": [r["time_s"] for r in per_tick],
                                 "mu": [r["mu"] for r in per_tick],
                                 "eta": [r["eta"] for r in per_tick], "label": "adapted"}],
                         self.truth, title="jaxcomp demo --adapt: mu, eta per display tick")


def _finish_files(writer, video_tmp: Path, video_path: Path, grid_rows: list[np.ndarray],
                  out: Path) -> None:
    """Closes the video (renamed into place if it holds a frame) and writes the grid."""
    writer.release()
    if video_tmp.exists() and video_tmp.stat().st_size > 0:
        usual_mode(video_tmp)
        os.replace(video_tmp, video_path)
    else:
        video_tmp.unlink(missing_ok=True)
    if grid_rows:
        ok, buf = cv2.imencode(".png", cv2.cvtColor(np.concatenate(grid_rows, 0),
                                                    cv2.COLOR_RGB2BGR))
        if not ok:
            raise JaxcompError(f"{out / 'demo_grid.png'}: cannot encode the grid image")
        atomic_write_bytes(out / "demo_grid.png", buf.tobytes())


def summary_table(result: dict[str, Any]) -> str:
    """A short human-readable summary of :func:`run_demo`'s result."""
    s, st, m, t = result["settings"], result["stream"], result["metrics"], result["timing"]

    def fmt(v, spec):
        return "n/a" if v is None else format(v, spec)

    lines = [
        f"jaxcomp demo: stage {s['stage']}, {s['width']}x{s['height']}, delay {s['delay_ms']:g} ms,"
        f" skip {s['skip']}, seed {s['seed']}, {st['ticks']} ticks at {s['display_hz']:g} Hz",
        f"  horizon {st['horizon_ms']['min']:.0f}-{st['horizon_ms']['max']:.0f} ms "
        f"(mean {st['horizon_ms']['mean']:.0f}); {st['received_frames_shown']} received frames",
        f"  {'':24s} {'PSNR dB':>8s} {'SSIM':>7s} {'MS-SSIM':>8s}",
    ]
    rows = (("received", "last received frame"), ("compensated", "jaxcomp compensated"))
    for name, label in rows:
        r = m[name]
        lines.append(f"  {label:24s} {fmt(r['psnr'], '8.2f')} {fmt(r['ssim'], '7.4f')} "
                     f"{fmt(r['ms_ssim'], '8.4f'):>8s}")
    lines.append(
        f"  compile {t['compile_s']:.1f} s; compensate {t['call_ms_median']:.0f} ms per call "
        f"of {st['future_frames_per_call']} frames ({t['frame_ms']:.1f} ms/frame); "
        f"synth {t.get('synth_s', math.nan):.1f} s; total {t.get('total_s', math.nan):.1f} s")
    if "dynamics" in result:
        d = result["dynamics"]
        lines.append(f"  dynamics {d['file']}: group {d['group']}: mu {d['mu']:.4g}, eta "
                     f"{d['eta']:.4g}, gamma {d['gamma']:.3g} (gamma {d['gamma_from']})")
    if "odometry" in st:
        o = st["odometry"]
        lines.append(f"  odometry stream {o['delay_ms']:g} ms: rollout starts "
                     f"{o['lead_ms']['min']:.0f}-{o['lead_ms']['max']:.0f} ms after the shown "
                     f"image (mean {o['lead_ms']['mean']:.0f})")
    if "adapt" in result:
        a = result["adapt"]
        fin, tr = a["final"] or {"mu": math.nan, "eta": math.nan}, a["truth"]
        conv = ("not within 5% of the truth at the end" if a["converged_time_s"] is None else
                f"within 5% of the truth from t = {a['converged_time_s']:.2f} s on")
        lines.append(
            f"  adapt: mu {a['start']['mu']:.3f} -> {fin['mu']:.3f}, eta {a['start']['eta']:.3f}"
            f" -> {fin['eta']:.3f} (truth {tr['mu']:g}, {tr['eta']:g}); {conv}; "
            f"{a['updates']} updates ({a['rejected']} rejected), "
            f"{fmt(a['update_ms_median'], '.1f')} ms median per update")
    return "\n".join(lines)

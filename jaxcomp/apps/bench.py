"""``jaxcomp bench``: the jit inference benchmark of the whole compensation graph and its stages.

For each image size it renders one middle-stage synthetic frame
(:func:`jaxcomp.data.synth.synth_frame`: the exact ray-cast depth with the sky and everything
past 20 m unknown, plus :data:`DROPOUTS` rectangular sensor drop-outs), and a target
pose a little ahead (by default 0.3 m forward and 5 degrees of yaw to the left, so that holes
appear; with ``frames`` F > 1, the k-th of the F future poses is (k + 1) / F of that motion).
Then it compiles, each under its own ``jax.jit`` and ahead of time
(``jit(f).lower(...).compile()``, timed):

* ``compensate``: :func:`jaxcomp.pipeline.compensate` from the uint8 RGB (and the sensor depth)
  to the final frames, the whole graph;
* its stages, through the pipeline's own public functions with the inputs ``compensate``
  gives them: ``depth_net`` (:func:`~jaxcomp.pipeline.source_depth` with the network) or
  ``depth_fill`` (the same with sensor depth: the :class:`~jaxcomp.fill.DepthFill` policy),
  with its part ``sky_fill`` (:func:`jaxcomp.fill.connected_to_top`, the sky's connectivity
  fill, alone), ``render`` (:func:`~jaxcomp.pipeline.render_frames`: unprojection and the
  rasterizer) and ``inpaint`` (:func:`~jaxcomp.pipeline.fill_holes` with the chosen filler);
* the live runtime's two jits (table rows ``rt receiver`` and ``rt display``):
  :func:`~jaxcomp.pipeline.prepare_frame`, once per arriving frame, and
  :func:`~jaxcomp.pipeline.display_frame`, once per display tick. ``rt display`` is the
  display loop's floor: the learned filler's encoding of the source frame runs in the
  receiver's stage, so the display costs less than ``render`` plus ``inpaint``;
* with ``ground`` (the default), the ground memory of ``attitude="ground"`` (issue 22; block
  ``ground`` of each size): ``ground_update`` (:func:`~jaxcomp.pipeline.fuse_ground`, the
  memory update each received frame costs, on the frame's sensor depth; with network depth
  the same update runs inside the receiver stage on the network's), and the display stage
  rolled out from a :class:`~jaxcomp.pipeline.KinematicPlan` (commands, the runtime's
  target) with ``attitude="hold"`` (``display_hold``) and with ``"ground"``, the robot placed
  on that memory (``display_ground``), whose ratio is judged in the same run. The memory is
  the graph's default (4 m at 4 cm) and the robot TerraSentia's (the synthetic world's
  wheelbase and track); the costs do not depend on what the memory holds (fixed shapes).

It times every function ``repeats`` times after one warm-up call, interleaved round by round so
that all of them see the same background load on a shared machine (a ratio of two of them, as
``compensate / render``, is judged within one run), and reports the median, 95th percentile and
minimum in ms, the output frames per second, each stage's share of ``compensate`` and the ratio
of ``compensate`` to the rasterizer alone (the runtime issue's target: within 1.25x at 1280x720
with sensor depth and one future frame). The ground memory's targets (issue 22): its update
within :data:`TARGET_GROUND_UPDATE_MS` (5 ms) per received frame at 320x180, and the display
with ``attitude="ground"`` within :data:`TARGET_GROUND_DISPLAY_RATIO` (1.10x) of ``"hold"``.

``depth="net"`` builds Depth Anything V2 ViT-S with random weights (its speed does not depend on
them; the results say so); a checkpoint path loads those weights. DAv2 resizes every input to
its short side (``depth_short_side``, 518 by default), so every image size costs the network
about the same unless that is set.

Example::

    from jaxcomp.apps.bench import BenchConfig, format_table, run_bench
    result = run_bench(BenchConfig(sizes=((1280, 720),), repeats=10))
    print(format_table(result))
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from jaxcomp import domains, interrupts
from jaxcomp._io import repo_relative
from jaxcomp.domains import check_fields, setting
from jaxcomp.errors import ConfigError, JaxcompError
from jaxcomp.graph import GraphSpec
from jaxcomp.graph import build as build_graph
from jaxcomp.graph import load as load_graph_files

__all__ = ["BenchConfig", "DEFAULT_SIZES", "MIN_SIDE", "TARGET_RATIO", "TARGET_RATIO_NET",
           "TARGET_GROUND_UPDATE_MS", "TARGET_GROUND_DISPLAY_RATIO", "run_bench",
           "format_table", "ahead_poses"]

# 320x180, 640x360, the bags' 832x468 and 720p (width, height).
DEFAULT_SIZES = ((320, 180), (640, 360), (832, 468), (1280, 720))
# The runtime issue's target: compensate within 1.25x of the rasterizer alone at 1280x720,
# sensor depth, one future frame; with a learned filler (issue 23), within 1.5x.
TARGET_RATIO = 1.25
TARGET_RATIO_NET = 1.5
TARGET_SIZE = (1280, 720)
# Issue 22's: the ground memory's update per received frame at 320x180 [ms], and the display
# stage with attitude="ground" over the same with "hold" (at every size).
TARGET_GROUND_UPDATE_MS = 5.0
TARGET_GROUND_SIZE = (320, 180)
TARGET_GROUND_DISPLAY_RATIO = 1.10
DAV2_SHORT_SIDE = 518  # "net"'s input short side (jaxcomp.graph.DEPTH_NET_SHORT_SIDE)
# Sensor drop-outs added to the ray-cast depth: this many rectangles of 1/40 of each side
# (jaxcomp.data.synth.synth_frame), so that the fill policy meets interior holes beside the sky.
DROPOUTS = 40
MIN_SIDE = 8  # px, the smallest image side benchmarked
MAX_SIDE = domains.MAX_SIDE  # px, the largest (8192)
MAX_BENCH_FRAMES = 64  # future frames per compensate call
# Peak memory of one size's benchmark per pixel and per (future frame + 1): the frames, the
# point cloud, the rasterizer's buffers and the stages' outputs (measured: about 400 B a pixel
# at F = 1 with sensor depth), for the check before the frame is made.
BENCH_PIXEL_BYTES = 256


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """What ``jaxcomp bench`` measures.

    Attributes:
      sizes: (width, height) image sizes [px], each side >= MIN_SIDE (8).
      graph: the graph timed (:class:`jaxcomp.graph.GraphSpec`): its depth ("sensor", the
        synthetic sensor depth filled by the default DepthFill policy, "net", DAv2-S with
        random weights, or a depth checkpoint directory; ``depth_short_side`` the network's
        input short side) and hole filler (None or "none" push-pull, the default;
        "shipped" the package's network; or an inpaint checkpoint directory), rendered at the
        gamma :func:`jaxcomp.graph.build` picks (the filler's).
      frames: future frames per ``compensate`` call, F >= 1.
      repeats: timed calls of each function, after one warm-up, >= 1.
      device: "cpu" or "gpu" (refused when jax sees no GPU).
      forward_m: forward motion of the last future pose [m].
      yaw_deg: yaw to the left of the last future pose [deg].
      seed: seed of the synthetic world and the drop-outs.
      ground: also time the ground memory (``attitude="ground"``: its update, and the
        display with it against ``"hold"``); False: not (three compilations fewer a size).
    """

    sizes: tuple[tuple[int, int], ...] = DEFAULT_SIZES
    graph: GraphSpec = GraphSpec()
    frames: int = setting(1, ge=1, le=MAX_BENCH_FRAMES)
    repeats: int = setting(10, ge=1, le=100_000)
    device: str = setting("cpu", choices=("cpu", "gpu"))
    forward_m: float = setting(0.3)
    yaw_deg: float = setting(5.0)
    seed: int = setting(0, ge=0)
    ground: bool = True

    def __post_init__(self):
        check_fields(self)
        sizes = tuple(tuple(s) for s in self.sizes)
        if not sizes:
            raise ConfigError("sizes must list at least one WxH")
        for s in sizes:
            if len(s) != 2 or any(isinstance(v, bool) or not isinstance(v, int | np.integer)
                                  for v in s) or min(s) < MIN_SIDE or max(s) > MAX_SIDE:
                raise ConfigError(f"sizes: each size must be two integers in [{MIN_SIDE}, "
                                  f"{MAX_SIDE}] (WxH), got {'x'.join(map(str, s))}")
        object.__setattr__(self, "sizes", tuple((int(w), int(h)) for w, h in sizes))
        if not self.graph.depth:
            raise ConfigError("depth must be sensor, net or a checkpoint path, got ''")
        if self.graph.inpaint == "":
            raise ConfigError("inpaint must be none or a checkpoint path, got ''")


# ------------------------------------------------------------------------------ the inputs
def ahead_poses(T_world_src: np.ndarray, frames: int, forward_m: float,
                yaw_deg: float) -> np.ndarray:
    """(F, 4, 4) float64 future camera poses: the k-th at (k + 1) / F of ``forward_m`` ahead
    (optical z) and ``yaw_deg`` to the left (about the camera's y axis, which points down)."""
    out = []
    for k in range(frames):
        f = (k + 1) / frames
        a = -math.radians(yaw_deg) * f  # a left turn is negative about y-down
        T = np.eye(4)
        T[:3, :3] = [[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0],
                     [-math.sin(a), 0.0, math.cos(a)]]
        T[2, 3] = forward_m * f
        out.append(np.asarray(T_world_src, np.float64) @ T)
    return np.stack(out)


# ------------------------------------------------------------------- models, filler, device
def _device(name: str):
    """The jax device to run on; a JaxcompError (one line) when ``gpu`` has none."""
    # local: start-up time (`jaxcomp bench --help` imports this module)
    import jax

    if name == "cpu":
        return jax.devices("cpu")[0]
    try:
        devices = jax.devices("gpu")
    except RuntimeError:
        devices = []
    if not devices:
        seen = ", ".join(sorted({d.platform for d in jax.devices()}))
        raise JaxcompError(f"--device gpu: jax sees no GPU (only {seen}); install the jax CUDA "
                           "wheel on a machine with one, or use --device cpu")
    return devices[0]


def _depth_info(spec, loaded) -> dict:
    """The JSON's description of the depth source."""
    if loaded.depth_config is None:
        return {"source": "sensor", "fill": "DepthFill() defaults"}
    # local: start-up time (`jaxcomp bench --help` imports this module)
    from jaxcomp.models.vit import describe_attention

    info = {"source": "network", "input_short_side": loaded.depth_config.input_size,
            "attention": describe_attention(loaded.depth_config)}
    if spec.depth == "net":
        return {**info, "model": "Depth Anything V2 ViT-S (metric head)",
                "weights": "random (seed 0): the timing does not depend on them"}
    return {**info, "checkpoint": repo_relative(spec.depth), "weights": "the checkpoint's"}


def _filler_info(graph) -> dict:
    """The JSON's description of the filler and the gamma it renders at."""
    prov = graph.provenance
    return {**prov["hole_fill"], "render_gamma": {"value": prov["gamma"],
                                                  "from": prov["gamma_from"]}}


# --------------------------------------------------------------------------------- timing
def _compile(fn: Callable, args: tuple) -> tuple[Callable, float]:
    """(compiled executable, seconds to lower and compile ``jax.jit(fn)`` for ``args``)."""
    # local: start-up time (`jaxcomp bench --help` imports this module)
    import jax

    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def _summary(times_s: list[float]) -> dict:
    ts = np.asarray(times_s) * 1e3
    return {"median_ms": float(np.median(ts)), "p95_ms": float(np.percentile(ts, 95)),
            "min_ms": float(ts.min()), "times_ms": [float(t) for t in ts]}


def _time_interleaved(calls: dict[str, tuple[Callable, tuple]], repeats: int) -> dict:
    """Seconds of each call, ``repeats`` rounds after one warm-up round; in each round every
    function runs once, so that all see the same background load."""
    # local: start-up time (`jaxcomp bench --help` imports this module)
    import jax

    for fn, args in calls.values():
        jax.block_until_ready(fn(*args))
    times: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(repeats):
        interrupts.checkpoint("work")  # a round
        for name, (fn, args) in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[name].append(time.perf_counter() - t0)
    return times


STAGE_WHAT = {
    "depth_net": "source_depth: the depth network (resize, ViT, DPT head, resize back, clip)",
    "depth_fill": "source_depth: the sensor depth's fill policy (sky connectivity, push-pull)",
    "sky_fill": "fill.connected_to_top: the sky's connectivity fill (part of depth_fill)",
    "render": "render_frames: unprojection, sphere radii and the rasterizer (vmapped over F)",
    "inpaint": "fill_holes: the hole filler",
}
# The live runtime's split of compensate into two jits (jaxcomp.runtime): the receiver's, once
# per arriving frame, and the display's, once per display tick.
RUNTIME_WHAT = {
    "receiver": "prepare_frame: depth, its fill, the point cloud and the learned filler's "
                "frame encoding (once per arriving frame)",
    "display": "display_frame: rollout, render and hole filler (once per display tick)",
}
# The ground memory's functions (attitude="ground"), timed in the same interleaved rounds.
GROUND_WHAT = {
    "ground_update": "fuse_ground: the ground memory's update by one received frame",
    "display_hold": "display_frame from a KinematicPlan (commands), attitude hold",
    "display_ground": "display_frame from the same plan, attitude ground: the robot placed on "
                      "the memory",
}


def _bench_size(config: BenchConfig, pconfig, params, device, width: int, height: int,
                say: Callable[[str], None]) -> dict:
    """One size's row: compile times, compensate's timing and the stage split of the graph
    ``pconfig`` (built for this size: :func:`jaxcomp.graph.build`)."""
    # local: start-up time (`jaxcomp bench --help` imports this module)
    import jax
    import jax.numpy as jnp

    from jaxcomp import fill, pipeline
    from jaxcomp.data.synth import SynthConfig, synth_frame

    frame = synth_frame(SynthConfig(stage="middle", width=width, height=height, n_frames=1,
                                    seed=config.seed), dropouts=DROPOUTS)
    rgb, depth, K, T_src = frame.rgb, frame.depth, frame.K, frame.T_world_camera
    poses = ahead_poses(T_src, config.frames, config.forward_m, config.yaw_deg)
    sensor = pconfig.depth_model is None
    put = lambda x: jax.device_put(x, device)  # noqa: E731
    params = put(params)
    f32 = jnp.float32
    rgb_u8 = put(jnp.asarray(rgb))
    rgb_f = put(jnp.asarray(rgb, f32) / 255.0)
    depth_j = put(jnp.asarray(depth, f32)) if sensor else None
    K_j, T_j = put(jnp.asarray(K, f32)), put(jnp.asarray(T_src, f32))
    target = pipeline.PoseTarget(put(jnp.asarray(poses, f32)))
    # compensate renders with depth only for a filler that reads it (see pipeline._compensate).
    with_depth = pconfig.hole_fill == "net" and pconfig.inpaint_model.depth_input
    policy = pconfig.depth_fill

    def comp(p, rgb, d, K, T, target):
        return pipeline.compensate(p, pconfig, rgb, d, K, T, target)

    def src(p, rgb, d, K, T):
        return pipeline.source_depth(p, pconfig, rgb, d, K, T)

    def sky(d):  # the unknown pixels as fill.fill_depth finds them
        known = jnp.isfinite(d) & (d >= policy.min_depth) & (d <= policy.max_depth)
        return fill.connected_to_top(~known)

    def rend(p, rgb, d, keep, K, T, poses):
        return pipeline.render_frames(p, pconfig, rgb, d, keep, K, T, poses, with_depth)

    def inp(p, images, holes, rgb, rdepth):
        return pipeline.fill_holes(pconfig, images, holes, p, rgb, rdepth)

    def prep(p, rgb, d, K, T):
        return pipeline.prepare_frame(p, pconfig, rgb, d, K, T)

    def disp(p, cloud, target):
        return pipeline.display_frame(p, pconfig, cloud, target)

    compile_s: dict[str, float] = {}
    ground_compile_s: dict[str, float] = {}
    calls: dict[str, tuple[Callable, tuple]] = {}

    def add(name: str, fn: Callable, args: tuple, into: dict = compile_s):
        say(f"{width}x{height}: compiling {name}")
        interrupts.point("compile")
        compiled, seconds = _compile(fn, args)
        interrupts.checkpoint("work")
        into[name] = seconds
        calls[name] = (compiled, args)
        return compiled(*args)

    result = add("compensate", comp, (params, rgb_u8, depth_j, K_j, T_j, target))
    d_src, keep = add("depth_fill" if sensor else "depth_net", src,
                      (params, rgb_f, depth_j, K_j, T_j))
    if sensor:
        add("sky_fill", sky, (depth_j,))
    out = add("render", rend, (params, rgb_f, d_src, keep, K_j, T_j, target.T_world_camera))
    add("inpaint", inp, (params, out.image, out.holes, rgb_f, out.depth))
    cloud = add("receiver", prep, (params, rgb_u8, depth_j, K_j, T_j))
    add("display", disp, (params, cloud, target))
    memory_info = None
    if config.ground:
        memory_info = _add_ground(config, pconfig, params, cloud, frame, put,
                                  lambda n, f, a: add(n, f, a, ground_compile_s))
    say(f"{width}x{height}: timing {len(calls)} functions x {config.repeats}")
    times = _time_interleaved(calls, config.repeats)
    ground_row = None
    if config.ground:
        ground_row = _ground_row(times, ground_compile_s, memory_info, width, height)
    runtime = []
    for name in RUNTIME_WHAT:
        row = {"name": name, "what": RUNTIME_WHAT[name], **_summary(times.pop(name))}
        runtime.append(row)

    comp_t = _summary(times.pop("compensate"))
    med_s = comp_t["median_ms"] / 1e3
    comp_t.update(calls_per_s=1.0 / med_s, fps=config.frames / med_s,
                  ms_per_frame=comp_t["median_ms"] / config.frames)
    stages = []
    for name, ts in times.items():
        row = {"name": name, "what": STAGE_WHAT[name],
               "part_of": "depth_fill" if name == "sky_fill" else None, **_summary(ts)}
        row["share_of_compensate"] = row["median_ms"] / comp_t["median_ms"]
        stages.append(row)
    for row in runtime:
        row["share_of_compensate"] = row["median_ms"] / comp_t["median_ms"]
    top = [s for s in stages if s["part_of"] is None]
    stages_sum = sum(s["median_ms"] for s in top)
    render_ms = next(s["median_ms"] for s in stages if s["name"] == "render")
    return {
        "width": width, "height": height, "frames": config.frames,
        "inpaint_scale": pconfig.inpaint_scale if pconfig.hole_fill == "net" else None,
        "points": int(np.sum(np.asarray(keep) & (np.asarray(d_src) > 0))),
        "unknown_depth_fraction": None if not sensor else float(np.mean(depth <= 0)),
        "hole_fraction": float(np.asarray(result.holes).mean()),
        "overflow": [int(v) for v in np.asarray(out.overflow)],
        "compile_s": compile_s,
        "compensate": comp_t,
        "stages": stages,
        "runtime_stages": runtime,
        "stages_sum_ms": stages_sum,
        "other_ms": comp_t["median_ms"] - stages_sum,
        "compensate_over_render": comp_t["median_ms"] / render_ms,
        "ground": ground_row,
    }


def _add_ground(config: BenchConfig, pconfig, params, cloud, frame, put,
                add: Callable[[str, Callable, tuple], Any]) -> dict:
    """Compiles the ground memory's functions (:data:`GROUND_WHAT`) into the timed calls;
    returns the memory's settings."""
    # local: start-up time (`jaxcomp bench --help` imports this module)
    import jax.numpy as jnp

    from jaxcomp import camera, ground, pipeline
    from jaxcomp.data.synth import SynthConfig, synth_T_base_camera

    world = SynthConfig()
    hold = dataclasses.replace(pconfig, attitude="hold")
    placed = dataclasses.replace(pconfig, attitude="ground",
                                 ground=pconfig.ground or ground.GroundConfig())
    f32 = np.float32
    T_bc = synth_T_base_camera(world.camera_height, world.camera_forward,
                               world.camera_pitch_deg)
    T_src = np.asarray(frame.T_world_camera, np.float64)
    state0 = np.asarray(camera.planar_from_pose(
        jnp.asarray(T_src @ np.linalg.inv(T_bc), jnp.float32)), f32)
    # The commands that reach bench's pose ahead at the last display time, held constant.
    horizon = 0.3  # s
    v, omega = config.forward_m / horizon, math.radians(config.yaw_deg) / horizon
    times, values = pipeline.command_window(np.array([0.0]), np.array([[v, omega]]), 0.0,
                                            horizon, 16)
    display_times = horizon * np.arange(1, config.frames + 1) / config.frames
    plan = put(pipeline.KinematicPlan(
        state0=state0, command_times=times.astype(f32), commands=values.astype(f32),
        display_times=display_times.astype(f32), T_base_camera=T_bc.astype(f32),
        rates0=np.zeros(3, f32)))
    depth = put(jnp.asarray(frame.depth, jnp.float32))
    K = put(jnp.asarray(frame.K, jnp.float32))
    T = put(jnp.asarray(T_src, jnp.float32))
    t = put(jnp.asarray(0.1, jnp.float32))
    empty = put(pipeline.init_ground(placed, T_src))

    def update(memory, d, K, T, t):
        return pipeline.fuse_ground(placed, memory, d, K, T, t)

    def show_hold(p, cloud, plan):
        return pipeline.display_frame(p, hold, cloud, plan)

    def show_ground(p, cloud, plan):
        return pipeline.display_frame(p, placed, cloud, plan)

    memory = add("ground_update", update, (empty, depth, K, T, t))
    robot = ground.Robot(f32(world.wheelbase_m), f32(world.track_m))
    add("display_hold", show_hold, (params, cloud, plan))
    add("display_ground", show_ground,
        (params, cloud, plan._replace(ground=memory, robot=put(robot))))
    g = placed.ground
    return {"extent_m": g.extent_m, "cell_m": g.cell_m, "cells": g.cells,
            "fallback": placed.ground_fallback,
            "robot": {"wheelbase_m": world.wheelbase_m, "track_m": world.track_m}}


def _ground_row(times: dict, compile_s: dict, memory: dict, width: int, height: int) -> dict:
    """The ``ground`` block of a size's row (its functions popped from ``times``)."""
    stages = [{"name": name, "what": GROUND_WHAT[name], **_summary(times.pop(name))}
              for name in GROUND_WHAT]
    by = {s["name"]: s["median_ms"] for s in stages}
    ratio = by["display_ground"] / by["display_hold"]
    at_target = (width, height) == TARGET_GROUND_SIZE
    return {
        "memory": memory, "stages": stages, "compile_s": compile_s,
        "update_ms": by["ground_update"],
        "update_limit_ms": TARGET_GROUND_UPDATE_MS if at_target else None,
        "update_met": bool(by["ground_update"] <= TARGET_GROUND_UPDATE_MS) if at_target
        else None,
        "display_ground_over_hold": ratio, "display_ratio_limit": TARGET_GROUND_DISPLAY_RATIO,
        "display_ratio_met": bool(ratio <= TARGET_GROUND_DISPLAY_RATIO),
    }


def check_bench_memory(config: BenchConfig) -> None:
    """Refuses, before any frame is made, sizes whose benchmark cannot fit in the memory
    available (one line naming the size and what it would need).

    Raises:
      ConfigError: the largest size's estimate exceeds the available memory.
    """
    w, h = max(config.sizes, key=lambda s: s[0] * s[1])
    need = BENCH_PIXEL_BYTES * w * h * (config.frames + 1)
    frames = f", {config.frames} future frames" if config.frames > 1 else ""
    domains.check_memory(need, f"bench at {w}x{h}{frames}", "a smaller --size or --frames")


def run_bench(config: BenchConfig, progress: bool = True) -> dict:
    """Runs the benchmark (see the module docstring).

    Args:
      config: what to measure.
      progress: one line per step on stderr.

    Returns:
      A JSON-able dict: "config", "device" (the jax device, its platform and kind, every jax
      device), "lowering" (the rasterizer's, resolved), "depth", "filler" (what ran), "sizes"
      (one row per size: "compile_s" per function, "compensate" {"median_ms", "p95_ms",
      "min_ms", "times_ms", "fps", "calls_per_s", "ms_per_frame"}, "stages" (name, what,
      part_of, median/p95/min ms, share_of_compensate), "runtime_stages" (the live runtime's
      "receiver" and "display" jits, the same fields but part_of), "stages_sum_ms", "other_ms",
      "compensate_over_render", "hole_fraction", ..., and "ground": the ground memory's
      "stages" (ground_update, display_hold, display_ground, the same fields but
      share_of_compensate), their "compile_s", "update_ms", "display_ground_over_hold" and
      their limits and verdicts, None without ``config.ground``), "target" (the 1280x720 ratio
      check, None when that case was not run) and "ground_target" (issue 22's checks at
      320x180, None when that case was not run or ``config.ground`` is off).

    Raises:
      JaxcompError: no GPU for ``device="gpu"``, a depth or inpaint checkpoint that cannot be
        read or is of another kind (one line); all checked before any timing.
    """
    # local: start-up time (`jaxcomp bench --help` imports this module)
    import jax


    say = (lambda m: print(f"jaxcomp bench: {m}", file=sys.stderr, flush=True)) if progress \
        else (lambda _m: None)
    check_bench_memory(config)
    device = _device(config.device)
    if config.graph.depth not in ("sensor", "net") and not os.path.isdir(config.graph.depth):
        raise JaxcompError(f"--depth {config.graph.depth}: neither sensor, net nor a checkpoint "
                           "directory")
    loaded = load_graph_files(config.graph)
    depth_model = loaded.depth_config
    depth_info = _depth_info(config.graph, loaded)
    # The rasterizer's lowering follows PipelineConfig's default ("auto": scatter on the CPU,
    # tiled elsewhere), but "auto" reads jax's default backend: on a GPU machine benchmarked
    # with --device cpu, pin the CPU's lowering.
    lowering = "auto" if device.platform == jax.default_backend() else (
        "scatter" if device.platform == "cpu" else "tiled")
    # The graph as each size runs it (a learned filler's scale follows the size). No warning
    # of the filler's training size: it is about fill quality, not speed.
    graphs = {(w, h): build_graph(loaded, h, w, warn=lambda _m: None, lowering=lowering)
              for w, h in config.sizes}
    g = graphs[config.sizes[0]]
    pconfig, filler_info = g.config, _filler_info(g)
    resolved = pconfig.render_config().resolved_lowering()
    result: dict[str, Any] = {
        "config": {**dataclasses.asdict(config), "graph": config.graph.to_json()},
        "device": {"device": str(device), "platform": device.platform,
                   "kind": device.device_kind, "jax_devices": [str(d) for d in jax.devices()]},
        "lowering": resolved, "depth": depth_info, "filler": filler_info,
        "pose": {"forward_m": config.forward_m, "yaw_deg": config.yaw_deg,
                 "frames": config.frames},
        "sizes": [], "target": None, "ground_target": None,
    }
    if depth_model is not None:
        # local: start-up time (`jaxcomp bench --help` imports this module)
        from jaxcomp.models.depth import network_input_size

        depth_info["network_input_hw"] = {
            f"{w}x{h}": list(network_input_size(h, w, depth_model.input_size,
                                                depth_model.patch_size))
            for w, h in config.sizes}
    with jax.default_device(device):
        for w, h in config.sizes:
            gs = graphs[(w, h)]
            row = _bench_size(config, gs.config, gs.params, device, w, h, say)
            result["sizes"].append(row)
            say(f"{w}x{h}: compensate {row['compensate']['median_ms']:.1f} ms, "
                f"{row['compensate_over_render']:.2f}x the render")
    for row in result["sizes"]:
        if ((row["width"], row["height"]) == TARGET_SIZE and config.frames == 1
                and depth_model is None):
            ratio = row["compensate_over_render"]
            limit = TARGET_RATIO if pconfig.hole_fill != "net" else TARGET_RATIO_NET
            result["target"] = {"size": "1280x720", "depth": "sensor", "frames": 1,
                                "filler": filler_info["filler"],
                                "compensate_over_render": ratio, "limit": limit,
                                "met": bool(ratio <= limit)}
        g = row.get("ground")
        if g is not None and (row["width"], row["height"]) == TARGET_GROUND_SIZE:
            result["ground_target"] = {
                "size": "320x180", "update_ms": g["update_ms"],
                "update_limit_ms": TARGET_GROUND_UPDATE_MS, "update_met": g["update_met"],
                "display_ground_over_hold": g["display_ground_over_hold"],
                "display_ratio_limit": TARGET_GROUND_DISPLAY_RATIO,
                "display_ratio_met": g["display_ratio_met"],
                "met": bool(g["update_met"] and g["display_ratio_met"])}
    return result


# ---------------------------------------------------------------------------------- table
def format_table(result: dict) -> str:
    """The result as a text table: one block per size, compensate and then each stage.

    Args:
      result: :func:`run_bench`'s dict (or its JSON).

    Returns:
      Text, one line per function, with a heading naming the device, depth and filler.
    """
    dev = result["device"]
    depth = result["depth"]
    depth_txt = depth["source"] if depth["source"] == "sensor" else (
        f"network ({depth.get('checkpoint') or 'DAv2-S, random weights'}, short side "
        f"{depth['input_short_side']})")
    filler = result["filler"]
    filler_txt = filler["filler"] + (f" ({filler['source']}, {filler['model']})"
                                     if filler["filler"] == "net" else "")
    lines = [f"device {dev['kind']} ({dev['platform']}), lowering {result['lowering']}; "
             f"depth {depth_txt}; filler {filler_txt}; {result['pose']['frames']} future "
             f"frame(s), pose {result['pose']['forward_m']:g} m ahead, "
             f"{result['pose']['yaw_deg']:g} deg yaw; {result['config']['repeats']} repeats",
             "",
             f"{'size':>9s}  {'function':12s} {'median ms':>9s} {'p95 ms':>8s} "
             f"{'min ms':>8s} {'share':>6s} {'compile s':>9s}"]
    for row in result["sizes"]:
        size = f"{row['width']}x{row['height']}"
        c = row["compensate"]
        lines.append(f"{size:>9s}  {'compensate':12s} {c['median_ms']:9.1f} {c['p95_ms']:8.1f} "
                     f"{c['min_ms']:8.1f} {'100%':>6s} {row['compile_s']['compensate']:9.2f}")
        for s in row["stages"]:
            name = ("  " + s["name"]) if s["part_of"] else s["name"]
            lines.append(f"{'':>9s}  {name:12s} {s['median_ms']:9.1f} {s['p95_ms']:8.1f} "
                         f"{s['min_ms']:8.1f} {s['share_of_compensate']:6.0%} "
                         f"{row['compile_s'][s['name']]:9.2f}")
        for s in row.get("runtime_stages", ()):
            lines.append(f"{'':>9s}  {'rt ' + s['name']:12s} {s['median_ms']:9.1f} "
                         f"{s['p95_ms']:8.1f} {s['min_ms']:8.1f} "
                         f"{s['share_of_compensate']:6.0%} {row['compile_s'][s['name']]:9.2f}")
        g = row.get("ground")
        for s in (g or {}).get("stages", ()):
            lines.append(f"{'':>9s}  {s['name']:14s} {s['median_ms']:7.1f} {s['p95_ms']:8.1f} "
                         f"{s['min_ms']:8.1f} {'':>6s} {g['compile_s'][s['name']]:9.2f}")
        lines.append(f"{'':>9s}  {'=> ':12s}{c['fps']:.1f} FPS ({c['ms_per_frame']:.1f} ms per "
                     f"frame); compensate / render {row['compensate_over_render']:.2f}x; "
                     f"holes {row['hole_fraction']:.1%}")
        if g:
            lines.append(f"{'':>9s}  {'=> ':12s}ground memory update {g['update_ms']:.2f} ms "
                         f"per received frame; display ground / hold "
                         f"{g['display_ground_over_hold']:.3f}x")
    t = result.get("target")
    if t:
        lines += ["", f"target at 1280x720, sensor depth, one frame, {t['filler']} filler: "
                      f"compensate / render "
                      f"{t['compensate_over_render']:.2f}x (<= {t['limit']:g}: "
                      f"{'met' if t['met'] else 'not met'})"]
    gt = result.get("ground_target")
    if gt:
        lines += [f"ground memory at 320x180: update {gt['update_ms']:.2f} ms (<= "
                  f"{gt['update_limit_ms']:g}: {'met' if gt['update_met'] else 'not met'}); "
                  f"display ground / hold {gt['display_ground_over_hold']:.3f}x (<= "
                  f"{gt['display_ratio_limit']:g}: "
                  f"{'met' if gt['display_ratio_met'] else 'not met'})"]
    return "\n".join(lines)

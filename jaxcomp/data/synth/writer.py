"""A synthetic drive rendered and written as a jaxcomp-sequence/1 (optionally also as a bag)."""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path

from jaxcomp import interrupts
from jaxcomp._io import check_output
from jaxcomp._progress import tqdm
from jaxcomp.data.sequence import RobotGeometry, SequenceMeta, SequenceWriter
from jaxcomp.data.synth.camera import noisy_depth, synth_intrinsics, synth_T_base_camera
from jaxcomp.data.synth.config import SynthConfig
from jaxcomp.data.synth.raycast import render_view
from jaxcomp.data.synth.trajectory import simulate_trajectory
from jaxcomp.data.synth.world import world_for
from jaxcomp.domains import check_memory
from jaxcomp.errors import JaxcompError, SequenceError


def generated_with(path: str | os.PathLike, config) -> bool:
    """Whether the sequence at ``path`` was generated with the dataclass ``config`` (its
    sequence.json's ``source.config``, as :func:`generate_sequence` and
    :func:`jaxcomp.data.procedural.generate_room` record it), so that a script can reuse it.

    Args:
      path: a sequence directory (it need not exist).
      config: a SynthConfig, RoomConfig or another dataclass a generator records.

    Returns:
      True when it exists and its recorded config equals ``config``'s JSON form.
    """
    meta = Path(path) / "sequence.json"
    if not meta.is_file():
        return False
    made = (json.loads(meta.read_text()).get("source") or {}).get("config")
    return made == json.loads(json.dumps(asdict(config)))


def generate_sequence(
    config: SynthConfig,
    out_dir: str | os.PathLike,
    bag: str | os.PathLike | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> Path:
    """Renders a synthetic drive and writes it as a jaxcomp-sequence/1 (PNG, depth_scale 1000).

    commands.csv holds the 20 Hz commands; frames.csv the command in effect at each frame and
    the recorded (odometry) poses, with the config's odometry noise; the images are rendered
    from the true poses, the depth with the config's depth noise. ``sequence.json``'s
    ``source`` records the generator, the config and the true mu and eta, its ``robot`` the
    wheelbase and track.

    Both outputs are checked before anything is rendered, and written all-or-nothing: the bag
    is written from the complete sequence before the sequence is renamed into place, so a
    failure (or Ctrl-C) leaves neither.

    Args:
      config: the SynthConfig.
      out_dir: the sequence directory to write (atomically).
      bag: optionally also write a ROS 1 bag there (jaxcomp.data.bag.write_bag); a file name
        ending in ``.bag`` outside ``out_dir``.
      progress: show a tqdm bar.
      overwrite: replace an existing out_dir (and bag).

    Returns:
      The sequence directory.

    Raises:
      SequenceError: ``out_dir`` exists and ``overwrite`` is not set.
      BagError: ``bag`` exists and ``overwrite`` is not set.
      JaxcompError: an output path is of the wrong kind or name, lies under a file, or the bag
        lies inside ``out_dir``.
    """

    out_dir = Path(out_dir)
    check_synth_outputs(out_dir, bag, overwrite)
    check_render_memory(config)
    traj = simulate_trajectory(config)
    world = world_for(config, traj)
    K = synth_intrinsics(config.width, config.height)
    T_bc = synth_T_base_camera(config.camera_height, config.camera_forward,
                               config.camera_pitch_deg)  # fmt: skip
    cfg = asdict(config)
    cfg["depth_range"] = list(config.depth_range)
    cfg["v_range"] = list(config.v_range)
    meta = SequenceMeta(
        name=config.name or f"synth-{config.stage}-s{config.seed}",
        stage=config.stage,
        rate_hz=config.rate_hz,
        width=config.width,
        height=config.height,
        K=K,
        depth_scale=1000.0,
        depth_range=config.depth_range,
        T_base_camera=T_bc,
        source={"generator": "jaxcomp.data.synth", "mu": config.mu, "eta": config.eta,
                "config": cfg},
        terrain=config.terrain,
        robot=RobotGeometry(config.wheelbase_m, config.track_m),
    )  # fmt: skip
    with SequenceWriter(out_dir, meta, rgb_format="png", overwrite=overwrite) as w:
        for i in tqdm(range(config.n_frames), desc=f"synth {out_dir.name}", unit="frame",
                      disable=not progress):  # fmt: skip
            interrupts.checkpoint("work")
            T_wc = traj.T_world_base[i] @ T_bc
            rgb, depth = render_view(world, K, T_wc, config.width, config.height,
                                     config.depth_range, config.supersample)  # fmt: skip
            depth = noisy_depth(depth, config.depth_noise, config.depth_range, config.seed, i)
            w.add_frame(traj.frame_times[i], rgb, depth, traj.T_world_base_odom[i] @ T_bc,
                        *traj.frame_cmds[i])
        for t, (v, om) in zip(traj.cmd_times, traj.cmds, strict=True):
            w.add_command(t, v, om)
        finish = None
        if bag is not None:
            # local: start-up time (rosbags: only --bag writes a bag; `jaxcomp synth` imports this)
            from jaxcomp.data.bag import write_bag

            def finish(staged: Path) -> None:
                write_bag(staged, bag, ros2=False, storage="sqlite3", overwrite=overwrite)

        w.close(finish)
    return out_dir


# Peak memory of rendering one frame (render_view, measured with tracemalloc): a fixed part
# (its batches of primitive-pixel tests) and a part per ray (supersample^2 rays a pixel).
_RENDER_FIXED_BYTES = 32 * 2**20
_RENDER_RAY_BYTES = 320


def check_render_memory(config: SynthConfig) -> None:
    """Refuses, before anything is simulated, a frame too large to render in the memory
    available (one line naming what it would need).

    Raises:
      ConfigError: the estimate exceeds the available memory.
    """
    rays = config.width * config.height * config.supersample**2
    what = f"rendering a {config.width}x{config.height} frame"
    if config.supersample > 1:
        what += f" at supersample {config.supersample}"
    check_memory(_RENDER_FIXED_BYTES + _RENDER_RAY_BYTES * rays, what,
                 "a smaller size or supersample")


def check_synth_outputs(out_dir: str | os.PathLike, bag: str | os.PathLike | None = None,
                        overwrite: bool = False, what: tuple[str, str] = ("sequence", "bag")
                        ) -> None:  # fmt: skip
    """Refuses, before any rendering, outputs that :func:`generate_sequence` cannot write.

    Args:
      out_dir: the sequence folder.
      bag: the ROS 1 bag file, or None.
      overwrite: existing outputs may be replaced.
      what: how messages name the two paths (e.g. ("--out", "--bag")).

    Raises:
      SequenceError: ``out_dir`` exists and ``overwrite`` is not set.
      BagError: ``bag`` exists and ``overwrite`` is not set.
      JaxcompError: a path is of the wrong kind or name, lies under a file, or the bag lies
        inside the sequence folder.
    """
    out_dir = Path(out_dir)
    check_output(out_dir, "dir", what=what[0])
    if out_dir.exists() and not overwrite:
        raise SequenceError(f"{out_dir}: {what[0]} exists already (use --overwrite)")
    if bag is not None:
        # local: start-up time (rosbags: only --bag writes a bag; `jaxcomp synth` imports this)
        from jaxcomp.data.bag import check_bag_output

        bag = Path(bag)
        if bag.absolute().is_relative_to(out_dir.absolute()):
            raise JaxcompError(f"{bag}: {what[1]} lies inside the {what[0]} folder {out_dir}")
        check_bag_output(bag, ros2=False, overwrite=overwrite, what=what[1])

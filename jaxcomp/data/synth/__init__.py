"""A synthetic crop-row world, rendered by exact analytic ray casting (the project's test world).

* :mod:`~jaxcomp.data.synth.world`: the field (soil, plant rows, stalks and leaves as
  analytic primitives) and the field laid out around a drive;
* :mod:`~jaxcomp.data.synth.surface`: the ground, flat or an uneven height field (furrows and
  swells), and the rigid four-wheeled robot settled on it;
* :mod:`~jaxcomp.data.synth.textures`: colours of soil, plants and sky, each a pure function of
  the surface point or ray direction;
* :mod:`~jaxcomp.data.synth.raycast`: ``render_view``, one exact ray per pixel centre;
* :mod:`~jaxcomp.data.synth.camera`: the ZED 2 intrinsics and the camera mount on the base;
* :mod:`~jaxcomp.data.synth.config`: ``SynthConfig``, everything a synthetic sequence depends on;
* :mod:`~jaxcomp.data.synth.trajectory`: the skid-steer drive (commands, exact arcs, terrain);
* :mod:`~jaxcomp.data.synth.frame`: ``synth_frame``, one rendered frame of a drive with its
  camera (and optional sensor drop-outs), the benchmarks' input;
* :mod:`~jaxcomp.data.synth.writer`: ``generate_sequence``, a drive written as a
  jaxcomp-sequence/1 (and optionally a bag), all-or-nothing, its outputs checked first
  (``check_synth_outputs``).

T_world_camera = T_world_base @ T_base_camera.
"""

from jaxcomp.data.synth.camera import ZED_K, ZED_SIZE, synth_intrinsics, synth_T_base_camera
from jaxcomp.data.synth.config import SynthConfig
from jaxcomp.data.synth.frame import SynthFrame, synth_frame
from jaxcomp.data.synth.raycast import render_view, surface_hit
from jaxcomp.data.synth.surface import SURFACES, Surface, make_surface, settle
from jaxcomp.data.synth.textures import sky_colour, soil_colour
from jaxcomp.data.synth.trajectory import (
    CMD_RATE_HZ,
    Trajectory,
    integrate_skid_steer,
    simulate_trajectory,
)
from jaxcomp.data.synth.world import (
    HEADLAND_WIDTH,
    ROW_SPACING,
    STAGE_PARAMS,
    StageParams,
    World,
    make_world,
    surface_for,
    world_for,
)
from jaxcomp.data.synth.writer import check_synth_outputs, generate_sequence, generated_with

__all__ = [
    "ROW_SPACING",
    "STAGE_PARAMS",
    "StageParams",
    "World",
    "SynthConfig",
    "Trajectory",
    "make_world",
    "render_view",
    "surface_hit",
    "SURFACES",
    "Surface",
    "make_surface",
    "settle",
    "surface_for",
    "synth_intrinsics",
    "synth_T_base_camera",
    "simulate_trajectory",
    "world_for",
    "integrate_skid_steer",
    "SynthFrame",
    "synth_frame",
    "generate_sequence",
    "generated_with",
    "check_synth_outputs",
    "CMD_RATE_HZ",
    "HEADLAND_WIDTH",
    "ZED_SIZE",
    "ZED_K",
    "soil_colour",
    "sky_colour",
]

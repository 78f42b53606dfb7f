"""The live feed: a runtime that a replayed recording, the demo or a ROS node feeds.

* :mod:`~jaxcomp.runtime.core`: the operator side, :class:`Runtime` (its settings, the
  fixed-rate display and its outputs, :class:`DisplayFrame`), built of
  :mod:`~jaxcomp.runtime.frames` (the camera and the arriving :class:`SourceFrame`, decoded),
  :mod:`~jaxcomp.runtime.clocks` (:class:`SimClock`, :class:`WallClock`),
  :mod:`~jaxcomp.runtime.buffers` (the odometry and the commands, the tick's kinematic plan),
  :mod:`~jaxcomp.runtime.receiver` (the :class:`Receiver` thread),
  :mod:`~jaxcomp.runtime.adapter` (:class:`OnlineAdapter`) and
  :mod:`~jaxcomp.runtime.threads` (thread priorities, the frozen collector);
* :mod:`~jaxcomp.runtime.link`: the robot side of a replay, which frames arrive when (the
  emulator or a recorded latency trace) and :class:`LinkPlayer`, which plays them out;
* :mod:`~jaxcomp.runtime.sources`: recorded streams (a sequence folder, a ROS 1/2 bag);
* :mod:`~jaxcomp.runtime.outputs`: videos, the bag and the scores, on their own thread;

``jaxcomp replay`` and the ROS node, which run it, are applications: :mod:`jaxcomp.apps.replay`
and :mod:`jaxcomp.apps.ros` (the names this package re-exported from them are deprecated
aliases, removed in 0.3).

The graph runs as two jitted stages, :func:`jaxcomp.pipeline.prepare_frame` on the receiver
thread and :func:`jaxcomp.pipeline.display_frame` on the display thread, which together are
:func:`jaxcomp.pipeline.compensate`.
"""

import importlib
import warnings

from jaxcomp.runtime.core import (
    CameraModel,
    DisplayFrame,
    EncodedDepth,
    OnlineAdapter,
    Prepared,
    Receiver,
    Runtime,
    RuntimeConfig,
    SimClock,
    SourceFrame,
    WallClock,
    decode_depth,
    decode_rgb,
)
from jaxcomp.runtime.link import (
    FrameCache,
    LatencyTrace,
    LinkPlayer,
    LinkSchedule,
    emulated_schedule,
    ground_truth_ticks,
    load_latency_trace,
    trace_schedule,
)
from jaxcomp.runtime.outputs import BAG_TOPICS, BagSink, OutputWriter, VideoSink
from jaxcomp.runtime.sources import BagSource, ReplaySource, SequenceSource, open_source

__all__ = [
    "CameraModel",
    "SourceFrame",
    "EncodedDepth",
    "RuntimeConfig",
    "Runtime",
    "Receiver",
    "Prepared",
    "DisplayFrame",
    "OnlineAdapter",
    "SimClock",
    "WallClock",
    "decode_rgb",
    "decode_depth",
    "LatencyTrace",
    "LinkSchedule",
    "LinkPlayer",
    "FrameCache",
    "emulated_schedule",
    "trace_schedule",
    "load_latency_trace",
    "ground_truth_ticks",
    "VideoSink",
    "BagSink",
    "OutputWriter",
    "BAG_TOPICS",
    "ReplaySource",
    "SequenceSource",
    "BagSource",
    "open_source",
    "ReplayConfig",
    "Graph",
    "load_graph",
    "replay",
    "summary_table",
]

# Moved to jaxcomp.apps.replay (an application, above the runtime): deprecated aliases.
_MOVED = {"ReplayConfig", "Graph", "load_graph", "replay", "summary_table"}


def __getattr__(name):
    if name in _MOVED:
        warnings.warn(f"jaxcomp.runtime.{name} is deprecated: use jaxcomp.apps.replay.{name}",
                      DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module("jaxcomp.apps.replay"), name)
    raise AttributeError(f"module 'jaxcomp.runtime' has no attribute {name!r}")

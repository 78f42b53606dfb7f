"""The live feed: a runtime that a replayed recording, the demo or a ROS node feeds.

* :mod:`~jaxcomp.runtime.core`: the operator side, :class:`Runtime` (receiver thread, odometry
  and commands, the fixed-rate display), its events (:class:`SourceFrame`), outputs
  (:class:`DisplayFrame`) and clocks (:class:`SimClock`, :class:`WallClock`);
* :mod:`~jaxcomp.runtime.link`: the robot side of a replay, which frames arrive when (the
  emulator or a recorded latency trace) and :class:`LinkPlayer`, which plays them out;
* :mod:`~jaxcomp.runtime.sources`: recorded streams (a sequence folder, a ROS 1/2 bag);
* :mod:`~jaxcomp.runtime.outputs`: videos, the bag and the scores, on their own thread;
* :mod:`~jaxcomp.runtime.replay`: :func:`replay`, what ``jaxcomp replay`` runs.

The graph runs as two jitted stages, :func:`jaxcomp.pipeline.prepare_frame` on the receiver
thread and :func:`jaxcomp.pipeline.display_frame` on the display thread, which together are
:func:`jaxcomp.pipeline.compensate`.
"""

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
from jaxcomp.runtime.replay import Graph, ReplayConfig, load_graph, replay, summary_table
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

"""``jaxcomp ros``: the live ROS 1 node, a thin rospy adapter over the runtime.

The node turns ROS messages into the calls of one :class:`~jaxcomp.runtime.core.Runtime` and
its display frames back into messages; everything that predicts lives in the runtime (the
same graph as ``jaxcomp replay``, built by :func:`~jaxcomp.apps.replay.load_graph`):

* it subscribes to the preset's topics (or ``topics``): the colour image
  (``sensor_msgs/CompressedImage`` or ``Image``), sensor depth (``Image`` 32FC1 / 16UC1, only
  with ``depth="sensor"``), ``nav_msgs/Odometry``, the motion command (``geometry_msgs/Twist``,
  stamped on receipt, or ``TwistStamped``), the ``CameraInfo`` (size and K) and
  ``/tf_static`` (the camera mount, chained from the odometry's child frame to the camera's
  frame as ``jaxcomp extract`` does; else the preset's);
* a colour image waits for its depth (the nearest within ``SYNC_TOLERANCE_S``, as the bag
  reader pairs them) and becomes ``on_frame`` without a pose: the runtime takes the arrived
  odometry's at the image stamp. Odometry becomes ``on_odometry`` (``T_odom_base @
  T_base_camera``), commands ``on_command``;
* a display loop paced by ROS time (``/use_sim_time`` and ``rosbag play --clock`` included)
  calls ``tick`` at ``fps`` on the grid ``t0 + k / fps``, ``t0`` the first image's stamp, and
  publishes ``/pred/out_img`` (``sensor_msgs/Image`` rgb8 at the source size, stamped with the
  display time), ``/pred/orig_img`` (the delayed source frame it was predicted from, stamped
  with its capture time) and ``/pred/odom`` (``nav_msgs/Odometry`` of the predicted base pose,
  stamped with the display time), the topics and stamps of replay's ``out.bag``. A tick the
  loop reaches more than one period late is dropped (nothing published), as replay's
  ``--realtime`` counts it; ticks before the first frame is shown publish nothing.

**Emulated delay.** A live link brings its own delay: by default the node adds none.
``delay_ms``, ``skip`` and ``odom_delay_ms`` put replay's emulated link (fixed delay, one frame
in ``skip + 1`` sent, odometry on its own channel) between the subscriptions and the runtime:
a frame counts as arrived ``delay_ms`` after it was received (after its depth, when it waits
for one), an odometry message ``odom_delay_ms`` (default ``delay_ms``) after; commands carry no
delay. Jitter, bursts and latency traces are replay's alone.

**Clocks.** The live node reads ROS time (:class:`RosClock`) and runs the runtime
unsynchronised (frames are shown once the receiver has prepared them, as ``--realtime``).
Driven by :class:`~jaxcomp.runtime.core.SimClock` instead (the caller hands messages to
:meth:`RosNode.handle` with their receive times and calls :meth:`RosNode.step` for each
display time), the runtime is synchronised and delayed events are handed over only at the
steps, in time order (odometry before frames at one instant): the node then publishes exactly
the frames ``jaxcomp replay`` computes for the same bag and link (``tests/apps/test_ros.py``).

ROS 1 comes from Debian's packages for the system Python 3 (:func:`import_ros`); stamps must
be on the node's ROS clock (play bags with ``--clock`` and ``/use_sim_time``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import heapq
import importlib
import itertools
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import numpy as np

from jaxcomp import interrupts
from jaxcomp._io import write_json
from jaxcomp.apps.replay import (
    ReplayConfig,
    _check_group,
    _percentiles,
    _safe_point,
    dynamics_line,
)
from jaxcomp.data import rosbag_msgs as rm
from jaxcomp.data.bag.calib import tf_chain
from jaxcomp.data.bag.config import PRESETS, Topics
from jaxcomp.data.poses import pose_from_tq, pose_to_tq
from jaxcomp.data.sequence import SequenceMeta
from jaxcomp.data.sequence.schema import K_problem
from jaxcomp.errors import ConfigError, JaxcompError
from jaxcomp.graph import GraphSpec, build
from jaxcomp.runtime.core import (
    CameraModel,
    DisplayFrame,
    Runtime,
    RuntimeConfig,
    SourceFrame,
)
from jaxcomp.runtime.outputs import BAG_TOPICS

__all__ = [
    "NodeConfig",
    "RosNode",
    "RosClock",
    "import_ros",
    "run_node",
    "ROS_APT_PACKAGES",
    "DIST_PACKAGES",
]

ROS_APT_PACKAGES = ("ros-core python3-rospy python3-sensor-msgs python3-nav-msgs "
                    "python3-geometry-msgs")
DIST_PACKAGES = "/usr/lib/python3/dist-packages"  # where Debian installs rospy
SYNC_TOLERANCE_S = 0.01  # image-depth pairing, as the bag reader's default
MAX_PENDING_IMAGES = 8  # colour images waiting for their depth
HOLD_S = 2.0  # messages kept (by receive time) while the node waits for camera_info and mount
TF_GRACE_S = 1.0  # how long to wait for /tf_static after camera_info before the preset's mount
WAIT_NOTE_S = 5.0  # a note says what the node waits for after this long without a frame
MAX_CLOCK_SKEW_S = 30.0  # an image stamp this far from ROS time: the clocks disagree
_DEFAULT_FRAMES = {"odom": "odom", "base": "base_link", "camera": "camera"}

# ROS 1 message types the node reads -> the names of jaxcomp.data.rosbag_msgs.
_TYPES = {
    "sensor_msgs/CompressedImage": "sensor_msgs/msg/CompressedImage",
    "sensor_msgs/Image": "sensor_msgs/msg/Image",
    "sensor_msgs/CameraInfo": "sensor_msgs/msg/CameraInfo",
    "nav_msgs/Odometry": "nav_msgs/msg/Odometry",
    "geometry_msgs/Twist": "geometry_msgs/msg/Twist",
    "geometry_msgs/TwistStamped": "geometry_msgs/msg/TwistStamped",
    "tf2_msgs/TFMessage": "tf2_msgs/msg/TFMessage",
}
_ROLE_TYPES = {
    "image": ("sensor_msgs/CompressedImage", "sensor_msgs/Image"),
    "depth": ("sensor_msgs/Image",),
    "camera_info": ("sensor_msgs/CameraInfo",),
    "odom": ("nav_msgs/Odometry",),
    "cmd": ("geometry_msgs/Twist", "geometry_msgs/TwistStamped"),
    "tf_static": ("tf2_msgs/TFMessage",),
}


# ------------------------------------------------------------------------------- ROS itself
def import_ros() -> SimpleNamespace:
    """rospy and the message classes the node uses, imported on first use.

    A virtual environment does not see Debian's rospy: when it is not importable,
    ``/usr/lib/python3/dist-packages`` is appended to ``sys.path`` (appended, so that the
    environment's own numpy and the rest still win) and the import tried again.
    ``tf2_msgs/TFMessage``, when its package is missing, is generated from its one-line
    definition (genpy), as rosbag does for a bag's types.

    Returns:
      A namespace: ``rospy``, ``genpy``, the classes ``CompressedImage``, ``Image``,
      ``CameraInfo``, ``Odometry``, ``Twist``, ``TwistStamped``, ``TFMessage``, and
      ``classes`` (ROS 1 type name -> class).

    Raises:
      JaxcompError: ROS 1 is not installed (one line saying how to install it).
    """
    with contextlib.suppress(ImportError):  # a venv without Debian's rospy: try it below
        return _import_ros()
    if DIST_PACKAGES not in sys.path:
        sys.path.append(DIST_PACKAGES)
    importlib.invalidate_caches()
    try:
        return _import_ros()
    except ImportError as e:
        raise JaxcompError(f"ROS 1 (rospy) is not importable ({e}): install Debian's ROS 1 "
                           f"for the system Python 3, apt-get install {ROS_APT_PACKAGES}") from None


def _import_ros() -> SimpleNamespace:
    # local: optional dependency (ROS 1: rospy, genpy and the message packages)
    import genpy
    import rospy
    from geometry_msgs.msg import TransformStamped, Twist, TwistStamped
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image

    try:
        # local: optional dependency (ROS 1: rospy, genpy and the message packages)
        from tf2_msgs.msg import TFMessage
    except ImportError:
        # local: optional dependency (ROS 1: rospy, genpy and the message packages)
        import genpy.dynamic

        text = ("geometry_msgs/TransformStamped[] transforms\n" + "=" * 80
                + "\nMSG: geometry_msgs/TransformStamped\n" + TransformStamped._full_text)
        TFMessage = genpy.dynamic.generate_dynamic("tf2_msgs/TFMessage",
                                                   text)["tf2_msgs/TFMessage"]
    classes = {c._type: c for c in (CompressedImage, Image, CameraInfo, Odometry, Twist,
                                    TwistStamped)}
    classes["tf2_msgs/TFMessage"] = TFMessage
    return SimpleNamespace(rospy=rospy, genpy=genpy, CompressedImage=CompressedImage,
                           Image=Image, CameraInfo=CameraInfo, Odometry=Odometry, Twist=Twist,
                           TwistStamped=TwistStamped, TFMessage=TFMessage, classes=classes)


class RosClock:
    """ROS time as a runtime clock (simulated time under ``/use_sim_time``).

    ``now()`` is NaN while ROS time is zero (under simulated time before the first
    ``/clock``); ``sleep_until`` sleeps on ROS time; ``wall(t)`` maps ROS time onto
    ``time.perf_counter()`` assuming it runs at the wall clock's rate.
    """

    realtime = True

    def __init__(self, rospy) -> None:
        self._rospy = rospy

    def now(self) -> float:
        t = self._rospy.get_rostime()
        ns = int(t.secs) * 1_000_000_000 + int(t.nsecs)
        return ns / 1e9 if ns else math.nan

    def wall(self, t: float) -> float:
        now = self.now()
        return time.perf_counter() + (float(t) - now) if math.isfinite(now) else math.nan

    def sleep_until(self, t: float) -> None:
        """Returns once ROS time reaches ``t``, the node shuts down or a signal is pending
        (the display loop acts on it).

        Never in ``rospy.sleep``: under simulated time that waits for ``/clock`` until ROS
        shuts down, and with rospy's signal handling off (:func:`run_node`) a Ctrl-C after
        the bag ended would never be seen. It waits on rospy's clock condition (woken by each
        ``/clock`` message) or the wall clock, 50 ms at a time.

        Raises:
          JaxcompError: ROS time moved backwards (a bag played again).
        """
        rospy = self._rospy
        rostime = rospy.rostime
        start = self.now()
        while not rospy.is_shutdown():
            if interrupts.pending() is not None:
                return
            now = self.now()
            if math.isfinite(now) and now >= t:
                return
            if math.isfinite(start) and math.isfinite(now) and now < start:
                raise JaxcompError("ROS time moved backwards (a bag played again?): restart "
                                   "the node")
            if rostime.is_wallclock():
                time.sleep(min(t - now, 0.05) if math.isfinite(now) else 0.01)
            else:
                cond = rostime.get_rostime_cond()
                with cond:
                    cond.wait(0.05)


def _stamp_s(stamp) -> float:
    """A ROS 1 time as float seconds, from its integer nanoseconds (as the bag reader)."""
    return (int(stamp.secs) * 1_000_000_000 + int(stamp.nsecs)) / 1e9


def _ros_time(R, t: float):
    ns = round(float(t) * 1e9)
    if not 0 <= ns < 2**63:
        raise JaxcompError(f"time {t!r} s is outside ROS time")
    return R.rospy.Time(ns // 1_000_000_000, ns % 1_000_000_000)


class _Plane:
    """An Image or CompressedImage message with its data as a uint8 array (what the bag
    decoders of :mod:`jaxcomp.data.rosbag_msgs` read; rospy gives bytes)."""

    def __init__(self, msg) -> None:
        for name in ("height", "width", "step", "encoding", "is_bigendian", "format"):
            if hasattr(msg, name):
                setattr(self, name, getattr(msg, name))
        data = msg.data
        self.data = np.frombuffer(data, np.uint8) if isinstance(data, (bytes, bytearray)) \
            else np.asarray(data, np.uint8)


# ---------------------------------------------------------------------------- the settings
@dataclasses.dataclass(frozen=True)
class NodeConfig:
    """Settings of the node (the options of ``jaxcomp ros``).

    The graph's and the link's fields mean what they mean for ``jaxcomp replay``
    (:class:`~jaxcomp.apps.replay.ReplayConfig`, which checks them), except that the
    emulated delay and skip default to none: a live link has its own.

    Attributes:
      preset, topics: the topics (``topics`` override the preset's); without a preset,
        ``topics`` must name the image, camera_info, odom and cmd (and depth with sensor
        depth).
      stage, terrain: the drive's crop stage and terrain (its ``dynamics`` group).
      fps: display rate [Hz].
      delay_ms, skip, odom_delay_ms: the emulated link added to the real one (module
        docstring).
      graph: the compensation graph (:class:`jaxcomp.graph.GraphSpec`; built by
        :func:`jaxcomp.graph.build` as replay's is).
      command_window: commands the rollout's window holds (one compile, before the first
        message with ``size``): 64 covers 3 s of horizon at 20 Hz; a longer horizon grows it
        (one more compile, on the display thread).
      size: (width, height): compile the graph for this size before the first message
        (None: when the first camera_info comes, holding the messages meanwhile).
      name: the ROS node name (also the dynamics group name).
      stats: write a JSON summary here when the node stops (None: none).
    """

    preset: str | None = None
    topics: Topics | None = None
    stage: str | None = None
    terrain: str | None = None
    fps: float = 30.0
    delay_ms: float = 0.0
    skip: int = 0
    odom_delay_ms: float | None = None
    graph: GraphSpec = GraphSpec()
    command_window: int = 64
    size: tuple[int, int] | None = None
    name: str = "jaxcomp_ros"
    stats: str | None = None

    def __post_init__(self) -> None:
        try:
            self.link_settings()  # replay's checks of the topic and link fields
        except ConfigError as e:
            raise ConfigError(f"ros: {str(e).removeprefix('replay: ')}") from None
        if self.graph.attitude == "recorded":
            raise ConfigError("ros: attitude 'recorded' is the offline evaluation's oracle; a "
                              "live feed has no recorded future")
        if self.graph.attitude == "ground" and self.graph.wheelbase is None:
            # A live drive has no sequence.json: its geometry is given, or nothing is.
            raise ConfigError("ros: --attitude ground needs the robot's wheel geometry (a live "
                              "drive has no sequence.json robot block); give --wheelbase M "
                              "--track M")
        topics = self.resolved_topics()
        need = ["image", "camera_info", "odom", "cmd"] + (
            ["depth"] if self.graph.depth == "sensor" else [])
        missing = [r for r in need if getattr(topics, r) is None]
        if missing:
            raise ConfigError(f"ros: no topic for {', '.join(missing)}: give --preset or "
                              f"--topics {' '.join(f'{r}=TOPIC' for r in missing)}")
        if int(self.command_window) < 1:
            raise ConfigError(f"ros: command_window must be >= 1, got {self.command_window}")
        if self.size is not None and (len(self.size) != 2 or min(self.size) < 1):
            raise ConfigError(f"ros: size must be (width, height) > 0, got {self.size}")
        if not self.name or not self.name.replace("_", "a").isalnum() \
                or not self.name[0].isalpha():
            raise ConfigError(f"ros: node name must be letters, digits and _ starting with a "
                              f"letter, got {self.name!r}")

    def link_settings(self):
        """The :class:`~jaxcomp.apps.replay.ReplayConfig` of the topic and link fields and
        the graph (its checks of the fields the two commands share)."""

        return ReplayConfig(
            preset=self.preset, topics=self.topics, stage=self.stage, terrain=self.terrain,
            fps=self.fps, delay_ms=self.delay_ms, skip=self.skip,
            odom_delay_ms=self.odom_delay_ms, graph=self.graph, realtime=True, bag=False,
            videos=False, score=False)

    def resolved_topics(self) -> Topics:
        """The preset's topics with ``topics`` over them (no depth unless sensor depth)."""
        base = PRESETS[self.preset].topics if self.preset else Topics()
        t = base.merged(self.topics) if self.topics is not None else base
        return t if self.graph.depth == "sensor" else dataclasses.replace(t, depth=None)

    @property
    def delay_s(self) -> float:
        return float(self.delay_ms) * 1e-3

    @property
    def odom_delay_s(self) -> float:
        return float(self.delay_ms if self.odom_delay_ms is None else self.odom_delay_ms) * 1e-3


# --------------------------------------------------------------------------- the adapter
_ODOM, _FRAME = 0, 1  # at one instant odometry is handed over before frames (as replay)


class _DelayLine:
    """Events held until their arrival time, handed over in (time, odometry first) order."""

    def __init__(self) -> None:
        self._heap: list = []
        self._seq = itertools.count()

    def push(self, t: float, kind: int, payload) -> None:
        heapq.heappush(self._heap, (float(t), kind, next(self._seq), payload))

    def pop_until(self, t: float) -> list[tuple[float, int, Any]]:
        out = []
        while self._heap and self._heap[0][0] <= t + 1e-9:
            at, kind, _, payload = heapq.heappop(self._heap)
            out.append((at, kind, payload))
        return out

    def __len__(self) -> int:
        return len(self._heap)


class RosNode:
    """The adapter: ROS messages in, runtime calls, display frames out as ROS messages.

    Args:
      config: the settings.
      publish: ``publish(key, msg)`` with key "out", "orig" or "odom" (:data:`BAG_TOPICS`);
        rospy publishers in :func:`run_node`, a list in a test.
      clock: the runtime's clock: a :class:`RosClock` (live) or a
        :class:`~jaxcomp.runtime.core.SimClock` (deterministic; see the module docstring).
      log: one-line notes.
      ros: :func:`import_ros`'s namespace (default: imported here).

    Call :meth:`close` when done.
    """

    def __init__(self, config: NodeConfig, publish: Callable[[str, Any], None], clock,
                 log: Callable[[str], None] | None = None, ros: SimpleNamespace | None = None
                 ) -> None:
        self.config = config
        self.R = ros or import_ros()
        self.publish = publish
        self.clock = clock
        self.log = log or (lambda _m: None)
        self.topics = config.resolved_topics()
        self.realtime = bool(getattr(clock, "realtime", False))
        self.runtime: Runtime | None = None
        self.camera: CameraModel | None = None
        self.graph = None
        self.anchor: float | None = None  # the first frame's stamp: display times anchor+k/fps
        self._lock = threading.RLock()
        self._held: deque = deque()
        self._camera_info = None  # (msg, receive)
        self._tf: list = []
        self._tf_topic_seen = False
        self._frames = dict(_DEFAULT_FRAMES)
        self._odom_seen = False
        self._images: deque = deque()  # (stamp, msg, msgtype, receive) waiting for depth
        self._depths: deque = deque(maxlen=16)  # (stamp, msg)
        self._link = _DelayLine()
        self._n_frames = 0
        self._last_image_stamp = -math.inf
        self._warned: set[str] = set()
        self._error: BaseException | None = None
        self.counts = {k: 0 for k in (
            "image", "depth", "odom", "cmd", "frames", "frames_sent", "frames_skipped",
            "no_depth", "bad_image", "wrong_size", "out_of_order", "held_dropped",
            "bad_command", "ticks", "published", "dropped_ticks", "late_ticks")}
        self.latency_ms: list[float] = []
        self.compile_s: dict[str, float] = {}
        self.mount_from = None
        self._poller: threading.Thread | None = None
        self._stop = threading.Event()

    # ---------------------------------------------------------------- messages in
    def handle(self, role: str, msg, receive: float | None = None,
               msgtype: str | None = None) -> None:
        """One message of a subscribed topic.

        Args:
          role: "image", "depth", "camera_info", "odom", "cmd" or "tf_static".
          msg: the deserialised ROS 1 message.
          receive: its receive time on the node's clock (default: the clock's now; NaN, ROS
            time not started yet, takes the message's own stamp).
          msgtype: its ROS 1 type (default: the class's ``_type``).
        """
        msgtype = msgtype or msg._type
        if msgtype not in _ROLE_TYPES[role]:
            self._warn(f"type-{role}", f"{getattr(self.topics, role)}: type {msgtype} is not "
                       f"{' or '.join(_ROLE_TYPES[role])}; ignored")
            return
        receive = self.clock.now() if receive is None else float(receive)
        header = getattr(msg, "header", None)
        stamp = _stamp_s(header.stamp) if header is not None else None
        if not math.isfinite(receive):
            if stamp is None:
                return  # an unstamped command before ROS time starts: when was it sent?
            receive = stamp
        if role == "image" and self.anchor is None and abs(receive - stamp) > MAX_CLOCK_SKEW_S:
            raise JaxcompError(
                f"{self.topics.image}: image stamp {stamp:.3f} s is {receive - stamp:+.1f} s "
                "from ROS time: the stamps must be on the node's clock (play a bag with "
                "`rosbag play --clock` and /use_sim_time true)")
        with self._lock:
            if role == "camera_info":
                if self._camera_info is None:
                    self._camera_info = (msg, receive)
                return
            if role == "tf_static":
                self._tf.extend(rm.tf_edges(msg))
                self._tf_topic_seen = True
                return
            if role == "odom":
                self._odom_seen = True
                self._frames["odom"] = str(msg.header.frame_id).lstrip("/") or "odom"
                self._frames["base"] = str(msg.child_frame_id).lstrip("/") or "base_link"
            self.counts[role] += 1
            if self.runtime is None:
                self._held.append((role, msg, msgtype, receive, stamp))
                while self._held and self._held[0][3] < receive - HOLD_S:
                    self._held.popleft()
                    self.counts["held_dropped"] += 1
                return
            self._process(role, msg, msgtype, receive, stamp)
            if self.realtime:
                self._release(self.clock.now())

    def _process(self, role: str, msg, msgtype: str, receive: float, stamp) -> None:
        if role == "cmd":
            v, w = rm.twist_values(msg, _TYPES[msgtype])
            try:
                self.runtime.on_command(stamp if stamp is not None else receive, v, w)
            except JaxcompError as e:  # a stamped command older than the last one
                self.counts["bad_command"] += 1
                self._warn("cmd", f"{self.topics.cmd}: {e}; dropped")
        elif role == "odom":
            T_ob = pose_from_tq(*rm.odometry_tq(msg))
            T_wc = T_ob @ self.camera.T_base_camera
            self._link.push(receive + self.config.odom_delay_s, _ODOM, (stamp, T_wc))
        elif role == "image":
            if stamp <= self._last_image_stamp:
                self.counts["out_of_order"] += 1
                return
            self._last_image_stamp = stamp
            if self.topics.depth is None:
                self._emit(stamp, msg, msgtype, None, receive)
            else:
                self._images.append((stamp, msg, msgtype, receive))
                self._pair(receive)
        elif role == "depth":
            self._depths.append((stamp, msg))
            self._pair(receive)

    def _pair(self, receive: float) -> None:
        """Hands over each waiting image whose depth is decided: the nearest depth within
        the tolerance (ties: the earlier), once a depth at or after its stamp has come."""
        depths = list(self._depths)
        while self._images:
            s, msg, msgtype, _ = self._images[0]
            after = [d for d in depths if d[0] >= s]
            if not after:
                break
            before = [d for d in depths if d[0] < s]
            cands = ([before[-1]] if before else []) + [after[0]]
            best = min(cands, key=lambda d: abs(s - d[0]))
            self._images.popleft()
            if abs(best[0] - s) <= SYNC_TOLERANCE_S + 1e-9:
                self._emit(s, msg, msgtype, best[1], receive)
            else:
                self.counts["no_depth"] += 1
        while len(self._images) > MAX_PENDING_IMAGES:
            self._images.popleft()
            self.counts["no_depth"] += 1
            self._warn("no-depth", f"{self.topics.image}: images wait for depth on "
                       f"{self.topics.depth} that does not come within "
                       f"{SYNC_TOLERANCE_S * 1e3:g} ms (or give --depth net or a checkpoint)")

    def _emit(self, stamp: float, msg, msgtype: str, depth_msg, receive: float) -> None:
        """A frame as the robot sends it: numbered, one in skip + 1 kept, decoded, delayed."""

        index = self._n_frames
        self._n_frames += 1
        self.counts["frames"] += 1
        if self.anchor is None:
            self.anchor = stamp
        if index % (int(self.config.skip) + 1):
            self.counts["frames_skipped"] += 1
            return
        where = f"{self.topics.image} at stamp {stamp:.9f} s"
        try:
            rgb = rm.decode_color(_Plane(msg), _TYPES[msgtype], where)
            depth = None
            if depth_msg is not None:
                depth = rm.decode_depth(_Plane(depth_msg), rm.IMAGE,
                                        f"{self.topics.depth} at stamp "
                                        f"{_stamp_s(depth_msg.header.stamp):.9f} s")
        except JaxcompError as e:
            self.counts["bad_image"] += 1
            self._warn("bad-image", f"{e}; dropped")
            return
        h, w = self.camera.height, self.camera.width
        if rgb.shape[:2] != (h, w) or (depth is not None and depth.shape != (h, w)):
            self.counts["wrong_size"] += 1
            got = rgb.shape[1::-1] if rgb.shape[:2] != (h, w) else depth.shape[::-1]
            self._warn("size", f"{where}: image or depth is {got[0]}x{got[1]}, camera_info "
                       f"{w}x{h}; dropped")
            return
        self.counts["frames_sent"] += 1
        self._link.push(receive + self.config.delay_s, _FRAME,
                        SourceFrame(index, stamp, rgb, depth, None))

    def _release(self, t: float) -> None:
        """Hands every delayed event due by ``t`` to the runtime, in time order."""
        for at, kind, payload in self._link.pop_until(t):
            if kind == _ODOM:
                self.runtime.on_odometry(payload[0], payload[1], at)
            else:
                self.runtime.on_frame(payload, at)

    def _warn(self, key: str, message: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.log(f"warning: {message}")

    # ---------------------------------------------------------------- the graph
    def precompile(self, size: tuple[int, int]) -> dict[str, float]:
        """Compiles both stages for a ``(width, height)`` camera before any message (with a
        nominal K and mount: neither is static). Returns the compile times [s]."""
        w, h = int(size[0]), int(size[1])
        K = np.array([[w, 0.0, (w - 1) / 2], [0.0, w, (h - 1) / 2], [0.0, 0.0, 1.0]])
        runtime = self._build(CameraModel(w, h, K, np.eye(4)))
        try:
            self.compile_s = self._warmup(runtime)
        finally:
            runtime.close()
        return self.compile_s

    def _meta(self, camera: CameraModel):
        return SequenceMeta(name=self.config.name, stage=self.config.stage or "unknown",
                            rate_hz=float(self.config.fps), width=camera.width,
                            height=camera.height, K=camera.K, depth_scale=1000.0,
                            depth_range=(0.2, 20.0), T_base_camera=camera.T_base_camera,
                            source={"ros": True}, terrain=self.config.terrain)

    def _build(self, camera: CameraModel) -> Runtime:
        self.graph = build(self.config.graph, camera.height, camera.width, self._meta(camera),
                           warn=self.log)
        if "dynamics" in self.graph.provenance and "dynamics" not in self._warned:
            self._warned.add("dynamics")  # one line, also when the graph is built again
            self.log(dynamics_line(self.graph.provenance["dynamics"]))
        rcfg = RuntimeConfig(fps=float(self.config.fps), sync=not self.realtime,
                             command_window=int(self.config.command_window))
        return Runtime(camera, self.graph.config, self.graph.params, rcfg,
                       use_sensor_depth=self.graph.use_sensor_depth,
                       adapt_from=self.graph.gains if self.config.graph.adapt else None,
                       clock=self.clock, robot=self.graph.robot)

    def _warmup(self, runtime: Runtime) -> dict[str, float]:
        cam = runtime.camera
        depth = np.ones((cam.height, cam.width), np.float32) if runtime.use_sensor_depth \
            else None
        frame = SourceFrame(-1, 0.0, np.zeros((cam.height, cam.width, 3), np.uint8), depth,
                            np.eye(4))
        return runtime.warmup(frame)

    def _mount(self, now: float) -> tuple[np.ndarray, str] | None:
        """T_base_camera and where it came from, as the bag reader resolves it (/tf_static
        chained from the odometry's child frame to the camera's, else the preset's); None:
        wait (for odometry, or for /tf_static a while after camera_info)."""

        if not self._odom_seen:
            return None
        base, cam = self._frames["base"], self._frames["camera"]
        if self._tf:
            T = tf_chain(self._tf, base, cam)
            if T is not None and np.all(np.isfinite(T)):
                return T, f"{self.topics.tf_static}: {base} -> {cam}"
        waited = now - self._camera_info[1] if math.isfinite(now) else math.inf
        if not self._tf_topic_seen and waited < TF_GRACE_S:
            return None
        preset = PRESETS.get(self.config.preset or "")
        if preset is not None and preset.T_base_camera is not None:
            return np.asarray(preset.T_base_camera, np.float64), f"preset {preset.name}"
        frames = sorted({f for e in self._tf for f in e[:2]})
        raise JaxcompError(
            f"no camera mount: {self.topics.tf_static} has no chain from the odometry child "
            f"frame {base!r} to the camera frame {cam!r} (frames: {', '.join(frames) or 'none'}"
            "), and no preset gives one")

    def _camera(self, msg, T_bc: np.ndarray) -> CameraModel:
        ci = rm.camera_info_fields(msg)
        where = f"{self.topics.camera_info}"
        K = ci["K"]
        why = K_problem(K) if np.all(np.isfinite(K)) else "not finite"
        if why is not None:
            raise JaxcompError(f"{where}: invalid K {K.tolist()}: {why}")
        rect = "rect" in (self.topics.camera_info or "") or "rect" in (self.topics.image or "")
        if np.any(ci["D"] != 0) and not rect:
            raise JaxcompError(f"{where}: non-zero distortion D={ci['D'].tolist()} and neither "
                               "it nor the image topic is a rectified stream ('rect' in the "
                               "name); jaxcomp needs rectified pinhole images")
        if ci["width"] < 1 or ci["height"] < 1:
            raise JaxcompError(f"{where}: size {ci['width']}x{ci['height']}")
        return CameraModel(int(ci["width"]), int(ci["height"]), K, np.asarray(T_bc, np.float64))

    def try_start(self) -> bool:
        """Builds the runtime once camera_info, odometry and the mount are known, then hands
        it the messages held meanwhile. Returns whether the runtime runs."""
        if self.runtime is not None:
            return True
        with self._lock:
            if self._camera_info is None:
                return False
            frame = str(self._camera_info[0].header.frame_id).lstrip("/")
            if frame:
                self._frames["camera"] = frame
            mount = self._mount(self.clock.now())
            if mount is None:
                return False
            camera = self._camera(self._camera_info[0], mount[0])
        self.mount_from = mount[1]
        runtime = self._build(camera)
        size = self.config.size
        if size is not None and tuple(size) != (camera.width, camera.height):
            self.log(f"note: the camera is {camera.width}x{camera.height}, not the --size "
                     f"{size[0]}x{size[1]} compiled for: compiling again")
        t0 = time.perf_counter()
        times = self._warmup(runtime)
        if not self.compile_s:
            self.compile_s = times
        self.log(f"camera {camera.width}x{camera.height}, mount from {self.mount_from}; "
                 f"stages ready in {time.perf_counter() - t0:.2f} s")
        with self._lock:
            self.camera, self.runtime = camera, runtime
            while self._held:
                self._process(*self._held.popleft())
            if self.realtime:
                self._release(self.clock.now())
        if self.realtime and (self.config.delay_s > 0 or self.config.odom_delay_s > 0):
            self._poller = threading.Thread(target=self._poll, name="jaxcomp-ros-link",
                                            daemon=True)
            self._poller.start()
        return True

    def _poll(self) -> None:
        """On the wall clock: hands delayed events over when they are due."""
        try:
            while not self._stop.wait(0.002):
                now = self.clock.now()
                if math.isfinite(now):
                    with self._lock:
                        self._release(now)
        except BaseException as e:
            self._error = e

    # ---------------------------------------------------------------- the display
    def step(self, t: float, due_wall: float = math.nan) -> DisplayFrame | None:
        """The display at time ``t``: hands over the events due, ticks the runtime and
        publishes its frame. Returns it (None before the runtime runs)."""
        self.check()
        if not self.try_start():
            return None
        with self._lock:
            self._release(t)
        df = self.runtime.tick(float(t), due_wall)
        self._account(df)
        if df.source_stamp is not None and df.raw is not None:
            self._publish(df)
        return df

    def dropped(self, t: float, due_wall: float = math.nan) -> DisplayFrame | None:
        """A tick the loop reached too late: counted, nothing rendered or published."""
        if self.runtime is None:
            return None
        df = self.runtime.dropped(float(t), due_wall)
        self._account(df)
        return df

    def _account(self, df: DisplayFrame) -> None:
        self.counts["ticks"] += 1
        self.counts["dropped_ticks"] += bool(df.dropped)
        self.counts["late_ticks"] += bool(df.late)
        if df.latency_ms is not None:
            self.latency_ms.append(float(df.latency_ms))

    def _publish(self, df: DisplayFrame) -> None:
        R = self.R
        cam = self._frames["camera"]
        self.publish("out", self._image(_ros_time(R, df.time), cam, df.image))
        self.publish("orig", self._image(_ros_time(R, df.source_stamp), cam, df.raw))
        T_wb = np.asarray(df.T_world_camera, np.float64) @ np.linalg.inv(
            self.camera.T_base_camera)
        t, q = pose_to_tq(T_wb)
        m = R.Odometry()
        m.header.stamp = _ros_time(R, df.time)
        m.header.frame_id = self._frames["odom"]
        m.child_frame_id = self._frames["base"]
        p, o = m.pose.pose.position, m.pose.pose.orientation
        p.x, p.y, p.z = (float(x) for x in t)
        o.x, o.y, o.z, o.w = (float(x) for x in q)
        self.publish("odom", m)
        self.counts["published"] += 1

    def _image(self, stamp, frame_id: str, rgb: np.ndarray):
        m = self.R.Image()
        m.header.stamp = stamp
        m.header.frame_id = frame_id
        m.height, m.width = int(rgb.shape[0]), int(rgb.shape[1])
        m.encoding, m.is_bigendian, m.step = "rgb8", 0, 3 * int(rgb.shape[1])
        m.data = np.ascontiguousarray(rgb, np.uint8).tobytes()
        return m

    def spin(self, is_shutdown: Callable[[], bool]) -> None:
        """The live display loop on the node's clock, until ``is_shutdown()``: each tick of
        ``anchor + k / fps`` from the first one to come, dropped when reached more than a
        period late.

        Raises:
          jaxcomp.interrupts.Interrupted: a SIGINT or SIGTERM came (checked each pass: the
            main thread polls; rospy's threads never see the signals).
        """
        period = 1.0 / float(self.config.fps)
        k = None
        started = time.monotonic()
        while not is_shutdown():
            interrupts.checkpoint("work")
            self.check()
            if not self.try_start() or self.anchor is None:
                if time.monotonic() - started > WAIT_NOTE_S:
                    self._warn("waiting", f"still waiting for {self.waiting_for()}")
                time.sleep(0.005)
                continue
            if k is None:
                now = self.clock.now()
                if not math.isfinite(now):  # ROS time not started yet
                    time.sleep(0.005)
                    continue
                k = max(0, math.ceil((now - self.anchor) / period - 1e-6))
            tau = self.anchor + k / float(self.config.fps)
            k += 1
            self.clock.sleep_until(tau)
            if is_shutdown():
                break
            _safe_point()  # a signal during the wait: not this tick
            due = self.clock.wall(tau)
            if self.clock.now() > tau + period:
                self.dropped(tau, due)
            else:
                self.step(tau, due)

    def waiting_for(self) -> str:
        """What the node still waits for before it displays anything (for a note)."""
        t = self.topics
        if self._camera_info is None:
            return f"camera_info on {t.camera_info}"
        if not self._odom_seen:
            return f"odometry on {t.odom}"
        if self.runtime is None:
            return f"the camera mount ({t.tf_static})"
        return f"the first image on {t.image}" + (f" with depth on {t.depth}" if t.depth else "")

    def check(self) -> None:
        """Re-raises an error of the link thread or the runtime's receiver."""
        if self._error is not None:
            raise self._error
        if self.runtime is not None:
            self.runtime.receiver.check()

    def stats(self) -> dict[str, Any]:
        """A JSON-able summary: counts, latency percentiles, the graph."""

        rec = [r.get("status") for r in self.runtime.receiver.records] if self.runtime else []
        return {
            "format": "jaxcomp-ros/1", "settings": _settings(self.config),
            "graph": self.graph.provenance if self.graph is not None else None,
            "mount_from": self.mount_from, "anchor_s": self.anchor, "counts": dict(self.counts),
            "receiver": {s: rec.count(s) for s in sorted(set(rec), key=str)},
            "latency_ms": _percentiles(self.latency_ms), "compile_s": self.compile_s,
        }

    def close(self) -> None:
        """Stops the link thread and the runtime's receiver."""
        self._stop.set()
        if self._poller is not None:
            self._poller.join(timeout=5)
        if self.runtime is not None:
            self.runtime.close()


def _settings(config: NodeConfig) -> dict[str, Any]:
    d = dataclasses.asdict(config)
    d["topics"] = dataclasses.asdict(config.resolved_topics())
    return d


# ------------------------------------------------------------------------------ the node
def run_node(config: NodeConfig, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Runs the live node until ROS shuts it down (Ctrl-C); returns :meth:`RosNode.stats`.

    Raises:
      JaxcompError: ROS 1 missing, no master, a checkpoint or camera that cannot be used,
        stamps off the ROS clock (one line).
    """
    say = log or (lambda m: print(m, file=sys.stderr))
    R = import_ros()
    rospy = R.rospy
    # local: optional dependency (ROS 1: rospy, genpy and the message packages)
    import rosgraph

    if config.graph.dynamics is not None:  # its group for --terrain, before ROS starts
        # local: only with --dynamics (the data layer's loader)
        from jaxcomp.data.gains import load_dynamics

        _check_group(config, load_dynamics(config.graph.dynamics))
    if not rosgraph.is_master_online():
        raise JaxcompError(f"no ROS master at {rosgraph.get_master_uri()}: start roscore (or "
                           "set ROS_MASTER_URI)")
    # rospy's own SIGINT handling off: Ctrl-C (and SIGTERM) go through jaxcomp.interrupts (or,
    # without its handlers, Python's KeyboardInterrupt), the display loop stops at its next
    # pass, the node closes and the command exits 130 (143), not 0.
    rospy.init_node(config.name, argv=[sys.argv[0]], anonymous=False, disable_signals=True)
    clock = RosClock(rospy)
    pubs = {"out": rospy.Publisher(BAG_TOPICS["out"], R.Image, queue_size=4),
            "orig": rospy.Publisher(BAG_TOPICS["orig"], R.Image, queue_size=4),
            "odom": rospy.Publisher(BAG_TOPICS["odom"], R.Odometry, queue_size=16)}
    node = RosNode(config, lambda key, msg: pubs[key].publish(msg), clock, say, R)
    subs = []
    interrupted = False
    try:
        if config.size is not None:
            t0 = time.perf_counter()
            node.precompile(config.size)
            say(f"compiled the receiver and display stages for {config.size[0]}x"
                f"{config.size[1]} in {time.perf_counter() - t0:.1f} s")
        topics = node.topics
        for role in ("camera_info", "tf_static", "odom", "cmd", "image", "depth"):
            name = getattr(topics, role)
            if name is None:
                continue
            big = role in ("image", "depth")
            subs.append(rospy.Subscriber(name, rospy.AnyMsg, _callback(node, role, R),
                                         queue_size=4 if big else 200,
                                         buff_size=2**24 if big else 65536, tcp_nodelay=True))
        say(f"jaxcomp ros: ready: {config.name} subscribed to "
            f"{', '.join(s.name for s in subs)}; publishing {', '.join(BAG_TOPICS.values())} "
            f"at {config.fps:g} FPS")
        node.spin(rospy.is_shutdown)
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        for s in subs:
            s.unregister()
        node.close()
        stats = node.stats()
        stats["interrupted"] = interrupted
        if config.stats is not None:
            write_json(config.stats, stats)
        rospy.signal_shutdown("jaxcomp ros: stopped")
    c = stats["counts"]
    say(f"jaxcomp ros: {c['published']} frames published, {c['dropped_ticks']} dropped, "
        f"{c['late_ticks']} late of {c['ticks']} ticks; {c['frames_sent']} of {c['frames']} "
        f"frames sent to the runtime")
    return stats


def _callback(node: RosNode, role: str, R):
    """A rospy.AnyMsg callback: the connection's type picks the class (Image or
    CompressedImage, Twist or TwistStamped); errors stop the node on its main thread."""

    def cb(raw) -> None:
        if node._error is not None:
            return
        try:
            msgtype = raw._connection_header["type"]
            cls = R.classes.get(msgtype)
            if cls is None:
                node._warn(f"type-{role}", f"{getattr(node.topics, role)}: type {msgtype} is "
                           f"not {' or '.join(_ROLE_TYPES[role])}; ignored")
                return
            node.handle(role, cls().deserialize(raw._buff), msgtype=msgtype)
        except BaseException as e:
            node._error = e

    return cb

"""Where the display's frames go: mp4 videos, a ROS bag and the per-tick scores, on their own
thread.

:class:`OutputWriter` takes each :class:`~jaxcomp.runtime.core.DisplayFrame` from a queue (the
display thread only hands it over) and

* scores the compensated frame and the delayed raw frame against the tick's ground truth
  (PSNR and SSIM of the uint8 frames, :mod:`jaxcomp.metrics`), where the tick has one;
* writes ``compensated.mp4`` (the operator's feed) and ``side_by_side.mp4`` (delayed raw |
  compensated | ground truth, with an overlay of the shown frame's link delay, its age, the
  display's FPS and STALE when it is stale), each mp4v at the display rate (:class:`VideoSink`);
* writes ``out.bag`` (:class:`BagSink`): ``/pred/out_img`` and ``/pred/orig_img`` as
  ``sensor_msgs/Image`` rgb8 (or JPEG ``CompressedImage`` on ``.../compressed``) and
  ``/pred/odom`` (``nav_msgs/Odometry``, the predicted base pose), with real header stamps.

Every file is written under a hidden temporary name and renamed when it is closed, also when
the run is interrupted, so that a video or a bag is valid up to its last frame; a killed run
leaves only the temporary names (:func:`remove_partials` clears them before the next run). A
writer interrupted while it opens its files removes them (:meth:`OutputWriter.discard`).

**A full disk.** OpenCV's video writer reports no write errors and writes the mp4's index when
it is released, so a video that filled the disk would be left without one (unplayable).
Before each frame the sinks ask the output folder's filesystem for its free space
(:func:`free_bytes`, ``os.statvfs``) and stop with ``OSError(ENOSPC)`` while there is still
room for the frame, every file's index and :data:`RESERVE_BYTES` more, so that closing the
videos and the bag still succeeds; a video that cannot be read back after it is closed is
removed.
"""

from __future__ import annotations

import errno
import math
import os
import queue
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import Writer as Writer2

from jaxcomp import interrupts, metrics
from jaxcomp._io import remove_stale_partials, usual_mode
from jaxcomp.data import rosbag_msgs as rm
from jaxcomp.data.bag.write import BAG_FRAMES
from jaxcomp.errors import BagError, JaxcompError
from jaxcomp.runtime.core import CameraModel, DisplayFrame, background_thread
from jaxcomp.runtime.panels import PANEL_LABELS, compose_panels, label_height, overlay

__all__ = ["VideoSink", "BagSink", "OutputWriter", "BAG_TOPICS", "PANEL_LABELS", "overlay",
           "free_bytes", "remove_partials", "RESERVE_BYTES", "FREE_BYTES_ENV"]

BAG_TOPICS = {"out": "/pred/out_img", "orig": "/pred/orig_img", "odom": "/pred/odom"}
_RED, _WHITE = (255, 64, 64), (255, 255, 255)

# Room always left free on the outputs' filesystem while they are written: what closing them
# needs beyond the per-file estimates (the mp4s' indexes, the bag's last chunk and index, the
# final stats.json), with a margin.
RESERVE_BYTES = 4 << 20
_INDEX_BYTES_PER_FRAME = 32  # an mp4's index entries per frame (stsz, stts, stco, stss)
_INDEX_BYTES_PER_MESSAGE = 64  # a ROS 1 bag's index entry per message, a ROS 2 row's
# For tests: the outputs' filesystem has this many bytes, less what the output folder holds.
FREE_BYTES_ENV = "JAXCOMP_TEST_FREE_BYTES"


def _partial(path: Path) -> Path:
    """A hidden temp name beside ``path`` that keeps its extension (cv2 picks by it)."""
    return path.with_name(f".{path.stem}.partial{path.suffix}")


def _folder_bytes(folder: Path) -> int:
    total = 0
    for root, _dirs, files in os.walk(folder):
        for f in files:
            try:
                total += os.lstat(os.path.join(root, f)).st_size
            except OSError:  # removed meanwhile (a partial renamed into place)
                pass
    return total


def free_bytes(folder: str | os.PathLike) -> int:
    """The bytes this process may still write on the filesystem of ``folder`` (``statvfs``).

    With ``JAXCOMP_TEST_FREE_BYTES=N`` set (tests): ``N`` less what ``folder`` holds, a disk
    of N bytes that fills as the outputs grow.
    """
    test = os.environ.get(FREE_BYTES_ENV)
    if test:
        return int(float(test)) - _folder_bytes(Path(folder))
    st = os.statvfs(folder)
    return int(st.f_bavail) * int(st.f_frsize)


def _check_room(folder: Path, need: int, path: Path) -> None:
    """Raises ENOSPC naming ``path`` unless ``need`` bytes and :data:`RESERVE_BYTES` are
    free where ``folder`` lies."""
    free = free_bytes(folder)
    if free < need + RESERVE_BYTES:
        raise OSError(errno.ENOSPC, f"no space left on device ({max(free, 0) / 2**20:.2f} MiB "
                      f"free, {(need + RESERVE_BYTES) / 2**20:.2f} MiB needed to write on and "
                      f"close the outputs); stopped while they can still be closed",
                      str(path))


def remove_partials(folder: str | os.PathLike, names: tuple[str, ...]) -> None:
    """Removes the temporary files of outputs ``names`` (file or folder names in ``folder``)
    that an earlier run, killed or interrupted, left: the videos' ``.NAME.partial.EXT`` and
    the ``.NAME.partial-*`` of :func:`jaxcomp._io.remove_stale_partials` (the bag's folders)."""
    folder = Path(folder)
    for name in names:
        remove_stale_partials(folder / name)
        _partial(folder / name).unlink(missing_ok=True)


class VideoSink:
    """An mp4v video written frame by frame, renamed into place on :meth:`close`.

    Args:
      path: the .mp4 to write.
      fps: frame rate.
      size: (width, height).
    """

    def __init__(self, path: Path, fps: float, size: tuple[int, int]) -> None:
        self.path = Path(path)
        self.tmp = _partial(self.path)
        self.size = size
        self.frames = 0
        self.writer = cv2.VideoWriter(str(self.tmp), cv2.VideoWriter_fourcc(*"mp4v"),
                                      float(fps), size)
        if not self.writer.isOpened():
            self.tmp.unlink(missing_ok=True)
            raise JaxcompError(f"{self.tmp}: cannot open an mp4v video writer")

    def write(self, rgb: np.ndarray) -> None:
        """Appends one (H, W, 3) uint8 RGB frame.

        Raises:
          OSError: ENOSPC, the filesystem has no room for the frame (at most its raw size)
            and the index beside :data:`RESERVE_BYTES` (nothing is written then).
        """
        _check_room(self.path.parent, rgb.nbytes + _INDEX_BYTES_PER_FRAME * (self.frames + 1),
                    self.path)
        self.writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        self.frames += 1

    def close(self) -> int:
        """Finalises the file; returns the number of frames (no file when there are none).

        Raises:
          OSError: the closed file cannot be read back as a video (its index could not be
            written: a full disk); it is removed.
        """
        self.writer.release()
        if self.frames and self.tmp.exists() and self.tmp.stat().st_size > 0:
            if not _readable_video(self.tmp):
                self.tmp.unlink(missing_ok=True)
                raise OSError(errno.EIO, "the closed video cannot be read back (no room for "
                              "its index?); removed", str(self.path))
            usual_mode(self.tmp)
            os.replace(self.tmp, self.path)
        else:
            self.tmp.unlink(missing_ok=True)
        return self.frames

    def discard(self) -> None:
        """Closes and removes the file (a run stopped before its first frame)."""
        self.writer.release()
        self.tmp.unlink(missing_ok=True)


def _readable_video(path: Path) -> bool:
    """Whether OpenCV opens ``path`` and finds frames in it (an mp4 without its index has
    none)."""
    cap = cv2.VideoCapture(str(path))
    try:
        return bool(cap.isOpened()) and cap.get(cv2.CAP_PROP_FRAME_COUNT) > 0
    finally:
        cap.release()


class BagSink:
    """The node's topics as a ROS 1 bag (default) or a ROS 2 bag folder.

    Every message's receive time is its tick's display time. ``/pred/out_img`` is stamped with
    the display time (the moment it depicts), ``/pred/orig_img`` with the shown frame's own
    capture stamp, ``/pred/odom`` (frame odom -> base_link) with the display time. Ticks before
    the first frame arrives, and dropped ticks, publish nothing.

    Args:
      path: ``out.bag`` (ROS 1) or a folder (ROS 2).
      camera: the camera (its mount turns the rendered camera pose into the base pose).
      ros2: write ROS 2 (sqlite3).
      images: "rgb8" (``sensor_msgs/Image``) or "jpeg" (``CompressedImage`` on
        ``<topic>/compressed``).
    """

    def __init__(self, path: Path, camera: CameraModel, ros2: bool = False,
                 images: str = "rgb8") -> None:
        if images not in ("rgb8", "jpeg"):
            raise JaxcompError(f"bag images must be rgb8 or jpeg, got {images!r}")
        self.path, self.ros2, self.images = Path(path), ros2, images
        self.fac = rm.MessageFactory(ros2)
        self.inv_bc = np.linalg.inv(np.asarray(camera.T_base_camera, np.float64))
        self.frames = BAG_FRAMES
        self.messages = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp_parent = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.partial-",
                                                dir=self.path.parent))
        self.tmp = self.tmp_parent / self.path.name
        self._pending = 0  # bytes a ROS 1 writer holds in its chunk (written when it closes)
        self._opened = False
        try:
            self.writer = Writer2(self.tmp, version=Writer2.VERSION_LATEST) if ros2 else \
                Writer1(self.tmp)
            self.writer.open()
            self._opened = True
            img_type = rm.COMPRESSED_IMAGE if images == "jpeg" else rm.IMAGE
            suffix = "/compressed" if images == "jpeg" else ""
            self.topics = {"out": BAG_TOPICS["out"] + suffix,
                           "orig": BAG_TOPICS["orig"] + suffix, "odom": BAG_TOPICS["odom"]}
            self.conns = {
                "out": self.writer.add_connection(self.topics["out"], img_type,
                                                  typestore=self.fac.ts),
                "orig": self.writer.add_connection(self.topics["orig"], img_type,
                                                   typestore=self.fac.ts),
                "odom": self.writer.add_connection(self.topics["odom"], rm.ODOMETRY,
                                                   typestore=self.fac.ts),
            }
        except BaseException:
            self.discard()
            raise

    def _ns(self, t: float) -> int:
        if not 0 <= t < 2**31:
            raise BagError(f"{self.path}: time {t!r} s is outside ROS time [0, 2^31) s")
        return round(float(t) * 1e9)

    def _image(self, ns: int, rgb: np.ndarray):
        cam = self.frames["camera"]
        if self.images == "jpeg":
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, 90])
            if not ok:
                raise JaxcompError(f"{self.path}: cannot JPEG-encode a frame")
            return self.fac.compressed_image(ns, cam, buf.tobytes(), "jpeg")
        return self.fac.image(ns, cam, np.ascontiguousarray(rgb), "rgb8")

    def write(self, df: DisplayFrame) -> None:
        """Writes one tick's three messages (nothing before the first frame or when
        dropped)."""
        if df.source_stamp is None or df.dropped or df.raw is None:
            return
        ns = self._ns(df.time)
        T_wb = np.asarray(df.T_world_camera, np.float64) @ self.inv_bc
        msgs = ((self.conns["out"], self.fac.serialize(self._image(ns, df.image))),
                (self.conns["orig"], self.fac.serialize(self._image(self._ns(df.source_stamp),
                                                                    df.raw))),
                (self.conns["odom"], self.fac.serialize(self.fac.odometry(
                    ns, self.frames["odom"], self.frames["base"], T_wb))))
        size = sum(len(m) for _, m in msgs)
        # Room for these messages, the chunk the writer still holds (ROS 1: written at the
        # latest when it closes) and the index, beside the reserve.
        _check_room(self.path.parent, size + self._pending
                    + _INDEX_BYTES_PER_MESSAGE * (self.messages + 3), self.path)
        for conn, m in msgs:
            self.writer.write(conn, ns, m)
        self.messages += 3
        if not self.ros2:
            chunks = getattr(self.writer, "chunks", None)
            self._pending = chunks[-1].data.tell() if chunks else 0

    def close(self) -> int:
        """Closes the bag (valid up to its last message) and renames it into place; returns
        the number of messages (no bag when there are none)."""
        if not self.messages:
            self.discard()
            return 0
        try:
            self.writer.close()
            if self.tmp.is_dir():
                usual_mode(self.tmp, directory=True)
                for f in self.tmp.iterdir():
                    usual_mode(f)
            else:
                usual_mode(self.tmp)
            if self.path.exists():
                if self.path.is_dir():
                    shutil.rmtree(self.path)
                else:
                    self.path.unlink()
            os.replace(self.tmp, self.path)
        finally:
            shutil.rmtree(self.tmp_parent, ignore_errors=True)
        return self.messages

    def discard(self) -> None:
        """Closes the writer if it opened and removes the temporary bag (a run stopped before
        its first message)."""
        try:
            if self._opened:
                self.writer.close()
        except Exception:  # the bag goes anyway
            pass
        finally:
            self._opened = False
            shutil.rmtree(self.tmp_parent, ignore_errors=True)


@jax.jit
def _score(pred: jax.Array, truth: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(B,) PSNR [dB] and SSIM of uint8 batches (B, H, W, 3)."""
    x = pred.astype(jnp.float32) / 255.0
    y = truth.astype(jnp.float32) / 255.0
    return metrics.psnr(x, y), metrics.ssim(x, y)


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


class OutputWriter:
    """The output thread: scores, side-by-side panels, videos and the bag.

    Args:
      out_dir: where compensated.mp4, side_by_side.mp4 (and the bag) go.
      camera: the camera.
      fps: the display rate.
      ground_truth: index -> (H, W, 3) uint8 the source frame (called on this thread).
      bag: makes the :class:`BagSink` (called on this thread, which alone writes it: a ROS 2
        bag's sqlite3 connection belongs to the thread that opened it), or None.
      videos: write the two videos.
      score: score each tick against its ground truth (PSNR and SSIM cost this thread about
        as much as the display's render; off for wall-clock timing on a small CPU).

    Raises:
      JaxcompError: an output that cannot be opened.
      KeyboardInterrupt: an interrupt while the files open; they are removed
        (:meth:`discard`) before it goes on.
    """

    def __init__(self, out_dir: Path, camera: CameraModel, fps: float,
                 ground_truth: Callable[[int], np.ndarray],
                 bag: Callable[[], BagSink] | None = None, videos: bool = True,
                 score: bool = True) -> None:
        self._strip = label_height(camera.width)
        self.out_dir, self.camera, self.fps = Path(out_dir), camera, float(fps)
        self.ground_truth, self._make_bag, self.score = ground_truth, bag, score
        self.bag: BagSink | None = None
        w, h = camera.width, camera.height
        # Opened on the output thread, whose lowered priority the encoders' threads inherit.
        self._video_specs = {"compensated": (w, h), "side_by_side": (3 * w, h + self._strip)}
        self._videos = bool(videos)
        self.videos: dict[str, VideoSink] = {}
        self.rows: list[dict[str, Any]] = []
        self._queue: queue.Queue = queue.Queue()
        self._error: BaseException | None = None
        self._recent: list[float] = []
        self.counts: dict[str, int] = {}
        self._discarding = False
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._work, name="jaxcomp-outputs", daemon=True)
        self._thread.start()
        try:
            self._ready.wait()
            self.check()
            interrupts.point("writer")  # the temporary files are open
        except BaseException:  # an output that cannot be opened, or Ctrl-C: nothing is left
            self.discard()
            raise

    def put(self, df: DisplayFrame, gt_index: int) -> None:
        """Hands one tick over (returns at once); ``gt_index`` -1: no ground truth."""
        self.check()
        self._queue.put((df, int(gt_index)))

    def check(self) -> None:
        """Re-raises an error of the output thread on the caller's thread."""
        if self._error is not None:
            raise self._error

    def _work(self) -> None:
        try:
            background_thread()
            if self._videos:
                for name, size in self._video_specs.items():
                    self.videos[name] = VideoSink(self.out_dir / f"{name}.mp4", self.fps, size)
            if self._make_bag is not None:
                self.bag = self._make_bag()
            if self.score:  # compiled before the first tick, not during it
                z = jnp.zeros((2, self.camera.height, self.camera.width, 3), jnp.uint8)
                jax.block_until_ready(_score(z, z))
        except BaseException as e:
            self._error = e
            if self.bag is not None:
                self.bag.discard()
                self.bag = None
            return
        finally:
            self._ready.set()
        try:
            while True:
                item = self._queue.get()
                if item is None:
                    return
                if self._error is not None:
                    continue  # drain: the caller sees the error
                try:
                    self._write(*item)
                except BaseException as e:
                    self._error = e
        finally:
            if self.bag is not None and self._discarding:
                self.bag.discard()
            elif self.bag is not None:
                try:
                    self.counts["bag_messages"] = self.bag.close()
                except BaseException as e:
                    self._error = self._error or e

    def _close_videos(self) -> None:
        videos, self.videos = self.videos, {}
        for name, sink in videos.items():
            try:
                self.counts[f"{name}.mp4"] = sink.close()
            except BaseException as e:  # the other files are still closed
                self._error = self._error or e

    def _fps(self, df: DisplayFrame) -> float:
        # The display's rate over the last second: emitted frames on the wall clock, ticks on
        # simulated time.
        if df.dropped:
            return self._recent_rate()
        t = df.emitted_wall if math.isfinite(df.emitted_wall) else df.time
        self._recent.append(t)
        while self._recent and self._recent[0] < t - 1.0 + 1e-9:
            self._recent.pop(0)
        return self._recent_rate()

    def _recent_rate(self) -> float:
        r = self._recent
        return (len(r) - 1) / (r[-1] - r[0]) if len(r) > 1 and r[-1] > r[0] else self.fps

    def _write(self, df: DisplayFrame, gt_index: int) -> None:
        t0 = time.perf_counter()
        h, w = self.camera.height, self.camera.width
        # Without scoring the ground truth is still shown (it is read anyway).
        truth = self.ground_truth(gt_index) if gt_index >= 0 else None
        row = df.row()
        row["gt_index"] = gt_index if gt_index >= 0 else None
        timing = {k: row.pop(k) for k in ("plan_ms", "display_ms", "latency_ms")}
        scores = {"psnr_compensated": None, "psnr_raw": None, "ssim_compensated": None,
                  "ssim_raw": None}
        if self.score and truth is not None and df.raw is not None:
            p, s = _score(jnp.asarray(np.stack([df.image, df.raw])),
                          jnp.asarray(np.stack([truth, truth])))
            p, s = np.asarray(p), np.asarray(s)
            scores = {"psnr_compensated": _finite(p[0]), "psnr_raw": _finite(p[1]),
                      "ssim_compensated": _finite(s[0]), "ssim_raw": _finite(s[1])}
        row.update(scores)
        fps = self._fps(df)
        if self.videos:
            self.videos["compensated"].write(df.image)
            blank = np.full((h, w, 3), 48, np.uint8)
            raw = df.raw if df.raw is not None else blank
            gt = truth if truth is not None else blank
            if df.source_stamp is None:
                lines = [("waiting for the first frame", _WHITE)]
                labels = PANEL_LABELS
            else:
                lines = [(f"delay {row['delay_ms']:.0f} ms age {row['age_ms']:.0f} ms "
                          f"{fps:.1f} FPS", _WHITE)]
                if df.stale:
                    lines.append(("STALE", _RED))
                labels = (f"{PANEL_LABELS[0]} {row['horizon_ms']:.0f} ms", PANEL_LABELS[1],
                          PANEL_LABELS[2] if truth is not None else "no ground truth")
            panel = compose_panels((raw, overlay(df.image, lines), gt), labels)
            self.videos["side_by_side"].write(panel)
        if self.bag is not None:
            self.bag.write(df)
        timing["output_ms"] = (time.perf_counter() - t0) * 1e3
        row["fps"] = fps
        row["timing"] = timing
        self.rows.append(row)

    def close(self) -> dict[str, int]:
        """Writes what is queued, then finalises every file (also after an error).

        Returns:
          {"compensated.mp4": frames, "side_by_side.mp4": frames, "bag_messages": n}.

        Raises:
          The output thread's error, if it had one (after the files are finalised).
        """
        self._queue.put(None)
        self._thread.join()  # the thread closes the bag
        self._close_videos()
        self.check()
        return dict(self.counts)

    def discard(self) -> None:
        """Stops the thread and removes every file it opened, finalising none (a run stopped
        before its first tick was handed over). Errors of the thread are dropped."""
        self._discarding = True
        self._ready.wait()
        self._queue.put(None)
        self._thread.join()  # the thread removes the bag
        videos, self.videos = self.videos, {}
        for sink in videos.values():
            sink.discard()

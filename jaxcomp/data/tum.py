"""TUM RGB-D directories, in the benchmark's own layout, imported as ``jaxcomp-sequence/1``.

The layout (that of the TUM RGB-D benchmark, and of the many RGB-D datasets that copied it)::

    DIR/rgb.txt            timestamp filename     (colour images, one line each)
    DIR/depth.txt          timestamp filename     (16-bit depth PNGs, metres = value / 5000)
    DIR/groundtruth.txt    timestamp tx ty tz qx qy qz qw
    DIR/rgb/*.png, DIR/depth/*.png

Lines that start with ``#`` and blank lines are skipped. Every list must be sorted (strictly
increasing timestamps). The ground truth is the colour camera's optical centre in the world,
camera-to-world, OpenCV camera axes: it *is* the sequence's pose column, so ``T_base_camera``
is the identity (there is no robot).

The import (:func:`extract_tum`):

1. pairs each colour image with the depth image nearest its stamp, if that is within
   ``sync_tolerance_s`` (0.02 s, as the benchmark's ``associate.py``): else the frame is
   dropped *without depth*;
2. interpolates the ground truth at the colour stamp (linear in position, slerp in rotation)
   between the two samples around it, if they are at most ``gt_max_gap_s`` apart (a sample
   exactly at the stamp is taken as is): else the frame is dropped *without pose*. A frame is
   counted once, under the first reason;
3. with ``rate_hz``, keeps of the remaining frames the one nearest each tick of a clock at
   that rate started at the first (as ``jaxcomp extract`` does for bags);
4. takes K from ``K`` or the ``camera`` preset (:data:`CAMERAS`, the published calibrations of
   the benchmark's three cameras, for its 640x480 images); the distorted freiburg1 and
   freiburg2 images are undistorted with OpenCV (colour bilinearly, depth with the nearest
   neighbour, so no depth is invented between surfaces), keeping K;
5. writes the frames through :class:`~jaxcomp.data.sequence.SequenceWriter` with
   ``depth_scale`` 5000 (the depth values are stored unchanged) and ``"has_commands": false``
   (the data records no operator commands), and copies the directory's README/LICENSE files
   beside them, so that a licence's attribution travels with the frames.

Every problem of the input (a missing list or image, a line that is not numbers, an unsorted
list, no colour frame with both depth and pose, an image of the wrong type or size) is one
:class:`~jaxcomp.errors.DatasetError` line naming the file; nothing is left in the output then.
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from jaxcomp import interrupts
from jaxcomp._io import check_output
from jaxcomp._progress import tqdm
from jaxcomp.data.poses import interpolate_poses, pose_from_tq
from jaxcomp.data.sequence import SequenceMeta, SequenceWriter
from jaxcomp.data.sequence.reader import decode_image
from jaxcomp.data.sequence.schema import STAGES, TERRAIN_PATTERN, K_problem
from jaxcomp.data.stamps import nearest_index, select_rate
from jaxcomp.domains import check_fields, setting
from jaxcomp.errors import ConfigError, DatasetError

__all__ = ["CAMERAS", "DEPTH_SCALE", "TumCamera", "TumConfig", "TumList", "TumImport",
           "read_list", "read_groundtruth", "associate", "interpolate_groundtruth",
           "undistort_maps", "check_tum_paths", "extract_tum"]

DEPTH_SCALE = 5000.0  # the benchmark's depth PNG units per metre
_SLACK_S = 1e-9  # stamps carry microseconds: a difference equal to a tolerance is within it


@dataclass(frozen=True)
class TumCamera:
    """A published calibration of the benchmark's colour cameras.

    Attributes:
      fx, fy, cx, cy: pinhole intrinsics [px] at ``size``.
      distortion: OpenCV (k1, k2, p1, p2, k3), or None for undistorted images.
      size: (width, height) of the images the calibration is for.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] | None = None
    size: tuple[int, int] = (640, 480)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsics."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


# The calibrations published with the benchmark (OpenCV model).
CAMERAS: dict[str, TumCamera] = {
    "fr1": TumCamera(517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": TumCamera(520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": TumCamera(535.4, 539.2, 320.1, 247.6, None),  # already undistorted
}


@dataclass(frozen=True)
class TumConfig:
    """Options of :func:`extract_tum` (the domains are declared on the fields, as
    :class:`jaxcomp.data.bag.ExtractConfig`'s).

    Attributes:
      camera: a key of :data:`CAMERAS` (its K and distortion), or None (then ``K`` is needed).
      K: (3, 3) intrinsics as nested tuples, overriding the camera's K (its distortion, if
        any, still applies): e.g. for downscaled images.
      rate_hz: keep the frame nearest each tick of a clock at this rate; None keeps all.
      sync_tolerance_s: max |colour stamp - depth stamp| for a frame to get that depth.
      gt_max_gap_s: max gap between the two ground-truth samples a pose is interpolated between.
      stage: crop stage written to sequence.json.
      terrain: terrain name written to sequence.json (None: none).
      depth_range: (min, max) valid depth [m] written to sequence.json; max <= 65535 / 5000.
      rgb_format: "png" (lossless, default) or "jpg"; "auto" is "png".
      jpeg_quality: JPEG quality for "jpg".
      overwrite: replace an existing output sequence.
      name: sequence name (default: the directory's name).
    """

    camera: str | None = setting(None, choices=tuple(CAMERAS))
    K: tuple[tuple[float, ...], ...] | None = None
    rate_hz: float | None = setting(None, gt=0.0)
    sync_tolerance_s: float = setting(0.02, ge=0.0)
    gt_max_gap_s: float = setting(0.2, gt=0.0)
    stage: str = setting("unknown", choices=STAGES)
    terrain: str | None = setting(None, pattern=TERRAIN_PATTERN)
    depth_range: tuple[float, float] = setting((0.2, 10.0), ge=0.0, sequence=True)
    rgb_format: str = setting("png", choices=("auto", "png", "jpg"))
    jpeg_quality: int = setting(95, ge=0, le=100)
    overwrite: bool = False
    name: str | None = setting(None, kind="str")

    def __post_init__(self) -> None:
        check_fields(self)
        if self.camera is None and self.K is None:
            raise ConfigError("a TUM RGB-D import needs intrinsics: --K fx,fy,cx,cy or "
                              f"--camera {'|'.join(CAMERAS)}")
        if self.K is not None:
            K = np.asarray(self.K, dtype=np.float64)
            if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K_problem(K) is not None:
                raise ConfigError(f"K: not pinhole intrinsics: {np.ravel(K).tolist()}")
        dr = tuple(float(x) for x in self.depth_range)
        top = 65535 / DEPTH_SCALE
        if len(dr) != 2 or not dr[0] < dr[1] <= top:
            raise ConfigError(f"depth_range must be MIN MAX with MIN < MAX <= {top:g} m (what "
                              f"a depth PNG holds at depth_scale {DEPTH_SCALE:g}), got "
                              f"{' '.join(f'{x:g}' for x in dr)}")


@dataclass(frozen=True)
class TumList:
    """One ``timestamp filename`` list (``rgb.txt`` or ``depth.txt``).

    Attributes:
      path: the list file.
      stamps: (N,) float64 strictly increasing timestamps [s].
      files: N paths, relative to the list's directory as written.
      lines: (N,) int64 line numbers (1-based), for messages.
    """

    path: Path
    stamps: np.ndarray
    files: list[str]
    lines: np.ndarray


def _rows(path: Path, n_fields: int, what: str) -> tuple[list[int], list[list[str]]]:
    """The data lines of a list: (line numbers, fields), comments and blank lines skipped."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing file (a TUM RGB-D directory has rgb.txt, "
                           "depth.txt and groundtruth.txt)") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: cannot read: {getattr(e, 'strerror', None) or e}") from None
    nums, rows = [], []
    for no, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        f = s.split()
        if len(f) != n_fields:
            raise DatasetError(f"{path}: line {no}: {len(f)} fields, expected {n_fields} "
                               f"({what})")
        nums.append(no)
        rows.append(f)
    if not rows:
        raise DatasetError(f"{path}: no entries (expected lines of {what})")
    return nums, rows


def _number(path: Path, no: int, name: str, text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise DatasetError(f"{path}: line {no}: {name} {text[:40]!r} is not a number") from None
    if not math.isfinite(x):
        raise DatasetError(f"{path}: line {no}: {name} {text[:40]!r} is not finite")
    return x


def _check_sorted(path: Path, lines: list[int], stamps: np.ndarray) -> None:
    bad = np.flatnonzero(np.diff(stamps) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise DatasetError(f"{path}: line {lines[i]}: timestamp {float(stamps[i])!r} is not "
                           f"after the previous line's {float(stamps[i - 1])!r} (the list must "
                           "be sorted)")


def read_list(path: str | os.PathLike) -> TumList:
    """Reads a ``timestamp filename`` list (``rgb.txt``, ``depth.txt``).

    Raises:
      DatasetError: the file is missing or unreadable, has no entries, a line is not
        ``timestamp filename``, a timestamp is not a finite number, or the stamps are not
        strictly increasing (naming the file and line).
    """
    path = Path(path)
    lines, rows = _rows(path, 2, "timestamp filename")
    stamps = np.array([_number(path, no, "timestamp", r[0]) for no, r in zip(lines, rows,
                                                                             strict=True)])
    _check_sorted(path, lines, stamps)
    return TumList(path, stamps, [r[1] for r in rows], np.asarray(lines, np.int64))


def read_groundtruth(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Reads ``groundtruth.txt``: ``timestamp tx ty tz qx qy qz qw`` lines.

    Returns:
      stamps: (N,) float64 strictly increasing [s].
      tq: (N, 7) float64 (tx, ty, tz, qx, qy, qz, qw), the quaternions normalised.

    Raises:
      DatasetError: as :func:`read_list`, or a quaternion that is not of unit length within
        0.01.
    """
    path = Path(path)
    names = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")
    lines, rows = _rows(path, 8, " ".join(names))
    v = np.array([[_number(path, no, n, x) for n, x in zip(names, r, strict=True)]
                  for no, r in zip(lines, rows, strict=True)])
    norm = np.linalg.norm(v[:, 4:], axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > 0.01)
    if bad.size:
        i = int(bad[0])
        raise DatasetError(f"{path}: line {lines[i]}: quaternion of length {norm[i]:.4g}, "
                           "expected a unit quaternion qx qy qz qw")
    _check_sorted(path, lines, v[:, 0])
    tq = v[:, 1:].copy()
    tq[:, 3:] /= norm[:, None]
    return v[:, 0].copy(), tq


def associate(colour: np.ndarray, depth: np.ndarray, tolerance_s: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """Pairs each colour stamp with the nearest depth stamp.

    Args:
      colour: (N,) colour stamps [s].
      depth: (M,) sorted depth stamps [s], M >= 1.
      tolerance_s: the largest |colour - depth| accepted.

    Returns:
      index: (N,) int64 the nearest depth image of each colour image.
      ok: (N,) bool whether it is within the tolerance.
    """
    colour = np.asarray(colour, np.float64)
    depth = np.asarray(depth, np.float64)
    index = nearest_index(depth, colour)
    ok = np.abs(depth[index] - colour) <= tolerance_s + _SLACK_S
    return index, ok


def interpolate_groundtruth(stamps: np.ndarray, tq: np.ndarray, query: np.ndarray,
                            max_gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The ground-truth pose at each query time: linear in position, slerp in rotation.

    A query exactly at a sample takes it; any other needs samples on both sides at most
    ``max_gap_s`` apart.

    Args:
      stamps: (N,) strictly increasing sample times [s], N >= 1.
      tq: (N, 7) samples (tx, ty, tz, qx, qy, qz, qw).
      query: (M,) times [s].
      max_gap_s: the largest gap between samples to interpolate across.

    Returns:
      poses: (M, 4, 4) float64 camera-to-world poses (the identity where ``ok`` is False).
      ok: (M,) bool whether the query has a pose.
    """
    stamps = np.asarray(stamps, np.float64)
    tq = np.asarray(tq, np.float64)
    query = np.asarray(query, np.float64)
    n = stamps.size
    j = np.searchsorted(stamps, query, side="left")  # first sample at or after the query
    jc = np.minimum(j, n - 1)
    exact = (j < n) & (stamps[jc] == query)
    inside = (j > 0) & (j < n)
    gap = np.where(inside, stamps[jc] - stamps[np.maximum(j - 1, 0)], np.inf)
    ok = exact | (inside & (gap <= max_gap_s + _SLACK_S))
    poses = np.repeat(np.eye(4)[None], query.size, axis=0)
    if ok.any():  # every ok query lies within the samples' span
        poses[ok] = interpolate_poses(stamps, pose_from_tq(tq[:, :3], tq[:, 3:]), query[ok])
    return poses, ok


def undistort_maps(K: np.ndarray, distortion, size: tuple[int, int]
                   ) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV remap tables that undistort ``size`` = (width, height) images, keeping K."""
    K = np.asarray(K, np.float64)
    D = np.asarray(distortion, np.float64)
    return cv2.initUndistortRectifyMap(K, D, None, K, tuple(int(x) for x in size),
                                       cv2.CV_32FC1)


@dataclass(frozen=True)
class TumImport:
    """What :func:`extract_tum` made of a directory.

    Attributes:
      path: the written sequence.
      colour_frames: colour images listed in rgb.txt.
      kept: frames written.
      without_depth: dropped: no depth image within the sync tolerance.
      without_pose: dropped: no ground truth to interpolate (a gap, or outside it).
      between_ticks: synced frames that the ``rate_hz`` clock did not keep.
    """

    path: Path
    colour_frames: int
    kept: int
    without_depth: int
    without_pose: int
    between_ticks: int

    def summary(self) -> str:
        """One line: the sequence, and how many frames were kept and dropped, and why."""
        line = (f"{self.path}: kept {self.kept} of {self.colour_frames} colour frames, dropped "
                f"{self.without_depth} without depth, {self.without_pose} without pose")
        if self.between_ticks:
            line += f", {self.between_ticks} between the rate's ticks"
        return line


_LISTS = ("rgb.txt", "depth.txt", "groundtruth.txt")
_NOTICE_PREFIXES = ("readme", "license", "licence", "copying", "notice")


def check_tum_paths(src: str | os.PathLike, out_dir: str | os.PathLike,
                    config: TumConfig) -> Path:
    """Refuses, before any work, an input that is not a TUM RGB-D directory or an output that
    cannot be written.

    Returns:
      The output sequence folder, ``out_dir/<config.name or the directory's name>``.

    Raises:
      DatasetError: ``src`` is not a folder or lacks one of the three lists, or the output
        exists and ``config.overwrite`` is not set.
      JaxcompError: ``out_dir`` or the output is a file or lies under one.
    """
    src = Path(src)
    if not src.is_dir():
        raise DatasetError(f"{src}: {'not a folder' if src.exists() else 'no such folder'} "
                           "(a TUM RGB-D directory holds rgb.txt, depth.txt, groundtruth.txt)")
    for name in _LISTS:
        if not (src / name).is_file():
            raise DatasetError(f"{src / name}: missing file (a TUM RGB-D directory holds "
                               f"{', '.join(_LISTS)})")
    out = Path(out_dir) / (config.name or src.resolve().name)
    check_output(out_dir, "dir", what="output folder")
    check_output(out, "dir", what="output sequence")
    if out.exists() and not config.overwrite:
        raise DatasetError(f"{out}: output sequence exists already (use --overwrite)")
    return out


def _missing_files(src: Path, lst: TumList, what: str) -> None:
    missing = [i for i, f in enumerate(lst.files) if not (src / f).is_file()]
    if missing:
        i = missing[0]
        raise DatasetError(f"{src / lst.files[i]}: missing {what} ({lst.path.name} line "
                           f"{lst.lines[i]}; {len(missing)} of {len(lst.files)} listed files "
                           "are missing)")


def _read(path: Path, what: str) -> np.ndarray:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise DatasetError(f"{path}: cannot read {what}: {e.strerror or e}") from None
    img = decode_image(data)
    if img is None:
        raise DatasetError(f"{path}: cannot decode {what}: not a complete PNG or JPEG file")
    return img


def _colour(path: Path) -> np.ndarray:
    img = _read(path, "colour image")
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and
                                                           img.shape[2] not in (3, 4)):
        raise DatasetError(f"{path}: colour image must be 8-bit grey, RGB or RGBA, got "
                           f"{img.dtype} {img.shape}")
    code = (cv2.COLOR_GRAY2RGB if img.ndim == 2 else
            cv2.COLOR_BGR2RGB if img.shape[2] == 3 else cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(img, code)


def _depth(path: Path) -> np.ndarray:
    img = _read(path, "depth image")
    if img.dtype != np.uint16 or img.ndim != 2:
        raise DatasetError(f"{path}: depth image must be a 16-bit single-channel PNG, got "
                           f"{img.dtype} {img.shape}")
    return img


def _spans(*named: tuple[str, np.ndarray]) -> str:
    return ", ".join(f"{n} {a[0]:.3f}..{a[-1]:.3f} s" for n, a in named)


def extract_tum(src: str | os.PathLike, out_dir: str | os.PathLike, config: TumConfig,
                progress: bool = False, report: Callable[[str], object] | None = None
                ) -> TumImport:
    """Imports one TUM RGB-D directory into ``out_dir/<its name>`` (the rules of the module
    docstring).

    Args:
      src: the TUM RGB-D directory.
      out_dir: parent folder of the output sequence.
      config: the import settings (K or the camera, tolerances, rate, ...).
      progress: a tqdm bar over the written frames.
      report: called with :meth:`TumImport.summary` once the sequence is written.

    Returns:
      The :class:`TumImport`.

    Raises:
      DatasetError: a missing or malformed list or image, an unsorted list, no colour frame
        with both depth and pose, images of mixed sizes, or a ``camera`` calibration for
        another image size without ``K``; nothing is left in ``out_dir`` then.
      JaxcompError: the output cannot be written (:func:`check_tum_paths`).
    """
    src = Path(src)
    out = check_tum_paths(src, out_dir, config)
    rgb = read_list(src / "rgb.txt")
    dep = read_list(src / "depth.txt")
    gt_t, gt_tq = read_groundtruth(src / "groundtruth.txt")
    _missing_files(src, rgb, "colour image")
    _missing_files(src, dep, "depth image")

    # Which colour frames have depth and a pose (each counted under its first reason).
    d_idx, has_depth = associate(rgb.stamps, dep.stamps, config.sync_tolerance_s)
    poses, has_pose = interpolate_groundtruth(gt_t, gt_tq, rgb.stamps, config.gt_max_gap_s)
    without_depth = int(np.sum(~has_depth))
    without_pose = int(np.sum(has_depth & ~has_pose))
    idx = np.flatnonzero(has_depth & has_pose)
    if idx.size == 0:
        raise DatasetError(
            f"{src}: none of the {rgb.stamps.size} colour frames has both a depth image within "
            f"{config.sync_tolerance_s:g} s and ground truth ({without_depth} without depth, "
            f"{without_pose} without pose; "
            f"{_spans(('colour', rgb.stamps), ('depth', dep.stamps), ('ground truth', gt_t))}); "
            "see --sync-tolerance and --odom-max-gap")
    synced = idx.size
    if config.rate_hz is not None:
        idx = idx[select_rate(rgb.stamps[idx], config.rate_hz)]

    # Intrinsics, distortion and the image size.
    cam = CAMERAS[config.camera] if config.camera else None
    first = _colour(src / rgb.files[idx[0]])
    h, w = first.shape[:2]
    if config.K is not None:
        K, K_from = np.asarray(config.K, np.float64), "K"
    else:
        if (w, h) != cam.size:
            raise DatasetError(f"{src / rgb.files[idx[0]]}: {w}x{h} image, but the {config.camera} "
                               f"calibration is for {cam.size[0]}x{cam.size[1]}; give --K "
                               "for these images")  # fmt: skip
        K, K_from = cam.K, f"camera {config.camera}"
    distortion = cam.distortion if cam is not None else None
    maps = undistort_maps(K, distortion, (w, h)) if distortion is not None else None

    times = rgb.stamps[idx]
    rate = config.rate_hz
    if rate is None:
        rate = 1.0 / float(np.median(np.diff(times))) if times.size > 1 else 1.0
    offsets = np.abs(dep.stamps[d_idx[idx]] - times)
    source = {
        "importer": "jaxcomp extract --format tum",
        "layout": "TUM RGB-D (rgb.txt, depth.txt, groundtruth.txt)",
        "input": str(src),
        "camera": config.camera,
        "K_from": K_from,
        "distortion": list(distortion) if distortion is not None else None,
        "undistorted": distortion is not None,
        "sync_tolerance_s": config.sync_tolerance_s,
        "gt_max_gap_s": config.gt_max_gap_s,
        "rate_hz": config.rate_hz,
        "colour_frames": int(rgb.stamps.size),
        "frames_dropped": {"without depth": without_depth, "without pose": without_pose},
        "frames_between_ticks": int(synced - idx.size),
        "depth_offset_max_s": float(offsets.max()),
        "poses": "groundtruth.txt interpolated at the colour stamps (linear position, slerp "
                 "rotation); T_base_camera is the identity (no robot)",
    }
    meta = SequenceMeta(
        name=out.name, stage=config.stage, rate_hz=float(rate), width=int(w), height=int(h),
        K=K, depth_scale=DEPTH_SCALE, depth_range=tuple(config.depth_range),
        T_base_camera=np.eye(4), source=source, terrain=config.terrain, has_commands=False,
    )  # fmt: skip
    notices = sorted(p for p in src.iterdir()
                     if p.is_file() and p.name.lower().startswith(_NOTICE_PREFIXES))
    fmt = "png" if config.rgb_format == "auto" else config.rgb_format
    bar = tqdm(total=idx.size, desc=f"extract {out.name}", unit="frame", disable=not progress,
               leave=False)
    try:
        with SequenceWriter(out, meta, rgb_format=fmt, jpeg_quality=config.jpeg_quality,
                            overwrite=config.overwrite) as writer:
            for n, i in enumerate(idx):
                interrupts.checkpoint("work")
                cpath, dpath = src / rgb.files[i], src / dep.files[d_idx[i]]
                colour = first if n == 0 else _colour(cpath)
                depth = _depth(dpath)
                for path, img in ((cpath, colour), (dpath, depth)):
                    if img.shape[:2] != (h, w):
                        raise DatasetError(f"{path}: {img.shape[1]}x{img.shape[0]} image, the "
                                           f"first colour image is {w}x{h}")  # fmt: skip
                if maps is not None:
                    colour = cv2.remap(colour, *maps, cv2.INTER_LINEAR,
                                       borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                    depth = cv2.remap(depth, *maps, cv2.INTER_NEAREST,
                                      borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                writer.add_frame(float(times[n]), colour, depth.astype(np.float64) / DEPTH_SCALE,
                                 poses[i], None, None)  # fmt: skip
                bar.update(1)
            writer.close(finish=lambda tmp: [shutil.copy2(p, tmp / p.name) for p in notices])
    finally:
        bar.close()
    result = TumImport(out, int(rgb.stamps.size), int(idx.size), without_depth, without_pose,
                       int(synced - idx.size))
    if report is not None:
        report(result.summary())
    return result

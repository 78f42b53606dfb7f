"""The ``jaxcomp-sequence/1`` schema: ``sequence.json`` (``SequenceMeta``) and the CSV headers.

``_meta_from_json`` is the one check of a ``sequence.json`` object; the parser, the validator
and the writer all use it, collecting one error line per problem.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from jaxcomp.errors import SequenceError

FORMAT = "jaxcomp-sequence/1"
STAGES = ("early", "middle", "late", "unknown")
FRAMES_HEADER = (
    "index", "timestamp", "rgb", "depth", "tx", "ty", "tz", "qx", "qy", "qz", "qw", "v", "omega",
)  # fmt: skip
COMMANDS_HEADER = ("timestamp", "v", "omega")
_QUAT_TOL = 1e-3  # | |q| - 1 | allowed in frames.csv
# An optional terrain name: a group key in files and on command lines, so no spaces or slashes.
TERRAIN_PATTERN = r"[A-Za-z0-9_.-]{1,64}"
TERRAIN_RE = re.compile(TERRAIN_PATTERN)
_ROT_TOL = 1e-4  # max |R^T R - I| allowed for T_base_camera and written poses
ROBOT_KEYS = ("wheelbase_m", "track_m")


@dataclass(frozen=True)
class RobotGeometry:
    """The robot's wheel geometry, ``sequence.json``'s optional ``"robot"`` object.

    Attributes:
      wheelbase_m: distance [m] between the front and rear axles, finite and > 0.
      track_m: distance [m] between the left and right wheels' contacts, finite and > 0.
    """

    wheelbase_m: float
    track_m: float

    def __post_init__(self) -> None:
        for k in ROBOT_KEYS:
            v = getattr(self, k)
            if not (_finite_number(v) and v > 0):
                raise ValueError(f"RobotGeometry.{k} must be a finite number > 0, got {v!r}")
            object.__setattr__(self, k, float(v))

    def to_json(self) -> dict[str, float]:
        """The ``"robot"`` object."""
        return {"wheelbase_m": self.wheelbase_m, "track_m": self.track_m}


@dataclass(frozen=True)
class SequenceMeta:
    """The contents of ``sequence.json``.

    Attributes:
      name: sequence name.
      stage: crop stage, one of "early", "middle", "late", "unknown".
      rate_hz: nominal frame rate [Hz] (the timestamps are authoritative).
      width: image width [px].
      height: image height [px].
      K: (3, 3) float64 pinhole intrinsics.
      depth_scale: depth PNG value per metre (1000 = millimetres).
      depth_range: (min, max) metres of valid depth.
      T_base_camera: (4, 4) float64 pose of the optical frame in the robot base frame
        (p_base = T_base_camera @ p_cam).
      source: optional free-form JSON object describing where the data came from.
      terrain: optional terrain name (letters, digits, ``_``, ``-``, ``.``; at most 64), the
        group that per-terrain parameters (e.g. learned slip gains) are fitted and looked up
        by; None when unknown.
      has_commands: False for a sequence without operator commands (e.g. one imported from a
        handheld RGB-D dataset): frames.csv's v and omega are empty, there is no commands.csv,
        and every method that rolls the robot forward refuses it. Written to sequence.json only
        when False (``"has_commands": false``), so earlier sequences stay valid.
      robot: the wheel geometry (:class:`RobotGeometry`; a ``{"wheelbase_m", "track_m"}``
        mapping is converted), or None when unknown (absent from sequence.json, which keeps
        earlier sequences valid).
    """

    name: str
    stage: str
    rate_hz: float
    width: int
    height: int
    K: np.ndarray
    depth_scale: float
    depth_range: tuple[float, float]
    T_base_camera: np.ndarray
    source: dict | None = field(default=None)
    terrain: str | None = field(default=None)
    has_commands: bool = field(default=True)
    robot: RobotGeometry | None = field(default=None)

    def __post_init__(self) -> None:
        if self.robot is not None and not isinstance(self.robot, RobotGeometry):
            object.__setattr__(self, "robot", RobotGeometry(**dict(self.robot)))
        if self.terrain is not None and TERRAIN_RE.fullmatch(str(self.terrain)) is None:
            raise ValueError(f"SequenceMeta.terrain must match {TERRAIN_PATTERN}, "
                             f"got {self.terrain!r}")
        K = np.array(self.K, dtype=np.float64)
        T = np.array(self.T_base_camera, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"SequenceMeta.K must be 3x3, got shape {K.shape}")
        if T.shape != (4, 4):
            raise ValueError(f"SequenceMeta.T_base_camera must be 4x4, got shape {T.shape}")
        K.flags.writeable = False
        T.flags.writeable = False
        dr = tuple(float(x) for x in self.depth_range)
        if len(dr) != 2:
            raise ValueError(f"SequenceMeta.depth_range must be [min, max], got {dr}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "T_base_camera", T)
        object.__setattr__(self, "depth_range", dr)
        object.__setattr__(self, "rate_hz", float(self.rate_hz))
        object.__setattr__(self, "depth_scale", float(self.depth_scale))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SequenceMeta):
            return NotImplemented
        return self.to_json() == other.to_json()

    __hash__ = None  # holds numpy arrays

    def to_json(self) -> dict:
        """Returns the ``sequence.json`` object (JSON-serialisable)."""
        d: dict[str, Any] = {
            "format": FORMAT,
            "name": self.name,
            "stage": self.stage,
            "rate_hz": self.rate_hz,
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "depth_scale": self.depth_scale,
            "depth_range": list(self.depth_range),
            "T_base_camera": self.T_base_camera.tolist(),
        }
        if self.source is not None:
            d["source"] = self.source
        if self.terrain is not None:
            d["terrain"] = self.terrain
        if not self.has_commands:
            d["has_commands"] = False
        if self.robot is not None:
            d["robot"] = self.robot.to_json()
        return d

    @classmethod
    def from_json(
        cls, d: Any, path_for_errors: str | os.PathLike = "sequence.json"
    ) -> SequenceMeta:
        """Parses and checks a ``sequence.json`` object.

        Args:
          d: the decoded JSON object.
          path_for_errors: file named in error messages.

        Raises:
          SequenceError: naming the file and the first problem found.
        """
        errors: list[str] = []
        meta = _meta_from_json(d, str(path_for_errors), errors)
        if errors or meta is None:
            raise SequenceError(_summarise(errors))
        return meta


def _summarise(errors: list[str]) -> str:
    if not errors:
        return "unknown sequence error"
    more = len(errors) - 1
    return errors[0] + (f" (and {more} more problem{'s' * (more > 1)})" if more else "")


def _finite_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _matrix(x: Any, n: int) -> np.ndarray | None:
    """Returns x as a finite (n, n) float64 array, or None."""
    if not isinstance(x, list) or len(x) != n:
        return None
    if not all(isinstance(r, list) and len(r) == n and all(map(_finite_number, r)) for r in x):
        return None
    return np.array(x, dtype=np.float64)


def K_problem(K: np.ndarray) -> str | None:
    """Why a finite (3, 3) K is not pinhole intrinsics, or None when it is."""
    if K[0, 0] > 0 and K[1, 1] > 0 and K[1, 0] == 0 and K[2, 0] == 0 and K[2, 1] == 0 \
            and K[2, 2] == 1:
        return None
    return "need fx > 0, fy > 0, K[1][0] = K[2][0] = K[2][1] = 0 and K[2][2] = 1"


def rigid_problem(T: np.ndarray) -> str | None:
    """Why a finite (4, 4) T is not a rigid transform (a proper rotation within 1e-4 and a last
    row [0, 0, 0, 1]), or None when it is."""
    if not np.array_equal(T[3], [0, 0, 0, 1]):
        return "last row must be [0, 0, 0, 1]"
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > _ROT_TOL or np.linalg.det(R) <= 0:
        return "rotation is not a proper rotation matrix"
    return None


# Largest value of a 16-bit depth PNG.
_DEPTH_MAX_UNITS = 65535


def _plausibility(d: dict, K: np.ndarray, where: str, errors: list[str],
                  warnings: list[str]) -> None:
    """The checks across fields of a sequence.json whose fields are each valid.

    The depth PNGs hold whole units of 1 / depth_scale metres, from 1 to 65535: a depth_scale
    for which no depth inside depth_range can be stored is an error (a depth_scale of 1e-9
    makes every stored depth at least 1e9 m), one that cannot store part of it a warning.
    """
    scale = float(d["depth_scale"])
    lo, hi = (float(x) for x in d["depth_range"])
    unit, top = 1.0 / scale, _DEPTH_MAX_UNITS / scale
    if unit > hi or top < lo:
        errors.append(
            f"{where}: depth_scale {scale:g} stores depths from {unit:g} to {top:g} m, none "
            f"inside depth_range [{lo:g}, {hi:g}] m (1000 = millimetres)"
        )
        return
    if top < hi:
        warnings.append(f"{where}: depth_scale {scale:g} stores depths up to {top:g} m only, "
                        f"less than depth_range max {hi:g} m")  # fmt: skip
    if lo > 0 and unit > lo:
        warnings.append(f"{where}: depth_scale {scale:g} stores depth in steps of {unit:g} m, "
                        f"coarser than depth_range min {lo:g} m")  # fmt: skip
    w, h = int(d["width"]), int(d["height"])
    cx, cy = float(K[0, 2]), float(K[1, 2])
    # Pixel centres sit at integer coordinates: the image spans [-0.5, w - 0.5].
    if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        warnings.append(f"{where}: principal point ({cx:g}, {cy:g}) lies outside the "
                        f"{w}x{h} image (is K for another image size?)")  # fmt: skip


def _meta_from_json(d: Any, where: str, errors: list[str],
                    warnings: list[str] | None = None) -> SequenceMeta | None:
    """Checks every field of sequence.json, appending one line per problem to ``errors``.

    Values that are valid but unlikely (a principal point outside the image, a depth_scale too
    coarse or too fine for part of depth_range) append a line to ``warnings`` when it is given.
    """
    n0 = len(errors)
    if not isinstance(d, dict):
        errors.append(f"{where}: top level must be a JSON object")
        return None
    fmt = d.get("format")
    if fmt is None:
        errors.append(f"{where}: missing 'format' (expected {FORMAT!r})")
    elif fmt != FORMAT:
        errors.append(f"{where}: unknown format {fmt!r} (expected {FORMAT!r})")
    required = ("name", "stage", "rate_hz", "width", "height", "K", "depth_scale",
                "depth_range", "T_base_camera")  # fmt: skip
    missing = [k for k in required if k not in d]
    for k in missing:
        errors.append(f"{where}: missing key {k!r}")
    if "name" in d and not isinstance(d["name"], str):
        errors.append(f"{where}: 'name' must be a string, got {d['name']!r}")
    if "stage" in d and d["stage"] not in STAGES:
        errors.append(f"{where}: bad stage {d['stage']!r} (expected one of {', '.join(STAGES)})")
    if "rate_hz" in d and not (_finite_number(d["rate_hz"]) and d["rate_hz"] > 0):
        errors.append(f"{where}: rate_hz must be a positive number, got {d['rate_hz']!r}")
    for k in ("width", "height"):
        v = d.get(k)
        if k in d and not (isinstance(v, int) and not isinstance(v, bool) and v > 0):
            errors.append(f"{where}: {k} must be a positive integer, got {v!r}")
    K = None
    if "K" in d:
        K = _matrix(d["K"], 3)
        if K is None:
            errors.append(f"{where}: invalid K: must be a 3x3 list of finite numbers")
        elif (why := K_problem(K)) is not None:
            rows = "; ".join(" ".join(f"{x:g}" for x in r) for r in K.tolist())
            errors.append(f"{where}: invalid K [{rows}]: {why}")
            K = None
    if "depth_scale" in d and not (_finite_number(d["depth_scale"]) and d["depth_scale"] > 0):
        errors.append(f"{where}: depth_scale must be > 0, got {d['depth_scale']!r}")
    if "depth_range" in d:
        dr = d["depth_range"]
        if not (isinstance(dr, list) and len(dr) == 2 and all(map(_finite_number, dr))
                and 0 <= dr[0] < dr[1]):  # fmt: skip
            errors.append(f"{where}: depth_range must be [min, max], 0 <= min < max, got {dr!r}")
    T = None
    if "T_base_camera" in d:
        T = _matrix(d["T_base_camera"], 4)
        if T is None:
            errors.append(f"{where}: invalid T_base_camera: must be a 4x4 list of finite numbers")
        elif (why := rigid_problem(T)) is not None:
            errors.append(f"{where}: T_base_camera {why}")
    src = d.get("source")
    if src is not None and not isinstance(src, dict):
        errors.append(f"{where}: 'source' must be a JSON object or null, got {type(src).__name__}")
    terrain = d.get("terrain")
    if terrain is not None and not (isinstance(terrain, str) and TERRAIN_RE.fullmatch(terrain)):
        errors.append(f"{where}: 'terrain' must be a name matching {TERRAIN_PATTERN} or null, "
                      f"got {terrain!r}")
    has_commands = d.get("has_commands", True)
    if not isinstance(has_commands, bool):
        errors.append(f"{where}: 'has_commands' must be true or false, got {has_commands!r}")
    robot = _robot_from_json(d.get("robot"), where, errors)
    if len(errors) > n0:
        return None
    _plausibility(d, K, where, errors, warnings if warnings is not None else [])
    if len(errors) > n0:
        return None
    return SequenceMeta(
        name=d["name"], stage=d["stage"], rate_hz=d["rate_hz"], width=d["width"],
        height=d["height"], K=K, depth_scale=d["depth_scale"],
        depth_range=tuple(d["depth_range"]), T_base_camera=T, source=src, terrain=terrain,
        has_commands=has_commands, robot=robot,
    )  # fmt: skip


def _robot_from_json(r: Any, where: str, errors: list[str]) -> RobotGeometry | None:
    """sequence.json's optional ``"robot"`` object (None: absent or null), one error line when
    it is malformed."""
    if r is None:
        return None
    want = "{\"wheelbase_m\": L, \"track_m\": W} with L, W finite numbers > 0"
    if not isinstance(r, dict):
        errors.append(f"{where}: 'robot' must be {want}, got {type(r).__name__}")
        return None
    extra = sorted(set(r) - set(ROBOT_KEYS))
    missing = [k for k in ROBOT_KEYS if k not in r]
    bad = [f"{k} {r[k]!r}" for k in ROBOT_KEYS if k in r
           and not (_finite_number(r[k]) and r[k] > 0)]
    if extra or missing or bad:
        why = "; ".join([*(f"unknown key {k!r}" for k in extra),
                         *(f"missing {k!r}" for k in missing), *bad])
        errors.append(f"{where}: 'robot' must be {want} ({why})")
        return None
    return RobotGeometry(r["wheelbase_m"], r["track_m"])

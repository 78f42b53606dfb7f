"""frames.csv, commands.csv and sequence.json of a sequence directory, read into arrays.

Each parser appends one line per problem (naming the file, line or frame) to ``errors`` and
returns None when it found any, so a caller can report every problem at once.
"""

from __future__ import annotations

import csv
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxcomp.data.sequence.schema import (
    _QUAT_TOL,
    COMMANDS_HEADER,
    FRAMES_HEADER,
    SequenceMeta,
    _meta_from_json,
)


@dataclass
class _Table:
    """Parsed frames.csv columns."""

    index: np.ndarray
    timestamps: np.ndarray
    rgb: list[str]
    depth: list[str]
    tq: np.ndarray  # (N, 7) tx ty tz qx qy qz qw
    commands: np.ndarray  # (N, 2); NaN in a sequence without commands


def _q(text: str, limit: int = 40) -> str:
    """``text`` quoted for an error line, shortened so that a binary or run-on cell cannot
    turn the line into a dump."""
    return repr(text if len(text) <= limit else text[: limit - 3] + "...")


def _read_csv(path: Path, header: tuple[str, ...], errors: list[str]) -> list[list[str]] | None:
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        errors.append(f"{path}: cannot read: {e.strerror or e}")
        return None
    except (UnicodeDecodeError, csv.Error) as e:
        errors.append(f"{path}: not a CSV text file: {e}")
        return None
    if not rows:
        errors.append(f"{path}: empty file (expected header {','.join(header)})")
        return None
    if tuple(c.strip() for c in rows[0]) != header:
        errors.append(f"{path}: bad header {_q(','.join(rows[0]))} (expected {','.join(header)!r})")
        return None
    return rows[1:]


def _frame_rows(seq: Path, errors: list[str]) -> tuple[Path, list[list[str]] | None]:
    """frames.csv's path and its non-blank data rows (None after reporting a problem)."""
    path = seq / "frames.csv"
    if not path.is_file():
        errors.append(f"{path}: missing file")
        return path, None
    rows = _read_csv(path, FRAMES_HEADER, errors)
    if rows is None:
        return path, None
    return path, [r for r in rows if r]  # tolerate blank lines (e.g. a trailing one)


def _parse_frames(seq: Path, errors: list[str], has_commands: bool = True) -> _Table | None:
    """frames.csv's columns, every problem reported; ``has_commands`` False (sequence.json's
    ``"has_commands": false``) wants v and omega empty and reads them as NaN."""
    path, rows = _frame_rows(seq, errors)
    if rows is None:
        return None
    n0 = len(errors)
    if not rows:
        errors.append(f"{path}: no frames")
        return None
    n = len(rows)
    index = np.zeros(n, dtype=np.int64)
    nums = np.zeros((n, 10), dtype=np.float64)  # timestamp, tx..qw, v, omega
    unparsed = np.zeros((n, 10), dtype=bool)  # already reported: skip the value checks
    rgb: list[str] = []
    depth: list[str] = []
    cols = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw", "v", "omega")
    for row_no, r in enumerate(rows):
        line = row_no + 2
        if len(r) != len(FRAMES_HEADER):
            errors.append(
                f"{path}: line {line}: {len(r)} fields, expected {len(FRAMES_HEADER)}"
            )
            unparsed[row_no] = True
            rgb.append("")
            depth.append("")
            continue
        try:
            index[row_no] = int(r[0])
            if index[row_no] != row_no:
                errors.append(f"{path}: line {line}: index {r[0]} should be {row_no} (row number)")
        except ValueError:
            errors.append(f"{path}: line {line}: index {_q(r[0])} is not an integer")
        for j, (name, s) in enumerate(zip(cols, [r[1], *r[4:]], strict=True)):
            if j >= 8 and not has_commands:
                if s.strip():
                    errors.append(f"{path}: frame {row_no}: {name} {_q(s)} given, but "
                                  "sequence.json says has_commands false (leave it empty)")
                nums[row_no, j] = np.nan
                unparsed[row_no, j] = True  # no value to check
                continue
            try:
                nums[row_no, j] = float(s)
            except ValueError:
                errors.append(f"{path}: frame {row_no}: {name} {_q(s)} is not a number")
                unparsed[row_no, j] = True
        rgb.append(r[2].strip())
        depth.append(r[3].strip())
    ts, tq, cmd = nums[:, 0], nums[:, 1:8], nums[:, 8:10]
    for i in range(n):
        # Values that failed to parse were reported already; check only the others.
        if not unparsed[i, 0]:
            if not np.isfinite(ts[i]):
                errors.append(f"{path}: frame {i}: timestamp is not finite ({float(ts[i])!r})")
            elif (i > 0 and not unparsed[i - 1, 0] and np.isfinite(ts[i - 1])
                  and ts[i] <= ts[i - 1]):
                errors.append(
                    f"{path}: frame {i}: non-monotonic timestamp {float(ts[i])!r} "
                    f"(not after frame {i - 1}'s {float(ts[i - 1])!r})"
                )
        if not np.any(unparsed[i, 1:8]):
            if not np.all(np.isfinite(tq[i])):
                errors.append(f"{path}: frame {i}: NaN/inf in pose {tq[i].tolist()}")
            else:
                qn = float(np.linalg.norm(tq[i, 3:]))
                if abs(qn - 1.0) > _QUAT_TOL:
                    errors.append(f"{path}: frame {i}: non-unit quaternion (|q| = {qn:.6g})")
        if not np.any(unparsed[i, 8:]) and not np.all(np.isfinite(cmd[i])):
            errors.append(f"{path}: frame {i}: NaN/inf in command (v, omega) {cmd[i].tolist()}")
        for kind, p in (("rgb", rgb[i]), ("depth", depth[i])):
            if not p:
                if kind == "rgb" and len(rows[i]) == len(FRAMES_HEADER):
                    errors.append(f"{path}: frame {i}: empty rgb path")
                continue
            if os.path.isabs(p) or ".." in Path(p).parts:
                errors.append(f"{path}: frame {i}: {kind} path {_q(p)} must be relative and inside")
            elif not (seq / p).is_file():
                errors.append(f"{seq / p}: missing {kind} image (frame {i})")
    if len(errors) > n0:
        return None
    return _Table(index, ts, rgb, depth, tq, cmd)


def _parse_frames_unchecked(seq: Path, errors: list[str],
                            has_commands: bool = True) -> _Table | None:
    """Reads frames.csv with only the checks needed to build arrays (validate=False)."""
    path, rows = _frame_rows(seq, errors)
    if rows is None:
        return None
    if not has_commands:  # v, omega are empty: NaN
        rows = [[*r[:-2], "nan", "nan"] for r in rows]
    try:
        nums = np.array([[r[1], *r[4:]] for r in rows], dtype=np.float64).reshape(-1, 10)
        index = np.array([int(r[0]) for r in rows], dtype=np.int64)
    except (ValueError, IndexError) as e:
        errors.append(f"{path}: malformed row: {e}")
        return None
    return _Table(
        index,
        nums[:, 0],
        [r[2].strip() for r in rows],
        [r[3].strip() for r in rows],
        nums[:, 1:8],
        nums[:, 8:10],
    )


def _parse_commands(seq: Path, errors: list[str], has_commands: bool = True) -> np.ndarray | None:
    """Returns (M, 3) float64 rows (timestamp, v, omega) of commands.csv, or None if absent
    (a sequence whose sequence.json says has_commands false must not have one)."""
    path = seq / "commands.csv"
    if not path.exists():
        return None
    if not has_commands:
        errors.append(f"{path}: sequence.json says has_commands false, but the file exists")
        return None
    rows = _read_csv(path, COMMANDS_HEADER, errors)
    if rows is None:
        return None
    rows = [r for r in rows if r]
    if not rows:
        # Readers fall back to the per-frame commands only when the file is absent; an empty
        # one would give a rollout no command at all.
        errors.append(f"{path}: no commands (a header only); remove the file to use the "
                      "frames' commands")  # fmt: skip
        return None
    out = np.zeros((len(rows), 3), dtype=np.float64)
    n0 = len(errors)
    for i, r in enumerate(rows):
        line = i + 2
        if len(r) != 3:
            errors.append(f"{path}: line {line}: {len(r)} fields, expected 3")
            continue
        try:
            out[i] = [float(x) for x in r]
        except ValueError:
            errors.append(f"{path}: line {line}: not numbers: {_q(','.join(r))}")
            continue
        if not np.all(np.isfinite(out[i])):
            errors.append(f"{path}: line {line}: NaN/inf in command {','.join(r)}")
        elif i > 0 and out[i, 0] < out[i - 1, 0]:
            errors.append(
                f"{path}: line {line}: non-monotonic timestamp {float(out[i, 0])!r} "
                f"(before the previous {float(out[i - 1, 0])!r})"
            )
    return None if len(errors) > n0 else out


def _load_meta(seq: Path, errors: list[str],
               warnings: list[str] | None = None) -> SequenceMeta | None:
    path = seq / "sequence.json"
    if not path.is_file():
        errors.append(f"{path}: missing file")
        return None
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        errors.append(f"{path}: cannot read: {e}")
        return None
    except json.JSONDecodeError as e:
        errors.append(f"{path}: invalid JSON: {e}")
        return None
    return _meta_from_json(d, str(path), errors, warnings)

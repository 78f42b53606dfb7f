"""File helpers shared by the library and the eval scripts: atomic writes, JSON, provenance."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

# The checkout this package runs from (an editable install: the repository).
CHECKOUT = Path(__file__).resolve().parents[1]


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Writes ``data`` to ``path`` through a temp file in the same folder and a rename, so that
    a killed run never leaves a partial file (the folder is created if needed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def jsonable(obj: Any) -> Any:
    """``obj`` as plain JSON values: NaN and inf floats become None (JSON has no such numbers),
    numpy scalars and arrays become Python numbers and lists, tuples become lists."""
    if isinstance(obj, bool | str | int) or obj is None:
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if hasattr(obj, "tolist"):  # numpy / jax scalars and arrays
        return jsonable(obj.tolist())
    raise TypeError(f"cannot write {type(obj).__name__} as JSON")


def json_text(obj: Any) -> str:
    """The one JSON layout of every file jaxcomp writes: 2-space indent, keys in the order
    given, NaN/inf as null (see :func:`jsonable`), a final newline."""
    return json.dumps(jsonable(obj), indent=2, allow_nan=False) + "\n"


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Writes ``obj`` as JSON (:func:`json_text`) atomically (:func:`atomic_write_bytes`)."""
    return atomic_write_bytes(path, json_text(obj).encode())


def git_state(root: str | os.PathLike = CHECKOUT) -> dict:
    """The checkout's commit and whether it has local changes (for results' provenance).

    Returns:
      {"commit": sha or None, "dirty": bool or None}; None where ``root`` is not a git
      checkout or git is missing.
    """
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=root, capture_output=True, text=True,
                               check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "dirty": None}
    return {"commit": head, "dirty": bool(dirty)}


def repo_relative(path: str | os.PathLike, root: str | os.PathLike = CHECKOUT) -> str:
    """``path`` relative to the checkout when it lies inside it, else as given (absolute)."""
    p = Path(path).absolute()
    try:
        return p.relative_to(Path(root).resolve()).as_posix()
    except ValueError:
        return str(p)


def provenance(argv: Sequence[str] | None = None,
               data: Sequence[str | os.PathLike] = ()) -> dict:
    """What made a results file: commit, dirty flag, the command line and the data it read.

    Args:
      argv: the command line (default: ``sys.argv``, with the script path made relative).
      data: input paths (sequence folders, checkpoints), recorded relative to the checkout.

    Returns:
      {"commit", "dirty", "command", "data"}.
    """
    argv = list(sys.argv if argv is None else argv)
    if argv and os.path.exists(argv[0]):
        argv[0] = repo_relative(argv[0])
    return {**git_state(), "command": argv, "data": [repo_relative(p) for p in data]}

"""Small file helpers shared by the library and the eval scripts: atomic writes, provenance."""

from __future__ import annotations

import os
import subprocess
import tempfile
from pathlib import Path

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

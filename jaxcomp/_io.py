"""File helpers shared by the library and the eval scripts: atomic writes, JSON, provenance."""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

from jaxcomp.errors import JaxcompError

# The checkout this package runs from (an editable install: the repository).
CHECKOUT = Path(__file__).resolve().parents[1]


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def usual_mode(path: str | os.PathLike, directory: bool = False) -> None:
    """Gives a file (0666) or folder (0777) the usual permissions under the user's umask.

    tempfile's helpers create files 0600 and folders 0700; an output renamed from one must not
    keep those.
    """
    os.chmod(path, (0o777 if directory else 0o666) & ~_umask())


def partial_prefix(path: str | os.PathLike) -> str:
    """The name prefix of an output's temporary file or folder beside it:
    ``.NAME.partial-`` (hidden; :func:`remove_stale_partials` knows it)."""
    return f".{Path(path).name}.partial-"


def remove_stale_partials(path: str | os.PathLike) -> list[Path]:
    """Removes what an earlier run killed outright (a second Ctrl-C, SIGKILL, a power cut)
    left of ``path``: the ``.NAME.partial-*`` files and folders beside it.

    Called when a command checks its output (:func:`check_output`), before it writes; two runs
    writing the same output at once are not supported anyway.

    Returns:
      The paths removed.
    """
    path = Path(path)
    if not path.parent.is_dir():
        return []
    gone = []
    for left in path.parent.glob(f"{glob_escape(partial_prefix(path))}*"):
        if left.is_dir() and not left.is_symlink():
            shutil.rmtree(left, ignore_errors=True)
        else:
            left.unlink(missing_ok=True)
        gone.append(left)
    return gone


def glob_escape(name: str) -> str:
    """``name`` with glob's special characters taken literally."""
    return "".join(f"[{c}]" if c in "*?[" else c for c in name)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Writes ``data`` to ``path`` through a temp file in the same folder and a rename, so that
    a killed run never leaves a partial file (the folder is created if needed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=partial_prefix(path), dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        usual_mode(tmp)
        os.replace(tmp, path)
    except BaseException as e:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(e, OSError) and not e.filename:  # a full disk: name the file
            e.filename = str(path)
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
      {"commit": sha or None, "dirty": bool or None}: dirty when tracked files other than
      the results under ``eval/results/`` differ from the commit; None where ``root`` is not a
      git checkout or git is missing.
    """
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                              text=True, check=True).stdout.strip()
        # Results files are outputs, not code: a run that rewrote one (eval/reproduce.sh runs
        # several in a row) still ran clean code.
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--",
                                ".", ":(exclude)eval/results"],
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


_VECTOR_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512_vnni",
                 "avx512_bf16", "avx512_fp16", "amx_tile", "amx_bf16", "amx_int8", "asimd", "sve")


def machine() -> dict:
    """The CPU this process runs on: model, cores, memory and the vector extensions that
    decide how fast XLA and torch run (results differ between CPUs of the same kind)."""

    model, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key in ("model name", "Model") and model in ("", platform.machine(), "x86_64"):
                model = value.strip()
            elif key in ("flags", "Features") and not flags:
                flags = set(value.split())
    except OSError:  # no /proc (not Linux): the platform module's names stand
        pass
    try:
        mem_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError, AttributeError):
        mem_gib = None

    versions = {}
    for pkg in ("jax", "jaxlib", "torch"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:  # not installed: nothing to record
            pass
    return {"cpu": model, "arch": platform.machine(), "cores": os.cpu_count(),
            "memory_gib": None if mem_gib is None else round(mem_gib, 1),
            "vector_extensions": [f for f in _VECTOR_FLAGS if f in flags],
            "versions": versions}


def provenance(argv: Sequence[str] | None = None,
               data: Sequence[str | os.PathLike] = ()) -> dict:
    """What made a results file: commit, dirty flag, the command line, the data it read and
    the machine.

    Args:
      argv: the command line (default: ``sys.argv``, with the script path made relative).
      data: input paths (sequence folders, checkpoints), recorded relative to the checkout.

    Returns:
      {"commit", "dirty", "command", "data", "machine"}.
    """
    argv = list(sys.argv if argv is None else argv)
    if argv and os.path.exists(argv[0]):
        argv[0] = repo_relative(argv[0])
    return {**git_state(), "command": argv, "data": [repo_relative(p) for p in data],
            "machine": machine()}


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_output(path: str | os.PathLike, kind: str = "file", suffixes: Sequence[str] = (),
                 replace: bool = True, what: str = "output") -> Path:
    """Refuses an output path before any work is done, with one line.

    Args:
      path: the file or folder a command will write.
      kind: "file" or "dir".
      suffixes: allowed file name endings (e.g. (".json",)); empty: any.
      replace: an existing output of the right kind may be replaced; False refuses it.
      what: how the message names the path (e.g. "--out").

    Returns:
      The path.

    Raises:
      JaxcompError: the path is of the wrong kind, has the wrong ending, exists when it may
        not, or lies under a file or a folder that cannot be written (tried: a file is created
        there and removed).
    """
    path = Path(path)
    if suffixes and not any(path.name.endswith(s) for s in suffixes):
        raise JaxcompError(f"{path}: {what} must end in {' or '.join(suffixes)}")
    if path.exists():
        if kind == "file" and path.is_dir():
            raise JaxcompError(f"{path}: {what} is an existing folder (expected a file name)")
        if kind == "dir" and not path.is_dir():
            raise JaxcompError(f"{path}: {what} is an existing file (expected a folder)")
        if not replace:
            raise JaxcompError(f"{path}: {what} exists already (remove it or choose another)")
    parent = _nearest_existing(path.parent)
    if not parent.is_dir():
        raise JaxcompError(f"{path}: {what} lies under {parent}, which is a file")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise JaxcompError(f"{path}: {what} cannot be written ({parent} is not writable)")
    # os.access says yes to root even on /proc or a read-only mount: create and remove a file.
    try:
        fd, probe = tempfile.mkstemp(prefix=".jaxcomp-probe-", dir=parent)
    except OSError as e:
        raise JaxcompError(f"{path}: {what} cannot be written ({parent}: "
                           f"{e.strerror or e})") from None
    os.close(fd)
    os.unlink(probe)
    remove_stale_partials(path)
    return path


@contextlib.contextmanager
def staged_dir(path: str | os.PathLike, replace: bool = True) -> Iterator[Path]:
    """A folder output written all-or-nothing: work in a hidden temporary folder beside
    ``path``, renamed into place when the block ends without an error, removed when it fails.

    Args:
      path: the final folder.
      replace: an existing folder at ``path`` is replaced (only once the new one is
        complete); False refuses it (before the block runs).

    Yields:
      The temporary folder to write into.
    """
    path = Path(path).absolute()
    check_output(path, "dir", replace=replace)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=partial_prefix(path), dir=path.parent))
    usual_mode(tmp, directory=True)
    try:
        yield tmp
        old = None
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old-", dir=path.parent))
            os.replace(path, old / path.name)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise

"""Checkpoints: orbax parameter trees with a ``config.json`` beside them.

Two layouts are accepted everywhere a ``CKPT`` is asked for (``--ckpt``, ``--depth``, ``--init``):

* a converted checkpoint, ``CKPT/config.json`` + an orbax tree under ``CKPT/params``;
* a training workdir, ``WORKDIR/config.json`` + ``WORKDIR/checkpoints/<step>/`` written by
  ``orbax.checkpoint.CheckpointManager`` (item ``state`` = {"step", "params", "opt_state"});
  the latest step is used.

``config.json`` is ``{"kind": "depth", "model": {...DepthConfig fields...}, "source": {...}}``
(a workdir adds ``"train": {...}``); an inpainter's is ``{"kind": "inpaint", "model":
{...InpaintConfig fields...}, ...}`` (:func:`load_inpaint_model`).

Every failure to read one is a ``CheckpointError`` of one line naming the path; a depth
checkpoint's parameters are checked against its model config when loaded. The converters read
torch ``.pth`` files through :func:`read_torch_file` (tensors only, one-line errors).
"""

from __future__ import annotations

import importlib
import json
import os
import pickle
import re
import warnings
import zipfile
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from jaxcomp._io import check_output, staged_dir, write_json
from jaxcomp.errors import CheckpointError

CONFIG_NAME = "config.json"
PARAMS_NAME = "params"
CHECKPOINTS_NAME = "checkpoints"
STATE_ITEM = "state"


def reason(e: BaseException) -> str:
    """An exception as one short line: its type and the first line of its message (orbax and
    tensorstore messages run over many lines)."""
    first = (str(e).strip().splitlines() or [""])[0]
    if len(first) > 160:
        first = first[:157] + "..."
    return f"{type(e).__name__}: {first}" if first else type(e).__name__


def _read_config(path: Path) -> dict[str, Any]:
    cfg_path = path / CONFIG_NAME
    try:
        with open(cfg_path) as f:
            cfg = json.load(f)
    except FileNotFoundError:
        raise CheckpointError(f"{cfg_path}: missing (not a jaxcomp checkpoint)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{cfg_path}: invalid JSON ({e})") from None
    except OSError as e:
        raise CheckpointError(f"{cfg_path}: cannot read ({e.strerror or e})") from None
    if not isinstance(cfg, dict) or "kind" not in cfg:
        raise CheckpointError(f"{cfg_path}: no 'kind' field (not a jaxcomp checkpoint config)")
    return cfg


def check_checkpoint_output(path: str | os.PathLike, what: str = "output") -> Path:
    """Refuses, before any work, a checkpoint destination that cannot be written or replaced.

    An existing folder is replaced only if it is empty or a checkpoint itself (it holds a
    ``config.json``): a folder of other files is never swept away by a mistyped ``--out``.

    Args:
        path: the checkpoint directory a command will write.
        what: how the message names the path (e.g. "--out").

    Returns:
        The path.

    Raises:
        JaxcompError: see :func:`jaxcomp._io.check_output`; also a non-empty folder that holds
        no ``config.json``.
    """
    path = check_output(path, "dir", what=what)
    if path.is_dir() and not (path / CONFIG_NAME).is_file() and any(path.iterdir()):
        raise CheckpointError(
            f"{path}: {what} is a folder of other files, not a checkpoint (not replaced; "
            "choose a new or empty folder)"
        )
    return path


def save_checkpoint(path: str | os.PathLike, params, config: dict[str, Any]) -> Path:
    """Writes a converted-style checkpoint ``path/`` (config.json + orbax ``params``).

    The directory is assembled under a temporary name beside ``path`` and renamed into place
    (:func:`jaxcomp._io.staged_dir`, with the usual permissions), so an interrupted or failed
    write never leaves something that looks complete. An existing ``path`` is replaced once the
    new one is complete.

    Args:
        path: destination directory.
        params: pytree of arrays (numpy or jax).
        config: JSON-able dict with at least "kind".

    Returns:
        The checkpoint path.

    Raises:
        JaxcompError: see :func:`check_checkpoint_output`.
    """

    path = check_checkpoint_output(Path(path).absolute())
    with staged_dir(path) as tmp:
        params = jax.tree.map(np.asarray, params)
        with ocp.StandardCheckpointer() as ckptr:
            ckptr.save(tmp / PARAMS_NAME, params)
            ckptr.wait_until_finished()
        write_json(tmp / CONFIG_NAME, config)
    return path


def latest_step(workdir: str | os.PathLike) -> int | None:
    """The latest finished step in ``workdir/checkpoints`` (None if there is none)."""
    ckdir = Path(workdir) / CHECKPOINTS_NAME
    if not ckdir.is_dir():
        return None
    steps = [int(p.name) for p in ckdir.iterdir() if p.is_dir() and p.name.isdigit()]
    return max(steps) if steps else None


def _restore_tree(path: Path):
    # Closed on the way out, also when the restore fails: an unclosed checkpointer's threads
    # print asyncio tracebacks at interpreter exit.
    with ocp.StandardCheckpointer() as ckptr:
        return ckptr.restore(path)


def load_checkpoint(path: str | os.PathLike):
    """Loads parameters and config from a converted checkpoint or a training workdir.

    Args:
        path: ``CKPT`` (config.json + params/) or ``WORKDIR`` (config.json + checkpoints/<step>/).

    Returns:
        (params, config_dict): a pytree of numpy/jax float arrays and the parsed config.json
        (for a workdir, ``config_dict["step"]`` is the restored step).

    Raises:
        CheckpointError: the path is neither layout, or orbax cannot read it.
    """
    tree, cfg, workdir = load_tree(path)
    return (tree["params"] if workdir else tree), cfg


def load_tree(path: str | os.PathLike):
    """(tree, config dict, is_workdir): a converted checkpoint's ``params`` tree, or a workdir's
    latest training state {"step", "params", "opt_state"[, "model_state"]} (then the config
    dict gains "step"). The layout, not the config, says which: a converted checkpoint's
    config may record a step too. Raises CheckpointError as :func:`load_checkpoint`."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: checkpoint not found")
    if not path.is_dir():
        raise CheckpointError(
            f"{path}: is a file, not a jaxcomp checkpoint directory "
            "(convert weights first with `jaxcomp convert depth`)"
        )
    cfg = _read_config(path)
    if (path / PARAMS_NAME).is_dir():
        try:
            params = _restore_tree((path / PARAMS_NAME).absolute())
        except Exception as e:  # orbax raises a variety of types on corrupt data
            raise CheckpointError(f"{path / PARAMS_NAME}: cannot restore ({reason(e)})") from e
        return params, cfg, False
    step = latest_step(path)
    if step is None:
        raise CheckpointError(
            f"{path}: has config.json but neither params/ nor a finished "
            f"{CHECKPOINTS_NAME}/<step>/ directory"
        )
    step_dir = (path / CHECKPOINTS_NAME / str(step) / STATE_ITEM).absolute()
    try:
        state = _restore_tree(step_dir)
    except Exception as e:  # as above
        raise CheckpointError(f"{step_dir}: cannot restore ({reason(e)})") from e
    if not isinstance(state, dict) or "params" not in state:
        raise CheckpointError(f"{step_dir}: no 'params' in the saved training state")
    cfg = dict(cfg)
    cfg["step"] = step
    return state, cfg, True


def read_torch_file(path: str | os.PathLike) -> Any:
    """Reads a ``torch.save`` file of tensors (torch imported here only), with one-line errors.

    The file is read with ``torch.load(weights_only=True)``: tensors and plain containers only,
    never pickled code. torch's own error for a file it refuses advises ``weights_only=False``,
    which would run the file's code: the message here says what the file is instead.

    Args:
        path: a ``.pth`` / ``.pt`` file.

    Returns:
        The loaded object (tensors on the CPU).

    Raises:
        CheckpointError: the file is missing, torch is not installed, or it is not a torch
        file of tensors (one line naming the file).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: file not found")
    try:
        # local: optional dependency (torch)
        import torch
    except ImportError:
        raise CheckpointError(
            f"{path}: reading .pth files needs torch (pip install 'jaxcomp[convert]')"
        ) from None
    try:
        # torch warns about pickle protocols it does not expect before failing on such files;
        # the failure below is the one line the user needs.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            return torch.load(str(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        # torch words a refused reference "Unsupported global: GLOBAL module.name was not ...".
        m = re.search(r"Unsupported global: GLOBAL (\S+)", str(e))
        if m:
            why = (f"it references {m[1]}, not only tensors; such a file is not loaded: a "
                   "pickle can run code")
        else:
            why = "not a file written by torch.save"
        raise CheckpointError(f"{path}: not a torch checkpoint ({why})") from None
    except Exception as e:  # torch raises KeyError, RuntimeError, EOFError, ... on other files
        if zipfile.is_zipfile(path) or "zip archive" in str(e):
            why = "a zip archive torch cannot read: damaged, cut short or not torch's"
        elif path.stat().st_size == 0 or isinstance(e, EOFError):
            why = "empty or cut short"
        else:
            why = "not a file written by torch.save"
        raise CheckpointError(f"{path}: not a torch checkpoint ({why})") from None


# The model loaders moved to their models (jaxcomp.models.depth, jaxcomp.models.inpaint), so
# that this I/O module imports no model; the old names keep working for one release.
_MOVED = {"depth_param_problems": "jaxcomp.models.depth",
          "load_depth_checkpoint": "jaxcomp.models.depth",
          "load_depth_model": "jaxcomp.models.depth",
          "load_inpaint_model": "jaxcomp.models.inpaint"}


def __getattr__(name):
    if name in _MOVED:
        warnings.warn(f"jaxcomp.checkpoint.{name} is deprecated: use {_MOVED[name]}.{name}",
                      DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(_MOVED[name]), name)
    raise AttributeError(f"module 'jaxcomp.checkpoint' has no attribute {name!r}")

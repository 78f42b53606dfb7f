"""Checkpoints: orbax parameter trees with a ``config.json`` beside them.

Two layouts are accepted everywhere a ``CKPT`` is asked for (``--ckpt``, ``--depth``, ``--init``):

* a converted checkpoint, ``CKPT/config.json`` + an orbax tree under ``CKPT/params``;
* a training workdir, ``WORKDIR/config.json`` + ``WORKDIR/checkpoints/<step>/`` written by
  ``orbax.checkpoint.CheckpointManager`` (item ``state`` = {"step", "params", "opt_state"});
  the latest step is used.

``config.json`` is ``{"kind": "depth", "model": {...DepthConfig fields...}, "source": {...}}``
(a workdir adds ``"train": {...}``).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxcomp._io import write_json
from jaxcomp.errors import CheckpointError

CONFIG_NAME = "config.json"
PARAMS_NAME = "params"
CHECKPOINTS_NAME = "checkpoints"
STATE_ITEM = "state"


def _read_config(path: Path) -> dict[str, Any]:
    cfg_path = path / CONFIG_NAME
    try:
        with open(cfg_path) as f:
            cfg = json.load(f)
    except FileNotFoundError:
        raise CheckpointError(f"{cfg_path}: missing (not a jaxcomp checkpoint)") from None
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{cfg_path}: invalid JSON ({e})") from None
    if not isinstance(cfg, dict) or "kind" not in cfg:
        raise CheckpointError(f"{cfg_path}: no 'kind' field (not a jaxcomp checkpoint config)")
    return cfg


def save_checkpoint(path: str | os.PathLike, params, config: dict[str, Any]) -> Path:
    """Writes a converted-style checkpoint ``path/`` (config.json + orbax ``params``).

    The directory is assembled under a temporary name beside ``path`` and renamed into place,
    so an interrupted write never leaves something that looks complete. An existing ``path``
    is replaced.

    Args:
        path: destination directory.
        params: pytree of arrays (numpy or jax).
        config: JSON-able dict with at least "kind".

    Returns:
        The checkpoint path.
    """
    import orbax.checkpoint as ocp

    path = Path(path).absolute()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp.", dir=path.parent))
    try:
        params = jax.tree.map(np.asarray, params)
        ckptr = ocp.StandardCheckpointer()
        ckptr.save(tmp / PARAMS_NAME, params)
        ckptr.wait_until_finished()
        write_json(tmp / CONFIG_NAME, config)
        if path.exists():
            old = path.parent / f".{path.name}.old"
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return path


def latest_step(workdir: str | os.PathLike) -> int | None:
    """The latest finished step in ``workdir/checkpoints`` (None if there is none)."""
    ckdir = Path(workdir) / CHECKPOINTS_NAME
    if not ckdir.is_dir():
        return None
    steps = [int(p.name) for p in ckdir.iterdir() if p.is_dir() and p.name.isdigit()]
    return max(steps) if steps else None


def _restore_tree(path: Path):
    import orbax.checkpoint as ocp

    ckptr = ocp.StandardCheckpointer()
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
            raise CheckpointError(f"{path / PARAMS_NAME}: cannot restore ({e})") from e
        return params, cfg
    step = latest_step(path)
    if step is None:
        raise CheckpointError(
            f"{path}: has config.json but neither params/ nor a finished "
            f"{CHECKPOINTS_NAME}/<step>/ directory"
        )
    step_dir = (path / CHECKPOINTS_NAME / str(step) / STATE_ITEM).absolute()
    try:
        state = _restore_tree(step_dir)
    except Exception as e:
        raise CheckpointError(f"{step_dir}: cannot restore ({e})") from e
    if not isinstance(state, dict) or "params" not in state:
        raise CheckpointError(f"{step_dir}: no 'params' in the saved training state")
    cfg = dict(cfg)
    cfg["step"] = step
    return state["params"], cfg


def load_depth_model(path: str | os.PathLike):
    """Loads a depth checkpoint (converted or workdir).

    Args:
        path: checkpoint directory or training workdir.

    Returns:
        (params, DepthConfig).

    Raises:
        CheckpointError: not a depth checkpoint, its model config is invalid, or it holds
        relative-depth weights under a metric head (not finetuned yet).
    """
    from jaxcomp.models.depth import DepthConfig

    params, cfg = load_checkpoint(path)
    if cfg.get("kind") != "depth":
        raise CheckpointError(f"{path}: a {cfg.get('kind')!r} checkpoint, not a depth model")
    try:
        config = DepthConfig.from_dict(cfg["model"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}/{CONFIG_NAME}: invalid depth model config ({e})") from e
    if not isinstance(params, dict) or set(params) != {"encoder", "head"}:
        raise CheckpointError(f"{path}: parameters lack the 'encoder'/'head' trees")
    source = cfg.get("source") or {}
    if config.head == "metric" and source.get("trained_head") == "relative" and "step" not in cfg:
        # Converted from the relative depth_anything_v2_<enc>.pth without --relative: an
        # initialisation for finetuning (load_checkpoint reads it), never a metric model.
        raise CheckpointError(
            f"{path}: relative-depth weights with an untrained metric head; finetune them with "
            "`jaxcomp train depth --init` or convert with --relative"
        )
    return params, config

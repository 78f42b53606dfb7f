"""Tasks: per model, the losses, optimisers and training entry points (and what runs a trained
model over files).

* :mod:`jaxcomp.tasks.depth`: metric depth finetuning (SiLog loss, AdamW with per-group poly
  decay, :class:`~jaxcomp.tasks.depth.DepthTrainConfig`, :func:`~jaxcomp.tasks.depth.train_depth`)
  and depth prediction for image files and sequences.

The inpainter and the dynamics (mu/eta) learning add their modules here. The shared loop
(jitted step, sharding, checkpoints, resume) is :func:`jaxcomp.training.fit`; a task supplies its
loss, optimiser and batches to it.

A task's settings are one frozen dataclass that validates itself. An experiment config file
(``train/configs/*.json``) is that dataclass as a JSON object plus ``"task": NAME``;
:func:`load_config` reads it and :data:`TASKS` names the dataclass and the training function.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from jaxcomp.errors import ConfigError, JaxcompError, UsageError

__all__ = ["TASKS", "task_entry", "config_from_dict", "parse_override", "load_config"]

# task name -> (module, config dataclass, training function ``fn(config, out, progress=...)``).
TASKS: dict[str, tuple[str, str, str]] = {
    "depth": ("jaxcomp.tasks.depth", "DepthTrainConfig", "train_depth"),
    "dynamics": ("jaxcomp.tasks.dynamics", "DynamicsTrainConfig", "train_dynamics"),
    "inpaint": ("jaxcomp.tasks.inpaint", "InpaintTrainConfig", "train_inpaint"),
}


def task_entry(name: str) -> tuple[type, Any]:
    """The config dataclass and training function of task ``name``.

    Raises:
      JaxcompError: no such task.
    """
    if name not in TASKS:
        raise JaxcompError(f"unknown task {name!r}; one of {', '.join(sorted(TASKS))}")
    module, cls, fn = TASKS[name]
    mod = importlib.import_module(module)
    return getattr(mod, cls), getattr(mod, fn)


def config_from_dict(cls: type, d: Mapping[str, Any], source: str = "config"):
    """Builds the dataclass ``cls`` from a mapping, refusing unknown and missing fields.

    Args:
      cls: a task config dataclass.
      d: field name -> value (JSON values).
      source: what to name in error messages (e.g. the file).

    Returns:
      The ``cls`` instance (validated by its ``__post_init__``).

    Raises:
      ConfigError: one line naming ``source`` and the field.
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ConfigError(
            f"{source}: unknown {cls.__name__} field(s) {', '.join(unknown)}; "
            f"known: {', '.join(fields)}"
        )
    missing = [
        n for n, f in fields.items()
        if n not in d and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    ]  # fmt: skip
    if missing:
        raise ConfigError(f"{source}: missing {cls.__name__} field(s) {', '.join(missing)}")
    try:
        return cls(**d)
    except JaxcompError as e:
        raise ConfigError(f"{source}: {e}") from None


def parse_override(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` -> (key, value): the value as JSON if it parses, else the plain string.

    So ``steps=2`` gives 2, ``bf16=true`` True, ``input_size=null`` None,
    ``data=["a","b"]`` a list and ``init=ckpt/x`` the string.

    Raises:
      UsageError: no ``=`` or an empty key.
    """
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise UsageError(f"argument --set: expected KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def load_config(
    path: str | os.PathLike,
    overrides: Mapping[str, Any] | Sequence[str] = (),
    task: str | None = None,
):
    """Reads an experiment config file into its task's dataclass.

    Args:
      path: a JSON object with ``"task"`` and the dataclass's fields.
      overrides: field values replacing the file's: a mapping, or ``KEY=VALUE`` strings
        (:func:`parse_override`).
      task: if given, the task the file must be for.

    Returns:
      (task name, config dataclass instance).

    Raises:
      JaxcompError: unreadable file, no or unknown task, another task than ``task``, or an
        invalid field (one line naming the file and the field).
    """
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError:
        raise JaxcompError(f"{path}: config file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise JaxcompError(f"{path}: cannot read config ({e})") from None
    except json.JSONDecodeError as e:
        raise JaxcompError(f"{path}: invalid JSON ({e})") from None
    if not isinstance(obj, dict):
        raise JaxcompError(f"{path}: expected a JSON object, got {type(obj).__name__}")
    obj = dict(obj)
    name = obj.pop("task", None)
    if not isinstance(name, str):
        raise JaxcompError(f"{path}: no \"task\" field (one of {', '.join(sorted(TASKS))})")
    if task is not None and name != task:
        raise JaxcompError(f"{path}: a {name!r} config, not {task!r}")
    cls, _ = task_entry(name)
    if not isinstance(overrides, Mapping):
        overrides = dict(parse_override(s) for s in overrides)
    return name, config_from_dict(cls, {**obj, **overrides}, source=str(path))

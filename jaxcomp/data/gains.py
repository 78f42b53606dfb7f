"""``dynamics.json`` (format ``jaxcomp-dynamics/1``): the slip gains (and gamma) a fit learned,
per group.

Written by ``jaxcomp train dynamics`` (:mod:`jaxcomp.tasks.dynamics`) and read by every front
end through :func:`jaxcomp.graph.build` (``GraphSpec.dynamics``)::

    {"format": "jaxcomp-dynamics/1",
     "groups": {"<group>": {"mu": float > 0, "eta": float > 0, "gamma": float > 0 | null,
                            "loss": float | null, "steps": int, "sequences": [str, ...]},
                ...,
                "default": {...}},          # always present: fitted on all sequences pooled
     "config": {"group_by": "sequence" | "stage" | "terrain", ...}}

A sequence uses the group its ``group_by`` key names (its name, stage or ``terrain`` field of
sequence.json), else ``default`` (:meth:`Dynamics.for_sequence`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

from jaxcomp._io import write_json
from jaxcomp.domains import GAIN_MAX
from jaxcomp.errors import ConfigError

__all__ = ["FORMAT", "DEFAULT_GROUP", "GROUP_BY", "GroupDynamics", "Dynamics", "group_key",
           "load_dynamics", "write_dynamics"]

FORMAT = "jaxcomp-dynamics/1"
DEFAULT_GROUP = "default"
GROUP_BY = ("sequence", "stage", "terrain")


@dataclasses.dataclass(frozen=True)
class GroupDynamics:
    """The fitted values of one group.

    Attributes:
      mu, eta: slip gains of Eq. (1) (> 0).
      gamma: blending temperature (> 0) if the fit learned or used one, else None.
      loss: the final training loss of the group (None if unknown).
      steps: optimizer steps of the fit.
      sequences: names of the sequences the group was fitted on.
    """

    mu: float
    eta: float
    gamma: float | None = None
    loss: float | None = None
    steps: int = 0
    sequences: tuple[str, ...] = ()

    def to_json(self) -> dict:
        return {"mu": float(self.mu), "eta": float(self.eta),
                "gamma": None if self.gamma is None else float(self.gamma),
                "loss": None if self.loss is None or not math.isfinite(self.loss)
                else float(self.loss),
                "steps": int(self.steps), "sequences": list(self.sequences)}


@dataclasses.dataclass(frozen=True)
class Dynamics:
    """A loaded ``dynamics.json``.

    Attributes:
      groups: group name -> :class:`GroupDynamics` (always holds ``default``).
      group_by: "sequence", "stage" or "terrain": what names a sequence's group.
      config: the fit's settings as written.
      path: the file it was read from (None if built in memory).
    """

    groups: dict[str, GroupDynamics]
    group_by: str
    config: dict = dataclasses.field(default_factory=dict)
    path: str | None = None

    def for_sequence(self, meta) -> tuple[str, GroupDynamics]:
        """The group a sequence uses: the one its ``group_by`` key names, else ``default``.

        Args:
          meta: a :class:`jaxcomp.data.SequenceMeta` (name, stage, terrain).

        Returns:
          (group name, its values).
        """
        key = group_key(meta, self.group_by)
        if key is not None and key in self.groups:
            return key, self.groups[key]
        return DEFAULT_GROUP, self.groups[DEFAULT_GROUP]

    def check_matches(self, metas) -> None:
        """Refuses a file none of whose groups (``default`` aside) names any of the sequences,
        when it has such groups: the sequences were meant for another file.

        Raises:
          ConfigError: one line naming the file, its groups and the sequences' keys.
        """
        named = sorted(set(self.groups) - {DEFAULT_GROUP})
        if not named:
            return
        keys = sorted({str(group_key(m, self.group_by)) for m in metas})
        if not set(named) & set(keys):
            raise ConfigError(
                f"{self.path or 'dynamics'}: no group matches the sequences (groups by "
                f"{self.group_by}: {', '.join(named)}; the sequences' {self.group_by}: "
                f"{', '.join(keys)}); give the file fitted for these sequences")

    def to_json(self) -> dict:
        return {"format": FORMAT,
                "groups": {k: g.to_json() for k, g in self.groups.items()},
                "config": {**self.config, "group_by": self.group_by}}


def group_key(meta, group_by: str) -> str | None:
    """The group name a sequence belongs to under ``group_by`` (None: it names none, e.g. no
    ``terrain`` field)."""
    if group_by == "sequence":
        return meta.name
    if group_by == "stage":
        return meta.stage
    if group_by == "terrain":
        return getattr(meta, "terrain", None)
    raise ConfigError(f"unknown group_by {group_by!r}; one of {', '.join(GROUP_BY)}")


def _positive(path, where: str, name: str, v, optional: bool = False,
              hi: float | None = None) -> float | None:
    if v is None and optional:
        return None
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
        raise ConfigError(f"{path}: {where}.{name} must be a finite number > 0, got {v!r}")
    if hi is not None and v > hi:
        raise ConfigError(f"{path}: {where}.{name} must be a finite number in (0, {hi:g}] "
                          f"(a slip gain; a larger one is a diverged fit), got {v:g}")
    return float(v)


def load_dynamics(path: str | os.PathLike) -> Dynamics:
    """Reads and validates a ``dynamics.json`` (a file, or a training workdir holding one).

    Raises:
      ConfigError: unreadable, not JSON, another format, a group without positive mu and eta
        (or with a non-positive gamma), no ``default`` group, an unknown ``group_by``; one
        line naming the file.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "dynamics.json"
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: dynamics file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read ({e})") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: invalid JSON ({e})") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        got = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        raise ConfigError(f"{path}: not a {FORMAT} file (format {got!r})")
    groups_obj = obj.get("groups")
    if not isinstance(groups_obj, dict) or DEFAULT_GROUP not in groups_obj:
        raise ConfigError(f"{path}: needs a \"groups\" object with a {DEFAULT_GROUP!r} group")
    config = obj.get("config") or {}
    group_by = config.get("group_by", "sequence") if isinstance(config, dict) else None
    if group_by not in GROUP_BY:
        raise ConfigError(f"{path}: config.group_by must be one of {', '.join(GROUP_BY)}, "
                          f"got {group_by!r}")
    groups = {}
    for name, g in groups_obj.items():
        where = f"groups.{name}"
        if not isinstance(g, dict):
            raise ConfigError(f"{path}: {where} must be an object")
        loss = g.get("loss")
        steps = g.get("steps", 0)
        seqs = g.get("sequences", [])
        if not isinstance(steps, int) or isinstance(steps, bool) or steps < 0:
            raise ConfigError(f"{path}: {where}.steps must be an integer >= 0, got {steps!r}")
        if not isinstance(seqs, list) or not all(isinstance(s, str) for s in seqs):
            raise ConfigError(f"{path}: {where}.sequences must be a list of names")
        if loss is not None and (isinstance(loss, bool) or not isinstance(loss, int | float)):
            raise ConfigError(f"{path}: {where}.loss must be a number or null, got {loss!r}")
        groups[name] = GroupDynamics(
            mu=_positive(path, where, "mu", g.get("mu"), hi=GAIN_MAX),
            eta=_positive(path, where, "eta", g.get("eta"), hi=GAIN_MAX),
            gamma=_positive(path, where, "gamma", g.get("gamma"), optional=True),
            loss=None if loss is None else float(loss), steps=steps, sequences=tuple(seqs))
    return Dynamics(groups, group_by, dict(config), str(path))


def write_dynamics(path: str | os.PathLike, dynamics: Dynamics) -> Path:
    """Writes ``dynamics.json`` atomically (a killed run leaves the old file or none)."""
    if DEFAULT_GROUP not in dynamics.groups:
        raise ConfigError(f"dynamics: no {DEFAULT_GROUP!r} group")
    return write_json(path, dynamics.to_json())

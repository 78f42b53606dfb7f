"""Value domains of settings, written once on the config dataclasses and used twice.

A setting's domain (its type, bounds, finiteness or choices) is declared on the field of the
frozen config dataclass that holds it::

    @dataclasses.dataclass(frozen=True)
    class EvalConfig:
        stride: int = setting(1, ge=1)
        gamma: float | None = setting(None, gt=0.0)

        def __post_init__(self):
            check_fields(self)

The dataclass checks it in ``__post_init__`` (:func:`check_fields`), so a config built from
Python is refused with the same words as one built from the command line, and ``argparse``
derives the option's type from it (:func:`arg_type`), so that ``--stride 0`` is refused while
parsing, before any work, with one line naming the option and the allowed range.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import re
from collections.abc import Callable
from typing import Any

from jaxcomp.errors import ConfigError

__all__ = ["Domain", "setting", "domain_of", "check_value", "check_fields", "arg_type",
           "parse_size", "size_type", "parse_ints", "parse_floats", "GAIN", "GAIN_MAX",
           "RATE_HZ", "MAX_SIDE", "SIDE", "MAX_FRAMES", "available_memory", "format_bytes",
           "check_memory"]

_META_KEY = "jaxcomp.domain"

# ------------------------------------------------ upper bounds that physics or memory sets
# Slip gains mu, eta (effective / commanded speed and turn rate): a wheeled robot's lie near 1;
# beyond 10 a rollout leaves any scene within a frame, so such a value is a typo or a diverged
# fit, never a measurement.
GAIN_MAX = 10.0
GAIN = {"gt": 0.0, "le": GAIN_MAX}
# Frame and command rates [Hz]: a camera, a link or a replay between one frame a minute and a
# kilohertz.
RATE_HZ = {"ge": 0.01, "le": 1000.0}
# An image side [px]: 8192 (8K); a float32 RGB frame of 8192 x 8192 is already 768 MiB.
MAX_SIDE = 8192
SIDE = {"ge": 2, "le": MAX_SIDE}
# Frames of one synthetic or recorded drive (at 16 Hz, 1 h 44 min).
MAX_FRAMES = 100_000


@dataclasses.dataclass(frozen=True)
class Domain:
    """The allowed values of one setting.

    Attributes:
      kind: "int", "float" or "str" (what the command line parses the text as).
      gt, ge, lt, le: open and closed bounds (None: unbounded).
      finite: floats must be finite (no NaN or inf); always true for bounds checks.
      choices: the allowed values of a "str" setting (None: any).
      pattern: a regular expression a "str" setting must match whole (None: any).
      optional: None is allowed (the setting's "use the default" value).
      sequence: the setting is a tuple of such values (each checked), non-empty.
    """

    kind: str = "float"
    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    finite: bool = True
    choices: tuple[str, ...] | None = None
    pattern: str | None = None
    optional: bool = False
    sequence: bool = False

    def describe(self) -> str:
        """The domain in words, e.g. 'an integer >= 1' or 'a finite number in (0, 1]'."""
        if self.choices is not None:
            return "one of " + ", ".join(self.choices)
        if self.pattern is not None:
            return f"a string matching {self.pattern}"
        noun = {"int": "an integer", "float": "a finite number" if self.finite else "a number",
                "str": "a string"}[self.kind]
        lo = (f"> {_fmt(self.gt)}" if self.gt is not None else
              f">= {_fmt(self.ge)}" if self.ge is not None else None)
        hi = (f"< {_fmt(self.lt)}" if self.lt is not None else
              f"<= {_fmt(self.le)}" if self.le is not None else None)
        if lo and hi:
            left = "(" if self.gt is not None else "["
            right = ")" if self.lt is not None else "]"
            a = self.gt if self.gt is not None else self.ge
            b = self.lt if self.lt is not None else self.le
            return f"{noun} in {left}{_fmt(a)}, {_fmt(b)}{right}"
        bound = lo or hi
        return f"{noun} {bound}" if bound else noun

    def problem(self, value: Any) -> str | None:
        """Why ``value`` is outside the domain, or None when it is inside."""
        if value is None:
            return None if self.optional else f"must be {self.describe()}, got nothing"
        if self.sequence:
            if isinstance(value, str) or not hasattr(value, "__iter__"):
                return f"must be a list of {self.describe()}, got {_show(value)}"
            items = list(value)
            if not items:
                return f"must list at least one value ({self.describe()})"
            for v in items:
                why = dataclasses.replace(self, sequence=False, optional=False).problem(v)
                if why:
                    return why
            return None
        if self.kind == "str":
            if not isinstance(value, str):
                return f"must be {self.describe()}, got {_show(value)}"
            if self.choices is not None and value not in self.choices:
                return f"must be {self.describe()}, got {value!r}"
            if self.pattern is not None and re.fullmatch(self.pattern, value) is None:
                return f"must be {self.describe()}, got {value!r}"
            return None
        if isinstance(value, bool) or not isinstance(value, int | float):
            try:  # numpy scalars
                value = value.item()
            except AttributeError:
                return f"must be {self.describe()}, got {_show(value)}"
        if self.kind == "int" and (not isinstance(value, int) or isinstance(value, bool)):
            if not (isinstance(value, float) and value.is_integer()):
                return f"must be {self.describe()}, got {_show(value)}"
        if (self.finite or any(b is not None for b in (self.gt, self.ge, self.lt, self.le))) \
                and not math.isfinite(value):
            return f"must be {self.describe()}, got {_show(value)}"
        if ((self.gt is not None and not value > self.gt)
                or (self.ge is not None and not value >= self.ge)
                or (self.lt is not None and not value < self.lt)
                or (self.le is not None and not value <= self.le)):
            return f"must be {self.describe()}, got {_show(value)}"
        return None

    def parse(self, text: str) -> Any:
        """The command-line text as a value of this domain (not yet range-checked)."""
        if self.kind == "int":
            return int(text)
        if self.kind == "float":
            return float(text)
        return text


def _fmt(x: float) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _show(value: Any) -> str:
    """A value as a user typed it (no numpy reprs such as np.float64(0.1))."""
    if hasattr(value, "item") and not isinstance(value, list | tuple):
        try:
            value = value.item()
        except (TypeError, ValueError):  # not a scalar: shown as it is
            pass
    if isinstance(value, float):
        return f"{value:g}"
    return repr(value) if isinstance(value, str) else str(value)


def setting(default: Any = dataclasses.MISSING, *, kind: str | None = None, **bounds) -> Any:
    """A dataclass field with a :class:`Domain` (see the module docstring).

    Args:
      default: the field's default (omit for a required field). A tuple default of a sequence
        setting is fine (tuples are immutable).
      kind: "int", "float" or "str"; default: inferred from ``default``.
      **bounds: the other :class:`Domain` fields (gt, ge, lt, le, finite, choices, optional,
        sequence).

    Returns:
      A ``dataclasses.field``.
    """
    if kind is None:
        probe = default[0] if bounds.get("sequence") and default else default
        kind = ("str" if isinstance(probe, str) or "choices" in bounds or "pattern" in bounds else
                "int" if isinstance(probe, int) and not isinstance(probe, bool) else "float")
    if default is None:
        bounds.setdefault("optional", True)
    dom = Domain(kind=kind, **bounds)
    return dataclasses.field(default=default, metadata={_META_KEY: dom})


def domain_of(cls, name: str) -> Domain:
    """The :class:`Domain` declared on field ``name`` of dataclass ``cls``.

    Raises:
      KeyError: the field has no domain.
    """
    for f in dataclasses.fields(cls):
        if f.name == name and _META_KEY in f.metadata:
            return f.metadata[_META_KEY]
    raise KeyError(f"{cls.__name__}.{name} declares no domain")


def check_value(label: str, dom: Domain, value: Any) -> None:
    """Raises ConfigError('LABEL must be ...') when ``value`` is outside ``dom``."""
    why = dom.problem(value)
    if why:
        raise ConfigError(f"{label} {why}")


def check_fields(obj, error: type[Exception] = ConfigError, prefix: str = "") -> None:
    """Checks every field of dataclass instance ``obj`` that declares a domain.

    Args:
      obj: the instance (call from ``__post_init__``).
      error: the exception type to raise (ConfigError: a ValueError that the command line
        prints as one line).
      prefix: put before the field name in the message (e.g. "eval: ").

    Raises:
      error: with one line, '<prefix><field> must be ..., got ...', for the first bad field.
    """
    for f in dataclasses.fields(obj):
        dom = f.metadata.get(_META_KEY)
        if dom is None:
            continue
        why = dom.problem(getattr(obj, f.name))
        if why:
            raise error(f"{prefix}{f.name} {why}")


def arg_type(cls, name: str) -> Callable[[str], Any]:
    """An argparse ``type=`` that parses and checks one value against ``cls.name``'s domain.

    For a sequence setting use it with ``nargs="+"``: each item is checked.

    Example::

        parser.add_argument("--stride", type=arg_type(EvalConfig, "stride"), default=1)
    """
    dom = domain_of(cls, name)
    item = dataclasses.replace(dom, sequence=False, optional=False)

    def parse(text: str):
        try:
            value = item.parse(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"must be {item.describe()}, got {text!r}") from None
        why = item.problem(value)
        if why:
            raise argparse.ArgumentTypeError(why)
        return value

    parse.__name__ = item.describe()  # what argparse names in "invalid <type> value"
    return parse


# ------------------------------------------------------------- value parsers of the options
# Used by the command line and by the measurement scripts' parsers (jaxcomp.evaluation), so
# they live here, below both, rather than in jaxcomp.cli.
def parse_size(text: str) -> tuple[int, int]:
    """``"320x180"`` -> (320, 180), as (width, height).

    Raises:
      argparse.ArgumentTypeError: not two positive integers joined by ``x``.
    """
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WxH (e.g. 320x180), got {text!r}") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return w, h


def size_type(cls, width: str = "width", height: str = "height"):
    """An argparse ``type=`` for ``--size WxH`` whose range comes from the ``width`` and
    ``height`` fields of config dataclass ``cls`` (see :mod:`jaxcomp.domains`)."""
    doms = domain_of(cls, width), domain_of(cls, height)

    def parse(text: str) -> tuple[int, int]:
        w, h = parse_size(text)
        for side, value, dom in (("width", w, doms[0]), ("height", h, doms[1])):
            why = dom.problem(value)
            if why:
                raise argparse.ArgumentTypeError(f"{side} {why}")
        return w, h

    return parse


def _parse_list(text: str, kind, name: str) -> tuple:
    try:
        return tuple(kind(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated {name}s (e.g. 1,2), got {text!r}") from None


def parse_ints(text: str) -> tuple[int, ...]:
    """``"0,8,16"`` -> (0, 8, 16); empty items are skipped.

    Raises:
      argparse.ArgumentTypeError: an item is not an integer.
    """
    return _parse_list(text, int, "integer")


def parse_floats(text: str) -> tuple[float, ...]:
    """``"0.5,0.7"`` -> (0.5, 0.7); empty items are skipped.

    Raises:
      argparse.ArgumentTypeError: an item is not a number.
    """
    return _parse_list(text, float, "number")


# ----------------------------------------------------------------- memory before allocating
def available_memory() -> int | None:
    """Bytes of memory a new allocation can take now: /proc/meminfo's MemAvailable, else
    the free physical pages (``os.sysconf``); None where neither is known."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):  # no /proc (not Linux): sysconf below
        pass
    for pages in ("SC_AVPHYS_PAGES", "SC_PHYS_PAGES"):
        try:
            return int(os.sysconf(pages)) * int(os.sysconf("SC_PAGE_SIZE"))
        except (ValueError, OSError, AttributeError):  # this name is unknown here: the next
            continue
    return None


def format_bytes(n: float) -> str:
    """``n`` bytes in words: '512 B', '3.2 MiB', '105 GiB'."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" or abs(n) >= 100 else f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} PiB"  # not reached


def check_memory(need: float, what: str, hint: str = "") -> None:
    """Refuses, before it is allocated, work that cannot fit in the memory available.

    Args:
      need: an estimate of the work's peak memory [bytes].
      what: the work, as the message names it (e.g. "synth: 4 frames of 320x180").
      hint: what to change, appended after a semicolon (e.g. "shorten the drive").

    Raises:
      ConfigError: one line, 'WHAT needs about N GiB of memory, more than the M GiB
        available[; HINT]'.
    """
    avail = available_memory()
    if avail is None or need <= avail:
        return
    raise ConfigError(f"{what} needs about {format_bytes(need)} of memory, more than the "
                      f"{format_bytes(avail)} available" + (f"; {hint}" if hint else ""))

"""Argument types shared by every command (one parser per kind of value)."""

from __future__ import annotations

import argparse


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
    from jaxcomp.domains import domain_of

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

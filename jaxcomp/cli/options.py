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

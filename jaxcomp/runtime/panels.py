"""Labelled panels and text overlays for the display's videos and the demo's grid.

What :mod:`jaxcomp.runtime.outputs` draws into ``side_by_side.mp4`` (delayed raw | compensated
| ground truth, a label strip above each panel, an overlay of delay, age and FPS) and what
``jaxcomp demo`` stacks into ``demo_grid.png``: one drawing code for both, with OpenCV's
Hershey font scaled down until the text fits its box.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["PANEL_LABELS", "fit_text", "label_height", "compose_panels", "overlay"]

PANEL_LABELS = ("received (delayed)", "compensated", "ground truth")
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def fit_text(text: str, max_width: int, max_height: int) -> float:
    """The largest Hershey font scale (<= 0.5, >= 0.2) whose rendering of ``text`` fits a
    ``max_width`` x ``max_height`` px box (thickness 1)."""
    scale = 0.5
    while scale > 0.2:
        (w, h), base = cv2.getTextSize(text, _FONT, scale, 1)
        if w <= max_width and h + base <= max_height:
            break
        scale -= 0.05
    return scale


def label_height(width: int) -> int:
    """Height [px] of the label strip above each panel (even, so the video size stays even)."""
    return 16 if width >= 200 else 12


def compose_panels(images: tuple[np.ndarray, ...], labels: tuple[str, ...]) -> np.ndarray:
    """Side-by-side panels with a text label strip above each.

    Args:
      images: equally sized (H, W, 3) uint8 RGB images.
      labels: one label per image.

    Returns:
      (H + label_height(W), n W, 3) uint8 RGB.
    """
    h, w = images[0].shape[:2]
    strip = label_height(w)
    out = np.zeros((h + strip, w * len(images), 3), np.uint8)
    for k, (im, text) in enumerate(zip(images, labels, strict=True)):
        out[strip:, k * w:(k + 1) * w] = im
        scale = fit_text(text, w - 4, strip)
        (_, th), _ = cv2.getTextSize(text, _FONT, scale, 1)
        cv2.putText(out, text, (k * w + 2, (strip + th) // 2), _FONT, scale, (255, 255, 255),
                    1, cv2.LINE_AA)
    return out


def overlay(image: np.ndarray, lines: list[tuple[str, tuple[int, int, int]]]) -> np.ndarray:
    """Text lines drawn at the bottom left of a copy of ``image``, each on a dark band.

    Args:
      image: (H, W, 3) uint8 RGB.
      lines: (text, RGB colour) from top to bottom; lines that no longer fit are left out.

    Returns:
      (H, W, 3) uint8 RGB.
    """
    out = image.copy()
    h, w = out.shape[:2]
    y = h - 3
    for text, colour in reversed(lines):
        scale = fit_text(text, w - 4, max(h // 6, 8))
        (_, th), base = cv2.getTextSize(text, _FONT, scale, 1)
        top = max(y - th - base, 0)
        out[top:y + 1] = (out[top:y + 1] * 0.4).astype(np.uint8)
        cv2.putText(out, text, (2, y - base), _FONT, scale, colour, 1, cv2.LINE_AA)
        y = top - 1
        if y < 8:
            break
    return out

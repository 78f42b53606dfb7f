"""The per-frame image scores every evaluator shares: PSNR, covered-pixel PSNR, coverage."""

from __future__ import annotations

import numpy as np

from jaxcomp import metrics
from jaxcomp.evaluation.config import PSNR_CAP


def as_float(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 image(s) as float32 in [0, 1]."""
    return rgb.astype(np.float32) / 255.0


def score_predictions(pred: np.ndarray, gt: np.ndarray, holes: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """PSNR of predictions against the true frames, over the whole image and the covered pixels.

    Predictions are clipped to [0, 1] (as a display shows them) and every PSNR is capped at
    :data:`PSNR_CAP` (identical images would score +inf).

    Args:
      pred: (F, H, W, 3) float predictions in [0, 1].
      gt: (F, H, W, 3) float32 true frames in [0, 1].
      holes: (F, H, W) bool, the pixels the method did not predict from its source (a render's
        holes, whatever filled them afterwards); None for a method that reports no such mask.

    Returns:
      (psnr, psnr_covered, coverage), each (F,) float64: full-image PSNR [dB]; PSNR over the
      pixels outside ``holes`` [dB] (NaN where every pixel is a hole); the fraction of pixels
      outside ``holes``. The last two are None when ``holes`` is None.
    """

    pred = np.clip(np.asarray(pred, np.float32), 0.0, 1.0)
    psnr = np.minimum(np.asarray(metrics.psnr(pred, gt), np.float64), PSNR_CAP)
    if holes is None:
        return psnr, None, None
    covered = ~np.asarray(holes, bool)
    psnr_covered = np.minimum(np.asarray(metrics.psnr(pred, gt, mask=covered), np.float64),
                              PSNR_CAP)
    return psnr, psnr_covered, covered.mean(axis=(1, 2), dtype=np.float64)

"""The one aggregator of result rows: per-sequence rows -> stage means -> the all-stage mean.

Every results file with per-sequence rows (``jaxcomp eval offline``'s Table III, ``jaxcomp eval
depth``'s Table I, the synthetic-world measurements of ``eval/``) averages them the same way:

1. the per-sequence rows, as given (one per sequence x key values);
2. per stage present (:data:`STAGE_ORDER` first, then any other stage in sorted order) and key
   values: a row with ``"sequence": "*"``, the equal-weight mean over that stage's sequences,
   ``n`` summed;
3. per key values: a row with ``"sequence": "*", "stage": "all"``, the equal-weight mean over
   the stage rows (the paper's "Average"), ``n`` summed.

What a missing value does is a rule per metric, given by the caller:

* :data:`STRICT`: the mean is None if any contributing value is None (Table III: a null LPIPS
  stays null rather than averaging the rows that have one);
* :data:`FINITE`: None and non-finite values are left out; None only if none is left (Table I:
  a sequence without a valid pixel does not void the stage).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

STAGE_ORDER = ("early", "middle", "late", "unknown")
STRICT = "strict"
FINITE = "finite"
# Table III (``jaxcomp eval offline``): rows per sequence x method x delay. A null LPIPS (no
# weights) or covered-pixel score (a method without a holes mask) stays null.
OFFLINE_KEYS = ("method", "delay")
OFFLINE_METRICS = {m: STRICT for m in ("delay_ms", "psnr", "ms_ssim", "lpips", "psnr_covered",
                                        "coverage", "fps")}


def _mean(values: list, rule: str) -> float | None:
    if rule == STRICT:
        return None if any(v is None for v in values) else float(np.mean(values))
    kept = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(kept)) if kept else None


def _mean_row(group: list[dict], stage: str, metrics: Mapping[str, str],
              keys: Sequence[str]) -> dict:
    row = {"sequence": "*", "stage": stage, **{k: group[0][k] for k in keys}}
    row.update({m: _mean([r[m] for r in group], rule) for m, rule in metrics.items()})
    row["n"] = int(sum(r["n"] for r in group))
    return row


def aggregate(rows: Sequence[dict], metrics: Mapping[str, str] = OFFLINE_METRICS,
              keys: Sequence[str] = OFFLINE_KEYS) -> list[dict]:
    """Adds the stage means and the all-stage means to per-sequence rows.

    Args:
      rows: dicts with "sequence", "stage", every key in ``keys``, every metric in ``metrics``
        (a number or None) and "n" (the frames behind the row). Rows with ``"sequence": "*"``
        (an earlier aggregate) are dropped and recomputed.
      metrics: metric name -> :data:`STRICT` or :data:`FINITE`, in the column order of the
        output rows (default: Table III's, :data:`OFFLINE_METRICS`).
      keys: the fields that tell rows of one sequence apart (default: method and delay); each
        key's values keep their order of first appearance.

    Returns:
      The per-sequence rows, then the stage rows, then the "all" rows. Mean rows hold
      "sequence", "stage", the keys, the metrics and "n", in that order.

    Raises:
      ValueError: a rule is neither STRICT nor FINITE.
    """
    bad = {m: r for m, r in metrics.items() if r not in (STRICT, FINITE)}
    if bad:
        raise ValueError(f"aggregate: unknown missing-value rule(s) {bad}")
    per = [r for r in rows if r["sequence"] != "*"]
    combos = list(dict.fromkeys(tuple(r[k] for k in keys) for r in per))
    order = [{v: i for i, v in enumerate(dict.fromkeys(r[k] for r in per))} for k in keys]
    combos.sort(key=lambda c: tuple(o[v] for o, v in zip(order, c, strict=True)))
    stages = [s for s in STAGE_ORDER if any(r["stage"] == s for r in per)]
    stages += sorted({r["stage"] for r in per} - set(stages))

    def groups(source: list[dict], stage: str | None):
        for c in combos:
            group = [r for r in source if (stage is None or r["stage"] == stage)
                     and tuple(r[k] for k in keys) == c]
            if group:
                yield group

    stage_rows = [_mean_row(g, s, metrics, keys) for s in stages for g in groups(per, s)]
    all_rows = [_mean_row(g, "all", metrics, keys) for g in groups(stage_rows, None)]
    return per + stage_rows + all_rows

"""Offline evaluation entry point: ``jaxcomp eval offline``, optionally on the synthetic benchmark.

Every argument goes to ``jaxcomp eval offline`` (see ``jaxcomp eval offline --help``), except
``--synth DIR``, which first renders (once; existing sequences are kept) the synthetic benchmark
of the README into ``DIR``:

* ``DIR/eval``: 2 sequences per stage (early, middle, late; seeds 106 and 107), 320x180, 16 Hz,
  60 frames, used as ``--data`` when no ``--data`` is given;
* ``DIR/train``: one sequence per stage (seeds 101, 102, 103) for ``--tune-cs DIR/train``.

The README's table (``results.json`` records this command line and the data in
``config.provenance``); with no arguments at all, the script runs exactly this::

    python eval/eval_offline.py --synth data/synth --delays 1 5 10 \\
        --methods last,cs,homography,ours,ours-pushpull,ours-telea --depth sensor --poses gt \\
        --stride 3 --out eval/results/offline_synth.json --report eval/results/offline_synth
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

# Held out from the shipped inpainter's training worlds (seeds 0-5 of each stage,
# eval/inpaint_table.py) and from its Table II (100-105).
EVAL_SEEDS = (106, 107)
TRAIN_SEEDS = {"early": 101, "middle": 102, "late": 103}
STAGES = ("early", "middle", "late")
README_ARGS = ("--synth", "data/synth", "--delays", "1", "5", "10", "--methods",
               "last,cs,homography,ours,ours-pushpull,ours-telea", "--depth", "sensor",
               "--poses", "gt", "--stride", "3", "--out", "eval/results/offline_synth.json",
               "--report", "eval/results/offline_synth")


def make_synth(root: Path, progress: bool = True) -> list[Path]:
    """Renders the benchmark sequences under root/eval and root/train (skipping existing ones).

    Returns:
      The evaluation sequence directories.
    """
    from jaxcomp.data.synth import SynthConfig, generate_sequence

    jobs = [(root / "eval" / f"{st}-s{s}", st, s) for st in STAGES for s in EVAL_SEEDS]
    jobs += [(root / "train" / f"{st}-s{s}", st, s) for st, s in TRAIN_SEEDS.items()]
    for path, stage, seed in jobs:
        if not (path / "sequence.json").is_file():
            generate_sequence(SynthConfig(stage=stage, width=320, height=180, n_frames=60,
                                          rate_hz=16.0, seed=seed), path,
                              progress=progress)
    return [j[0] for j in jobs if j[0].parent.name == "eval"]


def main(argv: list[str] | None = None) -> int:
    """Parses ``--synth``, forwards the rest to ``jaxcomp eval offline`` (no arguments: the
    README's run, :data:`README_ARGS`)."""
    from jaxcomp.cli import main as cli_main

    argv = list(sys.argv[1:] if argv is None else argv) or list(README_ARGS)
    ap = argparse.ArgumentParser(add_help=False)
    ap.add_argument("--synth", type=Path, default=None)
    known, rest = ap.parse_known_args(argv)
    if known.synth is not None:
        seqs = make_synth(known.synth, progress="--no-progress" not in rest)
        if "--data" not in rest:
            rest = ["--data", *map(str, seqs), *rest]
    return cli_main(["eval", "offline", *rest])


if __name__ == "__main__":
    sys.exit(main())

"""Runs one experiment config: ``python train/run.py CONFIG.json [--set KEY=VALUE ...]``.

The config (``train/configs/*.json``) is a JSON object with ``"task"`` (``"depth"``) and the
fields of that task's settings dataclass (``jaxcomp.tasks.depth.DepthTrainConfig``); it is the
single source of the run's settings. ``--set`` replaces a field for this run (the value is read
as JSON if it parses, else as a string: ``--set steps=2``, ``--set data=data/seqs``,
``--set 'data=["a","b"]'``). Relative paths in the config are relative to the directory the
command runs from (the repository root for the shipped configs).

    python train/run.py train/configs/depth_synth_tiny.json
    python train/run.py train/configs/depth_terra.json --out runs/terra --set batch=16

The workdir (``--out``, default ``runs/<config name>``) is resumed if it holds a run. Multi-host:
run the same command on every host with JAX_COORDINATOR_ADDRESS=<host0>:<port>,
JAX_NUM_PROCESSES=<n> and JAX_PROCESS_ID=<rank> set (or under SLURM / Open MPI); see
``jaxcomp.training``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from jaxcomp.cli import _Parser, run_command
from jaxcomp.tasks import load_config, task_entry


def main(argv: list[str] | None = None) -> int:
    """Parses ``argv``, trains, prints the workdir's final step; returns the exit status (0
    done, 1 a bad config, data or workdir, 2 a usage error, 130 interrupted)."""
    # _Parser: a usage error is one line, as with the jaxcomp command.
    p = _Parser(prog="train/run.py", description=__doc__.split("\n\n")[0])
    p.add_argument("config", metavar="CONFIG.json", help="experiment config")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="replace a config field for this run (repeatable)")  # fmt: skip
    p.add_argument("--out", help="training workdir (default: runs/<config name>)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    out = Path(args.out) if args.out else Path("runs") / Path(args.config).stem

    def train_one() -> int:
        task, config = load_config(args.config, args.set)
        _, train = task_entry(task)
        state, rows = train(config, out, progress=not args.no_progress)
        last = f", last loss {rows[-1]['loss']:.4f}" if rows else ""
        print(f"{out}: at step {int(state.step)}{last}")
        return 0

    return run_command("train/run.py", train_one, name="train/run.py",
                       interrupted=f"interrupted; {out} resumes from its last checkpoint")

if __name__ == "__main__":
    sys.exit(main())

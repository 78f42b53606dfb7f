"""Ships a trained inpainter in the package: ``jaxcomp/weights/inpaint_small`` (issue 13).

Exports the latest state of a ``jaxcomp train inpaint`` workdir (the main run of
``eval/inpaint_table.py``) as a standalone checkpoint (:func:`jaxcomp.tasks.inpaint.
export_inpainter`: config.json + orbax variables, no optimizer state) and records in its
config.json where it came from: the results file that trained and scored it, that file's
command line and commit (which retrain the weights from scratch), and this script's own
provenance. ``jaxcomp demo``, ``eval offline``, ``replay`` and ``bench`` use these weights when
no ``--inpaint`` is given (:mod:`jaxcomp.graph`).

::

    python eval/ship_inpainter.py --results eval/results/inpaint_table.json \\
        --out jaxcomp/weights/inpaint_small
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from jaxcomp._io import provenance, repo_relative


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--results", type=Path, required=True,
                   help="eval/inpaint_table.py's results JSON (its train.workdir is exported)")
    p.add_argument("--workdir", type=Path, default=None,
                   help="the workdir to export (default: the results file's train.workdir)")
    p.add_argument("--out", type=Path, default=Path("jaxcomp/weights/inpaint_small"))
    return p


def _size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def main(argv: list[str] | None = None) -> int:
    from jaxcomp.tasks.inpaint import export_inpainter

    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(argv)
    res = json.loads(args.results.read_text())
    if res.get("script") != "eval/inpaint_table.py":
        raise SystemExit(f"ship_inpainter.py: {args.results} is not an eval/inpaint_table.py "
                         "results file")
    workdir = args.workdir or Path(res["train"]["workdir"])
    prov = res["provenance"]
    alls = [r for r in res["table"]["results"] if r["stage"] == "all"]
    source = {
        "results": repo_relative(args.results),
        "trained_by": {"command": prov.get("command"), "commit": prov.get("commit"),
                       "dirty": prov.get("dirty"), "machine": prov.get("machine")},
        "train": {k: res["train"][k] for k in ("steps", "final_loss", "gamma", "settings")},
        "table_ii_all_stages": alls,
        "shipped_by": provenance(["eval/ship_inpainter.py", *argv]),
    }
    out = export_inpainter(workdir, args.out, source)
    print(f"wrote {out} ({_size(out) / 1e6:.2f} MB) from {workdir} at step "
          f"{res['train']['steps']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""How long the test suite takes, and how much of the library its fast subset covers.

Runs, one after the other, from the repository root with this interpreter:

1. the fast subset a contributor runs between edits, ``pytest -m "not slow" -n 2 --dist
   loadfile``, under coverage.py (``--cov=jaxcomp``): its wall time (with the coverage
   measurement's own overhead) and every module's line coverage;
2. the whole suite as CI runs it (``.ci/run``'s pytest command, slow tests included): its wall
   time. One test is left out, the check that every generated results table is up to date:
   the README's table of this very file cannot be before the file exists.

Writes the JSON (commit, command line, machine and load averages recorded) that the README's
test-times line is generated from::

    python eval/test_times.py --out eval/results/test_times.json
    python eval/test_times.py --markdown eval/results/test_times.json   # the README's line

Only coverage of the test processes themselves is counted: the command-line runs that tests
start as subprocesses are not (their lines are covered in-process elsewhere).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from jaxcomp._io import provenance, write_json

ROOT = Path(__file__).resolve().parents[1]
PYTEST = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-n", "2",
          "--dist", "loadfile"]
FAST_LIMIT_S = 300.0  # the targets: the fast subset under 5 minutes,
FULL_LIMIT_S = 900.0  # the whole suite under 15, on this 2-core machine
MIN_COVERAGE = 60.0  # percent of lines, in every module, in the fast subset


def _run(cmd: list[str]) -> tuple[float, str]:
    t0 = time.perf_counter()
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    tail = (out.stdout + out.stderr).strip().splitlines()[-1:] or [""]
    if out.returncode != 0:
        raise SystemExit(f"test_times: {' '.join(cmd[2:])} failed ({out.returncode}): {tail[0]}")
    return wall, tail[0]


def measure() -> dict:
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        cov_json = Path(tmp) / "coverage.json"
        fast_cmd = [*PYTEST, "-m", "not slow", "--cov=jaxcomp",
                    f"--cov-report=json:{cov_json}"]
        fast_s, fast_tail = _run(fast_cmd)
        cov = json.loads(cov_json.read_text())
    full_cmd = [*PYTEST, "--deselect", "tests/test_docs.py::test_results_blocks_are_up_to_date"]
    full_s, full_tail = _run(full_cmd)
    modules = {f: round(v["summary"]["percent_covered"], 1) for f, v in cov["files"].items()}
    low = sorted((p, f) for f, p in modules.items() if p < MIN_COVERAGE)
    return {
        "fast": {"command": fast_cmd[2:], "wall_s": fast_s, "pytest": fast_tail,
                 "limit_s": FAST_LIMIT_S, "met": fast_s < FAST_LIMIT_S,
                 "note": "with coverage.py measuring (its overhead included)"},
        "full": {"command": full_cmd[2:], "wall_s": full_s, "pytest": full_tail,
                 "limit_s": FULL_LIMIT_S, "met": full_s < FULL_LIMIT_S},
        "coverage": {"total_percent": round(cov["totals"]["percent_covered"], 1),
                     "min_percent": min(modules.values()),
                     "min_module": min(modules, key=modules.get),
                     "modules_below": [f for _, f in low], "limit_percent": MIN_COVERAGE,
                     "modules": modules},
        "load_avg": {"start": list(load0), "end": list(os.getloadavg())},
    }


def markdown_table(result: dict) -> str:
    """The README's lines: the two wall times and the coverage."""
    f, a, c = result["fast"], result["full"], result["coverage"]
    verdict = lambda ok: "met" if ok else "not met"  # noqa: E731
    return (f"| suite | wall time | target |\n|---|---:|---|\n"
            f"| `pytest -m \"not slow\" -n 2 --dist loadfile` ({f['pytest']}; coverage "
            f"measured) | {f['wall_s'] / 60:.1f} min | < {f['limit_s'] / 60:.0f} min: "
            f"{verdict(f['met'])} |\n"
            f"| the whole suite as `.ci/run` runs it ({a['pytest']}; less the results-table "
            f"check) | {a['wall_s'] / 60:.1f} min "
            f"| < {a['limit_s'] / 60:.0f} min: {verdict(a['met'])} |\n\n"
            f"Line coverage of `jaxcomp/` in the fast subset: {c['total_percent']:.0f}% in all, "
            f"at least {c['min_percent']:.0f}% in every module (the lowest: `{c['min_module']}`; "
            f"target ≥ {c['limit_percent']:.0f}%).")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, help="results JSON to write")
    p.add_argument("--markdown", metavar="JSON", help="print the README's table of a result")
    args = p.parse_args(argv)
    if args.markdown:
        print(markdown_table(json.loads(Path(args.markdown).read_text())))
        return 0
    if args.out is None:
        p.error("give --out FILE.json (or --markdown JSON)")
    prov = provenance(["eval/test_times.py", *(sys.argv[1:] if argv is None else argv)])
    result = {**measure(), "provenance": prov}
    write_json(args.out, result)
    print(markdown_table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""mu and eta learned with ``train dynamics --attitude ground`` on uneven ground (issue 22).

The fit reads no target-frame attitude: each sample's rollout places the robot on the ground
memory of the frames up to its source frame (the past frames' recorded poses register it).
Training drives: uneven seeds 10-15 (early, middle, late; straight, then turning), with the
noise of ``eval/ground_attitude.py`` (odometry 1 cm and 0.2 degrees per frame, depth 1%), true
mu = 0.9, eta = 0.8. The fit: ``jaxcomp train dynamics --attitude ground --size 160x90`` (the
sequences' half size), ``--steps``, ``--lr``, ``--batch 4``. Then ``eval offline --poses
kinematics --attitude ground`` on the held-out drives of ``eval/ground_attitude.py`` (seeds
100-105) with the learned gains (``--dynamics``) and with the true ones, and the PSNR
difference per delay.

    python eval/ground_dynamics.py                  # ~10 min on 2 CPU cores
    python eval/ground_dynamics.py --markdown eval/results/ground_dynamics.json
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from jaxcomp._io import provenance, repo_relative, write_json  # noqa: E402

TRAIN = {10: ("early", False), 11: ("early", True), 12: ("middle", False),
         13: ("middle", True), 14: ("late", False), 15: ("late", True)}


def _ground_attitude():
    spec = importlib.util.spec_from_file_location("_ground_attitude",
                                                  ROOT / "eval" / "ground_attitude.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _train_drives(work: Path, ga, progress: bool) -> list[Path]:
    return [ga.drive(work / f"train-uneven-s{s}", "uneven", s, stage, turning, progress)
            for s, (stage, turning) in TRAIN.items()]


def _psnr(paths: list[Path], ga, **graph) -> dict:
    from jaxcomp import evaluation

    cfg = evaluation.EvalConfig.of(delays=ga.DELAYS, methods=("ours",), poses="kinematics",
                                   attitude="ground", no_lpips=True, grid_frames=0, **graph)
    res = evaluation.evaluate(paths, cfg, progress=False).results
    return {str(r["delay"]): r["psnr"] for r in res["results"]
            if r["sequence"] == "*" and r["stage"] == "all"}


def markdown_table(res: dict) -> str:
    f = res["fit"]
    lines = ["| | μ (truth 0.9) | η (truth 0.8) | PSNR t+1 / t+5 / t+10 on seeds 100–105 |",
             "|---|---:|---:|---:|"]
    true = res["psnr_true"]
    learned = res["psnr_learned"]
    ks = sorted(true, key=int)
    lines.append("| true gains | 0.900 | 0.800 | " + " / ".join(f"{true[k]:.2f}" for k in ks)
                 + " |")
    lines.append(f"| learned, `--attitude ground` | {f['mu']:.3f} ({100 * f['mu_err']:+.1f}%) | "
                 f"{f['eta']:.3f} ({100 * f['eta_err']:+.1f}%) | "
                 + " / ".join(f"{learned[k]:.2f}" for k in ks) + " |")
    lines.append("| learned − true [dB] | | | "
                 + " / ".join(f"{learned[k] - true[k]:+.2f}" for k in ks) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", default=str(ROOT / "data" / "ground_attitude"),
                    help="folder of the drives (shared with eval/ground_attitude.py)")
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--lr", type=float, default=0.04)
    ap.add_argument("--out", default=str(ROOT / "eval" / "results" / "ground_dynamics.json"))
    ap.add_argument("--markdown", metavar="JSON")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if args.markdown:
        print(markdown_table(json.loads(Path(args.markdown).read_text())), end="")
        return 0
    from jaxcomp.cli import main as cli

    prov = provenance(argv if argv is not None else sys.argv)
    t0 = time.time()
    ga = _ground_attitude()
    work = Path(args.work)
    train = _train_drives(work, ga, not args.no_progress)
    held = [p for p, d in ga.drives(work, sorted(ga.STAGES), [], not args.no_progress).values()]
    with tempfile.TemporaryDirectory() as tmp:
        fit_dir = Path(tmp) / "fit"
        rc = cli(["train", "dynamics", "--data", *map(str, train), "--attitude", "ground",
                  "--size", "160x90", "--steps", str(args.steps), "--lr", str(args.lr),
                  "--batch", "4", "--seed", "0", "--no-progress", "--out", str(fit_dir)])
        if rc != 0:
            raise SystemExit(f"ground_dynamics: train dynamics exited {rc}")
        dyn = json.loads((fit_dir / "dynamics.json").read_text())
        group = next(iter(dyn["groups"].values()))
        mu, eta = float(group["mu"]), float(group["eta"])
        learned = _psnr(held, ga, dynamics=str(fit_dir / "dynamics.json"))
    true = _psnr(held, ga, mu=ga.MU, eta=ga.ETA)
    prov["data"] = [repo_relative(p) for p in train + held]
    out = {"provenance": prov,
           "settings": {"steps": args.steps, "lr": args.lr, "batch": 4, "size": [160, 90],
                        "attitude": "ground", "noise": ga.NOISE},
           "fit": {"mu": mu, "eta": eta, "mu_err": mu / ga.MU - 1.0,
                   "eta_err": eta / ga.ETA - 1.0},
           "psnr_true": true, "psnr_learned": learned,
           "learned_minus_true_db": {k: learned[k] - true[k] for k in true},
           "targets": {"gains_within_5pct": bool(max(abs(mu / ga.MU - 1), abs(eta / ga.ETA - 1))
                                                 <= 0.05),
                       "psnr_within_0.1db": bool(np.min([learned[k] - true[k] for k in true])
                                                 >= -0.1)},
           "seconds": time.time() - t0}
    write_json(args.out, out)
    print(markdown_table(out), end="")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

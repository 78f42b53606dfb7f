"""The reference node's hand-tuned kinematics as a baseline (issue 24): ``ours`` with ``--poses
kinematics`` rolled out four ways on held-out flat synthetic drives.

The rows, each the one rollout of ``jaxcomp.pipeline.target_poses`` with the attitude held:

* ``mu = eta = 1``: the skid-steer model with the paper's gains (the Dubins car);
* ``decomp-node``: the reference node's scheme (``--kinematics decomp-node``,
  :func:`jaxcomp.kinematics.rollout_decomp_node`): Euler steps of 0.01 s, v x 2.5, omega
  sign-flipped times a gain min(0.5, 0.1 * 1.1**n) over the n-th 0.03 s tick since the frame;
* ``learned``: the skid-steer model with the gains ``jaxcomp train dynamics`` fits (its
  defaults; ``--size 160x90``, ``--steps``, ``--lr``, ``--batch 4``, as
  ``eval/ground_dynamics.py``) on the flat training drives, seeds 10-15;
* ``true``: the skid-steer model with the drives' true gains mu = 0.9, eta = 0.8, the upper
  reference.

Drives (made with ``eval/ground_attitude.py``'s drive maker, reused when a folder under
``--work`` was made with the same settings; the default ``--work`` is that script's, so its
flat drives at seeds 100 and 104 are shared): flat ground (``surface="flat"``), seeds 100-105
held out (early / middle / late, straight then turning), seeds 10-15 for training, with that
script's noise (odometry 1 cm and 0.2 degrees per frame, depth 1%), 48 frames at 16 Hz,
320x180. Recorded: PSNR of ``ours`` (the default filler) at t+1, t+5, t+10 over all held-out
drives, and over the straight and the turning ones.

    python eval/decomp_node.py                  # ~20 min on 2 CPU cores (estimated)
    python eval/decomp_node.py --quick          # a smoke run: 2 small drives, a short fit
    python eval/decomp_node.py --markdown eval/results/decomp_node.json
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
# (label, GraphSpec settings) of each row; "learned" takes the fit's dynamics.json.
ROWS = ("paper", "decomp-node", "learned", "true")
LABELS = {"paper": "skid-steer, μ = η = 1 (the paper's)",
          "decomp-node": "`--kinematics decomp-node` (the reference node)",
          "learned": "skid-steer, learned μ, η (`train dynamics`)",
          "true": "skid-steer, true μ = 0.9, η = 0.8 (upper reference)"}
# --quick: two small drives of each set, a short fit (a smoke run, not a measurement).
QUICK = {"held": (100, 101), "train": (10, 11), "frames": 24, "size": (96, 54), "steps": 5}


def _ground_attitude():
    spec = importlib.util.spec_from_file_location("_ground_attitude",
                                                  ROOT / "eval" / "ground_attitude.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def drive(ga, path: Path, seed: int, stage: str, turning: bool, progress: bool,
          quick: bool = False) -> Path:
    """One flat drive of the ground studies' world (``ga.drive``), or its small ``--quick``
    version; generated unless ``path`` already holds it."""
    if not quick:
        return ga.drive(path, "flat", seed, stage, turning, progress)
    from jaxcomp.data import synth

    w, h = QUICK["size"]
    cfg = synth.SynthConfig(stage=stage, seed=seed, turning=turning, surface="flat", mu=ga.MU,
                            eta=ga.ETA, width=w, height=h, n_frames=QUICK["frames"],
                            **ga.NOISE)
    if not synth.generated_with(path, cfg):
        synth.generate_sequence(cfg, path, progress=progress, overwrite=True)
    return path


def evaluate(paths: list[Path], names: dict[str, bool], delays, **graph) -> dict:
    """PSNR of ``ours`` per delay over all drives, the straight ones and the turning ones
    (``names``: sequence name -> turning)."""
    from jaxcomp import evaluation

    cfg = evaluation.EvalConfig.of(delays=delays, methods=("ours",), poses="kinematics",
                                   no_lpips=True, grid_frames=0, **graph)
    res = evaluation.evaluate(paths, cfg, progress=False).results
    rows = res["results"]  # one method: the per-drive rows, then the means ("*")
    out = {"all": {str(r["delay"]): r["psnr"] for r in rows
                   if r["sequence"] == "*" and r["stage"] == "all"},
           "per_drive": {n: {str(r["delay"]): r["psnr"] for r in rows if r["sequence"] == n}
                         for n in names}}
    for part, turning in (("straight", False), ("turning", True)):
        ns = [n for n, t in names.items() if t == turning]
        if ns:  # the mean over those drives
            out[part] = {str(k): float(np.mean([out["per_drive"][n][str(k)] for n in ns]))
                         for k in delays}
    out["kinematics"] = res["config"].get("kinematics")
    return out


def markdown_table(res: dict) -> str:
    """The docs' table: PSNR of ``ours`` at t+1 / t+5 / t+10 per rollout, over all held-out
    drives, the straight and the turning ones."""
    ks = [str(k) for k in res["settings"]["delays"]]
    parts = [p for p in ("all", "straight", "turning") if p in res["rows"]["paper"]]
    head = {"all": "all drives", "straight": "straight", "turning": "turning"}
    lines = ["| rollout | μ | η | " + " | ".join(
        f"PSNR {' / '.join('t+' + k for k in ks)}, {head[p]}" for p in parts) + " |",
        "|---|---:|---:|" + "---:|" * len(parts)]
    for name in ROWS:
        r = res["rows"][name]
        mu, eta = r.get("mu"), r.get("eta")
        gains = ("–", "–") if mu is None else (f"{mu:.3f}", f"{eta:.3f}")
        cells = [LABELS[name], *gains]
        cells += [" / ".join(f"{r[p][k]:.2f}" for k in ks) for p in parts]
        lines.append("| " + " | ".join(cells) + " |")
    d, lrn = res["rows"]["decomp-node"], res["rows"]["learned"]
    lines.append("| learned − decomp-node [dB] | | | " + " | ".join(
        " / ".join(f"{lrn[p][k] - d[p][k]:+.2f}" for k in ks) for p in parts) + " |")
    if res["settings"].get("quick"):
        lines += ["", "A `--quick` smoke run (small drives, a short fit): not a measurement."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", default=None,
                    help="folder of the drives (default: eval/ground_attitude.py's, "
                    "data/ground_attitude; with --quick data/decomp_node_quick)")
    ap.add_argument("--steps", type=int, default=150, help="train dynamics steps (default 150)")
    ap.add_argument("--lr", type=float, default=0.04, help="train dynamics lr (default 0.04)")
    ap.add_argument("--quick", action="store_true",
                    help="a smoke run: 2 small drives of each set and a 5-step fit")
    ap.add_argument("--out", default=None,
                    help="results JSON (default eval/results/decomp_node.json; with --quick "
                    "WORK/decomp_node_quick.json)")
    ap.add_argument("--markdown", metavar="JSON", help="print the docs' table of a results "
                    "file and exit")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if args.markdown:
        print(markdown_table(json.loads(Path(args.markdown).read_text())), end="")
        return 0
    from jaxcomp.cli import main as cli

    prov = provenance(argv if argv is not None else sys.argv)
    t0 = time.time()
    ga = _ground_attitude()
    quick = args.quick
    work = Path(args.work or ROOT / "data" / ("decomp_node_quick" if quick
                                              else "ground_attitude"))
    out_path = Path(args.out or (work / "decomp_node_quick.json" if quick
                                 else ROOT / "eval" / "results" / "decomp_node.json"))
    steps = QUICK["steps"] if quick else args.steps
    held_seeds = QUICK["held"] if quick else tuple(sorted(ga.STAGES))
    train_seeds = QUICK["train"] if quick else tuple(TRAIN)
    progress = not args.no_progress
    train = [drive(ga, work / f"train-flat-s{s}", s, *TRAIN[s], progress, quick)
             for s in train_seeds]
    held = [drive(ga, work / f"flat-s{s}", s, *ga.STAGES[s], progress, quick)
            for s in held_seeds]
    from jaxcomp.data.sequence import load_sequence

    names = {load_sequence(p).meta.name: ga.STAGES[s][1] for p, s in zip(held, held_seeds,
                                                                         strict=True)}
    delays = ga.DELAYS
    rows: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        fit_dir = Path(tmp) / "fit"
        w, h = (80, 45) if quick else (160, 90)
        rc = cli(["train", "dynamics", "--data", *map(str, train), "--size", f"{w}x{h}",
                  "--steps", str(steps), "--lr", str(args.lr), "--batch", "4", "--seed", "0",
                  "--no-progress", "--out", str(fit_dir)])
        if rc != 0:
            raise SystemExit(f"decomp_node: train dynamics exited {rc}")
        dyn = json.loads((fit_dir / "dynamics.json").read_text())
        group = next(iter(dyn["groups"].values()))
        fit = {"mu": float(group["mu"]), "eta": float(group["eta"])}
        rows["learned"] = evaluate(held, names, delays,
                                   dynamics=str(fit_dir / "dynamics.json")) | fit
    rows["paper"] = evaluate(held, names, delays, mu=1.0, eta=1.0) | {"mu": 1.0, "eta": 1.0}
    rows["decomp-node"] = evaluate(held, names, delays, kinematics="decomp-node")
    rows["true"] = evaluate(held, names, delays, mu=ga.MU, eta=ga.ETA) | {"mu": ga.MU,
                                                                          "eta": ga.ETA}
    for name in ROWS:
        print(f"{name:12s} PSNR " + " ".join(f"t+{k} {rows[name]['all'][str(k)]:.2f}"
                                              for k in delays), flush=True)
    prov["data"] = [repo_relative(p) for p in train + held]
    ks = [str(k) for k in delays]
    out = {"provenance": prov,
           "settings": {"delays": list(delays), "true_mu": ga.MU, "true_eta": ga.ETA,
                        "noise": ga.NOISE, "surface": "flat", "attitude": "hold",
                        "filler": "push-pull (the default)", "held_out_seeds": list(held_seeds),
                        "train_seeds": list(train_seeds), "quick": quick,
                        "frames": QUICK["frames"] if quick else 48, "rate_hz": 16.0,
                        "size": list(QUICK["size"]) if quick else [320, 180],
                        "fit": {"steps": steps, "lr": args.lr, "batch": 4, "size": [w, h],
                                "attitude": "recorded (train dynamics' default)"}},
           "rows": rows,
           "learned_minus_decomp_node_db": {k: rows["learned"]["all"][k]
                                            - rows["decomp-node"]["all"][k] for k in ks},
           "targets": {"learned_beats_decomp_node": bool(all(
               rows["learned"]["all"][k] > rows["decomp-node"]["all"][k] for k in ks))},
           "seconds": time.time() - t0}
    write_json(out_path, out)
    print(markdown_table(out), end="")
    print(f"wrote {out_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Measures the photometric fit of mu, eta (``jaxcomp train dynamics``) on synthetic drives.

Two measurements, each a results file:

* ``grid``: the convergence table. For every truth (mu, eta) on {0.6, 0.8, 1.0, 1.2, 1.4}^2 it
  renders two middle-stage drives with those gains (seed 0 row-keeping, seed 1 turning, 48
  frames, 320x180, 16 Hz), fits from mu = eta = 1 with pose weight 0, and records the final
  values, their relative errors, whether both are within 5% ("converged"), and steps/s::

      python eval/dynamics_fit.py grid --out eval/results/dynamics_grid.json

* ``terrains``: two terrains, ``soft`` (mu, eta) = (0.8, 0.6) and ``firm`` (1.2, 0.9), trained
  on seeds 0-5 of each stage (odd seeds ``--turning``) with ``--group-by terrain``: the
  photometric fit (pose weight 0, started at mu = eta = 1, never from the pose fit) with the
  attitude held and with ``--attitude recorded`` (the target frames' recorded z, roll, pitch;
  spelled ``target`` before issue 22),
  the same with gamma learned, and the ``--fit poses`` reference (least squares on the odometry).
  Then ``eval offline --poses kinematics`` on the held-out seeds 100-105 of each stage (odd
  ones turning), never trained on, with ``ours`` at k = 1, 5, 10 for: the true gains, each
  fit's dynamics.json, and mu = eta = 1::

      python eval/dynamics_fit.py terrains --out eval/results/dynamics_terrains.json

* ``e2e``: the end-to-end fit with network depth at 160x96: a tiny Depth Anything trained on
  the synthetic world by ``eval/depth_learns.py`` (600 steps) lifts the frames instead of the
  sensor depth; on ``soft`` drives (seeds 0-1 of each stage, seed 1 turning) it fits mu, eta
  with sensor depth, with the network frozen, and with ``--learn mu,eta,gamma,depth`` (the network's
  weights finetuned in the same loss), then evaluates each on seeds 100-101 of each stage::

      python eval/dynamics_fit.py e2e --out eval/results/dynamics_e2e.json

Sequences go under ``--data-root`` (default ``data/dynamics``, reused when present), training
workdirs under ``DATA_ROOT/runs`` (a rerun resumes or reuses them: delete them to refit).
"""

from __future__ import annotations

import argparse
import itertools
import json
import shutil
import sys
import time
from pathlib import Path

from jaxcomp._io import provenance, write_json

GRID = (0.6, 0.8, 1.0, 1.2, 1.4)
TERRAINS = {"soft": (0.8, 0.6), "firm": (1.2, 0.9)}
STAGES = ("early", "middle", "late")
TRAIN_SEEDS = tuple(range(0, 6))
TEST_SEEDS = tuple(range(100, 106))
TOL = 0.05


def _synth(path: Path, stage: str, seed: int, mu: float, eta: float, terrain: str | None,
           frames: int, size: tuple[int, int] = (320, 180)) -> Path:
    """A synthetic drive (odd seeds turning) at ``path``, rendered unless already there."""
    from jaxcomp.data.synth import SynthConfig, generate_sequence

    if not (path / "sequence.json").is_file():
        generate_sequence(SynthConfig(stage=stage, width=size[0], height=size[1],
                                      n_frames=frames, mu=mu, eta=eta, seed=seed,
                                      turning=bool(seed % 2), terrain=terrain), path,
                          progress=False, overwrite=True)
    return path


def _rate(workdir: Path) -> float | None:
    rows = [json.loads(x) for x in (workdir / "metrics.jsonl").read_text().splitlines()]
    rates = [r["steps_per_s"] for r in rows[1:]]  # the first row pays for the compile
    return float(sorted(rates)[len(rates) // 2]) if rates else None


def _fit(data, workdir: Path, fresh: bool, **kw) -> tuple[dict, float, float | None]:
    from jaxcomp.data.gains import load_dynamics
    from jaxcomp.tasks.dynamics import DynamicsTrainConfig, train_dynamics

    if fresh:
        shutil.rmtree(workdir, ignore_errors=True)
    t0 = time.perf_counter()
    train_dynamics(DynamicsTrainConfig(data=tuple(map(str, data)), **kw), workdir,
                   progress=False)
    seconds = time.perf_counter() - t0
    d = load_dynamics(workdir / "dynamics.json")
    return {k: g.to_json() for k, g in d.groups.items()}, seconds, _rate(workdir)


def run_grid(args, command) -> dict:
    rows = []
    root = Path(args.data_root)
    truths = list(itertools.product(GRID, GRID)) if not args.truths else [
        tuple(float(x) for x in t.split(":")) for t in args.truths.split(",")]
    for mu, eta in truths:
        d = root / "grid" / f"mu{mu}_eta{eta}"
        for seed in (0, 1):
            _synth(d / f"s{seed}", "middle", seed, mu, eta, None, 48)
        runs = root / "runs" / (f"grid-l{args.levels}" + (
            "" if args.optimizer == "adam" else f"-{args.optimizer}-lr{args.lr:g}"))
        groups, secs, rate = _fit([d], runs / f"mu{mu}_eta{eta}",
                                  args.fresh, steps=args.steps, batch=args.batch,
                                  levels=args.levels, lr=args.lr, attitude="hold",
                                  optimizer=args.optimizer)
        g = groups["default"]
        err_mu, err_eta = g["mu"] / mu - 1, g["eta"] / eta - 1
        row = {"mu_true": mu, "eta_true": eta, "mu": g["mu"], "eta": g["eta"],
               "mu_rel_err": err_mu, "eta_rel_err": err_eta,
               "converged": abs(err_mu) <= TOL and abs(err_eta) <= TOL,
               "seconds": secs, "steps_per_s": rate}
        rows.append(row)
        print(f"truth ({mu}, {eta}) -> ({g['mu']:.3f}, {g['eta']:.3f}) "
              f"{'ok' if row['converged'] else 'NOT converged'} in {secs:.0f} s",
              file=sys.stderr)
    data = [str(root / "grid")]
    return {"what": "convergence of the photometric fit from mu = eta = 1",
            "settings": {"steps": args.steps, "batch": args.batch, "levels": args.levels,
                         "lr": args.lr, "delays": [1, 3, 5], "size": "320x180",
                         "attitude": "hold", "optimizer": args.optimizer,
                         "drives": "middle stage, seed 0 row-keeping + seed 1 turning, 48 "
                                   "frames at 16 Hz", "pose_weight": 0.0, "tolerance": TOL},
            "rows": rows, "converged": sum(r["converged"] for r in rows), "total": len(rows),
            "provenance": provenance(command, data)}


def _eval(paths, dynamics_path, stride: int, depth: str = "sensor") -> dict:
    """Mean PSNR of ``ours`` over the sequences at each delay, --poses kinematics."""
    from jaxcomp import evaluation

    cfg = evaluation.EvalConfig.of(delays=(1, 5, 10), methods=("ours",), poses="kinematics",
                                stride=stride, no_lpips=True, grid_frames=0, depth=depth,
                                dynamics=None if dynamics_path is None else str(dynamics_path))
    out = evaluation.evaluate(paths, cfg, progress=False)
    return {int(r["delay"]): r["psnr"] for r in out.results["results"]
            if r["method"] == "ours" and r["stage"] == "all"}


def run_terrains(args, command) -> dict:
    from jaxcomp.data.gains import Dynamics, GroupDynamics, write_dynamics

    root = Path(args.data_root) / "terrains"
    train, test = [], []
    for name, (mu, eta) in TERRAINS.items():
        for st in STAGES:
            for s in TRAIN_SEEDS:
                train.append(_synth(root / "train" / f"{name}-{st}-s{s}", st, s, mu, eta, name,
                                    48))
            for s in TEST_SEEDS:
                test.append(_synth(root / "test" / f"{name}-{st}-s{s}", st, s, mu, eta, name,
                                   48))
    runs = Path(args.data_root) / "runs" / "terrains"
    common = dict(group_by="terrain", steps=args.steps, batch=args.batch, lr=args.lr,
                  levels=args.levels)
    fits = {}
    for key, kw in (("photometric", {"attitude": "hold"}),
                    ("photometric+imu", {"attitude": "recorded"}),
                    ("photometric+imu-b12", {"attitude": "recorded", "batch": 12}),
                    ("photometric+gamma", {"learn": ("mu", "eta", "gamma"),
                                           "attitude": "hold"}),
                    ("poses", {"fit": "poses", "steps": 300})):
        groups, secs, rate = _fit(train, runs / key.replace("+", "_"), args.fresh,
                                  **{**common, **kw})
        fits[key] = {"groups": groups, "seconds": secs, "steps_per_s": rate,
                     "dynamics": str(runs / key.replace("+", "_") / "dynamics.json")}
        print(f"{key}: " + ", ".join(f"{g}: ({v['mu']:.3f}, {v['eta']:.3f})"
                                     for g, v in groups.items()), file=sys.stderr)
    truth_path = runs / "truth" / "dynamics.json"
    groups = {n: GroupDynamics(mu, eta) for n, (mu, eta) in TERRAINS.items()}
    groups["default"] = GroupDynamics(1.0, 1.0)
    write_dynamics(truth_path, Dynamics(groups, "terrain", {"note": "the drives' true gains"}))
    evals = {}
    for name in TERRAINS:
        paths = [p for p in test if p.name.startswith(name + "-")]
        evals[name] = {
            "true": _eval(paths, truth_path, args.stride),
            "learned": _eval(paths, fits["photometric"]["dynamics"], args.stride),
            "learned+imu": _eval(paths, fits["photometric+imu"]["dynamics"], args.stride),
            "learned+imu-b12": _eval(paths, fits["photometric+imu-b12"]["dynamics"],
                                     args.stride),
            "learned+gamma": _eval(paths, fits["photometric+gamma"]["dynamics"], args.stride),
            "poses_fit": _eval(paths, fits["poses"]["dynamics"], args.stride),
            "mu=eta=1": _eval(paths, None, args.stride),
        }
        print(f"{name}: {evals[name]}", file=sys.stderr)
    recovery = {}
    for key, f in fits.items():
        recovery[key] = {
            n: {"mu": f["groups"][n]["mu"], "eta": f["groups"][n]["eta"],
                "gamma": f["groups"][n]["gamma"],
                "mu_rel_err": f["groups"][n]["mu"] / mu - 1,
                "eta_rel_err": f["groups"][n]["eta"] / eta - 1,
                "within_5pct": abs(f["groups"][n]["mu"] / mu - 1) <= TOL
                and abs(f["groups"][n]["eta"] / eta - 1) <= TOL}
            for n, (mu, eta) in TERRAINS.items()}
    return {"what": "per-terrain fit on seeds 0-5 and kinematic evaluation on seeds 100-105",
            "terrains": {n: {"mu": m, "eta": e} for n, (m, e) in TERRAINS.items()},
            "settings": {**common, "delays": [1, 3, 5], "size": "320x180", "pose_weight": 0.0,
                         "train_seeds": list(TRAIN_SEEDS), "test_seeds": list(TEST_SEEDS),
                         "stages": list(STAGES), "turning": "odd seeds",
                         "eval": {"delays": [1, 5, 10], "stride": args.stride,
                                  "method": "ours", "poses": "kinematics", "odom_lead": 0}},
            "fits": fits, "recovery": recovery, "eval_psnr": evals,
            "provenance": provenance(command, [str(root)])}


def run_e2e(args, command) -> dict:
    import subprocess

    root = Path(args.data_root) / "e2e"
    depth_dir = root / "depth_learn"
    if not (depth_dir / "train" / "metrics.jsonl").is_file():
        subprocess.run([sys.executable, str(Path(__file__).with_name("depth_learns.py")),
                        "--workdir", str(depth_dir), "--reuse-data", "--no-progress",
                        "--steps", "600",
                        "--out", str(root / "depth_learns.json")], check=True)
    net = str(depth_dir / "train")
    mu, eta = TERRAINS["soft"]
    train = [_synth(root / "train" / f"soft-{st}-s{s}", st, s, mu, eta, "soft", 48, (160, 96))
             for st in STAGES for s in (0, 1)]
    test = [_synth(root / "test" / f"soft-{st}-s{s}", st, s, mu, eta, "soft", 48, (160, 96))
            for st in STAGES for s in (100, 101)]
    runs = Path(args.data_root) / "runs" / "e2e"
    common = dict(group_by="terrain", steps=args.steps, batch=args.batch, lr=args.lr)
    variants = {"sensor depth": ({"attitude": "hold"}, "sensor"),
                "network depth, frozen": ({"depth": net, "attitude": "hold"}, net),
                "network depth, finetuned (mu,eta,gamma,depth)": (
                    {"depth": net, "learn": ("mu", "eta", "gamma", "depth"),
                     "attitude": "hold"}, None)}
    rows = []
    for name, (kw, eval_depth) in variants.items():
        wd = runs / name.split(",")[0].replace(" ", "_") / ("tuned" if eval_depth is None
                                                             else "fixed")
        groups, secs, rate = _fit(train, wd, args.fresh, **{**common, **kw})
        g = groups["soft"]
        depth = str(wd / "depth") if eval_depth is None else eval_depth
        rows.append({"variant": name, "mu": g["mu"], "eta": g["eta"], "gamma": g["gamma"],
                     "mu_rel_err": g["mu"] / mu - 1, "eta_rel_err": g["eta"] / eta - 1,
                     "seconds": secs, "steps_per_s": rate,
                     "psnr": _eval(test, wd / "dynamics.json", args.stride, depth),
                     "psnr_mu_eta_1": _eval(test, None, args.stride, depth)})
        print(f"{name}: ({g['mu']:.3f}, {g['eta']:.3f}) {rows[-1]['psnr']}", file=sys.stderr)
    return {"what": "end-to-end fit with network depth (160x96)",
            "truth": {"mu": mu, "eta": eta},
            "settings": {**common, "delays": [1, 3, 5], "size": "160x96",
                         "train": "seeds 0-1 of each stage (1 turning)",
                         "test": "seeds 100-101 of each stage (101 turning)",
                         "depth_network": "eval/depth_learns.py's tiny Depth Anything",
                         "eval": {"delays": [1, 5, 10], "stride": args.stride}},
            "rows": rows, "provenance": provenance(command, [str(root)])}


def _pct(x: float) -> str:
    return f"{100 * x:+.1f}%"


def markdown_table(result: dict) -> str:
    """The docs' tables of a ``grid`` or ``terrains`` results file."""
    if result.get("what", "").startswith("end-to-end"):
        lines = ["| depth | fitted μ / η (truth 0.8 / 0.6) | γ | PSNR k=1 / 5 / 10, learned | "
                 "PSNR k=1 / 5 / 10, μ = η = 1 |", "|---|---:|---:|---:|---:|"]
        for r in result["rows"]:
            gam = "–" if r["gamma"] is None else f"{r['gamma']:.2e}"
            p = " / ".join(f"{r['psnr'][k]:.2f}" for k in sorted(r["psnr"], key=int))
            q = " / ".join(f"{r['psnr_mu_eta_1'][k]:.2f}"
                           for k in sorted(r["psnr_mu_eta_1"], key=int))
            lines.append(f"| {r['variant']} | {r['mu']:.3f} / {r['eta']:.3f} "
                         f"({_pct(r['mu_rel_err'])} / {_pct(r['eta_rel_err'])}) | {gam} | {p} | "
                         f"{q} |")
        return "\n".join(lines)
    if "rows" in result:  # grid
        rows = {(r["mu_true"], r["eta_true"]): r for r in result["rows"]}
        mus = sorted({k[0] for k in rows})
        etas = sorted({k[1] for k in rows})
        st = result["settings"]
        rates = sorted(r["steps_per_s"] for r in result["rows"] if r["steps_per_s"])
        lines = [f"{result['converged']} of {result['total']} truths converged (both gains "
                 f"within {100 * st['tolerance']:.0f}%) from μ = η = 1 in {st['steps']} steps of "
                 f"batch {st['batch']} ({st.get('optimizer', 'adam')}, pyramid levels "
                 f"{st['levels']}, lr {st['lr']:g}), "
                 f"{rates[len(rates) // 2]:.1f} steps/s median. Cell: fitted μ / η, ✓ "
                 "converged.", "",
                 "| true μ \\ true η | " + " | ".join(f"{e:g}" for e in etas) + " |",
                 "|---|" + "---:|" * len(etas)]
        for m in mus:
            cells = []
            for e in etas:
                r = rows.get((m, e))
                cells.append("–" if r is None else f"{r['mu']:.3f} / {r['eta']:.3f} "
                             + ("✓" if r["converged"] else "✗"))
            lines.append(f"| {m:g} | " + " | ".join(cells) + " |")
        return "\n".join(lines)
    terr = result["terrains"]
    rec = result["recovery"]
    fits = result["fits"]
    lines = ["| terrain (true μ, η) | fit | μ | η | γ | error μ / η | within 5% |",
             "|---|---|---:|---:|---:|---:|:---:|"]
    for n, t in terr.items():
        for key, label in (("photometric", "photometric, pose weight 0, attitude held"),
                           ("photometric+imu", "photometric, pose weight 0, `--attitude recorded`"),
                           ("photometric+imu-b12", "the same, `--batch 12`"),
                           ("photometric+gamma", "photometric, γ learned too"),
                           ("poses", "`--fit poses` (odometry least squares)")):
            r = rec[key][n]
            gam = "–" if r["gamma"] is None else f"{r['gamma']:.2e}"
            lines.append(f"| {n} ({t['mu']:g}, {t['eta']:g}) | {label} | {r['mu']:.3f} | "
                         f"{r['eta']:.3f} | {gam} | {_pct(r['mu_rel_err'])} / "
                         f"{_pct(r['eta_rel_err'])} | {'✓' if r['within_5pct'] else '✗'} |")
    rates = ", ".join(f"{k} {f['steps_per_s']:.2f}" for k, f in fits.items()
                      if f["steps_per_s"] and k != "poses")
    lines += ["", f"Steps/s of the photometric fits ({result['settings']['steps']} steps, "
              "batch 6 or 12 source frames × 3 delays at 320×180; median over the logged "
              f"rows): {rates}.", "",
              "| terrain | k | true μ, η | learned | learned, `--attitude recorded` | the same, "
              "batch 12 | learned, γ too | `--fit poses` | μ = η = 1 |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for n, ev in result["eval_psnr"].items():
        for k in sorted(ev["true"], key=int):
            vals = [ev[v][k] for v in ("true", "learned", "learned+imu", "learned+imu-b12",
                                       "learned+gamma", "poses_fit", "mu=eta=1")]
            lines.append(f"| {n} | {k} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("what", nargs="?", choices=("grid", "terrains", "e2e"))
    p.add_argument("--out")
    p.add_argument("--markdown", metavar="JSON",
                   help="print the docs' table of an earlier run's JSON, and exit")
    p.add_argument("--data-root", default="data/dynamics")
    p.add_argument("--steps", type=int, default=None,
                   help="fit steps (default 100 for grid, 240 for terrains, 150 for e2e)")
    p.add_argument("--batch", type=int, default=None, help="default 4 (grid), 6 (terrains)")
    p.add_argument("--levels", type=int, default=1)
    p.add_argument("--truths", default=None,
                   help="grid: only these truths, 'mu:eta,mu:eta' (an ablation's subset)")
    p.add_argument("--lr", type=float, default=0.05)
    p.add_argument("--optimizer", default="adam", choices=("adam", "lbfgs"),
                   help="grid: the fit's optimizer (the comparison behind the default)")
    p.add_argument("--stride", type=int, default=3, help="eval stride (terrains)")
    p.add_argument("--fresh", action="store_true", help="refit even if a workdir exists")
    return p


def run(args, command) -> None:
    if args.what is None or args.out is None:
        raise SystemExit("dynamics_fit: give grid|terrains|e2e and --out (or --markdown JSON)")
    if args.steps is None:
        args.steps = {"grid": 100, "terrains": 240, "e2e": 150}[args.what]
    if args.batch is None:
        args.batch = 6 if args.what == "terrains" else 4
    run_what = {"grid": run_grid, "terrains": run_terrains, "e2e": run_e2e}[args.what]
    res = run_what(args, command)
    write_json(args.out, res)
    print(f"wrote {args.out}", file=sys.stderr)


def main(argv=None) -> int:
    from jaxcomp.evaluation.report import script_main

    return script_main(argv, __file__, build_parser, run, markdown_table)


if __name__ == "__main__":
    sys.exit(main())

"""Splits the gap between recorded and kinematic target poses (issue 12, "Closing the rest of
the gap").

On held-out synthetic drives (seeds 100-105 of each stage, half of them turning into a
headland, driven with the true mu = 0.8, eta = 0.6; 320x180 at 16 Hz, 60 frames) ``ours``
(sensor depth, push-pull fill) predicts frames t+1, t+5 and t+10 through ``jaxcomp.evaluation``
(one :func:`~jaxcomp.evaluation.prepare` and :func:`~jaxcomp.evaluation.run` per variant):

* ``recorded``: ``--poses gt``, the recorded poses of frames t + k (the upper bound);
* ``true mu, eta``: ``--poses kinematics`` with the drives' true slip gains, attitude held;
* ``learned``: with ``--dynamics FILE`` (only when given);
* ``mu = eta = 1``: the paper's Dubins car;
* with the true mu, eta: ``attitude rate`` and ``attitude damped`` (the
  :class:`~jaxcomp.pipeline.KinematicPlan` options), ``attitude recorded`` (the oracle: the
  rollout's x, y, heading with the recorded z, roll, pitch) and ``odometry lead K`` (K = 1, 3:
  the rollout of delay k starts from the recorded pose of frame t + min(K, k)).

The split, per delay: the gap recorded - (mu = eta = 1); the part of it the true mu, eta close;
what remains, recorded - true, cut by the oracle into its attitude part (oracle - true: roll,
pitch and bob) and the residual (recorded - oracle: position and heading). Beside it, what the
attitude models and the odometry lead recover of the remaining gap.

``attitude_tau`` is the measurement behind :data:`jaxcomp.kinematics.DEFAULT_ATTITUDE_TAU`: the
RMS error of (z, roll, pitch) against the recorded poses at each delay, for holding, the
constant rate and the damped rate over a grid of tau, on the drives of ``--tau-seeds``
(simulated only, no images; seeds 0-39 by default, none of them held out) and on the
evaluated drives.

    python eval/dynamics_split.py                               # ~25 min on 2 CPU cores
    python eval/dynamics_split.py --seeds 100 --out /tmp/split.json   # one per stage, ~4 min
    python eval/dynamics_split.py --dynamics runs/dyn/dynamics.json   # with learned values
    python eval/dynamics_split.py --markdown eval/results/dynamics_split.json

The sequences are written once under ``--data-dir`` (existing ones are kept) with sequence.json's
``terrain`` set to ``--terrain`` (default ``mu<mu>-eta<eta>``), the group a ``dynamics.json``
fitted with ``--group-by terrain`` names them by. With no arguments it writes
eval/results/dynamics_split.json.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

from jaxcomp import camera, kinematics
from jaxcomp._io import provenance, write_json
from jaxcomp.cli.options import parse_floats, parse_ints, parse_size
from jaxcomp.evaluation.report import add_output_arguments, script_main

STAGES = ("early", "middle", "late")
SEEDS = (100, 101, 102, 103, 104, 105)
TRUE_MU, TRUE_ETA = 0.8, 0.6
DELAYS = (1, 5, 10)
LEADS = (0, 1, 3)
TAU_GRID = (0.02, 0.03, 0.04, 0.05, 0.06, 0.08, 0.1, 0.15, 0.2)
TAU_SEEDS = "0-39"


def _seed_list(text: str) -> tuple[int, ...]:
    """``0-39`` (a range, both ends in) or ``1,2,5``."""
    if "-" in text:
        lo, hi = (int(x) for x in text.split("-"))
        return tuple(range(lo, hi + 1))
    return parse_ints(text)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data-dir", type=Path, default=Path("data/synth-dynamics"),
                   help="where the drives are written (existing ones are reused)")
    p.add_argument("--stages", default=",".join(STAGES))
    p.add_argument("--seeds", type=parse_ints, default=",".join(map(str, SEEDS)),
                   help="held-out drive seeds per stage")
    p.add_argument("--mu", type=float, default=TRUE_MU, help="the drives' true mu")
    p.add_argument("--eta", type=float, default=TRUE_ETA, help="the drives' true eta")
    p.add_argument("--terrain", default=None,
                   help="sequence.json terrain of the drives (default mu<mu>-eta<eta>)")
    p.add_argument("--size", type=parse_size, default="320x180", help="WxH")
    p.add_argument("--rate", type=float, default=16.0, help="frame rate [Hz]")
    p.add_argument("--frames", type=int, default=60, help="frames per drive")
    p.add_argument("--delays", type=parse_ints, default=",".join(map(str, DELAYS)))
    p.add_argument("--stride", type=int, default=3, help="evaluate every S-th frame")
    p.add_argument("--leads", type=parse_ints, default=",".join(map(str, LEADS)),
                   help="odometry leads K (0 is the true-mu, eta row itself)")
    p.add_argument("--dynamics", default=None, metavar="FILE",
                   help="a dynamics.json (or training workdir) for the learned row")
    p.add_argument("--taus", type=parse_floats, default=",".join(map(str, TAU_GRID)),
                   help="tau grid [s] of the damped attitude model's error table")
    p.add_argument("--tau-seeds", type=_seed_list, default=TAU_SEEDS,
                   help="simulated drives of the tau table (a-b or a,b,...)")
    add_output_arguments(p, "eval/results/dynamics_split.json")
    return p


def drive_dirs(args) -> list[tuple[Path, str, int, bool]]:
    """(directory, stage, seed, turning) of every evaluated drive; half of each stage's seeds
    turn (alternating with the seed, offset by the stage, so one seed per stage mixes both)."""
    width, height = args.size
    root = args.data_dir / (f"{width}x{height}-{args.rate:g}hz-n{args.frames}"
                            f"-mu{args.mu:g}-eta{args.eta:g}")
    out = []
    for i, stage in enumerate(args.stages.split(",")):
        for seed in args.seeds:
            turning = (seed + i) % 2 == 1
            out.append((root / f"{stage}-s{seed}{'-turn' if turning else ''}", stage, seed,
                        turning))
    return out


def make_drives(args, drives, progress: bool) -> None:
    """Renders the drives that are not there yet."""
    from jaxcomp.data.synth import SynthConfig, generate_sequence

    width, height = args.size
    terrain = args.terrain or f"mu{args.mu:g}-eta{args.eta:g}"
    for path, stage, seed, turning in drives:
        if not (path / "sequence.json").is_file():
            generate_sequence(SynthConfig(
                stage=stage, width=width, height=height, n_frames=args.frames,
                rate_hz=args.rate, mu=args.mu, eta=args.eta, seed=seed, turning=turning,
                name=f"synth-{path.name}", terrain=terrain), path, progress=progress)


def variants(args) -> list[tuple[str, dict]]:
    """(name, EvalConfig settings beyond the shared ones) of every row."""
    true = {"poses": "kinematics", "mu": args.mu, "eta": args.eta}
    rows = [("recorded", {"poses": "gt", "methods": ("last", "ours")}),
            ("true mu, eta", true)]
    if args.dynamics is not None:
        rows.append(("learned", {"poses": "kinematics", "dynamics": args.dynamics}))
    rows += [("mu = eta = 1", {"poses": "kinematics"}),
             ("true, attitude rate", {**true, "attitude": "rate"}),
             ("true, attitude damped", {**true, "attitude": "damped"}),
             ("true, attitude recorded (oracle)", {**true, "attitude": "recorded"})]
    rows += [(f"true, odometry lead {k}", {**true, "odom_lead": k}) for k in args.leads if k]
    return rows


def _base_states(T_world_base: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 6) base states and (N, 3) causal (z, roll, pitch) rates (zeros at frame 0), with
    the functions :func:`jaxcomp.pipeline.plan_from_sequence` uses."""
    states = np.asarray(camera.planar_from_pose(np.asarray(T_world_base, np.float32)))
    rates = np.zeros((len(states), 3), np.float32)
    rates[1:] = np.asarray(kinematics.attitude_rates(states[:-1], states[1:],
                                                     np.diff(times).astype(np.float32)))
    return states, rates


def attitude_errors(drives: list[tuple[np.ndarray, np.ndarray]], delays, taus) -> dict:
    """RMS (z [m], roll, pitch [rad]) error of each attitude model against the recorded poses.

    Args:
      drives: [(T_world_base (N, 4, 4), timestamps (N,)), ...].
      delays: k [frames]; taus: the damped model's grid [s].

    Returns:
      {"models": {name: {"rms": {k: [z, roll, pitch]}, "relative": mean over the terms and
      delays of rms / hold's rms}}, "best_tau": the damped tau with the lowest "relative"}.
    """
    models = [("hold", "hold", 0.04), ("rate", "rate", 0.04)]
    models += [(f"damped tau={t:g}", "damped", t) for t in taus]
    sq: dict = {(m, k): [] for m, _, _ in models for k in delays}
    for T_wb, ts in drives:
        states, rates = _base_states(T_wb, ts)
        for k in delays:
            t0 = np.arange(1, len(ts) - k)  # frame 0 has no rate: it would only repeat hold
            if not len(t0):
                continue
            h = (ts[t0 + k] - ts[t0]).astype(np.float32)
            truth = states[t0 + k, 3:]
            for name, model, tau in models:
                pred = jax.vmap(lambda z, r, hh, m=model, ta=tau: kinematics.extrapolate_attitude(
                    z, r, hh[None], m, ta)[0])(states[t0, 3:], rates[t0], h)
                sq[(name, k)].append(np.square(np.asarray(pred) - truth))
    rms = {key: np.sqrt(np.concatenate(v).mean(0)) for key, v in sq.items() if v}
    out = {}
    for name, _, tau in models:
        per = {str(k): rms[(name, k)].tolist() for k in delays if (name, k) in rms}
        rel = [rms[(name, k)] / np.maximum(rms[("hold", k)], 1e-12) for k in delays
               if (name, k) in rms]
        out[name] = {"tau": tau if name.startswith("damped") else None, "rms": per,
                     "relative": float(np.mean(rel)) if rel else None}
    damped = [v for n, v in out.items() if n.startswith("damped") and v["relative"] is not None]
    best = min(damped, key=lambda v: v["relative"])["tau"] if damped else None
    return {"models": out, "best_tau": best,
            "criterion": "mean over z, roll, pitch and the delays of RMS / hold's RMS"}


def _psnr_rows(results: dict, method: str, delays) -> dict:
    """Per delay, the equal-weight means over the stages (and each stage's) of ``method``."""
    out = {}
    for k in delays:
        rows = [r for r in results["results"] if r["method"] == method and r["delay"] == k
                and r["sequence"] == "*"]
        avg = next(r for r in rows if r["stage"] == "all")
        out[k] = {"psnr": avg["psnr"], "ms_ssim": avg["ms_ssim"],
                  "psnr_covered": avg["psnr_covered"], "coverage": avg["coverage"],
                  "delay_ms": avg["delay_ms"], "n": avg["n"],
                  "psnr_by_stage": {r["stage"]: r["psnr"] for r in rows if r["stage"] != "all"}}
    return out


def split(psnr: dict, delays, leads) -> dict:
    """The gap's split per delay, from {variant: {k: psnr}} (see the module docstring)."""
    out = {}
    for k in delays:
        rec, true, unit = psnr["recorded"][k], psnr["true mu, eta"][k], psnr["mu = eta = 1"][k]
        oracle = psnr["true, attitude recorded (oracle)"][k]
        gap, remaining = rec - unit, rec - true

        def frac(x, gap=gap):
            return x / gap if abs(gap) > 1e-9 else None

        out[str(k)] = {
            "gap_recorded_vs_unit_db": gap,
            "closed_by_true_mu_eta_db": true - unit, "closed_fraction": frac(true - unit),
            "remaining_db": remaining, "remaining_fraction": frac(remaining),
            "attitude_db": oracle - true, "attitude_fraction": frac(oracle - true),
            "position_heading_residual_db": rec - oracle,
            "residual_fraction": frac(rec - oracle),
            "attitude_models_gain_db": {m: psnr[f"true, attitude {m}"][k] - true
                                        for m in ("rate", "damped")},
            "odometry_lead_gain_db": {str(K): psnr[f"true, odometry lead {K}"][k] - true
                                      for K in leads if K},
            "learned_vs_true_db": psnr["learned"][k] - true if "learned" in psnr else None,
            "learned_vs_unit_db": psnr["learned"][k] - unit if "learned" in psnr else None,
        }
    return out


def run(args: argparse.Namespace, argv: list[str]) -> dict:
    """Runs the measurement, prints the tables and writes the JSON; returns the JSON object.

    Args:
      args: the parsed arguments.
      argv: the command line (recorded in the JSON's provenance).
    """
    from jaxcomp import evaluation
    from jaxcomp.data import load_sequence
    from jaxcomp.data.synth import SynthConfig
    from jaxcomp.data.synth.trajectory import simulate_trajectory

    progress = not args.no_progress
    drives = drive_dirs(args)
    paths = [d[0] for d in drives]
    prov = provenance(argv, paths + ([args.dynamics] if args.dynamics else []))
    t0 = time.perf_counter()
    if args.dynamics is not None:  # a bad file is refused before any drive is rendered
        from jaxcomp.data.gains import load_dynamics

        load_dynamics(args.dynamics)
    make_drives(args, drives, progress)
    t_synth = time.perf_counter() - t0
    shared = {"delays": tuple(args.delays), "methods": ("ours",), "depth": "sensor",
              "stride": args.stride, "no_lpips": True, "grid_frames": 0}
    rows = variants(args)
    # Every variant is prepared (and so checked) before the first is run.
    plans = [(name, evaluation.prepare(paths, evaluation.EvalConfig.of(**{**shared, **kw})))
             for name, kw in rows]
    psnr: dict = {}
    table, configs = [], {}
    last = None
    for name, plan in plans:
        t1 = time.perf_counter()
        res = evaluation.run(plan, progress=progress, argv=argv).results
        dt = time.perf_counter() - t1
        per = _psnr_rows(res, "ours", args.delays)
        psnr[name] = {k: v["psnr"] for k, v in per.items()}
        table += [{"variant": name, "delay": k, **v, "seconds": dt} for k, v in per.items()]
        cfg = res["config"]
        configs[name] = {key: cfg[key] for key in ("poses", "mu", "eta", "dynamics", "attitude",
                                                    "attitude_tau", "odom_lead", "gamma")}
        configs[name]["params_used"] = cfg["params_used"]
        if "last" in plan.config.methods:
            last = _psnr_rows(res, "last", args.delays)
        print(f"{name}: " + ", ".join(f"t+{k} {psnr[name][k]:.2f} dB" for k in args.delays)
              + f" ({dt:.0f} s)", flush=True)
    if last is not None:
        table += [{"variant": "last frame", "delay": k, **v, "seconds": None}
                  for k, v in last.items()]
    t_eval = time.perf_counter() - t0 - t_synth

    sim = [simulate_trajectory(SynthConfig(n_frames=args.frames, rate_hz=args.rate,
                                           mu=args.mu, eta=args.eta, seed=s,
                                           turning=s % 2 == 1)) for s in args.tau_seeds]
    tau_sim = attitude_errors([(tr.T_world_base, tr.frame_times) for tr in sim], args.delays,
                              args.taus)
    evaluated = []
    for p in paths:
        s = load_sequence(p)
        T_bc = np.asarray(s.meta.T_base_camera, np.float64)
        evaluated.append((np.asarray(s.poses, np.float64) @ np.linalg.inv(T_bc),
                          np.asarray(s.timestamps, np.float64)))
    tau_eval = attitude_errors(evaluated, args.delays, args.taus)

    width, height = args.size
    out = {
        "script": "eval/dynamics_split.py",
        "spec": {"stages": args.stages.split(","), "seeds": list(args.seeds),
                 "turning": {p.name: t for p, _, _, t in drives}, "mu": args.mu,
                 "eta": args.eta, "terrain": args.terrain or f"mu{args.mu:g}-eta{args.eta:g}",
                 "width": width, "height": height, "rate_hz": args.rate, "frames": args.frames,
                 "delays": list(args.delays), "stride": args.stride, "leads": list(args.leads),
                 "method": "ours (sensor depth, push-pull fill)", "dynamics": args.dynamics,
                 "default_attitude_tau": kinematics.DEFAULT_ATTITUDE_TAU},
        "rows": table,
        "split": split(psnr, args.delays, args.leads),
        "configs": configs,
        "attitude_tau": {"simulated": {"seeds": list(args.tau_seeds), **tau_sim},
                         "evaluated": tau_eval},
        "seconds": {"synth": t_synth, "eval": t_eval, "total": time.perf_counter() - t0},
        "host": {"backend": jax.default_backend(), "platform": platform.platform()},
        "provenance": prov,
    }
    print(markdown_table(out))
    write_json(args.out, out)
    print(f"wrote {args.out}")
    return out


def _f(v, fmt="{:+.2f}") -> str:
    return "–" if v is None else fmt.format(v)


def markdown_table(result: dict) -> str:
    """The docs' tables: ours' PSNR per variant and delay; the split of the gap; the
    attitude models' errors over the tau grid."""
    ks = [str(k) for k in result["spec"]["delays"]]
    by = {}
    for r in result["rows"]:
        by.setdefault(r["variant"], {})[str(r["delay"])] = r["psnr"]
    lines = ["| target poses | " + " | ".join(f"t+{k}" for k in ks) + " |",
             "|---|" + "---:|" * len(ks)]
    for name, vals in by.items():
        lines.append(f"| {name} | " + " | ".join(_f(vals.get(k), "{:.2f}") for k in ks) + " |")
    sp = result["split"]
    lines += ["", "| split [dB] | " + " | ".join(f"t+{k}" for k in ks) + " |",
              "|---|" + "---:|" * len(ks)]

    def row(label, get):
        lines.append(f"| {label} | " + " | ".join(get(sp[k]) for k in ks) + " |")

    def with_frac(key, frac):
        def get(s):
            pct = "" if s[frac] is None else f" ({100 * s[frac]:.0f}%)"
            return _f(s[key]) + pct
        return get

    row("gap: recorded - (mu = eta = 1)", lambda s: _f(s["gap_recorded_vs_unit_db"]))
    row("closed by the true mu, eta", with_frac("closed_by_true_mu_eta_db", "closed_fraction"))
    row("remaining: recorded - true", with_frac("remaining_db", "remaining_fraction"))
    row("of it attitude (oracle - true)", with_frac("attitude_db", "attitude_fraction"))
    row("of it position, heading (recorded - oracle)",
        with_frac("position_heading_residual_db", "residual_fraction"))
    for m in ("rate", "damped"):
        row(f"attitude {m} - hold", lambda s, m=m: _f(s["attitude_models_gain_db"][m]))
    for K in sp[ks[0]]["odometry_lead_gain_db"]:
        row(f"odometry lead {K} - lead 0", lambda s, K=K: _f(s["odometry_lead_gain_db"][K]))
    if sp[ks[0]]["learned_vs_true_db"] is not None:
        row("learned - true", lambda s: _f(s["learned_vs_true_db"]))
    tau = result["attitude_tau"]["simulated"]
    lines += ["", "| attitude model (simulated drives) | relative RMS error |", "|---|---:|"]
    for name, v in tau["models"].items():
        lines.append(f"| {name} | {_f(v['relative'], '{:.3f}')} |")
    lines.append(f"\nbest tau on the simulated drives: {tau['best_tau']:g} s (default "
                 f"{result['spec']['default_attitude_tau']:g} s); on the evaluated drives: "
                 f"{result['attitude_tau']['evaluated']['best_tau']:g} s")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    return script_main(argv, __file__, build_parser, run, markdown_table)


if __name__ == "__main__":
    sys.exit(main())

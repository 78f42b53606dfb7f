"""Measures online adaptation of mu, eta while driving (issue 12, "Online": ``jaxcomp.adapt``).

Held-out synthetic drives (``SynthConfig(mu=0.8, eta=0.6, turning=True)``, seeds 100-105 of
each stage, 320x180 at 16 Hz, sensor depth) go through the emulated link (250 ms delay,
``--skip 2``: one frame in 3 of the 16 Hz stream is sent, 5.3 Hz, about ten frames in 2 s).
Each frame that arrives updates (mu, eta) with :func:`jaxcomp.adapt.adapt_step`, its
prediction made from the frame received before it and the commands between them. From
mu = eta = 1 it reports per drive:

* the time to converge: the drive time (the arrived frame's capture time, from the first
  frame) of the update after which both gains stay within 5% of the truth to the end, the
  time it arrived and how many frames had arrived; null where they end outside;
* the per-frame update cost on this CPU: median and p95 ms of ``adapt_step`` (compiled once,
  the compile excluded);
* mu and eta after 2 s of drive time, and at the end.

The drives turn from 30% of their length on (``turning``): eta is only identifiable where the
robot turns, so ``--seconds`` decides when the turn begins (1.2 s into a 4 s drive).

It writes the JSON and, beside it, a PNG of mu and eta against drive time (the truth dashed).
With ``--demo`` it also runs ``jaxcomp demo`` and ``jaxcomp demo --adapt`` on the same clip and
records both PSNRs of the shown frames.

    python eval/dynamics_online.py --demo                   # ~4 min on 2 CPU cores
    python eval/dynamics_online.py --seeds 100 --stages middle --out /tmp/online.json
    python eval/dynamics_online.py --optimizer adam --lr 0.05 --out /tmp/adam.json
    python eval/dynamics_online.py --markdown eval/results/dynamics_online.json

With no ``--out`` it writes eval/results/dynamics_online.json and dynamics_online.png (the
README's run adds ``--demo``). The adapter's options (``--downsample``, ``--steps``,
``--optimizer``, ``--gradient``, ...) default to :class:`jaxcomp.adapt.AdaptConfig`'s.
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from jaxcomp import adapt, pipeline
from jaxcomp._io import provenance, write_json
from jaxcomp.cli.options import parse_ints, parse_size
from jaxcomp.data import network, synth
from jaxcomp.data.sequence import load_sequence
from jaxcomp.evaluation.report import add_output_arguments, script_main

TOL = 0.05
TARGET_S = 2.0  # the bar: within 5% after 2 s of drive time


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--stages", default="early,middle,late")
    p.add_argument("--seeds", type=parse_ints, default="100,101,102,103,104,105",
                   help="drive seeds per stage")
    p.add_argument("--size", type=parse_size, default="320x180", help="WxH")
    p.add_argument("--rate", type=float, default=16.0, help="frame rate [Hz]")
    p.add_argument("--seconds", type=float, default=4.0, help="drive length [s]")
    p.add_argument("--mu", type=float, default=0.8, help="the world's true mu")
    p.add_argument("--eta", type=float, default=0.6, help="the world's true eta")
    p.add_argument("--straight", action="store_true", help="drives without the turn")
    p.add_argument("--delay-ms", type=float, default=250.0)
    p.add_argument("--skip", type=int, default=2, help="frames skipped between sent frames")
    p.add_argument("--jitter-ms", type=float, default=0.0)
    p.add_argument("--start", type=float, nargs=2, default=(1.0, 1.0), metavar=("MU", "ETA"),
                   help="the gains the adapter starts from (default 1 1)")
    d = adapt.AdaptConfig()
    p.add_argument("--downsample", type=int, default=d.downsample)
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument("--optimizer", default=d.optimizer, choices=adapt.OPTIMIZERS)
    p.add_argument("--lr", type=float, default=d.learning_rate)
    p.add_argument("--gradient", default=d.gradient, choices=adapt.GRADIENTS)
    p.add_argument("--fd-step", type=float, default=d.fd_step)
    p.add_argument("--max-step", type=float, default=d.max_step)
    p.add_argument("--damping", type=float, default=d.damping)
    p.add_argument("--memory", type=float, default=d.memory)
    p.add_argument("--attitude", default=d.attitude, choices=adapt.ATTITUDES)
    p.add_argument("--levels", default=",".join(f"{x:g}" for x in d.levels),
                   help="pyramid weights of the loss, finest first")
    p.add_argument("--demo", action="store_true",
                   help="also run jaxcomp demo with and without --adapt on the same clip")
    p.add_argument("--demo-seconds", type=float, default=4.0)
    add_output_arguments(p, "eval/results/dynamics_online.json")
    return p


def adapt_config(args, width: int, height: int) -> adapt.AdaptConfig:
    return adapt.AdaptConfig(
        height=height, width=width, downsample=args.downsample, steps=args.steps,
        optimizer=args.optimizer, learning_rate=args.lr, gradient=args.gradient,
        fd_step=args.fd_step, max_step=args.max_step, damping=args.damping,
        memory=args.memory, attitude=args.attitude,
        levels=tuple(float(x) for x in args.levels.split(",")))  # fmt: skip


def run_drive(seq, cfg: adapt.AdaptConfig, net: network.NetworkConfig, start, truth) -> dict:
    """Adapts along one drive; returns its record (per-update table and summary)."""
    ts = np.asarray(seq.timestamps, np.float64)
    t0 = float(ts[0])
    arrivals = network.emulate(ts, net)
    order = arrivals.index  # arrival order (keep_order: also capture order)
    commands = seq.commands()
    pairs = list(zip(order[:-1], order[1:], strict=True))
    window = pipeline.command_window_size(commands[0], [(ts[i], ts[j]) for i, j in pairs])
    state = adapt.init_state(cfg, *start)
    rows, ms = [], []
    for n, (i, j) in enumerate(pairs):
        obs, inp = adapt.inputs_from_sequence(seq, int(i), int(j), window, commands)
        t1 = time.perf_counter()
        state = adapt.adapt_step(cfg, state, obs, inp)
        jax.block_until_ready(state.params)
        dt = (time.perf_counter() - t1) * 1e3
        if n > 0:  # the first call compiles
            ms.append(dt)
        mu, eta = adapt.gains(state)
        rows.append({"frame": int(j), "source": int(i), "drive_s": float(ts[j] - t0),
                     "arrival_s": float(arrivals.receive_time[n + 1] - t0), "mu": mu,
                     "eta": eta, "loss": float(state.loss),
                     "verdict": adapt.VERDICTS[int(state.verdict)], "ms": dt})
    mus = np.array([r["mu"] for r in rows])
    etas = np.array([r["eta"] for r in rows])
    k = adapt.converged_at(mus, etas, *truth, tol=TOL)
    at = [r for r in rows if r["drive_s"] <= TARGET_S + 1e-9]
    last_at = at[-1] if at else None
    ok_at = (last_at is not None and abs(last_at["mu"] / truth[0] - 1) <= TOL
             and abs(last_at["eta"] / truth[1] - 1) <= TOL)
    return {
        "converged": None if k is None else {
            "drive_s": rows[k]["drive_s"], "arrival_s": rows[k]["arrival_s"],
            "frames_arrived": k + 2, "updates": k + 1},
        "within_tol_at_target": ok_at,
        "at_target": None if last_at is None else {"mu": last_at["mu"],
                                                   "eta": last_at["eta"]},
        "final": {"mu": rows[-1]["mu"], "eta": rows[-1]["eta"]},
        "rejected": sum(r["verdict"] != "accepted" for r in rows),
        "update_ms": ms,
        "updates": rows,
    }


def run_demo_pair(args, out_dir: Path) -> dict:
    """``jaxcomp demo`` and ``jaxcomp demo --adapt`` on the same clip: both PSNRs."""
    from jaxcomp.apps.demo import DemoConfig, run_demo
    from jaxcomp.graph import GraphSpec

    res = {}
    for name, on in (("fixed", False), ("adapt", True)):
        cfg = DemoConfig(seconds=args.demo_seconds, graph=GraphSpec(adapt=on))
        r = run_demo(cfg, out_dir / name, progress=not args.no_progress)
        res[name] = {"psnr_compensated": r["metrics"]["compensated"]["psnr"],
                     "psnr_received": r["metrics"]["received"]["psnr"],
                     "ssim_compensated": r["metrics"]["compensated"]["ssim"],
                     "adapt": None if "adapt" not in r else {
                         k: r["adapt"][k] for k in ("start", "truth", "final",
                                                    "converged_time_s", "updates", "rejected",
                                                    "update_ms_median", "update_ms_p95")}}
    res["settings"] = {"seconds": args.demo_seconds, "note": "jaxcomp demo defaults otherwise "
                       "(stage middle, 320x180, 30 Hz, delay 250 ms, skip 5, mu = eta = 1 at "
                       "the start, world 0.9 / 0.8)"}
    return res


def run(args: argparse.Namespace, argv: list[str]) -> dict:
    """Runs the measurement, prints a summary and writes the JSON and the plot."""
    prov = provenance(argv)
    w, h = args.size
    cfg = adapt_config(args, w, h)
    net = network.NetworkConfig(delay_ms=args.delay_ms, skip=args.skip,
                                jitter_ms=args.jitter_ms)
    truth = (args.mu, args.eta)
    n_frames = int(round(args.seconds * args.rate)) + 1
    t_start = time.perf_counter()
    drives = []
    with tempfile.TemporaryDirectory(prefix="dynamics_online.") as tmp:
        for stage in args.stages.split(","):
            for seed in args.seeds:
                scfg = synth.SynthConfig(stage=stage, width=w, height=h, n_frames=n_frames,
                                         rate_hz=args.rate, mu=args.mu, eta=args.eta,
                                         turning=not args.straight, seed=seed)
                path = Path(tmp) / f"{stage}-{seed}"
                synth.generate_sequence(scfg, path, progress=not args.no_progress)
                seq = load_sequence(path)
                rec = run_drive(seq, cfg, net, tuple(args.start), truth)
                rec = {"stage": stage, "seed": seed, **rec}
                drives.append(rec)
                c = rec["converged"]
                print(f"{stage:6s} seed {seed}: "
                      + (f"converged at {c['drive_s']:.2f} s drive time ({c['updates']} "
                         f"updates)" if c else "not converged")
                      + f"; at {TARGET_S:g} s mu {rec['at_target']['mu']:.3f} eta "
                      f"{rec['at_target']['eta']:.3f}; end mu {rec['final']['mu']:.3f} eta "
                      f"{rec['final']['eta']:.3f}; rejected {rec['rejected']}", flush=True)
        demo = run_demo_pair(args, Path(tmp) / "demo") if args.demo else None
    all_ms = np.concatenate([d["update_ms"] for d in drives])
    conv = [d["converged"]["drive_s"] for d in drives if d["converged"]]
    summary = {
        "drives": len(drives),
        "converged": len(conv),
        "within_tol_at_target": sum(d["within_tol_at_target"] for d in drives),
        "converged_drive_s": {"median": float(np.median(conv)) if conv else None,
                              "max": float(np.max(conv)) if conv else None},
        "update_ms": {"median": float(np.median(all_ms)), "p95": float(np.percentile(all_ms, 95)),
                      "n": int(all_ms.size)},
    }
    print(f"converged {len(conv)}/{len(drives)} (median {summary['converged_drive_s']['median']}"
          f" s); within 5% at {TARGET_S:g} s: {summary['within_tol_at_target']}/{len(drives)}; "
          f"update {summary['update_ms']['median']:.1f} ms median, "
          f"{summary['update_ms']['p95']:.1f} ms p95")
    if demo:
        print(f"demo PSNR: fixed mu = eta = 1 {demo['fixed']['psnr_compensated']:.2f} dB, "
              f"--adapt {demo['adapt']['psnr_compensated']:.2f} dB (received "
              f"{demo['fixed']['psnr_received']:.2f} dB)")
    out = {
        "script": "eval/dynamics_online.py",
        "setup": {"stages": args.stages.split(","), "seeds": list(args.seeds),
                  "size": [w, h], "rate_hz": args.rate, "seconds": args.seconds,
                  "truth": {"mu": args.mu, "eta": args.eta}, "turning": not args.straight,
                  "start": {"mu": args.start[0], "eta": args.start[1]},
                  "link": {"delay_ms": args.delay_ms, "skip": args.skip,
                           "jitter_ms": args.jitter_ms,
                           "arrival_hz": args.rate / (args.skip + 1)},
                  "tolerance": TOL, "target_s": TARGET_S, "adapter": _config_json(cfg)},
        "summary": summary,
        "drives": drives,
        "demo": demo,
        "seconds": time.perf_counter() - t_start,
        "host": {"backend": jax.default_backend(), "platform": platform.platform()},
        "provenance": prov,
    }
    out_path = Path(args.out)
    write_json(out_path, out)
    png = out_path.with_suffix(".png")
    # Each line starts at the drive's start, at the gains the adapter starts from.
    adapt.plot_gains(png, [{"t": [0.0] + [r["drive_s"] for r in d["updates"]],
                            "mu": [args.start[0]] + [r["mu"] for r in d["updates"]],
                            "eta": [args.start[1]] + [r["eta"] for r in d["updates"]],
                            "label": f"{d['stage']} {d['seed']}"} for d in drives],
                     truth, TOL, title=f"online adaptation from mu = eta = 1, "
                     f"{args.rate / (args.skip + 1):.1f} Hz arrivals, {args.delay_ms:g} ms")
    print(f"wrote {out_path} and {png}")
    return out


def _config_json(cfg: adapt.AdaptConfig) -> dict:
    import dataclasses

    return dataclasses.asdict(cfg)


def markdown_table(result: dict) -> str:
    """The docs' table: per drive, the time to converge and the gains at 2 s."""
    lines = ["| drive | converged at (drive time) | updates | μ, η at 2 s | μ, η at the end |",
             "|---|---:|---:|---:|---:|"]
    for d in result["drives"]:
        c = d["converged"]
        a, f = d["at_target"], d["final"]
        lines.append(f"| {d['stage']} {d['seed']} | "
                     + (f"{c['drive_s']:.2f} s" if c else "–") + " | "
                     + (str(c["updates"]) if c else "–")
                     + f" | {a['mu']:.3f}, {a['eta']:.3f} | {f['mu']:.3f}, {f['eta']:.3f} |")
    s = result["summary"]
    lines.append("")
    lines.append(f"Per-frame update: {s['update_ms']['median']:.1f} ms median, "
                 f"{s['update_ms']['p95']:.1f} ms p95 ({s['update_ms']['n']} updates).")
    if result.get("demo"):
        dm = result["demo"]
        lines.append(f"`jaxcomp demo`: {dm['fixed']['psnr_compensated']:.2f} dB; "
                     f"`jaxcomp demo --adapt`: {dm['adapt']['psnr_compensated']:.2f} dB.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    return script_main(argv, __file__, build_parser, run, markdown_table)


if __name__ == "__main__":
    sys.exit(main())

"""The live runtime against the wall clock: dropped and late display frames, and latency.

Renders a middle-stage synthetic drive of ``--seconds`` (60 s) at the display rate (30 Hz) at
``--size`` (320x180) once under ``--work`` (reused when it exists), then runs ``jaxcomp
replay`` on it with ``--realtime`` (250 ms delay, skip 5, sensor depth, the default hole
filler: the shipped network) and its videos on (encoded on the output thread), scoring off
(scoring competes with the display on a 2-core CPU; simulated time gives the same frames,
scored), and a second time on simulated time with scoring, for the PSNR of the compensated
and the delayed feed against ground truth. First it times the graph alone (``jaxcomp bench`` at
the same size, nothing else running), the display stage's floor on this machine at this hour.
The issue's targets (CPU, 320x180): at most 1% of
display frames dropped or late, and p95 from display tick to emitted frame under 33 ms.

    python eval/runtime_realtime.py --out eval/results/runtime_realtime.json
    python eval/runtime_realtime.py --markdown eval/results/runtime_realtime.json
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from jaxcomp import _malloc

if __name__ == "__main__":
    # An entry point, as the console script: the host allocator is tuned before jax starts
    # XLA's threads (later, their glibc arenas keep mmapping large blocks; JAXCOMP_MALLOC=system:
    # glibc's defaults). Imported (the tests), the module leaves the allocator alone.
    _malloc.tune()

from jaxcomp._io import provenance, repo_relative, write_json  # noqa: E402
from jaxcomp.cli.options import parse_size  # noqa: E402
from jaxcomp.evaluation.report import add_output_arguments, script_main  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--work", type=Path, default=Path("data/runtime"))
    p.add_argument("--size", type=parse_size, default=(320, 180))
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--inpaint", default=None, metavar="CKPT|none")
    p.add_argument("--attitude", default="hold", choices=("hold", "rate", "damped", "ground"),
                   help="the display's attitude model (ground: the memory is fused from every "
                   "arriving frame on the receiver thread; the drive's robot block gives the "
                   "wheels)")
    add_output_arguments(p, "eval/results/runtime_realtime.json")
    return p


def _drive(args) -> Path:
    from jaxcomp.data.synth import SynthConfig, generate_sequence

    w, h = args.size
    path = args.work / f"middle-s{args.seed}-{w}x{h}-{args.seconds:g}s"
    if (path / "sequence.json").is_file():
        return path
    n = int(round(args.seconds * args.fps)) + 1
    cfg = SynthConfig(stage="middle", width=w, height=h, n_frames=n, rate_hz=args.fps,
                      seed=args.seed, mu=0.9, eta=0.8)
    return generate_sequence(cfg, path, progress=not args.no_progress, overwrite=True)


def _keep(stats: dict) -> dict:
    return {k: stats[k] for k in ("stream", "summary", "metrics", "timing", "graph")
            if k in stats}


def run(args: argparse.Namespace, argv: list[str]) -> dict:
    from jaxcomp.apps.bench import BenchConfig, run_bench
    from jaxcomp.apps.replay import ReplayConfig, replay
    from jaxcomp.graph import GraphSpec

    prov = provenance(argv)
    seq = _drive(args)
    out = {"script": "eval/runtime_realtime.py", "sequence": repo_relative(seq),
           "size": list(args.size), "seconds": args.seconds, "fps": args.fps}
    # The graph alone on the idle machine, in the same run: whether this CPU, at this hour (a
    # shared VM's speed varies), can make the display's budget at all.
    idle = run_bench(BenchConfig(sizes=(tuple(args.size),), graph=GraphSpec(inpaint=args.inpaint),
                                 repeats=20, ground=False), progress=False)["sizes"][0]
    out["attitude"] = args.attitude
    rt_stages = {st["name"]: st for st in idle["runtime_stages"]}
    out["idle_graph_ms"] = {
        "compensate_median": idle["compensate"]["median_ms"],
        "compensate_p95": idle["compensate"]["p95_ms"],
        "display_median": rt_stages["display"]["median_ms"],
        "display_p95": rt_stages["display"]["p95_ms"],
        "receiver_median": rt_stages["receiver"]["median_ms"],
        "stages_median": {st["name"]: st["median_ms"] for st in idle["stages"]},
        "budget": 1e3 / args.fps,
        "note": "jaxcomp bench at this size, nothing else running: the whole graph, and the "
                "runtime's display jit alone (the display stage's floor)"}
    with tempfile.TemporaryDirectory() as tmp:
        rt = replay(ReplayConfig(fps=args.fps, delay_ms=250.0, skip=5, realtime=True,
                                 score=False, bag=False,
                                 graph=GraphSpec(inpaint=args.inpaint, attitude=args.attitude)),
                    seq, Path(tmp) / "rt", progress=not args.no_progress)
        sim = replay(ReplayConfig(fps=args.fps, delay_ms=250.0, skip=5, bag=False,
                                  videos=False,
                                  graph=GraphSpec(inpaint=args.inpaint, attitude=args.attitude)),
                     seq, Path(tmp) / "sim", progress=not args.no_progress)
    st = rt["stream"]
    out["realtime"] = _keep(rt)
    out["simulated"] = _keep(sim)
    out["targets"] = {
        "dropped_or_late_fraction": (st["dropped_ticks"] + st["late_ticks"]) / st["ticks_done"],
        "latency_p95_ms": rt["timing"]["latency_ms"]["p95"],
        "psnr_gain_db": sim["metrics"]["psnr_gain_db"]}
    out["provenance"] = {**prov, "data": [repo_relative(seq)]}
    write_json(args.out, out)
    print(markdown_table(out))
    print(f"wrote {args.out}")
    return out


def _idle_rows(idle: dict | None) -> list[str]:
    """The probe rows: the graph, and the display's jit, alone on the idle machine."""
    if idle is None:
        return []
    rows = [f"| the graph alone on the idle machine (same run), median / p95 ms | "
            f"{idle['compensate_median']:.1f} / {idle['compensate_p95']:.1f} (budget "
            f"{idle['budget']:.1f}) |"]
    if "display_median" in idle:
        rows.append(f"| the display stage alone on the idle machine, median / p95 ms | "
                    f"{idle['display_median']:.1f} / {idle['display_p95']:.1f} |")
    return rows


def markdown_table(result: dict) -> str:
    """The realtime run's counts and latencies, and the simulated run's PSNRs."""
    rt, sim, tg = result["realtime"], result["simulated"], result["targets"]
    st, t = rt["stream"], rt["timing"]
    w, h = result["size"]
    f = lambda d, k: "–" if d.get(k) is None else f"{d[k]:.1f}"  # noqa: E731
    lines = [
        "| measure | value |", "|---|---:|",
        f"| display ticks ({result['seconds']:g} s at {result['fps']:g} Hz, {w}×{h}) | "
        f"{st['ticks_done']} |",
        f"| dropped / late ticks | {st['dropped_ticks']} / {st['late_ticks']} "
        f"({100 * tg['dropped_or_late_fraction']:.2f}%) |",
        f"| tick → emitted frame, p50 / p95 ms | {f(t['latency_ms'], 'p50')} / "
        f"{f(t['latency_ms'], 'p95')} |",
        *_idle_rows(result.get("idle_graph_ms")),
        f"| display stage (rollout, render, fill), p50 / p95 ms | "
        f"{f(t['display_ms'], 'p50')} / {f(t['display_ms'], 'p95')} |",
        f"| receiver stage per arrived frame (depth fill, cloud), p50 ms | "
        f"{f(t['prepare_ms'], 'p50')} |",
        f"| frames arrived / prepared | {st['frames_arrived_in_replay']} / "
        f"{st['frames_prepared']} |",
        f"| PSNR compensated / delayed raw (simulated run, same frames) | "
        f"{sim['metrics']['compensated']['psnr']:.2f} / {sim['metrics']['raw']['psnr']:.2f} dB |",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    return script_main(argv, __file__, build_parser, run, markdown_table)


if __name__ == "__main__":
    sys.exit(main())

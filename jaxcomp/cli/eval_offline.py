"""``jaxcomp eval offline``: the paper's offline evaluation of delay-compensation methods.

Example::

    jaxcomp eval offline --data data/synth-eval --delays 1 5 10 \\
        --methods last,cs,homography,ours,ours-telea --depth sensor --poses gt --stride 3 \\
        --out results.json --report report/

For every evaluated frame t (every ``--stride`` frames) and delay k, each method predicts
I_{t+k} from frame t alone, its pose, the commands and the timestamps. ``--poses gt`` renders
at the recorded pose of frame t + k; ``--poses kinematics`` rolls the skid-steer model forward
from the commands (``--mu``, ``--eta``). ``cs`` (crop-and-scale) always predicts its window from
the commands, whatever ``--poses`` says, since that is the method. See
:mod:`jaxcomp.evaluation` for the results.json schema.

``--tune-cs TRAIN...`` first grid-searches crop-and-scale's reference depth Z_ref on training
sequences (keep them disjoint from ``--data``) and evaluates with the best value; without
``--data`` it only prints the search.
"""

from __future__ import annotations

import argparse
import sys


def _methods(text: str) -> tuple[str, ...]:
    return tuple(m.strip() for m in text.split(",") if m.strip())


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``eval offline`` arguments."""
    from jaxcomp.baselines import CS_ZREF_DEFAULT
    from jaxcomp.evaluation import METHODS

    parser.add_argument("--data", nargs="+", metavar="SEQ",
                        help="sequence directories (or folders of them)")
    parser.add_argument("--delays", nargs="+", type=int, default=[1, 5, 10], metavar="K",
                        help="delays in frames at the sequence rate (default 1 5 10)")
    parser.add_argument("--methods", type=_methods, default=("last", "cs", "homography", "ours"),
                        help=f"comma-separated, from {','.join(METHODS)} "
                        "(default last,cs,homography,ours)")
    parser.add_argument("--depth", default="sensor", metavar="sensor|CKPT",
                        help="'sensor' or a depth checkpoint / training workdir (default sensor)")
    parser.add_argument("--poses", choices=("gt", "kinematics"), default="gt",
                        help="target poses: recorded (gt, default) or rolled out from commands")
    parser.add_argument("--mu", type=float, default=1.0, help="kinematic slip gain mu (default 1)")
    parser.add_argument("--eta", type=float, default=1.0,
                        help="kinematic slip gain eta (default 1)")
    parser.add_argument("--stride", type=int, default=1, help="evaluate every S-th frame")
    parser.add_argument("--seed", type=int, default=0,
                        help="picks the grid frames (every method is deterministic)")
    parser.add_argument("--out", help="results.json to write")
    parser.add_argument("--report", metavar="DIR",
                        help="write table.md, psnr_vs_delay.png and grid_*.png here")
    parser.add_argument("--lpips-weights", metavar="FILE",
                        help="LPIPS weights from `jaxcomp convert lpips` (else LPIPS is null)")
    parser.add_argument("--cs-zref", type=float, default=CS_ZREF_DEFAULT, metavar="M",
                        help=f"crop-and-scale reference depth [m] (default {CS_ZREF_DEFAULT}, "
                        "tuned on synthetic training sequences)")
    parser.add_argument("--tune-cs", nargs="+", metavar="TRAIN",
                        help="grid-search the cs reference depth on these training sequences")
    parser.add_argument("--ground", choices=("base", "world"), default="base",
                        help="homography plane: the robot base's z=0 (default) or the world's")
    parser.add_argument("--gamma", type=float, default=None,
                        help="blending temperature of ours (default: the pipeline's)")
    parser.add_argument("--radius", choices=("pixel", "paper"), default="pixel",
                        help="sphere radius rule of ours (default pixel)")
    parser.add_argument("--footprint", type=float, default=None,
                        help="s of the pixel radius rule (default: the pipeline's)")
    parser.add_argument("--sky", choices=("far", "drop"), default=None,
                        help="depth fill of unknown sky regions (default: the pipeline's)")
    parser.add_argument("--interior", choices=("neighbors", "near", "far", "drop"),
                        default=None, help="depth fill of other unknown depth")
    parser.add_argument("--ms-ssim-scales", type=int, default=None,
                        help="MS-SSIM scales (default 5, or the fallback small images allow)")
    parser.add_argument("--grid-frames", type=int, default=1,
                        help="frames per sequence in the qualitative grids (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _print_table(results: dict) -> None:
    rows = [r for r in results["results"] if r["stage"] == "all"]
    print(f"{'method':<12} {'delay':>5} {'ms':>7} {'PSNR':>7} {'MS-SSIM':>8} {'LPIPS':>7} "
          f"{'FPS':>8}")
    for r in rows:
        lp = "null" if r["lpips"] is None else f"{r['lpips']:.3f}"
        print(f"{r['method']:<12} {r['delay']:>5} {r['delay_ms']:>7.0f} {r['psnr']:>7.2f} "
              f"{r['ms_ssim']:>8.3f} {lp:>7} {r['fps']:>8.1f}")


def run(args: argparse.Namespace) -> int:
    """Runs the evaluation; writes --out (and --report)."""
    from jaxcomp import evaluation, fill
    from jaxcomp._io import repo_relative, write_json
    from jaxcomp.errors import JaxcompError

    if not args.data and not args.tune_cs:
        raise JaxcompError("eval offline: give --data SEQ... (and/or --tune-cs TRAIN...)")
    if args.data and not args.out:
        raise JaxcompError("eval offline: --out results.json is required with --data")
    zref, tuned = args.cs_zref, None
    if args.tune_cs:
        zref, table = evaluation.tune_cs(args.tune_cs, args.delays, stride=args.stride,
                                         mu=args.mu, eta=args.eta,
                                         progress=not args.no_progress)
        tuned = {"sequences": list(args.tune_cs), "grid": table, "best": zref}
        print("cs Z_ref grid (mean PSNR): "
              + ", ".join(f"{z:g} m: {p:.3f} dB" for z, p in table) + f"; best {zref:g} m")
        if not args.data:
            return 0
    depth_fill = None
    if args.sky or args.interior:
        base = fill.DepthFill()
        depth_fill = fill.DepthFill(sky=args.sky or base.sky,
                                    interior=args.interior or base.interior)
    config = evaluation.EvalConfig(
        delays=tuple(args.delays), methods=tuple(args.methods), depth=args.depth,
        poses=args.poses, mu=args.mu, eta=args.eta, stride=args.stride, seed=args.seed,
        cs_zref=zref, ground=args.ground, gamma=args.gamma, radius=args.radius,
        footprint=args.footprint, depth_fill=depth_fill, ms_ssim_scales=args.ms_ssim_scales,
        lpips_weights=args.lpips_weights, grid_frames=max(0, args.grid_frames),
    )  # fmt: skip
    out = evaluation.evaluate(args.data, config, progress=not args.no_progress,
                              argv=getattr(args, "_argv", None))
    if tuned is not None:
        out.results["config"]["cs_zref_tuning"] = tuned
        out.results["config"]["provenance"]["data"] += [repo_relative(p) for p in args.tune_cs]
    write_json(args.out, out.results)
    print(f"wrote {args.out}", file=sys.stderr)
    if args.report:
        files = evaluation.write_report(args.report, out)
        print(f"wrote {len(files)} report files to {args.report}", file=sys.stderr)
    _print_table(out.results)
    return 0

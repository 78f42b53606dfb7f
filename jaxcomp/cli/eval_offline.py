"""``jaxcomp eval offline``: the paper's offline evaluation of delay-compensation methods.

Example::

    jaxcomp eval offline --data data/synth-eval --delays 1 5 10 \\
        --methods last,cs,homography,ours,ours-telea --depth sensor --poses gt --stride 3 \\
        --out results.json --report report/

For every evaluated frame t (every ``--stride`` frames) and delay k, each method predicts
I_{t+k} from frame t alone, its pose, the commands and the timestamps. ``--poses gt`` renders
at the recorded pose of frame t + k; ``--poses kinematics`` rolls the skid-steer model forward
from the commands (``--mu``, ``--eta``, or per sequence from a ``--dynamics`` file of
``jaxcomp train dynamics``), or with the reference node's hand-tuned scheme (``--kinematics
decomp-node``, a baseline), its attitude held or extrapolated (``--attitude``), and with
``--odom-lead K`` from odometry K frames fresher than the image (delay k starts from the
recorded pose of frame t + min(K, k)). ``cs`` (crop-and-scale) always predicts its window from
the commands, whatever ``--poses`` says, since that is the method. ``ours`` fills the render's
holes with the learned network shipped in the package (``--inpaint CKPT`` for another,
``--inpaint none`` for push-pull); ``ours-pushpull``, ``ours-telea`` and ``ours-holes`` are the
same render with the other fillers, side by side. See
:mod:`jaxcomp.evaluation` for the results.json schema.

``--tune-cs TRAIN...`` first grid-searches crop-and-scale's reference depth Z_ref on training
sequences (keep them disjoint from ``--data``) and evaluates with the best value; without
``--data`` it only prints the search.

Every option's domain is the one declared on :class:`jaxcomp.evaluation.EvalConfig`, so a bad
value is a usage error (exit 2) while parsing. Outputs and inputs are checked next, then every
sequence (:func:`jaxcomp.evaluation.prepare`), all before the first frame is scored; results.json
and the report are written together at the end, or not at all.
"""

from __future__ import annotations

import argparse
import sys


def _methods(text: str) -> tuple[str, ...]:
    """``--methods a,b,c``, each checked against EvalConfig.methods' choices."""
    from jaxcomp.domains import domain_of
    from jaxcomp.evaluation import EvalConfig

    methods = tuple(m.strip() for m in text.split(",") if m.strip())
    why = domain_of(EvalConfig, "methods").problem(methods)
    if why:
        raise argparse.ArgumentTypeError(why)
    twice = sorted({m for m in methods if methods.count(m) > 1})
    if twice:
        raise argparse.ArgumentTypeError(f"lists {', '.join(twice)} more than once")
    return methods


_methods.__name__ = "methods"  # what argparse names in "invalid methods value"


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the ``eval offline`` arguments."""
    from jaxcomp.baselines import CS_ZREF_DEFAULT
    from jaxcomp.cli.options import add_progress
    from jaxcomp.domains import arg_type, domain_of
    from jaxcomp.evaluation import METHODS, EvalConfig
    from jaxcomp.graph import GraphSpec

    # The graph's options take their domains from GraphSpec, the evaluation's from EvalConfig.
    graph_fields = set(GraphSpec.__dataclass_fields__)
    owner = lambda name: GraphSpec if name in graph_fields else EvalConfig  # noqa: E731
    t = lambda name: arg_type(owner(name), name)  # noqa: E731
    choices = lambda name: domain_of(owner(name), name).choices  # noqa: E731
    parser.add_argument("--data", nargs="+", metavar="SEQ",
                        help="sequence directories (or folders of them)")
    parser.add_argument("--delays", nargs="+", type=t("delays"), default=[1, 5, 10],
                        metavar="K",
                        help="delays in frames at the sequence rate, integers >= 1 "
                        "(default 1 5 10)")
    parser.add_argument("--methods", type=_methods, default=("last", "cs", "homography", "ours"),
                        help=f"comma-separated, from {','.join(METHODS)} "
                        "(default last,cs,homography,ours)")
    parser.add_argument("--depth", default="sensor", metavar="sensor|CKPT",
                        help="'sensor' or a depth checkpoint / training workdir (default sensor)")
    parser.add_argument("--poses", choices=choices("poses"), default="gt",
                        help="target poses: recorded (gt, default) or rolled out from commands")
    parser.add_argument("--mu", type=t("mu"), default=None,
                        help="kinematic slip gain mu, > 0 (default 1)")
    parser.add_argument("--eta", type=t("eta"), default=None,
                        help="kinematic slip gain eta, > 0 (default 1)")
    parser.add_argument("--dynamics", metavar="FILE",
                        help="dynamics.json (or a `jaxcomp train dynamics` workdir): mu, eta "
                        "(and gamma) per sequence from its group; excludes --mu/--eta")
    parser.add_argument("--attitude", choices=choices("attitude"), default="hold",
                        metavar="|".join(choices("attitude")),
                        help="--poses kinematics: hold the last odometry's z, roll, pitch "
                        "(default), extrapolate their rates, a damped rate, take the "
                        "recorded ones (an oracle, to measure what attitude costs), or place "
                        "the robot on a ground memory of the frames up to t (ground: needs "
                        "the robot's wheelbase and track)")
    parser.add_argument("--attitude-tau", type=t("attitude_tau"), default=None, metavar="S",
                        help="time constant [s] of --attitude damped, > 0 (default: the "
                        "pipeline's)")
    parser.add_argument("--kinematics", choices=choices("kinematics"), default="skid-steer",
                        metavar="|".join(choices("kinematics")),
                        help="--poses kinematics: the planar rollout, the skid-steer model "
                        "with --mu/--eta or --dynamics (default skid-steer), or the reference "
                        "node's hand-tuned Euler scheme (decomp-node: v x 2.5, omega "
                        "sign-flipped times a gain ramping 0.1 to 0.5; reads no slip gains, "
                        "holds the attitude)")
    parser.add_argument("--wheelbase", type=t("wheelbase"), default=None, metavar="M",
                        help="--attitude ground: the robot's wheelbase [m] (default: "
                        "sequence.json's robot block); with --track")
    parser.add_argument("--track", type=t("track"), default=None, metavar="M",
                        help="--attitude ground: the robot's track [m]; with --wheelbase")
    parser.add_argument("--ground-fallback", choices=choices("ground_fallback"), default="hold",
                        metavar="|".join(choices("ground_fallback")),
                        help="--attitude ground: what it blends towards where the memory has "
                        "not seen the ground under the wheels (default hold)")
    parser.add_argument("--odom-lead", type=t("odom_lead"), default=0, metavar="K",
                        help="--poses kinematics: odometry K >= 0 frames fresher than the "
                        "image (default 0)")
    parser.add_argument("--stride", type=t("stride"), default=1, metavar="S",
                        help="evaluate every S-th frame (S >= 1, default 1)")
    parser.add_argument("--start", type=t("start"), default=0, metavar="T",
                        help="the first frame scored, >= 0 (default 0; earlier frames are "
                        "still received: --attitude ground's memory fuses them)")
    parser.add_argument("--seed", type=t("seed"), default=0, metavar="N",
                        help="picks the grid frames, >= 0 (default 0; every method is "
                        "deterministic)")
    parser.add_argument("--out", metavar="FILE.json", help="results.json to write")
    parser.add_argument("--report", metavar="DIR",
                        help="write table.md, psnr_vs_delay.png and grid_*.png here (a new "
                        "folder, or an earlier report's, which is replaced)")
    lp = parser.add_mutually_exclusive_group()
    lp.add_argument("--lpips-weights", metavar="FILE",
                    help="LPIPS weights from `jaxcomp convert lpips` (default: "
                    "$JAXCOMP_LPIPS, else ~/.cache/jaxcomp/lpips_alex.npz, if present; "
                    "else LPIPS is null)")
    lp.add_argument("--no-lpips", action="store_true", help="LPIPS null, even with weights")
    parser.add_argument("--cs-zref", type=t("cs_zref"), default=CS_ZREF_DEFAULT, metavar="M",
                        help=f"crop-and-scale reference depth [m], > 0 (default "
                        f"{CS_ZREF_DEFAULT}, tuned on synthetic training sequences)")
    parser.add_argument("--tune-cs", nargs="+", metavar="TRAIN",
                        help="grid-search the cs reference depth on these training sequences")
    parser.add_argument("--ground", choices=choices("ground"), default="base",
                        help="homography plane: the robot base's z=0 (default) or the world's")
    parser.add_argument("--inpaint", metavar="none|shipped|CKPT", default=None,
                        help="hole filler of ours: none for push-pull (the default), shipped "
                        "for the package's network, or an inpaint checkpoint (jaxcomp train "
                        "inpaint)")
    parser.add_argument("--gamma", type=t("gamma"), default=None,
                        help="blending temperature of ours, > 0 (default: the inpainter's, "
                        "else the --dynamics file's, else the pipeline's)")
    parser.add_argument("--radius", choices=choices("radius"), default="pixel",
                        help="sphere radius rule of ours (default pixel)")
    parser.add_argument("--footprint", type=t("footprint"), default=None,
                        help="s of the pixel radius rule, > 0 (default: the pipeline's)")
    parser.add_argument("--sky", choices=("far", "drop"), default=None,
                        help="depth fill of unknown sky regions (default: the pipeline's)")
    parser.add_argument("--interior", choices=("neighbors", "near", "far", "drop"),
                        default=None, help="depth fill of other unknown depth")
    parser.add_argument("--ms-ssim-scales", type=t("ms_ssim_scales"), default=None,
                        help="MS-SSIM scales, 1..5 (default 5, or the fallback small images "
                        "allow)")
    parser.add_argument("--grid-frames", type=t("grid_frames"), default=1,
                        help="frames per sequence in the qualitative grids, >= 0 (default 1)")
    add_progress(parser)


def _print_table(results: dict) -> None:
    rows = [r for r in results["results"] if r["stage"] == "all"]
    print(f"{'method':<12} {'delay':>5} {'ms':>7} {'PSNR':>7} {'MS-SSIM':>8} {'LPIPS':>7} "
          f"{'FPS':>8}")
    for r in rows:
        lp = "null" if r["lpips"] is None else f"{r['lpips']:.3f}"
        print(f"{r['method']:<12} {r['delay']:>5} {r['delay_ms']:>7.0f} {r['psnr']:>7.2f} "
              f"{r['ms_ssim']:>8.3f} {lp:>7} {r['fps']:>8.1f}")


def _check_paths(args: argparse.Namespace) -> str | None:
    """Refuses the outputs and missing inputs before anything is loaded.

    Returns:
      The LPIPS weights file to use: --lpips-weights, else the default file where it exists
      (None: LPIPS is null).
    """
    from pathlib import Path

    from jaxcomp._io import check_output
    from jaxcomp.data import resolve_sequences
    from jaxcomp.errors import CheckpointError, UsageError
    from jaxcomp.evaluation import check_report_dir
    from jaxcomp.models.lpips import default_weights_path

    if not args.data and not args.tune_cs:
        raise UsageError("give --data SEQ... (and/or --tune-cs TRAIN...)")
    if args.data and not args.out:
        raise UsageError("--out results.json is required with --data")
    if not args.data and (args.out or args.report):
        raise UsageError("--out and --report need --data (--tune-cs alone prints its search)")
    if args.dynamics is not None and (args.mu is not None or args.eta is not None):
        raise UsageError("--dynamics excludes --mu and --eta (the file gives them per "
                         "sequence)")
    rollout_only = [o for o, given in (("--attitude", args.attitude != "hold"),
                                       ("--attitude-tau", args.attitude_tau is not None),
                                       ("--kinematics", args.kinematics != "skid-steer"),
                                       ("--odom-lead", args.odom_lead != 0)) if given]
    if rollout_only and args.poses != "kinematics":
        verb = "needs" if len(rollout_only) == 1 else "need"
        raise UsageError(f"{', '.join(rollout_only)} {verb} --poses kinematics (the recorded "
                         "poses are not rolled out)")
    if args.attitude_tau is not None and args.attitude != "damped" and not (
            args.attitude == "ground" and args.ground_fallback == "damped"):
        raise UsageError("--attitude-tau is the time constant of --attitude damped")
    if args.kinematics == "decomp-node" and args.attitude != "hold":
        raise UsageError(f"--kinematics decomp-node holds z, roll and pitch (the reference "
                         f"node's rollout); --attitude {args.attitude} needs --kinematics "
                         "skid-steer")
    ground_only = [o for o, given in (("--wheelbase", args.wheelbase is not None),
                                      ("--track", args.track is not None),
                                      ("--ground-fallback", args.ground_fallback != "hold"))
                   if given]
    if ground_only and args.attitude != "ground":
        raise UsageError(f"{', '.join(ground_only)}: the robot's placement on the ground, "
                         "for --attitude ground")
    if (args.wheelbase is None) != (args.track is None):
        raise UsageError("give --wheelbase and --track together")
    if args.data:
        out = check_output(args.out, kind="file", suffixes=(".json",), what="--out")
        if args.report:
            report = Path(args.report)
            if report.absolute() == out.absolute():
                raise UsageError("--out and --report name the same path")
            inside = out.absolute().parent == report.absolute()
            check_report_dir(report, keep=(out.name,) if inside else ())
            check_output(report / "table.md", kind="file", what="--report")
        resolve_sequences(args.data)
    if args.tune_cs:
        resolve_sequences(args.tune_cs)
    if args.depth != "sensor" and not Path(args.depth).exists():
        raise CheckpointError(f"{args.depth}: --depth checkpoint not found (or give 'sensor')")
    if args.no_lpips:
        return None
    if args.lpips_weights is not None:
        if not Path(args.lpips_weights).is_file():
            raise CheckpointError(f"{args.lpips_weights}: --lpips-weights file not found")
        return args.lpips_weights
    default = default_weights_path()
    return str(default) if default.is_file() else None


def _finalise(out_path, report, out) -> list:
    """Writes results.json and the report all-or-nothing (see :func:`run`).

    Returns:
      The report's files ([] without --report).
    """
    import os
    import tempfile
    from pathlib import Path

    from jaxcomp import evaluation, interrupts
    from jaxcomp._io import atomic_write_bytes, json_text, partial_prefix

    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=partial_prefix(out_path), dir=out_path.parent)
    os.close(fd)
    try:
        atomic_write_bytes(tmp, json_text(out.results).encode())
        with interrupts.deferred(final=True):  # the report and --out, both or neither
            interrupts.point("finalise")
            files = evaluation.write_report(report, out) if report else []
            os.replace(tmp, out_path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return files


def run(args: argparse.Namespace) -> int:
    """Runs the evaluation; writes --out (and --report) together at the end."""
    import dataclasses

    from jaxcomp import evaluation, fill
    from jaxcomp._io import repo_relative
    from jaxcomp.graph import GraphSpec

    lpips_weights = _check_paths(args)
    depth_fill = None
    if args.sky or args.interior:
        base = fill.DepthFill()
        depth_fill = fill.DepthFill(sky=args.sky or base.sky,
                                    interior=args.interior or base.interior)
    graph = GraphSpec(
        depth=args.depth, mu=1.0 if args.mu is None else args.mu,
        eta=1.0 if args.eta is None else args.eta, dynamics=args.dynamics,
        attitude=args.attitude, attitude_tau=args.attitude_tau, kinematics=args.kinematics,
        gamma=args.gamma,
        wheelbase=args.wheelbase, track=args.track, ground_fallback=args.ground_fallback,
        inpaint=args.inpaint, radius=args.radius, footprint=args.footprint,
        depth_fill=depth_fill)  # fmt: skip
    config = evaluation.EvalConfig(
        delays=tuple(args.delays), methods=tuple(args.methods), poses=args.poses,
        odom_lead=args.odom_lead, stride=args.stride, start=args.start, seed=args.seed,
        cs_zref=args.cs_zref,
        ground=args.ground, ms_ssim_scales=args.ms_ssim_scales, lpips_weights=lpips_weights,
        no_lpips=args.no_lpips, grid_frames=args.grid_frames, graph=graph,
    )  # fmt: skip
    # Every evaluation sequence, the LPIPS weights and the depth network before any work
    # (the cs search included).
    plan = evaluation.prepare(args.data, config) if args.data else None
    tuned = None
    if args.tune_cs:
        mu, eta = config.graph.mu, config.graph.eta
        if args.dynamics is not None:
            from jaxcomp.data.gains import load_dynamics

            # The training sequences are not grouped: the file's pooled fit.
            dyn = plan.dynamics if plan is not None else load_dynamics(args.dynamics)
            mu, eta = dyn.groups["default"].mu, dyn.groups["default"].eta
        zref, table = evaluation.tune_cs(args.tune_cs, args.delays, stride=args.stride,
                                         mu=mu, eta=eta, progress=not args.no_progress)
        tuned = {"sequences": list(args.tune_cs), "grid": table, "best": zref}
        print("cs Z_ref grid (mean PSNR): "
              + ", ".join(f"{z:g} m: {p:.3f} dB" for z, p in table) + f"; best {zref:g} m")
        if plan is None:
            return 0
        plan = dataclasses.replace(plan, config=dataclasses.replace(config, cs_zref=zref))
    out = evaluation.run(plan, progress=not args.no_progress, argv=getattr(args, "_argv", None))
    if tuned is not None:
        out.results["config"]["cs_zref_tuning"] = tuned
        out.results["config"]["provenance"]["data"] += [repo_relative(p) for p in args.tune_cs]
    # All or nothing: results.json is written under a hidden name first, the report is staged
    # and moved into place, then results.json is renamed to --out; a failure (a full disk, a
    # Ctrl-C) before the rename leaves no new --out, and the hidden file is removed.
    files = _finalise(args.out, args.report, out)
    print(f"wrote {args.out}", file=sys.stderr)
    if args.report:
        print(f"wrote {len(files)} report files to {args.report}", file=sys.stderr)
    _print_table(out.results)
    return 0

"""Table II on the synthetic world: trains the learned hole filler, then compares it with
Telea and push-pull on held-out drives (issue 13).

1. Renders the training drives (``jaxcomp synth``'s generator): seeds ``0 .. --train-seeds - 1``
   of each stage (early, middle, late), odd seeds ``--turning``, 48 frames at 16 Hz, at
   ``--size`` (320x180); never the evaluation seeds.
2. Trains the ``--config`` (``small``) model on them with ``jaxcomp train inpaint``'s library
   call (:func:`jaxcomp.tasks.inpaint.train_inpaint`): pairs at delays ``--train-delays``
   (1 3 5 7), ``--steps`` steps of batch 16 (the default is sized for about an hour on this
   project's 2-core CPU, ~1 s a step; short runs for the comparisons take ``--loss``,
   ``--loss-region``, ``--refine-band``, ``--init`` with ``--freeze-encoder``,
   ``--learn-gamma``). The workdir, ``WORK/runs/<name>`` (the name spells the settings), is
   resumed when it exists.
3. Runs Table II (:func:`jaxcomp.evaluation.inpaint.inpaint_table`, as ``jaxcomp eval
   inpaint``) on seeds 100-105 of each stage (odd seeds turning) at t+5 and t+10 with the
   recorded poses, for Telea, push-pull, the trained model and any ``--ckpt`` given beside it.
4. With ``--real DIR``, the same table on real sequences (recorded poses, sensor depth, at
   their native size, delays ``--real-delays``): the check that the fillers do no harm on
   images none was trained on (issue 23). Never train on them.

For a filler that generalises (issue 23): ``--refine`` trains the network that refines
push-pull's fill with a confidence blend; ``--augment`` randomises each pair's appearance in
the step; ``--rooms N`` adds N procedural room drives (:mod:`jaxcomp.data.procedural`: boxes
and spheres of random textures seen by a hand-held camera, not crop rows) to the training set.

::

    python eval/inpaint_table.py --out eval/results/inpaint_table.json          # ~1 h
    python eval/inpaint_table.py --steps 600 --loss ms-ssim --out /tmp/ms.json   # a comparison
    python eval/inpaint_table.py --steps 5 --size 64x36 --train-seeds 1 --eval-seeds 100 \\
        --work /tmp/inp --out /tmp/inp.json                                      # a smoke run
    python eval/inpaint_table.py --markdown eval/results/inpaint_table.json      # the docs' table

Drives go under ``--work`` (default ``data/inpaint``; reused when their settings match).
The JSON holds the settings, the training summary (steps, seconds, final loss, gamma, the
curve's path), Table II's results object and the provenance.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from jaxcomp._io import provenance, repo_relative, write_json
from jaxcomp.cli.options import parse_size
from jaxcomp.evaluation.report import add_output_arguments, script_main

STAGES = ("early", "middle", "late")
EVAL_SEEDS = tuple(range(100, 106))
FRAMES = 48
RATE_HZ = 16.0
ROOM_FRAMES = 32
DEFAULT_STEPS = 3000  # ~1 s a step of batch 16 at 320x180 on the 2-core CPU: about an hour


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--work", type=Path, default=Path("data/inpaint"),
                   help="where the drives (train/, eval/) and the training runs (runs/) go")
    p.add_argument("--size", type=parse_size, default=(320, 180), help="WxH (default 320x180)")
    p.add_argument("--stages", nargs="+", choices=STAGES, default=list(STAGES))
    p.add_argument("--train-seeds", type=int, default=6,
                   help="training seeds 0..N-1 per stage, odd ones turning (default 6)")
    p.add_argument("--eval-seeds", type=int, nargs="+", default=list(EVAL_SEEDS),
                   help="held-out seeds per stage, odd ones turning (default 100..105)")
    p.add_argument("--frames", type=int, default=FRAMES, help="frames per drive (default 48)")
    p.add_argument("--config", default="small", choices=("small", "resnet18", "tiny"))
    p.add_argument("--loss", default="l1", choices=("l1", "ms-ssim", "l1+ms-ssim"))
    p.add_argument("--loss-region", default="whole", choices=("whole", "holes"))
    p.add_argument("--refine-band", type=int, default=0, metavar="PX")
    p.add_argument("--gamma", type=float, default=None,
                   help="render gamma of the training pairs (default: the graph's)")
    p.add_argument("--learn-gamma", action="store_true")
    p.add_argument("--init", default=None, metavar="CKPT",
                   help="inpaint checkpoint to start from (jaxcomp convert resnet18)")
    p.add_argument("--freeze-encoder", action="store_true", help="needs --init")
    p.add_argument("--bf16", action="store_true")
    p.add_argument("--refine", action="store_true",
                   help="the network refines push-pull's fill with a confidence blend")
    p.add_argument("--augment", action="store_true",
                   help="randomise each training pair's appearance (colour, blur, noise)")
    p.add_argument("--rooms", type=int, default=0, metavar="N",
                   help="add N procedural room drives (seeds 0..N-1) to the training set")
    p.add_argument("--real", type=Path, nargs="*", default=[], metavar="DIR",
                   help="real sequences (recorded poses, depth) scored beside Table II")
    p.add_argument("--real-delays", type=int, nargs="+", default=[1, 3, 5])
    p.add_argument("--steps", type=int, default=DEFAULT_STEPS,
                   help=f"training steps (default {DEFAULT_STEPS}, about an hour)")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--train-delays", type=int, nargs="+", default=[1, 3, 5, 7])
    p.add_argument("--ckpt-every", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--name", default=None,
                   help="training run name (default: spelled from the settings)")
    p.add_argument("--ckpt", nargs="*", default=[], metavar="WORKDIR",
                   help="other inpaint checkpoints evaluated beside the trained one")
    p.add_argument("--delays", type=int, nargs="+", default=[5, 10])
    p.add_argument("--stride", type=int, default=1, help="every S-th evaluated frame")
    add_output_arguments(p, "eval/results/inpaint_table.json")
    return p


def _drive(path: Path, stage: str, seed: int, size: tuple[int, int], frames: int,
           progress: bool) -> Path:
    """Renders one drive, or reuses the one at ``path`` if it was made with these settings."""
    from jaxcomp.data.synth import SynthConfig, generate_sequence, generated_with

    w, h = size
    cfg = SynthConfig(stage=stage, width=w, height=h, n_frames=frames, rate_hz=RATE_HZ,
                      seed=seed, turning=seed % 2 == 1)
    if generated_with(path, cfg):
        return path
    return generate_sequence(cfg, path, progress=progress, overwrite=True)


def _room(path: Path, seed: int, size: tuple[int, int], frames: int, progress: bool) -> Path:
    """Renders one procedural room drive, or reuses the one at ``path`` made with these
    settings."""
    from jaxcomp.data.procedural import RoomConfig, generate_room
    from jaxcomp.data.synth import generated_with

    w, h = size
    cfg = RoomConfig(width=w, height=h, n_frames=frames, rate_hz=RATE_HZ, seed=seed)
    if generated_with(path, cfg):
        return path
    return generate_room(cfg, path, progress=progress, overwrite=True)


def run_name(args: argparse.Namespace) -> str:
    """The training run's directory name: every setting that changes the model."""
    w, h = args.size
    parts = [args.config, args.loss, args.loss_region, f"{w}x{h}"]
    if args.refine_band:
        parts.append(f"band{args.refine_band}")
    if args.gamma is not None:
        parts.append(f"g{args.gamma:g}")
    if args.learn_gamma:
        parts.append("joint")
    if args.init:
        parts.append("init-" + Path(args.init).name)
    if args.freeze_encoder:
        parts.append("frozen")
    if args.bf16:
        parts.append("bf16")
    if args.refine:
        parts.append("refine")
    if args.augment:
        parts.append("aug")
    if args.rooms:
        parts.append(f"rooms{args.rooms}")
    return "-".join(parts)


def run(args: argparse.Namespace, argv: list[str]) -> dict:
    """Renders, trains, evaluates, prints Table II and writes the JSON; returns it.

    Args:
      args: the parsed arguments.
      argv: the command line (recorded in the JSON's provenance).
    """
    from jaxcomp._io import check_output
    from jaxcomp.evaluation.inpaint import InpaintEvalConfig, format_inpaint_table, inpaint_table
    from jaxcomp.tasks.inpaint import InpaintTrainConfig, train_inpaint

    check_output(args.out, kind="file", suffixes=(".json",), what="--out")
    progress = not args.no_progress
    prov = provenance(argv)  # at the start: the code that runs
    # Every setting checked before anything is rendered.
    name = args.name or run_name(args)
    workdir = args.work / "runs" / name
    train_cfg = InpaintTrainConfig(
        data=(str(args.work / "train"),), delays=tuple(args.train_delays), config=args.config,
        loss=args.loss, loss_region=args.loss_region, gamma=args.gamma,
        learn_gamma=args.learn_gamma, init=args.init, freeze_encoder=args.freeze_encoder,
        refine_band=args.refine_band, bf16=args.bf16, refine=args.refine, augment=args.augment,
        steps=args.steps, batch=args.batch,
        ckpt_every=args.ckpt_every, seed=args.seed)
    eval_cfg = InpaintEvalConfig(delays=tuple(args.delays), stride=args.stride)
    if args.train_seeds < 1 or any(s < args.train_seeds for s in args.eval_seeds):
        raise SystemExit(f"inpaint_table.py: the evaluation seeds {args.eval_seeds} must lie "
                         f"above the training seeds 0..{args.train_seeds - 1}")

    t0 = time.perf_counter()
    train = [_drive(args.work / "train" / f"{st}-s{s}", st, s, args.size, args.frames,
                    progress) for st in args.stages for s in range(args.train_seeds)]
    train += [_room(args.work / "train-rooms" / f"room-s{s}", s, args.size, ROOM_FRAMES,
                    progress) for s in range(args.rooms)]
    held = [_drive(args.work / "eval" / f"{st}-s{s}", st, s, args.size, args.frames, progress)
            for st in args.stages for s in args.eval_seeds]
    t_synth = time.perf_counter() - t0

    t1 = time.perf_counter()
    # The drives of this run only (the folder may hold other stages' or seeds').
    train_cfg = dataclasses.replace(train_cfg, data=tuple(map(str, train)))
    state, _ = train_inpaint(train_cfg, workdir, progress=progress)
    t_train = time.perf_counter() - t1
    rows = [json.loads(x) for x in (workdir / "metrics.jsonl").read_text().splitlines()
            if x.strip()]
    pipe = json.loads((workdir / "config.json").read_text())["pipeline"]

    t2 = time.perf_counter()
    table = inpaint_table(held, [workdir, *args.ckpt], eval_cfg, progress=progress, argv=argv)
    print(format_inpaint_table([r for r in table["results"] if r["sequence"] == "*"]))
    real = None
    if args.real:
        from jaxcomp.data import load_sequence

        size = {(s.meta.width, s.meta.height) for s in map(load_sequence, args.real)}
        if len(size) != 1:
            raise SystemExit("inpaint_table.py: the --real sequences differ in size")
        real = inpaint_table(args.real, [workdir, *args.ckpt], InpaintEvalConfig(
            delays=tuple(args.real_delays), stride=1, size=size.pop()), progress=progress,
            argv=argv)
        print("real sequences:")
        print(format_inpaint_table([r for r in real["results"] if r["sequence"] == "*"]))
    t_eval = time.perf_counter() - t2

    out = {
        "script": "eval/inpaint_table.py",
        "spec": {"stages": list(args.stages), "size": list(args.size), "frames": args.frames,
                 "rate_hz": RATE_HZ, "train_seeds": list(range(args.train_seeds)),
                 "eval_seeds": list(args.eval_seeds), "turning": "odd seeds",
                 "depth": "sensor (the drives' exact depth)", "poses": "recorded (PoseTarget)"},
        "train": {"workdir": repo_relative(workdir), "method": table["config"]["methods"][2]
                  ["method"], "settings": {**dataclasses.asdict(train_cfg),
                                           "data": [repo_relative(p) for p in train]},
                  "steps": int(state.step), "final_loss": rows[-1]["loss"] if rows else None,
                  "steps_per_s": rows[-1].get("steps_per_s") if rows else None,
                  "gamma": pipe["gamma"], "learn_gamma": pipe["learn_gamma"],
                  "curve": repo_relative(workdir / "curve.png")},
        "table": table,
        "real": real,
        "seconds": {"synth": t_synth, "train": t_train, "eval": t_eval,
                    "total": time.perf_counter() - t0},
        "provenance": {**prov, "data": [repo_relative(p) for p in (*train, *held, *args.real)]},
    }
    write_json(args.out, out)
    print(f"wrote {args.out}")
    return out


def markdown_table(result: dict) -> str:
    """The docs' Table II: per method, the all-stage means at each delay of the full-image
    PSNR, MS-SSIM and hole-only PSNR, and the fill's FPS; the best of each column bold."""
    table = result.get("table", result)
    rows = [r for r in table["results"] if r["stage"] == "all"]
    delays = sorted({r["delay"] for r in rows})
    methods = list(dict.fromkeys(r["method"] for r in rows))
    by = {(r["method"], r["delay"]): r for r in rows}
    cols = [(k, m) for k in delays for m in ("psnr", "ms_ssim", "psnr_holes")]
    label = {"psnr": "PSNR", "ms_ssim": "MS-SSIM", "psnr_holes": "hole PSNR"}
    best = {c: max((by[(m, c[0])][c[1]] for m in methods
                    if (m, c[0]) in by and by[(m, c[0])][c[1]] is not None), default=None)
            for c in cols}

    def cell(m, c):
        v = by.get((m, c[0]), {}).get(c[1])
        if v is None:
            return "–"
        text = f"{v:.4f}" if c[1] == "ms_ssim" else f"{v:.2f}"
        return f"**{text}**" if v == best[c] else text

    w, h = table["config"]["size"]
    # A refine network's mean confidence in the holes: how much of its own image it uses.
    blends = any(r.get("blend") is not None for r in rows)
    head = ["filler"] + [f"{label[c]} t+{k}" for k, c in cols] + [f"FPS ({w}x{h})"]
    head += ["blend in holes " + " / ".join(f"t+{k}" for k in delays)] if blends else []
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for m in methods:
        fps = by[(m, delays[0])]["fps"]
        extra = []
        if blends:
            b = [by.get((m, k), {}).get("blend") for k in delays]
            extra = ["–" if all(v is None for v in b)
                     else " / ".join("–" if v is None else f"{v:.2f}" for v in b)]
        lines.append("| " + " | ".join([m, *(cell(m, c) for c in cols),
                                        "–" if fps is None else f"{fps:.0f}", *extra]) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    return script_main(argv, __file__, build_parser, run, markdown_table)


if __name__ == "__main__":
    sys.exit(main())

"""Does metric depth finetuning learn? A tiny random-init Depth Anything on the synthetic world.

Measures that ``jaxcomp train depth`` actually fits depth, end to end through the library:

1. synthetic drives (:mod:`jaxcomp.data.synth`): training sequences ``--stages`` x
   ``--train-seeds`` (48 frames each by default) and held-out ones ``--stages`` x
   ``--test-seeds`` (24 frames), all at ``--size``;
2. a tiny random-init Depth Anything checkpoint (``init_depth_params`` + ``save_checkpoint``;
   width ``--embed-dim``, ``--blocks`` ViT blocks, network short side ``--input-size``, metric
   head); the other widths follow from the width (mlp 4x, DPT features 1/2, reassemble
   channels 1/4, 1/2, 1, 1, head hidden 1/4; ``--heads`` heads; intermediate layers evenly
   spaced over the blocks; position grid = input size / 14);
3. training through the command line's own code, ``jaxcomp.cli.main(["train", "depth", ...])``
   (SiLog loss over valid pixels in [0.2, 20] m, AdamW, poly decay; ``--steps``, ``--batch``,
   ``--lr``, ``--head-lr-mult``), into a fresh workdir;
4. evaluation of the held-out sequences with ``jaxcomp.cli.main(["eval", "depth", ...])`` for
   the model at step 0 (the init checkpoint) and after training (the workdir's latest step),
   and, with the same frames, the same per-pixel metrics and the same aggregation
   (``jaxcomp.evaluation.constant_depth_rows``: AbsRel and delta1 over each frame's valid
   ground truth, per-sequence frame means, stage means, "all" = mean of the stages), for a
   constant predictor:
   the median training depth over all valid training pixels (finite, > 0, inside the
   sequence's depth_range and the loss range).

Learning shows as the trained row beating both baselines: the untrained network (its random
head's metric output is far off) and a depth-blind guess of the right scale (the constant).
The table shows the "all" row and per-stage AbsRel / delta1; the JSON
(``--out``, written atomically) holds the three summary rows, every eval row, the median depth,
the final training loss, timings, the settings and the provenance (commit, dirty flag, command
line).

    python eval/depth_learns.py                     # ~9 min on 2 CPU cores
    python eval/depth_learns.py --steps 100 --workdir /tmp/dl    # a quick look, data kept
    python eval/depth_learns.py --markdown eval/results/depth_learns.json   # the docs' table

With no arguments it writes eval/results/depth_learns.json, the file the docs' table is from.

The workdir (default: a temporary directory, removed afterwards unless ``--keep``; a given
``--workdir`` is kept) holds
``data/train``, ``data/test``, ``init`` and the training workdir ``train`` (always started
afresh). ``--reuse-data`` keeps sequences already there whose recorded synth config matches.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from jaxcomp._io import git_state, provenance, write_json
from jaxcomp.cli.options import parse_ints, parse_size
from jaxcomp.evaluation.report import add_output_arguments, script_main

STAGES = ("early", "middle", "late")
MIN_DEPTH, MAX_DEPTH = 0.2, 20.0  # the loss range (jaxcomp train depth's defaults), passed on
PREDICTORS = ("step0", "trained", "constant")


def log(msg: str) -> None:
    print(f"[depth_learns] {msg}", file=sys.stderr, flush=True)


def model_config(embed_dim: int, blocks: int, heads: int, input_size: int):
    """The tiny DepthConfig (metric head, float32) of the given width, depth and input size."""
    from jaxcomp.models.depth import DepthConfig

    if embed_dim % heads or embed_dim % 4:
        raise SystemExit(f"--embed-dim {embed_dim} must divide by 4 and by --heads {heads}")
    if input_size % 14 or input_size < 14:
        raise SystemExit(f"--input-size {input_size} must be a positive multiple of 14")
    layers = tuple(int(round(x)) for x in np.linspace(0, blocks - 1, 4))
    e = embed_dim
    return DepthConfig(embed_dim=e, depth=blocks, num_heads=heads, mlp_dim=4 * e,
                       pos_grid=input_size // 14, intermediate_layers=layers, features=e // 2,
                       out_channels=(e // 4, e // 2, e, e), head_hidden=max(e // 4, 1),
                       input_size=input_size, interpolate_offset=0.0, head="metric",
                       max_depth=MAX_DEPTH, dtype="float32")  # fmt: skip


def _synth_json(cfg) -> dict:
    """The SynthConfig as generate_sequence records it in sequence.json's source.config."""
    return json.loads(json.dumps(asdict(cfg)))


def make_sequences(root: Path, stages, seeds, n_frames: int, size, reuse: bool,
                   progress: bool) -> list[Path]:  # fmt: skip
    """Generates (or, with ``reuse``, keeps matching) synthetic sequences root/<stage>-<seed>."""
    from jaxcomp.data.synth import SynthConfig, generate_sequence

    width, height = size
    out = []
    for stage in stages:
        for seed in seeds:
            cfg = SynthConfig(stage=stage, width=width, height=height, n_frames=n_frames,
                              seed=seed)  # fmt: skip
            path = root / f"{stage}-{seed}"
            meta = path / "sequence.json"
            if reuse and meta.is_file():
                try:
                    src = json.loads(meta.read_text()).get("source") or {}
                except (OSError, json.JSONDecodeError):
                    src = {}
                if src.get("config") == _synth_json(cfg):
                    log(f"reusing {path}")
                    out.append(path)
                    continue
            t0 = time.perf_counter()
            generate_sequence(cfg, path, progress=progress, overwrite=True)
            log(f"wrote {path} ({n_frames} frames, {time.perf_counter() - t0:.1f} s)")
            out.append(path)
    return out


def median_train_depth(paths) -> tuple[float, int]:
    """Median depth over the valid pixels of every training frame, and how many there were.

    Valid: finite, > 0, inside the sequence's depth_range and inside the loss range.
    """
    from jaxcomp.data.sequence import load_sequence

    vals = []
    for p in paths:
        s = load_sequence(p)
        lo = max(s.meta.depth_range[0], MIN_DEPTH)
        hi = min(s.meta.depth_range[1], MAX_DEPTH)
        for i in range(len(s)):
            d = np.asarray(s.depth(i), np.float64)
            vals.append(d[np.isfinite(d) & (d > 0) & (d >= lo) & (d <= hi)])
    v = np.concatenate(vals)
    if not v.size:
        raise SystemExit("no valid training depth pixels")
    return float(np.median(v)), int(v.size)


def constant_rows(paths, value: float, delay: int, stride: int) -> list[dict]:
    """``jaxcomp eval depth``'s rows (frames, metrics, aggregation) for a constant prediction."""
    from jaxcomp.evaluation import aggregate_depth, constant_depth_rows

    return aggregate_depth(constant_depth_rows(paths, value, delay, stride))


def run_cli(argv: list[str]) -> None:
    """``jaxcomp <argv>`` in this process; a non-zero exit status stops the measurement."""
    from jaxcomp.cli import main as jaxcomp_main

    log("jaxcomp " + " ".join(argv))
    rc = jaxcomp_main(argv)
    if rc != 0:
        raise SystemExit(f"jaxcomp {argv[0]} {argv[1]} failed with exit status {rc}")


def eval_rows(paths, ckpt: Path, out_json: Path, delay: int, stride: int,
              progress: bool) -> list[dict]:  # fmt: skip
    """``jaxcomp eval depth`` of ``ckpt`` on the sequences; its result rows."""
    argv = ["eval", "depth", "--data", *map(str, paths), "--ckpt", str(ckpt),
            "--out", str(out_json), "--delays", str(delay), "--stride", str(stride)]  # fmt: skip
    run_cli(argv + ([] if progress else ["--no-progress"]))
    return json.loads(out_json.read_text())["results"]


def summary_row(name: str, rows: list[dict]) -> dict:
    """The "all" row of an eval result plus its per-stage AbsRel / delta1."""
    all_row = next(r for r in rows if r["sequence"] == "*" and r["stage"] == "all")
    stages = {r["stage"]: {"absrel": r["absrel"], "delta1": r["delta1"], "n": r["n"]}
              for r in rows if r["sequence"] == "*" and r["stage"] != "all"}  # fmt: skip
    return {"predictor": name, "absrel": all_row["absrel"], "delta1": all_row["delta1"],
            "psnr_t5": all_row["psnr_t5"], "n": all_row["n"], "stages": stages}  # fmt: skip


def format_table(summary: list[dict], delay: int) -> str:
    fmt = lambda v, f: "-" if v is None else f.format(v)
    stages = list(dict.fromkeys(s for r in summary for s in r["stages"]))
    head = f"{'predictor':<10} {'AbsRel':>7} {'d1':>6} {'PSNR_t+' + str(delay):>9}"
    head += "".join(f" | {s + ' AbsRel':>13} {'d1':>6}" for s in stages)
    lines = [head, "-" * len(head)]
    for r in summary:
        line = (f"{r['predictor']:<10} {fmt(r['absrel'], '{:.3f}'):>7} "
                f"{fmt(r['delta1'], '{:.3f}'):>6} {fmt(r['psnr_t5'], '{:.2f}'):>9}")  # fmt: skip
        for s in stages:
            st = r["stages"].get(s, {})
            line += (f" | {fmt(st.get('absrel'), '{:.3f}'):>13} "
                     f"{fmt(st.get('delta1'), '{:.3f}'):>6}")  # fmt: skip
        lines.append(line)
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--stages", default=",".join(STAGES))
    p.add_argument("--train-seeds", default="10,11", help="training drive seeds per stage")
    p.add_argument("--test-seeds", default="20", help="held-out drive seeds per stage")
    p.add_argument("--size", default="160x96", help="WxH of the sequences")
    p.add_argument("--train-frames", type=int, default=48, help="frames per training sequence")
    p.add_argument("--test-frames", type=int, default=24, help="frames per held-out sequence")
    p.add_argument("--embed-dim", type=int, default=64, help="ViT width")
    p.add_argument("--blocks", type=int, default=4, help="ViT blocks")
    p.add_argument("--heads", type=int, default=2, help="attention heads")
    p.add_argument("--input-size", type=int, default=98, help="network short side (x 14)")
    p.add_argument("--init-seed", type=int, default=0, help="seed of the random init")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=3e-4, help="encoder learning rate")
    p.add_argument("--head-lr-mult", type=float, default=1.0)
    p.add_argument("--seed", type=int, default=0, help="training batch seed")
    p.add_argument("--delay", type=int, default=5, help="eval depth --delays K (PSNR t+k)")
    p.add_argument("--stride", type=int, default=1, help="eval depth --stride")
    p.add_argument("--workdir", help="working directory (default: a temporary one)")
    p.add_argument("--keep", action="store_true", help="keep the default temporary workdir")
    p.add_argument("--reuse-data", action="store_true",
                   help="keep workdir sequences whose synth config matches")  # fmt: skip
    add_output_arguments(p, "eval/results/depth_learns.json")
    return p


def run(args: argparse.Namespace, argv: list[str]) -> dict:
    """Runs the measurement, prints the table and writes the JSON; returns the JSON object.

    Args:
      args: the parsed arguments.
      argv: the command line (recorded in the JSON's provenance).
    """
    import jax

    from jaxcomp.checkpoint import latest_step, save_checkpoint
    from jaxcomp.models.depth import init_depth_params

    t_start = time.perf_counter()
    prov = provenance(argv)  # at the start: the code that runs (imports are lazy)
    progress = not args.no_progress
    stages = tuple(s for s in args.stages.split(",") if s)
    size = parse_size(args.size)
    config = model_config(args.embed_dim, args.blocks, args.heads, args.input_size)
    if args.steps < 1:
        raise SystemExit(f"--steps {args.steps}: train at least one step")
    if args.test_frames <= args.delay:
        raise SystemExit(f"--test-frames {args.test_frames} must exceed --delay {args.delay}")
    temp = args.workdir is None
    work = Path(tempfile.mkdtemp(prefix="depth_learns.") if temp else args.workdir).absolute()
    work.mkdir(parents=True, exist_ok=True)
    log(f"workdir {work}")
    timings = {}
    try:
        t0 = time.perf_counter()
        data = work / "data"
        reuse = args.reuse_data
        train_paths = make_sequences(data / "train", stages, parse_ints(args.train_seeds),
                                     args.train_frames, size, reuse, progress)  # fmt: skip
        test_paths = make_sequences(data / "test", stages, parse_ints(args.test_seeds),
                                    args.test_frames, size, reuse, progress)  # fmt: skip
        # Name order, as `jaxcomp train depth --data data/train` would list them (the sampler's
        # frame order, hence the batches, depends on it).
        train_paths, test_paths = sorted(train_paths), sorted(test_paths)
        timings["data"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        init = work / "init"
        save_checkpoint(init, init_depth_params(config, args.init_seed),
                        {"kind": "depth", "model": config.to_dict(),
                         "source": {"note": "random init (eval/depth_learns.py)",
                                    "seed": args.init_seed}})  # fmt: skip
        timings["init"] = time.perf_counter() - t0
        log(f"random-init checkpoint {init}")

        train_dir = work / "train"
        shutil.rmtree(train_dir, ignore_errors=True)  # always a fresh run, never a resume
        t0 = time.perf_counter()
        run_cli(["train", "depth", "--data", *map(str, train_paths), "--init", str(init),
                 "--out", str(train_dir), "--steps", str(args.steps), "--batch", str(args.batch),
                 "--lr", repr(args.lr), "--head-lr-mult", repr(args.head_lr_mult),
                 "--min-depth", repr(MIN_DEPTH), "--max-depth", repr(MAX_DEPTH),
                 "--seed", str(args.seed), "--ckpt-every", str(max(args.steps, 1)),
                 "--log-every", str(max(1, min(50, args.steps // 10)))]
                + ([] if progress else ["--no-progress"]))  # fmt: skip
        timings["train"] = time.perf_counter() - t0
        step = latest_step(train_dir)
        metrics_path = train_dir / "metrics.jsonl"
        losses = [json.loads(line) for line in metrics_path.read_text().splitlines() if line]
        final_loss = losses[-1]["loss"] if losses else None
        first_loss = losses[0]["loss"] if losses else None

        results = {}
        t0 = time.perf_counter()
        results["step0"] = eval_rows(test_paths, init, work / "eval_step0.json",
                                     args.delay, args.stride, progress)  # fmt: skip
        timings["eval_step0"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        results["trained"] = eval_rows(test_paths, train_dir,
                                       work / "eval_trained.json", args.delay, args.stride,
                                       progress)  # fmt: skip
        timings["eval_trained"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        median, n_px = median_train_depth(train_paths)
        log(f"median training depth {median:.3f} m over {n_px} valid pixels")
        results["constant"] = constant_rows(test_paths, median, args.delay, args.stride)
        timings["constant"] = time.perf_counter() - t0
    finally:
        if temp and not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    timings["total"] = time.perf_counter() - t_start

    summary = [summary_row(name, results[name]) for name in PREDICTORS]
    table = format_table(summary, args.delay)
    print(f"\nHeld-out depth after {step} training steps (equal-weight mean over stages):")
    print(table)
    loss = lambda v: "-" if v is None else f"{v:.4f}"
    print(f"median training depth {median:.3f} m; training loss {loss(first_loss)} (first log) "
          f"-> {loss(final_loss)}; "
          "times: " + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()))
    out = {
        "kind": "depth_learns",
        "rows": summary,
        "median_train_depth": median,
        "valid_train_px": n_px,
        "trained_step": step,
        "loss_first_logged": first_loss,
        "loss_final": final_loss,
        "loss_log": [{"step": r["step"], "loss": r["loss"]} for r in losses],
        "model": config.to_dict(),
        "train_sequences": [p.name for p in train_paths],
        "test_sequences": [p.name for p in test_paths],
        "settings": {k: v for k, v in vars(args).items() if k not in ("out", "markdown")},
        "timings_s": timings,
        "device": f"{jax.devices()[0].device_kind} x{jax.device_count()}",
        "host": platform.node(),
        "provenance": prov,
        "table": table,
        "details": results,
    }
    git_end = git_state()
    if git_end != {k: prov[k] for k in git_end}:  # the checkout changed while this ran
        out["git_end"] = git_end
    if args.out:
        write_json(args.out, out)
        log(f"wrote {args.out}")
    return out


def markdown_table(result: dict) -> str:
    """The docs' table of a result: the "all" row of each predictor, the best AbsRel and
    delta1 in bold."""
    labels = {"trained": f"trained ({result['trained_step']} steps)",
              "step0": "the same model at step 0",
              "constant": f"constant: median training depth ({result['median_train_depth']:.3f} m)"}
    rows = {r["predictor"]: r for r in result["rows"]}
    order = [p for p in ("trained", "step0", "constant") if p in rows]
    absrel = min((rows[p]["absrel"] for p in order if rows[p]["absrel"] is not None),
                 default=None)
    delta1 = max((rows[p]["delta1"] for p in order if rows[p]["delta1"] is not None),
                 default=None)

    def cell(v, fmt: str, best=None) -> str:
        if v is None:
            return "–"
        return f"**{fmt.format(v)}**" if v == best else fmt.format(v)

    delay = result["settings"]["delay"]
    lines = [f"| predictor | AbsRel ↓ | δ1 ↑ | PSNR t+{delay} |", "|---|---:|---:|---:|"]
    for p in order:
        r = rows[p]
        lines.append(f"| {labels[p]} | {cell(r['absrel'], '{:.3g}', absrel)} | "
                     f"{cell(r['delta1'], '{:.3f}', delta1)} | {cell(r['psnr_t5'], '{:.2f}')} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    return script_main(argv, __file__, build_parser, run, markdown_table)


if __name__ == "__main__":
    sys.exit(main())

"""Measures the sphere footprint rule on the synthetic world (issue 2, "Tiled sphere rasterizer").

For each stage's drives (exact depth, exact recorded poses) it lifts frame t, renders it at the
poses of frames t + k (k = 0 re-renders the source view) and scores it against the true frames
(see :mod:`jaxcomp.evaluation.synthetic` for the metrics). Rows:

* ``pixel s=...``: r = s z / f, the footprint rule in source pixels, at gamma 1e-5;
* ``paper R=3e-3``: the paper's r = R K_w ||p|| / (2 K_f), at gamma 1e-5 and 0.1. Its size in
  source pixels is R W / 2, i.e. 1.9 px at the paper's 1280 px but only 0.48 px at 320 px, so
  ``paper@1280 R=...`` also runs R scaled by 1280 / W: the paper's footprint relative to the
  pixel grid it was set for;
* the best s again at gamma 0.1, to show what the temperature does;
* ``last``: frame t shown as is.

Every row runs with ``--cover`` (default: the pipeline's, "neighbors": the radii grow at each
display pose to cover their neighbours, Eq. (F1) of :func:`jaxcomp.render.cover_radii`;
"none": the source-view radius at every pose, the rule the docs' table was measured with before
issue 23). The JSON records it per setting.

The best s is the one with the highest mean full-image PSNR over stages at t+1, t+5 and t+10
(holes filled by push-pull, the pipeline's default).

    python eval/footprint.py                                # ~2 min on 2 CPU cores
    python eval/footprint.py --stages middle --seeds 0 --footprints 0.7,1.0 --out /tmp/fp.json
    python eval/footprint.py --markdown eval/results/footprint.json   # the docs' table

With no arguments it writes eval/results/footprint.json, the file the docs' table is from.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time

import jax

from jaxcomp import pipeline, render
from jaxcomp._io import provenance, write_json
from jaxcomp.cli.options import parse_floats
from jaxcomp.evaluation.report import add_output_arguments, script_main
from jaxcomp.evaluation.synthetic import (
    EXACT_FILL,
    Setting,
    add_spec_arguments,
    evaluate_last,
    evaluate_setting,
    exact_depth,
    make_clips,
    spec_from_args,
    summarize,
    summary_tables,
    window_for,
)

FOOTPRINTS = (0.5, 0.6, 0.7, 0.85, 1.0, 1.25, 1.5)
COVER_DEFAULT = pipeline.PipelineConfig(height=1, width=1).cover
PAPER_WIDTH = 1280  # the width the paper's R = 3e-3 was set at


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_spec_arguments(p, ks="0,1,5,10")
    p.add_argument("--footprints", type=parse_floats, default=",".join(map(str, FOOTPRINTS)),
                   help="s values of the pixel rule")
    p.add_argument("--gamma", type=float, default=1e-5)
    p.add_argument("--gamma-soft", type=float, default=0.1,
                   help="second gamma, run for the paper rule and the best s")
    p.add_argument("--paper-R", type=float, default=render.PAPER_R)
    p.add_argument("--no-paper-scaled", action="store_true",
                   help="skip the paper rule with R scaled to the paper's 1280 px footprint")
    p.add_argument("--window-extra", type=int, default=0,
                   help="scatter window = the pipeline's default for the rule + this")
    p.add_argument("--window", type=int, default=0,
                   help="scatter window for every setting (0: default + --window-extra)")
    p.add_argument("--cover", choices=render.COVER_RULES, default=COVER_DEFAULT,
                   help="how the radii follow the display pose (PipelineConfig.cover; none: "
                   "the source-view radius, the rule before issue 23)")
    add_output_arguments(p, "eval/results/footprint.json")
    return p


def _setting(name, spec, radius, footprint, paper_R, gamma, args, **meta) -> Setting:
    win = window_for(radius, footprint, paper_R, spec.width, args.window_extra, args.window)
    cfg = pipeline.PipelineConfig(height=spec.height, width=spec.width, radius_rule=radius,
                                  footprint_px=footprint, paper_R=paper_R,
                                  depth_fill=EXACT_FILL, hole_fill="push_pull", window=win,
                                  cover=args.cover)
    return Setting(name, cfg, gamma, "exact",
                   tuple(dict(radius=radius, footprint=footprint if radius == "pixel" else None,
                              paper_R=paper_R if radius == "paper" else None, gamma=gamma,
                              window=win, cover=args.cover, **meta).items()))


def run(args: argparse.Namespace, argv: list[str]) -> dict:
    """Runs the measurement, prints the tables and writes the JSON; returns the JSON object.

    Args:
      args: the parsed arguments.
      argv: the command line (recorded in the JSON's provenance).
    """
    spec = spec_from_args(args)
    width = spec.width
    progress = not args.no_progress
    prov = provenance(argv)  # at the start: the code that runs
    t0 = time.perf_counter()
    clips = make_clips(spec, progress=progress)
    t_synth = time.perf_counter() - t0
    depth_fns = {"exact": exact_depth}

    from tqdm import tqdm

    results: list[tuple[Setting, dict, float]] = []

    def run_setting(s: Setting):
        t1 = time.perf_counter()
        recs = evaluate_setting(clips, spec, s, depth_fns)
        results.append((s, {"summary": summarize(recs, spec), "records": recs},
                        time.perf_counter() - t1))

    first = [_setting(f"pixel s={s:g}", spec, "pixel", s, args.paper_R, args.gamma,
                      args) for s in args.footprints]
    first.append(_setting(f"paper R={args.paper_R:g}", spec, "paper", render.DEFAULT_FOOTPRINT,
                          args.paper_R, args.gamma, args))
    if not args.no_paper_scaled and width != PAPER_WIDTH:
        r_scaled = args.paper_R * PAPER_WIDTH / width
        first.append(_setting(f"paper@1280 R={r_scaled:.3g}", spec, "paper",
                              render.DEFAULT_FOOTPRINT, r_scaled, args.gamma, args,
                              note="R scaled so the footprint is the paper's at 1280 px"))
    for s in tqdm(first, desc="settings", unit="setting", disable=not progress):
        run_setting(s)

    pixel_rows = [(s, r) for s, r, _ in results if dict(s.meta)["radius"] == "pixel"]
    best_s, _ = max(pixel_rows, key=lambda sr: sr[1]["summary"]["mean"]["psnr"])
    best_cov, _ = max(pixel_rows, key=lambda sr: sr[1]["summary"]["mean"]["psnr_covered"])
    best = best_s.config.footprint_px
    soft = [
        _setting(f"paper R={args.paper_R:g} g={args.gamma_soft:g}", spec, "paper",
                 render.DEFAULT_FOOTPRINT, args.paper_R, args.gamma_soft, args),
        _setting(f"pixel s={best:g} g={args.gamma_soft:g}", spec, "pixel", best, args.paper_R,
                 args.gamma_soft, args),
    ]
    for s in tqdm(soft, desc="gamma settings", unit="setting", disable=not progress):
        run_setting(s)
    last = evaluate_last(clips, spec)

    rows = [(s.name, r["summary"]) for s, r, _ in results]
    rows.append(("last", summarize(last, spec)))
    tables = summary_tables(rows, spec)
    for t in tables:
        print(t, end="\n\n")
    for s, r, _ in results:
        sm = r["summary"]
        if sm["overflow_max"]:
            print(f"overflow: {s.name}: up to {sm['overflow_max']} clipped footprints per frame "
                  f"({100 * sm['overflow_frac_max']:.2f}% of spheres), window "
                  f"{s.config.window}")
    print(f"best s (mean full-image PSNR over stages at t+k, k >= 1): {best:g} "
          f"({best_s.name}: {best_s_mean(results, best_s):.2f} dB); by covered-pixel PSNR: "
          f"{best_cov.config.footprint_px:g}")

    out = {
        "script": "eval/footprint.py",
        "spec": {**spec.to_json(), "depth": "exact (sky and > 45 m on a 50 m far plane)",
                 "poses": "exact recorded (PoseTarget)"},
        "settings": [dict(name=s.name, **dict(s.meta), seconds=dt, **r)
                     for s, r, dt in results],
        "last": {"summary": summarize(last, spec), "records": last},
        "best_footprint": best,
        "best_footprint_by_covered_psnr": best_cov.config.footprint_px,
        "best_by": "mean over stages of the full-image PSNR at every k >= 1",
        "tables": tables,
        "seconds": {"synth": t_synth, "total": time.perf_counter() - t0},
        "host": {"backend": jax.default_backend(), "platform": platform.platform()},
        "provenance": prov,
    }
    write_json(args.out, out)
    print(f"wrote {args.out}")
    return out


def best_s_mean(results, setting: Setting) -> float:
    for s, r, _ in results:
        if s is setting:
            return r["summary"]["mean"]["psnr"]
    raise KeyError(setting.name)


def _label(setting: dict) -> str:
    name = setting["name"].replace(" g=", ", γ=")
    if (setting["radius"] == "pixel" and setting["footprint"] == render.DEFAULT_FOOTPRINT
            and setting["gamma"] == pipeline.DEFAULT_GAMMA):
        return f"**{name}** (default)"
    return name


def markdown_table(result: dict) -> str:
    """The docs' table of a result: per setting, the mean over stages of the full-image
    PSNR at each k and over k >= 1; the last frame below. In each column of a moved view the
    best value among the settings at the first setting's gamma is bold."""
    ks = [str(k) for k in result["spec"]["ks"]]
    moving = [k for k in ks if k != "0"]
    head = ["setting"] + ["re-render" if k == "0" else f"t+{k}" for k in ks]
    head.append(f"mean t+{moving[0]}..{moving[-1]}" if moving else "mean")

    def values(summary: dict) -> list:
        return [summary["mean_k"]["psnr"][k] for k in ks] + [summary["mean"]["psnr"]]

    def cell(v, col: int) -> str:
        return "–" if v is None else f"{v:.1f}" if ks[col:col + 1] == ["0"] else f"{v:.2f}"

    settings = result["settings"]
    gamma = settings[0]["gamma"] if settings else None
    main_rows = [values(s["summary"]) for s in settings if s["gamma"] == gamma]
    best = [max((r[c] for r in main_rows if r[c] is not None), default=None)
            for c in range(len(ks) + 1)]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for s in settings:
        cells = [_label(s)]
        for c, v in enumerate(values(s["summary"])):
            bold = (s["gamma"] == gamma and v is not None and v == best[c]
                    and ks[c:c + 1] != ["0"])
            cells.append(f"**{cell(v, c)}**" if bold else cell(v, c))
        lines.append("| " + " | ".join(cells) + " |")
    last = values(result["last"]["summary"])
    lines.append("| last frame (no compensation) | "
                 + " | ".join(cell(v, c) for c, v in enumerate(last)) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    return script_main(argv, __file__, build_parser, run, markdown_table)


if __name__ == "__main__":
    sys.exit(main())

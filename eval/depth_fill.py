"""Measures the sensor-depth fill policies on the synthetic world (issue 2, compensation graph).

The exact depth of each source frame is degraded like a ZED 2 depth map, then filled by each
:class:`jaxcomp.fill.DepthFill` policy inside ``compensate``; the frame is rendered at the exact
recorded poses of frames t + k and scored against the true frames
(:mod:`jaxcomp.evaluation.synthetic`). The
degradation of a sensor variant with minimum range m:

* depth beyond the maximum range (20 m) and the sky: 0 (unknown);
* depth nearer than m: 0. m = 0.2 m is the ZED's range; the world keeps 0.22 m around the
  robot's path, so nothing brushes the lens there, and m = 0.5 m (or 0.8 m) stands in for a leaf
  near the lens: the near foreground (the soil in front of the robot, the nearest leaves and
  stalks) becomes unknown, as a leaf inside the minimum range would;
* dropout blobs: random discs (radii 2-7 px at 320 px, scaled with the width) covering
  ``--dropout`` of the image (3% by default), as the ZED's stereo matching leaves on low
  texture and edges.

Rows: every sky policy ("far", "drop") x interior policy ("neighbors", "near", "far", "drop"),
with the policy's min_depth set to the variant's minimum range and DepthFill's horizon rule on
(unknown pixels whose ray points above the horizon count as sky, as do those connected to the
top border); "sky=far(top only) int=neighbors" with the horizon rule off; ``exact`` (the true
depth, sky on the far plane) as the upper bound; ``last`` (frame t shown as is). The best policy
is the one with the highest mean full-image PSNR over stages at t+1, t+5, t+10, averaged over
the variants.

    python eval/depth_fill.py                            # ~5 min on 2 CPU cores
    python eval/depth_fill.py --min-ranges 0.2,0.5,0.8 --out eval/results/depth_fill_08.json
    python eval/depth_fill.py --markdown eval/results/depth_fill.json   # the docs' table

With no arguments it writes eval/results/depth_fill.json, the file the docs' table is from.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time

import jax
import numpy as np

from jaxcomp import fill, pipeline, render
from jaxcomp._io import provenance, write_json
from jaxcomp.cli.options import parse_floats
from jaxcomp.evaluation.report import add_output_arguments, script_main
from jaxcomp.evaluation.synthetic import (
    EXACT_FILL,
    Clip,
    EvalSpec,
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

SKY_POLICIES = ("far", "drop")
MAX_RANGE = 20.0  # m, the ZED 2 depth range's far end (REFERENCE.md: 0.2-20 m)


def dropout_mask(shape: tuple[int, int], fraction: float, seed: tuple[int, ...],
                 radius_px: tuple[float, float] = (2.0, 7.0)) -> np.ndarray:
    """Random disc-shaped dropout blobs covering ``fraction`` of the image.

    Discs with centres uniform over the image and radii uniform in ``radius_px`` (given at
    320 px wide, scaled with the width) are added until their union covers at least
    ``fraction`` of the pixels (it overshoots by at most one disc).

    Args:
      shape: (H, W).
      fraction: target area fraction in [0, 1).
      seed: numpy seed sequence entropy.
      radius_px: radius range [px] at 320 px width.

    Returns:
      (H, W) bool, True where depth drops out.
    """
    h, w = shape
    rng = np.random.default_rng(list(seed))
    scale = w / 320.0
    lo, hi = radius_px[0] * scale, radius_px[1] * scale
    mask = np.zeros((h, w), bool)
    yy, xx = np.mgrid[0:h, 0:w]
    target = fraction * h * w
    count = 0
    while count < target:
        u, v, rr = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(lo, hi)
        y0, y1 = max(0, int(v - rr)), min(h, int(v + rr) + 2)
        x0, x1 = max(0, int(u - rr)), min(w, int(u + rr) + 2)
        disc = (xx[y0:y1, x0:x1] - u) ** 2 + (yy[y0:y1, x0:x1] - v) ** 2 <= rr * rr
        before = int(mask[y0:y1, x0:x1].sum())
        mask[y0:y1, x0:x1] |= disc
        count += int(mask[y0:y1, x0:x1].sum()) - before
    return mask


def sensor_depth(clip: Clip, t: int, min_range: float, dropout: float) -> np.ndarray:
    """The exact depth of frame t degraded like a ZED (see the module docstring).

    Returns:
      (H, W) float32 depth [m], 0 = unknown.
    """
    d = clip.depth[t].copy()
    d[(d > MAX_RANGE) | (d < min_range)] = 0.0
    d[dropout_mask(d.shape, dropout, (clip.seed, t, 7, ("early", "middle", "late").index(
        clip.stage)))] = 0.0
    return d


def unknown_stats(clips, spec: EvalSpec, min_range: float, dropout: float) -> dict:
    """Where a variant's unknown depth goes under DepthFill's sky rule (mean pixel fractions).

    Returns:
      unknown: all unknown pixels; sky_top: unknown and connected to the top border; sky_horizon:
      the further unknown pixels whose ray points above the horizon (``DepthFill.horizon``);
      interior: the rest; near_as_sky: sky-classified pixels (either rule) whose true depth is
      within the sensor's range, i.e. near things that the sky rule sends to the far plane.
    """
    acc = {k: [] for k in ("unknown", "sky_top", "sky_horizon", "interior", "near_as_sky")}
    for clip in clips:
        for t in spec.t_starts:
            unknown = sensor_depth(clip, t, min_range, dropout) == 0
            top = np.asarray(fill.connected_to_top(jax.numpy.asarray(unknown)))
            up = np.asarray(fill.rays_up(jax.numpy.asarray(clip.K),
                                         jax.numpy.asarray(clip.poses[t][:3, :3]),
                                         *unknown.shape))
            hor = unknown & up & ~top
            truth = clip.depth[t]
            in_range = (truth > 0) & (truth <= MAX_RANGE)
            acc["unknown"].append(unknown.mean())
            acc["sky_top"].append(top.mean())
            acc["sky_horizon"].append(hor.mean())
            acc["interior"].append((unknown & ~top & ~hor).mean())
            acc["near_as_sky"].append(((top | hor) & in_range).mean())
    return {k: float(np.mean(v)) for k, v in acc.items()}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_spec_arguments(p, ks="1,5,10")
    p.add_argument("--min-ranges", type=parse_floats, default="0.2,0.5",
                   help="sensor minimum ranges [m], one variant each")
    p.add_argument("--dropout", type=float, default=0.03, help="dropout blob area fraction")
    p.add_argument("--sky", default=",".join(SKY_POLICIES))
    p.add_argument("--interior", default=",".join(fill.INTERIOR_POLICIES))
    p.add_argument("--no-horizon-rows", action="store_true",
                   help="skip the rows with DepthFill.horizon off (sky = top-connected only)")
    p.add_argument("--gamma", type=float, default=1e-5)
    p.add_argument("--footprint", type=float, default=render.DEFAULT_FOOTPRINT,
                   help="s of the pixel rule")
    p.add_argument("--window-extra", type=int, default=0,
                   help="scatter window = the pipeline's default + this")
    p.add_argument("--window", type=int, default=0,
                   help="scatter window (0: default + --window-extra)")
    add_output_arguments(p, "eval/results/depth_fill.json")
    return p


def run(args: argparse.Namespace, argv: list[str]) -> dict:
    """Runs the measurement, prints the tables and writes the JSON; returns the JSON object.

    Args:
      args: the parsed arguments.
      argv: the command line (recorded in the JSON's provenance).
    """
    from tqdm import tqdm

    spec = spec_from_args(args)
    width, height = spec.width, spec.height
    min_ranges = args.min_ranges
    progress = not args.no_progress
    prov = provenance(argv)  # at the start: the code that runs
    t0 = time.perf_counter()
    clips = make_clips(spec, progress=progress)
    t_synth = time.perf_counter() - t0
    win = window_for("pixel", args.footprint, render.PAPER_R, width, args.window_extra,
                     args.window)

    def config(depth_fill: fill.DepthFill) -> pipeline.PipelineConfig:
        return pipeline.PipelineConfig(height=height, width=width, radius_rule="pixel",
                                       footprint_px=args.footprint, depth_fill=depth_fill,
                                       hole_fill="push_pull", window=win)

    depth_fns = {"exact": exact_depth}
    settings = [Setting("exact", config(EXACT_FILL), args.gamma, "exact",
                        (("variant", "exact"), ("sky", "far"), ("horizon", EXACT_FILL.horizon),
                         ("interior", None)))]
    variants = {}
    for m in min_ranges:
        name = f"min{m:g}"
        depth_fns[name] = (lambda mm: lambda clip, t: sensor_depth(clip, t, mm, args.dropout))(m)
        variants[name] = {"min_range": m, "max_range": MAX_RANGE, "dropout": args.dropout,
                          **unknown_stats(clips, spec, m, args.dropout)}
        grid = [(sky, interior, True) for sky in args.sky.split(",")
                for interior in args.interior.split(",")]
        if not args.no_horizon_rows:
            grid.append(("far", "neighbors", False))
        for sky, interior, horizon in grid:
            pol = fill.DepthFill(sky=sky, horizon=horizon, interior=interior, far_depth=50.0,
                                 min_depth=m, max_depth=MAX_RANGE)
            label = f"{name} sky={sky}{'' if horizon else '(top only)'} int={interior}"
            settings.append(Setting(label, config(pol), args.gamma, name,
                                    (("variant", name), ("sky", sky), ("horizon", horizon),
                                     ("interior", interior))))
    results = []
    for s in tqdm(settings, desc="policies", unit="policy", disable=not progress):
        t1 = time.perf_counter()
        recs = evaluate_setting(clips, spec, s, depth_fns)
        results.append((s, {"summary": summarize(recs, spec), "records": recs},
                        time.perf_counter() - t1))
    last = evaluate_last(clips, spec)

    rows = [(s.name, r["summary"]) for s, r, _ in results]
    rows.append(("last", summarize(last, spec)))
    tables = summary_tables(rows, spec)
    for t in tables:
        print(t, end="\n\n")
    for name, v in variants.items():
        print(f"{name}: unknown depth {100 * v['unknown']:.1f}% of pixels: sky by the top rule "
              f"{100 * v['sky_top']:.1f}%, by the horizon rule {100 * v['sky_horizon']:.1f}%, "
              f"interior {100 * v['interior']:.1f}%; within range but sent to the far plane "
              f"as sky: {100 * v['near_as_sky']:.1f}%")
    for s, r, _ in results:
        sm = r["summary"]
        if sm["overflow_max"]:
            print(f"overflow: {s.name}: up to {sm['overflow_max']} clipped footprints per frame "
                  f"({100 * sm['overflow_frac_max']:.2f}% of spheres), window {win}")

    # Best policy: mean over variants of each (sky, interior) pair's mean PSNR.
    per_policy: dict[str, list[float]] = {}
    best_per_variant = {}
    for name in variants:
        rows_v = [(s, r) for s, r, _ in results if dict(s.meta)["variant"] == name]
        for s, r in rows_v:
            label = s.name[len(name) + 1:]
            per_policy.setdefault(label, []).append(r["summary"]["mean"]["psnr"])
        bs, br = max(rows_v, key=lambda sr: sr[1]["summary"]["mean"]["psnr"])
        best_per_variant[name] = {"policy": bs.name[len(name) + 1:],
                                  "psnr": br["summary"]["mean"]["psnr"]}
    policy_means = {k: float(np.mean(v)) for k, v in per_policy.items()}
    best = max(policy_means, key=policy_means.get) if policy_means else None
    for k, v in sorted(policy_means.items(), key=lambda kv: -kv[1]):
        print(f"mean over variants: {k:<34} {v:6.2f} dB")
    for name, b in best_per_variant.items():
        print(f"best for {name}: {b['policy']} ({b['psnr']:.2f} dB)")
    print(f"best policy (mean full-image PSNR over stages at t+k and variants): {best}")

    out = {
        "script": "eval/depth_fill.py",
        "spec": {**spec.to_json(), "gamma": args.gamma, "footprint": args.footprint,
                 "window": win, "far_depth": 50.0, "poses": "exact recorded (PoseTarget)"},
        "variants": variants,
        "settings": [dict(name=s.name, **dict(s.meta), seconds=dt, **r)
                     for s, r, dt in results],
        "last": {"summary": summarize(last, spec), "records": last},
        "policy_means": policy_means,
        "best_per_variant": best_per_variant,
        "best_policy": best,
        "best_by": "mean over variants of the mean over stages of full-image PSNR at each k",
        "tables": tables,
        "seconds": {"synth": t_synth, "total": time.perf_counter() - t0},
        "host": {"backend": jax.default_backend(), "platform": platform.platform()},
        "provenance": prov,
    }
    write_json(args.out, out)
    print(f"wrote {args.out}")
    return out


def _policy_label(setting: dict) -> str:
    sky, horizon, interior = setting["sky"], setting["horizon"], setting["interior"]
    if sky == "drop":
        text = f"sky drop, interior {interior}"
    elif horizon:
        text = f"sky far + horizon rule, interior {interior}"
    else:
        text = f"sky far (top-connected), interior {interior}"
    default = fill.DepthFill()
    if (sky, horizon, interior) == (default.sky, default.horizon, default.interior):
        return f"**{text}** (default)"
    return text


def markdown_table(result: dict) -> str:
    """The docs' table of a result: per policy, the mean over stages of the full-image PSNR
    at each k for the first sensor variant, and the mean over k for every variant (the best
    policy of each variant in bold); the exact depth above, the last frame below."""
    ks = [str(k) for k in result["spec"]["ks"]]
    variants = list(result["variants"])
    fmt = lambda v: "–" if v is None else f"{v:.2f}"  # noqa: E731
    head = (["policy"] + [f"t+{k}" for k in ks]
            + [f"mean (min range {result['variants'][v]['min_range']:g} m)" for v in variants])
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    exact = next(s for s in result["settings"] if s["variant"] == "exact")["summary"]
    lines.append("| exact depth (upper bound) | "
                 + " | ".join([fmt(exact["mean_k"]["psnr"][k]) for k in ks]
                              + [fmt(exact["mean"]["psnr"])] + ["–"] * (len(variants) - 1))
                 + " |")
    policies: dict[tuple, dict[str, dict]] = {}
    for s in result["settings"]:
        if s["variant"] != "exact":
            key = (s["sky"], s["horizon"], s["interior"])
            policies.setdefault(key, {"label": _policy_label(s)})[s["variant"]] = s["summary"]
    best = {v: max((p[v]["mean"]["psnr"] for p in policies.values()
                    if v in p and p[v]["mean"]["psnr"] is not None), default=None)
            for v in variants}
    for p in policies.values():
        first = p.get(variants[0]) if variants else None
        cells = [p["label"]] + [fmt(first and first["mean_k"]["psnr"][k]) for k in ks]
        for v in variants:
            m = p[v]["mean"]["psnr"] if v in p else None
            cells.append(f"**{fmt(m)}**" if m is not None and m == best[v] else fmt(m))
        lines.append("| " + " | ".join(cells) + " |")
    last = result["last"]["summary"]
    lines.append("| last frame | " + " | ".join(
        [fmt(last["mean_k"]["psnr"][k]) for k in ks] + [fmt(last["mean"]["psnr"])] * len(variants))
        + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    return script_main(argv, __file__, build_parser, run, markdown_table)


if __name__ == "__main__":
    sys.exit(main())

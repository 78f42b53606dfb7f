"""Chooses the default hole filler: learned candidates against the classical fills, on held-out
synthetic drives and on real images none of them saw (issue 23).

Each candidate is an ``eval/inpaint_table.py`` results file: a network trained on the synthetic
rows (and, with ``--rooms``, procedural rooms), scored in Table II on the held-out seeds
100-105 beside Telea and push-pull. This script

1. reads every candidate's held-out synthetic Table II (all stages, t+5 and t+10);
2. scores every candidate, and the network shipped now (``--baseline``), on the ``--real``
   sequences with the same protocol (recorded poses, sensor depth, native size, the graph's
   own scale rule, delays ``--real-delays``), with the mean blend weight of refine networks;
3. ranks the candidates on the synthetic drives only (mean hole PSNR over the two delays,
   among those that meet the synthetic target: >= 0.3 dB full-image and >= 1 dB in the holes
   ahead of Telea at t+5 and t+10), and takes the first one that also passes the real check
   (full-image PSNR within 0.1 dB of the better of push-pull and Telea at every delay, or
   ahead). The real sequences gate; they never rank. If none passes, the default is
   push-pull;
4. for the chosen network, checks the 720p rule: Table II on held-out drives rendered at
   1280x720 with the network at its trained scale (the graph's rule) against the network at
   full resolution (hole PSNR within 0.3 dB).

::

    python eval/filler_select.py --candidates eval/results/filler_direct.json \\
        eval/results/filler_refine.json --real data/real/tum-rgbd-fr3-teddy \\
        --out eval/results/filler_select.json

The real data: TUM RGB-D freiburg3_teddy (CC BY 4.0; Computer Vision Group, TUM; J. Sturm,
N. Engelhard, F. Endres, W. Burgard, D. Cremers, "A Benchmark for the Evaluation of RGB-D SLAM
Systems", IROS 2012), imported with ``jaxcomp extract --format tum``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from jaxcomp._io import provenance, repo_relative, write_json
from jaxcomp.evaluation.report import add_output_arguments, script_main

SYNTH_MARGIN_DB = 0.3  # full-image PSNR ahead of Telea at t+5 and t+10
SYNTH_HOLE_MARGIN_DB = 1.0  # hole PSNR ahead of Telea
REAL_SLACK_DB = 0.1  # real images: at most this far behind the better classical fill
HD_SLACK_DB = 0.3  # 720p: the scaled network's hole PSNR within this of the full-size one
HD_SIZE = (1280, 720)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--candidates", type=Path, nargs="+", required=True, metavar="JSON",
                   help="eval/inpaint_table.py results files, one per candidate network")
    p.add_argument("--real", type=Path, nargs="+", required=True, metavar="DIR",
                   help="real sequences (recorded poses, depth): the no-harm check")
    p.add_argument("--real-delays", type=int, nargs="+", default=[1, 3, 5])
    p.add_argument("--baseline", default="shipped", metavar="CKPT",
                   help="the network shipped now, scored beside them ('shipped' or a path; "
                        "'none' for no baseline)")
    p.add_argument("--hd-work", type=Path, default=Path("data/inpaint/eval-720p"),
                   help="where the 1280x720 held-out drives go (reused when they match)")
    p.add_argument("--hd-seeds", type=int, nargs="+", default=[100, 101])
    p.add_argument("--hd-frames", type=int, default=16)
    add_output_arguments(p, "eval/results/filler_select.json")
    return p


def _synth_rows(res: dict) -> dict:
    """{(method, delay): all-stage row} of a candidate's Table II."""
    return {(r["method"], r["delay"]): r for r in res["table"]["results"] if r["stage"] == "all"}


def synth_check(res: dict) -> dict:
    """The synthetic target of one candidate: margins over Telea at each delay."""
    rows = _synth_rows(res)
    name = res["train"]["method"]
    out = {"method": name, "delays": {}}
    for k in sorted({d for _, d in rows}):
        ours, telea = rows[(name, k)], rows[("telea", k)]
        out["delays"][str(k)] = {
            "psnr": ours["psnr"], "psnr_holes": ours["psnr_holes"], "blend": ours.get("blend"),
            "over_telea": ours["psnr"] - telea["psnr"],
            "holes_over_telea": ours["psnr_holes"] - telea["psnr_holes"]}
    d = out["delays"].values()
    out["met"] = all(v["over_telea"] >= SYNTH_MARGIN_DB
                     and v["holes_over_telea"] >= SYNTH_HOLE_MARGIN_DB for v in d)
    out["rank_score"] = sum(v["psnr_holes"] for v in d) / max(len(d), 1)
    return out


def real_check(real: dict, method: str) -> dict:
    """The no-harm check of one network on the real rows: behind the better classical fill by
    at most REAL_SLACK_DB at every delay."""
    rows = {(r["method"], r["delay"]): r for r in real["results"] if r["stage"] == "all"}
    out = {"method": method, "delays": {}}
    for k in sorted({d for _, d in rows}):
        best = max(rows[("push-pull", k)]["psnr"], rows[("telea", k)]["psnr"])
        r = rows[(method, k)]
        out["delays"][str(k)] = {"psnr": r["psnr"], "psnr_holes": r["psnr_holes"],
                                 "blend": r.get("blend"), "best_classical": best,
                                 "behind": best - r["psnr"]}
    out["met"] = all(v["behind"] <= REAL_SLACK_DB for v in out["delays"].values())
    return out


def _hd_drives(args, progress: bool) -> list[Path]:
    from jaxcomp.data.synth import SynthConfig, generate_sequence, generated_with

    out = []
    for seed in args.hd_seeds:
        stage = ("middle", "late")[seed % 2]
        cfg = SynthConfig(stage=stage, width=HD_SIZE[0], height=HD_SIZE[1],
                          n_frames=args.hd_frames, rate_hz=16.0, seed=seed, turning=seed % 2 == 1)
        path = args.hd_work / f"{stage}-s{seed}"
        if not generated_with(path, cfg):
            generate_sequence(cfg, path, progress=progress, overwrite=True)
        out.append(path)
    return out


def run(args: argparse.Namespace, argv: list[str]) -> dict:
    from jaxcomp._io import check_output
    from jaxcomp.evaluation.inpaint import InpaintEvalConfig, format_inpaint_table, inpaint_table
    from jaxcomp.graph import shipped_inpainter_path

    check_output(args.out, kind="file", suffixes=(".json",), what="--out")
    progress = not args.no_progress
    prov = provenance(argv)
    t0 = time.perf_counter()
    cands = []
    for path in args.candidates:
        res = json.loads(path.read_text())
        if res.get("script") != "eval/inpaint_table.py":
            raise SystemExit(f"filler_select.py: {path} is not an eval/inpaint_table.py results "
                             "file")
        cands.append((path, res))
    workdirs = [Path(res["train"]["workdir"]) for _, res in cands]
    baseline = None
    if args.baseline != "none":
        baseline = shipped_inpainter_path() if args.baseline == "shipped" else Path(args.baseline)

    # 2. The real check: every candidate and the shipped network, one table.
    from jaxcomp.data import load_sequence

    sizes = {(s.meta.width, s.meta.height) for s in map(load_sequence, args.real)}
    if len(sizes) != 1:
        raise SystemExit("filler_select.py: the --real sequences differ in size")
    ckpts = [*workdirs, *([baseline] if baseline else [])]
    real = inpaint_table(args.real, ckpts, InpaintEvalConfig(
        delays=tuple(args.real_delays), stride=1, size=sizes.pop()), progress=progress, argv=argv)
    print("real sequences:")
    print(format_inpaint_table([r for r in real["results"] if r["sequence"] == "*"]))
    names = [m["method"] for m in real["config"]["methods"][2:]]

    # 3. Rank on the synthetic drives, gate on the real ones.
    checks = []
    for (path, res), name in zip(cands, names, strict=False):
        synth = synth_check(res)
        checks.append({"results": repo_relative(path), "workdir": res["train"]["workdir"],
                       "real_name": name, "synth": synth, "real": real_check(real, name),
                       "settings": {k: res["train"]["settings"].get(k)
                                    for k in ("refine", "augment", "steps", "loss_region")},
                       "rooms": sum("train-rooms" in d for d in res["train"]["settings"]
                                    ["data"])})
    shipped_real = real_check(real, names[-1]) if baseline else None
    ranked = sorted((c for c in checks if c["synth"]["met"]),
                    key=lambda c: -c["synth"]["rank_score"])
    chosen = next((c for c in ranked if c["real"]["met"]), None)

    # 4. 720p: the chosen network at its trained scale against the full-size network.
    hd = None
    if chosen is not None:
        drives = _hd_drives(args, progress)
        wd = Path(chosen["workdir"])
        scaled = inpaint_table(drives, [wd], InpaintEvalConfig(delays=(5, 10), stride=2),
                               progress=progress, argv=argv)
        full = inpaint_table(drives, [wd], InpaintEvalConfig(delays=(5, 10), stride=2,
                                                             inpaint_scale=1),
                             progress=progress, argv=argv)

        def rows_of(t):
            m = t["config"]["methods"][2]["method"]
            return {r["delay"]: r for r in t["results"]
                    if r["stage"] == "all" and r["method"] == m}

        s_rows, f_rows = rows_of(scaled), rows_of(full)
        hd = {"size": list(HD_SIZE), "data": [repo_relative(p) for p in drives],
              "scale": scaled["config"]["methods"][2]["inpaint_scale"],
              "delays": {str(k): {"psnr_holes_scaled": s_rows[k]["psnr_holes"],
                                  "psnr_holes_full": f_rows[k]["psnr_holes"],
                                  "psnr_scaled": s_rows[k]["psnr"], "psnr_full": f_rows[k]["psnr"],
                                  "fps_scaled": s_rows[k]["fps"], "fps_full": f_rows[k]["fps"]}
                         for k in s_rows}}
        hd["met"] = all(v["psnr_holes_full"] - v["psnr_holes_scaled"] <= HD_SLACK_DB
                        for v in hd["delays"].values())

    decision = {"default": "push-pull" if chosen is None else "network",
                "chosen": None if chosen is None else chosen["results"],
                "rule": "rank on held-out synthetic hole PSNR among candidates meeting the "
                        f"synthetic target (>= {SYNTH_MARGIN_DB} dB full-image and >= "
                        f"{SYNTH_HOLE_MARGIN_DB} dB hole PSNR over Telea at every delay); the "
                        "first that is on the real sequences within "
                        f"{REAL_SLACK_DB} dB of the better of push-pull and Telea at every "
                        "delay; else push-pull"}
    print(json.dumps(decision, indent=1))
    out = {"script": "eval/filler_select.py", "candidates": checks, "shipped_before": {
        "ckpt": None if baseline is None else repo_relative(baseline), "real": shipped_real},
        "real": real, "hd": hd, "decision": decision,
        "targets": {"synth_margin_db": SYNTH_MARGIN_DB, "synth_hole_margin_db":
                    SYNTH_HOLE_MARGIN_DB, "real_slack_db": REAL_SLACK_DB,
                    "hd_slack_db": HD_SLACK_DB},
        "seconds": time.perf_counter() - t0,
        "provenance": {**prov, "data": [repo_relative(p) for p in args.real]},
        "attribution": "TUM RGB-D benchmark (CC BY 4.0): Computer Vision Group, TUM; J. Sturm, "
                       "N. Engelhard, F. Endres, W. Burgard, D. Cremers, IROS 2012"}
    write_json(args.out, out)
    print(f"wrote {args.out}")
    return out


def markdown_table(result: dict) -> str:
    """Every candidate's synthetic and real numbers, and the decision."""
    lines = ["| filler | synthetic PSNR t+5 / t+10 (vs Telea) | synthetic hole PSNR t+5 / t+10 "
             "(vs Telea) | real PSNR per delay (behind best classical) | real blend | met |",
             "|---|---|---|---|---:|---|"]

    def fmt(d, a, b):
        return " / ".join(f"{v[a]:.2f} ({v[b]:+.2f})" for v in d.values())

    for c in result["candidates"]:
        s, r = c["synth"], c["real"]
        blends = [v["blend"] for v in r["delays"].values() if v["blend"] is not None]
        blend = f"{sum(blends) / len(blends):.2f}" if blends else "–"
        real = " / ".join(f"{v['psnr']:.2f} ({-v['behind']:+.2f})" for v in r["delays"].values())
        lines.append(f"| {c['real_name']} | {fmt(s['delays'], 'psnr', 'over_telea')} | "
                     f"{fmt(s['delays'], 'psnr_holes', 'holes_over_telea')} | {real} | {blend} | "
                     f"synthetic {'yes' if s['met'] else 'no'}, real "
                     f"{'yes' if r['met'] else 'no'} |")
    sb = result["shipped_before"]["real"]
    if sb:
        real = " / ".join(f"{v['psnr']:.2f} ({-v['behind']:+.2f})" for v in sb["delays"].values())
        lines.append(f"| the shipped network (issue 13; opt-in) | – | – | {real} | – | real "
                     f"{'yes' if sb['met'] else 'no'} |")
    d = result["decision"]
    lines.append("")
    lines.append(f"Default: **{d['default']}**" + (f" ({d['chosen']})" if d["chosen"] else ""))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    return script_main(argv, __file__, build_parser, run, markdown_table)


if __name__ == "__main__":
    sys.exit(main())

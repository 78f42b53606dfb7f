"""The ground under the wheels (issue 22): ``--attitude ground`` against ``hold`` and the
``recorded`` oracle, on held-out uneven synthetic drives and on flat ones.

Drives (made here with ``jaxcomp.data.synth``, reused when a folder under ``--work`` was made
with the same settings): seeds 100-105 on uneven ground (``surface="uneven"``, relief 3 cm),
early / middle / late, straight then turning, with the noise the issue names on (odometry
1 cm and 0.2 degrees per frame, depth 1%); and flat worlds (``surface="flat"``, the worlds
made before issue 22) at seeds 100 and 104, with the same noise. Every drive is 48 frames
at 16 Hz, 320x180.

Each drive is evaluated with ``jaxcomp eval offline``'s protocol (``ours`` with the default
filler, delays 1, 5, 10, poses from the commands at the true mu = 0.9, eta = 0.8) once per
attitude model. Recorded per drive, stage and overall: PSNR per model, the share of the
hold-to-recorded PSNR gap that ``ground`` closes (where that gap is >= 1 dB), the attitude RMS
(z, roll, pitch) per model and ground's over hold's at t+10, and on the flat worlds ground's
PSNR minus hold's. A drive starts with an empty memory: for about its first 20 frames (the
robot's first 0.45 m) the wheels stand on ground the camera has not yet seen (it sees the
ground from about 0.6 m ahead), so ``ground`` falls back to ``hold`` there. Every number is
therefore given twice: over all frames, and over the frames from ``--warm-from`` (default
20) on, the memory's frames before them received but not scored (``eval offline --start``).

    python eval/ground_attitude.py                  # ~15 min on 2 CPU cores
    python eval/ground_attitude.py --seeds 100 --out /tmp/g.json
    python eval/ground_attitude.py --markdown eval/results/ground_attitude.json
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from jaxcomp._io import provenance, repo_relative, write_json  # noqa: E402

STAGES = {100: ("early", False), 101: ("early", True), 102: ("middle", False),
          103: ("middle", True), 104: ("late", False), 105: ("late", True)}
NOISE = {"odom_noise_m": 0.01, "odom_noise_deg": 0.2, "depth_noise": 0.01}
MU, ETA = 0.9, 0.8
DELAYS = (1, 5, 10)


def drives(work: Path, seeds, flat_seeds, progress: bool) -> dict[str, tuple[Path, dict]]:
    """Generates (or reuses) the drives; name -> (folder, description)."""
    out = {}
    for surface, ss in (("uneven", seeds), ("flat", flat_seeds)):
        for s in ss:
            stage, turning = STAGES[s]
            d = drive(work / f"{surface}-s{s}", surface, s, stage, turning, progress)
            out[f"{surface}-s{s}"] = (d, {"surface": surface, "seed": s, "stage": stage,
                                          "turning": turning})
    return out


def drive(path: Path, surface: str, seed: int, stage: str, turning: bool,
          progress: bool) -> Path:
    """One drive of this study's world (true μ, η and noise), generated unless ``path``
    already holds it."""
    from jaxcomp.data import synth

    cfg = synth.SynthConfig(stage=stage, seed=seed, turning=turning, surface=surface, mu=MU,
                            eta=ETA, **NOISE)
    if not synth.generated_with(path, cfg):
        synth.generate_sequence(cfg, path, progress=progress, overwrite=True)
    return path


def evaluate(path: Path, attitude: str, start: int = 0) -> dict:
    """One drive under one attitude model, frames from ``start`` scored: PSNR per delay and
    the attitude RMS rows."""
    from jaxcomp import evaluation

    cfg = evaluation.EvalConfig.of(delays=DELAYS, methods=("ours",), poses="kinematics",
                                   mu=MU, eta=ETA, attitude=attitude, no_lpips=True,
                                   grid_frames=0, start=start)
    res = evaluation.evaluate([path], cfg, progress=False).results
    psnr = {r["delay"]: r["psnr"] for r in res["results"]
            if r["sequence"] == "*" and r["stage"] == "all"}
    rms = {r["delay"]: r for r in res["attitude"]["rms"]}
    return {"psnr": {str(k): psnr[k] for k in DELAYS},
            "attitude_rms": {str(k): {"z_cm": 100 * rms[k]["z_rms_m"],
                                      "roll_deg": rms[k]["roll_rms_deg"],
                                      "pitch_deg": rms[k]["pitch_rms_deg"]} for k in DELAYS},
            "trace": res["attitude"]["trace"]}


def summarise(runs: dict, info: dict) -> dict:
    """Gap closure and RMS ratios per drive, per stage and overall (``runs``: one phase's,
    name -> attitude -> :func:`evaluate`'s)."""
    rows = {}
    for name, r in runs.items():
        row = {**info[name]}
        if info[name]["surface"] == "uneven":
            row["gap_db"] = {}
            row["closed"] = {}
            for k in ("5", "10"):
                gap = r["recorded"]["psnr"][k] - r["hold"]["psnr"][k]
                row["gap_db"][k] = gap
                row["closed"][k] = ((r["ground"]["psnr"][k] - r["hold"]["psnr"][k]) / gap
                                    if gap >= 1.0 else None)
            a, h = r["ground"]["attitude_rms"]["10"], r["hold"]["attitude_rms"]["10"]
            row["rms_ratio_t10"] = {q: a[q] / max(h[q], 1e-12) for q in a}
        else:
            row["ground_minus_hold_db"] = {k: r["ground"]["psnr"][k] - r["hold"]["psnr"][k]
                                           for k in r["hold"]["psnr"]}
        rows[name] = row
    uneven = [n for n in rows if rows[n]["surface"] == "uneven"]
    overall = {}
    for group, names in [("all", uneven)] + [
            (s, [n for n in uneven if rows[n]["stage"] == s]) for s in
            ("early", "middle", "late")]:
        if not names:
            continue
        g = {}
        for k in ("5", "10"):
            ps = {a: float(np.mean([runs[n][a]["psnr"][k] for n in names]))
                  for a in ("hold", "ground", "recorded")}
            gap = ps["recorded"] - ps["hold"]
            g[k] = {"psnr": ps, "gap_db": gap,
                    "closed": (ps["ground"] - ps["hold"]) / gap if gap >= 1.0 else None}
        rms = {a: {q: float(np.sqrt(np.mean([runs[n][a]["attitude_rms"]["10"][q] ** 2
                                             for n in names])))
                   for q in ("z_cm", "roll_deg", "pitch_deg")} for a in ("hold", "ground")}
        g["rms_t10"] = rms
        g["rms_ratio_t10"] = {q: rms["ground"][q] / max(rms["hold"][q], 1e-12)
                              for q in rms["hold"]}
        overall[group] = g
    flat = [n for n in rows if rows[n]["surface"] == "flat"]
    if flat:
        overall["flat_worst_ground_minus_hold_db"] = float(min(
            v for n in flat for v in rows[n]["ground_minus_hold_db"].values()))
    return {"per_drive": rows, "summary": overall}


def markdown_table(res: dict) -> str:
    """The docs' table: per stage and overall, PSNR of hold / ground / recorded at t+5 and
    t+10, the share of the gap ground closes, and ground's roll and pitch RMS over hold's."""
    lines = ["| frames scored | stage | PSNR t+5 hold / ground / recorded | closed | PSNR t+10 "
             "hold / ground / recorded | closed | roll, pitch RMS t+10: ground / hold |",
             "|---|---|---|---|---|---|---|"]
    warm = res["settings"]["warm_from"]
    for ph, label in (("all", "all"), ("warm", f"t >= {warm}")):
        s = res["phases"][ph]["summary"]
        for g in ("early", "middle", "late", "all"):
            if g not in s:
                continue
            x = s[g]
            cells = [label, "**all**" if g == "all" else g]
            for k in ("5", "10"):
                p = x[k]["psnr"]
                cells.append(f"{p['hold']:.2f} / {p['ground']:.2f} / {p['recorded']:.2f}")
                c = x[k]["closed"]
                cells.append("gap < 1 dB" if c is None else f"{100 * c:.0f}%")
            r = x["rms_ratio_t10"]
            cells.append(f"{100 * r['roll_deg']:.0f}%, {100 * r['pitch_deg']:.0f}%")
            lines.append("| " + " | ".join(cells) + " |")
    s = res["phases"]["all"]["summary"]
    if "flat_worst_ground_minus_hold_db" in s:
        lines.append("")
        seeds = ", ".join(n.split("-s")[1] for n in res["runs"]["all"] if n.startswith("flat"))
        lines.append(f"Flat worlds (seeds {seeds}): ground minus hold, worst over drives and "
                     f"delays: "
                     f"{s['flat_worst_ground_minus_hold_db']:+.2f} dB.")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=sorted(STAGES),
                    choices=sorted(STAGES))
    ap.add_argument("--flat-seeds", type=int, nargs="*", default=[100, 104],
                    choices=sorted(STAGES))
    ap.add_argument("--work", default=str(ROOT / "data" / "ground_attitude"),
                    help="folder for the generated drives (reused when their settings match)")
    ap.add_argument("--warm-from", type=int, default=20,
                    help="the first frame of the 'warm' rows (memory under the wheels)")
    ap.add_argument("--out", default=str(ROOT / "eval" / "results" / "ground_attitude.json"))
    ap.add_argument("--markdown", metavar="JSON", help="print the docs' table of a results "
                    "file and exit")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if args.markdown:
        import json

        print(markdown_table(json.loads(Path(args.markdown).read_text())), end="")
        return 0
    prov = provenance(argv if argv is not None else sys.argv)
    t0 = time.time()
    made = drives(Path(args.work), args.seeds, args.flat_seeds, not args.no_progress)
    phases = {"all": 0, "warm": args.warm_from}
    runs = {ph: {} for ph in phases}
    info = {}
    traces = {}
    for name, (path, desc) in made.items():
        info[name] = desc
        for ph, start in phases.items():
            if ph == "warm" and desc["surface"] == "flat":
                continue
            models = ("hold", "ground", "recorded") if desc["surface"] == "uneven" else (
                "hold", "ground")
            runs[ph][name] = {}
            for a in models:
                r = evaluate(path, a, start)
                tr = r.pop("trace")
                if ph == "all" and a == "ground":
                    traces[name] = next(iter(tr.values()))
                runs[ph][name][a] = r
                print(f"{name:16s} {ph:4s} {a:9s} PSNR " + " ".join(
                    f"t+{k} {r['psnr'][str(k)]:.2f}" for k in DELAYS), flush=True)
    res = {ph: summarise(runs[ph], {n: info[n] for n in runs[ph]}) for ph in phases}
    prov["data"] = [repo_relative(p) for p, _ in made.values()]
    out = {"provenance": prov, "settings": {"mu": MU, "eta": ETA, "delays": list(DELAYS),
                                            "noise": NOISE, "warm_from": args.warm_from,
                                            "filler": "push-pull (the default)",
                                            "frames": 48, "rate_hz": 16.0, "size": [320, 180]},
           "runs": runs, "phases": res, "ground_trace": traces,
           "seconds": time.time() - t0}
    write_json(args.out, out)
    print(markdown_table(out), end="")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

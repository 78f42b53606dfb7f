"""Writes the measured tables of the README and docs/ from the results files under eval/results/.

Every generated table sits between two markers, in README.md or any page of docs/::

    <!-- results:NAME -->
    ... generated ...
    <!-- /results:NAME -->

and is generated here from its JSON file (never typed by hand), under a line that names the
command, the commit and the machine recorded in that file. A block is generated wherever its
marker appears. ``eval/reproduce.sh`` runs this last.

    python eval/readme_tables.py                              # README.md and docs/*.md
    python eval/readme_tables.py README.md docs/*.md          # the same, named
    python eval/readme_tables.py --check                      # exit 1 if a block is out of date
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import re
import shlex
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "eval" / "results"


def _load(name: str) -> dict:
    path = RESULTS / name
    if not path.is_file():
        raise SystemExit(f"readme_tables: {path.relative_to(ROOT)} is missing; run "
                         "bash eval/reproduce.sh first")
    return json.loads(path.read_text())


def _provenance(d: dict) -> dict:
    return d.get("provenance") or d.get("config", {}).get("provenance") or {}


def _machine_text(m: dict) -> str:
    if not m:
        return "machine not recorded"
    ext = m.get("vector_extensions") or []
    shown = [e for e in ext if e.startswith(("avx512f", "amx_tile", "avx2"))]
    names = {"avx2": "AVX2", "avx512f": "AVX-512", "amx_tile": "AMX"}
    vec = ", ".join(names[e] for e in shown) or "no AVX2"
    ver = m.get("versions", {})
    jax_v = f", jax {ver['jax']}" if "jax" in ver else ""
    return f"{m.get('cpu', '?')}, {m.get('cores', '?')} cores, {vec}{jax_v}"


def _source(d: dict, file: str) -> str:
    p = _provenance(d)
    cmd = " ".join(shlex.quote(a) for a in p.get("command", [])) or "?"
    commit = (p.get("commit") or "?")[:10] + (" (dirty)" if p.get("dirty") else "")
    return (f"_Generated from `eval/results/{file}`, made by `{cmd}` at commit `{commit}` on "
            f"{_machine_text(p.get('machine', {}))}{_load_text(d)}._")


def _load_text(d: dict) -> str:
    """The run's 1-minute load average at its start and end, where the file records them (a
    shared machine's other work shows in wall-clock times, not in page faults)."""
    load = d.get("load_avg") or {}
    if not (load.get("start") and load.get("end")):
        return ""
    return (f"; load average (1 min) {load['start'][0]:.1f} at the start, "
            f"{load['end'][0]:.1f} at the end")


_SCRIPTS: dict[str, Any] = {}


def _script_markdown(script: str, file: str) -> str:
    """``python eval/SCRIPT --markdown FILE``'s table, from the script's own
    ``markdown_table`` run in this interpreter (each script is loaded once: a subprocess per
    table imported jax each time). Importing a script has no side effects (its allocator tuning
    is under ``__main__``)."""
    if script not in _SCRIPTS:
        spec = importlib.util.spec_from_file_location(f"_tables_{Path(script).stem}",
                                                      ROOT / "eval" / script)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        _SCRIPTS[script] = module
    return _SCRIPTS[script].markdown_table(_load(file)).rstrip("\n")


def _script_block(script: str, file: str) -> Callable[[], str]:
    return lambda: _source(_load(file), file) + "\n\n" + _script_markdown(script, file)


def _pending_block(script: str, file: str, entry: str) -> Callable[[], str]:
    """:func:`_script_block`, or a one-line note while the results file is not yet made (a
    study added after the last full run: ``bash eval/reproduce.sh ENTRY`` makes it)."""
    def make() -> str:
        if not (RESULTS / file).is_file():
            return (f"_Not measured yet: `eval/results/{file}` is made by `bash "
                    f"eval/reproduce.sh {entry}`._")
        return _script_block(script, file)()

    return make


def _offline(file: str) -> Callable[[], str]:
    def make() -> str:
        from jaxcomp.evaluation import format_table

        d = _load(file)
        return _source(d, file) + "\n\n" + format_table(d).rstrip("\n")

    return make


# What bench_render.json's "host_malloc" field (jaxcomp._malloc.tune()'s result, before the
# script's imports) says about the allocator the run measured.
HOST_MALLOC = {"tuned": "tuned (`eval/bench_render.py` calls `_malloc.tune()` before its imports)",
               "system": "glibc's defaults (`JAXCOMP_MALLOC=system`)",
               "unsupported": "not glibc (nothing tuned)"}


def _host_memory() -> str:
    """The 1280x720 pixel-rule rows at gamma 1e-5 of the tuned and the system-malloc runs: wall
    time and its ratio to the numpy floor, and what the allocator changes whatever the load
    (minor page faults, system and total CPU time per call), with each run's load averages."""
    files = ("bench_render.json", "bench_render_system_malloc.json")
    runs = [_load(f) for f in files]
    made = []
    for f, d in zip(files, runs, strict=True):
        p = _provenance(d)
        cmd = " ".join(shlex.quote(x) for x in p.get("command", [])) or "?"
        made.append(f"`eval/results/{f}` (made by `{cmd}` at commit "
                    f"`{(p.get('commit') or '?')[:10]}`)")
    made = " and ".join(made)
    lines = [f"_Generated from {made}, on "
             f"{_machine_text(_provenance(runs[0]).get('machine', {}))}._", "",
             "| host allocator | pass | ms (median) | × floor | minor page faults per call "
             "| system CPU ms per call | CPU ms per call | compile s | peak RSS of the benchmark "
             "| load average (1 min), start → end |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for file, d in zip(files, runs, strict=True):
        label = HOST_MALLOC.get(d.get("host_malloc"), f"`{d.get('host_malloc')}`")
        size = next(s for s in d["sizes"] if (s["width"], s["height"]) == (1280, 720))
        rows = {r["pass"]: r for r in size["settings"]
                if r["radius"] == "pixel" and r["gamma"] == 1e-5}
        load = d.get("load_avg", {})
        load_text = (f"{load['start'][0]:.1f} → {load['end'][0]:.1f}"
                     if load.get("start") and load.get("end") else "–")
        rss = f"{d['max_rss_mib'] / 1024:.1f} GiB"
        for i, (key, name) in enumerate((("fwd", "forward"), ("fwd+bwd", "forward+backward"))):
            r = rows[key]
            head = (f"{label}, `{file}`", rss, load_text) if i == 0 else ("", "", "")
            lines.append(f"| {head[0]} | {name} | {r['ms']:.1f} | {r['ratio_to_floor']:.2f} | "
                         f"{r['minflt_per_call']:,.0f} | {r['sys_ms_per_call']:.1f} | "
                         f"{r['cpu_ms_per_call']:.0f} | {r['compile_s']:.1f} | {head[1]} | "
                         f"{head[2]} |")
    return "\n".join(lines)


def _bench_render() -> str:
    """bench_render.py's own table, and the run's verdict on the CPU targets (its "target"
    field: 1280x720, gamma 1e-5, the pixel rule; ratio of the medians to the numpy floor)."""
    file = "bench_render.json"
    d = _load(file)
    t = d["target"]["ratio_to_floor"]
    verdict = lambda ok: "met" if ok else "not met"  # noqa: E731
    return (_source(d, file) + "\n\n" + _script_markdown("bench_render.py", file) + "\n\n"
            f"Targets in this run (1280×720, γ = 1e-5, pixel rule, ratio of the medians): "
            f"forward {t['fwd']:.2f}× the floor (≤ 3: {verdict(t['fwd_ok'])}), "
            f"forward+backward {t['fwd_bwd']:.2f}× (≤ 6: {verdict(t['fwd_bwd_ok'])}).")


def _compensate() -> str:
    file = "bench_render.json"
    d = _load(file)
    lines = [_source(d, file), "", "| size | future frames | ms per call (median) | "
             "ms per frame | compile s |", "|---|---:|---:|---:|---:|"]
    for s in d["sizes"]:
        for c in s.get("compensate", []):
            lines.append(f"| {s['width']}×{s['height']} | {c['n_future']} | {c['ms']:.1f} | "
                         f"{c['ms_per_frame']:.1f} | {c['compile_s']:.1f} |")
    return "\n".join(lines)


def _demo() -> str:
    file = "demo/demo.json"
    d = _load(file)
    s, m, t, st, g = d["settings"], d["metrics"], d["timing"], d["stream"], d["graph"]
    fmt = lambda v, spec: "–" if v is None else format(v, spec)  # noqa: E731
    hf = g["hole_fill"]
    fill = {"push-pull": "push-pull",
            "shipped": f"the shipped `{hf.get('model')}` network"}.get(hf["source"],
                                                                        f"`{hf['source']}`")
    lines = [_source(d, file), "",
             f"Stage {s['stage']}, {s['width']}×{s['height']}, {s['delay_ms']:g} ms delay, skip "
             f"{s['skip']}, odometry {st['odometry']['delay_ms']:g} ms behind; {st['ticks']} "
             f"ticks at {s['display_hz']:g} Hz from the first arrival "
             f"({st['received_frames_shown']} received frames, horizon "
             f"{st['horizon_ms']['min']:.0f}–{st['horizon_ms']['max']:.0f} ms). Depth "
             f"{g['depth']['source']}, hole filler {fill}, μ = {g['mu']:g}, η = {g['eta']:g} "
             f"(the world drives with {s['true_mu']:g}, {s['true_eta']:g}). Compile "
             f"{t['compile_s']:.1f} s, display stage {fmt(t['call_ms_median'], '.1f')} ms per "
             f"tick, receiver {fmt(t['receiver_ms_median'], '.1f')} ms per arrived frame, "
             f"{t['total_s']:.0f} s in all (with rendering the drive).", "",
             "| shown at each tick | PSNR dB | SSIM | MS-SSIM |", "|---|---:|---:|---:|"]
    for key, label in (("compensated", "ours: jaxcomp compensated"),
                       ("received", "last: the delayed frame"),
                       ("cs", "cs: crop-and-scale of the delayed frame")):
        r = m[key]
        lines.append(f"| {label} | {fmt(r['psnr'], '.2f')} | {fmt(r['ssim'], '.3f')} | "
                     f"{fmt(r['ms_ssim'], '.3f')} |")
    return "\n".join(lines)


def _bench_graph(file: str) -> Callable[[], str]:
    """``jaxcomp bench --out``'s JSON as its own text table (jaxcomp.apps.bench.format_table)."""
    def make() -> str:
        from jaxcomp.apps.bench import format_table

        d = _load(file)
        return _source(d, file) + "\n\n```text\n" + format_table(d).rstrip("\n") + "\n```"

    return make


# The same measurements on the two CPUs this project's sessions have run on: (file here, file
# there). The second of each pair is a copy of the file the first one replaced, made at its own
# commit (named in the table's line) by the same script.
MACHINE_PAIRS = {"realtime": ("runtime_realtime.json", "runtime_realtime_xeon.json"),
                 "graph": ("bench_graph.json", "bench_graph_xeon.json"),
                 "depth": ("bench_depth.json", "bench_depth_xeon.json")}


def _depth_ratio(d: dict, size: str, attention: str) -> str:
    """torch (``attention``) over flax with XLA's einsums for the whole model at ``size``, as
    eval/bench_depth.py records it in the torch row (``torch_over_flax_time``). The einsums
    are what ``ViTConfig.attention="auto"`` takes on CPU now; both files were made when it
    took the C++ fused kernel, removed since (dd0779c), whose ratio they record too."""
    row = next(r for r in d["rows"] if r["size"] == size and r["part"] == "all"
               and r["framework"] != "flax-jit" and r.get("attn_implementation") == attention
               and r.get("dtype", "float32") == "float32" and not r.get("variant"))
    return f"{row['torch_over_flax_time']['flax-jit (einsum)']:.2f}"


def _graph_ms(d: dict, w: int, h: int) -> float:
    """``compensate``'s median [ms] at ``w`` x ``h`` in a ``jaxcomp bench`` JSON."""
    return next(s for s in d["sizes"] if (s["width"], s["height"]) == (w, h))["compensate"][
        "median_ms"]


def _machines() -> str:
    """Key numbers of the realtime run, the graph and the depth network on both CPUs."""
    runs = {k: tuple(_load(f) for f in files) for k, files in MACHINE_PAIRS.items()}
    cols = []
    for i in range(2):
        ps = [_provenance(runs[k][i]) for k in MACHINE_PAIRS]
        commits = ", ".join(f"`{(p.get('commit') or '?')[:7]}`" for p in ps)
        files = ", ".join(f"`eval/results/{MACHINE_PAIRS[k][i]}`" for k in MACHINE_PAIRS)
        cols.append((_machine_text(ps[0].get("machine", {})), files, commits))
    lines = [f"_Generated from {cols[0][1]} (commits {cols[0][2]}) and {cols[1][1]} (commits "
             f"{cols[1][2]})._", "",
             f"| measure | {cols[0][0]} | {cols[1][0]} |", "|---|---:|---:|"]

    def row(label: str, pair: str, f: Callable[[dict], str]) -> None:
        lines.append(f"| {label} | " + " | ".join(f(d) for d in runs[pair]) + " |")

    row("realtime 320×180: ticks dropped or late (target ≤ 1%)", "realtime",
        lambda d: f"{100 * d['targets']['dropped_or_late_fraction']:.2f}%")
    row("realtime 320×180: tick → emitted frame p95 ms (target < 33)", "realtime",
        lambda d: f"{d['targets']['latency_p95_ms']:.1f}")
    row("realtime 320×180: display stage alone, idle, median ms", "realtime",
        lambda d: f"{d['idle_graph_ms']['display_median']:.1f}")
    for w, h in ((320, 180), (1280, 720)):
        row(f"`compensate` {w}×{h}, median ms", "graph",
            lambda d, w=w, h=h: f"{_graph_ms(d, w, h):.1f}")
    row("`compensate` / render at 1280×720 (target ≤ 1.25)", "graph",
        lambda d: f"{d['target']['compensate_over_render']:.2f}")
    for size in ("518x924", "518x518"):
        label = size.replace("x", "×")
        row(f"depth network {label}: torch sdpa / flax einsums (goal ≥ 1)", "depth",
            lambda d, size=size: _depth_ratio(d, size, "sdpa"))
        row(f"depth network {label}: torch eager / flax einsums", "depth",
            lambda d, size=size: _depth_ratio(d, size, "eager"))
    return "\n".join(lines)


# The short comparison runs of the learned filler (issue 13), in the README's order.
INPAINT_RUNS = (
    ("base", "L1, whole image"), ("holes", "L1, holes only"),
    ("msssim", "MS-SSIM, holes only"), ("l1msssim", "L1 + MS-SSIM, holes only"),
    ("band4", "L1, holes only, 4 px band"), ("joint", "L1, holes only, γ learned"),
    ("cont", "L1, holes only: 300 more steps from `holes`"),
    ("frozen", "the same, encoder frozen"),
)


def _inpaint_compare() -> str:
    """One row per short run: its settings, the trained filler's all-stage PSNR and hole PSNR
    at each delay, and the same run's Telea and push-pull for reference."""
    lines, files = [], []
    for name, label in INPAINT_RUNS:
        file = f"inpaint_cmp_{name}.json"
        if not (RESULTS / file).is_file():
            continue
        d = _load(file)
        rows = [r for r in d["table"]["results"] if r["stage"] == "all"]
        net = d["train"]["method"]
        by = {(r["method"], r["delay"]): r for r in rows}
        delays = sorted({r["delay"] for r in rows})
        if not lines:
            head = ["run", "settings", "γ"] + [f"{m} t+{k}" for k in delays
                                               for m in ("PSNR", "hole PSNR")]
            lines = ["| " + " | ".join(head) + " |", "|---|---|---:|" + "---:|" * (2 * len(delays))]
            ref = {m: by for m in ("telea", "push-pull")}
            for m in ("telea", "push-pull"):
                cells = [f"{ref[m][(m, k)][c]:.2f}" for k in delays for c in ("psnr", "psnr_holes")]
                lines.append("| " + " | ".join([m, "(classical, same frames)", "–", *cells]) + " |")
        cells = [f"{by[(net, k)][c]:.2f}" for k in delays for c in ("psnr", "psnr_holes")]
        lines.append("| " + " | ".join([f"`{name}`", label, f"{d['train']['gamma']:.2g}", *cells])
                     + " |")
        files.append(file)
    if not files:
        raise SystemExit("readme_tables: no eval/results/inpaint_cmp_*.json; run bash "
                         "eval/reproduce.sh inpaint_cmp first")
    d0 = _load(files[0])
    p = _provenance(d0)
    commits = sorted({(_provenance(_load(f)).get("commit") or "?")[:10] for f in files})
    head = (f"_Generated from `eval/results/inpaint_cmp_*.json` ({len(files)} files), made by "
            f"`eval/inpaint_table.py --steps 300 --batch 8 --eval-seeds 100 101 102 103 "
            f"--stride 2 --name cmp-RUN ...` (each file records its own command) at commit "
            f"`{', '.join(commits)}` on {_machine_text(p.get('machine', {}))}._")
    return head + "\n\n" + "\n".join(lines)


def _glance() -> str:
    """The README's "results at a glance": one row per headline result, each linking to the
    docs page that has the full table (the links are relative to the README)."""
    off, kin = _load("offline_synth.json"), _load("offline_synth_kinematics.json")
    inp, dyn, rt = (_load("inpaint_table.json"), _load("dynamics_terrains.json"),
                    _load("runtime_realtime.json"))
    sel = _load("filler_select.json")
    grd = _load("ground_attitude.json")

    def closed(phase: str) -> str:
        x = grd["phases"][phase]["summary"]["all"]
        return " / ".join("gap < 1 dB" if x[k]["closed"] is None else
                          f"{100 * x[k]['closed']:.0f}%" for k in ("5", "10"))

    def offline(d: dict, method: str, k: int) -> float:
        return next(r["psnr"] for r in d["results"] if r["stage"] == "all"
                    and r["method"] == method and r["delay"] == k)

    def pair(d: dict, method: str) -> str:
        return f"{offline(d, method, 5):.2f} / {offline(d, method, 10):.2f}"

    rows_inp = {(r["method"], r["delay"]): r for r in inp["table"]["results"]
                if r["stage"] == "all"}
    net = inp["train"]["method"]

    def holes(method: str) -> str:
        return " / ".join(f"{rows_inp[(method, k)]['psnr_holes']:.2f}" for k in (5, 10))

    real = {(r["method"], r["delay"]): r["psnr"] for r in sel["real"]["results"]
            if r["stage"] == "all"}
    real_delays = sorted({k for _, k in real})

    def real_row(method: str) -> str:
        return " / ".join(f"{real[(method, k)]:.2f}" for k in real_delays)

    cands = " ".join(f"{c['real_name']} {real_row(c['real_name'])}," for c in sel["candidates"])
    shipped_real = sel["shipped_before"]["real"]["method"]
    default = sel["decision"]["default"]
    fill = (off["config"].get("filler") or {}).get("source", "?")
    fill = {"shipped": "the shipped network", "push-pull": "push-pull"}.get(fill, fill)
    fit = dyn["recovery"]["photometric+imu-b12"]
    gains = "; ".join(f"{name} {fit[name]['mu']:.3f} / {fit[name]['eta']:.3f} (truth "
                      f"{t['mu']:g} / {t['eta']:g})" for name, t in dyn["terrains"].items())
    stream = rt["realtime"]["stream"]
    ticks = stream["ticks"]
    bad = stream["dropped_ticks"] + stream["late_ticks"]
    machine = _provenance(rt).get("machine", {})
    lines = [
        "_Generated from `eval/results/offline_synth.json`, `offline_synth_kinematics.json`, "
        "`inpaint_table.json`, `filler_select.json`, `dynamics_terrains.json`, "
        "`ground_attitude.json` and `runtime_realtime.json`; each linked page names the "
        "command, commit and machine of its table._", "",
        "| result | measured | details |", "|---|---|---|",
        f"| PSNR at t+5 / t+10 [dB], held-out synthetic drives, recorded poses (Table III) | "
        f"ours {pair(off, 'ours')} (holes filled by {fill}; by push-pull "
        f"{pair(off, 'ours-pushpull')}), last frame {pair(off, 'last')}, crop-and-scale "
        f"{pair(off, 'cs')} | [evaluation](docs/evaluation.md#results-on-synthetic-data) |",
        f"| the same, poses rolled out from the commands with μ = η = 1 | ours "
        f"{pair(kin, 'ours')}, last frame {pair(kin, 'last')} | "
        f"[evaluation](docs/evaluation.md#results-on-synthetic-data) |",
        f"| hole PSNR at t+5 / t+10 [dB] of the fillers on held-out synthetic drives (Table II) "
        f"| the shipped network (opt-in: `--inpaint shipped`) "
        f"{holes(net)}, Telea {holes('telea')}, push-pull {holes('push-pull')} | "
        f"[learning](docs/learning.md#table-ii-on-held-out-synthetic-drives) |",
        f"| PSNR at k = {' / '.join(map(str, real_delays))} frames [dB] of the fillers on real "
        f"images none was trained on (TUM RGB-D teddy, CC BY 4.0) | push-pull "
        f"{real_row('push-pull')}, Telea {real_row('telea')}, {cands} the shipped network "
        f"{real_row(shipped_real)}; default filler: **{default}** | "
        f"[learning](docs/learning.md#on-real-images-a-filler-that-does-no-harm) |",
        f"| share of the PSNR gap between held and recorded attitude that `--attitude ground` "
        f"closes at t+5 / t+10, held-out uneven synthetic drives, poses from the commands | all "
        f"frames {closed('all')}; after the memory's first "
        f"{grd['settings']['warm_from']} frames {closed('warm')}; flat worlds, ground − hold "
        f"at worst {grd['phases']['all']['summary']['flat_worst_ground_minus_hold_db']:+.2f} "
        f"dB (not the default) | "
        f"[learning](docs/learning.md#the-ground-under-the-wheels---attitude-ground) |",
        f"| slip gains μ / η learned from future frames (`--attitude recorded --batch 12`) | "
        f"{gains} | [learning](docs/learning.md#two-terrains-held-out-drives) |",
        f"| live runtime, 320×180 at 30 Hz on the wall clock, 250 ms / skip 5 | {bad} of {ticks} "
        f"ticks dropped or late, tick → frame p95 {rt['targets']['latency_p95_ms']:.1f} ms "
        f"({_machine_text(machine)}) | [performance](docs/performance.md#the-live-runtime) |",
    ]
    return "\n".join(lines)


BLOCKS: dict[str, Callable[[], str]] = {
    "glance": _glance,
    "footprint": _script_block("footprint.py", "footprint.json"),
    "pinholes": _script_block("pinholes.py", "pinholes.json"),
    "ground_attitude": _script_block("ground_attitude.py", "ground_attitude.json"),
    "ground_dynamics": _script_block("ground_dynamics.py", "ground_dynamics.json"),
    "decomp_node": _pending_block("decomp_node.py", "decomp_node.json", "decomp_node"),
    "depth_fill": _script_block("depth_fill.py", "depth_fill.json"),
    "bench_depth": _script_block("bench_depth.py", "bench_depth.json"),
    "bench_depth_attention": _script_block("bench_depth.py", "bench_depth_attention.json"),
    "depth_learns": _script_block("depth_learns.py", "depth_learns.json"),
    "offline_synth": _offline("offline_synth.json"),
    "offline_synth_kinematics": _offline("offline_synth_kinematics.json"),
    "bench_render": _bench_render,
    "host_memory": _host_memory,
    "compensate": _compensate,
    "demo": _demo,
    "dynamics_grid": _script_block("dynamics_fit.py", "dynamics_grid.json"),
    "dynamics_grid_lbfgs": _script_block("dynamics_fit.py", "dynamics_grid_lbfgs.json"),
    "dynamics_terrains": _script_block("dynamics_fit.py", "dynamics_terrains.json"),
    "dynamics_e2e": _script_block("dynamics_fit.py", "dynamics_e2e.json"),
    "dynamics_split": _script_block("dynamics_split.py", "dynamics_split.json"),
    "dynamics_online": _script_block("dynamics_online.py", "dynamics_online.json"),
    "inpaint_table": _script_block("inpaint_table.py", "inpaint_table.json"),
    "inpaint_compare": _inpaint_compare,
    "filler_direct": _script_block("inpaint_table.py", "filler_direct.json"),
    "filler_refine": _script_block("inpaint_table.py", "filler_refine.json"),
    "filler_select": _script_block("filler_select.py", "filler_select.json"),
    "offline_teddy": _offline("offline_teddy.json"),
    "bench_inpaint": _script_block("bench_inpaint.py", "bench_inpaint.json"),
    "runtime_realtime": _script_block("runtime_realtime.py", "runtime_realtime.json"),
    "bench_graph": _bench_graph("bench_graph.json"),
    "bench_ground": _bench_graph("bench_ground.json"),
    "runtime_realtime_ground": _script_block("runtime_realtime.py",
                                             "runtime_realtime_ground.json"),
    "bench_graph_pushpull": _bench_graph("bench_graph_pushpull.json"),
    "bench_graph_depthnet": _bench_graph("bench_graph_depthnet.json"),
    "bench_graph_depthnet280": _bench_graph("bench_graph_depthnet280.json"),
    "machines": _machines,
    "test_times": _script_block("test_times.py", "test_times.json"),
}

_BLOCK = re.compile(
    r"(<!-- results:(?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /results:(?P=name) -->)", re.S)


def render(text: str) -> tuple[str, list[str]]:
    """``text`` with every results block regenerated, and the names of the blocks."""
    names: list[str] = []

    def sub(m: re.Match) -> str:
        name = m.group("name")
        if name not in BLOCKS:
            raise SystemExit(f"readme_tables: unknown block {name!r} (known: {', '.join(BLOCKS)})")
        names.append(name)
        return f"{m.group(1)}{BLOCKS[name]()}\n{m.group(4)}"

    return _BLOCK.sub(sub, text), names


def default_files() -> list[Path]:
    """README.md and every page of docs/, the files whose blocks this script keeps."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", type=Path, nargs="*",
                    help="Markdown files to regenerate (default: README.md and docs/*.md)")
    ap.add_argument("--check", action="store_true", help="only report blocks out of date")
    args = ap.parse_args(argv)
    files = args.files or default_files()
    stale = []
    for path in files:
        old = path.read_text()
        new, names = render(old)
        if args.check:
            if new != old:
                stale.append(path)
            continue
        if new != old:
            from jaxcomp._io import atomic_write_bytes

            atomic_write_bytes(path, new.encode())
        print(f"{path}: {len(names)} results blocks ({', '.join(names)})", file=sys.stderr)
    if stale:
        print(f"results tables out of date in {', '.join(map(str, stale))}; run python "
              f"eval/readme_tables.py {' '.join(map(str, files))}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

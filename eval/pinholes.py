"""The render's own holes (issue 23): the source-view footprint against the display-pose cover.

Rows are the footprint rule at each display pose (``PipelineConfig.cover``):

* ``none``: the rule before issue 23, each sphere keeps its source-view radius (the "pixel"
  rule, s = 0.7 source pixels) at every display pose, with that rule's scatter tiers;
* ``none, unclipped``: the same spheres in 12 px blocks for all (no tier can overflow): what the
  footprint alone leaves open, without the tiers' capacity;
* ``neighbors``: the default, Eq. (F1) of :func:`jaxcomp.render.cover_radii`: each sphere
  grows at each display pose to cover the gaps to its source-grid neighbours on its surface;
* ``neighbors, unclipped``: the same in 12 px blocks: what (F1) leaves open by itself.

Parts (each recorded in the JSON):

1. **planes**: a textured plane before the synthetic world's wide camera (320x180, 100 degrees
   across), fronto-parallel at 1 m, tilted 40 degrees, or the ground 0.5 m below the camera;
   the display drives d metres forward along the optical axis (magnification 1 / (1 - d) at
   1 m). It sees only points the source saw, so every pixel whose ray meets the plane where the
   source kept it must be covered: the hole fraction there, and the clipped spheres (overflow:
   footprints beyond the scatter tiers, or (sphere, tile) pairs beyond the tiled lowering's
   capacity, which the planes also run).
2. **drives**: held-out synthetic drives (stages x ``--seeds``, 320x180 at 16 Hz, exact depth
   and the recorded poses), frame t rendered at the poses of t + k (``--ks``, default 5 and
   10): hole area; see-through area (covered pixels whose render depth is over 1.25x the true
   depth + 5 cm: a far surface showing through a gap in a near one, which the hole mask misses);
   full-image PSNR with push-pull (the default filler) and with the shipped network (where the
   package ships one); hole PSNR (each row's own holes,
   filled by each filler); PSNR on the ``none`` row's holes (the same pixels for every row:
   what the renders and the fillers make of them). Means over frames per stage, then over
   stages; every PSNR capped at 100 dB. Writes ``pinholes_raw.png``: the raw renders (holes
   magenta) of the frame where ``neighbors`` closes the most of ``none``'s holes.
3. **demo**: ``jaxcomp demo`` (its defaults: middle stage, seed 7, 250 ms, skip 5, the default
   filler) with ``cover`` none and neighbors, through the live runtime. Writes
   ``pinholes_demo.png`` (per grid tick: compensated before | after | ground truth) and
   ``pinholes_demo_crop.png`` (the 128x96 px window with the most isolated pixels that
   differ between the two, 3x, nearest),
   beside the JSON.
4. **bench**: the graph's render stage (:func:`jaxcomp.pipeline.render_frames`: lift, radii,
   rasterizer) of bench_render's frame and moved pose, forward and forward+backward (in gamma
   and the display pose), at 320x180 and 1280x720, ``none`` and ``neighbors`` timed in
   interleaved rounds (median and minimum, and their ratios).

    python eval/pinholes.py                     # ~6 min on 2 CPU cores
    python eval/pinholes.py --seeds 100 --stages middle --no-demo --no-bench --out /tmp/p.json
    python eval/pinholes.py --markdown eval/results/pinholes.json   # the docs' table

With no arguments it writes eval/results/pinholes.json (and the two PNGs beside it).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import sys
import tempfile
import time
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxcomp import graph, metrics, pipeline
from jaxcomp._io import atomic_write_bytes, provenance, write_json
from jaxcomp.data import synth
from jaxcomp.domains import parse_floats, parse_ints, parse_size
from jaxcomp.evaluation.config import PSNR_CAP
from jaxcomp.evaluation.report import add_output_arguments, script_main
from jaxcomp.evaluation.synthetic import EXACT_FILL, STAGES, EvalSpec, make_clips

RULES = (("none", {"cover": "none"}),
         ("none, unclipped", {"cover": "none", "window": 12}),
         ("neighbors", {"cover": "neighbors"}),
         ("neighbors, unclipped", {"cover": "neighbors", "window": 12}))
# The planes also run the tiled lowering (the default off the CPU): its tiles' capacity.
PLANE_RULES = RULES + (("none, tiled", {"cover": "none", "lowering": "tiled"}),
                       ("neighbors, tiled", {"cover": "neighbors", "lowering": "tiled"}))
PLANES = ("fronto 1 m", "tilted 40 deg", "ground 0.5 m")
SEE_THROUGH = (1.25, 0.05)  # render depth > 1.25 x true depth + 5 cm
RATE_HZ = 16.0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--stages", default=",".join(STAGES))
    p.add_argument("--seeds", type=parse_ints, default="100,101,102,103,104,105",
                   help="held-out drive seeds per stage")
    p.add_argument("--t-starts", type=parse_ints, default="0,8,16", help="source frames t")
    p.add_argument("--ks", type=parse_ints, default="5,10", help="offsets k (16 Hz)")
    p.add_argument("--forward", type=parse_floats, default="0.2,0.333,0.5,0.6,0.667",
                   help="planes: display forward distances d [m]")
    p.add_argument("--bench-sizes", nargs="+", type=parse_size,
                   default=[(320, 180), (1280, 720)], metavar="WxH")
    p.add_argument("--repeats", type=int, default=9, help="bench: interleaved rounds")
    p.add_argument("--no-demo", action="store_true")
    p.add_argument("--no-bench", action="store_true")
    p.add_argument("--no-net", action="store_true", help="drives: push-pull only")
    add_output_arguments(p, "eval/results/pinholes.json")
    return p


def _config(h: int, w: int, **rule) -> pipeline.PipelineConfig:
    return pipeline.PipelineConfig(height=h, width=w, depth_fill=EXACT_FILL, hole_fill="none",
                                   **rule)


# ------------------------------------------------------------------------------------ planes
def _plane(kind: str, h: int, w: int, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(n, c, max depth) of the plane n.X = c in the source camera frame (OpenCV axes)."""
    if kind == "fronto 1 m":
        return np.array([0.0, 0.0, 1.0]), 1.0, 10.0
    if kind == "tilted 40 deg":  # the top rows nearer (0.85 m), the bottom ones 3.3 m away
        a = np.deg2rad(40.0)
        return np.array([0.0, -np.sin(a), np.cos(a)]), 1.0, 10.0
    return np.array([0.0, 1.0, 0.0]), 0.5, 10.0  # the ground, y = 0.5 m (y down)


def _ray_hits(n, c, K, h, w, origin_z: float):
    """Depth s of every pixel's ray (rx, ry, 1) from (0, 0, origin_z) to the plane, or 0."""
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    rx, ry = (uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1]
    den = n[0] * rx + n[1] * ry + n[2]
    s = (c - n[2] * origin_z) / np.where(np.abs(den) > 1e-9, den, np.nan)
    return np.where(np.isfinite(s) & (s > 0), s, 0.0), rx, ry


_render_frames = jax.jit(pipeline.render_frames, static_argnums=1)


def plane_rows(forward: list[float]) -> dict:
    """Part 1: hole fraction in the region that must be covered, per plane, d and rule."""
    h, w = 180, 320
    K = np.asarray(synth.synth_intrinsics(w, h), np.float64)
    rgb = np.random.default_rng(0).uniform(0.2, 0.8, (h, w, 3)).astype(np.float32)
    params = pipeline.default_params()
    out: dict = {"size": [w, h], "forward_m": list(forward), "planes": {}}
    for kind in PLANES:
        n, c, max_depth = _plane(kind, h, w, K)
        depth, _, _ = _ray_hits(n, c, K, h, w, 0.0)
        keep = (depth > 0) & (depth <= max_depth)
        depth = np.where(keep, depth, 0.0).astype(np.float32)
        regions, poses = [], []
        for d in forward:
            # The display pixel's ray from (0, 0, d) meets the plane at X; it must be covered
            # where the source saw X (inside its image by 2 px, and kept there).
            s, rx, ry = _ray_hits(n, c, K, h, w, d)
            X = np.stack([s * rx, s * ry, s + d], -1)
            z = np.where(s > 0, X[..., 2], 1.0)
            us, vs = K[0, 0] * X[..., 0] / z + K[0, 2], K[1, 1] * X[..., 1] / z + K[1, 2]
            inside = (s > 0) & (us >= 2) & (us <= w - 3) & (vs >= 2) & (vs <= h - 3)
            ui = np.clip(np.rint(us), 0, w - 1).astype(int)
            vi = np.clip(np.rint(vs), 0, h - 1).astype(int)
            regions.append(inside & keep[vi, ui] & (X[..., 2] <= max_depth - 0.1))
            T = np.eye(4, dtype=np.float32)
            T[2, 3] = d
            poses.append(T)
        rows = {}
        for name, rule in PLANE_RULES:
            cfg = _config(h, w, **rule)
            res = _render_frames(params, cfg, jnp.asarray(rgb), jnp.asarray(depth),
                                 jnp.asarray(keep), jnp.asarray(K, jnp.float32), jnp.eye(4),
                                 jnp.asarray(np.stack(poses)))
            holes = np.asarray(res.holes)
            rows[name] = {"holes_pct": [float(100 * holes[i][r].mean())
                                        for i, r in enumerate(regions)],
                          "overflow": [int(x) for x in np.asarray(res.overflow)]}
        m = [float(c / max(c - d, 1e-9)) if kind == "fronto 1 m" else None for d in forward]
        out["planes"][kind] = {"magnification_at_1m": m, "rows": rows,
                               "region_px": [int(r.sum()) for r in regions]}
    return out


# ------------------------------------------------------------------------------------ drives
def _fillers(no_net: bool):
    """The shipped network (None without one, or with ``--no-net``) and its description."""
    if no_net or graph.shipped_inpainter_path() is None:
        return None, None
    inp = graph.resolve_inpainter("shipped")
    return inp, graph.describe_filler("shipped", inp)


def _psnr_in(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> float | None:
    if not mask.any():
        return None
    return float(min(PSNR_CAP, float(metrics.psnr(pred, gt, mask=mask))))


def _mean(values) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.mean(v)) if v else None


def drive_rows(stages, seeds, t_starts, ks, no_net: bool, progress: bool) -> dict:
    """Part 2: hole area, see-through, PSNR and hole PSNR on the synthetic drives."""
    spec = EvalSpec(stages=tuple(stages), seeds=tuple(seeds), width=320, height=180,
                    rate_hz=RATE_HZ, t_starts=tuple(t_starts), ks=tuple(ks))
    clips = make_clips(spec, progress=progress)
    h, w = spec.height, spec.width
    params = pipeline.default_params()
    inp, filler = _fillers(no_net)
    push_pull = jax.jit(pipeline.fill_holes, static_argnums=0)
    pp_cfg = dataclasses.replace(_config(h, w), hole_fill="push_pull")
    if inp is not None:
        net_cfg, net_params = graph.with_filler(pp_cfg, params, inp)
        net_fill = jax.jit(pipeline.fill_holes, static_argnums=0)
    fills = ["push_pull"] + (["net"] if inp is not None else [])
    keys = ["holes_pct", "see_through_pct", "overflow"] + [
        f"{m}_{f}" for f in fills for m in ("psnr", "psnr_holes", "psnr_ref_holes")]
    per: dict = {name: {st: {str(k): {key: [] for key in keys} for k in ks} for st in stages}
                 for name, _ in RULES}
    ks_arr = np.asarray(ks)
    shown = {"extra_holes": -1}  # the render where (F1) closes the most holes, for the figure
    for clip in clips:
        for t in t_starts:
            gt = np.stack([clip.rgb[t + k] for k in ks]).astype(np.float32) / 255.0
            true_depth = np.stack([np.where(clip.depth[t + k] > 0, clip.depth[t + k],
                                            EXACT_FILL.far_depth) for k in ks])
            rgb_t = jnp.asarray(clip.rgb[t], jnp.float32) / 255.0
            ref_holes = None
            raws = {}
            for name, rule in RULES:
                res, info = pipeline.compensate(
                    params, _config(h, w, **rule), clip.rgb[t], clip.depth[t], clip.K,
                    clip.poses[t], pipeline.PoseTarget(clip.poses[t + ks_arr]),
                    return_info=True)
                holes = np.asarray(res.holes)
                ref_holes = holes if ref_holes is None else ref_holes
                depth = np.asarray(info.depth)
                filled = {"push_pull": np.asarray(push_pull(pp_cfg, res.images, res.holes))}
                if inp is not None:
                    filled["net"] = np.asarray(net_fill(net_cfg, res.images, res.holes,
                                                        net_params, rgb_t))
                raws[name] = (np.asarray(res.images), holes)
                a, b = SEE_THROUGH
                see = ~holes & (depth > a * true_depth + b)
                for j, k in enumerate(ks):
                    cell = per[name][clip.stage][str(k)]
                    cell["holes_pct"].append(100 * float(holes[j].mean()))
                    cell["see_through_pct"].append(100 * float(see[j].mean()))
                    cell["overflow"].append(int(np.asarray(info.overflow)[j]))
                    for f, img in filled.items():
                        img = np.clip(img[j], 0.0, 1.0)
                        full = _psnr_in(img, gt[j], np.ones(holes[j].shape, bool))
                        cell[f"psnr_{f}"].append(full)
                        cell[f"psnr_holes_{f}"].append(_psnr_in(img, gt[j], holes[j]))
                        cell[f"psnr_ref_holes_{f}"].append(_psnr_in(img, gt[j], ref_holes[j]))
            extra = (raws["none"][1] & ~raws["neighbors"][1]).sum(axis=(1, 2))
            j = int(np.argmax(extra))
            if extra[j] > shown["extra_holes"]:
                shown = {"extra_holes": int(extra[j]), "stage": clip.stage, "seed": clip.seed,
                         "t": int(t), "k": int(ks[j]),
                         "panels": [raws["none"][0][j], raws["none"][1][j],
                                    raws["neighbors"][0][j], raws["neighbors"][1][j], gt[j]]}
    rows = {}
    for name, _ in RULES:
        stage_means = {st: {str(k): {key: _mean(v) for key, v in per[name][st][str(k)].items()}
                            for k in ks} for st in stages}
        mean_k = {str(k): {key: _mean([stage_means[st][str(k)][key] for st in stages])
                           for key in keys} for k in ks}
        worst = {str(k): max(max(per[name][st][str(k)]["overflow"]) for st in stages)
                 for k in ks}
        rows[name] = {"stages": stage_means, "mean": mean_k, "overflow_max": worst}
    return {"spec": spec.to_json(), "filler": filler, "fills": fills, "see_through": {
        "factor": SEE_THROUGH[0], "offset_m": SEE_THROUGH[1]}, "rows": rows,
        "spheres_per_frame": h * w}, shown


def _write_png(path: Path, rgb: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise SystemExit(f"pinholes: cannot encode {path}")
    atomic_write_bytes(path, buf.tobytes())


def _densest_window(mask: np.ndarray, cw: int, ch: int) -> tuple[int, int, float]:
    """(y, x, count) of the cw x ch window of ``mask`` with the most True pixels."""
    h, w = mask.shape
    s = cv2.boxFilter(mask.astype(np.float64), -1, (cw, ch), normalize=False, anchor=(0, 0),
                      borderType=cv2.BORDER_CONSTANT)[:h - ch + 1, :w - cw + 1]
    y, x = np.unravel_index(int(np.argmax(s)), s.shape)
    return int(y), int(x), float(s[y, x])


def raw_figure(shown: dict, path: Path) -> dict:
    """The raw renders (holes magenta) of the drive frame where (F1) closes the most holes:
    ``none`` | ``neighbors`` | the true frame, whole, and the 128 x 96 window with the most
    closed holes at 2.5x (nearest)."""
    none_img, none_holes, nb_img, nb_holes, gt = shown["panels"]

    def paint(img, holes):
        out = np.round(np.clip(img, 0.0, 1.0) * 255).astype(np.uint8)
        out[holes] = (255, 0, 255)
        return out

    frames = [paint(none_img, none_holes), paint(nb_img, nb_holes),
              np.round(gt * 255).astype(np.uint8)]
    cw, ch = 128, 96
    y, x, _ = _densest_window(none_holes & ~nb_holes, cw, ch)
    crops = [cv2.resize(f[y:y + ch, x:x + cw], None, fx=2.5, fy=2.5,
                        interpolation=cv2.INTER_NEAREST) for f in frames]
    _write_png(path, np.concatenate([np.concatenate(frames, 1), np.concatenate(crops, 1)], 0))
    return {"file": str(path), "stage": shown["stage"], "seed": shown["seed"], "t": shown["t"],
            "k": shown["k"], "closed_holes_px": shown["extra_holes"],
            "crop": {"x": x, "y": y, "width": cw, "height": ch},
            "panels": "raw render, holes magenta: none | neighbors | true frame t+k; below, "
                      "the window with the most holes (F1) closes, 2.5x"}


# -------------------------------------------------------------------------------------- demo
def demo_grids(out_json: Path, progress: bool) -> dict:
    """Part 3: the demo with both rules; writes the before/after grid and the crop."""
    # local: the demo's imports (the runtime, the bag writer) are only needed here
    from jaxcomp.apps.demo import DemoConfig, run_demo

    grids, summary = {}, {}
    with tempfile.TemporaryDirectory(prefix="pinholes-demo-") as tmp:
        for cover in ("none", "neighbors"):
            cfg = DemoConfig(graph=graph.GraphSpec(cover=cover))
            res = run_demo(cfg, Path(tmp) / cover, progress=progress)
            grids[cover] = cv2.cvtColor(cv2.imread(str(Path(tmp) / cover / "demo_grid.png")),
                                        cv2.COLOR_BGR2RGB)
            summary[cover] = {"metrics": res.get("metrics"), "graph": res.get("graph")}
    w, h = DemoConfig().width, DemoConfig().height
    before, after = grids["none"], grids["neighbors"]
    band = before.shape[0] // DemoConfig().grid_ticks  # one tick: a label strip, then panels
    label = band - h
    rows, diffs = [], []
    for i in range(DemoConfig().grid_ticks):
        y0 = i * band
        strip = after[y0:y0 + band]
        # Panels: received | compensated | ground truth; keep compensated before and after.
        comp_b = before[y0:y0 + band, w:2 * w].copy()
        comp_a = strip[:, w:2 * w].copy()
        comp_b[:label], comp_a[:label] = 0, 0  # the panels' own label, replaced
        cv2.putText(comp_b, "before: cover none", (2, label - 3), cv2.FONT_HERSHEY_PLAIN, 0.9,
                    (255, 255, 255), 1, cv2.LINE_AA)
        cv2.putText(comp_a, "after: cover neighbors", (2, label - 3), cv2.FONT_HERSHEY_PLAIN,
                    0.9, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(np.concatenate([comp_b, comp_a, strip[:, 2 * w:3 * w]], 1))
        d = np.abs(before[y0 + label:y0 + band, w:2 * w].astype(np.int32)
                   - strip[label:, w:2 * w].astype(np.int32)).sum(-1) > 60
        # Pinholes are isolated pixels: differences with at most two differing neighbours
        # (not the fill's large blocks, which differ wherever the holes do).
        near = cv2.boxFilter(d.astype(np.float32), -1, (3, 3), normalize=False)
        diffs.append(d & (near <= 3))
    # The 128 x 96 window (over all ticks) with the most isolated differences.
    cw, ch = 128, 96
    best = (-1.0, 0, 0, 0)
    for i, d in enumerate(diffs):
        y, x, count = _densest_window(d, cw, ch)
        if count > best[0]:
            best = (count, i, y, x)
    _, i, y, x = best
    y0 = i * band + label
    crop = np.concatenate([before[y0 + y:y0 + y + ch, w + x:w + x + cw],
                           after[y0 + y:y0 + y + ch, w + x:w + x + cw],
                           after[y0 + y:y0 + y + ch, 2 * w + x:2 * w + x + cw]], 1)
    crop = cv2.resize(crop, None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST)
    files = {"grid": out_json.with_name(out_json.stem + "_demo.png"),
             "crop": out_json.with_name(out_json.stem + "_demo_crop.png")}
    for key, img in (("grid", np.concatenate(rows, 0)), ("crop", crop)):
        _write_png(files[key], img)
    return {"summary": summary, "files": {k: str(v) for k, v in files.items()},
            "crop": {"tick": i, "x": x, "y": y, "width": cw, "height": ch,
                     "panels": "compensated before | after | ground truth"}}


# ------------------------------------------------------------------------------------- bench
@functools.partial(jax.jit, static_argnames="cfg")
def _bench_fwd(params, cfg, data):
    rgb, depth, keep, K, T_src, poses, _ = data
    o = pipeline.render_frames(params, cfg, rgb, depth, keep, K, T_src, poses)
    return o.image, o.overflow, o.holes


@functools.partial(jax.jit, static_argnames="cfg")
def _bench_grad(params, cfg, data):
    # In gamma and the display pose (what learning the dynamics differentiates), so that the
    # backward runs through the rasterizer, the radii of (F1) and the transform.
    rgb, depth, keep, K, T_src, poses, wimg = data

    def loss(params, poses):
        o = pipeline.render_frames(params, cfg, rgb, depth, keep, K, T_src, poses)
        return jnp.sum(o.image[0] * wimg)

    return jax.grad(loss, argnums=(0, 1))(params, poses)


def bench_rows(sizes, repeats: int) -> list[dict]:
    """Part 4: render_frames forward and forward+backward, both rules interleaved."""
    # local: bench_render's frame and moved pose (the script is not a package)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_render import moved_pose

    out = []
    for width, height in sizes:
        frame = synth.synth_frame(synth.SynthConfig(stage="middle", width=width,
                                                    height=height, n_frames=1, seed=0))
        rgb = jnp.asarray(frame.rgb, jnp.float32) / 255.0
        depth = jnp.asarray(frame.depth)
        K = jnp.asarray(frame.K, jnp.float32)
        T_src = jnp.asarray(frame.T_world_camera, jnp.float32)
        poses = jnp.asarray(moved_pose(np.asarray(frame.T_world_camera))[None], jnp.float32)
        keep = depth > 0
        wimg = jnp.asarray(np.random.default_rng(0).normal(size=(height, width, 3)),
                           jnp.float32)
        data = (rgb, depth, keep, K, T_src, poses, wimg)
        fns = {}
        for cover in ("none", "neighbors"):
            cfg = pipeline.PipelineConfig(height, width, cover=cover)
            fns[(cover, "fwd")] = functools.partial(_bench_fwd, cfg=cfg, data=data)
            fns[(cover, "fwd+bwd")] = functools.partial(_bench_grad, cfg=cfg, data=data)
        params = pipeline.default_params()
        compile_s = {}
        for key, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(params))
            compile_s[key] = time.perf_counter() - t0
        times: dict = {key: [] for key in fns}
        order = list(fns)
        rng = np.random.default_rng(0)
        for _ in range(repeats):  # interleaved: both rules see the load of the moment
            for j in rng.permutation(len(order)):
                key = order[j]
                t0 = time.perf_counter()
                jax.block_until_ready(fns[key](params))
                times[key].append(time.perf_counter() - t0)
        for p in ("fwd", "fwd+bwd"):
            a, b = times[("none", p)], times[("neighbors", p)]
            _, ovf, holes = fns[("neighbors", "fwd")](params)
            _, ovf0, holes0 = fns[("none", "fwd")](params)
            out.append({"width": width, "height": height, "pass": p,
                        "none_ms": 1e3 * float(np.median(a)), "none_ms_min": 1e3 * min(a),
                        "neighbors_ms": 1e3 * float(np.median(b)),
                        "neighbors_ms_min": 1e3 * min(b),
                        "ratio": float(np.median(b) / np.median(a)),
                        "ratio_of_min": float(min(b) / min(a)),
                        "compile_s": {"none": compile_s[("none", p)],
                                      "neighbors": compile_s[("neighbors", p)]},
                        "holes_pct": {"none": 100 * float(jnp.mean(holes0)),
                                      "neighbors": 100 * float(jnp.mean(holes))},
                        "overflow": {"none": int(ovf0[0]), "neighbors": int(ovf[0])}})
            r = out[-1]
            print(f"  bench {width}x{height} {p:8s}: none {r['none_ms']:7.1f} ms, neighbors "
                  f"{r['neighbors_ms']:7.1f} ms: x{r['ratio']:.2f} (of the minima "
                  f"x{r['ratio_of_min']:.2f})")
    return out


# ----------------------------------------------------------------------------------- report
def run(args: argparse.Namespace, argv: list[str]) -> dict:
    """Runs the parts, prints their tables and writes the JSON; returns the JSON object."""
    prov = provenance(argv)  # at the start: the code that runs
    progress = not args.no_progress
    t0 = time.perf_counter()
    out: dict = {"script": "eval/pinholes.py", "rules": [name for name, _ in RULES],
                 "provenance": prov, "seconds": {}}
    t = time.perf_counter()
    out["planes"] = plane_rows(args.forward)
    out["seconds"]["planes"] = time.perf_counter() - t
    t = time.perf_counter()
    out["drives"], shown = drive_rows(args.stages.split(","), args.seeds, args.t_starts,
                                      args.ks, args.no_net, progress)
    out["drives"]["figure"] = raw_figure(shown, Path(args.out).with_name(
        Path(args.out).stem + "_raw.png"))
    out["seconds"]["drives"] = time.perf_counter() - t
    if not args.no_demo:
        t = time.perf_counter()
        out["demo"] = demo_grids(Path(args.out), progress)
        out["seconds"]["demo"] = time.perf_counter() - t
    if not args.no_bench:
        t = time.perf_counter()
        out["bench"] = bench_rows(args.bench_sizes, args.repeats)
        out["seconds"]["bench"] = time.perf_counter() - t
    out["seconds"]["total"] = time.perf_counter() - t0
    print(markdown_table(out))
    write_json(args.out, out)
    print(f"wrote {args.out}")
    return out


def _f(v, fmt: str = "{:.2f}") -> str:
    return "–" if v is None else fmt.format(v)


def markdown_table(result: dict) -> str:
    """The docs' tables: planes (holes vs magnification), drives (hole area, see-through,
    PSNR, hole PSNR at each k) and the render's cost."""
    lines = []
    pl = result["planes"]
    fwd = pl["forward_m"]
    m = pl["planes"][PLANES[0]]["magnification_at_1m"]
    lines += ["Holes where the plane must be covered [% of that region] (clipped spheres), "
              f"{pl['size'][0]}×{pl['size'][1]}, the display d m forward:", "",
              "| plane | rule | " + " | ".join(f"d = {d:g} (×{mm:.2g})" for d, mm in
                                                 zip(fwd, m, strict=True)) + " |",
              "|---|---|" + "---:|" * len(fwd)]
    for kind, p in pl["planes"].items():
        for name, row in p["rows"].items():
            cells = [f"{v:.2f}" + (f" ({o:,})" if o else "") for v, o in
                     zip(row["holes_pct"], row["overflow"], strict=True)]
            lines.append(f"| {kind} | {name} | " + " | ".join(cells) + " |")
    dr = result["drives"]
    ks = [str(k) for k in dr["spec"]["ks"]]
    fills = dr["fills"]
    cols = [("holes_pct", "hole area %"), ("see_through_pct", "see-through %")]
    for f in fills:
        tag = "push-pull" if f == "push_pull" else "net"
        cols += [(f"psnr_{f}", f"PSNR ({tag})"), (f"psnr_holes_{f}", f"hole PSNR ({tag})"),
                 (f"psnr_ref_holes_{f}", f"PSNR in `none`'s holes ({tag})")]
    spec = dr["spec"]
    lines += ["", f"Held-out synthetic drives ({', '.join(spec['stages'])} × seeds "
              f"{', '.join(map(str, spec['seeds']))}, {spec['width']}×{spec['height']}, "
              f"{spec['rate_hz']:g} Hz, t ∈ {{{', '.join(map(str, spec['t_starts']))}}}, exact "
              "depth, recorded poses); mean over stages, t+" + " / t+".join(ks) + ":", "",
              "| rule | " + " | ".join(c for _, c in cols) + " | clipped (max) |",
              "|---|" + "---:|" * (len(cols) + 1)]
    for name, row in dr["rows"].items():
        cells = []
        for key, _ in cols:
            cells.append(" / ".join(_f(row["mean"][k][key]) for k in ks))
        ovf = " / ".join(f"{row['overflow_max'][k]:,}" for k in ks)
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {ovf} |")
    if result.get("bench"):
        lines += ["", "The render stage (`render_frames`) at bench_render's moved pose, median "
                  "of interleaved rounds [ms]:", "",
                  "| size | pass | `none` | `neighbors` | ratio | ratio of the minima |",
                  "|---|---|---:|---:|---:|---:|"]
        for r in result["bench"]:
            lines.append(f"| {r['width']}×{r['height']} | {r['pass']} | {r['none_ms']:.1f} | "
                         f"{r['neighbors_ms']:.1f} | {r['ratio']:.2f} | "
                         f"{r['ratio_of_min']:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    return script_main(argv, __file__, build_parser, run, markdown_table)


if __name__ == "__main__":
    sys.exit(main())

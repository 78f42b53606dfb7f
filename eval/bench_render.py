"""Benchmark of the sphere rasterizer and of the full compensation graph.

For each image size it renders a one-sphere-per-pixel cloud of a synthetic crop-row frame
(exact depth) from a moved pose, at the default footprint and at the paper's (R = 3e-3), with
gamma in {0.1, 1e-5}, forward and forward+backward, and reports compile time, the median time
per frame, XLA's buffer memory and the process's minor page faults and system CPU time per call
(the host allocator's cost, which other programs' load hardly changes; the load averages at the
start and end are recorded too). In the same run it times the fastest plain-numpy z-buffer
splat of the same cloud (nearest point wins, one pixel per point) as the floor, and prints each
setting's ratio to it. The floor is timed again just before each setting, so that both see
the load of the moment on a shared machine, and each ratio is of the two medians. The issue's
target (default footprint, gamma = 1e-5, 1280x720, CPU): forward <= 3x the floor,
forward+backward <= 6x.

    python eval/bench_render.py [--sizes 640x360 1280x720] [--repeats 9] [--out FILE]
    python eval/bench_render.py --markdown eval/results/bench_render.json   # the docs' table

With no arguments it writes eval/results/bench_render.json, the file the docs' table is
from; the JSON records the provenance (commit, command line).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

from jaxcomp import _malloc

if __name__ == "__main__":
    # An entry point, as the console script: the host allocator is tuned before the imports
    # below start XLA's threads (jaxcomp.camera makes arrays at import). Later, their glibc
    # arenas exist already and keep mmapping large blocks (JAXCOMP_MALLOC=system: glibc's
    # defaults). Imported (the tests), the module leaves the allocator alone.
    _malloc.tune()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxcomp import camera, pipeline, render  # noqa: E402
from jaxcomp._io import provenance, write_json  # noqa: E402
from jaxcomp.cli.options import parse_size  # noqa: E402
from jaxcomp.data import synth  # noqa: E402
from jaxcomp.pipeline import PipelineConfig, PoseTarget  # noqa: E402

# The benchmark's moved pose, in the source camera's frame: 0.15 m forward, 2 cm to the left and
# 3 degrees of yaw (about 0.3 s of driving at 0.5 m/s).
MOVE_FORWARD, MOVE_LEFT, MOVE_YAW_DEG = 0.15, 0.02, 3.0


def moved_pose(T_world_src: np.ndarray) -> np.ndarray:
    """T_world_dst for the benchmark's motion (optical frame: z forward, x right, y down)."""
    R = np.asarray(camera.rot_y(jnp.float32(np.deg2rad(-MOVE_YAW_DEG))))  # yaw left
    T = np.eye(4, dtype=np.float64)
    T[:3, :3] = R
    T[:3, 3] = [-MOVE_LEFT, 0.0, MOVE_FORWARD]
    return T_world_src @ T


def numpy_splat(points: np.ndarray, colors: np.ndarray, K: np.ndarray, T_dst_src: np.ndarray,
                height: int, width: int) -> np.ndarray:
    """The floor: a plain numpy z-buffer forward splat, nearest point per pixel wins.

    Column-wise float32 arithmetic (faster than a (N, 3) @ (3, 3) matmul in numpy),
    ``np.minimum.at`` on the depth buffer, then one gather and one scatter of the winners.
    """
    R = T_dst_src[:3, :3].astype(np.float32)
    t = T_dst_src[:3, 3].astype(np.float32)
    X, Y, Z = points[:, 0], points[:, 1], points[:, 2]
    z = R[2, 0] * X + R[2, 1] * Y + R[2, 2] * Z + t[2]
    iz = np.float32(1.0) / z
    u = (K[0, 0] * iz) * (R[0, 0] * X + R[0, 1] * Y + R[0, 2] * Z + t[0]) + K[0, 2]
    v = (K[1, 1] * iz) * (R[1, 0] * X + R[1, 1] * Y + R[1, 2] * Z + t[1]) + K[1, 2]
    ui = np.rint(u).astype(np.int32)
    vi = np.rint(v).astype(np.int32)
    ok = (z > 0) & (ui >= 0) & (ui < width) & (vi >= 0) & (vi < height)
    idx = np.where(ok, vi * width + ui, height * width)
    zbuf = np.full(height * width + 1, np.inf, np.float32)
    np.minimum.at(zbuf, idx, z)
    win = np.flatnonzero(zbuf[idx] == z)
    img = np.zeros((height * width + 1, 3), colors.dtype)
    img[idx[win]] = colors[win]
    return img[:-1].reshape(height, width, 3)


def samples(fn, repeats: int) -> list[float]:
    """Seconds of each of ``repeats`` calls of ``fn`` (waiting for jax outputs)."""
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return ts


def timeit(fn, repeats: int) -> tuple[float, float, float]:
    """(first call, median and minimum of the next ``repeats`` calls), in seconds."""
    (first,) = samples(fn, 1)
    ts = samples(fn, repeats)
    return first, float(np.median(ts)), float(np.min(ts))


def time_against_floor(fn, floor, repeats: int) -> tuple[float, float, float, float, dict]:
    """(median, minimum) of ``repeats`` calls of ``fn`` after a warm-up, then (median, minimum)
    of as many calls of ``floor`` just before them; in seconds; and what ``fn``'s calls cost
    the process per call (:func:`rusage_per_call`).

    The floor is timed beside every setting, so that both see the load of the moment on a
    shared machine, but in a block of its own: interleaved call by call, XLA's worker threads,
    still spinning after each call, slowed numpy down (up to 2x), flattering the ratio.
    """
    floor()
    fs = samples(floor, repeats)
    jax.block_until_ready(fn())
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    ts = samples(fn, repeats)
    usage = rusage_per_call(r0, resource.getrusage(resource.RUSAGE_SELF), repeats)
    return (float(np.median(ts)), float(np.min(ts)), float(np.median(fs)), float(np.min(fs)),
            usage)


def rusage_per_call(r0, r1, calls: int) -> dict:
    """Minor page faults and system / total CPU time [ms] of the process, per call: the host
    allocator's cost (page faults of buffers mapped anew), which, unlike wall time, other
    programs' load on a shared machine hardly changes."""
    return {"minflt_per_call": (r1.ru_minflt - r0.ru_minflt) / calls,
            "sys_ms_per_call": 1e3 * (r1.ru_stime - r0.ru_stime) / calls,
            "cpu_ms_per_call": 1e3 * (r1.ru_stime - r0.ru_stime + r1.ru_utime - r0.ru_utime)
            / calls}


def compile_and_memory(jitted, *args) -> dict:
    """Compile time [s] (lowering and XLA compilation, ahead of time) and XLA's buffer sizes
    for one call (arguments, outputs, temporaries) [MiB]."""
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    out = {"compile_s": time.perf_counter() - t0}
    ma = compiled.memory_analysis()
    if ma is None:
        return out
    mib = 1 << 20
    return {**out, "argument_mib": ma.argument_size_in_bytes / mib,
            "output_mib": ma.output_size_in_bytes / mib,
            "temp_mib": ma.temp_size_in_bytes / mib,
            "peak_mib": (ma.argument_size_in_bytes + ma.output_size_in_bytes
                         + ma.temp_size_in_bytes) / mib}


def bench_size(width: int, height: int, repeats: int) -> dict:
    frame = synth.synth_frame(synth.SynthConfig(stage="middle", width=width, height=height,
                                                n_frames=1, seed=0))
    rgb, depth, K, T_src = frame.rgb, frame.depth, frame.K, frame.T_world_camera
    T_dst = moved_pose(T_src)
    T_dst_src = np.linalg.inv(T_dst) @ T_src
    Kj = jnp.asarray(K, jnp.float32)
    pts = camera.unproject(jnp.asarray(depth), Kj).reshape(-1, 3)
    valid = jnp.asarray(depth.reshape(-1) > 0)
    cols = jnp.asarray(rgb.reshape(-1, 3), jnp.float32) / 255.0
    T_rel = jnp.asarray(T_dst_src, jnp.float32)

    # Floor: the same cloud (valid points only), uint8 colours.
    pts_np = np.asarray(pts)[np.asarray(valid)]
    cols_np = rgb.reshape(-1, 3)[np.asarray(valid)]

    def floor():
        return numpy_splat(pts_np, cols_np, K, T_dst_src, height, width)

    floor()
    floor_ms = 1e3 * float(np.median(samples(floor, repeats)))
    out = {"width": width, "height": height, "points": int(valid.sum()),
           "numpy_floor_ms": floor_ms, "settings": []}
    print(f"\n{width}x{height}: {out['points']} spheres; numpy z-buffer floor "
          f"{floor_ms:.1f} ms (and again before each setting, below)")
    print(f"  {'radius':8s} {'gamma':>7s} {'pass':8s} {'window':>6s} {'compile s':>9s} "
          f"{'ms':>8s} {'floor':>6s} {'x floor':>7s} {'(min)':>6s} {'overflow':>8s} "
          f"{'XLA MiB':>8s} {'faults':>8s} {'sys ms':>6s}")

    for radius in ("pixel", "paper"):
        pcfg = PipelineConfig(height, width, radius_rule=radius)
        rcfg = pcfg.render_config(with_depth=False)
        radii = render.sphere_radii(pts, Kj, width, radius, pcfg.footprint_px, pcfg.paper_R)
        wimg = jnp.asarray(np.random.default_rng(0).normal(size=(height, width, 3)),
                           jnp.float32)

        def fwd(gamma, p, c, rcfg=rcfg, radii=radii):
            o = render.rasterize(rcfg, gamma, camera.transform_points(T_rel, p), c, radii,
                                 valid, Kj)
            return o.image, o.overflow

        def loss(gamma, p, c, rcfg=rcfg, radii=radii, wimg=wimg):
            o = render.rasterize(rcfg, gamma, camera.transform_points(T_rel, p), c, radii,
                                 valid, Kj)
            return jnp.sum(o.image * wimg)

        f_fwd = jax.jit(fwd)
        f_bwd = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))
        # gamma is an argument: one compile of each pass serves both temperatures.
        mems = {name: compile_and_memory(fn, jnp.float32(0.1), pts, cols)
                for name, fn in (("fwd", f_fwd), ("fwd+bwd", f_bwd))}
        for gamma in (0.1, 1e-5):
            g = jnp.float32(gamma)
            for name, fn in (("fwd", f_fwd), ("fwd+bwd", f_bwd)):
                med, best, fl, fl_best, usage = time_against_floor(
                    lambda fn=fn, g=g: fn(g, pts, cols), floor, repeats)
                mem = mems[name]
                overflow = int(f_fwd(g, pts, cols)[1])
                row = {"radius": radius, "gamma": gamma, "pass": name, "window": rcfg.window,
                       "lowering": rcfg.resolved_lowering(), "ms": 1e3 * med,
                       "ms_min": 1e3 * best, "floor_ms": 1e3 * fl, "floor_ms_min": 1e3 * fl_best,
                       "ratio_to_floor": med / fl, "ratio_of_min": best / fl_best,
                       "overflow": overflow, **usage, **mem}
                out["settings"].append(row)
                print(f"  {radius:8s} {gamma:7.0e} {name:8s} {rcfg.window:6d} "
                      f"{row['compile_s']:9.2f} {row['ms']:8.1f} {row['floor_ms']:6.1f} "
                      f"{row['ratio_to_floor']:7.2f} {row['ratio_of_min']:6.2f} {overflow:8d} "
                      f"{mem.get('peak_mib', float('nan')):8.0f} "
                      f"{row['minflt_per_call']:8.0f} {row['sys_ms_per_call']:6.1f}")

    # The full compensation graph: fill policy, unprojection, render, push-pull, F = 1 and 3.
    for n_future in (1, 3):
        cfg = PipelineConfig(height, width)
        poses = jnp.asarray(np.stack([moved_pose(T_src)] * n_future), jnp.float32)
        params = pipeline.default_params()

        def comp(cfg=cfg, poses=poses, params=params):
            return pipeline.compensate(params, cfg, rgb, depth, K, T_src, PoseTarget(poses))

        # compensate jit-compiles inside; its first call minus a steady one is the compile.
        first, med, best = timeit(comp, repeats)
        row = {"n_future": n_future, "compile_s": first - med, "ms": 1e3 * med,
               "ms_min": 1e3 * best,
               "ms_per_frame": 1e3 * med / n_future}
        out.setdefault("compensate", []).append(row)
        print(f"  compensate F={n_future}: compile {row['compile_s']:.2f} s, "
              f"{row['ms']:.1f} ms per call ({row['ms_per_frame']:.1f} ms per frame)")
    return out


def markdown_table(result: dict) -> str:
    """The rasterizer rows of a result as the README's markdown table."""
    lines = ["| size | radius | γ | pass | ms (median) | floor ms | × floor | × floor (min/min) "
             "| overflow | XLA MiB |", "|---|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for size in result["sizes"]:
        first = True
        for r in size["settings"]:
            label = (f"{size['width']}×{size['height']} ({size['points'] / 1e3:.0f}k spheres)"
                     if first else "")
            first = False
            radius = "pixel s=0.7" if r["radius"] == "pixel" else "paper R=3e-3"
            lines.append(f"| {label} | {radius} | {r['gamma']:g} | "
                         f"{'forward' if r['pass'] == 'fwd' else 'forward+backward'} | "
                         f"{r['ms']:.1f} | {r['floor_ms']:.1f} | {r['ratio_to_floor']:.2f} | "
                         f"{r['ratio_of_min']:.2f} | {r['overflow']:,} | "
                         f"{r.get('peak_mib', float('nan')):.0f} |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", nargs="+", type=parse_size, default=[(640, 360), (1280, 720)],
                    metavar="WxH")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--out", default="eval/results/bench_render.json")
    ap.add_argument("--markdown", metavar="JSON",
                    help="print the table of an earlier run's JSON as markdown, and exit")
    args = ap.parse_args(argv)
    if args.markdown:
        result = json.loads(Path(args.markdown).read_text())
        print(markdown_table(result))
        return result
    prov = provenance([__file__, *argv])  # at the start: the code that runs
    result = {"backend": jax.default_backend(), "device": str(jax.devices()[0]),
              "machine": platform.processor() or platform.machine(),
              "jax": jax.__version__, "host_malloc": _malloc.state(),
              "load_avg": {"start": list(os.getloadavg())}, "sizes": []}
    print(f"backend {result['backend']} ({result['device']}), jax {jax.__version__}, host "
          f"allocator {result['host_malloc']} (JAXCOMP_MALLOC=system: glibc's defaults)")
    for w, h in args.sizes:
        result["sizes"].append(bench_size(w, h, args.repeats))
    result["max_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    result["load_avg"]["end"] = list(os.getloadavg())
    target = [r for s in result["sizes"] if (s["width"], s["height"]) == (1280, 720)
              for r in s["settings"] if r["radius"] == "pixel" and r["gamma"] == 1e-5]
    if target:
        rows = {r["pass"]: r for r in target}
        result["target"] = {}
        for stat in ("ratio_to_floor", "ratio_of_min"):
            fwd, bwd = rows["fwd"][stat], rows["fwd+bwd"][stat]
            result["target"][stat] = {"fwd": fwd, "fwd_bwd": bwd, "fwd_ok": fwd <= 3.0,
                                      "fwd_bwd_ok": bwd <= 6.0}
            print(f"\ntarget at 1280x720, gamma 1e-5, default footprint ({stat}): forward "
                  f"{fwd:.2f}x (<= 3), forward+backward {bwd:.2f}x (<= 6) of the numpy floor",
                  end="")
        print()
    result["provenance"] = prov
    write_json(args.out, result)
    print(f"wrote {args.out}; peak RSS {result['max_rss_mib']:.0f} MiB")
    return result


if __name__ == "__main__":
    main()

"""Speed of the hole fillers alone: the learned network's configs beside Telea and push-pull.

For each size a middle-stage synthetic frame is rendered by the graph at a moved pose (the
recorded-pose renders Table II fills: frame t at the pose of t + k, with k in ``--delays``), so
the holes are real disocclusions; the same hole masks (resized nearest) are used at every size,
so each filler sees the same hole area at every size. Timed per render, the render excluded:

* ``small`` and ``resnet18`` (:func:`jaxcomp.models.inpaint.predict_inpaint` + composite, one
  jit, random weights: speed does not depend on them), float32 and, with ``--bf16``, bfloat16;
* ``push-pull``: the graph's pyramid fill (:func:`jaxcomp.pipeline.fill_holes`), jitted;
* ``telea``: OpenCV's INPAINT_TELEA (radius 3) on the host, uint8, as ``eval inpaint`` runs it.

The issue's target: ``small`` at 320x180 under 15 ms per frame on this CPU (the 30 Hz display
budget is 33 ms for everything).

    python eval/bench_inpaint.py --out eval/results/bench_inpaint.json
    python eval/bench_inpaint.py --markdown eval/results/bench_inpaint.json   # the docs' table
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from jaxcomp import _malloc

if __name__ == "__main__":
    # An entry point, as the console script: the host allocator is tuned before jax starts
    # XLA's threads (later, their glibc arenas keep mmapping large blocks; JAXCOMP_MALLOC=system:
    # glibc's defaults). Imported (the tests), the module leaves the allocator alone.
    _malloc.tune()

from jaxcomp._io import provenance, write_json  # noqa: E402
from jaxcomp.cli.options import parse_size  # noqa: E402
from jaxcomp.evaluation.report import add_output_arguments, script_main  # noqa: E402

SIZES = ((320, 180), (640, 360), (1280, 720))
CONFIGS = {"small": ((320, 180), (640, 360), (1280, 720)), "resnet18": SIZES}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", type=parse_size, nargs="+", default=list(SIZES))
    p.add_argument("--configs", nargs="+", default=list(CONFIGS),
                   choices=("small", "resnet18", "tiny"))
    p.add_argument("--delays", type=int, nargs="+", default=[5, 10],
                   help="frame offsets of the renders whose holes are filled (default 5 10)")
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--bf16", action="store_true", help="also time the nets in bfloat16")
    add_output_arguments(p, "eval/results/bench_inpaint.json")
    return p


def _renders(delays: list[int]):
    """(rgb_t, [(render, holes)]) at 320x180 from a synthetic middle-stage drive."""
    import jax.numpy as jnp

    from jaxcomp import pipeline
    from jaxcomp.data import synth

    w, h = 320, 180
    frame = synth.synth_frame(synth.SynthConfig(stage="middle", width=w, height=h,
                                                n_frames=max(delays) + 1, rate_hz=16.0,
                                                seed=104, turning=False))
    rgb, depth, K, poses = frame.rgb, frame.depth, frame.K, frame.poses
    pcfg = pipeline.PipelineConfig(height=h, width=w, hole_fill="none")
    target = pipeline.PoseTarget(jnp.asarray(np.stack([poses[k] for k in delays]), jnp.float32))
    out = pipeline.compensate(pipeline.default_params(), pcfg, rgb, depth,
                              jnp.asarray(K, jnp.float32), jnp.asarray(poses[0], jnp.float32),
                              target)
    return rgb, [(np.asarray(out.images[i]), np.asarray(out.holes[i]))
                 for i in range(len(delays))]


def _resize(x: np.ndarray, w: int, h: int, nearest: bool) -> np.ndarray:
    import cv2

    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA if x.shape[1] > w \
        else cv2.INTER_LINEAR
    return cv2.resize(x, (w, h), interpolation=interp)


def _median_ms(fn, repeats: int) -> tuple[float, float]:
    """(median, p95) ms of ``repeats`` calls after one warm-up."""
    import jax

    jax.block_until_ready(fn())
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(ts)), float(np.percentile(ts, 95))


def _bench_size(args: argparse.Namespace, w: int, h: int, rgb0, renders) -> list[dict]:
    """Every filler's rows at one size."""
    import functools

    import jax
    import jax.numpy as jnp

    from jaxcomp import pipeline
    from jaxcomp.evaluation.predictors import telea
    from jaxcomp.models.inpaint import (
        composite,
        count_params,
        init_inpaint_params,
        predict_inpaint,
        variant_config,
    )

    rgb = _resize(rgb0, w, h, nearest=False).astype(np.float32) / 255.0
    ims = np.stack([_resize(r, w, h, nearest=False) for r, _ in renders])
    hos = np.stack([_resize(m.astype(np.uint8), w, h, nearest=True) > 0 for _, m in renders])
    area = float(hos.mean())
    n = len(ims)
    t_ims, t_hos, t_rgb = jnp.asarray(ims), jnp.asarray(hos), jnp.asarray(rgb)
    rows = []

    def row(method, ms_p95, compile_s=None, params=None):
        ms, p95 = ms_p95
        rows.append({"method": method, "width": w, "height": h, "hole_fraction": area,
                     "ms_per_frame": ms / n, "p95_ms_per_frame": p95 / n,
                     "fps": 1e3 * n / ms, "compile_s": compile_s, "params": params})
        print(f"{w}x{h} {method:16s} {ms / n:8.2f} ms/frame  (holes {area:.1%})", flush=True)

    row("telea", _median_ms(lambda: telea(ims, hos), args.repeats))
    cfg = pipeline.PipelineConfig(height=h, width=w, hole_fill="push_pull")
    t0 = time.perf_counter()
    pp = jax.jit(functools.partial(pipeline.fill_holes, cfg)).lower(t_ims, t_hos).compile()
    row("push-pull", _median_ms(lambda: pp(t_ims, t_hos), args.repeats),
        time.perf_counter() - t0)
    for name in args.configs:
        for dtype in ("float32", "bfloat16") if args.bf16 else ("float32",):
            model = variant_config(name, dtype=dtype)
            variables = init_inpaint_params(model, 0)

            def fill(v, f, r, m, model=model):
                return composite(r, predict_inpaint(v, model, f[None], r, m), m)

            t0 = time.perf_counter()
            fn = jax.jit(fill).lower(variables, t_rgb, t_ims, t_hos).compile()
            c = time.perf_counter() - t0
            label = name + ("-bf16" if dtype == "bfloat16" else "")
            row(label, _median_ms(lambda fn=fn, v=variables: fn(v, t_rgb, t_ims, t_hos),
                                  args.repeats), c, count_params(variables["params"]))
    return rows


def run(args: argparse.Namespace, argv: list[str]) -> dict:
    import jax

    prov = provenance(argv)
    rgb0, renders = _renders(args.delays)
    rows = [r for w, h in args.sizes for r in _bench_size(args, w, h, rgb0, renders)]
    out = {"script": "eval/bench_inpaint.py", "renders_per_call": len(args.delays),
           "delays": list(args.delays), "repeats": args.repeats,
           "weights": "random (speed does not depend on them)",
           "device": str(jax.devices()[0]), "results": rows, "provenance": prov}
    write_json(args.out, out)
    print(f"wrote {args.out}")
    return out


def markdown_table(result: dict) -> str:
    """ms per filled frame (median) per method and size, with the hole area."""
    rows = result["results"]
    sizes = list(dict.fromkeys((r["width"], r["height"]) for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    by = {(r["method"], r["width"], r["height"]): r for r in rows}
    head = ["filler", "parameters"] + [f"{w}×{h} ms" for w, h in sizes]
    lines = ["| " + " | ".join(head) + " |", "|---|---:|" + "---:|" * len(sizes)]
    for m in methods:
        p = next((by[(m, *s)]["params"] for s in sizes if (m, *s) in by), None)
        cells = [f"{by[(m, *s)]['ms_per_frame']:.1f}" if (m, *s) in by else "–" for s in sizes]
        lines.append("| " + " | ".join([m, "–" if p is None else f"{p / 1e6:.2f} M", *cells])
                     + " |")
    area = {s: by[(methods[0], *s)]["hole_fraction"] for s in sizes if (methods[0], *s) in by}
    lines += ["", "Hole area " + ", ".join(f"{w}×{h}: {a:.1%}" for (w, h), a in area.items())
              + f"; {result['renders_per_call']} renders per call (delays "
              f"{', '.join(map(str, result['delays']))}), {result['repeats']} timed calls; "
              f"{result['weights']}; {result['device']}."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    return script_main(argv, __file__, build_parser, run, markdown_table)


if __name__ == "__main__":
    sys.exit(main())

"""``jaxcomp extract BAG... --out DIR``: ROS 1/2 bags to jaxcomp-sequence/1 directories.

Each bag becomes ``DIR/<bag stem>``. Several bags are extracted in parallel (``--jobs``, one
process per bag) under a progress bar; with one job the bar counts frames instead. See
:mod:`jaxcomp.data.bag` for the sync rules, tolerances and the camera-mount precedence.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

from jaxcomp.errors import JaxcompError

_ROLES = ("image", "depth", "camera_info", "odom", "cmd", "tf_static")


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the extract arguments."""
    parser.add_argument("bags", nargs="+", type=Path, metavar="BAG",
                        help="ROS 1 .bag files and/or ROS 2 bag directories (sqlite3 or mcap)")
    parser.add_argument("--out", required=True, type=Path, help="parent directory of the output")
    parser.add_argument("--preset", choices=["terrasentia"], default=None,
                        help="robot preset: topic names and camera mount")
    parser.add_argument("--rate", type=float, default=None, metavar="HZ",
                        help="keep the frame nearest each tick of an HZ clock (default: all)")
    parser.add_argument("--topics", nargs="+", default=[], metavar="ROLE=TOPIC",
                        help=f"override topics; roles: {', '.join(_ROLES)}")
    parser.add_argument("--no-depth", action="store_true", help="ignore the depth topic")
    parser.add_argument("--K", nargs="+", default=None, metavar="N",
                        help="intrinsics instead of camera_info: fx,fy,cx,cy or 9 numbers")
    parser.add_argument("--T-base-camera", dest="T_base_camera", nargs="+", default=None,
                        metavar="X", help="camera mount T_base_camera (p_base = T p_cam): a JSON "
                        "file holding a 4x4 list, or 16 numbers row-major; overrides /tf_static")
    parser.add_argument("--ignore-distortion", action="store_true",
                        help="accept a camera_info with non-zero distortion")
    parser.add_argument("--sync-tolerance", type=float, default=0.01, metavar="S",
                        help="max image/depth stamp difference in seconds (default 0.01)")
    parser.add_argument("--odom-max-gap", type=float, default=0.2, metavar="S",
                        help="max gap between odometry samples to interpolate across (0.2 s)")
    parser.add_argument("--stage", default="unknown",
                        choices=["early", "middle", "late", "unknown"])
    parser.add_argument("--depth-range", type=float, nargs=2, default=(0.2, 20.0),
                        metavar=("MIN", "MAX"), help="valid depth range in metres (0.2 20)")
    parser.add_argument("--rgb-format", choices=["auto", "png", "jpg"], default="auto",
                        help="auto: jpg for JPEG-compressed images, else png")
    parser.add_argument("--jpeg-quality", type=int, default=95)
    parser.add_argument("--overwrite", action="store_true", help="replace existing sequences")
    parser.add_argument("--jobs", type=int, default=None,
                        help="bags extracted in parallel (default: min(bags, CPUs))")  # fmt: skip


def _numbers(words: list[str], what: str) -> list[float]:
    parts = [p for w in words for p in re.split(r"[,\s]+", w.strip("[] ")) if p]
    try:
        return [float(p) for p in parts]
    except ValueError:
        raise JaxcompError(f"{what}: expected numbers, got {' '.join(words)!r}") from None


def parse_K(words: list[str]) -> tuple[tuple[float, ...], ...]:
    """``fx,fy,cx,cy`` or 9 row-major numbers -> 3x3 nested tuple."""
    v = _numbers(words, "--K")
    if len(v) == 4:
        fx, fy, cx, cy = v
        v = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
    if len(v) != 9:
        raise JaxcompError(f"--K: expected fx,fy,cx,cy or 9 numbers, got {len(v)}")
    return tuple(tuple(v[3 * r: 3 * r + 3]) for r in range(3))


def parse_T(words: list[str]) -> tuple[tuple[float, ...], ...]:
    """A JSON file holding a 4x4 list, or 16 row-major numbers -> 4x4 nested tuple."""
    if len(words) == 1 and Path(words[0]).is_file():
        path = Path(words[0])
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise JaxcompError(f"--T-base-camera: {path}: cannot read JSON: {e}") from None
        if isinstance(data, dict) and "T_base_camera" in data:
            data = data["T_base_camera"]
        try:
            v = [float(x) for row in data for x in row]
        except (TypeError, ValueError):
            raise JaxcompError(f"--T-base-camera: {path}: expected a 4x4 list") from None
    else:
        v = _numbers(words, "--T-base-camera")
    if len(v) != 16:
        raise JaxcompError(f"--T-base-camera: expected 16 numbers, got {len(v)}")
    return tuple(tuple(v[4 * r: 4 * r + 4]) for r in range(4))


def _topics(words: list[str]):
    from jaxcomp.data.bag import Topics

    kw = {}
    for w in words:
        role, sep, topic = w.partition("=")
        if not sep or role not in _ROLES or not topic:
            raise JaxcompError(f"--topics: expected ROLE=TOPIC with ROLE in {_ROLES}, got {w!r}")
        kw[role] = topic
    return Topics(**kw)


def config_from_args(args: argparse.Namespace):
    """The ExtractConfig the command line describes."""
    from jaxcomp.data.bag import ExtractConfig

    return ExtractConfig(
        preset=args.preset,
        topics=_topics(args.topics),
        use_depth=not args.no_depth,
        rate_hz=args.rate,
        K=parse_K(args.K) if args.K else None,
        T_base_camera=parse_T(args.T_base_camera) if args.T_base_camera else None,
        ignore_distortion=args.ignore_distortion,
        sync_tolerance_s=args.sync_tolerance,
        odom_max_gap_s=args.odom_max_gap,
        stage=args.stage,
        depth_range=tuple(args.depth_range),
        rgb_format=args.rgb_format,
        jpeg_quality=args.jpeg_quality,
        overwrite=args.overwrite,
    )


def _extract_one(bag: str, out: str, config) -> str:
    from jaxcomp.data.bag import extract_bag

    return str(extract_bag(bag, out, config, progress=False))


def run(args: argparse.Namespace) -> int:
    """Extracts every bag; prints one line per output; exit 1 if any bag failed."""
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from multiprocessing import get_context

    from tqdm import tqdm

    from jaxcomp.data.bag import bag_stem, extract_bag

    config = config_from_args(args)
    stems = [bag_stem(b) for b in args.bags]
    dup = sorted({s for s in stems if stems.count(s) > 1})
    if dup:
        raise JaxcompError(f"several bags would write the same sequence: {', '.join(dup)}")
    jobs = args.jobs or min(len(args.bags), os.cpu_count() or 1)
    if jobs < 1:
        raise JaxcompError(f"--jobs must be >= 1, got {jobs}")
    if len(args.bags) == 1 or jobs == 1:
        for b in tqdm(args.bags, desc="bags", unit="bag", disable=len(args.bags) == 1):
            print(extract_bag(b, args.out, config, progress=True))
        return 0
    failures: list[str] = []
    # spawn, not fork: the parent may hold threads (JAX, tqdm) that fork would copy mid-state.
    with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as pool:
        futures = {pool.submit(_extract_one, str(b), str(args.out), config): b for b in args.bags}
        for fut in tqdm(as_completed(futures), total=len(futures), desc="bags", unit="bag"):
            try:
                print(fut.result())
            except JaxcompError as e:
                failures.append(str(e))
    for msg in failures:
        print(f"jaxcomp: error: {msg}", file=sys.stderr)
    return 1 if failures else 0

"""``jaxcomp depth --ckpt CKPT IMAGE_OR_SEQ... --out DIR``: predicted depth maps.

For each image (or each rgb frame of a jaxcomp-sequence/1 directory) writes

* ``<name>.npy``: float32 (H, W) metres at the image size;
* ``<name>.png``: 16-bit depth in millimetres (0 = unknown, clipped at 65.535 m);
* ``<name>_preview.png``: turbo colour map, near = warm (red), far = cool (blue).

Frames of a sequence go to ``DIR/<sequence dir name>/<rgb file stem>.*``. A relative-head
checkpoint (``--relative`` at conversion) writes ``<name>.npy`` as relative inverse depth and no
millimetre PNG: it is not metric.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np

from jaxcomp.errors import JaxcompError

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="+", metavar="IMAGE_OR_SEQ", help="images or sequences")
    parser.add_argument("--ckpt", required=True, help="converted checkpoint or training workdir")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _atomic_write(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def colourise(depth: np.ndarray, near_is_high: bool = False) -> np.ndarray:
    """Turbo preview, near = warm.

    Args:
        depth: float (H, W) metres (or relative inverse depth if ``near_is_high``).
        near_is_high: True for inverse depth (large values are near).

    Returns:
        uint8 (H, W, 3) RGB.
    """
    from matplotlib import colormaps

    v = np.asarray(depth, np.float64)
    finite = np.isfinite(v) & (v > 0)
    lo, hi = (np.percentile(v[finite], [2, 98]) if finite.any() else (0.0, 1.0))
    t = np.clip((v - lo) / max(hi - lo, 1e-9), 0, 1)
    if not near_is_high:
        t = 1.0 - t  # turbo's top end is red: put small depths there
    rgb = colormaps["turbo"](t)[..., :3]
    rgb[~finite] = 0
    return (rgb * 255 + 0.5).astype(np.uint8)


def write_depth_outputs(out_dir: Path, name: str, depth: np.ndarray, relative: bool) -> None:
    """Writes ``name.npy``, ``name.png`` (mm, metric only) and ``name_preview.png``."""
    import cv2

    out_dir.mkdir(parents=True, exist_ok=True)
    depth = np.asarray(depth, np.float32)
    _atomic_write(out_dir / f"{name}.npy", lambda p: np.save(p, depth))
    if not relative:
        mm = np.clip(np.round(np.nan_to_num(depth) * 1000.0), 0, 65535).astype(np.uint16)
        _atomic_write(out_dir / f"{name}.png", lambda p: _imwrite(cv2, p, mm))
    preview = colourise(depth, near_is_high=relative)
    _atomic_write(
        out_dir / f"{name}_preview.png",
        lambda p: _imwrite(cv2, p, cv2.cvtColor(preview, cv2.COLOR_RGB2BGR)),
    )


def _imwrite(cv2, path, img) -> None:
    if not cv2.imwrite(str(path), img):
        raise JaxcompError(f"{path}: cannot write image")


def _read_image(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise JaxcompError(f"{path}: cannot decode image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _jobs(inputs: list[str], out: Path):
    """(loader, out_dir, name) for every frame, validating inputs first."""
    jobs = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            from jaxcomp.data.sequence import load_sequence

            seq = load_sequence(p)
            sub = out / p.resolve().name
            for i in range(len(seq)):
                jobs.append((lambda s=seq, i=i: s.rgb(i), sub, seq.rgb_path(i).stem))
        elif p.is_file():
            if p.suffix.lower() not in IMAGE_SUFFIXES:
                raise JaxcompError(f"{p}: not an image ({', '.join(sorted(IMAGE_SUFFIXES))})")
            jobs.append((lambda p=p: _read_image(p), out, p.stem))
        else:
            raise JaxcompError(f"{p}: no such image or sequence directory")
    return jobs


def run(args: argparse.Namespace) -> int:
    import jax
    from tqdm import tqdm

    from jaxcomp.checkpoint import load_depth_model
    from jaxcomp.models.depth import predict_depth

    params, config = load_depth_model(args.ckpt)
    out = Path(args.out)
    jobs = _jobs(args.inputs, out)
    predict = jax.jit(predict_depth, static_argnums=1)
    params = jax.device_put(params)
    relative = config.head == "relative"
    for load, out_dir, name in tqdm(jobs, desc="depth", unit="img", disable=args.no_progress):
        rgb = load().astype(np.float32) / 255.0
        depth = np.asarray(predict(params, config, rgb))
        write_depth_outputs(out_dir, name, depth, relative)
    what = "relative inverse depth" if relative else "metric depth"
    print(f"wrote {what} for {len(jobs)} image(s) to {out}")
    return 0

"""Which hole filler the graph uses: the shipped network, a checkpoint, or push-pull.

Every front end (``eval offline``, ``demo``, ``replay``, ``bench``, the ROS node) resolves its
``--inpaint CKPT|none`` option here, so they agree on one rule:

* no option: the network shipped in the package (``jaxcomp/weights/inpaint_small``) when it is
  installed, else push-pull;
* ``none``: push-pull (the graph's classical filler);
* a path: that inpaint checkpoint (a ``jaxcomp train inpaint`` workdir or a converted one); a
  checkpoint of another kind is refused in one line.

The network was trained on renders made at one gamma; the graph should render at that gamma
too (the reference trained at 0.1 and ran at 1e-5, a mismatch this rule avoids). So the
gamma a front end renders with is, in order: an explicit ``--gamma``, the inpainter's, a
``dynamics.json``'s, the graph's default (:func:`filler_gamma`).
"""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path
from typing import Any

SHIPPED_INPAINTER = Path(__file__).resolve().parent / "weights" / "inpaint_small"


def shipped_inpainter_path() -> Path | None:
    """The shipped inpainter's directory, or None when the package has none."""
    return SHIPPED_INPAINTER if (SHIPPED_INPAINTER / "config.json").is_file() else None


def resolve_inpainter(spec: str | os.PathLike | None):
    """Loads the filler an ``--inpaint`` option names.

    Args:
      spec: None (the shipped network if installed), "none" (push-pull) or a checkpoint path.

    Returns:
      A :class:`jaxcomp.tasks.inpaint.Inpainter`, or None for push-pull.

    Raises:
      CheckpointError: a missing path, or a checkpoint that is not an inpaint model (one line).
    """
    from jaxcomp.checkpoint import CheckpointError
    from jaxcomp.tasks.inpaint import load_inpainter

    if spec is not None and str(spec).lower() == "none":
        return None
    path = shipped_inpainter_path() if spec is None else Path(spec)
    if path is None:
        return None
    if not path.exists():
        raise CheckpointError(f"--inpaint {spec}: no such checkpoint directory")
    return load_inpainter(path)


def filler_source(spec: str | os.PathLike | None, inpainter) -> str:
    """Where the filler came from, for outputs: "push-pull", "shipped" or the path given."""
    if inpainter is None:
        return "push-pull"
    return "shipped" if spec is None else str(spec)


def filler_gamma(explicit: float | None, inpainter) -> tuple[float | None, str | None]:
    """The gamma to render at before any dynamics file is read, and where it came from.

    Returns:
      (gamma, source): the explicit value ("given"), else the inpainter's ("inpainter"), else
      (None, None): the caller falls back to a dynamics file's gamma, then the default.
    """
    if explicit is not None:
        return float(explicit), "given"
    if inpainter is not None and inpainter.gamma is not None:
        return float(inpainter.gamma), "inpainter"
    return None, None


def with_filler(config, params: dict, inpainter, size: tuple[int, int] | None = None,
                warn=None) -> tuple[Any, dict]:
    """The pipeline config and params that fill holes with ``inpainter`` (None: push-pull).

    Args:
      config: a :class:`jaxcomp.pipeline.PipelineConfig` (its ``hole_fill`` is replaced;
        "none", the unfilled render, is kept as it is).
      params: pipeline params; the network's variables go in ``params["inpaint"]``.
      inpainter: :func:`resolve_inpainter`'s result.
      size: (width, height) the graph runs at, to warn when it is far from the training size.
      warn: a callable taking one line (default: print to stderr).

    Returns:
      (config, params), new objects; ``params`` is a shallow copy.
    """
    params = dict(params)
    if config.hole_fill == "none":
        return config, params
    if inpainter is None:
        params.pop("inpaint", None)
        return dataclasses.replace(config, hole_fill="push_pull"), params
    if size is not None and inpainter.image_size is not None:
        check_size(inpainter, size, warn)
    params["inpaint"] = inpainter.variables
    config = dataclasses.replace(config, hole_fill="net", inpaint_model=inpainter.model,
                                 refine_band=inpainter.refine_band)
    return config, params


def check_size(inpainter, size: tuple[int, int], warn=None) -> None:
    """Warns (one line) when ``size`` is over 2x from the size the network was trained at.

    The network is fully convolutional (inputs are reflect-padded to a multiple of 32), so any
    size runs; but the holes' scale in pixels, which it learned, grows with the image.
    """
    tw, th = inpainter.image_size
    w, h = size
    ratio = max(w / tw, tw / w, h / th, th / h)
    if ratio > 2.0:
        (warn or (lambda m: print(m, file=sys.stderr)))(
            f"warning: the inpainter was trained at {tw}x{th}; running it at {w}x{h} "
            f"({ratio:.1f}x) may fill holes worse (train one at this size: jaxcomp train "
            "inpaint --size)")


def variant_name(model) -> str:
    """The named config ("small", "resnet18", "tiny") a model config is, else "custom"."""
    from jaxcomp.models.inpaint import VARIANTS, variant_config

    for name in VARIANTS:
        if dataclasses.replace(variant_config(name), depth_input=model.depth_input,
                               dtype=model.dtype) == model:
            return name
    return "custom"


def describe(spec: str | os.PathLike | None, inpainter) -> dict[str, Any]:
    """A JSON-able record of the filler: source, model config name, gamma and size."""
    if inpainter is None:
        return {"filler": "push-pull", "source": "push-pull"}
    return {"filler": "net", "source": filler_source(spec, inpainter),
            "model": variant_name(inpainter.model),
            "gamma": inpainter.gamma, "refine_band": inpainter.refine_band,
            "image_size": list(inpainter.image_size) if inpainter.image_size else None,
            "step": inpainter.step}

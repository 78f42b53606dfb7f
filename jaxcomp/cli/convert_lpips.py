"""``jaxcomp convert lpips``: torchvision AlexNet + lpips linear layers -> a torch-free ``.npz``.

Needs the ``convert`` extra (torch). torchvision itself is not imported (only ``torch.load``), nor
is lpips: its linear-layer weights are located as a file inside the installed package, so the
CUDA-torchvision import problem (see tests/torch_helpers.py) does not arise here.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
from pathlib import Path

import numpy as np

from jaxcomp.errors import CheckpointError
from jaxcomp.models import lpips as lp

__all__ = ["default_lin_path", "load_torch_state_dict", "convert_lpips", "configure", "run"]


def default_lin_path() -> Path:
    """The lin weights shipped in the installed lpips package, ``lpips/weights/v0.1/alex.pth``.

    Returns:
      The path (found without importing lpips, whose import needs torchvision).

    Raises:
      CheckpointError: lpips is not installed or lacks the file.
    """
    spec = importlib.util.find_spec("lpips")
    if spec is None or not spec.submodule_search_locations:
        raise CheckpointError(
            "lpips package not installed: cannot find its weights/v0.1/alex.pth; install the "
            "convert extra or pass --lin LIN.pth"
        )
    path = Path(next(iter(spec.submodule_search_locations))) / "weights" / "v0.1" / "alex.pth"
    if not path.is_file():
        raise CheckpointError(f"{path}: lpips linear-layer weights not found; pass --lin LIN.pth")
    return path


def load_torch_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Reads a torch ``.pth`` state dict as numpy arrays (torch imported here only).

    Args:
      path: a ``torch.save``-d state dict, possibly wrapped as ``{"state_dict": ...}`` or
        ``{"model": ...}``.

    Returns:
      Its tensors, as float numpy arrays keyed like the state dict.

    Raises:
      CheckpointError: the file is missing, not loadable without pickled code, or not a dict.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: file not found")
    try:
        import torch
    except ImportError as e:
        raise CheckpointError(
            f"{path}: reading .pth files needs torch (install jaxcomp's convert extra)"
        ) from e
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises pickle/zip/runtime errors for bad files
        raise CheckpointError(f"{path}: cannot load as a torch state dict ({e})") from e
    for wrapper in ("state_dict", "model"):
        if isinstance(obj, dict) and isinstance(obj.get(wrapper), dict):
            obj = obj[wrapper]
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: expected a state dict, got {type(obj).__name__}")
    return {str(k): v.detach().cpu().float().numpy() for k, v in obj.items() if torch.is_tensor(v)}


def convert_lpips(
    alexnet: str | os.PathLike,
    out: str | os.PathLike,
    lin: str | os.PathLike | None = None,
) -> tuple[Path, str]:
    """Converts AlexNet + lpips lin weights to the jaxcomp LPIPS weights file.

    Args:
      alexnet: torchvision ``alexnet-owt-7be5be79.pth`` state dict (``features.N.*``), a bare
        ``features`` state dict, or a full lpips ``LPIPS`` state dict (``net.sliceK.N.*``).
      out: destination ``.npz``, written atomically.
      lin: lpips linear layers (``lin{k}.model.1.weight``). Default: the ``alexnet`` file's own,
        if it is a full lpips state dict, else the installed lpips package's v0.1 ``alex.pth``.

    Returns:
      The written path and a short description of where the lin weights came from.

    Raises:
      CheckpointError: an input is missing, unreadable or lacks a tensor.
    """
    alex_sd = load_torch_state_dict(alexnet)
    if lin is not None:
        lin_path = Path(lin)
        lin_sd = load_torch_state_dict(lin_path)
    elif lp.has_lin(alex_sd):
        lin_path, lin_sd = Path(alexnet), alex_sd
    else:
        lin_path = default_lin_path()
        lin_sd = load_torch_state_dict(lin_path)
    arrays = lp.arrays_from_state_dicts(
        alex_sd, lin_sd, alexnet_name=str(alexnet), lin_name=str(lin_path)
    )
    return lp.save_arrays(out, arrays), str(lin_path)


def configure(parser: argparse.ArgumentParser) -> None:
    """Adds the command's arguments."""
    parser.add_argument(
        "--alexnet",
        required=True,
        metavar="ALEXNET.pth",
        help="torchvision AlexNet state dict (alexnet-owt-7be5be79.pth) or a full lpips state dict",
    )
    parser.add_argument(
        "--lin",
        metavar="LIN.pth",
        help="lpips linear-layer weights (default: the installed lpips package's v0.1/alex.pth)",
    )
    parser.add_argument(
        "--out", required=True, metavar="FILE", help="output .npz (torch-free LPIPS weights)"
    )


def run(args: argparse.Namespace) -> int:
    """Runs the conversion; returns the exit status."""
    path, lin_from = convert_lpips(args.alexnet, args.out, args.lin)
    print(f"wrote {path} (AlexNet from {args.alexnet}, lin layers from {lin_from})")
    return 0

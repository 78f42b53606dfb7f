"""The one place that makes torch-based reference packages importable on this machine.

PyPI's torchvision is a CUDA build whose C++ operators are missing beside the CPU torch 2.13.0,
so ``import torchvision`` fails with "operator torchvision::nms does not exist", and so does every
package that imports it (lpips, transformers' image utilities). Defining the two operator schemas
before the first import lets the Python side load; none of the tests calls nms.
"""

from __future__ import annotations

import pytest

_patched = False


def import_torch():
    """Imports torch (skipping the test if it is absent) with the torchvision shim applied."""
    global _patched
    torch = pytest.importorskip("torch")
    if not _patched:
        try:
            lib = torch.library.Library("torchvision", "DEF")
            lib.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
            lib.define(
                "qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor"
            )
            import_torch._lib = lib  # keep the library object alive
        except RuntimeError:
            pass  # already defined (a real CPU torchvision, or a second call)
        _patched = True
    torch.set_num_threads(2)
    return torch

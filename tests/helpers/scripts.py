"""The measurement scripts under eval/ as modules (they are not on the import path)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

EVAL_DIR = Path(__file__).resolve().parents[2] / "eval"


def load_script(name: str):
    """The script ``eval/<name>.py`` as a module; importing one has no side effects (its
    allocator tuning and its work run under ``__main__``)."""
    spec = importlib.util.spec_from_file_location(f"eval_{name}", EVAL_DIR / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module

"""Imports: module-level, except the local ones that say why; the command line starts light.

A function-local import in ``jaxcomp/`` (outside ``jaxcomp/cli/``, whose modules import inside
functions by design, see its docstring) carries a ``# local: REASON`` comment, on its own line
or above its import block (the lines of imports, blank lines included, below the comment):
``optional dependency (...)``, ``circular import (...)``, ``deprecated alias`` or
``start-up time (...)``.
"""

from __future__ import annotations

import ast
import io
import subprocess
import sys
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "jaxcomp"
MARK = "# local:"


def unexplained_local_imports(source: str) -> list[int]:
    """Line numbers of the function-local imports of ``source`` without a ``# local:``
    comment on their lines or above their import block."""
    tree = ast.parse(source)
    comments: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string
    lines = source.splitlines()
    imports = [n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))]
    import_lines = {i for n in imports for i in range(n.lineno, n.end_lineno + 1)}
    local = []
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            local += [n for n in ast.walk(fn) if isinstance(n, (ast.Import, ast.ImportFrom))]
    bad = set()
    for node in local:
        if any(MARK in comments.get(i, "") for i in range(node.lineno, node.end_lineno + 1)):
            continue
        i = node.lineno - 1  # walk up over the import block (imports and blank lines)
        while i >= 1 and (i in import_lines or not lines[i - 1].strip()):
            if MARK in comments.get(i, ""):
                break
            i -= 1
        if not (i >= 1 and lines[i - 1].strip().startswith(MARK)):
            bad.add(node.lineno)
    return sorted(bad)


def test_the_check_catches_an_unexplained_local_import():
    source = '''
import os


def explained():
    # local: optional dependency (torch)
    import torch

    from safetensors import numpy


def eol():
    import torch  # local: optional dependency (torch)


def unexplained():
    x = 1
    import json
    return json, x


class C:
    def method(self):
        if True:
            from jaxcomp import graph
        # local: start-up time (a caller)
        import jax
        # an unrelated comment
        import optax
'''
    assert unexplained_local_imports(source) == [18, 25, 29]


def test_every_local_import_outside_the_cli_says_why():
    missing = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(ROOT)
        if rel.parts[:2] == ("jaxcomp", "cli"):
            continue
        missing += [f"{rel}:{line}" for line in unexplained_local_imports(path.read_text())]
    assert not missing, ("function-local imports without a '# local: REASON' comment (move "
                         "them to the module's top, or say why): " + ", ".join(missing))


# The commands whose --help (and argument errors) import no jax: those whose parsers import
# only light modules. (demo, replay, ros, eval and train inpaint parse with jax loaded.)
LIGHT = [[], ["bench"], ["check"], ["extract"], ["bag"], ["synth"], ["depth"],
         ["convert", "depth"], ["convert", "lpips"], ["convert", "resnet18"],
         ["train", "depth"], ["train", "dynamics"]]  # fmt: skip


@pytest.mark.parametrize("words", LIGHT, ids=[" ".join(w) or "jaxcomp" for w in LIGHT])
def test_help_imports_neither_jax_nor_flax(words):
    code = f"""
import contextlib, io, sys
import jaxcomp.cli
assert not {{"jax", "flax"}} & set(sys.modules), "import jaxcomp.cli imported jax"
from jaxcomp.cli import main
with contextlib.redirect_stdout(io.StringIO()):
    try:
        main({[*words, "--help"]!r})
    except SystemExit as e:
        assert e.code == 0, e.code
print(sorted(m for m in ("jax", "flax", "orbax", "optax", "torch") if m in sys.modules))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout

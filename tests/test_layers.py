"""The package's import graph reads top to bottom: no module imports from a layer above its
own, and the packages import each other without a circle (imports inside functions count)."""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "jaxcomp"

# Bottom to top. A module's group is its first name under jaxcomp (jaxcomp.apps.demo -> apps).
LAYERS = [
    {"jaxcomp", "errors", "domains", "_io", "_malloc", "_progress", "interrupts"},  # base
    {"camera", "kinematics", "ground", "render", "fill", "baselines", "checkpoint", "training",
     "data"},
    {"models"},  # the networks and their own checkpoint loaders
    {"metrics", "pipeline"},  # the scores; the graph's stages joined into one jit
    {"graph"},  # the one assembly layer: settings -> (PipelineConfig, params)
    {"losses", "adapt", "tasks", "evaluation"},  # learning and evaluation
    {"runtime"},  # the live runtime
    {"apps"},  # demo, bench, replay, ros
    {"cli"},  # the command line
]
# Deprecated aliases of moved modules (removed in 0.3): they import the new place by design.
SHIMS = {"jaxcomp.fillers", "jaxcomp.demo", "jaxcomp.bench", "jaxcomp.runtime.replay",
         "jaxcomp.runtime.ros", "jaxcomp.dynamics"}
LAYER = {g: i for i, gs in enumerate(LAYERS) for g in gs}


def _module(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _group(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "jaxcomp"


def _imports(tree: ast.AST):
    """Every jaxcomp module a tree imports, outside module-level ``__getattr__`` (the lazy
    deprecated aliases)."""
    skip = {id(n) for f in ast.walk(tree) if isinstance(f, ast.FunctionDef)
            and f.name == "__getattr__" for n in ast.walk(f)}
    for n in ast.walk(tree):
        if id(n) in skip:
            continue
        if isinstance(n, ast.ImportFrom) and n.level == 0 and n.module:
            if n.module == "jaxcomp":
                yield from (f"jaxcomp.{a.name}" for a in n.names)
            elif n.module.startswith("jaxcomp."):
                yield n.module
        elif isinstance(n, ast.Import):
            yield from (a.name for a in n.names if a.name.startswith("jaxcomp"))


def _edges():
    edges = []
    for path in sorted(PKG.rglob("*.py")):
        src = _module(path)
        if src in SHIMS:
            continue
        for dst in _imports(ast.parse(path.read_text())):
            edges.append((src, dst))
    return edges


def test_every_group_has_a_layer():
    groups = {_group(_module(p)) for p in PKG.rglob("*.py") if _module(p) not in SHIMS}
    assert groups <= set(LAYER), sorted(groups - set(LAYER))


def test_no_module_imports_from_a_layer_above_its_own():
    up = [f"{s} -> {d}" for s, d in _edges()
          if _group(d) in LAYER and LAYER[_group(d)] > LAYER[_group(s)]]
    assert not up, up


def test_the_groups_import_each_other_without_a_circle():
    graph = defaultdict(set)
    for s, d in _edges():
        if _group(s) != _group(d):
            graph[_group(s)].add(_group(d))
    state: dict[str, int] = {}

    def visit(g, path):
        state[g] = 1
        for h in sorted(graph[g]):
            if state.get(h) == 1:
                raise AssertionError(" -> ".join([*path, g, h]))
            if h not in state:
                visit(h, [*path, g])
        state[g] = 2

    for g in sorted(graph):
        if g not in state:
            visit(g, [])


def test_the_check_can_fail():
    # An upward import written into a stage module is reported.
    tree = ast.parse("def f():\n    from jaxcomp.apps import demo\n")
    assert list(_imports(tree)) == ["jaxcomp.apps"]
    assert LAYER[_group("jaxcomp.apps.demo")] > LAYER[_group("jaxcomp.camera")]

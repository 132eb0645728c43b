"""Imports inside the add-on's glue (``blender/``, ``operators/``, ``panels/``, the add-on's
``__init__.py``) run one way, down the layers of :data:`LAYERS`, with no circle anywhere.

Catches what once made the glue a knot: the bake's frame loop living in the cache-format module
(``bake -> handlers -> lighting -> bake``), a property's update callback importing the handlers
(``properties -> handlers -> lighting -> properties``), and lazy imports inside functions that hid
those circles (they count here like any other import). Pure ``ast``: no bpy needed.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
GLUE = ("blender", "operators", "panels", "__init__.py")

#: bottom first; a module imports only from its own layer or lower ones (and never in a circle)
LAYERS = (
    ("readers and settings", ("blender/readers", "blender/material_optics.py",
                              "blender/fluid.py", "blender/grid_choice.py",
                              "blender/source_visibility.py", "blender/kernel_setup.py",
                              "blender/properties.py")),
    ("scene translation", ("blender/sources.py", "blender/nodes.py")),
    ("cache format", ("blender/bake.py",)),
    ("lighting", ("blender/lighting.py",)),
    ("renders' culling", ("blender/culling.py",)),
    ("handlers", ("blender/handlers.py", "blender/render_checks.py")),
    ("baking", ("blender/baking.py",)),
    ("user interface", ("operators", "panels")),
    ("add-on", ("__init__.py", "blender/__init__.py")),
)


def glue_files() -> list[Path]:
    out = []
    for place in GLUE:
        p = ROOT / place
        out += [p] if p.is_file() else sorted(p.rglob("*.py"))
    return out


def _package(path: Path) -> Path:
    return path.parent


def _module_file(base: Path, name: str) -> Path | None:
    """The file of module ``name`` inside folder ``base`` (a package's ``__init__.py``)."""
    for cand in (base / f"{name}.py", base / name / "__init__.py"):
        if cand.is_file():
            return cand
    return None


def glue_imports(path: Path, root: Path = ROOT) -> set[Path]:
    """The glue files ``path`` imports (relative imports, at any depth of the file, lazy ones
    included); the core and outside packages are left out."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if not isinstance(node, ast.ImportFrom) or not node.level:
            continue
        base = _package(path)
        for _ in range(node.level - 1):
            base = base.parent
        for part in (node.module or "").split(".") if node.module else []:
            base = base / part
        if not base.is_relative_to(root) or base.relative_to(root).parts[:1] == ("cloudmatrix",):
            continue
        for alias in node.names:
            # a module of the package, else a name from the package's __init__.py
            target = _module_file(base, alias.name) or _module_file(base.parent, base.name)
            if target is not None and target != path and _in_glue(target, root):
                out.add(target)
    return out


def _in_glue(path: Path, root: Path = ROOT) -> bool:
    rel = path.relative_to(root).as_posix()
    return any(rel == g or rel.startswith(g + "/") for g in GLUE)


def layer_of(path: Path, root: Path = ROOT) -> int | None:
    rel = path.relative_to(root).as_posix()
    best = None  # the most specific entry wins (blender/__init__.py over blender/...)
    for i, (_name, places) in enumerate(LAYERS):
        for place in places:
            if rel == place or rel.startswith(place + "/"):
                if best is None or len(place) > best[1]:
                    best = (i, len(place))
    return None if best is None else best[0]


def _rel(p: Path) -> str:
    return p.relative_to(ROOT).as_posix()


def find_cycle(graph: dict[Path, set[Path]]) -> list[Path] | None:
    """One import circle of ``graph`` (its files in order), or None."""
    state: dict[Path, int] = {}
    stack: list[Path] = []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_every_glue_module_has_a_layer():
    """A new glue module must be placed in LAYERS (or the layering says nothing about it)."""
    missing = [_rel(f) for f in glue_files() if layer_of(f) is None]
    assert not missing, f"add these to LAYERS in {Path(__file__).name}: {missing}"


def test_glue_imports_run_down_the_layers():
    wrong = []
    for f in glue_files():
        for t in glue_imports(f):
            if layer_of(f) is not None and layer_of(t) is not None and layer_of(t) > layer_of(f):
                wrong.append(f"{_rel(f)} ({LAYERS[layer_of(f)][0]}) imports {_rel(t)} "
                             f"({LAYERS[layer_of(t)][0]})")
    assert not wrong, "\n".join(wrong)


def test_glue_has_no_import_circle():
    graph = {f: glue_imports(f) for f in glue_files()}
    cycle = find_cycle(graph)
    assert cycle is None, " -> ".join(_rel(p) for p in cycle)


@pytest.fixture
def toy_glue(tmp_path):
    (tmp_path / "blender").mkdir()
    (tmp_path / "cloudmatrix").mkdir()
    (tmp_path / "cloudmatrix" / "__init__.py").write_text("")
    (tmp_path / "__init__.py").write_text("from .blender import handlers\n")
    (tmp_path / "blender" / "__init__.py").write_text("")
    return tmp_path


def test_checker_sees_lazy_and_package_imports(toy_glue):
    """The checker itself: a lazy import inside a function counts, ``from . import x`` and
    ``from .x import name`` both resolve to x, the core is left out, and a circle is found."""
    b = toy_glue / "blender"
    (b / "lighting.py").write_text("from .. import cloudmatrix as cm\nfrom .bake import PROBLEMS\n")
    (b / "bake.py").write_text("def steps():\n    from . import lighting\n")
    graph = {p: glue_imports(p, toy_glue) for p in (b / "lighting.py", b / "bake.py")}
    assert graph[b / "lighting.py"] == {b / "bake.py"}
    assert graph[b / "bake.py"] == {b / "lighting.py"}
    assert find_cycle(graph) == [b / "bake.py", b / "lighting.py", b / "bake.py"]
    # handlers.py is not there: the name then comes from blender/__init__.py
    assert glue_imports(toy_glue / "__init__.py", toy_glue) == {b / "__init__.py"}

"""Imports outside the add-on's glue run one way: tools -> sample_scenes -> extension_files, and
tools -> benchmarks -> sample_scenes and cloudmatrix (tools.lookdev reuses the study's image
metrics); the core imports nothing of the project but itself.

Catches an upward import creeping back: ``sample_scenes`` reaching into ``tools`` (as it once
did for the build's file list), the core importing the benchmarks' brute-force reference or the
bpy glue, or ``extension_files`` depending on what it serves.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PROJECT = {"blender", "operators", "panels", "cloudmatrix", "benchmarks", "tools", "sample_scenes",
           "extension_files", "tests"}

#: folder or module -> the project packages it may import (absolute imports, first component)
ALLOWED = {
    "cloudmatrix": set(),
    "extension_files.py": set(),
    "benchmarks": {"cloudmatrix", "benchmarks", "sample_scenes", "extension_files"},
    "sample_scenes": {"cloudmatrix", "extension_files", "sample_scenes"},
    "tools": {"benchmarks", "cloudmatrix", "extension_files", "sample_scenes", "tools"},
}


def project_imports(path: Path) -> set[str]:
    """First components of the project modules ``path`` imports; ``..`` in the core counts as
    the add-on (its parent package)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                out.add(node.module.split(".")[0])
            elif node.level > 1 and path.is_relative_to(ROOT / "cloudmatrix"):
                out.add("blender")  # above the core: the add-on
    return out & PROJECT


def _files(place: str) -> list[Path]:
    p = ROOT / place
    return [p] if p.is_file() else sorted(p.rglob("*.py"))


@pytest.mark.parametrize("place", sorted(ALLOWED))
def test_imports_run_one_way(place):
    wrong = {f"{f.relative_to(ROOT)} imports {', '.join(sorted(bad))}"
             for f in _files(place) if (bad := project_imports(f) - ALLOWED[place])}
    assert not wrong, "\n".join(sorted(wrong))


def test_checker_sees_an_upward_import(tmp_path):
    """The checker itself: an absolute import and the core's ``from .. import`` both count."""
    f = tmp_path / "x.py"
    f.write_text("import numpy\nfrom tools import build_extension\nfrom . import y\n")
    assert project_imports(f) == {"tools"}

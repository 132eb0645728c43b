"""What the CloudMatrix extension is made of: the code it ships and its manifest for one platform.

Shared by ``tools/build_extension.py`` (the installable zip) and ``sample_scenes/_common.py`` (a
copy of this working tree installed for scripts), so both ship the same files. Imports nothing of
the project: anything may import it. Not itself part of the extension.
"""

from __future__ import annotations

import platform
import re
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent
#: what the add-on runs: its entry module, the bpy glue, operators, panels and the bpy-free core
#: (the references and measurements in benchmarks/ stay out)
CODE = ("__init__.py", "blender", "operators", "panels", "cloudmatrix")
#: left out of every copied folder
IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", "*_test.py", ".*")


def copy_code(dst: Path, core: Path | None = None) -> None:
    """Copy CODE from the working tree into the existing folder ``dst``; ``core`` replaces
    ``cloudmatrix/`` (default: the working tree's)."""
    for name in CODE:
        src = (core or ROOT / name) if name == "cloudmatrix" else ROOT / name
        if src.is_dir():
            shutil.copytree(src, dst / name, ignore=IGNORE)
        else:
            shutil.copy2(src, dst / name)


def host_platform() -> str:
    """This machine's Blender platform name, e.g. ``linux-x64``."""
    m = platform.machine().lower()
    arch = "arm64" if m in {"arm64", "aarch64"} else "x64"
    osname = {"linux": "linux", "darwin": "macos", "win32": "windows"}.get(sys.platform, "linux")
    return f"{osname}-{arch}"


def manifest_text(src: str, plats: list[str], wheels: list[str]) -> str:
    """The manifest with ``platforms`` and ``wheels`` replaced (comments elsewhere kept)."""

    def block(key, items):
        body = "".join(f'  "{x}",\n' for x in items)
        return f"{key} = [\n{body}]\n"

    out = re.sub(r"(?ms)^platforms\s*=\s*\[.*?\]\s*\n", lambda _m: block("platforms", plats), src)
    out = re.sub(r"(?ms)^wheels\s*=\s*\[.*?\]\s*\n", lambda _m: block("wheels", wheels), out)
    if not wheels:
        out = re.sub(r"(?ms)^wheels\s*=\s*\[\s*\]\s*\n", "", out)
    return out

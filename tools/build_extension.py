"""Build the installable CloudMatrix extension zip.

    .venv/bin/python tools/build_extension.py [--platform linux-x64] [--out dist] [--no-wheels]

1. Reads ``blender_manifest.toml``; picks the wheels of the target platform (host by default).
2. Fetches missing wheels with ``pip download`` by pinned name into ``build/wheels/`` (a cache:
   later builds are offline).
3. Stages manifest (only that platform and its wheels), ``__init__.py``, ``blender/``,
   ``operators/``, ``panels/``, the core ``cloudmatrix/`` and ``wheels/`` in ``build/stage/``.
4. Validates and builds with Blender's own extension CLI (``blender_ext.py`` shipped in the
   ``bpy`` package: ``validate`` and ``build``); without it, an equivalent manifest check in Python
   and a plain zip.

Writes ``dist/cloudmatrix-<version>.zip`` and prints its path.
"""

from __future__ import annotations

import argparse
import importlib.util
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from extension_files import copy_code, host_platform, manifest_text  # noqa: E402

#: wheel platform tag fragment -> Blender platform name
WHEEL_PLATFORMS = {
    "manylinux_2_28_x86_64": "linux-x64",
    "manylinux_2_28_aarch64": "linux-arm64",
    "win_amd64": "windows-x64",
    "macosx_11_0_arm64": "macos-arm64",
    "macosx_10_15_x86_64": "macos-x64",
}
BLENDER_PLATFORMS = {"linux-x64", "linux-arm64", "windows-x64", "macos-arm64", "macos-x64"}
SEMVER = re.compile(r"^\d+\.\d+\.\d+$")
ID_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


def wheel_platform(name: str) -> str | None:
    """Blender platform of a wheel file name; None for a pure-Python (any) wheel."""
    tag = name[:-4].split("-")[-1]
    if tag == "any":
        return None
    for frag, plat in WHEEL_PLATFORMS.items():
        if frag in tag:
            return plat
    raise SystemExit(f"wheel {name}: unknown platform tag {tag!r} (add it to WHEEL_PLATFORMS)")


def wheel_spec(name: str) -> tuple[str, str, str, str]:
    """(distribution, version, python tag, platform tag) from a wheel file name."""
    parts = name[:-4].split("-")
    return parts[0], parts[1], parts[2], parts[-1]


def fetch_wheel(name: str, cache: Path, offline: bool) -> Path:
    path = cache / name
    if path.is_file():
        return path
    if offline:
        raise SystemExit(f"wheel {name} is not in {cache} and --offline was given")
    cache.mkdir(parents=True, exist_ok=True)
    dist, ver, py, plat = wheel_spec(name)
    cmd = [
        sys.executable,
        "-m",
        "pip",
        "download",
        "--no-deps",
        "--only-binary=:all:",
        "-d",
        str(cache),
        f"{dist}=={ver}",
    ]
    if plat != "any":
        cmd += [
            "--platform",
            plat,
            "--python-version",
            py.removeprefix("cp"),
            "--implementation",
            "cp",
        ]
    print("fetching", name, flush=True)
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    if not path.is_file():  # pip normalises names (OpenEXR -> openexr); find it case-insensitively
        for p in cache.iterdir():
            if p.name.lower() == name.lower():
                return p
        raise SystemExit(f"pip did not produce {name} in {cache}")
    return path


def check_manifest(m: dict) -> list[str]:
    """Python equivalent of Blender's manifest validation (used when blender_ext.py is missing)."""
    errs = []
    need = (
        "schema_version",
        "id",
        "version",
        "name",
        "tagline",
        "maintainer",
        "type",
        "blender_version_min",
        "license",
    )
    errs += [f"missing key: {k}" for k in need if k not in m]
    if m.get("schema_version") != "1.0.0":
        errs.append("schema_version must be 1.0.0")
    if not ID_RE.match(str(m.get("id", ""))):
        errs.append("id must be an identifier")
    for k in ("version", "blender_version_min"):
        if k in m and not SEMVER.match(str(m[k])):
            errs.append(f"{k} must be X.Y.Z")
    if m.get("type") not in {"add-on", "theme"}:
        errs.append("type must be add-on or theme")
    tag = str(m.get("tagline", ""))
    if len(tag) > 64 or tag.endswith((".", "!", "?")):
        errs.append("tagline: at most 64 characters, no closing punctuation")
    lic = m.get("license", [])
    if not lic or not all(str(x).startswith("SPDX:") for x in lic):
        errs.append("license must be a list of SPDX: identifiers")
    for p in m.get("platforms", []):
        if p not in BLENDER_PLATFORMS:
            errs.append(f"unknown platform {p}")
    for k, v in m.get("permissions", {}).items():
        if k not in {"files", "network", "clipboard", "camera", "microphone"}:
            errs.append(f"unknown permission {k}")
        if not isinstance(v, str) or not v or len(v) > 64 or v.endswith("."):
            errs.append(f"permission {k}: reason of 1-64 characters, no closing period")
    for w in m.get("wheels", []):
        if not w.startswith("./wheels/") or not w.endswith(".whl"):
            errs.append(f"wheel path {w} must be ./wheels/*.whl")
    return errs


def blender_ext_cli() -> Path | None:
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        return None
    base = Path(next(iter(spec.submodule_search_locations)))
    found = sorted(base.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    return found[-1] if found else None


def stage(args) -> tuple[Path, dict]:
    src_text = (ROOT / "blender_manifest.toml").read_text()
    manifest = tomllib.loads(src_text)
    plat = args.platform or host_platform()
    if plat not in manifest.get("platforms", [plat]):
        raise SystemExit(f"platform {plat} is not in the manifest's platforms")
    wheels = []
    if not args.no_wheels:
        for w in manifest.get("wheels", []):
            wp = wheel_platform(Path(w).name)
            if wp is None or wp == plat:
                wheels.append(Path(w).name)
    out = ROOT / "build" / "stage" / manifest["id"]
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    core = Path(args.core) if args.core else ROOT / "cloudmatrix"
    if not (core / "__init__.py").is_file():
        raise SystemExit(f"core package not found: {core}/__init__.py")
    copy_code(out, core)
    if wheels:
        (out / "wheels").mkdir()
        cache = Path(args.wheels_cache)
        for w in wheels:
            shutil.copy2(fetch_wheel(w, cache, args.offline), out / "wheels" / w)
    text = manifest_text(src_text, [plat], [f"./wheels/{w}" for w in wheels])
    (out / "blender_manifest.toml").write_text(text)
    staged = tomllib.loads(text)
    errs = check_manifest(staged)
    if errs:
        raise SystemExit("manifest errors:\n  " + "\n  ".join(errs))
    return out, staged


def build(args) -> Path:
    out, m = stage(args)
    dist = Path(args.out)
    dist.mkdir(parents=True, exist_ok=True)
    target = dist / f"{m['id']}-{m['version']}.zip"
    if target.exists():
        target.unlink()
    cli = None if args.no_blender_cli else blender_ext_cli()
    if cli is not None:
        run = [sys.executable, str(cli)]
        subprocess.run(run + ["validate", str(out)], check=True)
        subprocess.run(
            run + ["build", "--source-dir", str(out), "--output-filepath", str(target)],
            check=True,
            stdout=None if args.verbose else subprocess.DEVNULL,
        )
    else:
        print("blender_ext.py not found: plain zip (manifest checked in Python)")
        with zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as z:
            for p in sorted(out.rglob("*")):
                if p.is_file():
                    z.write(p, p.relative_to(out).as_posix())
    with zipfile.ZipFile(target) as z:
        names = set(z.namelist())
    for need in ("blender_manifest.toml", "__init__.py", "cloudmatrix/__init__.py"):
        if need not in names:
            raise SystemExit(f"{target}: {need} missing from the zip")
    return target


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--platform", help="Blender platform (default: this machine's)")
    ap.add_argument("--out", default=str(ROOT / "dist"), help="output folder (default dist/)")
    ap.add_argument("--wheels-cache", default=str(ROOT / "build" / "wheels"))
    ap.add_argument("--offline", action="store_true", help="never run pip download")
    ap.add_argument(
        "--no-wheels",
        action="store_true",
        help="bundle no wheels (for a Python that already has OpenEXR)",
    )
    ap.add_argument("--core", help="core package folder (default: ./cloudmatrix)")
    ap.add_argument("--no-blender-cli", action="store_true", help="skip blender_ext.py")
    ap.add_argument("--verbose", action="store_true")
    args = ap.parse_args(argv)
    print(build(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Build the installable CloudMatrix extension zips, one per Blender platform.

    .venv/bin/python tools/build_extension.py [--platform linux-x64 | --all-platforms]
                                              [--out dist] [--no-wheels] [--offline]

1. Reads ``blender_manifest.toml`` (its ``platforms``) and the pins of the bundled wheels
   (``BUNDLED``: OpenEXR, numba, llvmlite) from ``requirements.txt``.
2. Finds each platform's wheels in ``build/wheels/`` or fetches them once with ``pip download``
   (pinned name, ``--only-binary``, that platform's tag, CPython 3.11): unmodified PyPI wheels.
3. Stages manifest (the chosen platforms and their wheels), ``__init__.py``, ``blender/``,
   ``operators/``, ``panels/``, the core ``cloudmatrix/`` and ``wheels/`` in ``build/stage/``.
4. Builds with Blender's own extension CLI (``blender_ext.py`` shipped in the ``bpy`` package:
   ``build --split-platforms``, one zip per platform holding only its own wheels) and checks every
   zip with its ``validate``; without the CLI, a manifest check in Python and plain zips.

Default: the host platform only (what the tests install). ``--all-platforms``: every platform of
the manifest. Writes ``dist/cloudmatrix-<version>-<platform>.zip`` and prints each path (the host's
last), with its size.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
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

PYTHON = "3.11"

#: distributions bundled as wheels; their versions are the pins in requirements.txt
BUNDLED = ("OpenEXR", "numba", "llvmlite")
#: Blender platform -> ``pip download --platform`` tag (pip also takes older glibc / macOS wheels)
PIP_PLATFORMS = {
    "linux-x64": "manylinux_2_28_x86_64",
    "linux-arm64": "manylinux_2_28_aarch64",
    "windows-x64": "win_amd64",
    "macos-arm64": "macosx_12_0_arm64",
    "macos-x64": "macosx_10_15_x86_64",
}
#: pinned wheels that do not exist for a platform: numba 0.68.1 and llvmlite 0.50.0 publish no
#: macOS x86-64 wheel (``pip download --no-deps --only-binary=:all: --platform macosx_15_0_x86_64
#: --python-version 3.11 numba==0.68.1`` finds none); that zip runs the core's NumPy path
MISSING = {"macos-x64": {"numba", "llvmlite"}}
#: wheel platform tag: operating system prefix / machine suffix -> Blender's names
_WHEEL_OS = (
    ("manylinux", "linux"),
    ("musllinux", "linux"),
    ("linux", "linux"),
    ("win", "windows"),
    ("macosx", "macos"),
)
_WHEEL_ARCH = (("x86_64", "x64"), ("amd64", "x64"), ("aarch64", "arm64"), ("arm64", "arm64"))
BLENDER_PLATFORMS = set(PIP_PLATFORMS)
SEMVER = re.compile(r"^\d+\.\d+\.\d+$")
ID_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


def wheel_platform(name: str) -> str | None:
    """Blender platform of a wheel file name; None for a pure-Python (any) wheel.

    A compressed tag set (``manylinux_2_27_x86_64.manylinux_2_28_x86_64``) names one platform.
    """
    tags = name[:-4].split("-")[-1].split(".")
    if tags == ["any"]:
        return None
    found = set()
    for tag in tags:
        osname = next((b for w, b in _WHEEL_OS if tag.startswith(w)), None)
        arch = next((b for w, b in _WHEEL_ARCH if tag.endswith(w)), None)
        if osname is None or arch is None:
            raise SystemExit(f"wheel {name}: unknown platform tag {tag!r} (see _WHEEL_OS/_ARCH)")
        found.add(f"{osname}-{arch}")
    if len(found) != 1:
        raise SystemExit(f"wheel {name}: tags name several platforms {sorted(found)}")
    return found.pop()


def wheel_spec(name: str) -> tuple[str, str, str, str]:
    """(distribution, version, python tag, platform tag) from a wheel file name."""
    parts = name[:-4].split("-")
    return parts[0], parts[1], parts[2], parts[-1]


def pins(path: Path = ROOT / "requirements.txt") -> dict[str, str]:
    """``{distribution: version}`` of every ``name==version`` line (names as written)."""
    out = {}
    for line in path.read_text().splitlines():
        m = re.match(r"^\s*([A-Za-z0-9_.-]+)==([^\s#;]+)", line)
        if m:
            out[m.group(1)] = m.group(2)
    return out


def _normal(dist: str) -> str:
    return re.sub(r"[-_.]+", "_", dist).lower()


def cached_wheel(dist: str, version: str, plat: str, cache: Path) -> Path | None:
    """The cached wheel of ``dist==version`` for CPython 3.11 on ``plat``, if there is one."""
    if not cache.is_dir():
        return None
    py = "cp" + PYTHON.replace(".", "")
    for p in sorted(cache.glob("*.whl")):
        d, v, tag, _plat = wheel_spec(p.name)
        if _normal(d) == _normal(dist) and v == version and tag in (py, "py3", "py2.py3"):
            if wheel_platform(p.name) in (plat, None):
                return p
    return None


def fetch_wheel(dist: str, version: str, plat: str, cache: Path, offline: bool) -> Path:
    """The wheel from the cache, fetched once by pinned name with ``pip download``."""
    found = cached_wheel(dist, version, plat, cache)
    if found is not None:
        return found
    if offline:
        raise SystemExit(f"no {dist}=={version} wheel for {plat} in {cache} and --offline given")
    cache.mkdir(parents=True, exist_ok=True)
    cmd = [
        sys.executable,
        "-m",
        "pip",
        "download",
        "--no-deps",
        "--only-binary=:all:",
        "-d",
        str(cache),
        f"{dist}=={version}",
        "--platform",
        PIP_PLATFORMS[plat],
        "--python-version",
        PYTHON,
        "--implementation",
        "cp",
    ]
    print(f"fetching {dist}=={version} for {plat}", file=sys.stderr, flush=True)
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    found = cached_wheel(dist, version, plat, cache)
    if found is None:
        raise SystemExit(f"pip did not produce a {dist}=={version} wheel for {plat} in {cache}")
    return found


def platform_wheels(plat: str, cache: Path, offline: bool) -> list[Path]:
    """The bundled wheels of one platform (numba and llvmlite together or not at all)."""
    pinned = {_normal(k): v for k, v in pins().items()}
    out = []
    for dist in BUNDLED:
        if dist in MISSING.get(plat, ()):
            continue
        if _normal(dist) not in pinned:
            raise SystemExit(
                f"{dist} is bundled but not pinned (name==version) in requirements.txt"
            )
        out.append(fetch_wheel(dist, pinned[_normal(dist)], plat, cache, offline))
    return out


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


def target_platforms(args, manifest: dict) -> list[str]:
    listed = list(manifest.get("platforms", []))
    if args.all_platforms:
        return listed
    plat = args.platform or host_platform()
    if listed and plat not in listed:
        raise SystemExit(f"platform {plat} is not in the manifest's platforms {listed}")
    return [plat]


def _place(src: Path, dst: Path) -> None:
    """Hard-link a cached wheel into the stage (same file system), else copy it."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def stage(args) -> tuple[Path, dict, dict[str, list[str]]]:
    """Stage the sources; returns (folder, staged manifest, {platform: its wheel names})."""
    src_text = (ROOT / "blender_manifest.toml").read_text()
    manifest = tomllib.loads(src_text)
    plats = target_platforms(args, manifest)
    cache = Path(args.wheels_cache)
    wheels = {p: [] if args.no_wheels else platform_wheels(p, cache, args.offline) for p in plats}
    out = ROOT / "build" / "stage" / manifest["id"]
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    core = Path(args.core) if args.core else ROOT / "cloudmatrix"
    if not (core / "__init__.py").is_file():
        raise SystemExit(f"core package not found: {core}/__init__.py")
    copy_code(out, core)
    names = sorted({w.name for ws in wheels.values() for w in ws})
    if names:
        (out / "wheels").mkdir()
        for ws in wheels.values():
            for w in ws:
                if not (out / "wheels" / w.name).exists():
                    _place(w, out / "wheels" / w.name)
    text = manifest_text(src_text, plats, [f"./wheels/{w}" for w in names])
    (out / "blender_manifest.toml").write_text(text)
    staged = tomllib.loads(text)
    errs = check_manifest(staged)
    if errs:
        raise SystemExit("manifest errors:\n  " + "\n  ".join(errs))
    return out, staged, {p: [w.name for w in ws] for p, ws in wheels.items()}


def zip_name(m: dict, plat: str) -> str:
    """The file name Blender's ``build --split-platforms`` gives a platform's zip."""
    return f"{m['id']}-{m['version']}-{plat.replace('-', '_')}.zip"


def _plain_zips(out: Path, dist: Path, m: dict, wheels: dict[str, list[str]]) -> None:
    """Without Blender's CLI: one zip per platform with only that platform's wheels."""
    print("blender_ext.py not found: plain zips (manifest checked in Python)", file=sys.stderr)
    for plat, own in wheels.items():
        with zipfile.ZipFile(dist / zip_name(m, plat), "w", zipfile.ZIP_DEFLATED) as z:
            for p in sorted(out.rglob("*")):
                rel = p.relative_to(out).as_posix()
                if p.is_file() and (not rel.startswith("wheels/") or p.name in own):
                    z.write(p, rel)


def check_zip(path: Path, plat: str, own: list[str]) -> None:
    """The zip holds the code and exactly this platform's wheels."""
    with zipfile.ZipFile(path) as z:
        names = set(z.namelist())
    for need in ("blender_manifest.toml", "__init__.py", "cloudmatrix/__init__.py"):
        if need not in names:
            raise SystemExit(f"{path}: {need} missing from the zip")
    inside = sorted(n.removeprefix("wheels/") for n in names if n.startswith("wheels/"))
    if inside != sorted(own):
        raise SystemExit(f"{path}: wheels {inside}, expected {sorted(own)} for {plat}")
    if bad := [w for w in inside if wheel_platform(w) not in (plat, None)]:
        raise SystemExit(f"{path}: wheels of another platform: {bad}")


def build(args) -> list[Path]:
    """Build (and validate) one zip per target platform; returns their paths, the host's last."""
    out, m, wheels = stage(args)
    dist = Path(args.out)
    dist.mkdir(parents=True, exist_ok=True)
    targets = {p: dist / zip_name(m, p) for p in wheels}
    for t in targets.values():
        if t.exists():
            t.unlink()
    cli = None if args.no_blender_cli else blender_ext_cli()
    if cli is not None:
        run = [sys.executable, str(cli)]
        quiet = None if args.verbose else subprocess.DEVNULL
        subprocess.run(run + ["validate", str(out)], check=True, stdout=quiet)
        cmd = ["build", "--split-platforms", "--source-dir", str(out), "--output-dir", str(dist)]
        subprocess.run(run + cmd, check=True, stdout=quiet)
        for t in targets.values():  # Blender's validator on each finished zip
            subprocess.run(run + ["validate", str(t)], check=True, stdout=quiet)
    else:
        _plain_zips(out, dist, m, wheels)
    for plat, t in targets.items():
        check_zip(t, plat, wheels[plat])
    host = host_platform()
    return sorted(targets.values(), key=lambda t: t == targets.get(host))


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--platform", help="Blender platform (default: this machine's)")
    which.add_argument(
        "--all-platforms", action="store_true", help="one zip for every platform of the manifest"
    )
    ap.add_argument("--out", default=str(ROOT / "dist"), help="output folder (default dist/)")
    ap.add_argument("--wheels-cache", default=str(ROOT / "build" / "wheels"))
    ap.add_argument("--offline", action="store_true", help="never run pip download")
    ap.add_argument(
        "--no-wheels",
        action="store_true",
        help="bundle no wheels (for a Python that already has OpenEXR and, optionally, numba)",
    )
    ap.add_argument("--core", help="core package folder (default: ./cloudmatrix)")
    ap.add_argument("--no-blender-cli", action="store_true", help="skip blender_ext.py")
    ap.add_argument("--verbose", action="store_true")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    for path in build(parse_args(argv)):
        print(f"{path.stat().st_size / 2**20:7.1f} MiB  {path}", file=sys.stderr)
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())

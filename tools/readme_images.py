"""The README's two pictures, rendered again from nothing with the samples' own settings.

    .venv/bin/python -m tools.readme_images [--out out/readme] [--only sunset|demo]

- ``docs/images/sunset.png``: ``tools.render sunset`` (a still, 640 x 360, the stills' 2 EEVEE
  samples), its first frame.
- ``docs/images/demo_sheet.png``: ``tools.render animation`` (``make demo``: 10 frames at 480 x
  270, 1 sample), its contact sheet.

Each render runs in a process of its own, as ``make demo`` does, and prints its own progress
lines; the renders stay in ``OUT/NAME`` (scene .blend, EXR and PNG frames) to look at.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
IMAGES = ROOT / "docs" / "images"

#: picture -> (sample, the render's file that becomes it)
PICTURES = {
    "sunset": ("sunset", "frame_0001.png", "sunset.png"),
    "demo": ("animation", "contact_sheet.png", "demo_sheet.png"),
}


def render(name: str, out: Path) -> Path:
    """Render one picture's sample into ``out / name`` and copy the picture into docs/images."""
    sample, produced, picture = PICTURES[name]
    folder = out / name
    cmd = [sys.executable, "-m", "tools.render", sample, "--out", str(folder)]
    if name != "demo":  # a still: its first frame only
        cmd += ["--frames", "1", "--no-sheet"]
    t = time.perf_counter()
    subprocess.run(cmd, cwd=ROOT, check=True)
    src = folder / produced
    if not src.is_file():
        raise SystemExit(f"{name}: the render wrote no {src}")
    dst = IMAGES / picture
    shutil.copyfile(src, dst)
    print(f"{name}: {dst.relative_to(ROOT)} from {src} ({time.perf_counter() - t:.0f} s)",
          flush=True)
    return dst


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/readme"))
    ap.add_argument("--only", choices=sorted(PICTURES), action="append",
                    help="only this picture (repeatable)")
    args = ap.parse_args(argv)
    for name in args.only or list(PICTURES):
        render(name, args.out.resolve())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Speed of the metaball-object fill (cloudmatrix.fill) on 3000 elements, against a baseline.

The figure that tests/blender/test_sources.py once asserted with a clock (3000 ball elements
filled for a budget of 5000 "in under 2 s") lives here. The baseline, timed in the same run, is the
plain field: every element against every lattice point, in chunks (no spatial hash; timed on
every 8th point and scaled, since it is linear in the points). Speeds are
given as ratios (fastest and median of the repeats), since this machine's speed wanders.

    .venv/bin/python benchmarks/bench_fill.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from cloudmatrix import budget, fill  # noqa: E402


def elements(n=3000, seed=1, mixed=False) -> fill.MetaElements:
    rng = np.random.default_rng(seed)
    el = fill.MetaElements.balls(rng.normal(size=(n, 3)) * (3.0, 2.0, 1.0), 0.6)
    if mixed:  # every element type, rotated and sized
        el.types[:] = rng.integers(0, len(fill.ELEMENT_TYPES), n)
        el.size[:] = rng.uniform(0.2, 1.0, (n, 3))
        el.rotation[:] = fill.quaternion_matrices(rng.normal(size=(n, 4)))
    return el


def plain_field(points, el, chunk=256) -> np.ndarray:
    """The baseline: the ball field of every element at every point, no spatial hash."""
    out = np.zeros(len(points))
    sign = el.signed_stiffness()
    for p0 in range(0, len(points), chunk):
        p = points[p0 : p0 + chunk]
        d2 = ((p[:, None, :] - el.co[None]) ** 2).sum(-1) / el.radius[None] ** 2
        out[p0 : p0 + chunk] = (np.clip(1 - d2, 0, None) ** 3) @ sign
    return out


def lattice(el, spacing):
    lo, hi = fill.positive_bounds(el)
    axes = [
        np.arange(np.floor(a / spacing), np.ceil(b / spacing)) * spacing
        for a, b in zip(lo, hi, strict=True)
    ]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def timed(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    el = elements()
    sp = budget.fill_spacing(fill.metaball_volume(el), budget.Budget(5000))
    pts = lattice(el, sp)
    part = pts[::8]  # the baseline on every 8th point, times 8 (it is linear in the points)
    base = tuple(8 * t for t in timed(lambda: plain_field(part, el), args.repeat))
    hashed = timed(lambda: fill.metaball_field(pts, el), args.repeat)
    whole = timed(lambda: fill.fill_metaball(el, sp), args.repeat)
    mixed = elements(mixed=True)
    shaped = timed(lambda: fill.metaball_field(pts, mixed), args.repeat)
    print(f"3000 ball elements, budget 5000: spacing {sp:.3f}, {len(pts)} lattice points, "
          f"{len(fill.fill_metaball(el, sp))} filled")
    print(f"plain field (baseline): fastest {base[0]:.3f} s, median {base[1]:.3f} s")
    for name, t in (("hashed field", hashed), ("whole fill", whole),
                    ("hashed field, mixed types", shaped)):
        print(f"{name}: {base[0] / t[0]:.1f}x faster than the baseline (fastest), "
              f"{base[1] / t[1]:.1f}x (median)")


if __name__ == "__main__":
    main()

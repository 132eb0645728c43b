"""What a compiled kernel would cost: the sweep as a plain C loop beside the NumPy fast path.

    .venv/bin/python benchmarks/compiled_kernel.py

Evidence for issue 2's speed goal, not part of the add-on (the core stays pure NumPy): builds
benchmarks/kernel/sweep_loop.c with the system's C compiler into a temporary folder (skips with
a message when there is none), feeds it the same stencil tables and processing order as
cloudmatrix.sweep.FastPlan, and times the two sweeps of the benchmark frame (24 000-metaball
cumulus, sun then the sky in reverse over the differences) against FastPlan.sweep. Prints
figures and the largest difference (no pass/fail).
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import cloudmatrix as cm  # noqa: E402
from cloudmatrix import shapes, sweep  # noqa: E402
from cloudmatrix.first_pass import _element_size  # noqa: E402
from cloudmatrix.layout import make_layout  # noqa: E402
from cloudmatrix.optics import hg_forward_fraction  # noqa: E402

SOURCE = Path(__file__).resolve().parent / "kernel" / "sweep_loop.c"
SUN = cm.DirectionalLight((0.35, 0.25, -1.0), 1.0, (1.0, 0.96, 0.9))
SKY_STRENGTH = 0.3


def build(folder: Path):
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return None
    lib = folder / "sweep_loop.so"
    subprocess.run([cc, "-O2", "-shared", "-fPIC", str(SOURCE), "-o", str(lib)], check=True)
    fn = ctypes.CDLL(str(lib)).sweep
    fn.restype = None
    return fn


def ptr(a, kind):
    return a.ctypes.data_as(ctypes.POINTER(kind))


def main():
    mb = shapes.cumulus(24_000, seed=1)
    trans = 1.0 - mb.extinction
    scatter = mb.extinction * mb.albedo * hg_forward_fraction(0.85, 15.0)
    t0 = time.perf_counter()
    elem = _element_size(SUN, mb, cm.default_pixel_size(mb), 0.5)
    lay = make_layout(mb.centers, mb.radii, SUN, elem, float(np.tan(np.radians(15))))
    cls, (off, w_fp, w_disc, n_fp, n_disc, raw_fp) = sweep.class_tables(lay)
    tables_ms = (time.perf_counter() - t0) * 1e3
    cells = lay.shape[0] * lay.shape[1]
    args = [np.ascontiguousarray(x) for x in (off, w_fp, w_disc, raw_fp)]
    ints = [np.ascontiguousarray(x, dtype=np.int64) for x in (lay.center_flat, cls, n_fp, n_disc)]
    plan = sweep.FastPlan(lay, trans, scatter)

    with tempfile.TemporaryDirectory() as tmp:
        fn = build(Path(tmp))
        if fn is None:
            print("no C compiler found: nothing measured")
            return

        orders = {False: np.ascontiguousarray(lay.order, dtype=np.int64),
                  True: np.ascontiguousarray(lay.order[::-1], dtype=np.int64)}

        def c_sweep(matrix, reverse):
            order = orders[reverse]
            work = np.zeros(2 * cells)
            work[:cells] = matrix
            value = np.zeros(len(mb))
            fn(ptr(work, ctypes.c_double), ptr(order, ctypes.c_int64), ctypes.c_int64(len(order)),
               ptr(ints[0], ctypes.c_int64), ptr(ints[1], ctypes.c_int64),
               ptr(args[0], ctypes.c_int64), ptr(args[1], ctypes.c_double),
               ptr(args[2], ctypes.c_double), ptr(args[3], ctypes.c_double),
               ptr(ints[2], ctypes.c_int64), ptr(ints[3], ctypes.c_int64), ctypes.c_int64(off.shape[1]),
               ptr(trans, ctypes.c_double), ptr(scatter, ctypes.c_double),
               ptr(value, ctypes.c_double))
            matrix[:] = work[:cells]
            return value

        results = {}
        for name, run in (("C loop", c_sweep), ("NumPy fast", plan.sweep)):
            times = []
            for _ in range(7):
                t = time.perf_counter()
                m = np.ones(cells)
                sun = run(m, False)
                diff = np.maximum(SKY_STRENGTH - SUN.strength * m, 0.0) / SKY_STRENGTH
                sky = run(diff, True)
                times.append((time.perf_counter() - t) * 1e3)
            results[name] = (sun, sky)
            print(f"{name:>10}: two sweeps (sun, sky in reverse) {np.median(times):7.1f} ms median, "
                  f"{min(times):7.1f} ms fastest")
    (s1, k1), (s2, k2) = results["C loop"], results["NumPy fast"]
    err = max(np.abs(s1 - s2).max() / np.abs(s2).max(), np.abs(k1 - k2).max() / np.abs(k2).max())
    print(f"largest difference C vs NumPy: {err:.1e} (relative to the largest value)")
    print(f"layout and class tables (Python, shared by both): {tables_ms:.1f} ms; the NumPy path "
          f"also needs its conflict schedule (FastPlan, {plan.n_batches} levels)")


if __name__ == "__main__":
    main()

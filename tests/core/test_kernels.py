"""Kernel choice: the core without numba, CLOUDMATRIX_KERNEL, select() and warm_up().

Each case that depends on what is importable or on the environment at import runs in a fresh
interpreter, so the test process's own choice and imports do not leak in.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from cloudmatrix import kernels

ROOT = Path(__file__).resolve().parents[2]
needs_numba = pytest.mark.skipif(not kernels.available(), reason="numba cannot be imported here")

#: Makes ``import numba`` fail, as on a platform without a numba wheel.
BLOCK_NUMBA = "import sys; sys.modules['numba'] = None\n"

#: Lights a small cloud with sun, sky and beam; prints the kernel that ran.
LIGHT = """
import cloudmatrix as cm
from cloudmatrix import kernels
cloud = cm.shapes.box(200, seed=1)
res = cm.first_pass(cloud, [cm.DirectionalLight((0.3, 0.1, -1))], ambient=cm.Ambient(0.3),
                    direct=True)
assert res.intensity.shape == (200, 3) and res.intensity.min() > 0
print(res.kernel, kernels.active(), kernels.available(), kernels.warm_up() > 0)
"""


def run_python(code, kernel_env=None):
    env = {k: v for k, v in os.environ.items() if k != kernels.ENV_VAR}
    if kernel_env is not None:
        env[kernels.ENV_VAR] = kernel_env
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)


def test_core_runs_on_numpy_when_numba_cannot_be_imported():
    """Catches a core that imports numba unguarded (no windows-arm64 wheel: the add-on would
    not load) or that picks numba on "auto" without checking it imports."""
    out = run_python(BLOCK_NUMBA + LIGHT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["numpy", "numpy", "False", "False"]


def test_forcing_numba_without_numba_says_what_to_do():
    """Catches a forced numba that silently falls back (tests would run NumPy twice) or that
    fails with numba's bare ImportError instead of naming the choice and the way out."""
    code = BLOCK_NUMBA + """
from cloudmatrix import kernels
try:
    kernels.select("numba")
except ImportError as exc:
    print(exc)
"""
    out = run_python(code)
    assert out.returncode == 0, out.stderr
    assert "numba cannot be imported" in out.stdout and "'numpy'" in out.stdout
    forced = run_python(BLOCK_NUMBA + LIGHT, kernel_env="numba")
    assert forced.returncode != 0
    assert "CLOUDMATRIX_KERNEL=numba" in forced.stderr and "install numba" in forced.stderr


@needs_numba
@pytest.mark.parametrize("env, expected", [("numpy", "numpy"), ("numba", "numba"),
                                           ("auto", "numba"), ("", "numba"), (" NumPy ", "numpy")])
def test_environment_variable_forces_each_path(env, expected):
    """Catches CLOUDMATRIX_KERNEL being ignored (the tests of the NumPy path would then run
    numba) and auto not preferring numba where it imports; warm_up compiles only for numba."""
    out = run_python(LIGHT, kernel_env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [expected, expected, "True", str(expected == "numba")]


def test_unknown_kernel_names_are_refused():
    """Catches a misspelt choice that silently runs some kernel: the environment variable warns
    with the accepted names and falls back to auto (an add-on must still register), select()
    refuses."""
    out = run_python("import cloudmatrix; print(cloudmatrix.kernels._choice)", kernel_env="fortran")
    assert out.returncode == 0, out.stderr
    assert "CLOUDMATRIX_KERNEL = 'fortran'" in out.stderr and "auto, numba, numpy" in out.stderr
    assert "using 'auto'" in out.stderr and out.stdout.split() == ["auto"]
    with pytest.raises(ValueError, match="kernel = 'cuda'"):
        kernels.select("cuda")


@needs_numba
def test_select_switches_the_kernel_in_process():
    """Catches select() changing a flag that first_pass does not read."""
    import cloudmatrix as cm

    cloud = cm.shapes.box(100, seed=2)
    sun = cm.DirectionalLight((0, 0, -1))
    try:
        assert kernels.select("numpy") == "numpy"
        assert cm.first_pass(cloud, [sun]).kernel == "numpy"
        assert kernels.select("numba") == "numba"
        assert kernels.warm_up() > 0.0
        assert cm.first_pass(cloud, [sun]).kernel == "numba"
        assert cm.first_pass(cloud, [sun], method="reference").kernel == "reference"
    finally:
        kernels.select(os.environ.get(kernels.ENV_VAR) or "auto")


@needs_numba
def test_soft_kernels_short_log_and_exp_match_numpy():
    """The soft kernels' own log and exp (they vectorise where the library calls do not) over
    the range their arguments take: light / SOFT_EPS + 1 up to 2e9 for the log, -1 to 45 for
    the exp. Catches a wrong bit constant or series term, and fastmath rewriting the exponent
    arithmetic (distributing k * log 2 over a magic-number conversion cost 0.2 here once)."""
    import numpy as np
    from numba import njit

    from cloudmatrix import _numba_sweep as ns

    @njit(fastmath=True, error_model="numpy")
    def both(y, t, log_out, exp_out):
        for k in range(y.shape[0]):
            log_out[k] = ns._log_positive(y[k])
            exp_out[k] = ns._exp_in_range(t[k])

    rng = np.random.default_rng(0)
    y = np.concatenate([np.exp(rng.uniform(np.log(0.5), np.log(2e9), 4000)),
                        [0.5, 1.0, 1.0 + 1e-12, np.sqrt(0.5), np.sqrt(2.0), 2.0, 1e9 + 1.0]])
    t = np.concatenate([rng.uniform(-1.0, ns.EXP_RANGE, len(y) - 3), [0.0, -1.0, ns.EXP_RANGE]])
    log_out, exp_out = np.zeros_like(y), np.zeros_like(y)
    both(y, t, log_out, exp_out)
    assert np.abs(log_out - np.log(y)).max() < 1e-14  # absolute: the kernels keep logs
    assert (np.abs(exp_out / np.exp(t) - 1.0)).max() < 1e-13
    assert exp_out[-3] == 1.0  # exp(0) exactly, so a light left at 0 reads exactly 0


@needs_numba
def test_rim_logs_in_one_vector_loop_equal_entry_by_entry():
    """The soft kernels' rim logs, both cases' arguments taken for every entry and one picked,
    equal the entry-by-entry loop with its branch to the bit, where the new light is capped
    (incident light, most brightening) and where not, and an x past the fast exp's range takes
    the entry-by-entry loop (catches a case picked the wrong way, or its exp out of range)."""
    import numpy as np
    from numba import njit

    from cloudmatrix import _numba_sweep as ns

    @njit(fastmath=True, error_model="numpy")
    def both(ss, xs, ts, raw_fp, got_eps, log_got, log_top, top, log_ratio, low, arg, one, other):
        start, count = 3, ss.shape[0]
        ns._rim_logs(ss, xs, ts, raw_fp, 0, start, count, got_eps, log_got, log_top, top,
                     log_ratio, arg, one, low)
        ns._rim_logs_branchy(ss, xs, ts, raw_fp, 0, start, count, got_eps, log_got, log_top,
                             top, log_ratio, arg, other)

    rng = np.random.default_rng(3)
    top = 1.0 / 1e-9
    log_top, log_ratio = np.log(top + 1.0), np.log(1.25)
    capped = total = 0
    for trial in range(200):
        n = int(rng.integers(4, 60))
        ts = rng.uniform(0.0, log_top, n)
        xs = rng.uniform(-3.0, np.log(2.0), n)
        if trial == 0:
            xs[-1] = -800.0  # past EXP_RANGE: numpy's exp, entry by entry
        ss = np.exp(ts)
        raw_fp = rng.uniform(0.0, 1.0, (1, n))
        got_eps = float(np.exp(rng.uniform(0.0, log_top)))
        log_got = np.log(got_eps)
        capped += int(np.sum((log_got + xs[3:] > log_top) | (log_got > ts[3:] + log_ratio)))
        total += n - 3
        one, other = np.zeros(n), np.zeros(n)
        both(ss, xs, ts, raw_fp, got_eps, log_got, log_top, top, log_ratio, float(xs.min()),
             np.zeros(n), one, other)
        assert np.all(np.isfinite(one[3:]))
        assert np.array_equal(one, other), trial
    assert 0.1 < capped / total < 0.9  # both cases met often


@needs_numba
def test_rim_logs_in_whole_vectors_keep_each_entry():
    """The rim logs run in whole vectors of LANES entries: the lanes past the rim read whatever
    the scratch and the table hold there (here NaN, infinities, huge values) and write only up to
    the next whole vector. Each rim entry must be the entry-by-entry loop's to the bit, the
    scratch past that vector untouched (catches stale lanes leaking into the rim, or a write
    past the LANES - 1 extra scratch the sweep allots)."""
    import numpy as np
    from numba import njit

    from cloudmatrix import _numba_sweep as ns

    @njit(fastmath=True, error_model="numpy")
    def both(ss, xs, ts, raw_fp, start, count, got_eps, log_got, log_top, top, log_ratio, low,
             arg, one, other):
        ns._rim_logs(ss, xs, ts, raw_fp, 0, start, count, got_eps, log_got, log_top, top,
                     log_ratio, arg, one, low)
        ns._rim_logs_branchy(ss, xs, ts, raw_fp, 0, start, count, got_eps, log_got, log_top,
                             top, log_ratio, arg, other)

    rng = np.random.default_rng(5)
    top = 1.0 / 1e-9
    log_top, log_ratio = np.log(top + 1.0), np.log(1.25)
    junk = np.array([np.nan, np.inf, -np.inf, 1e300, -1e300, 0.0, -5.0])
    padded = 0
    for trial in range(200):
        start = int(rng.integers(0, 8))
        count = start + int(rng.integers(1, 40))
        width = count + ns.LANES - 1 + int(rng.integers(0, 3))  # the sweep's: LANES - 1 more
        end = start + (count - start + ns.LANES - 1) // ns.LANES * ns.LANES
        padded += end > count
        ts = rng.choice(junk, width)
        xs, ss = rng.choice(junk, width), rng.choice(junk, width)
        ts[:count] = rng.uniform(0.0, log_top, count)
        xs[:count] = rng.uniform(-3.0, np.log(2.0), count)
        ss[:count] = np.exp(ts[:count])
        raw_fp = rng.choice(junk, (1, width + int(rng.integers(0, 4))))
        raw_fp[0, :count] = rng.uniform(0.0, 1.0, count)
        got_eps = float(np.exp(rng.uniform(0.0, log_top)))
        one, other = np.full(width, -7.0), np.full(width, -7.0)
        both(ss, xs, ts, raw_fp, start, count, got_eps, np.log(got_eps), log_top, top, log_ratio,
             float(xs[:count].min()), np.zeros(width), one, other)
        assert np.array_equal(one[start:count], other[start:count]), trial
        assert np.all(one[:start] == -7.0) and np.all(one[max(end, count):] == -7.0), trial
    assert padded > 100  # most rims end inside a vector


@pytest.mark.parametrize("env, expected", [("1", "1"), (" 3 ", "3"), ("", "2"), ("0", "2"),
                                           ("two", "2")])
def test_threads_environment_variable(env, expected):
    """CLOUDMATRIX_THREADS sets how many threads a first pass sweeps on (1: the fixed sky in the
    caller's thread, for the one-thread figures); a bad value warns and keeps the default
    (catches the variable being ignored, or a typo stopping the add-on from loading)."""
    code = ("import os, cloudmatrix; os.cpu_count = lambda: 2\n"
            "from cloudmatrix import kernels; print(kernels._threads_from_environment())")
    env_all = {k: v for k, v in os.environ.items() if k != kernels.THREADS_ENV}
    env_all[kernels.THREADS_ENV] = env
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env_all,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == [expected]
    assert ("CLOUDMATRIX_THREADS" in out.stderr) == (env in ("0", "two"))


def test_select_threads_refuses_nonsense():
    """Catches select_threads accepting 0 or a fraction (a pool of no threads would hang)."""
    for bad in (0, -1, 1.5, "x"):
        with pytest.raises(ValueError, match="whole number of threads"):
            kernels.select_threads(bad)
    try:
        assert kernels.select_threads(1) == 1 and kernels.threads() == 1
    finally:
        kernels.select_threads(kernels._threads_from_environment())


@needs_numba
def test_warm_up_compiles_the_own_layers_loops(monkeypatch):
    """Catches a warm-up that leaves the shipped model's own-layer loops (the pair finder and
    the passes over the pairs, a sun's and a point light's) to the first real cold frame, which
    then compiled them (~6 s on this box; the warm-up lit only the plain first pass)."""
    from cloudmatrix import own_layer

    monkeypatch.setattr(own_layer, "_FINDER", [])
    monkeypatch.setattr(own_layer, "_LOOP", [])
    monkeypatch.setattr(own_layer, "_PAIRS", own_layer.ValueCache(kept=4))
    try:
        kernels.select("numba")
        assert kernels.warm_up() > 0.0
    finally:
        kernels.select(os.environ.get(kernels.ENV_VAR) or "auto")
    assert own_layer._FINDER and own_layer._FINDER[0].signatures
    assert own_layer._LOOP and all(loop.signatures for loop in own_layer._LOOP[0])


@needs_numba
def test_warm_up_compiles_the_relights_peak_lookup(monkeypatch):
    """Catches a warm-up that leaves a relight's point attributes (the forward peak's compiled
    table lookup) to the first relight in Blender, which then compiled it."""
    from cloudmatrix import multiple_scattering as ms

    monkeypatch.setattr(kernels, "_COMPILED", {})
    try:
        kernels.select("numba")
        kernels.warm_up()
    finally:
        kernels.select(os.environ.get(kernels.ENV_VAR) or "auto")
    assert kernels._COMPILED[ms._forward_peak_loop].signatures

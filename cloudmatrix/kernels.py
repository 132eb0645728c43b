"""Which kernel sweeps the first pass: numba's compiled loop, or the pure NumPy fast path.

Both give the paper's sequential result (tests hold each to the reference loop). "numba" runs
the loop itself, metaball by metaball in processing order; "numpy" batches metaballs that cannot
interact (:class:`cloudmatrix.sweep.FastPlan`). numba is optional: "auto" (the default) uses it
when it can be imported and falls back to NumPy otherwise. The environment variable
``CLOUDMATRIX_KERNEL`` (auto, numba or numpy) sets the choice at import; :func:`select` changes it.
"""

from __future__ import annotations

import os
import threading
import time
import warnings

NAMES = ("auto", "numba", "numpy")
ENV_VAR = "CLOUDMATRIX_KERNEL"

_numba_error: list[str | None] = []  # filled on the first import attempt: [None] or [reason]


def _check_name(name, where: str) -> str:
    choice = str(name).strip().lower()
    if choice not in NAMES:
        raise ValueError(f"{where} = {name!r}: expected one of {', '.join(NAMES)}")
    return choice


def _choice_from_environment() -> str:
    """The choice ENV_VAR asks for; a misspelt value warns and means "auto", so a typo on a
    render node neither stops the add-on from registering nor silently forces a kernel."""
    try:
        return _check_name(os.environ.get(ENV_VAR, "") or "auto", ENV_VAR)
    except ValueError as exc:
        warnings.warn(f"{exc}; using 'auto'", RuntimeWarning, stacklevel=2)
        return "auto"


_choice = _choice_from_environment()

#: Environment variable: how many threads a first pass may sweep on (1 = all in the caller's
#: thread; 2, the default where there are two cores: the fixed sky beside the lights).
THREADS_ENV = "CLOUDMATRIX_THREADS"


def _threads_from_environment() -> int:
    default = 2 if (os.cpu_count() or 1) > 1 else 1
    raw = os.environ.get(THREADS_ENV, "").strip()
    if not raw:
        return default
    try:
        return _check_threads(raw, THREADS_ENV)
    except ValueError as exc:
        warnings.warn(f"{exc}; using {default}", RuntimeWarning, stacklevel=2)
        return default


def _check_threads(value, where: str) -> int:
    text = str(value).strip()
    if not text.isdigit() or int(text) < 1:
        raise ValueError(f"{where} = {value!r}: expected a whole number of threads, 1 or more")
    return int(text)


_threads = _threads_from_environment()


def threads() -> int:
    """How many threads a first pass may sweep on (only the numba kernels use more than one)."""
    return _threads


def select_threads(count: int) -> int:
    """Set :func:`threads` (1: every sweep in the caller's thread); returns it."""
    global _threads
    _threads = _check_threads(count, "threads")
    return _threads


def available() -> bool:
    """Whether numba can be imported here (imports it on the first call)."""
    if not _numba_error:
        try:
            import numba  # noqa: F401
        except (ImportError, OSError) as exc:  # not installed, or its llvmlite library fails
            _numba_error.append(f"{type(exc).__name__}: {exc}")
        else:
            _numba_error.append(None)
    return _numba_error[0] is None


def _require_numba(what: str) -> None:
    if not available():
        raise ImportError(
            f"{what} asks for the numba kernel, but numba cannot be imported "
            f"({_numba_error[0]}); install numba (see requirements.txt) or choose 'auto' or "
            "'numpy'"
        )


def select(name: str) -> str:
    """Choose the kernel: "auto", "numba" or "numpy". Returns the kernel that will run."""
    global _choice
    choice = _check_name(name, "kernel")
    if choice == "numba":
        _require_numba(f"select({name!r})")
    _choice = choice
    return active()


def active() -> str:
    """The kernel the next first pass runs: "numba" or "numpy"."""
    if _choice == "numba":
        _require_numba(f"{ENV_VAR}=numba")
        return "numba"
    if _choice == "auto" and available():
        return "numba"
    return "numpy"


_COMPILED: dict = {}
_COMPILED_LOCK = threading.Lock()  # the fixed sky's worker thread compiles too


def compiled(loop):
    """``loop`` compiled by numba (``njit(cache=True, nogil=True)``, once per process), or None
    where numba cannot be imported: the core's plain-Python loops outside the sweep (compositor,
    light gradients, box means, the layouts' sort) each keep a NumPy path for None."""
    with _COMPILED_LOCK:
        if loop not in _COMPILED:
            _COMPILED[loop] = None
            if available():
                import numba

                _COMPILED[loop] = numba.njit(cache=True, nogil=True)(loop)
        return _COMPILED[loop]


def _loop():
    """The compiled loops (module :mod:`cloudmatrix._numba_sweep`)."""
    from . import _numba_sweep

    return _numba_sweep


def warm_up() -> float:
    """Compile the numba kernels (or load them from numba's cache) by lighting a tiny cloud with
    everything the first pass can sweep; returns the seconds it took (0.0 on "numpy")."""
    if active() != "numba":
        return 0.0
    from .composite import Camera
    from .first_pass import first_pass, point_attributes
    from .lights import Ambient, DirectionalLight, PointLight
    from .metaballs import Metaballs
    from .presets import PHYSICAL_FIRST_PASS

    t0 = time.perf_counter()
    cloud = Metaballs([[0.0, 0.0, 0.0], [0.1, 0.0, 0.5]], [0.5, 0.4])
    sun = DirectionalLight((0.2, 0.1, -1.0))
    first_pass(cloud, [sun], ambient=Ambient(0.3), direct=True)  # the sky sweeps without beam
    # the shipped model's own loops too (the own layer's pair finder and passes: ~6 s to
    # compile), a point light's pass (an axis per metaball) as well
    shipped = first_pass(cloud, [sun, PointLight((0.0, 0.0, 3.0), 0.5)], ambient=Ambient(0.3),
                         **PHYSICAL_FIRST_PASS)
    point_attributes(shipped, cloud)  # a relight's packing (the forward peak's table lookup)
    from .own_layer import hidden_depth, hidden_depths

    # the passes whichever thread's order a cloud this small left out: a sun's alone (a turned
    # sun), one both ways (a sky axis) and a cold frame's sun and sky in one
    tau0, axis = [1.0, 1.0], [0.0, 0.0, 1.0]
    hidden_depth(cloud.centers, cloud.radii, tau0, axis, 0.1)
    hidden_depth(cloud.centers, cloud.radii, tau0, axis, 0.1, 0.1)
    hidden_depths(cloud.centers, cloud.radii, tau0, [axis] * 4, 0.1)
    from .fill import box_means_warm_up

    box_means_warm_up()  # the volume fills' compiled box means
    from .visibility import hidden_billboards

    camera = Camera((0.0, -5.0, 0.0), (0.0, 0.0, 0.0), width=8, height=8)
    hidden_billboards(cloud.centers, cloud.radii, [50.0, 1.0], camera)  # renders' culling
    return time.perf_counter() - t0

"""Pass one: light on every metaball from the dominant lights and the ambient sky."""

from __future__ import annotations

import copy
import dataclasses
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from . import kernels
from . import multiple_scattering as _multiple_scattering
from ._value_cache import ValueCache
from .layout import Layout, make_layout
from .light_gradient import light_gradients
from .lights import Ambient, DirectionalLight, PointLight
from .metaballs import Metaballs
from .optics import hg_forward_fraction, luminance, peak_optical_depth
from .own_layer import as_shown, hidden_depth, hidden_depths, shown_sky_factors
from .own_layer import pairs as own_layer_pairs
from .sweep import (
    DTYPE,
    FastPlan,
    LoopPlan,
    class_codes,
    footprint_area,
    footprint_overlap,
    reference_sweep,
    sweep_soft_together,
)

METHODS = ("fast", "reference")
#: How the ambient sky reaches the metaballs (first_pass's ``sky``): "supplement" = the paper's
#: reverse sweep of what the sun left below the sky, capped; "transmitted" = the sky's own light,
#: through the cloud both ways along the sweep axis, added to the sun's (docs/algorithm.md).
SKY_RULES = ("supplement", "transmitted")

#: Direction the sky light is swept from when no dominant light is given (straight down).
SKY_DIRECTION = (0.0, 0.0, -1.0)
#: Where the "transmitted" sky's transmittance is taken (first_pass's ``sky_axes``): "fixed" = the
#: :data:`SKY_AXES` both ways, the same whatever the sun does; "sun" = the sun's axis both ways
#: (the first rule: a point deep along a low sun's axis got no sky, docs/algorithm.md).
SKY_AXIS_RULES = ("fixed", "sun")


def _cube_corners(turn_deg: float) -> np.ndarray:
    """The four upper corners of a cube standing on a face, as unit vectors, turned ``turn_deg``
    about the vertical; with their opposites, eight directions 35.3 degrees off the horizon."""
    turn = np.radians(turn_deg + 45.0 + 90.0 * np.arange(4))
    horizontal = np.sqrt(2.0 / 3.0)
    return np.stack([horizontal * np.cos(turn), horizontal * np.sin(turn),
                     np.full(4, np.sqrt(1.0 / 3.0))], axis=1)


def _octahedron(turn_deg: float) -> np.ndarray:
    """Three orthogonal unit vectors 35.3 degrees above the horizon, 120 degrees apart about
    the vertical, the first ``turn_deg`` from the x axis: an octahedron standing on a face (a
    cube standing on a corner); with their opposites, six directions."""
    turn = np.radians(turn_deg + 120.0 * np.arange(3))
    horizontal = np.sqrt(2.0 / 3.0)
    return np.stack([horizontal * np.cos(turn), horizontal * np.sin(turn),
                     np.full(3, np.sqrt(1.0 / 3.0))], axis=1)


def sky_axes_for(name: str) -> np.ndarray:
    """The fixed sky's axis sets (benchmarks/sky_axis_count.py): "cube", a cube's four upper
    corners turned 20 degrees off the world's lattice diagonals (the shipped set before);
    "octahedron", three orthogonal axes, each of their six directions 15 degrees in azimuth
    off those diagonals (a sweep along a voxel lattice's diagonal darkens it:
    docs/algorithm.md); "square", two of the cube's axes."""
    sets = {"cube": lambda: _cube_corners(20.0), "octahedron": lambda: _octahedron(0.0),
            "square": lambda: _cube_corners(20.0)[:2]}  # two of the cube's: measured, worse
    if name not in sets:
        raise ValueError(f"sky axis set {name!r}: expected one of {tuple(sets)}")
    return sets[name]()


#: The fixed sky's axes, each swept both ways (:func:`sky_axes_for`): the octahedron's three,
#: as near the brute-force sky as the cube's four at 0.72-0.76 of their cost
#: (docs/performance.md, "Six sky directions").
SKY_AXES = sky_axes_for("octahedron")
#: The fixed sky's matrix element, in the sun's elements (a coarser matrix: the sky's error
#: against a brute-force average hardly moves, benchmarks/sky_directions.py).
SKY_COARSENING = 3.0
#: Default soft order: a nearer metaball's shadow fades in over this share of the median radius
#: of depth (docs/algorithm.md, "Smooth under a turning light").
ORDER_SOFTNESS = 0.25
#: the largest exponent :meth:`_Optics.both_ways_of` takes back (exp(600) is finite in float64)
_EXP_MAX = 600.0


@dataclass
class LightPart:
    """One light's contribution. rgb: (N, 3) float32; scalar: (N,) matrix value at each metaball
    (1 = unattenuated light); matrix: the final recording matrix (rows, cols), None for a sun
    whose sweep nothing read (its light from its depth, ``sun_depth``: exp(-tau) in scalar)."""

    light: object
    rgb: np.ndarray
    scalar: np.ndarray
    matrix: np.ndarray | None
    layout: Layout
    n_batches: int = 0
    direct: np.ndarray | None = None  # (N, 3) float32 unscattered share of rgb (direct=True)
    #: a directional sun's optical depth toward it per metaball and its gradient across it
    #: (cloudmatrix.sun_depth.SunDepth), found where the multiple-scattering solve is on
    sun_depth: object | None = None


@dataclass
class FirstPassResult:
    intensity: np.ndarray                  # (N, 3) float32, input order
    parts: list[LightPart]
    ambient: np.ndarray | None             # (N, 3) float32
    matrix_shape: tuple[int, int]
    element_size: float
    method: str
    forward_fraction: float
    timings: dict[str, float] = field(default_factory=dict)
    kernel: str = "numpy"                  # what swept: "numba", "numpy" or "reference" (the loop)
    scattering: list | None = None         # per part: multiple_scattering.ScatteredLight or None
    sky_forward_fraction: float | None = None  # the sky's sweeps' r (None: forward_fraction)
    sky_scattering: object | None = None   # multiple_scattering.solve_sky's, light = the sky


def _check_lights(lights) -> list:
    if isinstance(lights, (DirectionalLight, PointLight)):
        lights = [lights]
    lights = list(lights)
    for i, lt in enumerate(lights):
        if not isinstance(lt, (DirectionalLight, PointLight)):
            raise ValueError(
                f"lights[{i}]: expected DirectionalLight or PointLight, got {type(lt).__name__}"
            )
    return lights


def default_pixel_size(metaballs: Metaballs) -> float:
    """With no screen to match, assume the median metaball spans 10 pixels in radius (as in the
    paper's figures)."""
    return float(np.median(metaballs.radii)) / 10.0


def _element_size(light, metaballs, pixel_size, scale) -> float:
    size = pixel_size / scale
    if isinstance(light, PointLight):  # tangent-plane size at unit distance
        dist = np.linalg.norm(metaballs.centers - light.position, axis=1)
        size /= max(float(np.median(dist)), 1e-9)
    return size


class _Sweeper:
    """Runs the forward and reverse sweeps of one light with the chosen kernel ("numba",
    "numpy" or "reference")."""

    def __init__(self, layout: Layout, trans, scatter, kernel, codes=None):
        """``codes``: the stencil classes to build tables for (:func:`sweep.class_codes`; a
        superset shared by several layouts shares their tables)."""
        self.layout, self.trans, self.scatter = layout, trans, scatter
        if kernel == "reference":
            self.plan = None
        elif kernel == "numba":
            self.plan = LoopPlan(layout, trans, scatter, kernels._loop(), codes)
        else:
            self.plan = FastPlan(layout, trans, scatter, codes)

    def run(self, matrix, reverse=False, direct=None, soft_depth=None, final=(True, True),
            arriving=False):
        """One sweep; ``soft_depth`` overrides the layout's soft order (0 = sharp); ``final``:
        whether the final matrix and beam are needed (:meth:`LoopPlan.sweep`); ``arriving``
        (where :meth:`arrives`): (I_p, I_p, I_{p-1}) without a second matrix."""
        if self.plan is not None:
            return self.plan.sweep(matrix, reverse, direct, soft_depth, final, arriving)
        order = self.layout.order[::-1] if reverse else self.layout.order
        return reference_sweep(self.layout, matrix, self.trans, self.scatter, order, direct,
                               reverse, soft_depth)

    def arrives(self) -> bool:
        """Whether a sweep of one matrix also gives the light arriving at each metaball (the
        fast kernels' soft order)."""
        return self.plan is not None and self.layout.soft_depth > 0


def _falloff(light, metaballs) -> np.ndarray:
    if isinstance(light, PointLight):
        d = np.linalg.norm(metaballs.centers - light.position, axis=1)
        return 1.0 / np.maximum(d, metaballs.radii) ** 2
    return np.ones(len(metaballs))


def first_pass(
    metaballs: Metaballs,
    lights,
    *,
    ambient: Ambient | None = None,
    pixel_size: float | None = None,
    scale: float = 1.0,
    method: str = "fast",
    ring_factor: float | None = None,
    forward_fraction: float | None = None,
    sky_forward_fraction: float | None = None,
    phase_g: float = 0.85,
    cone_deg: float = 15.0,
    direct: bool = False,
    sample_depth: float = 1.0,
    order_softness: float = ORDER_SOFTNESS,
    sky: str = "supplement",
    sky_order_softness: float | None = None,
    sky_axes: str = "fixed",
    exact_mass: bool = False,
    own_layer: bool = False,
    multiple_scattering=None,
) -> FirstPassResult:
    """Light every metaball by the recording-matrix method.

    lights: DirectionalLight / PointLight objects; the strongest (by luminance) is the dominant
    light, each weaker one only adds where it is brighter than what is already there.
    ambient: swept in reverse order over the differences left on the strongest sun's matrix
    (from above when there is no sun).
    pixel_size: world size of a screen pixel at the cloud (default: the median metaball is 10 px
    in radius); scale: the paper's scaling factor, element size = pixel_size / scale.
    forward_fraction: r, the share of scattered light kept in the forward beam (default: the
    share of a Henyey-Greenstein lobe with ``phase_g`` inside ``cone_deg``). 0 sweeps the beam
    alone: no ring is read and no second matrix swept for ``direct`` (the light is the beam).
    sky_forward_fraction: r of the ambient sky's sweeps (default: ``forward_fraction``); its own
    lets the suns sweep the beam alone while the sky keeps its scattered share
    (``presets.PHYSICAL_FIRST_PASS``; docs/algorithm.md, "Ambient light").
    ring_factor: ring width as a share of the footprint radius, at least one element (default
    tan(cone_deg): the forward cone's spread over one metaball radius upstream).
    method: "fast" (same result as the loop, swept by the kernel of :mod:`cloudmatrix.kernels`:
    numba's compiled loop or the batched NumPy path) or "reference" (the paper's plain loop).
    direct: also sweep the unscattered beam (Eq. 3 without its scattering term) so that pass
    two can give it the true single-scattering phase (``LightPart.direct``); ~1.5x the sweep.
    sample_depth: where inside a metaball its light is taken for pass two: 1 = after it (the
    paper's I_p, also what the matrix carries on), 0 = as it arrives (I_{p-1}); a sun with
    the sun's depth (``MultipleScattering.sun_depth``) takes its beam at each centre whatever
    this says (the fitted model, docs/evaluation.md item 17).
    order_softness: depth, in median metaball radii, over which a metaball nearer the light
    shades the next one in full (0 = the paper's sharp order; then a turning light flickers
    where neighbours trade places in the order).
    sky: how ``ambient`` reaches each metaball (:data:`SKY_RULES`): "supplement", the paper's
    rule (the sky only fills in where the sun left a metaball darker than the sky); or
    "transmitted", the physical one: an isotropic sky of strength L adds L x the mean of the
    transmittances along six fixed directions (:data:`SKY_AXES` both ways, swept on a matrix
    :data:`SKY_COARSENING` times coarser), whatever the sun gives (exact for a thin medium, one
    half at the face of a dense slab).
    sky_axes: for sky="transmitted" (:data:`SKY_AXIS_RULES`): "fixed" (the default, above) or
    "sun", the sun's axis both ways (one sweep, but no sky deep along a low sun's axis).
    sky_order_softness: ``order_softness`` for the ambient sweep (default: ``order_softness``).
    0 makes the sky's sweep ~3x cheaper (a relight ~25 %) but lets its light jump where
    neighbours trade places (docs/algorithm.md, "Smooth under a turning light").
    exact_mass: each metaball's extinction ratio spreads its column mass over its footprint as
    drawn on the matrix (its discrete, anti-aliased area), not over the disc: the optical depth
    the matrix carries is then the same at every metaball size (False: e from the disc, the
    quantised footprint's area error comes through).
    own_layer: each metaball's light is taken in its middle (half its own write), with the part
    of its neighbours' columns nearer the light that the soft order hides from it added to its
    sample, as the matrix would show it (:mod:`cloudmatrix.own_layer`; not to the matrix;
    nothing with ``order_softness=0``). Both off by default (the paper's Eq. 3), both on in
    ``presets.PHYSICAL_FIRST_PASS``: docs/algorithm.md, "The light and the metaball size".
    multiple_scattering: a :class:`cloudmatrix.multiple_scattering.MultipleScattering` also
    solves each sun's scattered light on a coarse grid (``FirstPassResult.scattering``; pass two
    by ``multiple_scattering.colours``; needs ``direct=True`` or ``forward_fraction=0.0``) and,
    with ``ambient`` and sky="transmitted", the sky's light scattered on inside the cloud
    (``FirstPassResult.sky_scattering``, shown in the per-point ``scattered`` terms). Off
    by default: docs/evaluation.md, "Multiple scattering by discrete ordinates".
    """
    t_start = time.perf_counter()
    if not isinstance(metaballs, Metaballs):
        raise ValueError(f"metaballs: expected cloudmatrix.Metaballs, got {type(metaballs).__name__}")
    if method not in METHODS:
        raise ValueError(f"method = {method!r}: expected one of {METHODS}")
    lights = _check_lights(lights)
    if ambient is not None and not isinstance(ambient, Ambient):
        raise ValueError(f"ambient: expected cloudmatrix.Ambient, got {type(ambient).__name__}")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"scale = {scale}: must be > 0")
    if ring_factor is None:
        ring_factor = float(np.tan(np.radians(min(cone_deg, 89.0))))
    if sky not in SKY_RULES:
        raise ValueError(f"sky = {sky!r}: expected one of {SKY_RULES}")
    if sky_axes not in SKY_AXIS_RULES:
        raise ValueError(f"sky_axes = {sky_axes!r}: expected one of {SKY_AXIS_RULES}")
    if not 0.0 <= sample_depth <= 1.0:
        raise ValueError(f"sample_depth = {sample_depth}: must be in [0, 1]")
    if sky_order_softness is None:
        sky_order_softness = order_softness
    for name, value in (("order_softness", order_softness),
                        ("sky_order_softness", sky_order_softness)):
        if not (np.isfinite(value) and value >= 0):
            raise ValueError(f"{name} = {value}: must be >= 0")
    if not (np.isfinite(ring_factor) and ring_factor >= 0):
        raise ValueError(f"ring_factor = {ring_factor}: must be >= 0")
    if forward_fraction is None:
        forward_fraction = hg_forward_fraction(phase_g, cone_deg)
    if sky_forward_fraction is None:
        sky_forward_fraction = forward_fraction
    for name, value in (("forward_fraction", forward_fraction),
                        ("sky_forward_fraction", sky_forward_fraction)):
        if not 0.0 <= value <= 1.0:
            raise ValueError(
                f"{name} = {value}: must be in [0, 1] (a larger share would create light: "
                "(1 - e) + e * albedo * r must not exceed 1)"
            )
    if pixel_size is None:
        pixel_size = default_pixel_size(metaballs) if len(metaballs) else 1.0
    if not (np.isfinite(pixel_size) and pixel_size > 0):
        raise ValueError(f"pixel_size = {pixel_size}: must be > 0")

    kernel = kernels.active() if method == "fast" else "reference"
    n = len(metaballs)
    if n == 0:
        empty = np.zeros((0, 3), np.float32)
        return FirstPassResult(empty, [], None if ambient is None else empty, (0, 0),
                               pixel_size / scale, method, float(forward_fraction),
                               {"setup": 0.0, "sweep": 0.0, "ambient": 0.0, "total": 0.0}, kernel,
                               sky_forward_fraction=float(sky_forward_fraction))
    median_radius = float(np.median(metaballs.radii))
    fixed_sky = ambient is not None and sky == "transmitted" and sky_axes == "fixed"
    # the sun's axis sky sweeps back along the sun: its own-layer term comes in the sun's pass
    sky_depth = None if ambient is None or fixed_sky else sky_order_softness * median_radius
    optics = _Optics(metaballs, float(forward_fraction), exact_mass, own_layer, sky_depth)
    sky_optics = optics.with_forward(float(sky_forward_fraction))
    soft_depth = order_softness * median_radius
    # Strongest first; sorted() is stable, so equal lights keep the caller's order.
    ranked = sorted(range(len(lights)), key=lambda i: -lights[i].strength)
    timings = {"setup": 0.0, "sweep": 0.0, "ambient": 0.0}
    solves = None  # the multiple-scattering solves, run beside the sweeps where they can be
    if multiple_scattering is not None:
        if lights and not direct and forward_fraction != 0.0:
            raise ValueError(_multiple_scattering.BEAM_NEEDED)
        solves = _Solves(metaballs, lights, multiple_scattering, sky == "transmitted"
                         and ambient is not None and ambient.strength > 0)
    sky_job = None  # the fixed sky, swept beside the lights where it can be
    if fixed_sky and ambient.strength > 0:
        sky_job = _FixedSkyJob(metaballs, sky_optics, SKY_COARSENING * pixel_size / scale,
                               ring_factor, kernel, sky_order_softness * median_radius,
                               solves=solves)
    if solves is not None:
        solves.start(kernel, beside=sky_job is not None and sky_job.solves is solves)
    total_lum = np.zeros(n)
    rgb_total = np.zeros((n, 3))
    parts: list[LightPart | None] = [None] * len(lights)
    dominant = None
    for rank, i in enumerate(ranked):
        light = lights[i]
        t0 = time.perf_counter()
        elem = _element_size(light, metaballs, pixel_size, scale)
        layout = make_layout(metaballs.centers, metaballs.radii, light, elem, ring_factor,
                             soft_depth)
        deep = solves is not None and multiple_scattering.sun_depth and isinstance(
            light, DirectionalLight)
        # nothing reads the sun's sweep: its depth alone (which takes the beam at each centre,
        # whatever sample_depth says: that is for the lights the sweep lights, docs/algorithm.md)
        if deep and forward_fraction == 0.0 and (ambient is None or fixed_sky):
            parts[i], added = _depth_part(metaballs, light, layout, optics, rank, sky_job,
                                          total_lum, timings, t0)
            parts[i].direct = parts[i].rgb if direct else None
            total_lum += added
            rgb_total += parts[i].rgb
            continue
        trans, scatter = optics.sweep_terms(layout)
        sweeper = _Sweeper(layout, trans, scatter, kernel)
        t1 = time.perf_counter()
        matrix = _uniform(layout)
        # nothing scattered forward: the light is the beam, one matrix is swept (the light
        # arriving at each metaball from the same sweep where it gives it)
        one = not np.any(scatter) and (sample_depth == 1.0 or sweeper.arrives())
        split = not one and (direct or sample_depth != 1.0)
        beam = np.ones_like(matrix) if split else None
        value = sweeper.run(matrix, direct=beam, final=(True, False),  # the beam's is not kept
                            arriving=one and sample_depth != 1.0)
        t2 = time.perf_counter()
        # after the sweep: on a cold frame the fixed sky's worker searches the neighbour pairs
        # meanwhile (_FixedSkyJob._sweep), so the sweep does not wait for them
        travel = _travel(light, metaballs.centers)
        if rank == 0 and sky_job is not None and sky_job.takes_sun(optics, layout, travel):
            own, own_beam = sky_job.sun_and_sky_pass(optics, layout, travel)
        else:
            own, own_beam = optics.sample_factor(layout, travel)
        depth, depth_s = None, 0.0
        if deep:
            t3 = time.perf_counter()
            depth = _sun_depth(metaballs, light, layout, optics.hidden_of(layout))
            depth_s = time.perf_counter() - t3
            timings["sun_depth"] = timings.get("sun_depth", 0.0) + depth_s * 1e3
        if not isinstance(value, tuple):
            value = value * own
            beam_value = value if one else None
        else:  # take the light sample_depth of the way through each metaball
            value, beam_value, arriving = value
            value = arriving + sample_depth * (value * own - arriving)
            beam_value = beam_value * (sample_depth * own_beam
                                       + (1 - sample_depth) / np.maximum(trans, 1e-12))
        value = value * _falloff(light, metaballs)
        timings["setup"] += (t1 - t0 + time.perf_counter() - t2 - depth_s) * 1e3
        timings["sweep"] += (t2 - t1) * 1e3
        added, part_rgb = _added_light(value, light, rank, total_lum)
        total_lum += added
        rgb_total += part_rgb
        parts[i] = LightPart(
            light, part_rgb.astype(np.float32), value,
            matrix.reshape(layout.shape), layout,
            sweeper.plan.n_batches if sweeper.plan else n, sun_depth=depth,
        )
        if direct:  # the unscattered share of what this light added
            d = beam_value * _falloff(light, metaballs)
            frac = np.divide(d, value, out=np.zeros(n), where=value > 0)
            parts[i].direct = (part_rgb * np.clip(frac, 0, 1)[:, None]).astype(np.float32)
        if dominant is None and isinstance(light, DirectionalLight):
            sweeper.layout_axis = light.direction
            dominant = (sweeper, matrix, light.strength, value / _falloff(light, metaballs))

    scattering = sky_scattering = None
    if solves is not None:  # before the sky: the solves no thread has begun, here; while
        # another thread finishes them, the fixed sky's sweeps it has not begun (a cold frame)
        scattering, sky_scattering = solves.result(
            timings, None if sky_job is None or sky_job.solves is None else sky_job.take_sweeps)
        if sky_scattering is not None:  # the sky's light scattered on inside the cloud
            sky_scattering = dataclasses.replace(sky_scattering, light=ambient)
    ambient_rgb = None
    if ambient is not None:
        t0 = time.perf_counter()
        sky_soft = sky_order_softness * median_radius
        if fixed_sky:
            ambient_rgb = _fixed_sky(ambient, n, sky_job)
        else:
            sky_sweep = _sky_sweeper(metaballs, dominant, (optics, sky_optics), pixel_size,
                                     scale, ring_factor, kernel, sky_soft, sky == "transmitted")
            if sky == "transmitted":
                ambient_rgb = _transmitted_sky(ambient, sky_sweep, n)
            else:
                ambient_rgb = _ambient(ambient, dominant, sky_sweep, total_lum)
        rgb_total += ambient_rgb
        timings["ambient"] = (time.perf_counter() - t0) * 1e3
        if sky_job is not None and sky_job.future is not None:  # swept beside the lights
            timings["sky_wait"], timings["ambient"] = timings["ambient"], sky_job.ms
            timings["sky_setup"] = sky_job.prepare_ms  # its layouts (on its thread or the caller's)

    first = parts[ranked[0]] if lights else None
    shape = first.layout.shape if first else (0, 0)
    result = FirstPassResult(
        rgb_total.astype(np.float32), parts, None if ambient_rgb is None else
        ambient_rgb.astype(np.float32), shape,
        first.layout.element_size if first else pixel_size / scale,
        method, float(forward_fraction), timings, kernel, scattering,
        float(sky_forward_fraction), sky_scattering,
    )
    timings["total"] = (time.perf_counter() - t_start) * 1e3
    return result


def _depth_part(metaballs, light, layout, optics, rank, sky_job, total_lum, timings, t0):
    """(a sun's LightPart from its depth alone, the luminance it adds): where nothing reads the
    sun's sweep (the beam alone, taken at each centre, the sky's own sweeps or none) its
    light is exp(-tau) (docs/evaluation.md item 17) and the sweep is not run: the own-layer pass
    (for the hidden depth, and the fixed sky's with it), the depth, the paper's rule for a
    weaker light. ``LightPart.matrix`` is None, ``scalar`` exp(-tau). The depth matrix first
    (it needs no pairs: on a cold frame the fixed sky's worker searches them meanwhile, as it
    did beside the sun's sweep), its hidden depth added after the own-layer pass (the same sum,
    in the same order, as :func:`sun_depth` with it given)."""
    t1 = time.perf_counter()
    depth = _sun_depth(metaballs, light, layout, np.zeros(len(metaballs)))
    t2 = time.perf_counter()
    if rank == 0 and sky_job is not None:
        sky_job.work_while_searching()
    travel = _travel(light, metaballs.centers)
    # the hidden depth alone: the sample factors, which no sweep reads here, are not taken
    if rank == 0 and sky_job is not None and sky_job.takes_sun(optics, layout, travel):
        sky_job.sun_and_sky_pass(optics, layout, travel, False)  # (no factors)
    else:
        optics.find_hidden(layout, travel)
    hidden = optics.hidden_of(layout)
    if hidden is not None:
        depth.tau = depth.tau + hidden
    elif layout.soft_depth > 0:  # (no own layer: the depth's own pass)
        t3 = time.perf_counter()
        depth = _sun_depth(metaballs, light, layout, None)
        t2 += time.perf_counter() - t3
    value = np.exp(-depth.tau)
    added, rgb = _added_light(value, light, rank, total_lum)
    rgb = rgb.astype(np.float32)
    timings["sun_depth"] = timings.get("sun_depth", 0.0) + (t2 - t1) * 1e3
    timings["setup"] += (time.perf_counter() - t0 - (t2 - t1)) * 1e3
    return LightPart(light, rgb, value, None, layout, 0, sun_depth=depth), added


def _added_light(value, light, rank, total_lum):
    """(the luminance a light adds, its rgb (N, 3) float64) for its matrix value ``value``: a
    weaker light (rank > 0) only adds where it is brighter than what the metaball already has."""
    lum = value * light.strength
    added = lum if rank == 0 else np.maximum(lum - total_lum, 0.0)
    share = np.divide(added, light.strength, out=np.zeros(len(value)), where=light.strength > 0)
    return added, share[:, None] * light.rgb


def _sun_depth(metaballs, light, layout, hidden):
    """:func:`cloudmatrix.sun_depth.sun_depth` on the sun's own layout, with the hidden depth
    its own-layer pass found (None: found there)."""
    from .sun_depth import sun_depth  # (it reads this module's constants)

    return sun_depth(metaballs, light, layout, hidden=hidden)


class _Solves:
    """A first pass's multiple-scattering solves: each sun's (:func:`multiple_scattering.
    solve_lights`) and, with ``sky``, the sky's (``solve_sky``, kept per cloud; it reuses the
    suns' grid, so both are one task: on two threads at once each built it). They read the
    cloud and the lights' directions, nothing of the sweeps, so with numba and
    :func:`kernels.threads` > 1 they are taken by whichever thread is free first (the kernels
    release the GIL; the same arithmetic, the same result to the bit): beside a fixed sky swept
    on its worker, that worker, once it has searched the pairs, or the caller (no third thread
    taking a core from the pair search both wait for: :meth:`_FixedSkyJob._sweep`); else a
    worker of their own while the caller sweeps; the caller when :meth:`result` asks and no
    thread has begun them."""

    def __init__(self, metaballs, lights, model, sky: bool):
        self.metaballs, self.lights, self.model, self.sky = metaballs, lights, model, sky
        self.ms = self.sky_ms = 0.0
        self._lock, self._begun, self._done = threading.Lock(), False, threading.Event()
        self._out, self._error, self.future = (None, None), None, None

    def start(self, kernel: str, beside: bool) -> None:
        """Hands the solves to a worker of their own (numba, two threads), unless a fixed sky's
        worker takes them (``beside``)."""
        if kernel == "numba" and kernels.threads() > 1 and not beside:
            self.future = _worker("solve").submit(self.take)

    def take(self) -> None:
        """Runs the solves on this thread unless a thread has begun them; an error is kept for
        :meth:`result` (a worker's would otherwise be lost)."""
        with self._lock:
            if self._begun:
                return
            self._begun = True
        try:
            t0 = time.perf_counter()
            suns = _multiple_scattering.solve_lights(self.metaballs, self.lights, self.model)
            t1 = time.perf_counter()
            sky_light = (_multiple_scattering.solve_sky(self.metaballs, self.model)
                         if self.sky else None)
            self.ms, self.sky_ms = (t1 - t0) * 1e3, (time.perf_counter() - t1) * 1e3
            self._out = (suns, sky_light)
        except BaseException as exc:  # raised by result, on the caller
            self._error = exc
        finally:
            self._done.set()

    def result(self, timings: dict, meanwhile=None) -> tuple:
        """(the suns' ScatteredLight or None per light, the sky's or None); adds the solves' ms
        to ``timings`` (and ``ms_wait``, the caller's wait for another thread). ``meanwhile``:
        what the caller does while another thread finishes them."""
        t0 = time.perf_counter()
        self.take()
        waited = not self._done.is_set()
        if waited and meanwhile is not None:
            meanwhile()
        self._done.wait()
        if self._error is not None:
            raise self._error
        if waited or self.future is not None:
            timings["ms_wait"] = (time.perf_counter() - t0) * 1e3
        timings["multiple_scattering"] = self.ms
        if self.sky:
            timings["sky_scattering"] = self.sky_ms
        return self._out


class _Optics:
    """What each light's sweep needs of the metaballs' optics: the footprint transmittance and
    forward-scattered share per metaball (``exact_mass``: from the footprint's discrete area),
    and the factor the own layer puts on each metaball's sample (``own_layer``)."""

    def __init__(self, metaballs, forward_fraction, exact_mass, own_layer, sky_soft_depth=None):
        self.mb, self.forward, self.exact, self.own = (metaballs, forward_fraction, exact_mass,
                                                       own_layer)
        # tau0 / 2, the old e's optical depth, from the density: e rounds to 1 above tau0 ~ 74
        self.half = 0.5 * peak_optical_depth(metaballs.density, metaballs.radii)
        self.tau0 = 2.0 * self.half
        self.sky_soft_depth = sky_soft_depth  # a sun's reverse sweep is then needed too
        self._mean, self._back, self._hidden = {}, {}, {}

    def with_forward(self, forward):
        """These optics with the forward fraction ``forward`` (the sky's own), sharing the caches
        that do not depend on it (the writes' mean depths, the reverse sweeps' hidden depths);
        themselves where it is theirs."""
        if forward == self.forward:
            return self
        other = copy.copy(self)
        other.forward = forward
        return other

    def mean_depth(self, layout, codes=None) -> np.ndarray:
        """The optical depth a metaball's write puts on its footprint: its column mass over the
        area the footprint covers on the matrix (mass exact), or tau0 / 2 (the disc's mean).
        ``codes``: the stencil classes the layout's tables are built for (:class:`_Sweeper`)."""
        if not self.exact:
            return self.half
        key = id(layout)
        if key not in self._mean:
            disc = np.pi * layout.radius_elements**2
            self._mean[key] = (layout, self.half * disc / footprint_area(layout, codes))
        return self._mean[key][1]

    def sweep_terms(self, layout, codes=None):
        """(T_p, S_p) of Eq. 3 for this layout. With ``exact_mass``, S_p is Eq. 3 integrated over
        the footprint's optical depth tau: T_p + S_p = exp(-(1 - albedo r) tau), the light a
        forward-scattering medium keeps whether tau comes in one metaball or in many."""
        tau = self.mean_depth(layout, codes)
        trans = np.exp(-tau)
        if self.exact:
            return trans, np.exp(-self.kept * tau) - trans
        return trans, (1.0 - trans) * self.mb.albedo * self.forward

    def sample_factor(self, layout, axis, reverse=False, soft_depth=None):
        """(light, beam) factors on each metaball's sample for what it misses: the own half
        column beyond the write's mean depth and the neighbours' hidden columns
        (:func:`cloudmatrix.own_layer.hidden_depth`), for the sweep along ``axis`` (reversed:
        away from the light) with the soft depth given (default the layout's). The beam loses
        exp(-missed); the light, whose forward-scattered share stays on the path, exp(-(1 -
        albedo r) missed) with ``exact_mass`` (as its Eq. 3). (1, 1) without ``own_layer``."""
        if not self.own:
            return 1.0, 1.0
        h = layout.soft_depth if soft_depth is None else soft_depth
        key = (id(layout), h)
        if reverse and key in self._back:  # found with the forward sweep's, already as shown
            return self._factors(layout, self._back.pop(key)[1])
        shown = footprint_overlap(layout)
        if reverse:
            hidden = hidden_depth(self.mb.centers, self.mb.radii, self.tau0, -np.asarray(axis), h,
                                  overlap=shown)
            return self._factors(layout, hidden)
        if self.sky_soft_depth is not None and np.ndim(axis) == 1:  # both ways in one pass
            hidden, back = hidden_depth(self.mb.centers, self.mb.radii, self.tau0, axis, h,
                                        self.sky_soft_depth)
            self._back[(id(layout), self.sky_soft_depth)] = (layout, as_shown(back, shown))
        else:
            hidden = hidden_depth(self.mb.centers, self.mb.radii, self.tau0, axis, h)
        return self.sample_factor_of(layout, hidden)

    def find_hidden(self, layout, axis) -> None:
        """The hidden depth :meth:`sample_factor` finds (forward, along ``axis``, the layout's
        soft depth), kept for :meth:`hidden_of`, without the factors (a sun whose light is its
        depth reads none); nothing without ``own_layer``."""
        if self.own:
            self.keep_hidden(layout, hidden_depth(self.mb.centers, self.mb.radii, self.tau0,
                                                  axis, layout.soft_depth))

    def keep_hidden(self, layout, hidden) -> None:
        """Keep ``hidden`` (not yet as shown), the forward pass's, for :meth:`hidden_of`."""
        self._hidden[id(layout)] = (layout, hidden)

    def sample_factor_of(self, layout, hidden):
        """:meth:`sample_factor` (forward) from the ``hidden`` depth its pass found, not yet as
        shown (kept for :meth:`hidden_of`)."""
        self.keep_hidden(layout, hidden)
        return self._factors(layout, as_shown(hidden, footprint_overlap(layout)))

    def hidden_of(self, layout):
        """The hidden depth (not as shown) the forward sample factor of ``layout`` found, or
        None (no own layer, or not found yet)."""
        found = self._hidden.get(id(layout))
        return found[1] if found is not None and found[0] is layout else None

    def _factors(self, layout, hidden, beam=True):
        """(light, beam) factors for the ``hidden`` depth; the beam's None unless ``beam``."""
        missed = hidden - 0.5 * self.mean_depth(layout)  # the sample: the middle of its write
        return np.exp(-self.kept * missed), np.exp(-missed) if beam else None

    def both_ways(self, layout, axis, soft_depth, codes=None):
        """The light factors of a sweep along ``axis`` and of its reverse sweep, both with
        ``soft_depth`` (one pass over the neighbour pairs); (1, 1) without ``own_layer``.
        ``codes``: the stencil classes the layout's tables are built for (:class:`_Sweeper`)."""
        if not self.own:
            return 1.0, 1.0
        hidden, back = hidden_depth(self.mb.centers, self.mb.radii, self.tau0, axis, soft_depth,
                                    soft_depth)
        return self.both_ways_of(layout, hidden, back, codes)

    def both_ways_of(self, layout, hidden, back, codes=None):
        """:meth:`both_ways` from the depths its pass found (:func:`own_layer.hidden_depths`),
        not yet as shown: the sky's light factors (:func:`own_layer.shown_sky_factors`). Its own
        write counts as the mean of its two faces, (1 + exp(-k tau)) / 2 for a write of depth
        tau (k: the kept share), not as its middle, exp(-k tau / 2): the same to first order,
        but an opaque metaball shows its surface, which one half of the sky reaches, not its
        dark middle (the sweep's value has passed the whole write: exp(k tau) takes it back;
        docs/algorithm.md, "Ambient light")."""
        return shown_sky_factors(hidden, back, footprint_overlap(layout, codes),
                                 self.mean_depth(layout), self.kept, _EXP_MAX)

    @property
    def kept(self):
        """The share of an optical depth the light keeps on its path: 1 - albedo r with
        ``exact_mass`` (its forward-scattered part stays, as Eq. 3's), else 1."""
        return 1.0 - self.mb.albedo * self.forward if self.exact else 1.0


class _SkySweep(NamedTuple):
    """The sweep the sky uses: its sweeper, its soft depth, each metaball's light from the
    near side of its axis (per unit strength) and the own-layer factor of its reverse sweep."""

    sweeper: _Sweeper
    soft_depth: float
    toward_sun: np.ndarray
    far_factor: np.ndarray | float


def _sky_sweeper(metaballs, dominant, optics, pixel_size, scale, ring_factor, kernel,
                 soft_depth, near=True) -> _SkySweep:
    """The sky's axis: the dominant sun's sweep and what it gave, or without a sun a sweep from
    straight above of its own. ``optics``: (the suns', the sky's); where they differ (the sky's
    own forward fraction) the sky sweeps the sun's layout with its own terms, from the near side
    too where ``near`` (the "transmitted" rule; the supplement reads only the far side)."""
    optics, sky_optics = optics
    if dominant is not None:
        sweeper, _matrix, _strength, value = dominant
        axis = sweeper.layout_axis
        if sky_optics is not optics:
            layout = sweeper.layout
            sweeper = _Sweeper(layout, *sky_optics.sweep_terms(layout), kernel)
            value = _near_side(sweeper, sky_optics, axis) if near else None
    else:
        sky = DirectionalLight(SKY_DIRECTION)
        layout = make_layout(metaballs.centers, metaballs.radii, sky, pixel_size / scale,
                             ring_factor, soft_depth)
        sweeper = _Sweeper(layout, *sky_optics.sweep_terms(layout), kernel)
        axis = sky.direction
        value = _near_side(sweeper, sky_optics, axis)
    far = sky_optics.sample_factor(sweeper.layout, axis, reverse=True, soft_depth=soft_depth)[0]
    return _SkySweep(sweeper, soft_depth, value, far)


def _near_side(sweeper, optics, axis) -> np.ndarray:
    """A uniform light swept along ``axis`` from the near side, each metaball's sample factor
    applied: the sky's transmittance toward that side."""
    value = sweeper.run(_uniform(sweeper.layout), final=(False, False))
    return value * optics.sample_factor(sweeper.layout, axis)[0]


def _uniform(layout) -> np.ndarray:
    return np.ones(layout.shape[0] * layout.shape[1], DTYPE)


def _transmitted_sky(ambient, sky_sweep: _SkySweep, n) -> np.ndarray:
    """The "transmitted" sky: an isotropic sky reaches a metaball through the cloud from every
    side, estimated by the two ends of the sweep axis: L x (T_near + T_far) / 2, T_far swept
    in reverse from the far side. Added to the sun's light, not capped by it."""
    if ambient.strength <= 0:
        return np.zeros((n, 3))
    sweeper = sky_sweep.sweeper
    far = sweeper.run(_uniform(sweeper.layout), reverse=True, soft_depth=sky_sweep.soft_depth,
                      final=(False, False)) * sky_sweep.far_factor
    return (0.5 * (np.asarray(sky_sweep.toward_sun) + far))[:, None] * ambient.rgb


def _fixed_sky(ambient, n, job: _FixedSkyJob | None) -> np.ndarray:
    """The "transmitted" sky along fixed directions: L x the mean of the transmittances along
    :data:`SKY_AXES` both ways (``job``'s, linear in L; None where the sky is off)."""
    if ambient.strength <= 0 or job is None:
        return np.zeros((n, 3))
    return job.result()[:, None] * ambient.rgb


#: The fixed sky's transmittance of the last clouds (:func:`_fixed_transmittance`): it does not
#: depend on the lights, so a relight where only a light changed reuses it. Several entries: a
#: scene of a few clouds, all relit while one sun is dragged.
_SKY_KEPT = 4
_SKY_CACHE = ValueCache(_SKY_KEPT)
#: What that cache did since the last :func:`clear_sky_cache` (tests, benchmarks, the glue).
SKY_CACHE_STATS = {"hits": 0, "misses": 0}


def clear_sky_cache() -> None:
    """Forget the cached fixed skies and zero :data:`SKY_CACHE_STATS` (a cold first pass)."""
    _SKY_CACHE.clear()
    SKY_CACHE_STATS.update(hits=0, misses=0)


def _sky_key(metaballs, optics, element_size, ring_factor, kernel, soft_depth):
    """Everything the fixed sky depends on, as values: (arrays, scalars). The active kernel
    as well as the sweep's: the reference loop's own layer is the active kernel's (numba's and
    NumPy's 1e-7 apart: the compiled pass's pair shares are float32)."""
    arrays = (metaballs.centers, metaballs.radii, metaballs.density, metaballs.albedo,
              SKY_AXES)
    scalars = (float(element_size), float(ring_factor), float(soft_depth), kernel,
               kernels.active(), optics.forward, bool(optics.exact), bool(optics.own))
    return arrays, scalars


def _fixed_transmittance(metaballs, optics, element_size, ring_factor, kernel,
                         soft_depth) -> np.ndarray:
    """The mean of each metaball's transmittances along :data:`SKY_AXES` both ways
    (:class:`_FixedSkyJob`, swept in this thread)."""
    return _FixedSkyJob(metaballs, optics, element_size, ring_factor, kernel, soft_depth,
                        beside=False).result()


_WORKERS: dict = {}  # kind -> its one worker thread (:func:`_worker`)
_WORKERS_LOCK = threading.Lock()


def _worker(kind: str) -> ThreadPoolExecutor:
    """The one worker thread of ``kind``, started on first use: "sky" sweeps the fixed sky
    beside the lights (:class:`_FixedSkyJob`), "solve" the multiple-scattering solves where
    no fixed sky's worker takes them (:class:`_Solves`: a relight whose sky is cached)."""
    with _WORKERS_LOCK:
        if kind not in _WORKERS:
            _WORKERS[kind] = ThreadPoolExecutor(1, thread_name_prefix=f"cloudmatrix-{kind}")
        return _WORKERS[kind]


if hasattr(os, "register_at_fork"):  # a forked child has no worker thread: it starts its own
    os.register_at_fork(after_in_child=_WORKERS.clear)


class _FixedSkyJob:
    """The mean of each metaball's transmittances along :data:`SKY_AXES` both ways, each axis
    one layout swept down it and back up. The directions do not follow the sun, so a turning sun
    leaves it as it is: cached by the value of every input (centres, radii, extinction, albedo,
    element size, ring factor, soft depth, kernel, optics), never by object identity, so a cloud
    changed in place is a new cloud. Nor does it depend on the lights' sweeps: on a miss, with
    numba and :func:`kernels.threads` > 1 (``beside``), it is swept on a worker thread while
    the caller sweeps the lights (the kernels release the GIL), the worker first searching the
    own layer's neighbour pairs that both threads' factors need (the caller's sweep does not),
    then taking the first pass's multiple-scattering solves (``solves``, :class:`_Solves`)
    unless the caller has, then building the sky's layouts (the caller's sun pass finds the
    sky's depths too: :meth:`sun_and_sky_pass`); :meth:`result` waits for it, meanwhile
    computing the own layer's factors the worker has not begun and sweeping the sky's sweeps it
    has not begun (:meth:`_take_sweeps`; as does the caller's own-layer pass while it waits for
    the pairs: :meth:`take_sweeps`). The same arithmetic in the same order either way, so the
    same result to the bit."""

    def __init__(self, metaballs, optics, element_size, ring_factor, kernel, soft_depth,
                 beside=True, solves=None):
        self.key = _sky_key(metaballs, optics, element_size, ring_factor, kernel, soft_depth)
        self.total, self.future = _SKY_CACHE.get(*self.key), None
        self.solves = None  # the first pass's solves where this worker takes them
        self.ms = self.prepare_ms = 0.0
        if self.total is not None:
            SKY_CACHE_STATS["hits"] += 1
            return
        SKY_CACHE_STATS["misses"] += 1
        self.args = (metaballs, optics, element_size, ring_factor, kernel, soft_depth)
        self._prepared, self._factor_lock = threading.Event(), threading.Lock()
        self._prepare_lock, self._pairs_found = threading.Lock(), threading.Event()
        self._sweepers, self._error = None, None
        self._axis_factors, self._next_axis = [None] * len(SKY_AXES), 0
        self._given = None  # the sky's depths from the sun's pass (:meth:`sun_and_sky_pass`)
        self._factors_found = threading.Event()  # the passes' factors or the sun's depths
        self._factors_done, self._next_given = threading.Event(), 0  # every axis's factors
        # the sky's sweeps (each axis down and back up), each taken by whichever thread is free
        # (:meth:`_take_sweeps`): the caller, done with its lights, sweeps those not yet begun
        self._swept, self._next_sweep = [None] * (2 * len(SKY_AXES)), 0
        self._all_swept = threading.Event()
        beside = beside and kernel == "numba" and kernels.threads() > 1
        # the worker then first searches the own layer's neighbour pairs (cached for the
        # caller, whose sun sweeps meanwhile: its own-layer pass waits for them), then builds
        # the sky's layouts (on the caller before the four-axis pass: its busier thread by 11
        # ms on the compact 24k cloud), unless a caller with nothing to sweep has built them
        # meanwhile (:meth:`work_while_searching`)
        self.search_first = beside and optics.own and len(metaballs) > 1
        if beside:
            self.solves = solves
            self.future = _worker("sky").submit(self._sweep)

    def pairs_pending(self) -> bool:
        """Whether this job's worker is still searching the own layer's pairs."""
        return self.future is not None and self.search_first and not self._pairs_found.is_set()

    def _prepare(self) -> None:
        """The sky's layouts (one per axis) and their sweepers (:func:`_sky_sweepers`), once:
        by whichever thread asks first, the other waiting for them."""
        with self._prepare_lock:
            if self._prepared.is_set():
                return
            t0 = time.perf_counter()
            try:
                self._sweepers = _sky_sweepers(*self.args)
            finally:
                self._prepared.set()
                self.prepare_ms = (time.perf_counter() - t0) * 1e3

    def work_while_searching(self) -> None:
        """Where the worker is still searching the neighbour pairs the caller's own-layer pass
        waits for (a cold frame whose sun is lit from its depth: its depth matrix leaves the
        caller idle before the pairs are found), the caller builds the sky's layouts, so the
        worker goes on to the solves and its sweeps at once, and then sweeps sky sweeps, each
        begun only while the pairs are still missing."""
        if self.pairs_pending():
            self._prepare()
            self.take_sweeps(self.pairs_pending)

    def _sweep(self) -> np.ndarray:
        t0 = time.perf_counter()
        metaballs, _optics, *_unused, kernel, soft_depth = self.args
        if self.search_first:
            try:
                own_layer_pairs(metaballs.centers, metaballs.radii)
            except BaseException:  # no layouts from here: the caller's waits for them end,
                self._prepared.set()  # and its result() raises this (the future's error)
                raise
            finally:
                self._pairs_found.set()
        if self.solves is not None:  # the longest task left, the first a free thread takes
            self.solves.take()
        self._prepare()
        if self._sweepers is None:  # (built on the caller's thread, which failed and raised)
            raise RuntimeError("the fixed sky's layouts failed")
        swept = _sky_swept(self._sweepers, kernel, soft_depth,
                           self if self.future is not None else None)
        total = _sky_total(self._own_factors(), self._swept_by_all() if swept is None else swept)
        self.ms = (time.perf_counter() - t0) * 1e3
        return total

    def takes_sun(self, optics, layout, travel) -> bool:
        """Whether the sun's own-layer pass (``optics`` and ``layout`` the sun's, ``travel`` its
        direction) is to find this sky's too, in one pass (:meth:`sun_and_sky_pass`): a miss
        whose axes no thread has begun, numba's kernels (NumPy's pass gains nothing), the own
        layer on, a directional sun with the sky's soft depth. Takes the axes where so."""
        if (self.total is not None or self.args[4] != "numba" or not optics.own
                or optics.sky_soft_depth is not None
                or np.ndim(travel) != 1 or layout.soft_depth != self.args[-1]
                or self.args[-1] <= 0 or len(SKY_AXES) != 3 or len(optics.mb) < 2):
            return False
        with self._factor_lock:
            if self._next_axis:
                return False
            self._next_axis = len(SKY_AXES)
        return True

    def sun_and_sky_pass(self, optics, layout, travel, factors=True) -> tuple | None:
        """The sun's (light, beam) factors (:meth:`_Optics.sample_factor`; without ``factors``
        None, its hidden depth only kept: :meth:`_Optics.keep_hidden`) and this sky's
        depths both ways along each axis from one pass over the neighbour pairs
        (:func:`cloudmatrix.own_layer.hidden_depths`: each the same to the bit as its own pass;
        0.93x of the four passes on the compact 24k cloud, 0.84x when they were double); the
        sky's become factors when its layouts are there (:meth:`_own_factors`)."""
        try:
            forward, back = hidden_depths(optics.mb.centers, optics.mb.radii, optics.tau0,
                                          np.vstack([travel, -SKY_AXES]), self.args[-1])
            self._given = (forward[1:], back[1:])
        except BaseException as exc:
            self._error = exc
            raise
        finally:
            self._factors_found.set()
        if not factors:
            optics.keep_hidden(layout, forward[0])
            return None
        return optics.sample_factor_of(layout, forward[0])

    def _own_factors(self, wait=True, given=True) -> list | None:
        """The own layer's factors of the sky's sweeps (:meth:`_Optics.both_ways`, one pass
        over the neighbour pairs per axis), each axis found once, by whichever thread takes it
        first: on a cold frame the caller, done with its lights, takes axes while the worker
        still sweeps (the passes cost the compact 24k cloud about as much as its sky's
        sweeps); where the sun's pass found the depths, turns them into factors axis by axis
        as well (:meth:`_take_given`; not without ``given``: then None once this thread has
        no axis left to take). Returns them when all are found (None at once, not ``wait``:
        once this thread has none left to take)."""
        _metaballs, optics, *_unused, soft_depth = self.args
        sweepers, codes = self._sweepers
        try:
            while True:
                with self._factor_lock:
                    at, self._next_axis = self._next_axis, self._next_axis + 1
                if at >= len(SKY_AXES):
                    break
                self._axis_factors[at] = optics.both_ways(sweepers[at].layout, -SKY_AXES[at],
                                                          soft_depth, codes)
                with self._factor_lock:
                    if all(f is not None for f in self._axis_factors):
                        self._factors_found.set()
                        self._factors_done.set()
        except BaseException as exc:
            self._error = exc
            self._factors_found.set()
            self._factors_done.set()
            raise
        if not given:
            return None
        self._factors_found.wait()
        self._raise_failed()
        self._take_given(optics, sweepers, codes)
        if not wait:
            return None
        self._factors_done.wait()
        self._raise_failed()
        return [f for pair in self._axis_factors for f in pair]

    def _take_given(self, optics, sweepers, codes) -> None:
        """The depths the sun's pass found (:meth:`sun_and_sky_pass`) as factors, axis by axis,
        each by whichever thread takes it first (the worker, its sweeps done, takes what the
        caller has not begun: ~2 ms an axis on the compact 24k cloud)."""
        try:
            while True:
                with self._factor_lock:
                    if self._given is None or self._next_given >= len(SKY_AXES):
                        return
                    at, self._next_given = self._next_given, self._next_given + 1
                    hidden, back = self._given[0][at], self._given[1][at]
                factors = optics.both_ways_of(sweepers[at].layout, hidden, back, codes)
                with self._factor_lock:
                    self._axis_factors[at] = factors
                    if all(f is not None for f in self._axis_factors):
                        self._given = None
                        self._factors_done.set()
        except BaseException as exc:
            self._error = exc
            self._factors_done.set()
            raise

    def _raise_failed(self) -> None:
        if self._error is not None:
            raise RuntimeError("the fixed sky's own-layer factors failed") from self._error

    def _take_sweeps(self, while_=None) -> None:
        """Sweeps the sky's sweeps no thread has begun, one at a time (the same code on either
        thread, so the same values to the bit), each only while ``while_()`` (if given) holds;
        the last one done lets :meth:`_swept_by_all` return."""
        _metaballs, _optics, *_unused, soft_depth = self.args
        sweepers, _codes = self._sweepers
        try:
            while while_ is None or while_():
                with self._factor_lock:
                    at, self._next_sweep = self._next_sweep, self._next_sweep + 1
                if at >= len(self._swept):
                    return
                sweeper = sweepers[at // 2]
                value = sweeper.run(_uniform(sweeper.layout), reverse=bool(at % 2),
                                    soft_depth=soft_depth, final=(False, False))
                with self._factor_lock:
                    self._swept[at] = value
                    if all(v is not None for v in self._swept):
                        self._all_swept.set()
        except BaseException as exc:
            self._error = exc
            self._all_swept.set()
            raise

    def take_sweeps(self, while_=None) -> None:
        """The sweeps no thread has begun, on this thread (once the layouts are there), each
        only while ``while_()`` (if given) holds."""
        self._prepared.wait()
        if self._sweepers is not None:
            self._take_sweeps(while_)

    def _swept_by_all(self) -> list:
        """The sky's sweeps' values once every one is done, by either thread."""
        self._all_swept.wait()
        if self._error is not None:
            raise RuntimeError("the fixed sky's sweeps failed") from self._error
        return self._swept

    def result(self) -> np.ndarray:
        if self.total is None:
            if self.future is not None:
                self._prepared.wait()
                if self._sweepers is not None:  # (else the worker failed: its error below)
                    # the longest tasks first, the shortest last (either thread's last task
                    # is what the other may wait for): the axes' passes, the sweeps (~7 ms
                    # each on the compact 24k cloud), the factors from the sun's pass (~2 ms)
                    self._own_factors(wait=False, given=False)
                    self._take_sweeps()
                    self._own_factors(wait=False)
                self.total = self.future.result()
            else:
                self.total = self._sweep()
            _SKY_CACHE.put(*self.key, self.total)
        return self.total


def _sky_sweepers(metaballs, optics, element_size, ring_factor, kernel, soft_depth) -> tuple:
    """(the fixed sky's layouts' sweepers, their stencil classes): one stencil set for
    all of them: each layout alone misses a few of the classes the others have, and five sets a
    frame (the sun's too) overran the stencil cache every frame."""
    layouts = [make_layout(metaballs.centers, metaballs.radii, DirectionalLight(-axis),
                           element_size, ring_factor, soft_depth) for axis in SKY_AXES]
    codes = np.unique(np.concatenate([class_codes(layout) for layout in layouts]))
    return [_Sweeper(layout, *optics.sweep_terms(layout, codes), kernel, codes)
            for layout in layouts], codes


def _sky_swept(prepared, kernel, soft_depth, job=None) -> list | None:
    """The sky's sweeps' values (each axis down and back up); with ``job`` (a
    :class:`_FixedSkyJob` beside the lights) None: this thread takes those no thread has begun
    (:meth:`_FixedSkyJob._take_sweeps`), the caller's the rest."""
    if job is not None:
        job._take_sweeps()
        return None
    sweepers, _codes = prepared
    if kernel == "numpy" and soft_depth > 0:  # all as one: their batches side by side
        return sweep_soft_together([sw.plan for sw in sweepers for _ in (0, 1)],
                                   [_uniform(sw.layout) for sw in sweepers for _ in (0, 1)],
                                   [False, True] * len(sweepers), soft_depth)
    return [sw.run(_uniform(sw.layout), reverse=reverse, soft_depth=soft_depth,
                   final=(False, False)) for sw in sweepers for reverse in (False, True)]


def _sky_total(factors, swept) -> np.ndarray:
    """The mean of the transmittances, each times its own-layer factor (read-only)."""
    total = np.zeros(len(swept[0]))
    for factor, value in zip(factors, swept, strict=True):
        total += factor * value
    total /= 2 * len(SKY_AXES)
    total.flags.writeable = False
    return total


def _ambient(ambient, dominant, sky_sweep: _SkySweep, total_lum) -> np.ndarray:
    """The paper's supplementary sweep: the differences between the sky and what the dominant
    sun left on the far side, swept back toward the sun with the sky's soft depth; capped so
    the sky never lifts a metaball above the sky's own strength. Without a sun: the sky from
    straight above."""
    n = len(total_lum)
    s_amb = ambient.strength
    if s_amb <= 0:
        return np.zeros((n, 3))
    if dominant is None:
        value = sky_sweep.toward_sun
    else:
        _sweeper, matrix, strength, _value = dominant
        diff = (np.maximum(s_amb - strength * matrix, 0.0) / s_amb).astype(DTYPE)
        value = sky_sweep.sweeper.run(diff, reverse=True, soft_depth=sky_sweep.soft_depth,
                                      final=(False, False)) * sky_sweep.far_factor
    room = np.maximum(1.0 - total_lum / s_amb, 0.0)
    return np.minimum(value, room)[:, None] * ambient.rgb


@dataclass
class PointAttributes:
    """What pass two reads of each metaball (input order): the billboard shader's per-point
    inputs. radius and tau (peak optical depth) are (N,) float64; the rest (N, 3) float32."""

    radius: np.ndarray
    tau: np.ndarray
    light: np.ndarray      # light from the direct lights, summed over the parts
    direct: np.ndarray     # its unscattered share (zeros without first_pass(direct=True), all
    #                        of it with forward_fraction=0.0)
    light_dir: np.ndarray  # unit travel direction of the light that gives the metaball most
    ambient: np.ndarray    # zeros without an ambient
    light_grad: np.ndarray  # gradient of log(light + ambient), 1 / world units (light_gradient)
    # the multiple-scattering solve's terms (first_pass(multiple_scattering=...); zeros without),
    # summed over the suns (cloudmatrix.multiple_scattering.point_terms):
    beam_extra: np.ndarray      # w x rgb: the weight of delta-M's forward peak (peak_weight)
    scattered: np.ndarray       # phi x rgb: the scattered light's fluence
    scattered_flux: np.ndarray  # its mean direction, flux / fluence (world; |.| <= 0.95)
    # the gradient of log(direct), 1 / world units, with which the billboard ramps the beam
    # (with the solve; zeros without, where light_grad ramps all the light)
    beam_grad: np.ndarray
    # the log-gradient with which the billboard ramps the forward peak (beam_extra's part;
    # cm_peak_grad): with the solve beam_grad's, zeros without
    peak_grad: np.ndarray


def _travel(light, centers) -> np.ndarray:
    if isinstance(light, PointLight):
        d = centers - np.asarray(light.position, np.float64)
        return d / np.maximum(np.linalg.norm(d, axis=1), 1e-12)[:, None]
    d = np.asarray(light.direction, np.float64)  # one direction for all: no (N, 3) array
    return d / max(np.linalg.norm(d), 1e-12)


def point_attributes(result: FirstPassResult, metaballs: Metaballs) -> PointAttributes:
    """The per-metaball arrays of a first pass for a one-direction shader: the summed light
    and, per metaball, the travel direction of the part that adds the most luminance there
    (luminance, the core's rule for ranking lights; the earlier part keeps a tie; straight
    down when there is no light), and the log-light gradient the billboard shades with
    (:func:`cloudmatrix.light_gradient.light_gradients` of the light pass two shows: with the
    multiple-scattering solve its beam, forward peak, scattered fluence and sky, not the first
    pass's light, whose forward-scattered part that model never shows (docs/algorithm.md, "The
    same look at any detail"); without it the first pass's light). With the solve the beam and
    its forward peak, whose light goes on along the beam's line, have ramps of their own,
    ``beam_grad`` and ``peak_grad``: the whole light's, mostly the smooth fluence's, took the
    light off a dense back-lit rim, which is the beam's (docs/evaluation.md item 11). Not the
    beam's gradient for all the light: it drew a lattice of bright dots over the demo cloud's
    lit face (docs/evaluation.md item 9).

    A directional sun with its sun depth (``LightPart.sun_depth``, the solve's
    ``MultipleScattering.sun_depth``) gives its beam as exp(-tau) x its rgb, ramped with -grad
    tau, and its peak's weight on :func:`multiple_scattering.peak_depth`, ramped with d ln w /
    d tau x grad tau (docs/evaluation.md item 17); any other part (a point light, whose cube map
    has no depth matrix) keeps the recording matrix's beam, both ramped with the least-squares
    gradient of that beam's log. Several parts: each ramp is the gradient of the log of the
    summed light, each part's gradient weighted by its share of the luminance."""
    n = len(metaballs)
    light = np.zeros((n, 3), np.float32)
    direct = np.zeros((n, 3), np.float32)
    light_dir = np.tile(np.array([0.0, 0.0, -1.0], np.float32), (n, 1))
    best = np.full(n, -1.0)
    solved = getattr(result, "scattering", None)
    for part, sc in zip(result.parts, solved or [None] * len(result.parts), strict=True):
        rgb = np.asarray(part.rgb, np.float32).reshape(n, 3)
        beam = part.direct
        if beam is None and result.forward_fraction == 0.0:  # nothing scattered forward: the
            beam = rgb                                         # light is the beam
        if _multiple_scattering.depth_read(part, sc):  # the beam from its depth (_beam_ramps)
            if result.forward_fraction == 0.0:  # and the light, which is the beam
                rgb = (_multiple_scattering.unit_beam(part, sc.model)[:, None]
                       * np.asarray(part.light.rgb, np.float64)).astype(np.float32)
            beam = None
        if beam is not None:
            direct += np.asarray(beam, np.float32).reshape(n, 3)
        light += rgb
        lum = luminance(rgb)
        win = lum > best
        travel = _travel(part.light, metaballs.centers)
        light_dir[win] = travel[win] if travel.ndim == 2 else travel
        best = np.where(win, lum, best)
    ambient = np.zeros((n, 3), np.float32) if result.ambient is None else result.ambient
    ramps = np.zeros((n, 3), np.float32), np.zeros((n, 3), np.float32)
    if solved or getattr(result, "sky_scattering", None):
        weights = _multiple_scattering.peak_weights(metaballs, result)  # shared by the three
        ms_terms = _multiple_scattering.point_terms(metaballs, result, weights=weights)
        direct, ramps = _beam_ramps(result, metaballs, direct, weights)
        shown = direct + ms_terms[0] + ms_terms[1] + ambient  # what pass two shows
    else:
        ms_terms = tuple(np.zeros((n, 3), np.float32) for _ in range(3))
        shown = result.intensity
    return PointAttributes(
        radius=metaballs.radii,
        tau=peak_optical_depth(metaballs.density, metaballs.radii),
        light=light, direct=direct, light_dir=light_dir,
        ambient=np.asarray(ambient, np.float32).reshape(n, 3),
        light_grad=light_gradients(metaballs.centers, metaballs.radii, shown),
        beam_extra=ms_terms[0], scattered=ms_terms[1], scattered_flux=ms_terms[2],
        beam_grad=np.asarray(ramps[0], np.float32), peak_grad=np.asarray(ramps[1], np.float32),
    )


def _beam_ramps(result, metaballs, direct, weights=None) -> tuple:
    """(the beam D (N, 3) float32, (beam_grad, peak_grad)) with the solve: the suns with a
    depth (:func:`multiple_scattering.beam_terms`) their exact ones, the other parts (their
    matrix beams summed in ``direct``) the least-squares gradient of their beam's log for both,
    each ramp the parts' gradients weighted by their luminance (``weights``: the parts' peak
    weights, :func:`multiple_scattering.peak_weights`, where the caller has them)."""
    centers, radii = metaballs.centers, metaballs.radii
    suns = _multiple_scattering.beam_terms(metaballs, result, weights)
    if suns is None:  # no depth: the matrix's beam, one gradient for the beam and the peak
        grad = light_gradients(centers, radii, direct)
        return direct, (grad, grad)
    d, d_grad, w, w_grad = suns
    rest = np.asarray(direct, np.float64)
    # the other parts' peaks by their own sum: taken as beam_extra (float32) less w, a sun alone
    # left w's rounding (~6e-8 of it) on half the metaballs, which took it through the gradients
    # of a zero light (~6 ms of a 24k relight's 20 ms of point attributes)
    rest_w = _multiple_scattering.other_peaks(metaballs, result, weights)
    if not rest.any() and rest_w is None:
        return d.astype(np.float32), (d_grad, w_grad)
    if rest_w is None:
        rest_w = np.zeros_like(w)
    rest_grad = light_gradients(centers, radii, rest)
    return (d + rest).astype(np.float32), (_weighted(d, d_grad, rest, rest_grad),
                                           _weighted(w, w_grad, rest_w, rest_grad))


def _weighted(a, a_grad, b, b_grad) -> np.ndarray:
    """The gradient of log(a + b) from each one's: weighted by their luminance."""
    la, lb = luminance(a), luminance(b)
    return (la[:, None] * a_grad + lb[:, None] * b_grad) / np.maximum(la + lb, 1e-300)[:, None]

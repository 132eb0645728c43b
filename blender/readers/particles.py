"""Particle systems -> one metaball per alive particle, up to the cloud's cap (decided per frame)."""

from __future__ import annotations

import numpy as np

from ...cloudmatrix import budget
from . import Extent, Sample, SourceError, evaluated, matrix, xform

ALIVE = 3  # ParticleData.alive_state as read with foreach_get (DEAD=1, UNBORN=2, ALIVE=3, DYING=4)

HAIR = "hair particle systems are not supported (use an Emitter particle system)"


def particle_system(src, depsgraph, name: str):
    """The named (or first) particle system of the evaluated ``src``; hair is refused."""
    ev = evaluated(src, depsgraph)
    if not len(ev.particle_systems):
        raise SourceError(f"Object '{src.name}' has no particle system")
    psys = ev.particle_systems.get(name) if name else ev.particle_systems[0]
    if psys is None:
        raise SourceError(f"Object '{src.name}' has no particle system named '{name}'")
    if psys.settings.type == "HAIR":
        raise SourceError(f"Particle system '{psys.name}' on '{src.name}': {HAIR}")
    return psys


def read_particles(psys):
    """(locations (N, 3), sizes (N,), alive_state (N,)) of all particles, born or not."""
    ps = psys.particles
    n = len(ps)
    loc = np.zeros(n * 3, np.float32)
    size = np.zeros(n, np.float32)
    alive = np.zeros(n, np.int32)
    if n:
        ps.foreach_get("location", loc)
        ps.foreach_get("size", size)
        ps.foreach_get("alive_state", alive)
    return loc.reshape(n, 3).astype(np.float64), size.astype(np.float64), alive


def _emitter_box(src, depsgraph):
    ev = evaluated(src, depsgraph)
    corners = xform(matrix(ev.matrix_world), np.array([tuple(c) for c in ev.bound_box], float))
    return corners.min(0), corners.max(0)


def measure(src, depsgraph, props) -> Extent:
    """The particle count and size (the settings', not the frame's) and the emitter's box:
    neither depends on how many particles are alive at the current frame."""
    psys = particle_system(src, depsgraph, props.particle_system)
    total = len(psys.particles)
    if not total:
        raise SourceError(f"Particle system '{psys.name}' on '{src.name}' has no particles")
    lo, hi = _emitter_box(src, depsgraph)
    radius = float(psys.settings.particle_size) * props.radius_scale
    volume = float(np.prod(np.maximum(hi - lo, 1e-9)))
    return Extent(lo, hi, volume, total, radius)


def read(src, depsgraph, props, frame: int) -> Sample:
    """The alive particles of this frame (none alive: an empty cloud that fills in as they are
    born); above the cap a fixed-rank subset, the edge kept first, each grown to its share of
    the particles' volume (``budget.subset_volumes``) and drawn at the mean of their neighbours
    (``budget.subset_centres``)."""
    psys = particle_system(src, depsgraph, props.particle_system)
    loc, size, alive = read_particles(psys)
    if not len(loc):
        raise SourceError(f"Particle system '{psys.name}' on '{src.name}' has no particles")
    idx = np.nonzero(alive == ALIVE)[0]
    if not len(idx):
        return Sample.empty("PARTICLES")
    pts = loc[idx]
    # the edge kept first, each kept particle grown to its own share of the volume
    keep, factor, grow = budget.kept_particles(idx, size[idx], max(1, props.resolved_cap), pts)
    # each kept particle at the mean of its dropped neighbours: inward at the cloud's edge
    centres = budget.subset_centres(pts, size[idx] * props.radius_scale, keep, factor)
    idx = idx[keep]
    radii = size[idx] * props.radius_scale * grow
    return Sample(centres, radii, np.ones(len(idx)), "PARTICLES")


def unbaked_warning(src, depsgraph, props) -> str | None:
    """A warning when the system's simulation is not baked (a background render then shows the
    particles unsimulated past the cached frames: Blender's behaviour)."""
    try:
        psys = particle_system(src, depsgraph, props.particle_system)
    except SourceError:
        return None
    if psys.point_cache.is_baked or psys.settings.physics_type == "NO":
        return None  # baked, or nothing to simulate
    return (
        f"particle system '{psys.name}' on '{src.name}' is not baked: a background (-b) render "
        "may show its particles unsimulated; bake it (Particle Properties > Cache > Bake)"
    )

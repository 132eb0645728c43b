"""Scene sources -> metaball arrays for ``cm.Metaballs``.

Every reader returns a :class:`Sample` in *world space* and raises :class:`SourceError` (a
``ValueError``) whose message names the object and the problem. Sources are only read, never changed.

Every reader takes the depsgraph it is given and reads the *evaluated* object (transform, metaball
elements, mesh, particles, volume frame): in an animation render the frame handler gets the render's
depsgraph, whose objects are evaluated at the frame while the original datablocks are not updated.
Without a depsgraph the original datablocks are read.

How many metaballs ("budget"): :func:`measure` reads the source's size (volume, particle count) and
the camera's view width at the source once -- at convert and refit -- and stores them on the cloud;
:func:`resolve` turns those stored numbers and the settings into a world-space *spacing* (fill
kinds: volume, mesh, metaball) or a particle *stride*. A settings change (budget, render
resolution) resolves again from the stored measurement, never from the source at whatever frame is
current, so a saved .blend gives every frame the same metaballs in any process. In AUTO mode the
smallest metaball is ``min_pixels`` render pixels wide at the cloud's distance from the camera, so a
cloud far away gets fewer, larger metaballs: no more than the camera can see the difference of.
"""

from __future__ import annotations

import hashlib
import math
import os
import sys
from dataclasses import dataclass

import bpy
import numpy as np

from . import material_optics  # H5 (issue 9)

ALIVE = 3  # ParticleData.alive_state as read with foreach_get (DEAD=1, UNBORN=2, ALIVE=3, DYING=4)


class SourceError(ValueError):
    """A source that cannot become a cloud; the message names the object."""


@dataclass
class Sample:
    centers: np.ndarray  # (N, 3) float64, world space
    radii: np.ndarray  # (N,) float64 > 0, world units
    weights: np.ndarray  # (N,) float64 >= 0: optical-depth multiplier (1 = the cloud's extinction)
    kind: str
    # H5 (issue 9): optics from the source's material; None = the cloud's own settings
    density: np.ndarray | None = None  # (N,) peak extinction coefficient, 1 / world unit
    albedo: float | None = None
    g: float | None = None

    def key(self) -> bytes:
        h = hashlib.blake2b(digest_size=16)
        for a in (self.centers, self.radii, self.weights):
            h.update(np.ascontiguousarray(a).tobytes())
        if self.density is not None:  # H5
            h.update(np.ascontiguousarray(self.density).tobytes())
            h.update(repr((self.albedo, self.g)).encode())
        return h.digest()

    def __len__(self) -> int:
        return len(self.radii)


def detect_kind(obj: bpy.types.Object, requested: str = "AUTO") -> str:
    if requested != "AUTO":
        return requested
    if _is_fluid_domain(obj):  # H5 (issue 9): gas domains
        return "FLUID"
    if obj.type == "MESH" and len(obj.particle_systems):
        return "PARTICLES"
    kind = {"VOLUME": "VOLUME", "META": "METABALL", "MESH": "MESH"}.get(obj.type)
    if kind is None:
        raise SourceError(
            f"Object '{obj.name}' ({obj.type}) cannot become a cloud: "
            "use particles, a volume, a metaball or a mesh"
        )
    return kind


def _is_fluid_domain(ob) -> bool:
    from . import fluid  # H5 (issue 9)

    return fluid.domain_settings(ob) is not None


#: how errors name a grid source of each kind (H5, issue 9)
_LABEL = {"VOLUME": "Volume", "FLUID": "Fluid domain"}


def _mat(m) -> np.ndarray:
    return np.array(m, dtype=np.float64)


def _xform(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ m[:3, :3].T + m[:3, 3]


def _mean_scale(m: np.ndarray) -> float:
    return float(abs(np.linalg.det(m[:3, :3])) ** (1.0 / 3.0))


# --------------------------------------------------------------------------- evaluated objects


def is_animated(ob) -> bool:
    """Whether ``ob`` may change over time: keyframes/drivers on it, its data or a parent,
    constraints, particle systems, or a VDB sequence."""
    seen = set()
    while ob is not None and ob.name not in seen:
        seen.add(ob.name)
        for id_ in (ob, getattr(ob, "data", None)):
            ad = getattr(id_, "animation_data", None)
            if ad is not None and (ad.action is not None or len(ad.drivers) or len(ad.nla_tracks)):
                return True
        if len(ob.constraints) or len(getattr(ob, "particle_systems", ())):
            return True
        if ob.type == "VOLUME" and ob.data.is_sequence:
            return True
        if ob.type == "MESH" and _is_fluid_domain(ob):  # H5 (issue 9)
            return True
        ob = ob.parent
    return False


HIDDEN_IN_RENDER = (
    "is disabled in renders (Disable in Renders), so an animation render does not evaluate it "
    "and the cloud cannot follow its animation; hide it with ray visibility instead (Convert "
    "with 'Hide Source', or Object > Visibility > Ray Visibility), or bake the cloud"
)


def _in_render(ob, depsgraph) -> bool:
    """Whether a render's depsgraph evaluates ``ob`` (not so when it is disabled in renders,
    directly or through its collection; it may still hold an unanimated copy of it)."""
    return any(o.original == ob for o in depsgraph.objects)


def evaluated(ob, depsgraph):
    """``ob`` as ``depsgraph`` evaluated it (the original without a depsgraph).

    A render's depsgraph does not evaluate an object disabled in renders: then the original is
    used, which is right for a static object and stale for an animated one, so that case raises
    :class:`SourceError`.
    """
    if depsgraph is None:
        return ob
    if depsgraph.mode != "RENDER" or _in_render(ob, depsgraph):
        return ob.evaluated_get(depsgraph)
    if is_animated(ob):
        raise SourceError(f"Source '{ob.name}' {HIDDEN_IN_RENDER}")
    return ob


# --------------------------------------------------------------------------- camera / budget


def _render_res(scene) -> float:
    r = scene.render
    return max(r.resolution_x, r.resolution_y) * r.resolution_percentage / 100.0


def view_width(scene, point, depsgraph=None) -> float | None:
    """World width of the render's larger side at ``point`` (None without a camera)."""
    cam = scene.camera
    if cam is None or cam.type != "CAMERA":
        return None
    cam = evaluated(cam, depsgraph)
    if cam.data.type == "ORTHO":
        return float(cam.data.ortho_scale)
    m = np.linalg.inv(_mat(cam.matrix_world))
    depth = max(-float(_xform(m, np.asarray(point, float)[None])[0, 2]), 1e-6)
    return 2.0 * depth * math.tan(cam.data.angle / 2.0)


def pixel_world_size(scene: bpy.types.Scene, point, depsgraph=None) -> float | None:
    """World size of one render pixel at ``point`` (None without a camera)."""
    w, res = view_width(scene, point, depsgraph), _render_res(scene)
    return w / res if w and res > 0 else None


def resolve_signature(props, scene) -> str:
    """Hash of everything that decides the budget (not the camera: moving it needs no resample)."""
    r = scene.render
    vals = (
        props.source.name if props.source else "",
        props.source_kind,
        props.particle_system,
        props.density_grid,
        props.metaball_mode,
        props.budget_mode,
        props.budget,
        round(props.min_pixels, 6),
        props.max_metaballs,
        props.matrix_mode,
        r.resolution_x,
        r.resolution_y,
        r.resolution_percentage,
    )
    return hashlib.blake2b(repr(vals).encode(), digest_size=8).hexdigest()


def measure_signature(props) -> str:
    """Hash of what the stored measurement of the source depends on (not the frame)."""
    vals = (
        props.source.name if props.source else "",
        props.source_kind,
        props.particle_system,
        props.density_grid,
        round(props.density_threshold, 6),
        round(props.radius_scale, 6),
    )
    return hashlib.blake2b(repr(vals).encode(), digest_size=8).hexdigest()


def needs_resolve(props, scene) -> bool:
    """A budget input changed since the last resolve (the camera and the frame are not inputs)."""
    if props.resolved_for != resolve_signature(props, scene):
        return True
    return bool(props.measured_for) and props.measured_for != measure_signature(props)


def _fill_spacing(volume: float, lo, hi, count_budget: int, r_min: float | None) -> float:
    s = (max(volume, 1e-30) / max(count_budget, 1)) ** (1.0 / 3.0)
    if r_min:
        s = max(s, r_min)
    return s


def measure(props, scene, depsgraph) -> None:
    """Read the source (at the current frame) and the camera, and store what the budget needs."""
    src = props.source
    kind = detect_kind(src, props.source_kind)
    lo, hi, volume, count = _extent(src, kind, depsgraph, props)
    props.measured_volume = volume
    props.measured_count = count
    props.measured_view = view_width(scene, (lo + hi) / 2, depsgraph) or 0.0
    props.measured_extent = float(np.max(hi - lo)) if np.all(hi >= lo) else 1.0
    props.measured_for = measure_signature(props)


def resolve(props, scene, depsgraph, *, remeasure: bool = False) -> None:
    """Fix spacing/stride and the matrix element size for this cloud.

    The source and camera are read only when ``remeasure`` (convert, refit) or when what the stored
    measurement depends on changed (another source, grid, threshold); otherwise this is a pure
    function of the stored measurement and the settings, whatever the current frame.
    """
    if remeasure or props.measured_for != measure_signature(props):
        measure(props, scene, depsgraph)
    kind = detect_kind(props.source, props.source_kind)
    volume, count = props.measured_volume, props.measured_count
    res = _render_res(scene)
    px = props.measured_view / res if props.measured_view > 0 and res > 0 else None
    r_min = props.min_pixels * px if px else None
    if props.budget_mode == "FIXED":
        n = props.budget
        r_min = None
    elif r_min:
        n = int(min(props.max_metaballs, max(1, volume / r_min**3)))
    else:
        n = props.max_metaballs
    if kind == "PARTICLES":
        props.resolved_stride = max(1, math.ceil(count / max(n, 1)))
        props.resolved_spacing = 0.0
    else:
        props.resolved_spacing = _fill_spacing(volume, None, None, n, r_min)
        props.resolved_stride = 1
    props.resolved_pixel_size = px if px else max(props.measured_extent, 1e-6) / 256.0
    props.resolved_for = resolve_signature(props, scene)


def budget_cap(props) -> int:
    """Most metaballs a frame may have: the fixed budget, or the auto budget's maximum."""
    return props.budget if props.budget_mode == "FIXED" else props.max_metaballs


def _extent(src, kind, depsgraph, props):
    """(lo, hi, volume, count) of a source, world space; count = particles total (PARTICLES)."""
    if kind == "PARTICLES":
        psys = _particle_system(src, depsgraph, props.particle_system)
        loc, size, alive = _read_particles(psys)
        count = len(psys.particles)
        sel = alive == ALIVE
        if not sel.any():
            sel = np.ones(len(loc), bool)
        if not len(loc):
            raise SourceError(f"Particle system '{psys.name}' on '{src.name}' has no particles")
        r = size[sel, None] * props.radius_scale
        lo, hi = (loc[sel] - r).min(0), (loc[sel] + r).max(0)
        return lo, hi, float(np.prod(np.maximum(hi - lo, 1e-9))), count
    if kind in ("VOLUME", "FLUID"):
        if kind == "FLUID":  # H5 (issue 9)
            from . import fluid

            arr, origin, i2w, _ = fluid.read_grid(src, depsgraph, props.density_grid)
        else:
            arr, origin, i2w, _ = _read_density(src, depsgraph, props.density_grid)
        active = arr > props.density_threshold
        if not active.any():
            raise SourceError(
                f"{_LABEL[kind]} '{src.name}': grid '{props.density_grid}' has no value "
                f"above {props.density_threshold:g}"
            )
        vox = _mean_scale(i2w)
        ijk = np.argwhere(active) + origin
        w = _xform(i2w, ijk.astype(float))
        return w.min(0) - vox, w.max(0) + vox, float(active.sum()) * vox**3, 0
    if kind == "METABALL":
        c, r, s, neg, thr, m = _metaball_elements(src, depsgraph)
        scale = _mean_scale(m)
        cw, rw = _xform(m, c), r * scale
        lo, hi = (cw - rw[:, None]).min(0), (cw + rw[:, None]).max(0)
        vol = _metaball_volume(c, r, s, neg, thr) * scale**3
        return lo, hi, max(vol, 1e-12), 0
    if kind == "MESH":
        verts, tris = _mesh_triangles(src, depsgraph)
        vol = _signed_volume(verts, tris)
        lo, hi = verts.min(0), verts.max(0)
        if vol <= 1e-9 * max(float(np.prod(np.maximum(hi - lo, 1e-9))), 1e-30):
            raise SourceError(f"Mesh '{src.name}' encloses no volume (is it closed?)")
        return lo, hi, vol, 0
    raise SourceError(f"Unknown source kind {kind!r} for '{src.name}'")


# --------------------------------------------------------------------------- particles


def _particle_system(src, depsgraph, name: str):
    ev = evaluated(src, depsgraph)
    if not len(ev.particle_systems):
        raise SourceError(f"Object '{src.name}' has no particle system")
    psys = ev.particle_systems.get(name) if name else ev.particle_systems[0]
    if psys is None:
        raise SourceError(f"Object '{src.name}' has no particle system named '{name}'")
    return psys


def _read_particles(psys):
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


def from_particles(src, depsgraph, props, frame: int) -> Sample:
    psys = _particle_system(src, depsgraph, props.particle_system)
    loc, size, alive = _read_particles(psys)
    if not len(loc):
        raise SourceError(f"Particle system '{psys.name}' on '{src.name}' has no particles")
    idx = np.nonzero(alive == ALIVE)[0]
    if not len(idx):
        raise SourceError(
            f"Particle system '{psys.name}' on '{src.name}' has no alive particles at frame {frame}"
        )
    stride = max(1, props.resolved_stride)
    if stride > 1:  # by particle index, so the same particles stay from frame to frame
        idx = idx[idx % stride == 0] if np.any(idx % stride == 0) else idx[:1]
    radii = size[idx] * props.radius_scale * stride ** (1.0 / 3.0)
    return Sample(loc[idx], radii, np.ones(len(idx)), "PARTICLES")


# --------------------------------------------------------------------------- volumes (OpenVDB)


def import_openvdb():
    """Blender's bundled ``openvdb`` module (OpenVDB 12, nanobind)."""
    try:
        import openvdb
    except ImportError:
        scripts = bpy.utils.system_resource("SCRIPTS")
        py = f"python{sys.version_info.major}.{sys.version_info.minor}"
        path = os.path.join(os.path.dirname(scripts), "python", "lib", py, "site-packages")
        if path not in sys.path:
            sys.path.append(path)
        import openvdb
    return openvdb


def volume_filepath(src, depsgraph) -> str:
    """Absolute path of the VDB file shown at the current frame (sequences resolved by Blender)."""
    vol = src.data
    ev = evaluated(src, depsgraph).data
    path = ""
    try:
        path = ev.grids.frame_filepath
    except (AttributeError, RuntimeError):
        path = ""
    if not path:
        path = vol.filepath
    if not path:
        raise SourceError(f"Volume '{src.name}' has no OpenVDB file")
    return bpy.path.abspath(path, library=vol.library)


_density_cache: dict = {}


def _read_density(src, depsgraph, grid_name: str):
    """(density [i, j, k] float32, index of arr[0, 0, 0], index->world 4x4, key) of a volume's grid.

    Indices are the grid's own (absolute) voxel indices, so a lattice anchored on them stays put
    from frame to frame. Cached per object, file, modification time and grid.
    """
    path = volume_filepath(src, depsgraph)
    if not os.path.isfile(path):
        raise SourceError(f"Volume '{src.name}': file not found: {path}")
    mw = _mat(evaluated(src, depsgraph).matrix_world)
    arr, origin, local, key = read_grid_file(path, grid_name, f"Volume '{src.name}'", src.name)
    return arr, origin, mw @ local, key


def read_grid_file(path: str, grid_name: str, who: str, cache_key: str):
    """(values [i, j, k] float32, index of arr[0, 0, 0], index->file space 4x4, key) of one float
    grid of a VDB file, cached under ``cache_key`` by path, modification time and grid; ``who``
    names the source in errors."""
    key = (path, os.path.getmtime(path), grid_name)
    hit = _density_cache.get(cache_key)
    if hit is None or hit[0] != key:
        vdb = import_openvdb()
        try:
            metas = vdb.readAllGridMetadata(path)
        except Exception as e:  # openvdb raises its own types
            raise SourceError(f"{who}: cannot read {path}: {e}") from e
        names = [g.name for g in metas]
        if grid_name not in names:
            raise SourceError(
                f"{who} has no '{grid_name}' grid (grids: {', '.join(names) or 'none'}; "
                "pick one with Grid)"
            )
        grid = vdb.read(path, grid_name)
        lo, hi = grid.evalActiveVoxelBoundingBox()
        lo, hi = np.array(lo), np.array(hi)
        if np.any(hi < lo):
            raise SourceError(f"{who}: grid '{grid_name}' is empty")
        arr = np.zeros(tuple(hi - lo + 1), np.float32)
        try:
            grid.copyToArray(arr, ijk=tuple(int(v) for v in lo))
        except TypeError as e:
            raise SourceError(f"{who}: grid '{grid_name}' is not a float grid") from e
        t = grid.transform
        o = np.array(t.indexToWorld((0.0, 0.0, 0.0)))
        axes = [np.array(t.indexToWorld(tuple(float(v) for v in e))) - o for e in np.eye(3)]
        local = np.eye(4)
        local[:3, :3] = np.stack(axes, axis=1)
        local[:3, 3] = o  # absolute index -> volume object space
        _density_cache[cache_key] = hit = (key, arr, lo.astype(np.int64), local)
    _, arr, origin, local = hit
    return arr, origin, local, key


#: FIXED budget on an evolving volume: a frame whose volume would exceed the budget by more than
#: this at the resolved spacing gets a coarser spacing, in steps of CAP_STEP (a short ladder, so the
#: lattice stays the same from frame to frame while the volume changes a little)
CAP_TOLERANCE = 1.1
CAP_STEP = 2.0 ** (1.0 / 9.0)


def volume_block(props, active_voxels: int, vox: float) -> float:
    """Lattice step in voxels for this frame: the resolved spacing, coarsened on the CAP_STEP
    ladder when the frame's volume would give more than ``budget_cap`` x CAP_TOLERANCE."""
    k = props.resolved_spacing / vox if props.resolved_spacing > 0 else 1.0
    ratio = active_voxels / k**3 / (CAP_TOLERANCE * budget_cap(props))
    if ratio > 1.0:
        k *= CAP_STEP ** math.ceil(math.log(ratio) / (3.0 * math.log(CAP_STEP)) - 1e-9)
    return k


def _trilinear(a: np.ndarray, u: np.ndarray, ap: np.ndarray | None = None) -> np.ndarray:
    """Trilinear interpolation of ``a`` (values at integer nodes) at points ``u`` (M, 3), 0 outside.
    ``ap``: ``a`` already padded by one (to reuse)."""
    ap = np.pad(a, 1) if ap is None else ap
    u = u + 1.0
    i0 = np.floor(u).astype(np.int64)
    t = u - i0
    lim = np.array(ap.shape) - 1
    out = np.zeros(len(u))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                idx = np.minimum(np.maximum(i0 + (dx, dy, dz), 0), lim)
                w = (
                    (t[:, 0] if dx else 1 - t[:, 0])
                    * (t[:, 1] if dy else 1 - t[:, 1])
                    * (t[:, 2] if dz else 1 - t[:, 2])
                )
                out += w * ap[idx[:, 0], idx[:, 1], idx[:, 2]]
    return out


def _box_mean(arr: np.ndarray, centres: np.ndarray, k: float) -> np.ndarray:
    """Exact mean of voxel density (piecewise constant, voxel i spans [i - 1/2, i + 1/2]) over
    cubes of side ``k`` voxels centred at ``centres`` (array index units); 0 outside the array."""
    integ = np.zeros(tuple(np.array(arr.shape) + 1))
    integ[1:, 1:, 1:] = arr.astype(np.float64).cumsum(0).cumsum(1).cumsum(2)
    lo = np.clip(centres + 0.5 - k / 2.0, 0, np.array(arr.shape))
    hi = np.clip(centres + 0.5 + k / 2.0, 0, np.array(arr.shape))
    total = np.zeros(len(centres))
    ip = np.pad(integ, 1)
    # the integral image is trilinear inside each voxel: interpolating it is exact
    for bits in range(8):
        corner = np.where([(bits >> a) & 1 for a in range(3)], hi, lo)
        sign = (-1) ** (3 - bin(bits).count("1"))
        total += sign * _trilinear(integ, corner, ip)
    return total / k**3


def _volume_lattice(arr, origin, alo, ahi, k: float, thr: float):
    """Lattice points at whole multiples of ``k`` in the grid's own index space (anchored to the
    volume, so the lattice does not move when the density's bounding box changes from frame to
    frame) between ``alo`` and ``ahi``: (index into arr, absolute index, density above thr)."""
    axes = [
        np.arange(math.ceil(a / k), math.floor(b / k) + 1) * k
        for a, b in zip(alo, ahi, strict=True)
    ]
    if any(len(a) == 0 for a in axes):
        axes = [np.array([(a + b) / 2.0]) for a, b in zip(alo, ahi, strict=True)]
    ijk = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    rel = ijk - origin
    # point samples: the count follows the volume (volume / spacing^3)
    return rel, ijk, _trilinear(arr, rel) > thr


def from_volume(src, depsgraph, props, frame: int) -> Sample:
    arr, origin, i2w, _ = _read_density(src, depsgraph, props.density_grid)
    return fill_volume(src, arr, origin, i2w, props, frame, "VOLUME")


def fill_volume(src, arr, origin, i2w, props, frame: int, kind: str) -> Sample:
    """Metaballs on a lattice over one grid (``arr`` from index ``origin``, ``i2w`` index -> world),
    weighted by the grid's mean value in each block (times the grid multiplier)."""
    thr = props.density_threshold
    vox = _mean_scale(i2w)
    active = arr > thr
    if not active.any():
        raise SourceError(
            f"{_LABEL.get(kind, 'Volume')} '{src.name}': grid '{props.density_grid}' has no "
            f"value above {thr:g} at frame {frame}"
        )
    k = volume_block(props, int(active.sum()), vox)
    cap = CAP_TOLERANCE * budget_cap(props)
    nz = np.argwhere(active)
    alo, ahi = nz.min(0) + origin - 1, nz.max(0) + origin + 1
    for _ in range(64):  # the ladder's estimate is a volume ratio: check the actual count
        rel, ijk, sel = _volume_lattice(arr, origin, alo, ahi, k, thr)
        if sel.sum() <= cap:
            break
        k *= CAP_STEP
    if not sel.any():  # a wisp thinner than the lattice: take its densest voxel
        best = np.unravel_index(np.argmax(arr), arr.shape)
        rel = np.array([best], float)
        ijk = rel + origin
        sel = np.array([True])
    rel, ijk = rel[sel], ijk[sel]
    w = _box_mean(arr, rel, k) if k >= 1.0 else _trilinear(arr, rel)
    keep = w > 0
    centers = _xform(i2w, ijk[keep])
    radii = np.full(len(centers), vox * k * props.radius_scale)
    values = w[keep] * props.grid_multiplier  # H5 (issue 9): grid multiplier
    smp = Sample(centers, radii, values / props.density_reference, kind)
    return material_optics.apply(smp, props, values, vox * k)  # H5: the source's material


# --------------------------------------------------------------------------- metaball objects

#: converting a metaball object with more elements than this defaults to ELEMENTS mode
FILL_MAX_ELEMENTS = 500


def _metaball_elements(src, depsgraph=None):
    """(centres, radii in the object's local space, stiffness, negative, threshold, world matrix)
    of the evaluated metaball (its animated elements and transform)."""
    ev = evaluated(src, depsgraph)
    mb = ev.data
    n = len(mb.elements)
    if not n:
        raise SourceError(f"Metaball '{src.name}' has no elements")
    co = np.zeros(n * 3, np.float32)
    rad = np.zeros(n, np.float32)
    stiff = np.zeros(n, np.float32)
    neg = np.zeros(n, bool)
    els = mb.elements
    els.foreach_get("co", co)
    els.foreach_get("radius", rad)
    els.foreach_get("stiffness", stiff)
    els.foreach_get("use_negative", neg)
    if not (~neg).any():
        raise SourceError(f"Metaball '{src.name}' has only negative elements")
    c = co.reshape(n, 3).astype(np.float64)
    return (c, rad.astype(np.float64), stiff.astype(np.float64), neg, float(mb.threshold),
            _mat(ev.matrix_world))


def metaball_elements_count(src) -> int:
    return len(src.data.elements) if src.type == "META" else 0


#: most (point, element) pairs evaluated at once by :func:`metaball_field` (bounds its memory)
FIELD_CHUNK = 1 << 20


def metaball_field(points, c, r, s, neg) -> np.ndarray:
    """Blender's ball field: sum of +-stiffness * (1 - d^2/R^2)^3 inside each element.

    Points are grouped into cells of a spatial hash; each cell only sees the elements whose
    bounding box reaches it, evaluated in chunks of at most FIELD_CHUNK pairs, so the time is
    about (points x elements near them) and the memory is bounded whatever the element count.
    """
    points = np.asarray(points, np.float64)
    f = np.zeros(len(points))
    if not len(points) or not len(c):
        return f
    sign = np.where(neg, -1.0, 1.0) * s
    inv_r2 = 1.0 / np.maximum(r, 1e-30) ** 2
    plo, phi = points.min(0), points.max(0)
    span = np.maximum(phi - plo, 1e-12)
    # cells of ~4096 points each, but not much smaller than a typical element
    h = max(float(np.prod(span) * 4096 / len(points)) ** (1 / 3), float(np.median(r)), 1e-9)
    cell = np.floor((points - plo) / h).astype(np.int64)
    dims = cell.max(0) + 1
    flat = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(flat, kind="stable")
    bounds = np.flatnonzero(np.diff(flat[order])) + 1
    elo, ehi = c - r[:, None], c + r[:, None]
    for grp in np.split(order, bounds):
        p = points[grp]
        glo, ghi = p.min(0), p.max(0)
        near = np.flatnonzero(np.all((ehi >= glo) & (elo <= ghi), axis=1))
        if not len(near):
            continue
        mid = (glo + ghi) / 2
        pc = p - mid
        cc, ir2, sg = c[near] - mid, inv_r2[near], sign[near]
        cc2 = (cc**2).sum(1)
        step = max(1, FIELD_CHUNK // len(pc))
        acc = np.zeros(len(pc))
        for e0 in range(0, len(near), step):
            sl = slice(e0, e0 + step)
            d2 = (pc**2).sum(1)[:, None] + cc2[None, sl] - 2.0 * pc @ cc[sl].T
            t = np.clip(1.0 - d2 * ir2[None, sl], 0.0, None)
            acc += (t * t * t) @ sg[sl]
        f[grp] = acc
    return f


#: lattice points used to measure a metaball object's filled volume (once, at convert / refit)
VOLUME_SAMPLES = 32_768


def _metaball_volume(c, r, s, neg, thr) -> float:
    """Object-space volume where the field reaches the threshold, counted on a lattice of about
    VOLUME_SAMPLES points over the elements' bounds: overlapping elements count once, and their
    summed fields (which reach beyond each element's own surface) are included."""
    pos = ~neg
    if not pos.any():
        return 0.0
    lo, hi = (c[pos] - r[pos, None]).min(0), (c[pos] + r[pos, None]).max(0)
    span = np.maximum(hi - lo, 1e-12)
    h = float(np.prod(span) / VOLUME_SAMPLES) ** (1.0 / 3.0)
    n = np.maximum(np.ceil(span / h).astype(np.int64), 2)
    step = span / n
    axes = [lo[i] + (np.arange(n[i]) + 0.5) * step[i] for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    inside = int((metaball_field(pts, c, r, s, neg) >= thr).sum())
    if inside == 0:  # thinner than the lattice: a field at threshold 0.6 reaches ~0.58 r
        return float(np.sum(4.0 / 3.0 * math.pi * (0.6 * r[pos]) ** 3))
    return inside * float(np.prod(step))


def _drop_isolated(inside: np.ndarray) -> np.ndarray:
    """``inside`` (3D bool) without cells that have no inside neighbour (26-connected)."""
    p = np.pad(inside, 1)
    nb = np.zeros(inside.shape, np.int16)
    nx, ny, nz = inside.shape
    for dx in (0, 1, 2):
        for dy in (0, 1, 2):
            for dz in (0, 1, 2):
                if (dx, dy, dz) != (1, 1, 1):
                    nb += p[dx : dx + nx, dy : dy + ny, dz : dz + nz]
    kept = inside & (nb > 0)
    return kept if kept.any() else inside


def from_metaball(src, depsgraph, props, frame: int) -> Sample:
    c, r, s, neg, thr, m = _metaball_elements(src, depsgraph)
    pos = ~neg
    scale = _mean_scale(m)
    if props.metaball_mode == "ELEMENTS" or props.resolved_spacing <= 0:
        rad = 0.6 * r[pos] * scale * props.radius_scale
        return Sample(_xform(m, c[pos]), rad, np.ones(pos.sum()), "METABALL")
    sp = props.resolved_spacing
    sl = sp / max(scale, 1e-30)  # the lattice lives in the object's space, anchored at its origin
    lo, hi = (c[pos] - r[pos, None]).min(0), (c[pos] + r[pos, None]).max(0)
    i0, i1 = np.floor(lo / sl).astype(np.int64), np.ceil(hi / sl).astype(np.int64)
    axes = [(np.arange(a, b) + 0.5) * sl for a, b in zip(i0, i1, strict=True)]
    shape = tuple(len(a) for a in axes)
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    inside = (metaball_field(pts, c, r, s, neg) >= thr).reshape(shape)
    if not inside.any():
        raise SourceError(f"Metaball '{src.name}': its field never reaches the threshold {thr:g}")
    inside = _drop_isolated(inside)  # a lone lattice point shows as a speck
    pts = _xform(m, pts[inside.ravel()])
    return Sample(pts, np.full(len(pts), sp * props.radius_scale), np.ones(len(pts)), "METABALL")


# --------------------------------------------------------------------------- meshes


def _mesh_triangles(src, depsgraph):
    """World-space vertices (nv, 3) and triangles (nt, 3) of the evaluated mesh."""
    local, tris, mat = _mesh_local(src, depsgraph)
    return _xform(mat, local), tris


def _mesh_local(src, depsgraph):
    """Object-space vertices, triangles and the object's world matrix (4 x 4)."""
    ev = evaluated(src, depsgraph)
    me = ev.to_mesh()
    try:
        me.calc_loop_triangles()
        nv, nt = len(me.vertices), len(me.loop_triangles)
        if nt == 0:
            raise SourceError(f"Mesh '{src.name}' has no faces to fill")
        co = np.zeros(nv * 3, np.float32)
        me.vertices.foreach_get("co", co)
        tris = np.zeros(nt * 3, np.int32)
        me.loop_triangles.foreach_get("vertices", tris)
    finally:
        ev.to_mesh_clear()
    return co.reshape(nv, 3).astype(np.float64), tris.reshape(nt, 3), _mat(ev.matrix_world)


def _signed_volume(verts, tris) -> float:
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    return abs(float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6.0)


def inside_mesh(verts, tris, pts_xy, zs) -> np.ndarray:
    """Inside test by ray parity along +z, one ray column per (x, y): (len(pts_xy), len(zs)) bool.

    Uses Blender's BVH tree (mathutils); a column is cast until it leaves the mesh, so the cost is
    columns x crossings, not points.
    """
    from mathutils import Vector
    from mathutils.bvhtree import BVHTree

    bvh = BVHTree.FromPolygons([tuple(v) for v in verts], [tuple(t) for t in tris.tolist()])
    lo, hi = verts.min(0), verts.max(0)
    span = float(np.max(hi - lo))
    eps = 1e-6 * span
    z0 = lo[2] - 0.01 * span
    out = np.zeros((len(pts_xy), len(zs)), bool)
    up = Vector((0.0, 0.0, 1.0))
    for i, (x, y) in enumerate(pts_xy):
        hits = []
        o = Vector((x, y, z0))
        while True:
            loc, _n, _idx, _d = bvh.ray_cast(o, up)
            if loc is None or len(hits) > 1000:
                break
            hits.append(loc.z)
            o = Vector((x, y, loc.z + eps))
        if len(hits) >= 2:
            h = np.array(hits)
            crossings = np.searchsorted(h, zs)
            out[i] = crossings % 2 == 1
    return out


_fill_cache: dict = {}


def _input_key(*arrays_and_values) -> bytes:
    h = hashlib.blake2b(digest_size=16)
    for a in arrays_and_values:
        h.update(
            np.ascontiguousarray(a).tobytes() if isinstance(a, np.ndarray) else repr(a).encode()
        )
    return h.digest()


def from_mesh(src, depsgraph, props, frame: int) -> Sample:
    local, tris, mat = _mesh_local(src, depsgraph)
    world = _xform(mat, local)
    key = _input_key(world, tris, props.resolved_spacing, props.radius_scale)
    hit = _fill_cache.get(("MESH", src.name))
    if hit is not None and hit[0] == key:  # unchanged mesh: no BVH, no ray casts
        return hit[1]
    smp = _fill_mesh(src, local, world, tris, mat, props)
    _fill_cache[("MESH", src.name)] = (key, smp)
    return smp


def _anchored_axis(lo: float, hi: float, s: float) -> np.ndarray:
    """Lattice coordinates (k + 1/2) s inside [lo, hi], k integer: anchored at the object's
    origin, so a deforming mesh keeps the points of its unchanged parts; the middle if none."""
    k = np.arange(np.ceil(lo / s - 0.5), np.floor(hi / s - 0.5) + 1)
    return (k + 0.5) * s if len(k) else np.array([(lo + hi) / 2])


def _fill_mesh(src, local, world, tris, mat, props) -> Sample:
    """Lattice points inside the mesh (vertices ``local`` in object space, ``world`` the same
    through ``mat``), ``resolved_spacing`` apart in world units. The lattice lives in the
    object's space (it moves, turns and scales with the object) and is anchored at its origin,
    not at its bounds."""
    span = float(np.max(world.max(0) - world.min(0)))
    sp = props.resolved_spacing if props.resolved_spacing > 0 else span / 16
    axis_scale = np.maximum(np.linalg.norm(mat[:3, :3], axis=0), 1e-30)
    step = sp / axis_scale  # object-space spacing per axis
    lo, hi = local.min(0), local.max(0)
    # a tiny irrational offset keeps columns off edges and vertices of axis-aligned meshes
    jitter = step * 1e-3 * np.array([0.7071, 0.5773, 0.0])
    xs, ys, zs = (_anchored_axis(lo[i], hi[i], step[i]) + jitter[i] for i in range(3))
    cols = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    inside = inside_mesh(local, tris, cols, zs)
    ci, zi = np.nonzero(inside)
    if not len(ci):
        raise SourceError(f"Mesh '{src.name}' encloses no volume at this spacing ({sp:g})")
    pts = _xform(mat, np.column_stack([cols[ci], zs[zi]]))
    return Sample(pts, np.full(len(pts), sp * props.radius_scale), np.ones(len(pts)), "MESH")


def clear_caches() -> None:
    """Forget cached VDB reads and mesh fills (on file load)."""
    _density_cache.clear()
    _fill_cache.clear()


def from_fluid(src, depsgraph, props, frame: int) -> Sample:
    from . import fluid  # H5 (issue 9)

    arr, origin, i2w, _ = fluid.read_grid(src, depsgraph, props.density_grid)
    return fill_volume(src, arr, origin, i2w, props, frame, "FLUID")


READERS = {
    "PARTICLES": from_particles,
    "VOLUME": from_volume,
    "FLUID": from_fluid,  # H5 (issue 9)
    "METABALL": from_metaball,
    "MESH": from_mesh,
}


def sample(props, depsgraph, frame: int) -> Sample:
    """Read the cloud's source at the current (evaluated) frame."""
    src = props.source
    if src is None:
        raise SourceError("has no source object (was it deleted?)")
    kind = detect_kind(src, props.source_kind)
    smp = READERS[kind](src, depsgraph, props, frame)
    if not len(smp):
        raise SourceError(f"Source '{src.name}' gives no metaballs at frame {frame}")
    bad = ~(smp.radii > 0)
    if bad.all():
        raise SourceError(
            f"Source '{src.name}' gives a zero-size cloud (all radii are 0; check the "
            "particle size or Radius Scale)"
        )
    if bad.any():  # drop zero-size particles, keep the rest
        keep = ~bad
        dens = None if smp.density is None else smp.density[keep]
        smp = Sample(smp.centers[keep], smp.radii[keep], smp.weights[keep], smp.kind, dens,
                     smp.albedo, smp.g)
    return smp

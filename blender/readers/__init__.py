"""Blender readers: one module per source kind, each turning a scene object into plain arrays.

Every reader module has ``measure(src, depsgraph, props) -> Extent`` (what the budget needs, read
at convert / refit) and ``read(src, depsgraph, props, frame) -> Sample`` (the frame's metaballs,
world space). Both read the *evaluated* object of the depsgraph they are given (see
:func:`evaluated`), raise :class:`SourceError` naming the object, and never change the source.
The fills and budget rules they call live in the bpy-free core (``cloudmatrix.fill``,
``cloudmatrix.budget``). A new source kind is a new module here plus one line in
``blender/sources.py``'s ``READERS``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np


class SourceError(ValueError):
    """A source that cannot become a cloud; the message names the object."""


@dataclass
class Sample:
    centers: np.ndarray  # (N, 3) float64, world space
    radii: np.ndarray  # (N,) float64 > 0, world units
    weights: np.ndarray  # (N,) float64 >= 0: optical-depth multiplier (1 = the cloud's extinction)
    kind: str
    # optics from the source's volume material (blender.material_optics); None: the cloud's own
    density: np.ndarray | None = None  # (N,) peak extinction coefficient, 1 / world unit
    albedo: float | None = None
    g: float | None = None
    note: str = ""  # what the artist should know about this fill (stats), "" if nothing
    _key: bytes | None = field(default=None, init=False, repr=False, compare=False)
    _extent: float | None = field(default=None, init=False, repr=False, compare=False)

    @classmethod
    def empty(cls, kind: str) -> Sample:
        return cls(np.zeros((0, 3)), np.zeros(0), np.zeros(0), kind)

    def key(self) -> bytes:
        """Hash of the arrays, computed once (a Sample is not changed after it is made: a cached
        one is reused from relight to relight)."""
        if self._key is None:
            h = hashlib.blake2b(digest_size=16)
            for a in (self.centers, self.radii, self.weights):
                h.update(np.ascontiguousarray(a).tobytes())
            if self.density is not None:
                h.update(np.ascontiguousarray(self.density).tobytes())
                h.update(repr((self.albedo, self.g)).encode())
            self._key = h.digest()
        return self._key

    def extent(self) -> float:
        """The largest side of the metaballs' box (centres +- radii), computed once."""
        if self._extent is None:
            lo = (self.centers - self.radii[:, None]).min(0)
            hi = (self.centers + self.radii[:, None]).max(0)
            self._extent = float(np.max(hi - lo))
        return self._extent

    def subset(self, keep: np.ndarray) -> Sample:
        """The metaballs selected by ``keep`` (boolean mask), optics kept."""
        dens = None if self.density is None else self.density[keep]
        return Sample(self.centers[keep], self.radii[keep], self.weights[keep], self.kind, dens,
                      self.albedo, self.g)

    def __len__(self) -> int:
        return len(self.radii)


@dataclass
class Extent:
    """What the budget needs of a source, world space: its box, its volume (units^3), and for
    particles the particle count and the particles' radius (both frame-independent)."""

    lo: np.ndarray
    hi: np.ndarray
    volume: float
    count: int = 0
    radius: float = 0.0


def matrix(m) -> np.ndarray:
    return np.array(m, dtype=np.float64)


def xform(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ m[:3, :3].T + m[:3, 3]


def mean_scale(m: np.ndarray) -> float:
    return float(abs(np.linalg.det(m[:3, :3])) ** (1.0 / 3.0))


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
        if ob.type == "MESH" and any(m.type == "FLUID" and m.fluid_type == "DOMAIN"
                                     for m in ob.modifiers):
            return True  # a fluid domain's cache changes every frame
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


def input_key(*arrays_and_values) -> bytes:
    """Hash of arrays and plain values (a fill cache's key)."""
    h = hashlib.blake2b(digest_size=16)
    for a in arrays_and_values:
        h.update(
            np.ascontiguousarray(a).tobytes() if isinstance(a, np.ndarray) else repr(a).encode()
        )
    return h.digest()

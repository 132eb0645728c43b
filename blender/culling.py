"""Renders leave out the billboards hidden whole behind the cloud (``cloudmatrix.visibility``).

For each frame a render evaluates (the frame handler, given the render's depsgraph: F12, ``-b``
batch renders, ``tools.render``, the look-dev), every cloud's billboards are tested against the
scene camera as the node group draws them (centres moved off their plane as ``nodes._off_plane``
moves them, the near-faded optical depth, sigma = radius / 2, in world space); those hidden behind
a transmittance under 1/255 are marked ``nodes.HIDDEN`` and the view they were found for goes to
the modifier (``nodes.set_cull_view``), which the group compares with the view it renders:
anything else (the camera moved without a frame change, another camera, another aspect, a
camera moving within the frame) draws every billboard. Only one cloud's own billboards hide each
other: EEVEE orders separate objects itself. Nothing is culled for a camera the core's does not
describe (orthographic, panoramic, lens shift, non-square pixels) or a cloud scaled unevenly,
nor with the scene's Cull Hidden Billboards off. The viewport never culls (the group's render
branch alone reads the mark). Writing points (``lighting.write_cloud``) drops the mark.
"""

from __future__ import annotations

import time

import numpy as np

from ..cloudmatrix import visibility
from ..cloudmatrix.composite import Camera, near_fade
from . import lighting, nodes

#: how far from a rotation times a uniform scale a matrix may be (relative) and still be culled for
UNIFORM_TOLERANCE = 1e-6


def is_render(depsgraph) -> bool:
    """Whether ``depsgraph`` is a render's (Is Viewport false in the group)."""
    return depsgraph is not None and depsgraph.mode == "RENDER"


def _uniform(m3) -> bool:
    """Whether the 3x3 ``m3`` (numpy) is a rotation times a uniform scale (no shear)."""
    gram = m3.T @ m3
    s2 = np.trace(gram) / 3.0
    return s2 > 0 and np.abs(gram - s2 * np.eye(3)).max() <= UNIFORM_TOLERANCE * s2


def camera_view(scene, depsgraph):
    """(core camera, clip (start, end), projection values) of the scene camera as the render
    draws it, or None where the core's camera does not describe it."""
    cam = scene.camera
    if cam is None or cam.type != "CAMERA" or cam.data.type != "PERSP":
        return None
    r = scene.render
    w = max(1, round(r.resolution_x * r.resolution_percentage / 100))
    h = max(1, round(r.resolution_y * r.resolution_percentage / 100))
    ev = cam.evaluated_get(depsgraph)
    p = np.array(ev.calc_matrix_camera(depsgraph, x=r.resolution_x, y=r.resolution_y,
                                       scale_x=r.pixel_aspect_x, scale_y=r.pixel_aspect_y))
    m = np.array(ev.matrix_world)
    if (abs(p[0, 2]) > 1e-9 or abs(p[1, 2]) > 1e-9 or r.pixel_aspect_x != r.pixel_aspect_y
            or not _uniform(m[:3, :3])):
        return None
    tan_x, tan_y = 1.0 / p[0, 0], 1.0 / p[1, 1]
    if abs(tan_x / tan_y - r.resolution_x / r.resolution_y) > 1e-6 * tan_x / tan_y:
        return None  # not the core's square pixels
    axes = m[:3, :3] / np.linalg.norm(m[:3, :3], axis=0)
    core = Camera(m[:3, 3], m[:3, 3] - axes[:, 2], up=axes[:, 1],
                  fov_deg=float(np.degrees(2.0 * np.arctan(max(tan_x, tan_y)))), width=w, height=h)
    clip = (float(ev.data.clip_start), float(ev.data.clip_end))
    return core, clip, {"Cull Lens": (p[0, 0], p[1, 1], p[0, 2]),
                        "Cull Clip": (p[1, 2], *clip)}


def filter_width(scene) -> float:
    """Pixels beyond the image a border pixel's samples may come from: the wider of EEVEE's
    filter size and Cycles' filter width, plus one."""
    cycles = getattr(scene, "cycles", None)
    return 1.0 + max(scene.render.filter_size, getattr(cycles, "filter_width", 0.0))


def drawn_billboards(cloud, depsgraph, camera: Camera):
    """(centres (N, 3) world, radii (N,) world, optical depths (N,)) of the cloud's points as the
    group draws them for ``camera``, or None where the cloud is scaled unevenly."""
    mesh = cloud.data
    m = lighting._cloud_matrix(cloud, depsgraph)
    if not _uniform(m[:3, :3]):
        return None
    n = len(mesh.vertices)
    co = np.zeros(n * 3, np.float32)
    if n:
        lighting._positions(mesh).foreach_get("vector", co)
    centres = co.reshape(n, 3).astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    radii = lighting.get_attr(mesh, "cm_radius", 1).astype(np.float64) * np.cbrt(
        abs(np.linalg.det(m[:3, :3])))
    tau = lighting.get_attr(mesh, "cm_tau", 1).astype(np.float64) * near_fade(
        np.linalg.norm(centres - camera.position, axis=1), radii)
    # nodes._off_plane: toward the camera along its axis, by OFF_PLANE r frac(index x golden)
    spread = np.arange(n, dtype=np.float32) * np.float32(nodes._GOLDEN)
    step = (spread - np.floor(spread)).astype(np.float64) * radii * nodes.OFF_PLANE
    return centres - step[:, None] * camera.forward, radii, tau


def cull_view(cloud, scene, depsgraph, projection: dict) -> dict:
    """The modifier's CULL_INPUTS values (but Cull View) for the scene camera and the cloud, as
    the group computes them: the camera's location, +Z and +Y in the cloud's space, the cloud's
    scale, and ``projection`` (:func:`camera_view`'s)."""
    mc = lighting._evaluated(cloud, depsgraph).matrix_world
    rel = np.array(mc.inverted_safe()) @ np.array(
        scene.camera.evaluated_get(depsgraph).matrix_world)
    turn = rel[:3, :3] / np.linalg.norm(rel[:3, :3], axis=0)
    return {"Cull Camera": rel[:3, 3], "Cull Axis": turn[:, 2], "Cull Up": turn[:, 1],
            "Cull Scale": np.array(mc.to_scale()), **projection}


def _write_hidden(cloud, hidden: np.ndarray) -> None:
    """``hidden`` as the cloud's HIDDEN point attribute (left as it is, and the mesh not
    updated, where it already holds these values)."""
    attrs = cloud.data.attributes
    a = attrs.get(nodes.HIDDEN)
    if a is not None and (a.data_type != "BOOLEAN" or a.domain != "POINT"):
        attrs.remove(a)
        a = None
    if a is not None:
        old = np.zeros(len(hidden), bool)
        a.data.foreach_get("value", old)
        if np.array_equal(old, hidden):
            return
    else:
        a = attrs.new(nodes.HIDDEN, "BOOLEAN", "POINT")
    a.data.foreach_set("value", hidden)
    cloud.data.update()


def clear(cloud) -> None:
    """No billboard of ``cloud`` culled: its Cull View off (the mark stays, unread)."""
    nodes.set_cull_view(cloud, None)


def update_cloud(cloud, scene, depsgraph, view) -> int | None:
    """Find and mark the cloud's hidden billboards for ``view`` (:func:`camera_view`, None:
    nothing culled); returns how many, or None where nothing is culled."""
    stats = lighting.STATS.setdefault(cloud.name, {})
    t0 = time.perf_counter()
    drawn = None if view is None else drawn_billboards(cloud, depsgraph, view[0])
    if drawn is None or not len(drawn[2]):
        clear(cloud)
        stats.update(culled=None, cull_ms=0.0)
        return None
    camera, clip, projection = view
    hidden = visibility.hidden_billboards(*drawn, camera, clip=clip, border=filter_width(scene))
    _write_hidden(cloud, hidden)
    nodes.set_cull_view(cloud, cull_view(cloud, scene, depsgraph, projection))
    culled = int(hidden.sum())
    stats.update(culled=culled, cull_ms=(time.perf_counter() - t0) * 1e3)
    return culled


def update_scene(scene, depsgraph) -> dict:
    """Every cloud of ``scene`` for a render's frame (:func:`update_cloud`): {name: count or
    None}; nothing culled anywhere with the scene's Cull Hidden Billboards off. A cloud whose
    pass fails is drawn whole (its Cull View off) and the error printed: the render goes on."""
    view = camera_view(scene, depsgraph) if scene.cloudmatrix.cull_hidden else None
    out = {}
    for cloud in lighting.clouds(scene):
        try:
            out[cloud.name] = update_cloud(cloud, scene, depsgraph, view)
        except (ValueError, RuntimeError) as e:
            clear(cloud)
            out[cloud.name] = None
            print(f"CloudMatrix: cloud '{cloud.name}': hidden billboards not culled ({e})")
    return out

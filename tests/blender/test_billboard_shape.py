"""The billboard's shape: the node group draws each metaball as the octagon around the disc where
its optical depth is above ``TAU_CUTOFF`` (the material draws nothing outside it), not the whole
4-sigma quad, so EEVEE shades far fewer fragments, and never larger than the quad's inscribed
octagon (where cm.composite cuts a dense billboard); the image stays that of untrimmed ones."""

from __future__ import annotations

import math
import sys

import bl_helpers as h
import bpy
import numpy as np
import pytest
from test_render import _grid_arrays

#: peak optical depths from below the cutoff (nothing drawn) to past the quad's inscribed circle
#: (tau > TAU_CUTOFF e^8: the quad's inscribed octagon), through every octagon size
TAUS = np.geomspace(2e-4, 3e3, 20)
#: test_renders_draw_the_octagons_image's render size (the fixture sets it)
OCTAGONS_IMAGE_RES = (128, 96)


@pytest.fixture
def graded_cloud(ext, fresh_scene):
    """20 billboards of one radius in a row of optical depths TAUS, far from the camera (no near
    fade), written directly (not lit live)."""
    scene = fresh_scene
    h.look_at(scene.camera, location=(0, -9, 0))
    # at the resolution of test_renders_draw_the_octagons_image
    cloud = h.written_cloud(scene, OCTAGONS_IMAGE_RES)
    arrays = _grid_arrays(np.linspace(-2.4, 2.4, 5), [0.0], np.linspace(-1.8, 1.8, 4), 0.25, 1.0,
                          0.3)
    arrays["cm_tau"] = TAUS.copy()
    ext.blender.lighting.write_cloud(cloud, arrays)
    bpy.context.view_layer.update()
    return scene, cloud


def _instance_shapes(cloud):
    """Per instance: its polygon's vertices (k, 2) in the unit quad's coordinates (side 1,
    centred: the shape mesh's in-plane coordinates times the instance's scale in its plane over
    its scale along its normal, the quad's side) and its corners' cm_uv mapped the same way (k,
    2), as the material maps them; and the instances' near-faded cm_tau (the light pack's alpha,
    what the shape's size follows)."""
    dg = bpy.context.evaluated_depsgraph_get()
    geometry = cloud.evaluated_get(dg).evaluated_geometry()
    refs = geometry.instance_references()
    pc = geometry.instances_pointcloud()
    n = len(pc.points)
    index = np.zeros(n, np.int32)
    pc.attributes[".reference_index"].data.foreach_get("value", index)
    tau = h.instance_attr(cloud, sys.modules[h.EXT_MODULE].blender.nodes.LIGHT_PACK, 4)[:, 3]
    flat = np.zeros(16 * n, np.float32)
    pc.attributes["instance_transform"].data.foreach_get("value", flat)
    cols = flat.reshape(n, 4, 4)  # column-major: [instance, column, row]
    np.testing.assert_allclose(cols[:, 3, :3], h.positions(cloud), atol=1e-2)
    sizes = np.linalg.norm(cols[:, :3, :3], axis=2)  # the x, y, z axes' lengths
    np.testing.assert_allclose(sizes[:, 0], sizes[:, 1], rtol=1e-5)
    np.testing.assert_allclose(sizes[:, 2], 4.0 * h.attr(cloud, "cm_radius"), rtol=1e-5)
    shapes = []
    for i, k in enumerate(index):
        mesh = refs[k].mesh
        assert len(mesh.polygons) == 1, len(mesh.polygons)
        s = sizes[i, 0] / sizes[i, 2]
        corners = list(mesh.polygons[0].vertices)
        xy = np.array([mesh.vertices[v].co[:2] for v in corners]) * s
        uv = np.zeros(2 * len(mesh.loops), np.float32)
        mesh.attributes["cm_uv"].data.foreach_get("vector", uv)
        uv = (uv.reshape(-1, 2)[list(mesh.polygons[0].loop_indices)] - 0.5) * s + 0.5
        shapes.append((xy, uv))
    return shapes, tau


def _area(xy) -> float:
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _inradius(xy) -> float:
    """Distance from the centre to the nearest edge of a convex polygon around it."""
    a, b = xy, np.roll(xy, -1, axis=0)
    edge = b - a
    keep = np.linalg.norm(edge, axis=1) > 1e-9
    cross = np.abs(a[keep, 0] * edge[keep, 1] - a[keep, 1] * edge[keep, 0])
    return float(np.min(cross / np.linalg.norm(edge[keep], axis=1)))


def test_billboard_covers_only_the_visible_disc(ext, graded_cloud):
    """Each instance is a polygon around the disc where tau exp(-b^2 / 2 sigma^2) > TAU_CUTOFF
    (b < sigma sqrt(2 ln(tau / TAU_CUTOFF)); the quad's half side is QUAD_SIZE sigma), nothing
    below the cutoff, the quad's inscribed octagon where the disc reaches past it, little area outside
    the disc. Catches the old whole quad for every metaball (area 1: up to 100 times the disc of
    a faint one, and drawn where tau < TAU_CUTOFF), a shape cutting into the disc (a wrong level
    or margin), and a cm_uv that is not the quad's (the material's Gaussian would move)."""
    _scene, cloud = graded_cloud
    nodes = ext.blender.nodes
    cutoff = nodes.TAU_CUTOFF
    shapes, tau = _instance_shapes(cloud)
    assert len(shapes) == len(TAUS)
    np.testing.assert_allclose(tau, TAUS, rtol=1e-5)
    for (xy, uv), t in zip(shapes, TAUS, strict=True):
        np.testing.assert_allclose(uv, xy + 0.5, atol=1e-6, err_msg=f"tau {t}")
        area = _area(xy)
        if t <= cutoff:
            assert area < 1e-7, (t, area)  # (the material draws nothing there either)
            continue
        disc = 0.5 * math.sqrt(2.0 * math.log(t / cutoff)) / nodes.QUAD_SIZE  # radius
        assert np.abs(xy).max() <= 0.5 + 1e-6, (t, xy)  # never past the quad
        if nodes.SHAPE_MARGIN * disc > 0.5:  # past the inscribed circle: the inscribed octagon
            assert _inradius(xy) >= 0.5 * (1 - 1e-6), (t, _inradius(xy))
            continue
        assert _inradius(xy) >= disc, (t, _inradius(xy), disc)
        # the octagon around the disc (8 tan(pi / 8) r^2 = 1.05 pi r^2), r rounded up to a level
        reach = nodes.SHAPE_MARGIN * disc + 0.5 / nodes.SHAPE_LEVELS
        assert area <= 8.0 * math.tan(math.pi / 8) * reach**2 + 1e-6, (t, area, disc)


def test_dense_billboards_are_never_larger_than_the_quads_inscribed_octagon(ext, graded_cloud):
    """No instance reaches past the quad's inscribed octagon (|x|, |y| <= 1/2, |x| + |y| <=
    sqrt(2) / 2 in the unit quad), the densest ones (tau > TAU_CUTOFF e^8) are that octagon, and
    their image is cut there as cm.composite cuts it. Catches the octagon through the quad's
    corners (1.66 quads of fragments, a dense cloud rendered 1.8 times slower) or any shape
    past the inscribed one."""
    _scene, cloud = graded_cloud
    shapes, tau = _instance_shapes(cloud)
    dense = tau > ext.blender.nodes.TAU_CUTOFF * math.exp(8.0)
    assert dense.sum() >= 4, tau  # (the fixture reaches them)
    octagon = 8.0 * math.tan(math.pi / 8) * 0.25  # the inscribed octagon's area
    for (xy, _uv), t, d in zip(shapes, tau, dense, strict=True):
        assert np.abs(xy).max() <= 0.5 + 1e-6, (t, xy)
        assert np.abs(xy).sum(axis=1).max() <= math.sqrt(0.5) + 1e-6, (t, xy)
        if d:
            assert _area(xy) == pytest.approx(octagon, rel=1e-5), (t, _area(xy))


def test_trimmed_billboards_render_as_untrimmed_octagons(ext, graded_cloud, tmp_path):
    """The trimmed billboards render the image of untrimmed ones (every point's shape the
    quad's inscribed octagon, size 1): what is cut away is only where the material draws
    nothing. Catches a shape that cuts visible fragments (a level rounded down, a lost margin)
    or a material that reads the shape's size wrong (the Gaussian would shrink or grow)."""
    scene, cloud = graded_cloud
    h.setup_render(scene, "BLENDER_EEVEE", samples=1, res=(64, 48))
    trimmed = h.render_still(scene, tmp_path / "trimmed.exr")
    mod = next(m for m in cloud.modifiers if m.type == "NODES")
    whole = mod.node_group.copy()
    size = whole.nodes["Shape Size"]  # level / SHAPE_LEVELS -> 1 for every point
    for slot in (0, 1):
        for link in list(size.inputs[slot].links):
            whole.links.remove(link)
        size.inputs[slot].default_value = 1.0
    group = mod.node_group
    mod.node_group = whole
    try:
        assert np.allclose([_area(xy) for xy, _uv in _instance_shapes(cloud)[0]],
                           8.0 * math.tan(math.pi / 8) * 0.25, rtol=1e-5)
        full = h.render_still(scene, tmp_path / "whole.exr")
    finally:
        mod.node_group = group
    assert full[..., 3].sum() > 5.0  # the billboards are in the picture
    diff = np.abs(trimmed - full)
    assert diff.max() < 2e-3, diff.max()  # half-float steps
    assert diff.mean() < 1e-5, diff.mean()


def _render_branch_mesh(ext, cloud):
    """The mesh a render draws for ``cloud`` (the group's realized branch), evaluated in the
    viewport through a copy of the group whose Is Viewport is unlinked (the switch picks the
    render's branch); returns (corners per face, the shape's size per face: COLOUR_PACK's
    alpha at the face's first vertex)."""
    mod = next(m for m in cloud.modifiers if m.type == "NODES")
    render = mod.node_group.copy()
    viewport = next(nd for nd in render.nodes if nd.bl_idname == "GeometryNodeIsViewport")
    for link in list(viewport.outputs[0].links):
        link.to_socket.default_value = False
        render.links.remove(link)
    group = mod.node_group
    mod.node_group = render
    try:
        bpy.context.view_layer.update()
        ev = cloud.evaluated_get(bpy.context.evaluated_depsgraph_get())
        me = ev.to_mesh()
        corners = np.zeros(len(me.polygons), np.int32)
        me.polygons.foreach_get("loop_total", corners)
        starts = np.zeros(len(me.polygons), np.int32)
        me.polygons.foreach_get("loop_start", starts)
        verts = np.zeros(len(me.loops), np.int32)
        me.loops.foreach_get("vertex_index", verts)
        pack = np.zeros(4 * len(me.vertices), np.float32)
        me.attributes[ext.blender.nodes.COLOUR_PACK].data.foreach_get("color", pack)
        size = pack.reshape(-1, 4)[verts[starts], 3]
        ev.to_mesh_clear()
    finally:
        mod.node_group = group
        bpy.data.node_groups.remove(render)
        bpy.context.view_layer.update()
    return corners, size


def test_renders_draw_triangles_and_quads(ext, graded_cloud):
    """A render draws each billboard as one triangle around its disc, or, where it is cut at
    the quad's inscribed octagon (the shape's size 1), as the quad (the realized material cuts
    its corners): 1-2 triangles and 3-4 vertices where the octagon had 6 and 8 (llvmpipe's cost
    follows the triangles where billboards cover a few pixels, docs/lookdev.md). Catches the
    octagon in renders and a pick that gives a dense billboard the triangle (it would cut the
    octagon's vertices off)."""
    _scene, cloud = graded_cloud
    corners, size = _render_branch_mesh(ext, cloud)
    assert len(corners) == len(TAUS)
    dense = size == 1.0
    assert dense.sum() >= 4 and (~dense).sum() >= 4, size  # (the fixture reaches both)
    np.testing.assert_array_equal(corners, np.where(dense, 4, 3))


def test_renders_draw_the_octagons_image(ext, graded_cloud, tmp_path):
    """The render's triangles and quads give the image of the viewport's octagons (the
    instanced branch, Instanced in Renders on), the densest billboards included: the realized
    material draws nothing past the octagon's diagonal edges (the quad's corners) and nothing
    outside a disc (the triangle's corners). Catches the quad's corners drawn (measured without
    the cut: a Gaussian of tau 3000 is opaque past the octagon's edges)."""
    scene, cloud = graded_cloud
    mod = next(m for m in cloud.modifiers if m.type == "NODES")
    nodes = ext.blender.nodes
    key = mod.node_group.interface.items_tree[nodes.INSTANCED_INPUT].identifier
    realized = h.render_still(scene, tmp_path / "realized.exr")
    mod[key] = True
    cloud.update_tag()
    try:
        instanced = h.render_still(scene, tmp_path / "instanced.exr")
    finally:
        mod[key] = False
        cloud.update_tag()
    assert instanced[..., 3].sum() > 50.0  # the billboards are in the picture
    np.testing.assert_allclose(h.attr(cloud, "cm_tau"), TAUS, rtol=1e-6)  # (not relit)
    diff = np.abs(realized - instanced)
    assert diff.mean() < 1e-5, diff.mean()
    assert diff.max() < 2e-3, diff.max()

"""A Volume object's grids and volume material drive the cloud (issue 9, items 1 and 3)."""

from __future__ import annotations

import importlib
import sys

import bl_helpers as h
import bpy
import numpy as np
import pytest


@pytest.fixture
def lit(fresh_scene):
    h.add_sun(rotation=h.sun_from((1, -0.5, 1)))
    h.look_at(fresh_scene.camera)
    return fresh_scene


def _grid_choice():
    return importlib.import_module(f"{h.EXT_MODULE}.blender.grid_choice")  # imported lazily


def _two_grid_vdb(path, voxel=0.2):
    """'density': a ball of radius 10 voxels (1 at the centre); 'heat': a smaller, offset ball."""
    vdb = sys.modules[h.EXT_MODULE].blender.sources.import_openvdb()
    n = 25
    ijk = np.indices((n, n, n)).reshape(3, -1).T - 12
    grids = []
    for name, centre, radius in (("density", (0, 0, 0), 10.0), ("heat", (4, 0, 2), 6.0)):
        d = np.clip(1.0 - np.linalg.norm(ijk - centre, axis=1) / radius, 0, None)
        g = vdb.FloatGrid()
        g.copyFromArray(d.reshape(n, n, n).astype(np.float32), ijk=(-12, -12, -12))
        g.name = name
        g.transform = vdb.createLinearTransform(voxelSize=voxel)
        grids.append(g)
    vdb.write(str(path), grids=grids)
    return path


def _volume_with_material(tmp_path, name="Fog", **inputs):
    ob = h.add_volume(name, _two_grid_vdb(tmp_path / f"{name}.vdb"))
    mat, pv = h.principled_volume(f"{name} Material", **inputs)
    ob.data.materials.append(mat)
    return ob, pv


def _mass(cloud) -> float:
    """Optical mass: sum over metaballs of tau0 x 2 pi sigma^2 (= peak x Gaussian volume)."""
    sigma = h.attr(cloud, "cm_radius").astype(float) / 2
    return float((h.attr(cloud, "cm_tau").astype(float) * 2 * np.pi * sigma**2).sum())


def _convert(src, **kw):
    assert bpy.ops.cloudmatrix.convert(source=src.name, **kw) == {"FINISHED"}
    return h.cloud_of(src.name)


def test_volume_grid_enum_lists_the_file_and_picks_heat(ext, lit, tmp_path):
    """Catches: the grid as a free text field (issue 9). The Convert option and the cloud's Grid
    enum list the file's float grids; 'heat' converts the heat grid."""
    src, _ = _volume_with_material(tmp_path)
    op_items = [it[0] for it in _grid_choice().operator_grid_items(
        type("Op", (), {"source": src.name})(), bpy.context)]
    assert op_items == ["AUTO", "density", "heat"]
    cloud = _convert(src, grid="heat")
    p = cloud.cloudmatrix
    assert p.density_grid == "heat" and p.grid == "heat"
    items = [it[0] for it in _grid_choice().cloud_grid_items(p, bpy.context)]
    assert items == ["density", "heat"]
    heat_centre = h.positions(cloud).mean(0)
    p.grid = "density"  # the panel's enum writes the saved grid name
    bpy.ops.cloudmatrix.relight()
    assert p.density_grid == "density"
    assert heat_centre[0] - h.positions(cloud).mean(0)[0] > 0.4  # the heat ball sits at +0.8 x


def test_auto_grid_follows_the_material_density_attribute(ext, lit, tmp_path):
    """Catches: the material's Density Attribute ignored: Auto picks the grid it names."""
    src, _ = _volume_with_material(tmp_path, **{"Density Attribute": "heat"})
    assert _convert(src).cloudmatrix.density_grid == "heat"


def test_material_density_5_gives_five_times_the_optical_mass(ext, lit, tmp_path):
    """Catches: the material's Density ignored (issue 9). Extinction = Density x grid value per
    unit (Cycles): density 5 gives 5x the optical mass of density 1, and that mass is the grid's
    integral x Density (the fill keeps the optical mass, within the threshold's losses)."""
    src, pv = _volume_with_material(tmp_path, Density=5.0)
    cloud = _convert(src)
    m5 = _mass(cloud)
    pv.inputs["Density"].default_value = 1.0
    bpy.ops.cloudmatrix.relight()
    m1 = _mass(cloud)
    assert m5 / m1 == pytest.approx(5.0, rel=0.01)
    n = 25
    ijk = np.indices((n, n, n)).reshape(3, -1).T - 12
    integral = np.clip(1.0 - np.linalg.norm(ijk, axis=1) / 10.0, 0, None).sum() * 0.2**3
    assert m1 == pytest.approx(integral, rel=0.1)


def _constant(ext, cloud, name: str) -> float:
    """A per-cloud shader constant, as the cloud's modifier gives it to the node group."""
    return ext.blender.nodes.get_constants(cloud)[name]


def test_material_colour_gives_the_albedo(ext, lit, tmp_path):
    """Catches: the albedo fixed at the cloud's 0.99 (thin grey smoke rendered opaque white)."""
    src, _ = _volume_with_material(tmp_path, Color=(0.3, 0.3, 0.3, 1.0))
    cloud = _convert(src)
    np.testing.assert_allclose(_constant(ext, cloud, "cm_albedo"), 0.3, atol=1e-6)


def test_material_anisotropy_gives_the_phase_g(ext, lit, tmp_path):
    """Catches: the material's Anisotropy ignored: it becomes the direct beam's HG g."""
    src, _ = _volume_with_material(tmp_path, Anisotropy=0.6)
    cloud = _convert(src)
    np.testing.assert_allclose(_constant(ext, cloud, "cm_g_direct"), 0.6, atol=1e-6)
    assert _constant(ext, cloud, "cm_g_diffuse") < 0.6


class _Layout:
    """Stands in for a UI layout: records the labels drawn."""

    def __init__(self):
        self.labels = []

    def label(self, text="", icon="NONE"):
        self.labels.append(text)


def test_non_plain_material_falls_back_and_the_panel_says_so(ext, lit, tmp_path):
    """Catches: a node tree that is not a plain volume shader read wrongly or silently: a texture
    on Density falls back to the cloud's own settings (albedo 0.99) and the panel's status line
    names the material and the linked input."""
    src, pv = _volume_with_material(tmp_path, Color=(0.3, 0.3, 0.3, 1.0))
    tree = src.active_material.node_tree
    noise = tree.nodes.new("ShaderNodeTexNoise")
    tree.links.new(noise.outputs["Fac"], pv.inputs["Density"])
    cloud = _convert(src)
    p = cloud.cloudmatrix
    np.testing.assert_allclose(_constant(ext, cloud, "cm_albedo"), p.albedo, atol=1e-6)
    layout = _Layout()
    ext.panels.draw.draw_optics_status(layout, p)
    assert layout.labels == [
        "Optics: cloud settings: material 'Fog Material': 'Principled Volume' input Density "
        "is linked"
    ]


def test_use_source_material_off_gives_the_cloud_settings(ext, lit, tmp_path):
    """Catches: no way to override the material: the toggle off uses the cloud's Color and
    Density, which Convert set from the material (so the toggle alone changes nothing)."""
    src, _ = _volume_with_material(tmp_path, Color=(0.3, 0.3, 0.3, 1.0))
    cloud = _convert(src)
    np.testing.assert_allclose(_constant(ext, cloud, "cm_albedo"), 0.3, atol=1e-6)
    np.testing.assert_allclose(cloud.cloudmatrix.color, 0.3, atol=1e-6)  # Convert's default
    cloud.cloudmatrix.color = (0.8, 0.8, 0.8)  # the cloud's own, unused while the material is read
    bpy.ops.cloudmatrix.relight()
    np.testing.assert_allclose(_constant(ext, cloud, "cm_albedo"), 0.3, atol=1e-6)
    tau = h.attr(cloud, "cm_tau")
    cloud.cloudmatrix.use_source_material = False
    bpy.ops.cloudmatrix.relight()
    np.testing.assert_allclose(_constant(ext, cloud, "cm_albedo"), 0.8, atol=1e-6)
    # Density defaults to the material's extinction per unit: the same optical depths
    np.testing.assert_allclose(h.attr(cloud, "cm_tau"), tau, rtol=1e-5)


def test_a_mesh_takes_density_and_color_from_its_volume_material(ext, lit):
    """Issue 11: Density and Color default to the source's material where it has one, also for
    a mesh with a Principled Volume (what Cycles renders it as): the material's extinction per
    unit, and its albedo's colour (catches a mesh cloud ignoring its material, and a colour
    reduced to grey)."""
    src = h.add_mesh_sphere(radius=1.5)
    mat, _pv = h.principled_volume("Tinted", Density=4.0, Color=(0.9, 0.6, 0.3, 1.0))
    src.data.materials.append(mat)
    cloud = _convert(src)
    opt = ext.cloudmatrix.volume_optics.from_principled(
        4.0, (0.9, 0.6, 0.3), (0.0, 0.0, 0.0), 0.0)
    p = cloud.cloudmatrix
    assert p.density == pytest.approx(opt.density, rel=1e-5)
    rgb = np.asarray(p.color)
    assert rgb[0] > rgb[1] > rgb[2]  # the colour is kept
    np.testing.assert_allclose(rgb, opt.albedo * np.asarray(opt.tint), rtol=1e-5)
    light = h.attr(cloud, "cm_light", 3).astype(float)
    lit_ = light[:, 0] > 1e-5
    np.testing.assert_allclose(light[lit_, 2] / light[lit_, 0], opt.tint[2] / opt.tint[0],
                               rtol=1e-4)


def _sky_world(scene, colour):
    world = bpy.data.worlds.new("Sky")
    bg = next(n for n in world.node_tree.nodes if n.type == "BACKGROUND")
    bg.inputs["Color"].default_value = (*colour, 1.0)
    bg.inputs["Strength"].default_value = 1.0
    scene.world = world
    scene.cloudmatrix.ambient_mode = "WORLD"


def test_thin_fog_gets_the_whole_sky_beside_the_sun(ext, lit, tmp_path):
    """Catches: the paper's capped sky (the reverse sweep of what the sun left below the sky)
    gave a thin medium no sky light wherever the sun outshone the sky, so thin smoke and fog
    rendered 20-30 % darker than Cycles (issue 9). With the shipped model a uniform world of
    radiance L reaches a thin medium whole: cm_ambient = L x tint on every metaball, sun or not."""
    sky = (0.16, 0.2, 0.28)
    _sky_world(lit, sky)
    lit.objects["Sun"].data.energy = 3.0  # E / 4 pi = 0.24 > the sky's luminance 0.2
    src, _pv = _volume_with_material(tmp_path, Density=0.05, Color=(0.5, 0.5, 0.5, 1.0))
    cloud = _convert(src)
    amb = h.attr(cloud, "cm_ambient", 3).astype(float)
    light = h.attr(cloud, "cm_light", 3).astype(float)
    assert (light @ (0.2126, 0.7152, 0.0722)).min() > 0.2  # the sun outshines the sky everywhere
    np.testing.assert_allclose(amb.mean(0), sky, rtol=0.03)
    # 0.964 L at the least: the fill's edge metaballs are 0.7 as wide with the same mass
    # (docs/sources.md, *The fill's edge*), so the sky reaching the densest is a little dimmer
    assert amb[:, 1].min() > 0.95 * sky[1]

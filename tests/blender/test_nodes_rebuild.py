"""A rebuilt billboard group (an old file's version, a node or an input a user removed or
renamed) carries every modifier's input values across: the clouds that share it keep their look
without a relight."""

from __future__ import annotations

import bl_helpers as h
import bpy
import numpy as np
import pytest


@pytest.fixture
def two_clouds(ext, fresh_scene):
    """Two clouds of the shared group with different inputs: a grey Rayleigh one, and a white
    split one that draws instanced in renders (a modifier input only the user
    sets: no cloud setting could restore it)."""
    h.add_sun(rotation=h.sun_from((1, -1, 1)))
    h.look_at(fresh_scene.camera, target=(2, 0, 0), location=(2, -14, 0))
    clouds = []
    for name, x in (("A", 0.0), ("B", 4.0)):
        src = h.add_mesh_sphere(name=name, radius=1.5, location=(x, 0, 0))
        assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
        clouds.append(h.cloud_of(src.name))
    a, b = clouds
    a.cloudmatrix.phase_model = "RAYLEIGH"
    a.cloudmatrix.color = [0.7] * len(a.cloudmatrix.color)  # a darker cloud: a lower albedo
    assert bpy.ops.cloudmatrix.relight(all_clouds=True) == {"FINISHED"}
    nodes = ext.blender.nodes
    mod = b.modifiers[nodes.MODIFIER_NAME]
    mod[mod.node_group.interface.items_tree[nodes.INSTANCED_INPUT].identifier] = True
    return a, b


def _values(ext, ob) -> dict:
    """The modifier's input values by name (vectors as lists), but the view of the billboards a
    render culled (``nodes.CULL_INPUTS``: a rebuild drops it, and the next render finds them
    again, as it drops the baked view)."""
    nodes = ext.blender.nodes
    mod = ob.modifiers[nodes.MODIFIER_NAME]
    cull = dict(nodes.CULL_INPUTS)
    out = {}
    for item in mod.node_group.interface.items_tree:
        if (item.item_type == "SOCKET" and item.in_out == "INPUT" and item.identifier in mod
                and item.name not in cull):
            value = mod[item.identifier]
            out[item.name] = value.to_list() if hasattr(value, "to_list") else value
    return out


def _assert_same(got: dict, want: dict, what) -> None:
    assert got.keys() == want.keys(), what
    for k, v in want.items():
        np.testing.assert_allclose(np.asarray(got[k], float), np.asarray(v, float), rtol=1e-6,
                                   err_msg=f"{what}: {k}")


def _identifiers(ng) -> set:
    return {item.identifier for item in ng.interface.items_tree if item.item_type == "SOCKET"}


def test_an_old_groups_rebuild_keeps_both_clouds_inputs_and_image(ext, two_clouds, tmp_path):
    """An old file's group (an older version, a node missing) is rebuilt at the next
    ``ensure_group`` (any relight, convert or file load): both clouds keep their own inputs, no
    note, and the render is the same; the inputs are checked before any write, so the lighting's
    resync does not hide a rebuild that dropped them."""
    a, b = two_clouds
    nodes = ext.blender.nodes
    scene = bpy.context.scene
    h.setup_render(scene, "BLENDER_EEVEE", samples=1, res=(48, 36))
    before = h.render_still(scene, tmp_path / "before.exr")
    values = {ob.name: _values(ext, ob) for ob in (a, b)}
    assert values[a.name]["Albedo"] < values[b.name]["Albedo"]
    assert values[a.name]["Split Phase"] == 0.0 and values[b.name]["Split Phase"] == 1.0
    assert values[b.name][nodes.INSTANCED_INPUT] is True
    ng = nodes.ensure_group()
    n_nodes, identifiers = len(ng.nodes), _identifiers(ng)
    ng[nodes.VERSION_KEY] = nodes.VERSION - 1
    ng.nodes.remove(next(n for n in ng.nodes if n.bl_idname == "GeometryNodeSetMaterial"))
    assert nodes.ensure_group() == ng
    assert ng[nodes.VERSION_KEY] == nodes.VERSION and len(ng.nodes) == n_nodes
    assert not _identifiers(ng) & identifiers  # rebuilt: every socket is a new one
    for ob in (a, b):
        _assert_same(_values(ext, ob), values[ob.name], ob.name)
    assert nodes.REBUILD_NOTES == []
    after = h.render_still(scene, tmp_path / "after.exr")
    assert before[..., 3].sum() > 20
    np.testing.assert_allclose(after, before, atol=1e-6)


def test_an_input_the_user_renamed_keeps_its_values(ext, two_clouds):
    """A user renames the Albedo input: the group is rebuilt with it named again, and each
    modifier's value comes across by the identifier the last build gave it."""
    a, b = two_clouds
    nodes = ext.blender.nodes
    values = {ob.name: _values(ext, ob) for ob in (a, b)}
    nodes.ensure_group().interface.items_tree["Albedo"].name = "my albedo"
    ng = nodes.ensure_group()
    assert "Albedo" in ng.interface.items_tree and "my albedo" not in ng.interface.items_tree
    for ob in (a, b):
        _assert_same(_values(ext, ob), values[ob.name], ob.name)
    assert nodes.REBUILD_NOTES == []


def test_an_input_renamed_by_a_new_version_gets_its_default_and_a_note(ext, two_clouds,
                                                                       capsys):
    """A file from before the build recorded its identifiers, whose version named an input
    otherwise (here "Peak g" as "Forward Peak g", a Float still): not a crash; the new input
    starts at its socket default on every modifier, with a printed note naming both, and the
    other inputs keep their values. The next relight gives the clouds their own constants (the
    lighting's resync: the cloud's settings know what the group cannot)."""
    a, b = two_clouds
    nodes, lighting = ext.blender.nodes, ext.blender.lighting
    ng = nodes.ensure_group()
    values = {ob.name: _values(ext, ob) for ob in (a, b)}
    item = ng.interface.items_tree["Peak g"]
    item.name = "Forward Peak g"
    for ob in (a, b):
        ob.modifiers[nodes.MODIFIER_NAME][item.identifier] = 0.123
    ng[nodes.VERSION_KEY] = nodes.VERSION - 1
    del ng[nodes.INPUTS_KEY]
    capsys.readouterr()
    nodes.ensure_group()
    default = dict((label, d) for _n, label, d in nodes.CLOUD_CONSTANTS)["Peak g"]
    for ob in (a, b):
        got = _values(ext, ob)
        assert got.pop("Peak g") == pytest.approx(default)  # not the 0.123 it had
        _assert_same(got, {k: v for k, v in values[ob.name].items() if k != "Peak g"}, ob.name)
    notes = " ".join(nodes.REBUILD_NOTES)
    assert "'Peak g'" in notes and "'Forward Peak g'" in notes, notes
    assert "billboard group rebuilt" in capsys.readouterr().out
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}  # the active cloud only
    for ob in (a, b):
        want = {k: float(v) for k, v in lighting.cloud_constants(ob.cloudmatrix).items()}
        assert nodes.get_constants(ob) == pytest.approx(want), ob.name


def test_an_old_file_reopens_with_both_clouds_inputs_and_image(ext, two_clouds, tmp_path):
    """The same old group saved in a file and opened (``load_post`` upgrades it): both clouds
    read as they did, the input no cloud setting holds (B's Instanced in Renders) included, and
    the render is the same."""
    a, b = two_clouds
    nodes = ext.blender.nodes
    scene = bpy.context.scene
    h.setup_render(scene, "BLENDER_EEVEE", samples=1, res=(48, 36))
    before = h.render_still(scene, tmp_path / "before.exr")
    values = {ob.name: _values(ext, ob) for ob in (a, b)}
    ng = nodes.ensure_group()
    ng[nodes.VERSION_KEY] = nodes.VERSION - 1
    ng.nodes.remove(next(n for n in ng.nodes if n.bl_idname == "GeometryNodeSetMaterial"))
    blend = tmp_path / "old.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    ng = nodes.ensure_group()
    assert ng[nodes.VERSION_KEY] == nodes.VERSION
    for name, want in values.items():
        _assert_same(_values(ext, bpy.data.objects[name]), want, name)
    after = h.render_still(bpy.context.scene, tmp_path / "after.exr")
    np.testing.assert_allclose(after, before, atol=1e-6)

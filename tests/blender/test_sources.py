"""Each source kind converts through ``cloudmatrix.convert``; bad input gets a clear report."""

from __future__ import annotations

import hashlib

import bl_helpers as h
import bpy
import numpy as np
import pytest


def _fingerprint(ob) -> str:
    """Hash of what the source shows: transform, data, modifiers (to prove it is not changed)."""
    d = hashlib.sha1()
    d.update(np.array(ob.matrix_world).tobytes())
    if ob.type == "MESH":
        co = np.zeros(len(ob.data.vertices) * 3, np.float32)
        ob.data.vertices.foreach_get("co", co)
        d.update(co.tobytes())
    elif ob.type == "META":
        for el in ob.data.elements:
            d.update(np.array([*el.co, el.radius]).tobytes())
    elif ob.type == "VOLUME":
        d.update(ob.data.filepath.encode())
    d.update(repr([m.name for m in ob.modifiers]).encode())
    return d.hexdigest()


def _check_cloud(ext, cloud, source, min_points=10):
    props = cloud.cloudmatrix
    assert props.is_cloud and props.source == source
    n = len(cloud.data.vertices)
    assert n >= min_points
    for name in ext.blender.nodes.POINT_FLOATS:
        assert len(h.attr(cloud, name)) == n
    radius = h.attr(cloud, "cm_radius")
    assert (radius > 0).all()
    assert (h.attr(cloud, "cm_tau") > 0).all()
    light = h.attr(cloud, "cm_light", 3)
    assert np.isfinite(light).all() and light.max() > 0
    mod = cloud.modifiers[ext.blender.nodes.MODIFIER_NAME]
    assert mod.node_group.name == ext.blender.nodes.GROUP_NAME
    assert cloud.data.materials[0].name == ext.blender.nodes.MATERIAL_NAME
    return n


@pytest.fixture
def lit(fresh_scene):
    h.add_sun(rotation=h.sun_from((1, -0.5, 1)))
    h.look_at(fresh_scene.camera)
    return fresh_scene


def _alive(ext, src):
    dg = bpy.context.evaluated_depsgraph_get()
    psys = src.evaluated_get(dg).particle_systems[0]
    _loc, _size, alive = ext.blender.readers.particles.read_particles(psys)
    return int((alive == ext.blender.readers.particles.ALIVE).sum())


def test_particles_convert_and_follow_frames(ext, lit):
    src = h.add_particles(count=300, velocity=0.5)
    lit.frame_set(1)
    before = _fingerprint(src)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    n = _check_cloud(ext, cloud, src)
    cap = cloud.cloudmatrix.resolved_cap  # 64x48 px cannot show all 300 particles of 0.25
    assert 10 <= cap < 300 and n == cap
    assert cloud.cloudmatrix.source_kind == "PARTICLES"
    assert _fingerprint(src) == before
    # fewer, larger metaballs: together they keep the particles' volume (each its own share)
    radii = h.attr(cloud, "cm_radius").astype(np.float64)
    assert np.sum(radii**3) == pytest.approx(300 * 0.25**3, rel=1e-5)
    assert radii.min() > 0.25
    p1 = h.positions(cloud).copy()
    lit.frame_set(2)
    lit.frame_set(3)  # the frame handler follows the simulation
    p3 = h.positions(cloud)
    assert len(p3) == len(p1)
    assert np.abs(p3 - p1).max() > 1e-3


def test_particle_budget_keeps_stable_subset(ext, lit):
    """Above the cap the same particles stay from frame to frame (a fixed rank, not the
    emission order; the edge kept first, ``budget.particle_subset``), so a moving cloud does not
    flicker, and the kept ones keep the volume of all the alive ones (each its own share)."""
    src = h.add_particles(count=400, velocity=0.5)
    lit.frame_set(1)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    props = cloud.cloudmatrix
    props.budget_mode = "FIXED"
    props.budget = 100
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    assert props.resolved_cap == 100 and len(cloud.data.vertices) == 100
    radii = h.attr(cloud, "cm_radius").astype(np.float64)
    assert np.sum(radii**3) == pytest.approx(400 * 0.25**3, rel=1e-5)
    assert 0.5 * 0.25 < radii.min() and radii.max() < 2 * 0.25 * 4 ** (1 / 3)
    p1 = h.positions(cloud).astype(np.float64)
    lit.frame_set(2)
    p2 = h.positions(cloud).astype(np.float64)
    step = np.linalg.norm(p2 - p1, axis=1)  # the same particles, each moved a little
    assert 0 < step.max() < 0.1


def _emitter_made_with_operators(scene, count=200, frame_end=20, size=0.6):
    """A cube emitter made as a user does (Add > Cube, Add Particle System) whose particles are
    born from frame 1 to ``frame_end`` and live on."""
    bpy.ops.mesh.primitive_cube_add(size=2.0)
    src = bpy.context.active_object
    bpy.ops.object.particle_system_add()
    st = src.particle_systems[0].settings
    st.count, st.frame_start, st.frame_end, st.lifetime = count, 1, frame_end, 500
    st.particle_size = size
    st.normal_factor = 0.2
    st.effector_weights.gravity = 0.0
    scene.frame_start, scene.frame_end = 1, 40
    scene.frame_set(1)
    return src


def test_particle_budget_follows_the_alive_particles(ext, lit):
    """Issue 9: converting an emitter on its first frame froze a stride measured from the one or
    two particles alive then, and the animation rendered as one blob. Now each frame gets one
    metaball per alive particle up to the cap, and the cap does not depend on the convert frame."""
    src = _emitter_made_with_operators(lit)
    assert _alive(ext, src) < 50
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    assert cloud.cloudmatrix.resolved_cap == 200  # 0.6 m particles: all visible at 64 x 48
    counts = []
    for f in (1, 8, 15):
        lit.frame_set(f)
        counts.append(len(cloud.data.vertices))
        assert counts[-1] == _alive(ext, src), f
    assert counts[0] < counts[1] < counts[2]
    cloud.cloudmatrix.budget_mode = "FIXED"
    cloud.cloudmatrix.budget = 60
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    assert len(cloud.data.vertices) == 60  # 150-odd alive at frame 15: capped
    at_15 = h.positions(cloud).copy()
    # the same cloud converted on frame 15 instead has the same cap and the same points
    bpy.data.objects.remove(cloud)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    again = h.cloud_of(src.name)
    again.cloudmatrix.budget_mode = "FIXED"
    again.cloudmatrix.budget = 60
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    np.testing.assert_array_equal(h.positions(again), at_15)
    # a particle setting the cap depends on measures again (no stale cap)
    again.cloudmatrix.budget_mode = "AUTO"
    src.particle_systems[0].settings.particle_size = 0.1  # now smaller than 4 px: merged
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    assert again.cloudmatrix.resolved_cap < 200


def test_volume_convert(ext, lit, tmp_path):
    vdb = h.write_vdb(tmp_path / "ball.vdb")
    src = h.add_volume("Smoke", vdb)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    n = _check_cloud(ext, cloud, src)
    pts = h.positions(cloud)
    tau = h.attr(cloud, "cm_tau")
    r = np.linalg.norm(pts, axis=1)
    # the ball has radius 10 voxels of 0.2 = 2 units around the origin; its trilinear field
    # reaches one voxel further. Metaballs sit at their blocks' centres (docs/sources.md, *The
    # fill's edge*): a corner block's may lie out there, with a sliver of the mass
    mass = tau * h.attr(cloud, "cm_radius") ** 2  # column depth x area
    assert mass[r > 2.2].sum() < 0.02 * mass.sum()
    assert abs(pts.mean(0)).max() < 0.2
    # denser in the middle: the central metaballs block more light (higher optical depth)
    assert tau[r < 0.8].mean() > tau[r > 1.4].mean()
    assert n > 20


def test_volume_sequence_follows_frames(ext, lit, tmp_path):
    for f, dx in ((1, -4), (2, 0), (3, 4)):
        h.write_vdb(tmp_path / f"smoke_{f:04d}.vdb", offset=(dx, 0, 0), radius_vox=8)
    src = h.add_volume("SmokeSeq", tmp_path / "smoke_0001.vdb", sequence=True, frames=3)
    lit.frame_set(1)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    xs = []
    for f in (1, 2, 3):
        lit.frame_set(f)
        xs.append(h.positions(cloud)[:, 0].mean())
    # the density ball moves +4 voxels (0.8 units) per frame
    assert xs[0] < xs[1] < xs[2]
    np.testing.assert_allclose(np.diff(xs), 0.8, atol=0.15)


def test_metaball_convert(ext, lit):
    src = h.add_metaball()
    before = _fingerprint(src)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    _check_cloud(ext, cloud, src)
    x, r = h.positions(cloud)[:, 0], h.attr(cloud, "cm_radius")
    # spans all three elements: the metaballs, kept inside the surface (a hard surface with
    # Density, ``fill.fill_metaball_surface``), reach it by their radius
    assert (x - r).min() < -1.0 and (x + r).max() > 1.8
    assert _fingerprint(src) == before
    cloud.cloudmatrix.metaball_mode = "ELEMENTS"
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    assert len(cloud.data.vertices) == 3


def test_mesh_convert_fills_inside(ext, lit):
    src = h.add_mesh_sphere(radius=2.0, location=(1, 0, 0))
    before = _fingerprint(src)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    _check_cloud(ext, cloud, src, min_points=50)
    pts = h.positions(cloud)
    d = np.linalg.norm(pts - (1, 0, 0), axis=1)
    assert d.max() < 2.0  # inside the sphere only
    # and filled, not just the shell: the middle holds metaballs (on a two-level fill the large
    # inner blocks sit up to a block's half diagonal from the centre, 0.94 at this coarse
    # spacing, and are kept inside the surface by fill.fit_to_surface; a shell would be 1.4 out)
    radii = h.attr(cloud, "cm_radius").astype(float)
    assert d.min() < 1.2
    big = radii > 1.5 * radii.min()  # the large ones inside, the small ones at the surface
    assert big.any() and np.median(d[big]) < np.median(d[~big])
    assert _fingerprint(src) == before


def test_mesh_fill_stays_inside_whichever_way_the_faces_point(ext, lit):
    """The mesh fill keeps its metaballs inside the surface (fill.fit_to_surface) by moving them
    away from their nearest surface point; a first version took the side from the face normal,
    so a sphere with flipped normals (Mesh.flip_normals) had its outer metaballs pushed out of it.
    Both ways, every metaball is inside the sphere and the fill is the same."""
    bpy.ops.mesh.primitive_uv_sphere_add(radius=2.0, segments=24, ring_count=12)
    src = bpy.context.active_object
    out = []
    for flip in (False, True):
        if flip:
            src.data.flip_normals()
            src.data.update()
            bpy.context.view_layer.update()
            assert src.data.polygons[0].normal.dot(src.data.polygons[0].center) < 0  # inward
        if not flip:
            assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
        cloud = h.cloud_of(src.name)
        cloud.cloudmatrix.budget_mode = "FIXED"
        cloud.cloudmatrix.budget = 1000
        assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
        out.append(h.positions(cloud).astype(float))
    for pts in out:
        assert np.linalg.norm(pts, axis=1).max() < 2.0
    assert np.allclose(out[0], out[1], atol=1e-5)


def test_mesh_budget_fixed_override(ext, lit):
    src = h.add_mesh_sphere(radius=2.0)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    _check_fixed_budget(cloud, (200, 1500), 0.5, 1.6)


def _check_fixed_budget(cloud, budgets, low, high):
    """With a fixed budget, each relight gives between low and high times that many metaballs."""
    cloud.cloudmatrix.budget_mode = "FIXED"
    for budget in budgets:
        cloud.cloudmatrix.budget = budget
        assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
        n = len(cloud.data.vertices)
        assert low * budget < n < high * budget, (budget, n)


def test_auto_budget_follows_projected_size(ext, lit):
    """A cloud far from the camera (few pixels) gets fewer metaballs than one close by."""
    src = h.add_mesh_sphere(radius=2.0)
    lit.render.resolution_x, lit.render.resolution_y = 320, 240
    h.look_at(lit.camera, location=(0, -10, 0))
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    near = len(cloud.data.vertices)
    h.look_at(lit.camera, location=(0, -60, 0))
    # a camera move alone changes nothing (no resample, no first pass) ...
    assert ext.blender.lighting.update_cloud(cloud, lit).outcome == "skipped"
    assert len(cloud.data.vertices) == near
    # ... until the user refits
    assert bpy.ops.cloudmatrix.relight(refit=True) == {"FINISHED"}
    far = len(cloud.data.vertices)
    assert far < near / 4, (near, far)


# ----------------------------------------------------------------------------- bad input


def test_empty_particle_system_reports(ext, lit):
    src = h.add_particles(count=0)
    with pytest.raises(RuntimeError, match=r"Emitter.*no particles"):
        bpy.ops.cloudmatrix.convert(source=src.name)
    assert "Emitter Cloud" not in bpy.data.objects


def test_convert_before_particles_are_born_gives_a_cloud_that_fills_in(ext, lit):
    """Converting on a frame with no particle alive used to fail ("no alive particles"); now it
    makes an empty cloud that fills in as the particles are born."""
    src = h.add_particles(count=50, frame_start=5)
    lit.frame_set(1)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    assert len(cloud.data.vertices) == 0
    lit.frame_set(6)
    assert len(cloud.data.vertices) > 0


def test_volume_without_density_grid_reports(ext, lit, tmp_path):
    vdb = h.write_vdb(tmp_path / "temp.vdb", grid_name="temperature")
    src = h.add_volume("Hot", vdb)
    with pytest.raises(RuntimeError, match=r"Volume 'Hot' has no 'density' grid.*temperature"):
        bpy.ops.cloudmatrix.convert(source=src.name)
    assert "Hot Cloud" not in bpy.data.objects


def test_volume_without_file_reports(ext, lit):
    vol = bpy.data.volumes.new("Empty")
    ob = bpy.data.objects.new("EmptyVol", vol)
    lit.collection.objects.link(ob)
    with pytest.raises(RuntimeError, match=r"EmptyVol.*no OpenVDB file"):
        bpy.ops.cloudmatrix.convert(source=ob.name)


def test_deleted_source_reports_and_frames_go_on(ext, lit):
    src = h.add_mesh_sphere()
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    n = len(cloud.data.vertices)
    bpy.data.objects.remove(src)
    with pytest.raises(RuntimeError, match=r"Cloud 'Ball Cloud': its source object was deleted"):
        bpy.ops.cloudmatrix.relight()
    lit.frame_set(2)  # the handler reports, does not raise, keeps the last points
    assert len(cloud.data.vertices) == n
    assert "source object was deleted" in ext.blender.lighting.STATS["Ball Cloud"]["status"]


def test_zero_size_cloud_reports(ext, lit):
    src = h.add_particles(count=50)
    lit.frame_set(1)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    cloud.cloudmatrix.radius_scale = 0.0
    with pytest.raises(RuntimeError, match=r"Cloud 'Emitter Cloud'.*zero-size cloud"):
        bpy.ops.cloudmatrix.relight()


def test_flat_mesh_reports(ext, lit):
    me = bpy.data.meshes.new("Plane")
    me.from_pydata([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], [], [(0, 1, 2, 3)])
    ob = bpy.data.objects.new("Plane", me)
    lit.collection.objects.link(ob)
    with pytest.raises(RuntimeError, match=r"Mesh 'Plane' encloses no volume"):
        bpy.ops.cloudmatrix.convert(source="Plane")


def test_unsupported_object_reports(ext, lit):
    with pytest.raises(RuntimeError, match=r"'Camera' \(CAMERA\) cannot become a cloud"):
        bpy.ops.cloudmatrix.convert(source="Camera")
    with pytest.raises(RuntimeError, match=r"source object 'Nope' not found"):
        bpy.ops.cloudmatrix.convert(source="Nope")


# ----------------------------------------------------------------------------- budget and fill


def _animated_metaball(scene):
    """The test metaball whose first element grows from radius 2 (frame 1) to 3 (frame 3)."""
    src = h.add_metaball()
    el = src.data.elements[0]
    for f, r in ((1, 2.0), (3, 3.0)):
        el.radius = r
        el.keyframe_insert("radius", frame=f)
    scene.frame_start, scene.frame_end = 1, 3
    scene.frame_set(1)
    return src


def _state(ext, cloud):
    arrays = ext.blender.lighting.read_cloud(cloud)
    return len(cloud.data.vertices), arrays


def test_budget_same_whatever_frame_a_process_starts_on(ext, lit, tmp_path):
    """A saved file renders frame 3 the same opened directly at 3 or reached through 1 and 2, even
    after an override of a budget input (the render resolution) that re-resolves the budget."""
    src = _animated_metaball(lit)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    cloud.cloudmatrix.budget_mode = "FIXED"
    cloud.cloudmatrix.budget = 300
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    blend = tmp_path / "grow.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    name = cloud.name
    runs = []
    for path in ((3,), (1, 2, 3)):
        bpy.ops.wm.open_mainfile(filepath=str(blend))
        scene = bpy.context.scene
        scene.render.resolution_x = 80  # e.g. a farm's --size override
        for f in path:
            scene.frame_set(f)
        runs.append(_state(ext, bpy.data.objects[name]))
    (n_direct, direct), (n_stepped, stepped) = runs
    assert n_direct == n_stepped
    for name, a in direct.items():
        np.testing.assert_array_equal(a, stepped[name], err_msg=name)


def test_volume_fixed_budget_holds(ext, lit, tmp_path):
    """The count follows a fixed budget also when the spacing is not a whole number of voxels,
    and a frame whose volume grew does not exceed it."""
    h.write_vdb(tmp_path / "v_0001.vdb", radius_vox=10)
    h.write_vdb(tmp_path / "v_0002.vdb", radius_vox=15)  # 3.4x the volume
    src = h.add_volume("Puff", tmp_path / "v_0001.vdb", sequence=True, frames=2)
    lit.frame_set(1)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    props = cloud.cloudmatrix
    props.budget_mode = "FIXED"
    for budget in (2500, 800, 150):  # spacing 1.16, 1.7, 3 voxels
        props.budget = budget
        assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
        n = len(cloud.data.vertices)
        assert 0.85 * budget <= n <= 1.15 * budget, (budget, n)
    lit.frame_set(2)
    n = len(cloud.data.vertices)
    assert 0.8 * 150 <= n <= 1.1 * 150, n


def _metaball_object(scene, name, centres, radius):
    mb = bpy.data.metaballs.new(name)
    for c in centres:
        el = mb.elements.new()
        el.co, el.radius = tuple(c), radius
    ob = bpy.data.objects.new(name, mb)
    scene.collection.objects.link(ob)
    return ob


def test_metaball_object_with_thousands_of_elements_converts(ext, lit):
    """More than FILL_MAX_ELEMENTS: convert defaults to one metaball per element; FILL still works
    on request. (Its speed is measured in benchmarks/bench_fill.py, not asserted here.)"""
    rng = np.random.default_rng(1)
    src = _metaball_object(lit, "Many", rng.normal(size=(3000, 3)) * (3.0, 2.0, 1.0), 0.6)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    assert cloud.cloudmatrix.metaball_mode == "ELEMENTS" and len(cloud.data.vertices) == 3000
    bpy.data.objects.remove(cloud)
    assert bpy.ops.cloudmatrix.convert(source=src.name, metaball_mode="FILL") == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    cloud.cloudmatrix.budget_mode = "FIXED"
    cloud.cloudmatrix.budget = 5000
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    assert cloud.cloudmatrix.metaball_mode == "FILL" and len(cloud.data.vertices) > 1000


def test_metaball_fill_lattice_is_anchored_to_the_object(ext, lit):
    """An element changing at one end does not shift the lattice elsewhere (no swimming), the
    lattice moves with the object, and no lone lattice point is left as a speck."""
    src = h.add_metaball()
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    # the field's own lattice: a cloud saved before Density (a cloud with Density is a hard
    # surface, its skin and inside on rungs that a growing element may cross, and its metaballs
    # kept inside the surface: tests/core/test_detail_invariance.py)
    cloud.cloudmatrix.optics_version = 0
    cloud.cloudmatrix.budget_mode = "FIXED"
    cloud.cloudmatrix.budget = 400
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    sp = cloud.cloudmatrix.resolved_spacing
    before = h.positions(cloud).astype(np.float64)
    far = np.array([-1.2, 0.5, 0.3])  # the third element grows: the element bounds change
    src.data.elements[2].radius = 1.5
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    after = h.positions(cloud).astype(np.float64)

    def away(p):
        q = p[np.linalg.norm(p - far, axis=1) > 1.5 + 2 * sp]
        return q[np.lexsort(q.T)]

    np.testing.assert_allclose(away(after), away(before), atol=1e-5)
    src.location = (0.37, 0.0, 0.0)
    bpy.context.view_layer.update()
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    moved = h.positions(cloud).astype(np.float64) - (0.37, 0.0, 0.0)
    np.testing.assert_allclose(moved[np.lexsort(moved.T)], after[np.lexsort(after.T)], atol=1e-5)
    d = np.linalg.norm(after[:, None] - after[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    assert d.min(1).max() < 1.8 * sp  # every point has a lattice neighbour


def _points(cloud):
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    pts = h.positions(cloud).astype(np.float64)
    return pts[np.lexsort(pts.T[::-1])]


def test_mesh_fill_keeps_its_lattice_where_the_mesh_does_not_change(ext, lit):
    """The fill lattice is anchored at the object's origin, not at its bounds: stretching one
    side of the mesh leaves the points of the other side where they were (no swimming)."""
    src = h.add_mesh_sphere(radius=2.0)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    before = _points(cloud)
    co = np.zeros(len(src.data.vertices) * 3, np.float32)
    src.data.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    co[co[:, 0] < -0.5, 0] -= 0.77  # pull the -x side out
    src.data.vertices.foreach_set("co", co.ravel())
    src.data.update()
    after = _points(cloud)
    assert len(after) > len(before)
    keep_b, keep_a = before[before[:, 0] > 0.5], after[after[:, 0] > 0.5]
    assert len(keep_b) > 20 and len(keep_a) == len(keep_b)
    assert np.abs(keep_a - keep_b).max() < 1e-5


def test_mesh_fill_lattice_moves_and_turns_with_the_object(ext, lit):
    src = h.add_mesh_sphere(radius=2.0)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    before = _points(cloud)
    src.location = (0.37, -0.21, 0.5)
    src.rotation_euler = (0.0, 0.0, np.radians(30.0))
    bpy.context.view_layer.update()
    after = _points(cloud)
    c, s = np.cos(np.radians(30.0)), np.sin(np.radians(30.0))
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    moved = before @ rot.T + (0.37, -0.21, 0.5)
    moved = moved[np.lexsort(moved.T[::-1])]
    assert len(after) == len(before)
    assert np.abs(after - moved).max() < 1e-4


def test_metaball_fill_budget_counts_overlapping_elements_once(ext, lit):
    """40 heavily overlapping elements: the filled volume is measured on the field, not summed
    per element, so a fixed budget gives about that many metaballs (not a fortieth)."""
    rng = np.random.default_rng(3)
    src = _metaball_object(lit, "Clump", rng.uniform(-0.4, 0.4, size=(40, 3)), 1.0)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    cloud.cloudmatrix.metaball_mode = "FILL"
    _check_fixed_budget(cloud, (300, 1200), 0.7, 1.4)


def _polygonised_bounds(ob):
    """World bounds of the mesh Blender polygonises for a metaball object (render resolution)."""
    dg = bpy.context.evaluated_depsgraph_get()
    ev = ob.evaluated_get(dg)
    me = ev.to_mesh()
    co = np.zeros(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", co)
    ev.to_mesh_clear()
    w = co.reshape(-1, 3) @ np.array(ev.matrix_world)[:3, :3].T + np.array(ev.matrix_world)[:3, 3]
    return w.min(0), w.max(0)


@pytest.mark.parametrize("kind", ["BALL", "ELLIPSOID", "CAPSULE", "PLANE", "CUBE"])
def test_metaball_fill_matches_the_surface_blender_draws(ext, lit, kind):
    """Issue 9: element type and size_x/y/z were ignored (every element a ball): a flat ellipsoid
    base came out rounded and too low. The fill's silhouette (each metaball's centre +- its
    visible reach) now matches the bounds of the mesh Blender polygonises, for every element
    type, rotated and scaled with its object, within a spacing (the skin's, where coarser)."""
    bpy.ops.object.metaball_add(type=kind, radius=1.0, location=(0.5, 0.0, 1.0))
    ob = bpy.context.active_object
    ob.data.resolution = ob.data.render_resolution = 0.04
    el = ob.data.elements[0]
    el.radius = 2.0
    el.size_x, el.size_y, el.size_z = 1.5, 1.0, 0.3  # a flat ellipsoid base for ELLIPSOID
    el.rotation = (np.cos(0.3), 0.0, 0.0, np.sin(0.3))  # turned 34 degrees about z
    ob.scale = (1.0, 1.2, 1.0)
    bpy.context.view_layer.update()
    lo, hi = _polygonised_bounds(ob)
    assert bpy.ops.cloudmatrix.convert(source=ob.name) == {"FINISHED"}
    cloud = h.cloud_of(ob.name)
    cloud.cloudmatrix.budget_mode = "FIXED"
    cloud.cloudmatrix.budget = 4000
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    lo_fill, hi_fill, tol = _silhouette_bounds(ext, cloud)
    np.testing.assert_array_less(lo - 0.04, lo_fill)
    np.testing.assert_array_less(hi_fill, hi + 0.04)
    np.testing.assert_allclose(lo_fill, lo, atol=tol)
    np.testing.assert_allclose(hi_fill, hi, atol=tol)


def _silhouette_bounds(ext, cloud):
    """(lowest, highest, tolerance) of a metaball cloud's silhouette: a hard surface's metaballs
    lie inside it (``fill.fill_metaball_surface``) and their visible reach (where twice their
    column depth falls to alpha 0.05) ends on it, within 1.2 x its finest lattice side (the
    budget's spacing or the skin's, at 64 x 48 the camera's, the coarser, x the y scale)."""
    pts = h.positions(cloud).astype(np.float64)
    reach = ext.cloudmatrix.fill.visible_reach(h.attr(cloud, "cm_radius") / 2.0,
                                               h.attr(cloud, "cm_tau"))[:, None]
    props = cloud.cloudmatrix
    side = max(props.resolved_spacing, ext.cloudmatrix.budget.skin_side(props.resolved_pixel_size))
    return (pts - reach).min(0), (pts + reach).max(0), 1.2 * side + 0.04


def _instancing_emitter(scene):
    """An emitter made with Blender's operators whose particles render as 0.5 m spheres (Render
    As Object); the instanced sphere itself sits out of view."""
    bpy.ops.mesh.primitive_uv_sphere_add(radius=1.0, location=(0.0, 0.0, -40.0))
    ball = bpy.context.active_object
    src = _emitter_made_with_operators(scene, count=60, frame_end=5, size=0.5)
    st = src.particle_systems[0].settings
    st.render_type, st.instance_object = "OBJECT", ball
    scene.frame_set(1)
    scene.frame_set(6)
    return src


def _instances_of(src) -> int:
    dg = bpy.context.evaluated_depsgraph_get()
    return sum(1 for i in dg.object_instances
               if i.is_instance and i.parent is not None and i.parent.original == src)


def _source_alpha(scene, tmp_path, name) -> float:
    """Peak alpha of an EEVEE render of the source alone (clouds disabled in renders)."""
    return float(h.render_still(scene, tmp_path / f"{name}.exr")[..., 3].max())


def test_hide_source_hides_instanced_particles_and_is_reversible(ext, lit, tmp_path):
    """Issue 9: Hide Source left object-instanced particles visible in EEVEE (spheres over the
    cloud). Now nothing of the source renders in EEVEE, its instances are gone from the
    evaluated scene, the cloud still follows its particles, and Hide Source off restores all."""
    src = _instancing_emitter(lit)
    assert _instances_of(src) > 0
    h.setup_render(lit, engine="BLENDER_EEVEE", samples=1, res=(32, 24))
    shown = _source_alpha(lit, tmp_path, "shown")
    assert shown > 0.5  # the test can fail: the spheres do render
    assert bpy.ops.cloudmatrix.convert(source=src.name, hide_source=True) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    assert _instances_of(src) == 0 and not src.visible_camera and src.hide_get()
    cloud.hide_render = True
    assert _source_alpha(lit, tmp_path, "hidden") < 0.01
    cloud.cloudmatrix.budget_mode = "FIXED"
    cloud.cloudmatrix.budget = 1000  # one metaball per alive particle
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    n6 = len(cloud.data.vertices)
    lit.frame_set(3)
    assert 0 < len(cloud.data.vertices) < n6  # still evaluated: the cloud follows the births
    cloud.cloudmatrix.hide_source = False
    assert _instances_of(src) > 0 and src.visible_camera and not src.hide_get()
    assert src.particle_systems[0].settings.render_type == "OBJECT"
    assert _source_alpha(lit, tmp_path, "restored") == pytest.approx(shown, abs=0.05)


def test_undo_of_a_hiding_convert_shows_the_source_again(ext, lit):
    bpy.ops.ed.undo_push(message="start")  # background mode starts without an undo stack
    src = _instancing_emitter(lit)
    bpy.ops.ed.undo_push(message="emitter")
    res = bpy.ops.cloudmatrix.convert("EXEC_DEFAULT", True, source=src.name, hide_source=True)
    assert res == {"FINISHED"}
    name = src.name
    bpy.ops.ed.undo()
    src = bpy.data.objects[name]
    assert "Cube Cloud" not in bpy.data.objects
    assert src.visible_camera and not src.hide_get()
    assert src.particle_systems[0].settings.render_type == "OBJECT"


# ----------------------------------------------------------------------------- clear answers


def test_hair_particle_system_is_refused_by_name(ext, lit):
    """Issue 9: a hair system got "no alive particles"; now it is named as unsupported."""
    bpy.ops.mesh.primitive_cube_add(size=2.0)
    src = bpy.context.active_object
    bpy.ops.object.particle_system_add()
    src.particle_systems[0].settings.type = "HAIR"
    with pytest.raises(RuntimeError, match=r"'ParticleSystem' on 'Cube'.*hair particle systems "
                       r"are not supported"):
        bpy.ops.cloudmatrix.convert(source=src.name)
    assert "Cube Cloud" not in bpy.data.objects


def test_second_convert_selects_the_existing_cloud_unless_asked(ext, lit):
    """Issue 9: converting the same source twice silently made a second, overlapping cloud."""
    src = h.add_mesh_sphere()
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    bpy.context.view_layer.objects.active = src
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    clouds = ext.blender.lighting.clouds(lit)
    assert clouds == [cloud] and bpy.context.view_layer.objects.active == cloud
    assert bpy.ops.cloudmatrix.convert(source=src.name, if_exists="NEW") == {"FINISHED"}
    assert len(ext.blender.lighting.clouds(lit)) == 2


def test_no_light_warns_on_convert_and_on_render(ext, fresh_scene, capfd, tmp_path):
    """Issue 9: a scene with no usable light said so only in the panel."""
    h.look_at(fresh_scene.camera)
    src = h.add_mesh_sphere()
    capfd.readouterr()
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    out = capfd.readouterr().out
    assert "Warning: Cloud 'Ball Cloud': no Sun or Point light" in out  # the Info report
    assert "CloudMatrix WARNING: Cloud 'Ball Cloud': no Sun or Point light" in out  # console
    h.setup_render(fresh_scene, engine="BLENDER_WORKBENCH", res=(8, 6))
    h.render_still(fresh_scene, tmp_path / "dark.exr")
    assert "CloudMatrix WARNING: no Sun or Point light" in capfd.readouterr().out
    h.add_sun()
    h.render_still(fresh_scene, tmp_path / "lit.exr")
    assert "no Sun or Point light" not in capfd.readouterr().out


def test_background_render_of_an_unbaked_simulation_warns(ext, lit, capfd, tmp_path):
    """Issue 9: a -b render of an unbaked particle simulation showed the particles unsimulated
    and nothing warned. (The bpy module runs in background mode, as ``blender -b`` does.)"""
    assert bpy.app.background
    src = _emitter_made_with_operators(lit, count=30, frame_end=3)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    h.setup_render(lit, engine="BLENDER_WORKBENCH", res=(8, 6))
    capfd.readouterr()
    h.render_still(lit, tmp_path / "unbaked.exr")
    out = capfd.readouterr().out
    assert "particle system 'ParticleSystem' on 'Cube' is not baked" in out
    cache = src.particle_systems[0].point_cache
    lit.frame_end = 5
    with bpy.context.temp_override(point_cache=cache):
        assert bpy.ops.ptcache.bake(bake=True) == {"FINISHED"}
    assert cache.is_baked
    h.render_still(lit, tmp_path / "baked.exr")
    assert "is not baked" not in capfd.readouterr().out


def test_growing_volume_fills_in_whatever_frame_it_was_converted_on(ext, lit, tmp_path):
    """A volume that grows: converted on its tiny first frame, a later frame gets as many
    metaballs as it would have if converted there (the step is decided per frame, not frozen
    from the convert frame's volume), and never more than the cap."""
    for f, r in ((1, 2), (2, 6), (3, 12)):
        h.write_vdb(tmp_path / f"g_{f:04d}.vdb", radius_vox=r)
    src = h.add_volume("Grow", tmp_path / "g_0001.vdb", sequence=True, frames=3)
    runs = []
    for convert_on in (1, 3):
        lit.frame_set(convert_on)
        assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
        cloud = h.cloud_of(src.name)
        cloud.cloudmatrix.max_metaballs = 300  # Auto: 4 px metaballs, at most 300
        # the same medium whichever frame: Convert's default Density follows the convert
        # frame's volume (budget.default_density), and the fill's edge its optical depth
        cloud.cloudmatrix.density = 2.0
        counts = []
        for f in (1, 2, 3):
            lit.frame_set(f)
            counts.append(len(cloud.data.vertices))
        runs.append((counts, h.positions(cloud).copy()))
        bpy.data.objects.remove(cloud)
    (counts, at_3), (counts_b, at_3b) = runs
    assert counts == counts_b and counts[0] < counts[1] < counts[2] <= 300 * 1.1, counts
    np.testing.assert_array_equal(at_3, at_3b)


def test_metaball_family_is_filled_as_blender_joins_it(ext, lit):
    """Blender draws 'Mball' and 'Mball.001' as one surface in the basis 'Mball': its cloud fills
    both (the member moved, turned and scaled), and converting the member alone is refused."""
    bpy.ops.object.metaball_add(type="BALL", radius=1.0, location=(0.0, 0.0, 0.0))
    basis = bpy.context.active_object
    bpy.ops.object.metaball_add(type="CAPSULE", radius=1.0, location=(2.5, 0.0, 0.5))
    member = bpy.context.active_object
    member.rotation_euler = (0.0, 0.0, 0.6)
    member.scale = (1.3, 1.3, 1.3)
    assert (basis.name, member.name) == ("Mball", "Mball.001")
    basis.data.resolution = basis.data.render_resolution = 0.04
    bpy.context.view_layer.update()
    lo, hi = _polygonised_bounds(basis)
    assert hi[0] > 3.0  # Blender's basis mesh holds the member's capsule
    assert bpy.ops.cloudmatrix.convert(source=basis.name) == {"FINISHED"}
    cloud = h.cloud_of(basis.name)
    cloud.cloudmatrix.budget_mode = "FIXED"
    cloud.cloudmatrix.budget = 4000
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    pts = h.positions(cloud).astype(np.float64)
    lo_fill, hi_fill, tol = _silhouette_bounds(ext, cloud)
    np.testing.assert_allclose(lo_fill, lo, atol=tol)
    np.testing.assert_allclose(hi_fill, hi, atol=tol)
    with pytest.raises(RuntimeError, match=r"'Mball.001' is drawn as part of 'Mball'"):
        bpy.ops.cloudmatrix.convert(source=member.name)
    # moving the member relights the basis's cloud live
    assert ext.blender.sources.trigger_names(lit, [basis]) == {"Mball", "Mball.001"}
    member.location.x += 1.0
    bpy.context.view_layer.update()
    assert ext.blender.handlers.flush_pending() == {cloud.name: "relit"}
    assert h.positions(cloud)[:, 0].max() > pts[:, 0].max() + 0.5


def _optical_mass(cloud) -> float:
    """Sum of peak optical depth x radius^2 over the cloud's metaballs (issue 11's measure)."""
    tau = h.attr(cloud, "cm_tau").astype(np.float64)
    return float(np.sum(tau * h.attr(cloud, "cm_radius").astype(np.float64) ** 2))


def _source_for_detail_test(kind, tmp_path):
    """The sources of the detail test: a fog VDB ball (a Volume object), a UV sphere, a cube
    emitting 8 000 particles and a metaball object of five balls, the last three made with
    Blender's operators."""
    if kind == "volume":
        return h.add_volume("Fog", h.write_vdb(tmp_path / "fog.vdb", radius_vox=15))
    if kind == "mesh":
        bpy.ops.mesh.primitive_uv_sphere_add(radius=2.0, segments=24, ring_count=12)
        return bpy.context.active_object
    if kind == "metaball":  # tests/core/test_detail_invariance.py's ``_metaball_cloud``
        bpy.ops.object.metaball_add(type="BALL", radius=1.0)
        src = bpy.context.active_object
        co = [(0, 0, 0), (1.1, 0.3, 0.2), (-1.0, -0.2, 0.3), (0.2, 0.4, 0.9), (0.1, -0.3, -0.8)]
        for i, (c, r) in enumerate(zip(co, (2.0, 1.5, 1.6, 1.4, 1.4), strict=True)):
            el = src.data.elements[0] if i == 0 else src.data.elements.new()
            el.co, el.radius, el.stiffness = c, r, 2.0
        src.data.threshold = 0.6
        return src
    bpy.ops.mesh.primitive_cube_add(size=3.0)
    src = bpy.context.active_object
    bpy.ops.object.particle_system_add()
    st = src.particle_systems[0].settings
    st.count, st.frame_start, st.frame_end, st.lifetime = 8000, 1, 1, 500
    st.emit_from, st.particle_size, st.normal_factor = "VOLUME", 0.08, 0.0
    st.effector_weights.gravity = 0.0
    return src


def _look(scene, tmp_path, name) -> tuple[float, float]:
    """(coverage, mean brightness) of a tiny EEVEE render of the cloud: the share of pixels with
    alpha > 0.05 and the mean luminance of the premultiplied RGB (film transparent)."""
    img = h.render_still(scene, tmp_path / f"{name}.exr")
    lum = img[..., :3] @ np.array([0.2126, 0.7152, 0.0722])
    return float(np.mean(img[..., 3] > 0.05)), float(lum.mean())


def _at_budgets(lit, tmp_path, kind, render: bool, res=(80, 60)):
    """[(optical mass, coverage, brightness)] of a new cloud of ``kind`` at fixed budgets 1 000
    and 8 000 (coverage and brightness None without ``render``), rendered at ``res``."""
    src = _source_for_detail_test(kind, tmp_path)
    lit.frame_set(1)
    # Hide Source: the render shows the cloud alone (the source object drew over it: an opaque
    # sphere or emitter cube, the fog VDB through EEVEE's own volume shading)
    assert bpy.ops.cloudmatrix.convert(source=src.name, hide_source=True) == {"FINISHED"}
    assert not src.visible_camera
    cloud = h.cloud_of(src.name)
    props = cloud.cloudmatrix
    assert props.optics_version == 1  # a new cloud: Density per unit
    props.budget_mode = "FIXED"
    h.setup_render(lit, engine="BLENDER_EEVEE", samples=2, res=res)
    out = []
    for n in (1000, 8000):
        props.budget = n
        assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
        # the budget is a cap: a mesh's two-level fill stays within the uniform lattice's count
        assert 0.5 * n < len(cloud.data.vertices) < 1.3 * n
        look = _look(lit, tmp_path, f"{kind}{n}") if render else (None, None)
        out.append((_optical_mass(cloud), *look))
    print(kind, out)
    return out


@pytest.mark.parametrize("kind", ["volume", "mesh", "particles", "metaball"])
def test_optical_mass_does_not_depend_on_the_budget(ext, lit, tmp_path, kind):
    """Issue 11: the same fog VDB at budgets 1 000 and 8 000 doubled its total optical mass
    (each metaball kept the extinction ratio whatever its size). A new cloud's Density is
    extinction per unit: the mass is the same at 1 000 and 8 000 metaballs within 2 % for a
    volume, a mesh and particles (measured +0.7 %, +1.2 %, exact; the code before: x1.86, x2.0,
    x2.0; docs/sources.md, *Density and Color*)."""
    (m1, _, _), (m8, _, _) = _at_budgets(lit, tmp_path, kind, render=False)
    assert m8 == pytest.approx(m1, rel=0.02)


def test_a_mesh_seen_by_the_camera_keeps_its_surface_metaballs_at_two_budgets(ext, lit, tmp_path):
    """The budget test's UV sphere at budgets 1 000 and 8 000 (80 x 60 pixels, a pixel of 0.108
    at the sphere): the camera gives it a skin (``readers.mesh.skin_side``, 2.5 pixels: 0.25, not
    0), whose side is ``budget.surface_skin``'s, set by neither budget. Every metaball of the
    1 000 cloud no wider than that camera side (its skin: more than half of it; the inside is
    coarser) is in the 8 000 cloud where it was, at its size; the 8 000 cloud spends the rest
    inside (more than four times the metaballs)."""
    src = _source_for_detail_test("mesh", tmp_path)
    assert bpy.ops.cloudmatrix.convert(source=src.name, hide_source=True) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    props = cloud.cloudmatrix
    props.budget_mode = "FIXED"
    h.setup_render(lit, engine="BLENDER_EEVEE", samples=2, res=(80, 60))
    clouds = []
    for n in (1000, 8000):
        props.budget = n
        assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
        clouds.append((h.positions(cloud), h.attr(cloud, "cm_radius")))
    camera_side = ext.blender.readers.mesh.skin_side(props)
    assert 0.2 < camera_side < 0.3  # 2.5 pixels on the 2^(j/3) ladder
    (p1, r1), (p8, r8) = clouds
    surface = r1 < 1.01 * camera_side * props.radius_scale  # the 1 000 cloud's skin
    assert 0.5 * len(r1) < surface.sum() < len(r1)
    gap = np.linalg.norm(p1[surface][:, None] - p8[None], axis=2)
    near = gap.argmin(1)
    assert gap.min(1).max() < 1e-5
    np.testing.assert_allclose(r8[near], r1[surface], rtol=1e-5)
    assert len(r8) > 4 * len(r1)


@pytest.mark.parametrize("kind", [
    "volume",
    "mesh",
    "particles",
    "metaball",
])
def test_render_does_not_depend_on_the_budget(ext, lit, tmp_path, kind):
    """Issue 11: the same cloud at budgets 1 000 and 8 000 must render alike: EEVEE coverage
    (alpha > 0.05) and mean brightness within 3 %, 80 x 60 pixels, 2 samples, shadows off
    (fog VDB before Density: 0.099 vs 0.107). The source is hidden (``_at_budgets``): with it
    in the picture the mesh and the particles passed on the opaque sphere and emitter cube
    (brightness 0.0288 and 0.0258, the cloud alone 0.0085 and 0.0082). With first_pass's
    detail fix shipped (exact_mass, own_layer, the own layer as the matrix shows it;
    docs/algorithm.md) and the fill's boundary blocks moved in (docs/sources.md): brightness
    volume -3.9 %, mesh -4.9 %, particles -1.0 % (before both -10.1 %, -13.1 %, -9.8 %);
    coverage -4.9 %, +1.0 %, -3.7 % (the fills' side: the volume's edge, the particles' radius
    rule). Now the volume's boundary moves in by its optical depth (``fill.edge_shift``) and
    the particles kept above the cap sit at their neighbours' mean (``budget.subset_centres``):
    coverage / brightness volume -1.0 / -1.3 %, particles -1.1 / +1.3 %; the mesh +1.0 / -4.9 %
    (marked, strict, so a fix shows); total optical mass +0.0 %, +1.3 %, +0.0 %. With the
    multiple-scattering model shipped: volume -1.0 / -1.8 %, particles -1.1 / +2.3 %, mesh
    +1.0 / -7.0 % (on the day of the next change: particles -1.2 / +3.0 %, mesh +1.8 / -5.6 %).
    With the billboard's ramp fitted to the light pass two shows: volume -0.6 / +0.1 %,
    particles -1.2 / +4.4 %, mesh +1.8 / +3.8 % (both marked, strict). With the sky counting a
    metaball's own write by its two faces (docs/algorithm.md, "Ambient light"): brightness
    particles +4.2 %, mesh +3.7 % (the tree before, the same session: +4.4 / +3.8 %). With the
    scattered light's lobe fitted to the solve (docs/evaluation.md, item 10) as well: particles
    +4.5 %, mesh +3.6 % (the lobe fit alone, on the first pass's ramp: particles over 3 % too).
    With the mesh's skin set by the camera (``fill.skin_fill``: the same surface metaballs at
    both budgets, the rest of the budget inside): mesh -1.0 / -0.4 % (was +4.8 %), volume -0.6
    / -1.5 %, particles -1.2 / +3.2 %; with the particles' edge kept first, each kept particle
    its own share of the volume (``budget.particle_subset(points=...)``,
    ``budget.subset_volumes``): particles -0.9 / -0.4 %; mass +0.0 % all three. A metaball
    object (five balls) filled as a hard surface (``fill.fill_metaball_surface``): -0.5 / -0.1
    %, mass exact (2026-12-18: volume -0.6 / -1.3 %, mesh -1.0 / -0.4 %, particles -0.9 / -0.4
    %)."""
    (_, c1, b1), (_, c8, b8) = _at_budgets(lit, tmp_path, kind, render=True)
    assert c1 > 0.05 and b1 > 1e-3  # the cloud is in the picture and lit
    assert c8 == pytest.approx(c1, rel=0.03)
    assert b8 == pytest.approx(b1, rel=0.03)


def test_a_mesh_renders_alike_at_two_budgets_where_neither_holds_the_camera_skin(ext, lit,
                                                                               tmp_path):
    """The budget test's UV sphere rendered at 320 x 240: the camera's skin (2.5 pixels, 0.063)
    needs about 31 000 metaballs, over both budgets, so both draw the finest skin a budget of
    ``budget.SKIN_BUDGET`` holds (0.25, ``budget.surface_skin``) and the rest inside: coverage
    and brightness within 3 %, optical mass within 2 % (measured -1.2 / +0.2 %, mass +0.0 %;
    before, each budget's own fill: +0.1 / +5.9 %, mass +1.3 %). A budget under that skin gets
    its own fill and a note in the cloud's stats."""
    _alike_under_the_skin(ext, lit, tmp_path, "mesh")


def test_a_metaball_renders_alike_at_two_budgets_where_neither_holds_the_camera_skin(
        ext, lit, tmp_path):
    """A metaball object is a hard surface too (its density a step at the threshold): filled as
    the mesh (``fill.fill_metaball_surface``: the skin of ``budget.surface_skin``, the rest
    inside, kept inside the field's surface), its five-ball cloud at 320 x 240 renders alike at
    1 000 and 8 000 (coverage and brightness within 3 %, mass within 2 %; measured -0.9 / +0.5
    %, mass exact; core -1.0 / +0.6 %, before -11.3 / -4.3 %, mass +0.5 %;
    ``benchmarks/mesh_budget.py --metaball``); a budget under the skin gets a note."""
    _alike_under_the_skin(ext, lit, tmp_path, "metaball")


def _alike_under_the_skin(ext, lit, tmp_path, kind):
    (m1, c1, b1), (m8, c8, b8) = _at_budgets(lit, tmp_path, kind, render=True, res=(320, 240))
    assert c1 > 0.05 and b1 > 1e-3
    assert c8 == pytest.approx(c1, rel=0.03)
    assert b8 == pytest.approx(b1, rel=0.03)
    assert m8 == pytest.approx(m1, rel=0.02)
    cloud = next(ob for ob in lit.objects if ob.cloudmatrix.is_cloud)
    stats = ext.blender.lighting.STATS[cloud.name]
    assert not stats.get("note")
    cloud.cloudmatrix.budget = 500
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    assert "skin" in ext.blender.lighting.STATS[cloud.name]["note"]
    assert any("skin" in text for text, _icon in ext.panels.draw.warnings(cloud, lit))


@pytest.mark.parametrize("kind", ["volume", "mesh", "particles"])
def test_older_clouds_opt_in_to_the_same_mass_at_any_detail(ext, lit, tmp_path, kind):
    """A cloud saved before Density (optics_version 0: Extinction per metaball) keeps its mass
    rule; with Same Look at Any Detail on, its optical mass is the same at budgets 1 000 and
    8 000 within 2 % (measured: volume +0.7 %, mesh +0.1 %, particles exact; off: x1.86, x2.0,
    x2.0)."""
    if kind == "volume":
        src = h.add_volume("Fog", h.write_vdb(tmp_path / "fog.vdb", radius_vox=15))
    elif kind == "mesh":
        src = h.add_mesh_sphere(radius=2.0)
    else:
        src = h.add_particles(count=10000, size=0.05)
        lit.frame_set(1)
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = h.cloud_of(src.name)
    cloud.cloudmatrix.optics_version = 0  # as a file saved before Density reads
    cloud.cloudmatrix.budget_mode = "FIXED"
    masses = {}
    for same in (False, True):
        cloud.cloudmatrix.same_look_at_any_detail = same
        for n in (1000, 8000):
            cloud.cloudmatrix.budget = n
            assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
            assert 0.7 * n < len(cloud.data.vertices) < 1.3 * n
            masses[same, n] = _optical_mass(cloud)
    assert masses[True, 8000] == pytest.approx(masses[True, 1000], rel=0.02), masses
    # the old rule, kept: the mass grows with the count (x1.86 with the uniform fill, x1.56 with
    # the two-level fill, whose interior metaballs are larger)
    assert masses[False, 8000] > 1.4 * masses[False, 1000]


def test_deleting_a_hiding_cloud_shows_the_source_again(ext, lit, tmp_path):
    """Hiding is undone with the cloud: once no cloud hides a source, its saved visibility comes
    back (the viewport does it on its next update; a file opened later does it on load)."""
    src = _instancing_emitter(lit)
    assert bpy.ops.cloudmatrix.convert(source=src.name, hide_source=True) == {"FINISHED"}
    bpy.data.objects.remove(h.cloud_of(src.name))
    assert not src.visible_camera  # until the handler's timer (or a load) runs
    blend = tmp_path / "orphan.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    assert ext.blender.source_visibility.restore_unclaimed(lit) == [src.name]
    assert src.visible_camera and not src.hide_get()
    assert src.particle_systems[0].settings.render_type == "OBJECT"
    name = src.name
    bpy.ops.wm.open_mainfile(filepath=str(blend))  # the saved file still has it hidden
    src = bpy.data.objects[name]
    assert src.visible_camera and src.particle_systems[0].settings.render_type == "OBJECT"

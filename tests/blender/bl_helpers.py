"""Scene builders and readers shared by the Blender tests (imported after conftest sets up bpy)."""

from __future__ import annotations

import sys
from pathlib import Path

import bpy
import numpy as np

EXT_MODULE = "bl_ext.user_default.cloudmatrix"


def look_at(cam, target=(0, 0, 0), location=(0, -12, 0)):
    from mathutils import Vector

    cam.location = location
    d = Vector(target) - Vector(location)
    cam.rotation_euler = d.to_track_quat("-Z", "Y").to_euler()
    bpy.context.view_layer.update()


def add_sun(name="Sun", rotation=(0.0, 0.0, 0.0), energy=1.0):
    data = bpy.data.lights.new(name, "SUN")
    data.energy = energy
    ob = bpy.data.objects.new(name, data)
    ob.rotation_euler = rotation
    bpy.context.scene.collection.objects.link(ob)
    return ob


def sun_from(direction_to_sun) -> tuple[float, float, float]:
    """Euler rotation of a sun whose light comes *from* ``direction_to_sun`` (travels the other way)."""
    from mathutils import Vector

    return Vector(direction_to_sun).to_track_quat("Z", "Y").to_euler()


def add_mesh_sphere(name="Ball", radius=2.0, subdiv=2, location=(0, 0, 0)):
    import bmesh

    me = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_icosphere(bm, subdivisions=subdiv, radius=radius)
    bm.to_mesh(me)
    bm.free()
    ob = bpy.data.objects.new(name, me)
    ob.location = location
    bpy.context.scene.collection.objects.link(ob)
    bpy.context.view_layer.update()
    return ob


def add_particles(name="Emitter", count=300, size=0.25, frame_start=1, velocity=0.0):
    import bmesh

    me = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=3.0)
    bm.to_mesh(me)
    bm.free()
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    mod = ob.modifiers.new("Particles", "PARTICLE_SYSTEM")
    st = mod.particle_system.settings
    st.count = count
    st.frame_start = st.frame_end = frame_start
    st.lifetime = 500
    st.emit_from = "VOLUME"
    st.particle_size = size
    st.normal_factor = 0.0
    st.object_align_factor[2] = velocity
    st.effector_weights.gravity = 0.0
    st.use_rotations = False
    bpy.context.view_layer.update()
    return ob


def add_metaball(name="Meta"):
    mb = bpy.data.metaballs.new(name)
    for co, r in (((0, 0, 0), 2.0), ((1.5, 0, 0), 1.5), ((-1.2, 0.5, 0.3), 1.2)):
        el = mb.elements.new()
        el.co = co
        el.radius = r
    ob = bpy.data.objects.new(name, mb)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def write_vdb(path: Path, grid_name="density", radius_vox=10, voxel=0.2, offset=(0, 0, 0)) -> Path:
    """A ball of density (1 at the centre, 0 at radius_vox) in a VDB file."""
    ext = sys.modules[EXT_MODULE]
    vdb = ext.blender.sources.import_openvdb()
    half = radius_vox + int(np.abs(offset).max()) + 1
    n = 2 * half + 1
    ijk = np.indices((n, n, n)).reshape(3, -1).T - half
    d = np.clip(1.0 - np.linalg.norm(ijk - np.asarray(offset), axis=1) / radius_vox, 0, None)
    arr = d.reshape(n, n, n).astype(np.float32)
    grid = vdb.FloatGrid()
    grid.copyFromArray(arr, ijk=(-half,) * 3)
    grid.name = grid_name
    grid.transform = vdb.createLinearTransform(voxelSize=voxel)
    path.parent.mkdir(parents=True, exist_ok=True)
    vdb.write(str(path), grids=[grid])
    return path


def add_volume(name, filepath: Path, sequence=False, frames=1):
    vol = bpy.data.volumes.new(name)
    vol.filepath = str(filepath)
    if sequence:
        vol.is_sequence = True
        vol.frame_duration = frames
        vol.frame_start = 1
    ob = bpy.data.objects.new(name, vol)
    bpy.context.scene.collection.objects.link(ob)
    bpy.context.view_layer.update()
    return ob


def principled_volume(name, **inputs):
    """A material whose output's Volume is one Principled Volume with these inputs set; returns
    (material, node)."""
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:
        mat.use_nodes = True
    tree = mat.node_tree
    tree.nodes.clear()
    out = tree.nodes.new("ShaderNodeOutputMaterial")
    pv = tree.nodes.new("ShaderNodeVolumePrincipled")
    tree.links.new(pv.outputs["Volume"], out.inputs["Volume"])
    for key, value in inputs.items():
        pv.inputs[key].default_value = value
    return mat, pv


def metaball_cloud(budget=300):
    """The default metaball (hidden in renders) converted and relit at a fixed budget."""
    src = add_metaball()
    src.hide_render = True
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = cloud_of(src.name)
    cloud.cloudmatrix.budget_mode = "FIXED"
    cloud.cloudmatrix.budget = budget
    assert bpy.ops.cloudmatrix.relight() == {"FINISHED"}
    return cloud


def written_cloud(scene, res):
    """A cloud whose points a test writes itself (not lit live): a sun toward (1, -1, 1), EEVEE
    at 1 sample and ``res`` set before the conversion (set after it, the automatic budget's
    input changes and the first render relights the cloud from its source over the points
    written), the default metaball (hidden in renders) converted, live off."""
    add_sun(rotation=sun_from((1, -1, 1)))
    setup_render(scene, "BLENDER_EEVEE", samples=1, res=res)
    src = add_metaball()
    src.hide_render = True
    assert bpy.ops.cloudmatrix.convert(source=src.name) == {"FINISHED"}
    cloud = cloud_of(src.name)
    cloud.cloudmatrix.live = False
    return cloud


def cloud_of(source_name: str):
    return bpy.data.objects[f"{source_name} Cloud"]


def attr(ob, name, width=1) -> np.ndarray:
    ext = sys.modules[EXT_MODULE]
    return ext.blender.lighting.get_attr(ob.data, name, width)


def positions(ob) -> np.ndarray:
    n = len(ob.data.vertices)
    co = np.zeros(n * 3, np.float32)
    ob.data.vertices.foreach_get("co", co)
    return co.reshape(n, 3)


def setup_render(scene, engine="CYCLES", samples=4, res=(48, 36)):
    scene.render.engine = engine
    scene.render.resolution_x, scene.render.resolution_y = res
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = True
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    if engine == "CYCLES":
        scene.cycles.device = "CPU"
        scene.cycles.samples = samples
        scene.cycles.use_denoising = False
        scene.cycles.transparent_max_bounces = 128
        scene.cycles.min_transparent_bounces = 128  # no Russian roulette through billboards
        scene.cycles.seed = 0
        scene.cycles.use_adaptive_sampling = False
    elif engine == "BLENDER_EEVEE":
        scene.eevee.taa_render_samples = samples
        scene.eevee.use_shadows = False


def render_still(scene, path: Path) -> np.ndarray:
    import OpenEXR

    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    return np.array(OpenEXR.File(str(path)).channels()["RGBA"].pixels)


def read_exr(path) -> np.ndarray:
    import OpenEXR

    return np.array(OpenEXR.File(str(path)).channels()["RGBA"].pixels)


def instance_attr(ob, name, width=1) -> np.ndarray:
    """An attribute of the evaluated billboard instances: what the shader reads as ``INSTANCER``
    (the per-point vectors and the node group's ``nodes.LIGHT_PACK``)."""
    dg = bpy.context.evaluated_depsgraph_get()
    geometry = ob.evaluated_get(dg).evaluated_geometry()  # keep it: the point cloud lives in it
    pc = geometry.instances_pointcloud()
    n = len(pc.points)
    out = np.zeros(n * width, np.float32)
    pc.attributes[name].data.foreach_get({1: "value", 3: "vector", 4: "color"}[width], out)
    return out.reshape(n, width) if width > 1 else out


def shader_inputs(ob) -> dict:
    """What the billboard shading reads, by attribute name: per instance ``nodes.LIGHT_PACK`` (its
    RGB ``cm_light`` (N, 3), or ``cm_beam_grad`` where ``cm_multiple`` is 1, and the near-faded
    ``cm_tau`` (N,)) and the ramps' gradients ``nodes.RAMP_GRADIENTS`` (``cm_light_grad``,
    ``cm_peak_grad``) as the evaluated instances carry them (the material reads them there); the
    other point vectors (N, 3) as the group's formula reads them, the mesh's; the per-cloud
    constants from the modifier's inputs, broadcast to (N,)."""
    nodes = sys.modules[EXT_MODULE].blender.nodes
    rgba = instance_attr(ob, nodes.LIGHT_PACK, 4).astype(np.float64)
    n = len(rgba)
    out = {"cm_tau": rgba[:, 3]}
    for name in nodes.INSTANCE_VECTORS:
        out[name] = (instance_attr(ob, name, 3) if name in nodes.RAMP_GRADIENTS
                     else attr(ob, name, 3)).astype(np.float64)
    out.update((k, np.full(n, v)) for k, v in nodes.get_constants(ob).items())
    multiple = n and out["cm_multiple"][0] == 1.0
    out["cm_beam_grad" if multiple else "cm_light"] = rgba[:, :3]
    return out


def write_old_bake(bake, cloud, frame, arrays, signature, channels, version):
    """Write ``cloud``'s ``frame`` as a bake of an older format would (``channels``, format
    ``version``): the bake module's format is swapped for the write and restored."""
    keep = bake.CHANNELS, bake.FORMAT_VERSION
    bake.CHANNELS, bake.FORMAT_VERSION = channels, version
    try:
        bake.write_frame(cloud, frame, arrays, signature)
    finally:
        bake.CHANNELS, bake.FORMAT_VERSION = keep

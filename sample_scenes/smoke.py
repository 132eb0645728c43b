"""Smoke: a particle system and an OpenVDB volume sequence, each converted to a cloud.

Left, a particle plume: a small disc emits particles of varied sizes that rise, are torn sideways
by a turbulence force field and carried off by a light wind, so the plume breaks into wisps
instead of standing as a column (the particles themselves are not rendered; the add-on reads the
alive ones each frame, size as radius). Right, a Volume object reading a VDB sequence ``//smoke_vdb/smoke_####.vdb`` next to the
.blend: a plume from ``cloudmatrix.shapes.plume_field`` (widening, bent downwind, torn into wisps at
its edge, billows rising through it), written here with Blender's bundled ``openvdb`` module
(Mantaflow cannot bake in the PyPI bpy; a real Blender's smoke cache is read the same way). The
add-on places metaballs where the density is, weighted by it.

Particles are simulated frame by frame: a render farm that gives each process one frame needs
the cloud baked first (``cloudmatrix.bake``, or ``tools.render --bake``); see docs/rendering.md.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from . import _common as c

NAME = "smoke"
TITLE = "Smoke: particle system and VDB volume sequence"
FRAMES = (1, 12)
PREROLL = 30  # particles start this many frames before the first rendered frame


def write_vdb_sequence(folder: Path, frames, voxel=0.2, seed=4) -> list[Path]:
    """A smoke plume (``cloudmatrix.shapes.plume_field``: widening, bent by the wind, its edge
    torn into wisps, billows rising through it) as one VDB file a frame, on one voxel box."""
    import cloudmatrix as cm

    plume = cm.shapes.plume_field(seed=seed, height=9.0, radius=0.5, spread=0.16, bend=2.5,
                                  density=1.5, rise=0.6)
    ts = [float(f - frames[0]) for f in frames]
    lo, hi = plume.bounds(0.0)  # the skeleton is still: one box for every frame
    return [c.write_vdb(folder / f"smoke_{f:04d}.vdb", *plume.grid(voxel, t, lo, hi), voxel)
            for f, t in zip(frames, ts, strict=True)]


def add_emitter(scene, quick: bool):
    import bmesh
    import bpy

    me = bpy.data.meshes.new("Smoke Emitter")
    bm = bmesh.new()
    bmesh.ops.create_circle(bm, cap_ends=True, radius=1.0, segments=16)
    bm.to_mesh(me)
    bm.free()
    ob = bpy.data.objects.new("Smoke Emitter", me)
    ob.location = (-7.0, 0.0, 0.0)
    scene.collection.objects.link(ob)
    c.invisible_in_render(ob)
    mod = ob.modifiers.new("Smoke Particles", "PARTICLE_SYSTEM")
    psys = mod.particle_system
    psys.seed = 7
    st = psys.settings
    st.count = 300 if quick else 2500
    st.frame_start = FRAMES[0] - PREROLL
    st.frame_end = FRAMES[1]
    st.lifetime = PREROLL + 10
    st.lifetime_random = 0.3
    st.emit_from = "FACE"
    st.normal_factor = 6.0
    st.factor_random = 0.6
    st.brownian_factor = 0.6
    st.drag_factor = 0.3
    st.particle_size = 0.5 if not quick else 0.9
    st.size_random = 0.8  # from a tenth to the full size: thin wisps beside thick puffs
    st.effector_weights.gravity = 0.0
    st.render_type = "NONE"
    st.display_method = "DOT"
    ob.show_instancer_for_render = False
    psys.point_cache.frame_start = FRAMES[0] - PREROLL
    psys.point_cache.frame_end = FRAMES[1]
    return ob


def add_force_fields(scene, emitter):
    """A turbulence field over the plume (it tears the rising particles into eddies, strongest
    above the emitter) and a light wind along +X that bends the plume over."""
    import bpy

    bpy.ops.object.effector_add(type="TURBULENCE", location=(emitter.location.x, 0.0, 4.0))
    turb = bpy.context.active_object
    turb.name = "Smoke Turbulence"
    turb.field.strength = 2.5
    turb.field.size = 3.0
    turb.field.flow = 0.0
    turb.field.seed = 3
    bpy.ops.object.effector_add(type="WIND", location=(emitter.location.x - 4.0, 0.0, 3.0),
                                rotation=(0.0, math.radians(90.0), 0.0))  # blows along +X
    wind = bpy.context.active_object
    wind.name = "Smoke Wind"
    wind.field.strength = 3.0
    return turb, wind


def build(out_dir, quick: bool = False) -> Path:
    import bpy

    out_dir = Path(out_dir).resolve()
    scene = c.empty_scene(NAME)
    f0, f1 = FRAMES
    scene.frame_start, scene.frame_end, scene.frame_current = f0, f1, f0
    c.add_sun(scene, azimuth_deg=-50, elevation_deg=40, energy=20.1, color=(1.0, 0.95, 0.88))
    c.set_sky(scene, zenith=(0.08, 0.20, 0.60), horizon=(0.50, 0.62, 0.80),
              ambient=(0.45, 0.55, 0.75), ambient_strength=0.35)
    # off-axis camera: the volume's metaballs sit on a voxel lattice (no rows at equal depth)
    c.add_camera(scene, location=(-3.1, -29.7, 5.7), target=(0.3, 0.0, 4.4), lens=35)
    c.sample_render(scene, quick, animated=True)

    # particles
    emitter = add_emitter(scene, quick)
    add_force_fields(scene, emitter)
    scene.frame_set(f0)
    c.convert(emitter, budget_mode="FIXED", budget=300 if quick else 2500, extinction=0.25,
              albedo=0.95)

    # volume sequence: files next to the .blend, referenced relative to it
    out_dir.mkdir(parents=True, exist_ok=True)
    write_vdb_sequence(out_dir / "smoke_vdb", range(f0, f1 + 1), voxel=0.5 if quick else 0.15)
    vol = bpy.data.volumes.new("Smoke Puff")
    vol.filepath = str(out_dir / "smoke_vdb" / f"smoke_{f0:04d}.vdb")
    vol.is_sequence = True
    vol.frame_start = f0
    vol.frame_duration = f1 - f0 + 1
    ob = bpy.data.objects.new("Smoke Puff", vol)
    ob.location = (3.0, 0.0, -0.5)
    scene.collection.objects.link(ob)
    c.invisible_in_render(ob)
    scene.frame_set(f0)
    c.convert(ob, budget_mode="FIXED", budget=600 if quick else 5000, extinction=0.4,
              density_reference=1.0, density_threshold=0.03, albedo=0.95)
    return c.save(out_dir, NAME)  # relative_remap makes the VDB path //smoke_vdb/...


if __name__ == "__main__":
    c.main(sys.modules[__name__])

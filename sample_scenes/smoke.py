"""Smoke: a particle system and an OpenVDB volume sequence, each converted to a cloud.

Left, a particle plume: a small disc emits particles of varied sizes that rise, are torn sideways
by a turbulence force field and carried off by a light wind, so the plume breaks into wisps
instead of standing as a column (the particles themselves are not rendered; the add-on reads the
alive ones each frame, size as radius). Right, a Volume object reading a VDB sequence ``//smoke_vdb/smoke_####.vdb`` next to the
.blend: a puff that rises, grows and thins, written here with Blender's bundled ``openvdb`` module
(Mantaflow cannot bake in the PyPI bpy; a real Blender's smoke cache is read the same way). The
add-on places metaballs where the density is, weighted by it.

Particles are simulated frame by frame: a render farm that gives each process one frame needs
the cloud baked first (``cloudmatrix.bake``, or ``tools.render --bake``); see docs/rendering.md.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from . import _common as c

NAME = "smoke"
TITLE = "Smoke: particle system and VDB volume sequence"
FRAMES = (1, 12)
PREROLL = 30  # particles start this many frames before the first rendered frame


def write_vdb_sequence(folder: Path, frames, n=40, voxel=0.25, seed=4) -> list[Path]:
    """A rising, growing, thinning puff of smoke as one VDB file a frame (density grid)."""
    import sys as _sys

    ext = _sys.modules[c.EXT_MODULE]
    vdb = ext.blender.sources.import_openvdb()
    rng = np.random.default_rng(seed)
    blobs = rng.normal(0.0, 1.0, (14, 3)) * (1.2, 1.2, 1.4) + (0, 0, 3.0)
    sizes = rng.uniform(0.8, 1.6, 14)
    lift = rng.uniform(0.08, 0.18, 14)
    g = (np.indices((n, n, n)).reshape(3, -1).T + 0.5) * voxel
    g = g - (n * voxel / 2, n * voxel / 2, 0.0)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for f in frames:
        t = f - frames[0]
        dens = np.zeros(len(g))
        grow = 1.0 + 0.04 * t
        for b, s, up in zip(blobs, sizes, lift, strict=True):
            ctr = b * (1.0 + 0.03 * t) + (0.06 * t, 0.0, up * t)
            d2 = ((g - ctr) ** 2).sum(1) / (s * grow) ** 2
            dens += np.exp(-d2) / grow**2
        # a little turbulence: a few fixed sine waves that drift upward
        w = np.sin(1.7 * g[:, 0] + 0.5 * t) * np.sin(1.3 * g[:, 1] - 0.3 * t) * np.sin(
            1.1 * g[:, 2] - 0.4 * t)
        dens = np.clip(dens * (1.0 + 0.8 * w) - 0.1, 0.0, None)
        grid = vdb.FloatGrid()
        grid.copyFromArray(dens.reshape(n, n, n).astype(np.float32), ijk=(0, 0, 0))
        grid.name = "density"
        m = np.eye(4)
        m[:3, :3] *= voxel
        m[3, :3] = (-n * voxel / 2, -n * voxel / 2, 0.0)  # openvdb: translation in the last row
        grid.transform = vdb.createLinearTransform(m.tolist())
        path = folder / f"smoke_{f:04d}.vdb"
        vdb.write(str(path), grids=[grid])
        paths.append(path)
    return paths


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
    c.add_sun(scene, azimuth_deg=-50, elevation_deg=40, energy=1.6, color=(1.0, 0.95, 0.88))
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
    write_vdb_sequence(out_dir / "smoke_vdb", range(f0, f1 + 1), n=24 if quick else 48,
                       voxel=0.6 if quick else 0.3)
    vol = bpy.data.volumes.new("Smoke Puff")
    vol.filepath = str(out_dir / "smoke_vdb" / f"smoke_{f0:04d}.vdb")
    vol.is_sequence = True
    vol.frame_start = f0
    vol.frame_duration = f1 - f0 + 1
    ob = bpy.data.objects.new("Smoke Puff", vol)
    ob.location = (4.0, 0.0, -0.5)
    scene.collection.objects.link(ob)
    c.invisible_in_render(ob)
    scene.frame_set(f0)
    c.convert(ob, budget_mode="FIXED", budget=600 if quick else 5000, extinction=0.4,
              density_reference=2.0, density_threshold=0.03, albedo=0.95)
    return c.save(out_dir, NAME)  # relative_remap makes the VDB path //smoke_vdb/...


if __name__ == "__main__":
    c.main(sys.modules[__name__])

"""Baking: drive the frames of a bake and write each to the cache (``bake``, the format).

A bake sets each frame with the frame handler held off (``handlers.suspended``), relights the
cloud live (``lighting.update_cloud``, never from the cache it is rewriting) and writes what that
update wrote to the mesh, under the signature it computed: nothing is read back from the mesh.
"""

from __future__ import annotations

from . import bake, handlers, lighting


def bake_steps(context, cloud, start: int, end: int):
    """Generator: bake frames ``start..end`` one per step, yielding (done, total).

    Each step sets the frame (the frame handler is held off), updates the cloud live and writes its
    file; closing the generator early (cancel) keeps the frames already written and marks the
    baked range up to the last complete frame. The original frame is restored at the end.
    """
    scene = context.scene
    props = cloud.cloudmatrix
    old_frame = scene.frame_current
    total = end - start + 1
    bake.clear(cloud)
    done_end = start - 1
    try:
        with handlers.suspended():
            for i, frame in enumerate(range(start, end + 1)):
                scene.frame_set(frame)
                dg = context.evaluated_depsgraph_get()
                update = lighting.update_cloud(cloud, scene, dg, force=True, use_cache=False)
                # the packs the group stores for this frame's view, evaluated from what was written
                packs = bake.view_packs(cloud, context.evaluated_depsgraph_get(), scene)
                bake.write_frame(cloud, frame, {**update.arrays, **packs}, update.signature)
                done_end = frame
                yield i + 1, total
    finally:
        props.baked_start, props.baked_end = start, done_end
        scene.frame_set(old_frame)
        props.baked_settings = bake.settings_digest(cloud, scene)
        props.baked_source = bake.source_fingerprint(props.source)


def bake_all_steps(context, clouds):
    """Generator: bake each cloud over its ``bake.bake_range`` one after another, yielding
    (frames done, frames in all); closing it keeps what was written (see :func:`bake_steps`)."""
    ranges = [bake.bake_range(c, context.scene) for c in clouds]
    total = sum(max(0, e - s + 1) for s, e in ranges)
    done = 0
    for cloud, (start, end) in zip(clouds, ranges, strict=True):
        steps = bake_steps(context, cloud, start, end)
        try:
            for _i, _n in steps:
                done += 1
                yield done, total
        finally:
            steps.close()

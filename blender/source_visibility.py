"""Hide Source: the source disappears from every engine and the viewport, and stays evaluated.

What is switched, each value saved first on the source itself (the ID property
``STATE_KEY``, so the record outlives the cloud) and restored by :func:`show` (the cloud's *Hide
Source* off), by undoing the convert, or by :func:`restore_unclaimed` once no cloud hides the
source any more (the cloud was deleted: on the next viewport update, and on file load):

- ray visibility (camera, shadow, diffuse, glossy, transmission, volume scatter), which Cycles
  and EEVEE both honour (*Show Emitter* is left alone: with it off a render's depsgraph no longer
  lists the object, which reads as "disabled in renders");
- the viewport: hidden in every view layer (``hide_set``: the eye icon; the object is still
  evaluated, so a live cloud follows it);
- particle instances (Render As Object / Collection, or any other render type): the systems'
  ``render_type`` becomes NONE, which keeps them simulated. Their settings may be shared with
  another emitter, which then loses its instances too until the source is shown again.

*Disable in Renders* (``hide_render``) is never used: a render's depsgraph does not evaluate an
object disabled in renders, so an animation render would not follow it.
"""

from __future__ import annotations

import json

import bpy

#: ID property on a hidden source: its visibility before Hide Source (JSON)
STATE_KEY = "cloudmatrix_hidden"

RAY_VISIBILITY = (
    "visible_camera",
    "visible_shadow",
    "visible_diffuse",
    "visible_glossy",
    "visible_transmission",
    "visible_volume_scatter",
)


def _layers(ob, scene) -> list:
    """The scene's view layers that hold ``ob`` (hide_set refuses the others)."""
    return [vl for vl in scene.view_layers if ob.name in vl.objects]


def _state(ob, scene) -> dict:
    return {
        "rays": {name: bool(getattr(ob, name)) for name in RAY_VISIBILITY},
        "viewport": {vl.name: bool(ob.hide_get(view_layer=vl)) for vl in _layers(ob, scene)},
        "particles": {
            ps.settings.name: ps.settings.render_type
            for ps in getattr(ob, "particle_systems", ())
        },
    }


def is_hidden(ob) -> bool:
    return STATE_KEY in ob.keys()


def hide(cloud, scene) -> None:
    """Hide the cloud's source (its first hider saves the original visibility)."""
    ob = cloud.cloudmatrix.source
    if ob is None:
        return
    if not is_hidden(ob):
        ob[STATE_KEY] = json.dumps(_state(ob, scene))
    for name in RAY_VISIBILITY:
        setattr(ob, name, False)
    for vl in _layers(ob, scene):
        ob.hide_set(True, view_layer=vl)
    for ps in getattr(ob, "particle_systems", ()):
        ps.settings.render_type = "NONE"


def _claimed(ob) -> bool:
    """Whether a cloud still hides ``ob``."""
    return any(
        c.cloudmatrix.is_cloud and c.cloudmatrix.hide_source and c.cloudmatrix.source == ob
        for c in bpy.data.objects
    )


def restore(ob, scene) -> None:
    """Give ``ob`` back the visibility saved when it was hidden."""
    if not is_hidden(ob):
        return
    state = json.loads(ob[STATE_KEY])
    del ob[STATE_KEY]
    for name, value in state["rays"].items():
        setattr(ob, name, value)
    for vl in _layers(ob, scene):
        if vl.name in state["viewport"]:
            ob.hide_set(state["viewport"][vl.name], view_layer=vl)
    for name, render_type in state["particles"].items():
        settings = bpy.data.particles.get(name)
        if settings is not None:
            settings.render_type = render_type


def show(cloud, scene) -> None:
    """Show the cloud's source again, unless another cloud still hides it."""
    ob = cloud.cloudmatrix.source
    if ob is not None and not _claimed(ob):
        restore(ob, scene)


def unclaimed() -> list:
    """Sources hidden by a cloud that no longer exists (or no longer hides them)."""
    return [ob for ob in bpy.data.objects if is_hidden(ob) and not _claimed(ob)]


def restore_unclaimed(scene) -> list[str]:
    """Restore every source whose hiding cloud is gone; returns their names."""
    names = []
    for ob in unclaimed():
        restore(ob, scene)
        names.append(ob.name)
    return names


def apply(cloud, scene) -> None:
    """Make the source's visibility follow the cloud's *Hide Source* setting."""
    if cloud.cloudmatrix.hide_source:
        hide(cloud, scene)
    else:
        show(cloud, scene)

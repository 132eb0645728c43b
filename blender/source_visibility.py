"""Hide Source: the source disappears from every engine and the viewport, and stays evaluated.

What is switched, each value saved on the cloud first (``hidden_state``) and restored by
:func:`show` (the cloud's *Hide Source* off) or by undoing the convert:

- ray visibility (camera, shadow, diffuse, glossy, transmission, volume scatter), which Cycles
  and EEVEE both honour (*Show Emitter* is left alone: with it off a render's depsgraph no longer
  lists the object, which reads as "disabled in renders");
- the viewport: hidden in every view layer (``hide_set``: the eye icon; the object is still
  evaluated, so a live cloud follows it);
- particle instances (Render As Object / Collection, or any other render type): the systems'
  ``render_type`` becomes NONE, which keeps them simulated. Their settings may be shared with
  another emitter, which then loses its instances too until Hide Source is off.

*Disable in Renders* (``hide_render``) is never used: a render's depsgraph does not evaluate an
object disabled in renders, so an animation render would not follow it.
"""

from __future__ import annotations

import json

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
        "object": ob.name,
        "rays": {name: bool(getattr(ob, name)) for name in RAY_VISIBILITY},
        "viewport": {vl.name: bool(ob.hide_get(view_layer=vl)) for vl in _layers(ob, scene)},
        "particles": {
            ps.settings.name: ps.settings.render_type
            for ps in getattr(ob, "particle_systems", ())
        },
    }


def hide(cloud, scene) -> None:
    """Hide the cloud's source (no-op when already hidden by this cloud)."""
    props = cloud.cloudmatrix
    ob = props.source
    if ob is None or props.hidden_state:
        return
    props.hidden_state = json.dumps(_state(ob, scene))
    for name in RAY_VISIBILITY:
        setattr(ob, name, False)
    for vl in _layers(ob, scene):
        ob.hide_set(True, view_layer=vl)
    for ps in getattr(ob, "particle_systems", ()):
        ps.settings.render_type = "NONE"


def show(cloud, scene) -> None:
    """Give the source back the visibility it had before :func:`hide`."""
    import bpy

    props = cloud.cloudmatrix
    if not props.hidden_state:
        return
    state = json.loads(props.hidden_state)
    props.hidden_state = ""
    ob = bpy.data.objects.get(state["object"])
    if ob is None:
        return
    for name, value in state["rays"].items():
        setattr(ob, name, value)
    for vl in _layers(ob, scene):
        if vl.name in state["viewport"]:
            ob.hide_set(state["viewport"][vl.name], view_layer=vl)
    for name, render_type in state["particles"].items():
        settings = bpy.data.particles.get(name)
        if settings is not None:
            settings.render_type = render_type


def apply(cloud, scene) -> None:
    """Make the source's visibility follow the cloud's *Hide Source* setting."""
    if cloud.cloudmatrix.hide_source:
        hide(cloud, scene)
    else:
        show(cloud, scene)

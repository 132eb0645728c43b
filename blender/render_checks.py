"""Warnings about a scene's clouds that the user should see before a render: in the operator's
Info report on convert, and on the console when a render starts (``render_init`` handler)."""

from __future__ import annotations

from . import lighting, sources
from .readers import particles

NO_LIGHT = (
    "no Sun or Point light lights the clouds (none in the scene, or all off in CloudMatrix "
    "Lights or disabled in renders): they get ambient light only"
)


def no_light_warning(scene) -> str | None:
    lights, _sig = lighting.gather_lights(scene)
    return None if lights else NO_LIGHT


def unbaked_warnings(scene) -> list[str]:
    """One line per cloud whose particle source is an unbaked simulation."""
    out = []
    for cloud in lighting.clouds(scene):
        props = cloud.cloudmatrix
        src = props.source
        if src is None:
            continue
        try:
            if sources.detect_kind(src, props.source_kind) != "PARTICLES":
                continue
        except sources.SourceError:
            continue
        msg = particles.unbaked_warning(src, None, props)
        if msg:
            out.append(f"Cloud '{cloud.name}': {msg}")
    return out


def render_warnings(scene, background: bool) -> list[str]:
    """What to print when a render of ``scene`` starts (``background``: ``blender -b``)."""
    if not lighting.clouds(scene):
        return []
    out = []
    msg = no_light_warning(scene)
    if msg:
        out.append(msg)
    if background:
        out.extend(unbaked_warnings(scene))
    return out

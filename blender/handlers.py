"""Frame-change, depsgraph and load handlers (``@persistent``; registered by the add-on).

- ``frame_change_post`` (it gets the depsgraph evaluated at the new frame, so particles and VDB
  sequences are current): every cloud is brought up to date with ``lighting.update_cloud``, which
  skips clouds whose source, lights and settings did not change (a camera-only move costs hashes,
  no first pass) and reads the bake cache where valid; each cloud's ``CloudUpdate`` goes to the
  callables in :data:`FRAME_LISTENERS`. Given a render's depsgraph (the frame a render draws: F12
  and batch renders run this handler for it), each cloud's billboards hidden from the scene
  camera are then marked for the render to leave out (``culling.update_scene``). Writing the
  point attributes there is picked
  up by the render of that frame (Blender re-evaluates after post handlers); nothing here calls
  ``depsgraph.update()`` or ``view_layer.update()``.
- ``depsgraph_update_post`` (viewport only; never while rendering): when a light, the world or a
  cloud's source changed, a relight is *scheduled* on a timer (:func:`live_delay`): a relight that
  takes no longer than Live Throttle (``live_throttle``, seconds) runs on every such update
  (dragging the sun relights at every step); a slower one waits until the throttle after the
  previous one ended, so the viewport keeps drawing between slow relights. The timer runs outside depsgraph evaluation, so
  writing attributes there is safe.
- ``render_init``: prints warnings a render should not start silently with (no light counts;
  in ``-b`` an unbaked particle simulation, naming the system).
- a source hidden by a cloud that was since deleted gets its visibility back (on the next
  viewport update, through a timer; and on load: ``source_visibility.restore_unclaimed``).
- ``load_post``: moves an old file's Live Throttle from milliseconds into seconds
  (``properties.upgrade_throttle``), upgrades old node groups/materials, sets every cloud's
  modifier constants from its settings (a file from before they were modifier inputs), forgets
  cached state; ``undo_post`` / ``redo_post`` forget cached state.
"""

from __future__ import annotations

import contextlib
import time

import bpy
from bpy.app.handlers import persistent

from . import bake, culling, lighting, nodes, properties, render_checks, source_visibility, sources

_suspend = 0
_pending = False
_last_end = 0.0  # perf_counter seconds when the last live relight ended
_last_cost = 0.0  # seconds the last live relight took
_reported: set[str] = set()


@contextlib.contextmanager
def suspended():
    """Hold off the frame handler (the bake drives updates itself)."""
    global _suspend
    _suspend += 1
    try:
        yield
    finally:
        _suspend -= 1


def _rendering() -> bool:
    return bpy.app.is_job_running("RENDER")


def _report_once(msg: str) -> None:
    if msg not in _reported:
        _reported.add(msg)
        print(f"CloudMatrix: {msg}")


def update_clouds(scene, depsgraph, *, live_only: bool) -> dict:
    """Update every cloud of ``scene``: {cloud name: its ``lighting.CloudUpdate``, or the error
    message, or 'not live'}."""
    out = {}
    for cloud in lighting.clouds(scene):
        if live_only and not cloud.cloudmatrix.live:
            out[cloud.name] = "not live"
            continue
        try:
            out[cloud.name] = lighting.update_cloud(cloud, scene, depsgraph)
        except lighting.CloudError as e:
            out[cloud.name] = str(e)
            _report_once(str(e))
    return out


def outcome(update) -> str:
    """'cache', 'relit', 'skipped', 'not live' or the error of one :func:`update_clouds` value."""
    return update.outcome if isinstance(update, lighting.CloudUpdate) else update


def update_scene(scene, depsgraph, *, live_only: bool) -> dict[str, str]:
    """Update every cloud of ``scene``; returns {cloud name: :func:`outcome`}."""
    return {n: outcome(u) for n, u in update_clouds(scene, depsgraph, live_only=live_only).items()}


#: callables ``(scene, updates)`` told after each frame-change update (``updates`` as
#: :func:`update_clouds` returns them); ``tools/render.py`` logs what each frame did with one
FRAME_LISTENERS: list = []


@persistent
def on_frame_change(scene, depsgraph=None):
    if _suspend:
        return
    # In a render or in background mode every frame must be right; in the viewport `live` decides.
    interactive = not (bpy.app.background or _rendering())
    updates = update_clouds(scene, depsgraph, live_only=interactive)
    if culling.is_render(depsgraph):  # the frame a render draws: its hidden billboards
        culling.update_scene(scene, depsgraph)
    for listener in FRAME_LISTENERS:
        listener(scene, updates)


def request_update() -> None:
    """Schedule a throttled live relight (property changes, light moves)."""
    global _pending
    if _pending or bpy.app.background:
        return
    _pending = True
    bpy.app.timers.register(_timer, first_interval=0.0)


def flush_pending() -> dict:
    """Run a scheduled live relight now (what the timer does); for scripts and tests."""
    global _pending, _last_end, _last_cost
    _pending = False
    ctx = bpy.context
    scene = ctx.scene
    if scene is None:
        return {}
    t0 = time.perf_counter()
    try:
        return update_scene(scene, ctx.evaluated_depsgraph_get(), live_only=True)
    finally:
        _last_end = time.perf_counter()
        _last_cost = _last_end - t0


def live_delay(now: float, throttle_s: float, last_end: float, last_cost: float) -> float:
    """Seconds before the next live relight may run: none when the last one fitted in the
    throttle (``last_cost <= throttle_s``), so it relights on every update; otherwise the rest of
    ``throttle_s`` after the last one ended."""
    if last_cost <= throttle_s:
        return 0.0
    return max(0.0, last_end + throttle_s - now)


def _timer():
    if _rendering():
        return 0.25  # try again after the render
    scene = bpy.context.scene
    throttle = scene.cloudmatrix.live_throttle if scene else 0.1
    left = live_delay(time.perf_counter(), throttle, _last_end, _last_cost)
    if left > 0:
        return left
    flush_pending()
    for win in getattr(bpy.context.window_manager, "windows", []):
        for area in win.screen.areas:
            if area.type in {"VIEW_3D", "PROPERTIES"}:
                area.tag_redraw()
    return None


def _is_trigger(id_, sources: set[str]) -> bool:
    if isinstance(id_, (bpy.types.Light, bpy.types.World)):
        return True
    if isinstance(id_, bpy.types.Object):
        return id_.type == "LIGHT" or id_.name in sources
    return False


def _restore_hidden_sources():
    scene = bpy.context.scene
    if scene is not None:
        source_visibility.restore_unclaimed(scene)
    return None


@persistent
def on_depsgraph_update(scene, depsgraph):
    if _rendering() or _suspend:
        return
    if source_visibility.unclaimed() and not bpy.app.timers.is_registered(_restore_hidden_sources):
        bpy.app.timers.register(_restore_hidden_sources, first_interval=0.0)  # a deleted cloud
    cl = lighting.clouds(scene)
    if not cl:
        return
    bake.note_source_edits(cl, depsgraph)
    srcs = sources.trigger_names(scene, [c.cloudmatrix.source for c in cl])
    for upd in depsgraph.updates:
        if _is_trigger(upd.id.original if upd.id.is_evaluated else upd.id, srcs):
            request_update()
            return


@persistent
def on_render_init(scene, *_args):
    """Console warnings a render should not start silently with (no light; in ``-b`` an
    unbaked particle simulation)."""
    for msg in render_checks.render_warnings(scene, bpy.app.background):
        print(f"CloudMatrix WARNING: {msg}")


@persistent
def on_undo(*_args):
    """Undo/redo swaps data under the cached state: recompute on the next update."""
    lighting.forget()


@persistent
def on_load_post(*_args):
    if bpy.context.scene is not None:
        source_visibility.restore_unclaimed(bpy.context.scene)
    lighting.forget()
    lighting.STATS.clear()
    sources.clear_caches()
    _reported.clear()
    for scene in bpy.data.scenes:
        properties.upgrade_throttle(scene)
    nodes.upgrade_all()
    lighting.sync_constants()
    bake.refresh_source_fingerprints()


HANDLERS = (
    (bpy.app.handlers.frame_change_post, on_frame_change),
    (bpy.app.handlers.depsgraph_update_post, on_depsgraph_update),
    (bpy.app.handlers.load_post, on_load_post),
    (bpy.app.handlers.render_init, on_render_init),
    (bpy.app.handlers.undo_post, on_undo),
    (bpy.app.handlers.redo_post, on_undo),
)


def register() -> None:
    for lst, fn in HANDLERS:
        if fn not in lst:
            lst.append(fn)
    if request_update not in properties.ON_CHANGE:
        properties.ON_CHANGE.append(request_update)


def unregister() -> None:
    global _pending
    for lst, fn in reversed(HANDLERS):
        while fn in lst:
            lst.remove(fn)
    while request_update in properties.ON_CHANGE:
        properties.ON_CHANGE.remove(request_update)
    for fn in (_timer, _restore_hidden_sources):
        if bpy.app.timers.is_registered(fn):
            bpy.app.timers.unregister(fn)
    _pending = False

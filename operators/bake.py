"""``cloudmatrix.bake`` and ``cloudmatrix.delete_bake``: the OpenEXR cache of the active cloud, or
of every cloud in the scene (``all_clouds``), the way Blender's point caches bake and delete.

Bake is modal with a progress bar (Esc cancels, frames already written are kept); headless it runs
synchronously and prints one progress line per frame.
"""

import bpy
from bpy.props import BoolProperty, IntProperty

from ..blender import baking
from ._common import active_cloud

SAVE_FIRST = "save the .blend first, the cache is stored next to it"


def _bake_targets(context, all_clouds: bool) -> list:
    from ..blender import lighting

    if all_clouds:
        return lighting.clouds(context.scene)
    cloud = active_cloud(context)
    return [cloud] if cloud is not None else []


def bake_problem(context, all_clouds: bool = False) -> str:
    """Why a bake cannot start ('' when it can): the greyed-out button's tooltip."""
    from ..blender import bake

    clouds = _bake_targets(context, all_clouds)
    if not clouds:
        return "No cloud in the scene" if all_clouds else "Select a cloud to bake"
    for cloud in clouds:
        if not bake.cache_dir(cloud):
            return f"Bake '{cloud.name}': {SAVE_FIRST}"
    return ""


class CLOUDMATRIX_OT_bake(bpy.types.Operator):
    bl_idname = "cloudmatrix.bake"
    bl_label = "Bake Cloud"
    bl_description = (
        "Bake the cloud's lighting over its frame range to files next to the .blend, so renders "
        "read them on any machine"
    )
    bl_options = {"REGISTER"}

    frame_start: IntProperty(
        name="Start", default=-1, description="First frame; -1 for the cloud's bake range"
    )
    frame_end: IntProperty(
        name="End", default=-1, description="Last frame; -1 for the cloud's bake range"
    )
    all_clouds: BoolProperty(
        name="All Clouds",
        description="Bake every cloud in the scene, each over its own range",
        default=False,
    )

    _steps = None
    _timer = None
    _what = ""

    @classmethod
    def poll(cls, context):
        if context.scene is None:
            return False
        # poll cannot see all_clouds: it passes when any cloud could bake (execute checks again)
        problem = bake_problem(context, all_clouds=active_cloud(context) is None)
        if problem:
            cls.poll_message_set(problem)
        return not problem

    def _prepare(self, context):
        from ..blender import bake

        problem = bake_problem(context, self.all_clouds)
        if problem:
            self.report({"ERROR"}, problem)
            return None
        clouds = _bake_targets(context, self.all_clouds)
        for cloud in clouds:
            start, end = bake.bake_range(cloud, context.scene)
            if not self.all_clouds:
                start = self.frame_start if self.frame_start >= 0 else start
                end = self.frame_end if self.frame_end >= 0 else end
            if end < start:
                self.report(
                    {"ERROR"}, f"Bake '{cloud.name}': end frame {end} is before start {start}"
                )
                return None
            if cloud.cloudmatrix.source is None:
                self.report({"ERROR"}, f"Bake '{cloud.name}': its source object was deleted")
                return None
        if self.all_clouds:
            self._what = f"{len(clouds)} cloud(s)"
            return baking.bake_all_steps(context, clouds), len(clouds)
        self._what = f"'{clouds[0].name}' frames {start}-{end}"
        return baking.bake_steps(context, clouds[0], start, end), end - start + 1

    def execute(self, context):
        from ..blender import lighting

        prep = self._prepare(context)
        if prep is None:
            return {"CANCELLED"}
        steps, _n = prep
        try:
            for done, total in steps:
                print(f"CloudMatrix bake {self._what}: {done}/{total}", flush=True)
        except lighting.CloudError as e:
            self.report({"ERROR"}, f"Bake stopped: {e}")
            return {"CANCELLED"}
        self.report({"INFO"}, f"Baked {self._what}")
        return {"FINISHED"}

    def invoke(self, context, event):
        prep = self._prepare(context)
        if prep is None:
            return {"CANCELLED"}
        self._steps, _n = prep
        wm = context.window_manager
        wm.progress_begin(0, 100)
        self._timer = wm.event_timer_add(0.001, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _finish(self, context, cancelled: bool):
        wm = context.window_manager
        if self._steps is not None:
            self._steps.close()
            self._steps = None
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)
        if cancelled:
            self.report(
                {"WARNING"}, f"Bake of {self._what} cancelled; frames already written are kept"
            )
        return {"CANCELLED"} if cancelled else {"FINISHED"}

    def modal(self, context, event):
        from ..blender import lighting

        if event.type == "ESC":
            return self._finish(context, cancelled=True)
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        try:
            done, total = next(self._steps)
        except StopIteration:
            self._steps = None
            self.report({"INFO"}, f"Baked {self._what}")
            return self._finish(context, cancelled=False)
        except lighting.CloudError as e:
            self._steps = None
            self.report({"ERROR"}, f"Bake stopped: {e}")
            return self._finish(context, cancelled=True)
        context.window_manager.progress_update(100.0 * done / max(total, 1))
        if context.workspace is not None:
            context.workspace.status_text_set(f"Baking {self._what}: {done}/{total} (Esc cancels)")
        return {"RUNNING_MODAL"}


class DeleteBake:
    """What ``cloudmatrix.delete_bake`` and its old name ``cloudmatrix.clear_bake`` share."""

    bl_label = "Delete Bake"
    bl_description = "Delete the baked frames of the active cloud, or of every cloud"
    bl_options = {"REGISTER", "UNDO"}

    all_clouds: BoolProperty(
        name="All Clouds", description="Delete the bakes of every cloud in the scene", default=False
    )

    @classmethod
    def poll(cls, context):
        return context.scene is not None

    def execute(self, context):
        from ..blender import bake, lighting

        clouds = _bake_targets(context, self.all_clouds)
        if not clouds:
            self.report({"ERROR"}, "Delete Bake: no cloud selected")
            return {"CANCELLED"}
        n = sum(bake.clear(c) for c in clouds)
        for c in clouds:
            lighting.forget(c)
        self.report({"INFO"}, f"Deleted {n} baked frame(s)")
        return {"FINISHED"}


class CLOUDMATRIX_OT_delete_bake(DeleteBake, bpy.types.Operator):
    bl_idname = "cloudmatrix.delete_bake"

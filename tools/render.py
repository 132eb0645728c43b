"""Headless batch render of a CloudMatrix sample scene or of any .blend that uses the add-on.

    .venv/bin/python -m tools.render SCENE_OR_BLEND --out DIR [--frames A-B] [--samples N]
        [--engine EEVEE|CYCLES] [--size WxH] [--quick] [--bake] [--animation] [--zip EXT.zip]

SCENE_OR_BLEND is a sample scene name (``cumulus``, ``sunset``, ``weak_light``, ``animation``,
``smoke``: built from nothing and saved as ``DIR/scene/NAME.blend`` first) or a path to a .blend.
The add-on is enabled from this working tree (copied into a private user folder), or installed
from ``--zip``. Writes ``DIR/frame_####.exr`` (linear float RGBA, what the renderer computed) and
``DIR/frame_####.png`` (through the file's view transform), then ``DIR/contact_sheet.png``.
Prints one line per frame: frame, first-pass milliseconds (summed over clouds; ``cache`` when read
from the bake, ``skip`` when nothing changed: the outcomes the add-on's frame handler reports),
render seconds.

Frames are rendered one at a time (``frame_set`` + still render), the same path whether a process
renders one frame or many, so a frame rendered alone equals that frame of a range (the render-farm
case; tested). ``--animation`` instead runs one animation render, the bpy equivalent of
``blender -b FILE.blend -s A -e B -a`` (see docs/rendering.md for a caveat).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# _common sets the private Blender user folder, so it is imported before bpy (through it)
from sample_scenes import SCENES  # noqa: E402
from sample_scenes import _common as common  # noqa: E402

bpy = common.bpy

ENGINES = {"EEVEE": "BLENDER_EEVEE", "CYCLES": "CYCLES", "WORKBENCH": "BLENDER_WORKBENCH"}


def parse_frames(text: str) -> tuple[int, int]:
    parts = text.split("-") if "-" in text.lstrip("-") else [text, text]
    try:
        a, b = int(parts[0]), int(parts[-1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"--frames: expected A-B or A, got {text!r}") from None
    if b < a:
        raise argparse.ArgumentTypeError(f"--frames: end {b} is before start {a}")
    return a, b


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size: expected WxH, got {text!r}") from None
    if w < 4 or h < 4:
        raise argparse.ArgumentTypeError(f"--size: {w}x{h} is too small")
    return w, h


def build_sample(name: str, out_dir: Path, quick: bool) -> Path:
    import importlib

    module = importlib.import_module(f"sample_scenes.{name}")
    t0 = time.perf_counter()
    path = module.build(out_dir, quick=quick)
    print(f"built {name} -> {path} in {time.perf_counter() - t0:.1f} s", flush=True)
    return path


def apply_overrides(scene, args) -> None:
    r = scene.render
    if args.engine:
        r.engine = ENGINES[args.engine.upper()]
    if args.size:
        r.resolution_x, r.resolution_y = args.size
        r.resolution_percentage = 100
    if args.samples:
        scene.eevee.taa_render_samples = args.samples
        scene.cycles.samples = args.samples
    if r.engine == "CYCLES":
        scene.cycles.device = "CPU"
        scene.cycles.transparent_max_bounces = max(scene.cycles.transparent_max_bounces, 256)
        scene.cycles.max_bounces = max(scene.cycles.max_bounces, scene.cycles.transparent_max_bounces)
        scene.cycles.use_denoising = False
        scene.cycles.use_adaptive_sampling = False
        scene.cycles.seed = 0
    if args.frames:
        scene.frame_start, scene.frame_end = args.frames


def exr_settings(scene) -> None:
    im = scene.render.image_settings
    im.media_type = "IMAGE"
    im.file_format = "OPEN_EXR"
    im.color_mode = "RGBA"
    im.color_depth = "32"
    im.exr_codec = "ZIP"
    scene.render.use_file_extension = True


def exr_to_png(scene, exr: Path, png: Path) -> None:
    """Save a rendered EXR as PNG through the scene's colour management (view transform, look,
    exposure), as Blender would have written the PNG itself."""
    img = bpy.data.images.load(str(exr), check_existing=False)
    im = scene.render.image_settings
    try:
        im.file_format = "PNG"
        im.color_mode = "RGB"
        im.color_depth = "8"
        img.save_render(str(png), scene=scene)
    finally:
        bpy.data.images.remove(img)
        exr_settings(scene)


def clouds(scene) -> list:
    return [ob for ob in scene.objects if ob.type == "MESH" and ob.cloudmatrix.is_cloud]


class FirstPassLog:
    """What the add-on's frame handler did for each cloud since the last ``take()``: the
    updates it reports to ``handlers.FRAME_LISTENERS`` (a frame may update a cloud more than
    once: a relight counts over a cache read, a cache read over a skip). A context manager: it
    listens while open."""

    def __init__(self, ext, scene):
        self.handlers = ext.blender.handlers
        self.names = [c.name for c in clouds(scene)]
        self.seen: dict[str, list] = {n: [] for n in self.names}

    def __enter__(self):
        self.handlers.FRAME_LISTENERS.append(self._heard)
        return self

    def __exit__(self, *_exc):
        self.handlers.FRAME_LISTENERS.remove(self._heard)

    def _heard(self, _scene, updates: dict) -> None:
        for n, u in updates.items():
            self.seen.setdefault(n, []).append(u)

    def _part(self, n: str, updates: list) -> tuple[str, float | None]:
        """(text, first-pass ms when relit) for one cloud's updates since the last take."""
        outcomes = [self.handlers.outcome(u) for u in updates]
        relit = [u for u in updates if self.handlers.outcome(u) == "relit"]
        if relit:
            ms = sum(u.first_pass_ms for u in relit)
            return f"{n}: {len(relit[-1].arrays['P'])} metaballs {ms:.0f} ms", ms
        if "cache" in outcomes:
            return f"{n}: cache", None
        errors = [o for o in outcomes if o not in ("skipped", "not live")]
        return (f"{n}: ERROR {errors[-1]}" if errors else f"{n}: skip"), None

    def take(self) -> tuple[str, list[str]]:
        total, parts, any_relit = 0.0, [], False
        for n in self.names:
            text, ms = self._part(n, self.seen.get(n, []))
            parts.append(text)
            if ms is not None:
                any_relit, total = True, total + ms
        self.seen = {n: [] for n in self.names}
        if any_relit:
            head = f"{total:7.0f} ms"
        elif all(p.endswith(": cache") for p in parts) and parts:
            head = "  cache   "
        else:
            head = "   skip   "
        return head, parts


def render_frames(scene, ext, out: Path, frames: range) -> list[dict]:
    """One still render per frame (frame_set, then render): the same code path for one frame or
    many, which is what makes a farm's one-frame-per-process renders equal a local range."""
    rows = []
    with FirstPassLog(ext, scene) as log:
        for f in frames:
            t0 = time.perf_counter()
            scene.frame_set(f)
            t1 = time.perf_counter()
            exr = out / f"frame_{f:04d}.exr"
            scene.render.filepath = str(exr.with_suffix(""))
            bpy.ops.render.render(write_still=True)
            t2 = time.perf_counter()
            head, parts = log.take()
            exr_to_png(scene, exr, exr.with_suffix(".png"))
            rows.append(dict(frame=f, first_pass=head.strip(), update_s=t1 - t0,
                             render_s=t2 - t1))
            print(f"frame {f:4d} | first pass {head} | render {t2 - t1:6.2f} s | "
                  f"update {t1 - t0:5.2f} s | {'; '.join(parts)}", flush=True)
    return rows


def render_animation(scene, ext, out: Path, frames: range) -> list[dict]:
    """One animation render (``bpy.ops.render.render(animation=True)``, as ``blender -a``)."""
    log = FirstPassLog(ext, scene)
    rows, t = [], {}

    def pre(scene_, *_a):
        t["start"] = time.perf_counter()

    def post(scene_, *_a):
        f = scene_.frame_current
        head, parts = log.take()
        dt = time.perf_counter() - t.get("start", time.perf_counter())
        rows.append(dict(frame=f, first_pass=head.strip(), render_s=dt))
        print(f"frame {f:4d} | first pass {head} | render {dt:6.2f} s | {'; '.join(parts)}",
              flush=True)

    scene.frame_start, scene.frame_end = frames.start, frames.stop - 1
    scene.render.filepath = str(out / "frame_####")
    hs = bpy.app.handlers
    hs.render_pre.append(pre)
    hs.render_post.append(post)
    try:
        with log:
            bpy.ops.render.render(animation=True)
    finally:
        hs.render_pre.remove(pre)
        hs.render_post.remove(post)
    for f in frames:
        exr = out / f"frame_{f:04d}.exr"
        exr_to_png(scene, exr, exr.with_suffix(".png"))
    return rows


def pin_budget(scene, ext, frame: int) -> list[str]:
    """Re-resolve, at one fixed frame, the metaball budget of clouds whose budget inputs changed.

    The add-on resolves a cloud's budget lazily, on the first update after its inputs change (a
    ``--size`` override changes the render resolution, one of them). Resolving is a function of
    the measurement stored on the cloud, whatever the frame (``sources.resolve``), except where
    that measurement is missing or stale (a file from before it was stored, a source setting
    changed since): then the source is measured again at the frame that resolves. Resolving at the
    file's first frame, before any frame renders, makes every farm process, each starting on its
    own frame, measure at the same frame and agree.
    """
    sources = ext.blender.sources
    stale = [c.name for c in clouds(scene)
             if c.cloudmatrix.resolved_for != sources.resolve_signature(c.cloudmatrix, scene)]
    if stale:
        scene.frame_set(frame)  # the add-on's frame handler re-resolves them here
    return stale


def bake_all(scene, frames: range) -> None:
    for cloud in clouds(scene):
        with bpy.context.temp_override(active_object=cloud, object=cloud,
                                       selected_objects=[cloud]):
            res = bpy.ops.cloudmatrix.bake(frame_start=frames.start, frame_end=frames.stop - 1)
        if res != {"FINISHED"}:
            raise SystemExit(f"bake of {cloud.name} failed: {res}")
    bpy.ops.wm.save_mainfile()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("target", help=f"sample scene ({', '.join(SCENES)}) or a .blend file")
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    ap.add_argument("--frames", type=parse_frames, help="A-B or A (default: the file's range)")
    ap.add_argument("--samples", type=int, help="render samples (EEVEE TAA / Cycles)")
    ap.add_argument("--engine", type=str.upper, choices=sorted(ENGINES), help="render engine")
    ap.add_argument("--size", type=parse_size, help="WxH pixels")
    ap.add_argument("--quick", action="store_true",
                    help="sample scenes only: few metaballs and a tiny image (tests)")
    ap.add_argument("--bake", action="store_true",
                    help="bake every cloud's lighting for the frames first (next to the .blend)")
    ap.add_argument("--animation", action="store_true",
                    help="one animation render (blender -a) instead of one still per frame")
    ap.add_argument("--zip", help="install this extension zip instead of the working tree's code")
    ap.add_argument("--no-sheet", action="store_true", help="no contact sheet")
    args = ap.parse_args(argv)

    t_start = time.perf_counter()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    ext = common.ensure_addon(args.zip)
    target = args.target
    if target in SCENES:
        blend = build_sample(target, out / "scene", args.quick)
    else:
        blend = Path(target).resolve()
        if not blend.is_file():
            raise SystemExit(f"not a sample scene ({', '.join(SCENES)}) nor a file: {target}")
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    scene = bpy.context.scene
    ref_frame = scene.frame_start  # the file's own first frame, before --frames
    apply_overrides(scene, args)
    stale = pin_budget(scene, ext, ref_frame)
    if stale:
        print(f"budget of {', '.join(stale)} re-resolved at frame {ref_frame} for the new "
              "settings", flush=True)
    exr_settings(scene)
    frames = range(scene.frame_start, scene.frame_end + 1)
    r = scene.render
    names = [f"{c.name} ({len(c.data.vertices)} metaballs)" for c in clouds(scene)]
    print(f"rendering {blend.name}: frames {frames.start}-{frames.stop - 1}, {r.engine}, "
          f"{r.resolution_x}x{r.resolution_y}, "
          f"{scene.eevee.taa_render_samples if r.engine == 'BLENDER_EEVEE' else scene.cycles.samples}"
          f" samples, clouds: {', '.join(names) or 'none'}", flush=True)
    if not names:
        print("warning: no CloudMatrix cloud in this file", flush=True)
    if args.bake:
        t0 = time.perf_counter()
        bake_all(scene, frames)
        print(f"baked {len(names)} cloud(s) in {time.perf_counter() - t0:.1f} s", flush=True)
    t0 = time.perf_counter()
    rows = (render_animation if args.animation else render_frames)(scene, ext, out, frames)
    t_render = time.perf_counter() - t0
    if not args.no_sheet:
        from tools.contact_sheet import make_sheet

        sheet = make_sheet([out / f"frame_{f:04d}.png" for f in frames], out / "contact_sheet.png")
        print(f"contact sheet: {sheet}")
    n = max(len(rows), 1)
    print(f"done: {len(rows)} frame(s) in {t_render:.1f} s ({t_render / n:.2f} s a frame), "
          f"{time.perf_counter() - t_start:.1f} s in all; frames in {out}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

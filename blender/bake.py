"""OpenEXR bake cache: one file per cloud and frame, next to the .blend (relative ``//`` folder).

A file holds every per-point array that a render needs (positions and the ``nodes.POINT_*``
attributes; the per-cloud constants are modifier inputs, set from the cloud's settings) as
uncompressed (``COMPRESSION``) float32 channels of a ``H x W`` scanline image
(``W = min(N, 4096)``), plus header attributes ``cloudmatrix_count`` (N),
``cloudmatrix_signature`` and ``cloudmatrix_version``.

A frame's file is *valid* when its signature equals the signature of the cloud's current settings,
lights and ambient at that frame (``lighting.frame_signature``); then a render loads it instead of
sampling the source and running the first pass, so any frame renders the same in any process on any
machine that has the .blend and its cache folder. Source edits after a bake are not detected: bake
again (or clear the bake). A file of another format version is never read: the frame is lit live
and the problem is reported (printed once, and in the cloud's status) until it is baked again.
"""

from __future__ import annotations

import os
import re

import bpy
import numpy as np

from . import nodes

#: 2: the split phase model's channels (cm_split, cm_g_*, cm_diffuse_gain, cm_direct.*)
#: 3: no per-cloud constants (cm_albedo, cm_phase, cm_split, cm_g_*, cm_diffuse_gain): 17 channels
FORMAT_VERSION = 3
WIDTH = 4096
CHANNELS = (
    [("P", i) for i in range(3)]
    + [(n, None) for n in nodes.POINT_FLOATS]
    + [(n, i) for n in nodes.POINT_VECTORS for i in range(3)]
)
_AXES = "xyz"
#: Uncompressed: a 24 000-metaball frame is 1.6 MiB (68 bytes a metaball) and reads in about 1 ms;
#: ZIP halved the file but its decoding took 19-24 ms, a tenth of a relight on its own (measured
#: with benchmarks/bench_relight.py's cloud). Any compression reads back: it is in the header.
COMPRESSION = "NO_COMPRESSION"
#: cloud name -> why its cache was not read at the last frame that had a file (a stale format)
PROBLEMS: dict[str, str] = {}
_printed: set[str] = set()


def _channel_name(name: str, i: int | None) -> str:
    return name if i is None else f"{name}.{_AXES[i]}"


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "cloud"


def cache_dir(cloud) -> str:
    """Absolute cache folder ('' when the .blend is unsaved and the folder is relative)."""
    d = cloud.cloudmatrix.cache_dir or "//cloudmatrix_cache/"
    if d.startswith("//") and not bpy.data.filepath:
        return ""
    return bpy.path.abspath(d)


def frame_path(cloud, frame: int) -> str:
    d = cache_dir(cloud)
    return os.path.join(d, f"{_safe(cloud.name)}_{frame:05d}.exr") if d else ""


def write_frame(cloud, frame: int, arrays: dict, signature: str) -> str:
    import OpenEXR

    n = len(arrays["P"])
    w = max(1, min(n, WIDTH))
    h = max(1, -(-n // w))
    chans = {}
    for name, i in CHANNELS:
        a = np.asarray(arrays[name], np.float32)
        col = a if i is None else a.reshape(n, 3)[:, i]
        img = np.zeros(w * h, np.float32)
        img[:n] = col.ravel()
        chans[_channel_name(name, i)] = img.reshape(h, w)
    header = {
        "compression": getattr(OpenEXR, COMPRESSION),
        "type": OpenEXR.scanlineimage,
        "cloudmatrix_count": int(n),
        "cloudmatrix_signature": signature,
        "cloudmatrix_version": FORMAT_VERSION,
    }
    path = frame_path(cloud, frame)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp.exr"
    OpenEXR.File(header, chans).write(tmp)
    os.replace(tmp, path)
    return path


def read_frame(cloud, frame: int, signature: str) -> dict | None:
    """Arrays of a valid cached frame, or None (no file, other signature, unreadable)."""
    props = cloud.cloudmatrix
    if props.baked_end < props.baked_start or not (props.baked_start <= frame <= props.baked_end):
        return None
    path = frame_path(cloud, frame)
    if not path or not os.path.isfile(path):
        return None
    import OpenEXR

    try:
        f = OpenEXR.File(path)
        hdr = f.header()
        version = hdr.get("cloudmatrix_version")
        if version != FORMAT_VERSION:
            _stale(cloud, frame, path, version)
            return None
        if hdr.get("cloudmatrix_signature") != signature:
            return None
        n = int(hdr["cloudmatrix_count"])
        ch = f.channels()
        out = {}
        for name, i in CHANNELS:
            col = np.asarray(ch[_channel_name(name, i)].pixels, np.float32).ravel()[:n]
            if i is None:
                out[name] = col
            else:
                out.setdefault(name, np.zeros((n, 3), np.float32))[:, i] = col
    except (OSError, KeyError, RuntimeError, ValueError) as e:
        print(f"CloudMatrix: cannot read cache {path}: {e}")
        return None
    return out


def _stale(cloud, frame: int, path: str, version) -> None:
    msg = (
        f"baked frame {frame} is cache format {version}, this version reads {FORMAT_VERSION}: "
        "lit live; bake again (or clear the bake)"
    )
    PROBLEMS[cloud.name] = msg
    if path not in _printed:
        _printed.add(path)
        print(f"CloudMatrix: cloud '{cloud.name}': {msg} ({path})")


def clear(cloud) -> int:
    """Delete this cloud's cached frames (only files this module names); returns how many."""
    d = cache_dir(cloud)
    removed = 0
    if d and os.path.isdir(d):
        pat = re.compile(re.escape(_safe(cloud.name)) + r"_\d{5}\.exr$")
        for fn in os.listdir(d):
            if pat.match(fn):
                os.remove(os.path.join(d, fn))
                removed += 1
        if not os.listdir(d):
            os.rmdir(d)
    props = cloud.cloudmatrix
    props.baked_start, props.baked_end = 0, -1
    return removed


def bake_steps(context, cloud, start: int, end: int):
    """Generator: bake frames ``start..end`` one per step, yielding (done, total).

    Each step sets the frame (the frame handler is held off), updates the cloud live and writes its
    file; closing the generator early (cancel) keeps the frames already written and marks the
    baked range up to the last complete frame. The original frame is restored at the end.
    """
    from . import handlers, lighting

    scene = context.scene
    props = cloud.cloudmatrix
    old_frame = scene.frame_current
    total = end - start + 1
    clear(cloud)
    done_end = start - 1
    try:
        with handlers.suspended():
            for i, frame in enumerate(range(start, end + 1)):
                scene.frame_set(frame)
                dg = context.evaluated_depsgraph_get()
                lighting.update_cloud(cloud, scene, dg, force=True, use_cache=False)
                _l, _a, sig = lighting.frame_signature(cloud, scene, dg)
                write_frame(cloud, frame, lighting.read_cloud(cloud), sig)
                done_end = frame
                yield i + 1, total
    finally:
        props.baked_start, props.baked_end = start, done_end
        scene.frame_set(old_frame)

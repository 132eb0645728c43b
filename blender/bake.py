"""OpenEXR bake cache: one file per cloud and frame, next to the .blend (relative ``//`` folder).

A file holds every per-point array that a render needs (``co``, the positions in the cloud's own
space as its mesh holds them, and the ``nodes.POINT_*`` attributes; the per-cloud constants are
modifier inputs, set from the cloud's settings) as uncompressed (``COMPRESSION``) float32
channels of one scanline of ``3N`` pixels: each channel is one array flat, as ``foreach_set``
takes it (a vector's x, y, z interleaved; a float's N values, then zeros), plus header attributes
``cloudmatrix_count`` (N), ``cloudmatrix_signature``, ``cloudmatrix_version`` and
``cloudmatrix_nodes`` (the node tree version it was baked for: another is reported like another
format); and where the bake had a camera, the packs the node group stored for the material
(``nodes.PACKS``, RGBA as :func:`view_packs` reads them) with the view they were made for
(``cloudmatrix_view``), in a second part (``PACKS_PART``) of one scanline of ``4N`` pixels:
each pack one channel, its 4N values flat. Read back, the group keeps them while the view is that one instead of evaluating its
near fade and shading formula again. One scanline a part, uncompressed, is one block of the
file a part, each channel's values contiguous in it: a read maps the file (:func:`_map`) and each
array is a view of it (:func:`_channels`; a file laid out otherwise is read by OpenEXR), the
header parsed by OpenEXR once per path while the file begins with the same bytes (:func:`_head`).

A frame's file is *valid* when its signature equals the signature of the cloud's current settings,
lights and ambient at that frame (``lighting.frame_signature``); then a render loads it instead of
sampling the source and running the first pass, so any frame renders the same in any process on any
machine that has the .blend and its cache folder. Source edits after a bake do not change the
signature: they mark the bake stale (:func:`stale_reason`, shown in the panels); bake again or
delete the bake. A file of another format version is never read: the frame is
lit live and the problem is reported (printed once, and in the cloud's status) until it is baked again.

This module is the format and its bookkeeping only; ``lighting.update_cloud`` reads it, and
``baking`` (above lighting and the handlers) drives a bake frame by frame.
"""

from __future__ import annotations

import hashlib
import mmap
import os
import re

import bpy
import numpy as np

from . import nodes
from .readers import is_animated

#: 2: the split phase model's channels (cm_split, cm_g_*, cm_diffuse_gain, cm_direct.*)
#: 3: no per-cloud constants (cm_albedo, cm_phase, cm_split, cm_g_*, cm_diffuse_gain): 17 channels
#: 4: cm_light_grad (the log-light gradient a billboard shades with): 20 channels
#: 5: multiple scattering's cm_beam_extra, cm_scattered, cm_scattered_flux: 29 channels
#: 6: each vector one three-channel group (``name.R/G/B``, read back as one (N, 3) array: a
#:    baked frame's read 2.5 ms against 6 ms at 22 000 metaballs); the same 29 channels
#: 7: the same channels; the multiple-scattering solve gives each separate cloud its own grid
#:    (``multiple_scattering.pieces``), so a version-6 file of a cloudscape holds the old,
#:    too bright scattered light: lit live and reported, like any other version
#: 8: positions in the cloud's space (``co``, as the mesh holds them: were world ``P``, moved
#:    into it on every read), each array one channel, flat (were (H, W) images, the vectors
#:    three-channel groups): a baked frame's read + write 3.1 ms against 4.6-5.4 (23 000
#:    metaballs, load ~8)
#: 9: cm_beam_grad (the gradient the multiple-scattering model's beam ramps with): 35 channels
#: 10: the packs the group stored at the bake (``nodes.PACKS``, RGBA, two channels each) and the
#:     view they were made for (header ``cloudmatrix_view``): the group keeps them where the
#:     view is the same (nodes version 16); 18 channels
#: 11: the packs in a second part of H x 4K pixels, one channel each (were two channels of the
#:     H x 3K part, ``name`` and ``name_rest``: 6 channels read and 3 arrays joined on a read);
#:     COLOUR_PACK's alpha is the shape's size the instances' scale reads (nodes version 17)
#: 12: one scanline a part (were rows of 4096 metaballs), so each channel's values lie contiguous
#:     in the file and a read is one ``numpy.fromfile`` (:func:`_file_channels`), the header
#:     padded (``PAD_KEY``) so the values are 4-byte aligned
#: 13: cm_peak_grad (the gradient the multiple-scattering model's forward peak ramps with: 35
#:     channels in the points' part, 32 before; format 9's 35 counted wrong) and the peak
#:     colour's pack (``nodes.PEAK_PACK``: 4 packs; nodes version 21)
FORMAT_VERSION = 13
#: header key of the node tree version (``nodes.VERSION``) a frame was baked for: its packs are
#: what that tree computed, so a file of another tree version is reported, never read
NODES_KEY = "cloudmatrix_nodes"
#: the header attribute of the view the packs were made for: the camera's location in the
#: cloud's space and the cloud's XYZ Euler angles, six numbers comma-separated
VIEW_KEY = "cloudmatrix_view"
#: the name of the file's second part: the packs, H x 4K pixels (an EXR part has one pixel size
#: for all its channels, so RGBA fits exactly only a part of its own)
PACKS_PART = "packs"
#: a header attribute whose length puts the file's pixel data on a 4-byte boundary (numpy and
#: ``foreach_set`` take float32 arrays at aligned addresses only: an unaligned view went item by
#: item in ``foreach_set``, 300x slower, and read wrong values)
PAD_KEY = "cloudmatrix_pad"
CHANNELS = (
    [("co", i) for i in range(3)]
    + [(n, None) for n in nodes.POINT_FLOATS]
    + [(n, i) for n in nodes.POINT_VECTORS for i in range(3)]
)
_AXES = "xyz"
#: Uncompressed: a 24 000-metaball frame was 1.6 MiB at format 3 (68 bytes a metaball; 116 at
#: format 5: 2.7 MiB) and read in about 1 ms;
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


def _layout(channels):
    """The file's channels for ``channels`` ((name, component or None) pairs, :data:`CHANNELS`):
    (file key, name, components) with components None for a float; a vector whose three
    components are all listed is one channel ``name`` (x, y, z interleaved), one listed alone a
    channel ``name.x``."""
    parts: dict[str, list] = {}
    for name, i in channels:
        parts.setdefault(name, []).append(i)
    out = []
    for name, comps in parts.items():
        if comps == [None]:
            out.append((name, name, None))
        elif sorted(comps) == [0, 1, 2]:
            out.append((name, name, (0, 1, 2)))
        else:
            out += [(_channel_name(name, i), name, (i,)) for i in comps]
    return out


def write_frame(cloud, frame: int, arrays: dict, signature: str) -> str:
    """Write ``arrays`` (``co`` and the point attributes, as :func:`lighting.write_cloud` leaves
    them) as ``cloud``'s ``frame``; returns the file's path."""
    n = len(arrays["co"])
    k = max(1, n)
    chans = {}
    view = arrays.get("view")
    for key, name, comps in _layout(CHANNELS):
        a = np.asarray(arrays[name], np.float32)
        flat = a.reshape(n) if comps is None else a.reshape(n, 3)[:, comps].ravel()
        img = np.zeros(3 * k, np.float32)
        img[: flat.size] = flat
        chans[key] = img.reshape(1, 3 * k)
    header = {
        "cloudmatrix_count": int(n),
        "cloudmatrix_signature": signature,
        "cloudmatrix_version": FORMAT_VERSION,
        NODES_KEY: nodes.VERSION,
    }
    packs = None
    if view is not None:
        header[VIEW_KEY] = ",".join(repr(float(v)) for v in view)
        packs = {name: np.asarray(arrays[name], np.float32).reshape(1, 4 * n)
                 for name in nodes.PACKS}  # 4N values flat, as foreach_set takes them
    path = frame_path(cloud, frame)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp.exr"
    pad, blocks = 4, sum(_block_sizes(chans, packs))
    for _try in range(2):  # the pad's length moves the pixel data by as many bytes
        header[PAD_KEY] = "-" * pad
        _exr(header, dict(chans), packs and dict(packs), k).write(tmp)
        offset = os.path.getsize(tmp) - blocks
        if offset % 4 == 0:
            break
        pad += -offset % 4
    if offset % 4:
        raise RuntimeError(f"cache {path}: pixel data at offset {offset}, not 4-byte aligned")
    os.replace(tmp, path)
    return path


def _exr(header, chans, packs, k: int):
    """The OpenEXR file of :func:`write_frame`: the points' part and, with ``packs``, theirs
    (OpenEXR.Part turns the dicts' arrays into its channels)."""
    import OpenEXR

    # the parts of a file share its display window (the data windows are the pixels)
    common = {
        "compression": getattr(OpenEXR, COMPRESSION),
        "type": OpenEXR.scanlineimage,
        "displayWindow": (np.array([0, 0], np.int32), np.array([3 * k - 1, 0], np.int32)),
    }
    parts = [OpenEXR.Part({**common, **header}, chans, name="points")]
    if packs is not None:
        parts.append(OpenEXR.Part(common, packs, name=PACKS_PART))
    return OpenEXR.File(parts)


def _block_prefix(parts: int) -> int:
    """Bytes before a block's values in a file of ``parts`` parts: its part number (only where
    there are several), its y and its size, int32 each."""
    return 12 if parts > 1 else 8


def _block_sizes(*parts_channels):
    """Bytes of each part's one block (:func:`_block_prefix`, then each channel's float32
    values)."""
    parts = [c for c in parts_channels if c is not None]
    return [_block_prefix(len(parts)) + sum(a.nbytes for a in c.values()) for c in parts]


def read_frame(cloud, frame: int, signature: str) -> dict | None:
    """Arrays of a valid cached frame (``co`` and the point attributes: what
    :func:`lighting.write_cloud` takes), or None (no file, other signature, unreadable)."""
    props = cloud.cloudmatrix
    if props.baked_end < props.baked_start or not (props.baked_start <= frame <= props.baked_end):
        return None
    path = frame_path(cloud, frame)
    if not path or not os.path.isfile(path):
        return None
    try:
        data = _map(path)
        head = _head(path, data)
        version, drawn_by = head.get("cloudmatrix_version"), head.get(NODES_KEY)
        if version != FORMAT_VERSION or drawn_by != nodes.VERSION:
            _stale(cloud, frame, path, version, drawn_by)
            return None
        if head.get("cloudmatrix_signature") != signature:
            return None
        n = int(head["cloudmatrix_count"])
        ch = _channels(data, head["layout"]) or _exr_channels(path)
        out = {}
        view = head.get(VIEW_KEY)
        if view is not None:
            out.update(_packs(ch, n, view))
        for key, name, comps in _layout(CHANNELS):  # views of what the file read, no copies
            width = 1 if comps is None else len(comps)
            pixels = ch[key]
            if pixels.size < n * width:
                raise ValueError(f"channel {key}: {pixels.size} values for {n} metaballs")
            out[name] = pixels[: n * width] if comps is None else pixels[: n * width].reshape(n, width)
    except (OSError, KeyError, RuntimeError, ValueError) as e:
        print(f"CloudMatrix: cannot read cache {path}: {e}")
        return None
    return out


def _map(path: str) -> np.ndarray:
    """The file's bytes, mapped read-only (no copy: the arrays read from it are views of the
    page cache; a bake replaces a file, never rewrites it in place). ValueError when empty.
    Windows cannot replace a mapped file (a bake while a read's arrays live): a copy there."""
    if os.name == "nt":
        return np.fromfile(path, np.uint8)
    with open(path, "rb") as f:
        return np.frombuffer(mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ), np.uint8)


#: the header :func:`read_frame` uses, kept per path with the bytes it was parsed from (the
#: parts' headers, up to the offset table), so a file of the same size beginning with the same
#: bytes is not parsed again (OpenEXR's header read: ~0.25 ms a frame)
_HEADS: dict[str, tuple[bytes, dict]] = {}
#: at most this many paths kept (a few KB each), then forgotten all at once
HEADS_KEPT = 4096
_HEAD_KEYS = ("cloudmatrix_version", NODES_KEY, "cloudmatrix_signature", "cloudmatrix_count",
              VIEW_KEY)


def _head(path: str, data: np.ndarray) -> dict:
    """The first part's ``cloudmatrix_*`` header values of the file whose bytes are ``data``,
    and under ``layout`` its :func:`_fast_layout` (None: read it with OpenEXR)."""
    kept = _HEADS.get(path)
    if kept is not None:
        prefix, head = kept
        if data.size == head["size"] and data[: len(prefix)].tobytes() == prefix:
            return head
    import OpenEXR

    f = OpenEXR.File(path, header_only=True)
    hdr = f.header()
    head = {k: hdr[k] for k in _HEAD_KEYS if k in hdr}
    head.update(size=data.size, layout=_fast_layout([p.header for p in f.parts], data.size))
    if head["layout"] is not None:  # its header ends where its pixel data begins
        if len(_HEADS) >= HEADS_KEPT:
            _HEADS.clear()
        start, table = head["layout"][:2]
        _HEADS[path] = (data[: start - len(table)].tobytes(), head)
    return head


def _exr_channels(path: str) -> dict:
    """Every part's channels as flat float32 arrays, read by OpenEXR (any layout, any
    compression; separate channels: no grouping into RGB images, 0.8 ms at 23 000)."""
    import OpenEXR

    f = OpenEXR.File(path, separate_channels=True)
    return {k: np.asarray(c.pixels, np.float32).ravel() for p in f.parts
            for k, c in p.channels.items()}


def _fast_layout(headers, size: int):
    """Where a file of ``size`` bytes with these part headers has its blocks, where it is laid
    out as :func:`write_frame` writes it (uncompressed scanlines, one a part, at aligned
    offsets, at the end of the file): (offset of the first block, the offset table's bytes,
    [(block offset, its first bytes: part number, y and size, width, channel names in the
    block's order, block bytes)] a part), or None."""
    import OpenEXR

    prefix, parts = _block_prefix(len(headers)), []
    for h in headers:
        (x0, y0), (x1, y1) = h["dataWindow"]
        chans = h["channels"]
        if (h["compression"] != OpenEXR.NO_COMPRESSION or h["type"] != OpenEXR.scanlineimage
                or y0 != y1 or any(c.xSampling != 1 or c.ySampling != 1 for c in chans)):
            return None
        w, names = int(x1 - x0 + 1), sorted(c.name for c in chans)  # OpenEXR sorts by name
        parts.append((w, names, prefix + 4 * w * len(names), int(y0)))
    start = size - sum(p[2] for p in parts)
    if start % 4 or start < 8 * len(headers) + 8:
        return None
    blocks, at = [], start
    for i, (w, names, block, y) in enumerate(parts):
        head = np.array([i] * (prefix == 12) + [y, block - prefix], "<i4").tobytes()
        blocks.append((at, head, w, names, block))
        at += block
    return start, np.array([b[0] for b in blocks], "<u8").tobytes(), blocks


def _channels(data: np.ndarray, layout) -> dict | None:
    """Every part's channels as float32 views of ``data`` at its :func:`_fast_layout`: the
    blocks where the offset table before them says, each with its own part, y and size. None
    where anything differs (then :func:`_exr_channels` reads it)."""
    if layout is None:
        return None
    start, table, blocks = layout
    if data[start - len(table): start].tobytes() != table:
        return None
    out = {}
    for at, head, w, names, size in blocks:
        if data[at: at + len(head)].tobytes() != head:
            return None
        values = data[at + len(head): at + size].view("<f4")
        out.update({name: values[j * w: (j + 1) * w] for j, name in enumerate(names)})
    return out


def _file_channels(path: str) -> dict | None:
    """:func:`_channels` of the file at ``path`` (its header parsed by OpenEXR)."""
    import OpenEXR

    data = _map(path)
    headers = [p.header for p in OpenEXR.File(path, header_only=True).parts]
    return _channels(data, _fast_layout(headers, data.size))


def _packs(ch, n: int, view) -> dict:
    """A baked frame's ``view`` (6 numbers) and ``nodes.PACKS`` (N, 4) from its channels."""
    out = {"view": np.array([float(v) for v in str(view).split(",")], np.float64)}
    if out["view"].shape != (6,):
        raise ValueError(f"{VIEW_KEY}: {view!r}")
    for name in nodes.PACKS:  # views of what the file read, no copies
        pixels = ch[name]
        if pixels.size < 4 * n:
            raise ValueError(f"pack {name}: {pixels.size} values for {n} metaballs")
        out[name] = pixels[: 4 * n].reshape(n, 4)
    return out


def view_packs(cloud, depsgraph, scene) -> dict:
    """What the group stored on the cloud's points for the material, read from its evaluated
    instances (one a point, in order): ``nodes.PACKS`` (N, 4) RGBA, with ``view``, the view
    they were made for (the camera's location in the cloud's
    space, as the group's Object Info gives it, and the cloud's XYZ Euler angles: 6 numbers).
    {} without a scene camera, points or packs."""
    cam, n = scene.camera, len(cloud.data.vertices)
    if cam is None or not n:
        return {}
    ev = cloud.evaluated_get(depsgraph)
    geometry = ev.evaluated_geometry()  # kept while read: the point cloud lives in it
    pc = geometry.instances_pointcloud()
    if pc is None or len(pc.points) != n or not all(k in pc.attributes for k in nodes.PACKS):
        return {}
    out = {}
    for name in nodes.PACKS:
        rgba = np.zeros(4 * n, np.float32)
        pc.attributes[name].data.foreach_get("color", rgba)
        out[name] = rgba.reshape(n, 4)
    m = ev.matrix_world
    camera = (m.inverted_safe() @ cam.evaluated_get(depsgraph).matrix_world).translation
    out["view"] = np.array([*camera, *m.to_3x3().normalized().to_euler("XYZ")], np.float64)
    return out


def _stale(cloud, frame: int, path: str, version, drawn_by=None) -> None:
    if version != FORMAT_VERSION:
        what = f"is cache format {version}, this version reads {FORMAT_VERSION}"
    else:  # the packs (and the formula's inputs) are the node tree's of the bake
        what = f"was baked for node tree version {drawn_by}, this version draws {nodes.VERSION}"
    msg = f"baked frame {frame} {what}: lit live; bake again (or clear the bake)"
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
    props.baked_settings, props.baked_source, props.bake_stale = "", "", False
    return removed


# --------------------------------------------------------------------------- what a bake was made from

#: settings a cloud saved before Density does not use: left out of its digest, so a bake made
#: before they existed is not marked stale by them
OPTICS_V1 = frozenset({"optics_version", "density", "color"})
#: cloud settings that do not change what a bake holds (the rest, present and future, do)
NOT_BAKED = frozenset(
    {
        "rna_type",
        "name",
        "use_light",
        "live",
        "hide_source",
        "cache_dir",
        "bake_start",
        "bake_end",
        "use_scene_range",
        "baked_start",
        "baked_end",
        "baked_settings",
        "baked_source",
        "bake_stale",
    }
)


def is_baked(cloud) -> bool:
    props = cloud.cloudmatrix
    return props.baked_end >= props.baked_start


def bake_range(cloud, scene) -> tuple[int, int]:
    """The frames a bake of ``cloud`` covers: the scene's range or the cloud's own."""
    props = cloud.cloudmatrix
    if props.use_scene_range:
        return scene.frame_start, scene.frame_end
    return props.bake_start, props.bake_end


def _value(v):
    if isinstance(v, float):
        return round(v, 6)
    if isinstance(v, (set, frozenset)):
        return tuple(sorted(v))  # enum flags: sorted, so the hash is the same in any process
    if isinstance(v, bpy.types.ID):
        return v.name
    if hasattr(v, "__len__") and not isinstance(v, str):
        return tuple(_value(x) for x in v)
    return v


def settings_digest(cloud, scene) -> str:
    """Hash of what a bake was made from, frame-independent: every cloud setting but
    :data:`NOT_BAKED`, the sky settings, and which lights count (not where they are: an animated
    light moves, and the frame signature already keeps a moved light's frames from the cache)."""
    props = cloud.cloudmatrix
    vals = [(k, _value(getattr(props, k))) for k in sorted(props.bl_rna.properties.keys())]
    skip = NOT_BAKED if props.optics_version else NOT_BAKED | OPTICS_V1
    vals = [kv for kv in vals if kv[0] not in skip]
    sp = scene.cloudmatrix
    vals.append(("sky", sp.ambient_mode, _value(sp.ambient_color), _value(sp.ambient_strength)))
    lights = sorted(
        (ob.name, ob.data.type)
        for ob in scene.objects
        if ob.type == "LIGHT" and ob.cloudmatrix.use_light and not ob.hide_render
    )
    vals.append(("lights", tuple(lights)))
    return hashlib.blake2b(repr(vals).encode(), digest_size=12).hexdigest()


def stale_reason(cloud, scene) -> str:
    """Why the cloud's bake no longer matches it ('' when it matches or there is no bake)."""
    props = cloud.cloudmatrix
    if not is_baked(cloud):
        return ""
    if props.bake_stale:
        return "the source changed after the bake"
    if props.baked_settings and props.baked_settings != settings_digest(cloud, scene):
        return "settings or lights changed after the bake"
    return ""


#: RNA properties that only change what the editors show, not what a source gives a cloud
_VIEW_ONLY = frozenset(
    {"select", "hide", "show_viewport", "show_in_editmode", "show_on_cage", "show_expanded"}
    | {"is_active", "rna_type"}
)


def _rna_values(struct) -> tuple:
    """The plain (number, string, enum, bool) settings of an RNA struct, e.g. particle settings,
    without the ID's own bookkeeping (users, tags) and :data:`_VIEW_ONLY`."""
    skip = _VIEW_ONLY | set(bpy.types.ID.bl_rna.properties.keys())
    out = []
    for p in struct.bl_rna.properties:
        if p.type in {"POINTER", "COLLECTION"} or p.identifier in skip:
            continue
        out.append((p.identifier, _value(getattr(struct, p.identifier))))
    return tuple(out)


def _array_hash(collection, attr: str, width: int) -> str:
    a = np.zeros(len(collection) * width, np.float32)
    if len(a):
        collection.foreach_get(attr, a)
    return hashlib.blake2b(a.tobytes(), digest_size=8).hexdigest()


def source_fingerprint(src) -> str:
    """Hash of what the user can edit in a source (its own data, not the frame's evaluation):
    mesh vertices and faces, modifiers, particle settings, the VDB file and sequence, metaball
    elements, and the transform of a source that is not animated (an animated one moves by
    itself). '' without a source."""
    if src is None:
        return ""
    data = src.data
    vals = [src.type, tuple(_rna_values(m) for m in src.modifiers)]
    if not is_animated(src):
        vals.append(_value(src.matrix_world))
    if src.type == "MESH":
        vals += [len(data.polygons), _array_hash(data.vertices, "co", 3)]
        vals += [(ps.seed, _rna_values(ps.settings)) for ps in src.particle_systems]
    elif src.type == "VOLUME":
        vals += [_rna_values(data)]
    elif src.type == "META":
        vals += [_rna_values(data), tuple(_rna_values(e) for e in data.elements)]
    return hashlib.blake2b(repr(vals).encode(), digest_size=12).hexdigest()


def note_source_edits(clouds, depsgraph) -> None:
    """Mark a baked cloud stale when an update touched its source and the source's
    :func:`source_fingerprint` no longer matches the bake's (a frame change sends no update, so
    playback marks nothing; hiding and showing the source changes no fingerprint)."""
    touched = {u.id.original.name for u in depsgraph.updates}
    if not touched:
        return
    for cloud in clouds:
        props = cloud.cloudmatrix
        src = props.source
        if src is None or props.bake_stale or not props.baked_source or not is_baked(cloud):
            continue
        ids = {src.name, getattr(src.data, "name", "")}
        ids |= {ps.settings.name for ps in getattr(src, "particle_systems", ())}
        if ids & touched and source_fingerprint(src) != props.baked_source:
            props.bake_stale = True


def refresh_source_fingerprints() -> None:
    """On file load: take each fresh bake's source fingerprint anew. Opening a file may fill in
    settings that a new datablock lacked (seen: a particle setting that reads 0 until saved and
    opened), which would otherwise look like an edit; an edit before saving already set
    ``bake_stale``, which is saved."""
    for ob in bpy.data.objects:
        props = ob.cloudmatrix
        if props.is_cloud and props.baked_source and not props.bake_stale and is_baked(ob):
            props.baked_source = source_fingerprint(props.source)

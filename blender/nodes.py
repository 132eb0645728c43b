"""Billboard Geometry Nodes group and material, built in code (the single source of truth).

Both are get-or-create: found by a tag stored on the datablock (so a rename does not duplicate them),
and rebuilt in place when the stored version is older than ``VERSION`` (users keep their pointers, so
an old .blend is upgraded, not duplicated).

Per-point attributes written by ``lighting.py`` (point domain on the cloud mesh): only what changes
per metaball.

- ``cm_radius``   float, world units: metaball radius (billboard half-size is ``2 * radius`` = 4 sigma)
- ``cm_tau``      float: optical depth through the metaball centre, ``density * sigma * sqrt(2 pi)``
- ``cm_light``    vector, linear RGB: light on the metaball from the direct lights, before phase
- ``cm_direct``   vector, linear RGB: the unscattered share of ``cm_light`` (zeros for Rayleigh)
- ``cm_light_dir`` vector, unit: travel direction of the dominant light at the metaball
- ``cm_ambient``  vector, linear RGB: ambient term, added without phase (times albedo, as cm.shade)
- ``cm_light_grad`` vector, 1 / world units: gradient of log(light + ambient) at the metaball
  (``cm.light_gradient``); the shader scales a fragment's colour by exp(clamp(G . (p - c))), p the
  fragment's world position, c the instance's, so light varies across billboards (no discs)
- ``cm_beam_extra``, ``cm_scattered`` vectors, linear RGB; ``cm_scattered_flux`` vector, world
  space: the multiple-scattering terms (``cm.PointAttributes``; zeros without multiple scattering)
- ``cm_beam_grad`` vector, 1 / world units: gradient of log(beam); with multiple scattering the
  beam ramps with it, its forward peak with ``cm_peak_grad`` (the peak's log-gradient) and the
  rest with ``cm_light_grad`` (zeros without)

Per-cloud constants are inputs of the modifier (``CLOUD_CONSTANTS``; set by
:func:`set_constants`, saved with the modifier):

- ``cm_albedo``   float in [0, 1]
- ``cm_phase``    float in [0, 1]: Rayleigh weight (1 = Eq. 4 of the paper, 0 = isotropic)
- ``cm_split``    float, 1 = split phase model (``cm.SplitPhase``), 0 = Rayleigh (Eq. 4)
- ``cm_multiple`` float, 1 = multiple scattering (the shading formula's ``multiple``), else split/Rayleigh
- ``cm_g_direct`` float: Henyey-Greenstein g of the unscattered beam (both models: in the
  multiple-scattering one the medium's g, which its solve scattered with)
- ``cm_g_diffuse`` float: Henyey-Greenstein g of the already-scattered light (split model)
- ``cm_diffuse_gain`` float: gain on the already-scattered light (split model)
- ``cm_peak_g``   float: the lobe of the light delta-M keeps in the beam (multiple scattering)

The group evaluates the shading formula once per point from these and the point vectors
(``_point_colour``, toward the eye from the point's centre, as cm.composite) and stores its
three outputs (``cloudmatrix.shading``): ``colour`` as ``cm_pack_colour`` (``COLOUR_PACK``),
``beam_colour``, the multiple-scattering model's beam (zero in the other models), as
``cm_pack_beam_colour`` (``BEAM_PACK``) and ``peak_colour``, its forward peak (zero in the other
models), as ``cm_pack_peak_colour`` (``PEAK_PACK``). The shader reads six ``INSTANCER`` attributes
(EEVEE allows eight): the three colours, ``cm_pack_light`` (``LIGHT_PACK``: in RGB ``cm_light``,
or with multiple scattering ``cm_beam_grad``, and the near-faded ``cm_tau`` in alpha),
``cm_light_grad`` and ``cm_peak_grad``; it ramps the colour with ``cm_light_grad``, the beam
colour with ``cm_beam_grad`` and the peak colour with ``cm_peak_grad`` across the billboard (each
clamped, then summed, as cm.composite) and applies the Gaussian's opacity. The group evaluates
only the steps of the cloud's model (``MODELS``, ``shading.specialise``), and removes the point
attributes the material does not read before instancing (``UNREAD_ON_INSTANCES``): the instances
carry the four packs, ``cm_light_grad``, ``cm_peak_grad`` and ``cm_radius``.

A baked frame brings the four packs back as the group stored them at the bake (``PACKS``, with
the view they were made for: ``VIEW_INPUTS`` on the modifier, :func:`set_baked_view`); while the
camera in the cloud's space and the cloud's rotation are that view, a Switch (``_kept_packs``)
passes the points through with them and the near fade and the formula are not evaluated. The
shape's size rides along as ``COLOUR_PACK``'s alpha (``_shape_size``; the material reads that
pack's RGB alone), so the instances' scale is kept too.

In renders (Is Viewport false; the modifier's ``INSTANCED_INPUT`` off) the points are sorted far
to near along the camera's axis with their centre stored (``CENTRE``, ``_far_to_near``) and the
instances realized into one mesh with a second material that reads the same values as
``GEOMETRY`` attributes (``_realize_switch``; ``ensure_material(realized=True)``): EEVEE draws a
realized mesh in index order, and its cost no longer grows with instancer attributes. The
viewport (the bake's and a camera move's evaluation) keeps the instances. Before they are
sorted, a render leaves out the points ``HIDDEN`` marks (hidden whole behind the cloud: the
``culling`` module finds them for each rendered frame's camera) while the view is the one they
were found for (``CULL_INPUTS`` on the modifier, :func:`set_cull_view`; ``_culled``); any other
view (a camera moved since, another camera, another aspect) draws them all. A render's billboard
is a triangle around its disc, or the quad where it is cut at the octagon, whose corners the
realized material cuts (``_pick_render_shape``, ``_octagon_cut``): fewer triangles, the same
picture.

The billboard shape is one octagon mesh (``_billboard_shape``, the quad's inscribed octagon)
carrying ``cm_uv`` (corner domain, its [0, 1]^2 quad coordinates) read as a ``GEOMETRY``
attribute; each instance scales it to the octagon around the disc where the Gaussian is visible
(``_shape_scale``: its scale in the billboard's plane over its scale along the normal, the quad's
side, the size ``_shape_size`` picked), and the material recovers the quad's coordinates from
the two.
"""

from __future__ import annotations

import functools
import itertools
import math

import bpy

from ..cloudmatrix import shading
from ..cloudmatrix.composite import NEAR_FADE, TAU_CUTOFF
from ..cloudmatrix.light_gradient import LOG_CLAMP
from . import properties

#: 2: split phase model (cm_split, cm_direct, cm_g_*, cm_diffuse_gain; RGBA packs)
#: 3: the per-cloud constants are modifier inputs (CLOUD_CONSTANTS), no longer mesh attributes
#: 4: near fade (billboards the camera is inside fade out, as cm.composite.near_fade)
#: 5: the shading formula's nodes generated from cloudmatrix.shading (the compositor's steps)
#: 6: light varies across a billboard (cm_light_grad, as cm.composite)
#: 7: no opacity below TAU_CUTOFF (as cm.composite; EEVEE dimmed light behind faint fragments)
#: 8: multiple scattering (cm_beam_extra, cm_scattered, cm_scattered_flux; cm_multiple, cm_peak_g),
#:    the shader reading eight RGBA packs; billboards trimmed to the octagon where
#:    the optical depth is above TAU_CUTOFF (_shape_scale)
#: 9: billboards parallel to the image plane (were each facing the camera's position)
#: 10: one octagon mesh scaled per point (no Pick Instance of 18 shapes: a baked frame's
#:     evaluation 2 ms less at 22 000 metaballs), never larger than the quad's inscribed one (a
#:     billboard of tau > 3 cut there, as cm.composite); the material reads the shape's size
#:     from the instance's scale
#: 11: the per-cloud constants are GEOMETRY attributes of the shape mesh (SHAPE_CONSTANTS) and
#:     seven point vectors are read as they are (INSTANCER); the points carry one stored
#:     attribute, cm_pack_light (were eight RGBA packs and cm_tau: ~1.4 ms of a baked frame's
#:     3.5 ms evaluation at 23 000 metaballs)
#: 12: two light ramps with multiple scattering: the beam and its forward peak with cm_beam_grad
#:     (LIGHT_PACK's RGB in place of cm_light, which that model's formula does not read), the
#:     rest with cm_light_grad (docs/evaluation.md item 11) [branch s5]
#: 12: the shading formula evaluated once per billboard in the group (its view direction the
#:     centre's, as cm.composite), stored as COLOUR_PACK; the material only ramps that colour
#:     across the billboard and applies the Gaussian's opacity (the formula per fragment was
#:     about three quarters of the demo's look-dev frame in EEVEE, docs/lookdev.md) [branch s4]
#: 13: the two 12s merged: the group's formula yields colour and beam_colour (one Capture
#:     Attribute evaluates both), stored as COLOUR_PACK and BEAM_PACK; the material ramps the
#:     colour with cm_light_grad and the beam colour with cm_beam_grad (LIGHT_PACK's RGB)
#: 14: the group runs the formula of the cloud's model alone (MODELS: shading.specialise's steps,
#:     picked by Index Switches; the whole formula where Split Phase or Multiple Scattering is
#:     neither 0 nor 1), the instances carry only what the material reads (UNREAD_ON_INSTANCES
#:     removed before instancing) and the shape mesh no per-cloud constants (SHAPE_CONSTANTS gone)
#: 15: the beam's ramp clamped at +-shading.BEAM_LOG_CLAMP (2.0), the other at +-LOG_CLAMP
#:     (docs/evaluation.md item 13) [branch s3]
#: 16: a baked frame brings back the PACKS the group stored at the bake; where the view is the
#:     baked one (VIEW_INPUTS: the camera's location in the cloud's space and the cloud's
#:     rotation), a Switch keeps them and skips the near fade and the shading formula (about
#:     half of a baked frame's evaluation); any other view evaluates them as before
#: 17: COLOUR_PACK's alpha carries the shape's size (_shape_size; was 1, unread), which the
#:     instances' scale reads: a baked frame at its view keeps it with the packs (bake format 11)
#: 18: the scattered lobe times the right-angle term 1 - shading.RIGHT_ANGLE (1 - cos^2) (three
#:     Math steps of the formula; docs/evaluation.md item 14) [branch s3]
#: 19: renders (Is Viewport false, the Instanced in Renders input off) draw the billboards realized
#:     into one mesh sorted far to near along the camera's axis, with a material reading the packs
#:     as GEOMETRY attributes (the centre stored as CENTRE): the demo's look-dev frame ~1.9x
#:     cheaper in CPU; the viewport keeps the instances (docs/rendering.md, "Realized in renders")
#: 20: the realized mesh carries each vertex's terms of the fragment that are linear across its
#:     billboard (FRAGMENT_PACKS: the quad coordinates, the ramps' G . (P - c)) and the ramps'
#:     gradients times the quad's side; the realized material interpolates them (no centre, no
#:     object transform, no logarithm per fragment) [branch s4]
#: 21: the forward peak ramps on its own (issue 14, docs/evaluation.md item 16): the formula's
#:     third output peak_colour stored as PEAK_PACK (beam_colour is the beam alone now), ramped
#:     with cm_peak_grad (an INSTANCER read as it is; clamp shading.BEAM_LOG_CLAMP) in both
#:     materials, the realized mesh's FRAG_PEAK its linear terms; a baked frame keeps PEAK_PACK
#:     (bake format 13) [branch s3]
#: 22: renders leave out the billboards hidden whole behind the cloud (HIDDEN, set per rendered
#:     frame by ``culling``) while the view is the one they were found for (CULL_INPUTS: the camera
#:     in the cloud's space, its axes, the cloud's scale, the camera's projection); any other
#:     view draws them all (_culled) [branch s3]
VERSION = 22
TAG = "cloudmatrix_kind"
VERSION_KEY = "cloudmatrix_version"
GROUP_NAME = "CloudMatrix Billboards"
MATERIAL_NAME = "CloudMatrix Billboard"
REALIZED_MATERIAL_NAME = "CloudMatrix Billboard Realized"
MODIFIER_NAME = "CloudMatrix Billboards"

#: billboard side length in units of the metaball radius (half-size 2 r = 4 sigma)
QUAD_SIZE = 4.0

POINT_FLOATS = ("cm_radius", "cm_tau")
POINT_VECTORS = ("cm_light", "cm_light_dir", "cm_ambient", "cm_direct", "cm_light_grad",
                 "cm_beam_extra", "cm_scattered", "cm_scattered_flux", "cm_beam_grad",
                 "cm_peak_grad")
#: per-cloud constants: (attribute the group stores on the points, modifier input, default)
CLOUD_CONSTANTS = (
    ("cm_albedo", "Albedo", 0.99),
    ("cm_phase", "Rayleigh Phase", 0.0),
    ("cm_split", "Split Phase", 1.0),
    ("cm_multiple", "Multiple Scattering", 0.0),
    ("cm_g_direct", "Direct g", properties.SPLIT_DIRECT_G),
    ("cm_g_diffuse", "Diffuse g", properties.SPLIT_DIFFUSE_G),
    ("cm_diffuse_gain", "Diffuse Gain", properties.SPLIT_DIFFUSE_GAIN),
    ("cm_peak_g", "Peak g", properties.PEAK_G),
)
#: each constant's modifier input label
CONSTANT_LABELS = {name: label for name, label, _default in CLOUD_CONSTANTS}
#: point attributes of version 2 files that are modifier inputs now (removed on the next write)
OBSOLETE_POINT_FLOATS = ("cm_albedo", "cm_phase", "cm_split", "cm_g_direct", "cm_g_diffuse",
                         "cm_diffuse_gain")

#: EEVEE allows a material at most 8 instancer attributes (GPU_MAX_UNIFORM_ATTR in Blender's gpu
#: module; more are silently dropped, reading 0). The shader reads six: COLOUR_PACK, BEAM_PACK,
#: PEAK_PACK, cm_light_grad and cm_peak_grad as they are (a FLOAT_VECTOR instance attribute
#: arrives as RGB, alpha 1, in EEVEE and Cycles) and LIGHT_PACK, which the group stores on the
#: points: in RGB cm_light, or cm_beam_grad where the cloud's model is multiple scattering
#: (cm_multiple > 0.5: the others have no beam colour to ramp), and cm_tau after the near fade
#: in alpha (an instance attribute is read as a colour, alpha included).
LIGHT_PACK = "cm_pack_light"
#: the point vectors LIGHT_PACK's RGB carries; INSTANCE_VECTORS: the others, which the group's
#: formula reads as they are (of them the instances carry RAMP_GRADIENTS alone)
PACKED_VECTORS = ("cm_light", "cm_beam_grad")
INSTANCE_VECTORS = tuple(v for v in POINT_VECTORS if v not in PACKED_VECTORS)
#: the light ramps' gradients the instanced material reads as they are (INSTANCER)
RAMP_GRADIENTS = ("cm_light_grad", "cm_peak_grad")
#: the billboard's colour (cloudmatrix.shading's ``colour``, toward the camera from the point),
#: stored on the points by the group; the material ramps it with cm_light_grad
COLOUR_PACK = "cm_pack_colour"
#: the billboard's beam colour (cloudmatrix.shading's ``beam_colour``: multiple scattering's beam,
#: zero in the other models), stored likewise; the material ramps it with cm_beam_grad
#: (LIGHT_PACK's RGB)
BEAM_PACK = "cm_pack_beam_colour"
#: the billboard's peak colour (cloudmatrix.shading's ``peak_colour``: multiple scattering's
#: forward peak, zero in the other models), stored likewise; the material ramps it with
#: cm_peak_grad
PEAK_PACK = "cm_pack_peak_colour"
#: the packs the group stores the shading formula's results as (shading.RESULTS' order)
COLOUR_PACKS = (COLOUR_PACK, BEAM_PACK, PEAK_PACK)
#: what the group stores on the points for the material: a baked frame brings them back as
#: they were stored at the bake, for the view they were made for (VIEW_INPUTS, _kept_packs)
PACKS = (*COLOUR_PACKS, LIGHT_PACK)
#: modifier inputs (label, socket type) of the view a baked frame's PACKS were made for
#: (set_baked_view): Baked Packs 1 where the points carry them; the camera's location in the
#: cloud's space and the cloud's rotation (XYZ Euler angles, radians) at the bake
VIEW_INPUTS = (("Baked Packs", "NodeSocketFloat"), ("Baked Camera", "NodeSocketVector"),
               ("Baked Turn", "NodeSocketVector"))
#: how close the view must be to the baked one (the camera relative to its distance from the
#: cloud's origin plus 1, the turn in radians): float32 rounding between Python and the group
VIEW_TOLERANCE = 1e-5
#: modifier input (a Bool, off by default: a new input of an existing modifier starts False):
#: off, renders draw the billboards realized into one mesh, sorted far to near
#: (``_realize_switch``, ``_far_to_near``); on, instanced as the viewport draws them
INSTANCED_INPUT = "Instanced in Renders"
#: point attribute (Boolean): the billboard is hidden whole behind the cloud for the view in
#: CULL_INPUTS (``culling``, each rendered frame); renders leave it out while that is the view
HIDDEN = "cm_hidden"
#: modifier inputs (label, socket type) of the view HIDDEN was found for (set_cull_view): Cull
#: View 1 where it holds; the camera's location, +Z and +Y axes in the cloud's space (its
#: relative transform: the billboards' depth order and near fade), the cloud's scale, and the
#: camera's projection (Camera Info's matrix: lens, sensor fit, shift, the render's aspect) and
#: clip range: (P[0][0], P[1][1], P[0][2]), (P[1][2], clip start, clip end)
CULL_INPUTS = (("Cull View", "NodeSocketFloat"), ("Cull Camera", "NodeSocketVector"),
               ("Cull Axis", "NodeSocketVector"), ("Cull Up", "NodeSocketVector"),
               ("Cull Scale", "NodeSocketVector"), ("Cull Lens", "NodeSocketVector"),
               ("Cull Clip", "NodeSocketVector"))
#: each billboard's centre (the cloud's space), stored on the points for the realized material
CENTRE = "cm_centre"
#: the realized mesh's per-vertex fragment terms (_fragment_terms), RGB + alpha each: the
#: fragment's quad coordinates q (0 in B) + the light ramp's G . (P - c); cm_light_grad x the
#: quad's side + the beam ramp's G . (P - c); the beam gradient x the side + ln(max(tau, 1)) / 32;
#: cm_peak_grad x the side + the peak ramp's G . (P - c)
FRAG_Q, FRAG_LIGHT, FRAG_BEAM, FRAG_PEAK = (f"cm_frag_{k}" for k in ("q", "light", "beam", "peak"))
FRAGMENT_PACKS = (FRAG_Q, FRAG_LIGHT, FRAG_BEAM, FRAG_PEAK)
#: the point vectors the shading formula reads (cloudmatrix.shading's vector inputs)
FORMULA_VECTORS = tuple(f"cm_{name}" for name in shading.VECTOR_INPUTS)


def _find(collection, kind: str):
    for idb in collection:
        if idb.get(TAG) == kind:
            return idb
    return None


def _new_node(nodes, kind, x, y, op=None):
    """A node of ``kind`` at (x, y), its ``operation`` set where given."""
    m = nodes.new(kind)
    m.location = (x, y)
    if op is not None:
        m.operation = op
    return m


def _named_attribute(nodes, name, data_type, x, y):
    """(node, output) of a geometry Named Attribute input reading ``name`` as ``data_type``."""
    a = _new_node(nodes, "GeometryNodeInputNamedAttribute", x, y)
    a.data_type = data_type
    a.inputs["Name"].default_value = name
    return a, "Attribute"


def _link(tree, a, out, b, inp):
    tree.links.new(a.outputs[out], b.inputs[inp])


def _build_group(ng, material, realized_material) -> None:
    ng.nodes.clear()
    ng.interface.clear()
    ng.is_modifier = True
    ng.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    ng.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    for _name, label, default in CLOUD_CONSTANTS:
        sock = ng.interface.new_socket(label, in_out="INPUT", socket_type="NodeSocketFloat")
        sock.default_value = default
    for label, socket_type in VIEW_INPUTS:
        ng.interface.new_socket(label, in_out="INPUT", socket_type=socket_type)
    ng.interface.new_socket(INSTANCED_INPUT, in_out="INPUT", socket_type="NodeSocketBool")
    for label, socket_type in CULL_INPUTS:
        ng.interface.new_socket(label, in_out="INPUT", socket_type=socket_type)
    n = ng.nodes
    gin = n.new("NodeGroupInput")
    gin.location = (-900, 0)
    gout = n.new("NodeGroupOutput")
    gout.location = (2500, 0)

    shape = _billboard_shape(ng, material)

    radius, _out = _named_attribute(n, "cm_radius", "FLOAT", -700, -300)
    size = n.new("ShaderNodeMath")
    size.location = (-500, -300)
    size.operation = "MULTIPLY"
    size.inputs[1].default_value = QUAD_SIZE
    _link(ng, radius, "Attribute", size, 0)

    cam = n.new("GeometryNodeInputActiveCamera")
    cam.location = (-900, -100)
    info = n.new("GeometryNodeObjectInfo")
    info.location = (-700, -100)
    info.transform_space = "RELATIVE"
    _link(ng, cam, "Active Camera", info, "Object")
    pos = n.new("GeometryNodeInputPosition")
    pos.location = (-700, -200)
    to_cam = n.new("ShaderNodeVectorMath")
    to_cam.location = (-500, -100)
    to_cam.operation = "SUBTRACT"
    _link(ng, info, "Location", to_cam, 0)
    _link(ng, pos, "Position", to_cam, 1)
    # every billboard parallel to the image plane (its normal the camera's +Z axis), as the
    # core's screen-space splats: no two billboards intersect, so a ray tracer's per-fragment
    # depth order (Cycles) is the centres' order that EEVEE and cm.composite draw in (billboards
    # each facing the camera's position crossed one another: Cycles 6 % brighter, docs/rendering.md)
    view_axis = _new_node(n, "FunctionNodeRotateVector", -500, 0)
    view_axis.inputs["Vector"].default_value = (0.0, 0.0, 1.0)
    _link(ng, info, "Rotation", view_axis, "Rotation")
    align = n.new("FunctionNodeAlignRotationToVector")
    align.location = (-300, -100)
    align.axis = "Z"
    _link(ng, view_axis, "Vector", align, "Vector")

    coloured = _point_colour(ng, _near_fade(ng, gin, to_cam, radius), gin, to_cam)
    coloured = _kept_packs(ng, gin, info, coloured)
    placed = _unread_removed(ng, _off_plane(ng, coloured, view_axis, radius))
    points = _removed(ng, placed, HIDDEN, (1500, -1400))
    drawn = _removed(ng, _culled(ng, gin, info, view_axis, placed), HIDDEN, (1300, -400))
    scale = _shape_scale(ng, size)

    def instanced(points, y, shapes=(shape, "Geometry")):
        inst = _new_node(n, "GeometryNodeInstanceOnPoints", 1900, y)
        ng.links.new(points.outputs[0], inst.inputs["Points"])
        _link(ng, *shapes, inst, "Instance")
        _link(ng, align, "Rotation", inst, "Rotation")
        _link(ng, *scale, inst, "Scale")
        return inst

    def with_material(geometry, material, y):
        setmat = _new_node(n, "GeometryNodeSetMaterial", 2100, y)
        setmat.inputs["Material"].default_value = material
        ng.links.new(geometry.outputs[0], setmat.inputs["Geometry"])
        return setmat

    # the realized mesh gets its material after Realize Instances (one slot; realized from
    # shapes that carried it, the mesh listed an empty slot before it)
    realized = _new_node(n, "GeometryNodeRealizeInstances", 2100, -300)
    shapes = _render_shapes(ng, material)
    render_inst = instanced(_far_to_near(ng, drawn, view_axis), -300, shapes)
    _pick_render_shape(ng, render_inst)
    _link(ng, render_inst, "Instances", realized, "Geometry")
    pick = _realize_switch(ng, gin)
    ng.links.new(instanced(points, 0).outputs[0], pick.inputs["False"])
    ng.links.new(with_material(_fragment_terms(ng, realized), realized_material, -300)
                 .outputs[0], pick.inputs["True"])
    _link(ng, pick, "Output", gout, "Geometry")


def _removed(ng, points, name, at):
    """``points`` without the attribute ``name`` (a Remove Named Attribute at ``at``)."""
    drop = _new_node(ng.nodes, "GeometryNodeRemoveAttribute", *at)
    drop.inputs["Name"].default_value = name
    ng.links.new(points.outputs[0], drop.inputs["Geometry"])
    return drop


def _culled(ng, gin, camera, view_axis, points):
    """A Switch (its output 0 the geometry): ``points`` without those HIDDEN marks where the
    view is the one it was found for (CULL_INPUTS, within VIEW_TOLERANCE: the camera's
    location, +Z (``view_axis``) and +Y in the cloud's space from ``camera``, the Active Camera's
    relative Object Info; the cloud's scale; Camera Info's projection and clip range; a
    perspective camera), else ``points`` as they are (only the pick is evaluated)."""
    n = ng.nodes
    node = functools.partial(_new_node, n)
    me = node("GeometryNodeSelfObject", 900, 1500)
    own = node("GeometryNodeObjectInfo", 1100, 1500)
    own.transform_space = "ORIGINAL"
    _link(ng, me, "Self Object", own, "Object")
    active = node("GeometryNodeInputActiveCamera", 900, 1300)
    lens = node("GeometryNodeCameraInfo", 1100, 1300)
    _link(ng, active, "Active Camera", lens, "Camera")
    matrix = node("FunctionNodeSeparateMatrix", 1300, 1300)
    _link(ng, lens, "Projection Matrix", matrix, "Matrix")
    up = node("FunctionNodeRotateVector", 1100, 1100)
    up.inputs["Vector"].default_value = (0.0, 1.0, 0.0)
    _link(ng, camera, "Rotation", up, "Rotation")
    now = {"Cull Camera": (camera, "Location"), "Cull Axis": (view_axis, "Vector"),
           "Cull Up": (up, "Vector"), "Cull Scale": (own, "Scale")}
    for label, outputs in (("Cull Lens", ((matrix, "Column 1 Row 1"), (matrix, "Column 2 Row 2"),
                                          (matrix, "Column 3 Row 1"))),
                           ("Cull Clip", ((matrix, "Column 3 Row 2"), (lens, "Clip Start"),
                                          (lens, "Clip End")))):
        xyz = node("ShaderNodeCombineXYZ", 1500, 1300 - 200 * len(now))
        for axis, out in zip("XYZ", outputs, strict=True):
            _link(ng, *out, xyz, axis)
        now[label] = (xyz, "Vector")
    same = node("ShaderNodeMath", 1700, 1700, "GREATER_THAN")
    same.inputs[1].default_value = 0.5
    _link(ng, gin, "Cull View", same, 0)
    flat = node("ShaderNodeMath", 1700, 1600, "LESS_THAN")  # Is Orthographic off
    flat.inputs[1].default_value = 0.5
    _link(ng, lens, "Is Orthographic", flat, 0)
    factors = [(same, "Value"), (flat, "Value")]
    for i, (label, value) in enumerate(now.items()):  # each relative, plus VIEW_TOLERANCE
        factors.append(_matches_input(ng, gin, value, label, True, 1700, 1500 - 120 * i))
    hidden = _named_attribute(n, HIDDEN, "BOOLEAN", 1100, -500)
    drop = node("GeometryNodeDeleteGeometry", 1100, -400)
    drop.domain = "POINT"
    ng.links.new(points.outputs[0], drop.inputs["Geometry"])
    _link(ng, *hidden, drop, "Selection")
    return _switch_where_all(ng, factors, points.outputs[0], drop.outputs["Geometry"], (2300, 1700),
                             (1300, -300))


def _realize_switch(ng, gin):
    """A Geometry Switch, True (realized) where the group runs for a render (Is Viewport false:
    F12, ``-b`` batch renders) and the Instanced in Renders input is off; a single value, so
    only the picked branch is evaluated (the viewport's frame change pays nothing for the
    other)."""
    n = ng.nodes
    viewport = _new_node(n, "GeometryNodeIsViewport", 1900, 300)
    render = _new_node(n, "FunctionNodeBooleanMath", 2100, 300, "NOR")  # neither
    _link(ng, gin, INSTANCED_INPUT, render, 0)
    _link(ng, viewport, "Is Viewport", render, 1)
    pick = _new_node(n, "GeometryNodeSwitch", 2300, 0)
    pick.input_type = "GEOMETRY"
    _link(ng, render, "Boolean", pick, "Switch")
    return pick


def _render_shapes(ng, material):
    """(node, output): the render branch's two billboard shapes as instances, for
    :func:`_pick_render_shape`: the triangle (index 0) and the quad (index 1) of the octagon's
    inradius (1/2), each carrying ``cm_uv`` as the octagon does (:func:`_billboard_shape`)."""
    both = _new_node(ng.nodes, "GeometryNodeGeometryToInstance", -200, 900)
    # a multi-input socket lists its newest link first: the quad, then the triangle
    for sides, y in ((4, 800), (3, 1100)):
        _link(ng, _billboard_shape(ng, material, sides, y), "Geometry", both, "Geometry")
    return both, "Instances"


def _pick_render_shape(ng, inst):
    """The render branch's Instance on Points ``inst`` picks each billboard's shape: the quad
    where it is cut at the quad's inscribed octagon (the shape's size 1: tau > TAU_CUTOFF e^8,
    as cm.composite cuts it; the realized material cuts the quad's corners, _octagon_cut), else
    the triangle around its disc (nothing is drawn outside the disc). llvmpipe's cost follows
    the triangles where a billboard covers a few pixels: 1 or 2 and 3 or 4 vertices in place of
    the octagon's 6 and 8 (docs/lookdev.md, "The sunset's frame")."""
    n = ng.nodes
    pack = _named_attribute(n, COLOUR_PACK, "FLOAT_COLOR", 1300, -1300)
    size = _new_node(n, "FunctionNodeSeparateColor", 1500, -1300)
    _link(ng, *pack, size, "Color")
    cut = _new_node(n, "FunctionNodeCompare", 1700, -1300, "GREATER_THAN")
    cut.data_type = "FLOAT"
    cut.inputs["B"].default_value = 1.0 - 0.5 / SHAPE_LEVELS
    _link(ng, size, "Alpha", cut, "A")
    inst.inputs["Pick Instance"].default_value = True
    _link(ng, cut, "Result", inst, "Instance Index")


def _far_to_near(ng, points, view_axis):
    """``points`` with ``CENTRE`` stored (each billboard's centre, which the realized material's
    light ramps need: a realized mesh has no instance location) and sorted far to near along the
    camera's view axis (``view_axis``, the camera's +Z in the cloud's space: ascending position .
    +Z), the order cm.composite draws and EEVEE's sort of instances; a realized mesh is drawn in
    index order. Stable, so billboards at one depth keep their order."""
    n = ng.nodes
    pos = _new_node(n, "GeometryNodeInputPosition", 1100, -700)
    store = _new_node(n, "GeometryNodeStoreNamedAttribute", 1300, -600)
    store.data_type, store.domain = "FLOAT_VECTOR", "POINT"
    store.inputs["Name"].default_value = CENTRE
    ng.links.new(points.outputs[0], store.inputs["Geometry"])
    _link(ng, pos, "Position", store, "Value")
    depth = _new_node(n, "ShaderNodeVectorMath", 1300, -800, "DOT_PRODUCT")
    _link(ng, pos, "Position", depth, 0)
    _link(ng, view_axis, "Vector", depth, 1)
    order = _new_node(n, "GeometryNodeSortElements", 1500, -600)
    order.domain = "POINT"
    _link(ng, store, "Geometry", order, "Geometry")
    _link(ng, depth, "Value", order, "Sort Weight")
    return order


def _fragment_terms(ng, realized):
    """``realized`` (the Realize Instances node) with FRAGMENT_PACKS stored on its vertices:
    what the realized material's fragment needs that is linear across a billboard's plane
    (the quad coordinates q = (cm_uv - 0.5) x the shape's size, and each ramp's G . (P - c), P - c
    turned to world space by the cloud's transform), which the rasterizer's perspective-correct
    interpolation gives back exactly at every fragment, and per billboard the gradients times
    the quad's side in world units and ln(max(tau, 1)) / (2 QUAD_SIZE^2): with b^2 = |q|^2 the
    visible height over the side is sqrt(max(that - b^2, 0)) (``_view_depth``'s h). The three
    ramps' gradients: cm_light_grad, cm_beam_grad (LIGHT_PACK's RGB), cm_peak_grad."""
    n = ng.nodes
    node = functools.partial(_new_node, n)
    me = node("GeometryNodeSelfObject", 2100, -1900)
    info = node("GeometryNodeObjectInfo", 2300, -1900)
    info.transform_space = "ORIGINAL"
    _link(ng, me, "Self Object", info, "Object")

    def attr(name, kind, y):
        return _named_attribute(n, name, kind, 2100, y)

    light, colour = attr(LIGHT_PACK, "FLOAT_COLOR", -2100), attr(COLOUR_PACK, "FLOAT_COLOR", -2250)
    grads = (attr("cm_light_grad", "FLOAT_VECTOR", -2400), (light[0], "Attribute"),
             attr("cm_peak_grad", "FLOAT_VECTOR", -3000))
    uv = attr("cm_uv", "FLOAT_VECTOR", -2550)
    centred = node("ShaderNodeVectorMath", 2300, -2550, "SUBTRACT")
    centred.inputs[1].default_value = (0.5, 0.5, 0.0)
    _link(ng, *uv, centred, 0)
    shape = node("FunctionNodeSeparateColor", 2300, -2250)
    _link(ng, *colour, shape, "Color")
    q = node("ShaderNodeVectorMath", 2500, -2550, "SCALE")
    _link(ng, centred, "Vector", q, 0)
    _link(ng, shape, "Alpha", q, "Scale")
    pos = node("GeometryNodeInputPosition", 2100, -2700)
    offset = node("ShaderNodeVectorMath", 2300, -2700, "SUBTRACT")
    _link(ng, pos, "Position", offset, 0)
    _link(ng, *attr(CENTRE, "FLOAT_VECTOR", -2850), offset, 1)
    world = node("FunctionNodeTransformDirection", 2500, -2700)
    _link(ng, offset, "Vector", world, "Direction")
    _link(ng, info, "Transform", world, "Transform")
    normal = node("FunctionNodeTransformDirection", 2500, -2000)
    normal.inputs["Direction"].default_value = (0.0, 0.0, 1.0)
    _link(ng, info, "Transform", normal, "Transform")
    scale = node("ShaderNodeVectorMath", 2700, -2000, "LENGTH")
    _link(ng, normal, "Direction", scale, 0)
    side = node("ShaderNodeMath", 2900, -2000, "MULTIPLY")
    _link(ng, *attr("cm_radius", "FLOAT", -2000), side, 0)
    _link(ng, scale, "Value", side, 1)
    side_world = node("ShaderNodeMath", 3100, -2000, "MULTIPLY")
    side_world.inputs[1].default_value = QUAD_SIZE
    _link(ng, side, "Value", side_world, 0)
    across = []
    for i, grad in enumerate(grads):
        dot = node("ShaderNodeVectorMath", 2700, -2400 - 150 * i, "DOT_PRODUCT")
        _link(ng, *grad, dot, 0)
        _link(ng, world, "Direction", dot, 1)
        across.append((dot, "Value"))
    tau = node("FunctionNodeSeparateColor", 2300, -2100)
    _link(ng, *light, tau, "Color")
    tau1 = node("ShaderNodeMath", 2500, -2100, "MAXIMUM")
    tau1.inputs[1].default_value = 1.0
    _link(ng, tau, "Alpha", tau1, 0)
    ln_tau = node("ShaderNodeMath", 2700, -2100, "LOGARITHM")
    ln_tau.inputs[1].default_value = math.e
    _link(ng, tau1, "Value", ln_tau, 0)
    reach = node("ShaderNodeMath", 2900, -2100, "DIVIDE")
    reach.inputs[1].default_value = 2.0 * QUAD_SIZE ** 2
    _link(ng, ln_tau, "Value", reach, 0)
    values = [((q, "Vector"), across[0])]
    # each gradient x the side; in alpha the beam ramp's G . (P - c), the reach, the peak's
    alphas = (across[1], (reach, "Value"), across[2])
    for i, grad in enumerate(grads):
        scaled = node("ShaderNodeVectorMath", 2900, -2400 - 150 * i, "SCALE")
        _link(ng, *grad, scaled, 0)
        _link(ng, side_world, "Value", scaled, "Scale")
        values.append(((scaled, "Vector"), alphas[i]))
    geometry = realized
    for i, (name, (rgb, alpha)) in enumerate(zip(FRAGMENT_PACKS, values, strict=True)):
        xyz = node("ShaderNodeSeparateXYZ", 3100, -2400 - 150 * i)
        _link(ng, *rgb, xyz, 0)
        rgba = node("FunctionNodeCombineColor", 3300, -2400 - 150 * i)
        for axis, channel in zip("XYZ", ("Red", "Green", "Blue"), strict=True):
            _link(ng, xyz, axis, rgba, channel)
        _link(ng, *alpha, rgba, "Alpha")
        store = node("GeometryNodeStoreNamedAttribute", 3500, -2400 - 150 * i)
        store.data_type, store.domain = "FLOAT_COLOR", "POINT"
        store.inputs["Name"].default_value = name
        ng.links.new(geometry.outputs[0], store.inputs["Geometry"])
        _link(ng, rgba, "Color", store, "Value")
        geometry = store
    return geometry


def _kept_packs(ng, gin, camera, evaluated):
    """A Switch (its output 0 the geometry): the input points as they are where they carry
    PACKS made for this view (VIEW_INPUTS: Baked Packs 1, the camera's location in the cloud's
    space ``camera``'s Location and the cloud's rotation as they were), else ``evaluated``
    (the near fade and the shading formula evaluated, which only the Switch's pick runs)."""
    n = ng.nodes
    node = functools.partial(_new_node, n)
    me = node("GeometryNodeSelfObject", -900, 700)
    info = node("GeometryNodeObjectInfo", -700, 700)
    info.transform_space = "ORIGINAL"
    _link(ng, me, "Self Object", info, "Object")
    turn = node("FunctionNodeRotationToEuler", -500, 700)
    _link(ng, info, "Rotation", turn, "Rotation")
    same = node("ShaderNodeMath", -300, 900, "GREATER_THAN")
    same.inputs[1].default_value = 0.5
    _link(ng, gin, "Baked Packs", same, 0)
    # the camera relative to its distance from the cloud's origin, the rotation absolute
    factors = [(same, "Value"),
               _matches_input(ng, gin, (camera, "Location"), "Baked Camera", True, -500, 800),
               _matches_input(ng, gin, (turn, "Euler"), "Baked Turn", False, -500, 700)]
    return _switch_where_all(ng, factors, evaluated.outputs[0], gin.outputs["Geometry"], (150, 900),
                             (1100, -1400))


def _matches_input(ng, gin, value, label, relative: bool, x, y):
    """(node, output): 1 where the vector ``value`` (node, output) is the group input ``label``
    within VIEW_TOLERANCE, relative to the input's length where ``relative``, plus
    VIEW_TOLERANCE; else 0."""
    node = functools.partial(_new_node, ng.nodes)
    apart = node("ShaderNodeVectorMath", x + 200, y, "DISTANCE")
    _link(ng, *value, apart, 0)
    _link(ng, gin, label, apart, 1)
    tolerance = node("ShaderNodeMath", x + 350, y, "MULTIPLY_ADD")
    tolerance.inputs[1].default_value = tolerance.inputs[2].default_value = VIEW_TOLERANCE
    if relative:
        reach = node("ShaderNodeVectorMath", x, y - 60, "LENGTH")
        _link(ng, gin, label, reach, 0)
        _link(ng, reach, "Value", tolerance, 0)
    else:
        tolerance.inputs[0].default_value = 0.0
    near = node("ShaderNodeMath", x + 500, y, "LESS_THAN")
    _link(ng, apart, "Value", near, 0)
    _link(ng, tolerance, "Value", near, 1)
    return near, "Value"


def _switch_where_all(ng, factors, otherwise, then, at, switch_at):
    """A Geometry Switch: the socket ``then`` where every one of ``factors`` ((node, output),
    each 0 or 1) is 1, else the socket ``otherwise``; their product and its test at ``at``, the
    Switch at ``switch_at``."""
    node = functools.partial(_new_node, ng.nodes)
    x, y = at
    product = factors[0]
    for i, factor in enumerate(factors[1:]):
        both = node("ShaderNodeMath", x, y - 100 * i, "MULTIPLY")
        _link(ng, *product, both, 0)
        _link(ng, *factor, both, 1)
        product = (both, "Value")
    holds = node("FunctionNodeCompare", x + 200, y, "GREATER_THAN")
    holds.data_type = "FLOAT"
    holds.inputs["B"].default_value = 0.5
    _link(ng, *product, holds, "A")
    switch = node("GeometryNodeSwitch", *switch_at)
    switch.input_type = "GEOMETRY"
    _link(ng, holds, "Result", switch, "Switch")
    ng.links.new(otherwise, switch.inputs["False"])
    ng.links.new(then, switch.inputs["True"])
    return switch


def _point_colour(ng, geometry, gin, to_cam):
    """Store COLOUR_PACKS on the points: the shading formula's results, ``colour``,
    ``beam_colour`` and ``peak_colour`` (``cloudmatrix.shading``'s steps, the nodes the CPU
    compositor's NumPy runs) with the direction toward the eye from the point's centre
    (``to_cam``, the cloud's space, turned to world space as the first pass's vectors are), the
    point vectors and the group's per-cloud constants."""
    n = ng.nodes
    node = functools.partial(_new_node, n)
    me = node("GeometryNodeSelfObject", -900, -1600)
    info = node("GeometryNodeObjectInfo", -700, -1600)
    info.transform_space = "ORIGINAL"
    _link(ng, me, "Self Object", info, "Object")
    turned = node("FunctionNodeRotateVector", -500, -1600)
    _link(ng, to_cam, "Vector", turned, "Vector")
    _link(ng, info, "Rotation", turned, "Rotation")
    to_eye = node("ShaderNodeVectorMath", -300, -1600, "NORMALIZE")
    _link(ng, turned, "Vector", to_eye, 0)
    attr = {name: _named_attribute(n, name, "FLOAT_VECTOR", -700, -1800 - 150 * i)
            for i, name in enumerate((*FORMULA_VECTORS, "cm_light_dir", "cm_scattered_flux"))}
    light_dir = node("ShaderNodeVectorMath", -500, -2900, "NORMALIZE")
    _link(ng, *attr["cm_light_dir"], light_dir, 0)

    def toward_eye(vector, y):
        dot = node("ShaderNodeVectorMath", -300, y, "DOT_PRODUCT")
        _link(ng, *vector, dot, 0)
        _link(ng, to_eye, "Vector", dot, 1)
        return dot, "Value"

    flux_mu = node("ShaderNodeVectorMath", -300, -3200, "LENGTH")
    _link(ng, *attr["cm_scattered_flux"], flux_mu, 0)
    sources = {name[3:]: attr[name] for name in FORMULA_VECTORS}
    sources.update({name[3:]: (gin, label) for name, label in CONSTANT_LABELS.items()})
    sources.update(cos=toward_eye((light_dir, "Vector"), -2900),
                   flux_e=toward_eye(attr["cm_scattered_flux"], -3050),
                   flux_mu=(flux_mu, "Value"), rayleigh_weight=sources.pop("phase"))
    outputs = _model_formulas(ng, gin, sources)
    # one Capture Attribute evaluates the outputs' fields at once (two stores fed from the
    # formula each evaluate the nodes their output reads: 5 % slower, docs/rendering.md); the
    # stores then copy the captured values
    capture = node("GeometryNodeCaptureAttribute", 500, -1600)
    capture.domain = "POINT"
    _link(ng, geometry, "Geometry", capture, "Geometry")
    for name, output in zip(COLOUR_PACKS, outputs, strict=True):
        capture.capture_items.new("VECTOR", name)
        _link(ng, *output, capture, name)
    geometry = capture
    # COLOUR_PACK's alpha (the material reads its RGB alone) carries the shape's size, so that a
    # baked frame keeps it with the packs (_shape_scale)
    rgb = node("ShaderNodeSeparateXYZ", 600, -1700)
    _link(ng, capture, COLOUR_PACK, rgb, "Vector")
    colour = node("FunctionNodeCombineColor", 650, -1700)
    for axis, channel in zip("XYZ", ("Red", "Green", "Blue"), strict=True):
        _link(ng, rgb, axis, colour, channel)
    _link(ng, *_shape_size(ng), colour, "Alpha")
    values = {name: (capture, name) for name in COLOUR_PACKS}
    values[COLOUR_PACK] = (colour, "Color")
    for i, name in enumerate(COLOUR_PACKS):
        store = node("GeometryNodeStoreNamedAttribute", 700 + 200 * i, -1600)
        store.data_type, store.domain = "FLOAT_COLOR", "POINT"
        store.inputs["Name"].default_value = name
        _link(ng, geometry, "Geometry", store, "Geometry")
        _link(ng, *values[name], store, "Value")
        geometry = store
    return store


#: the models whose formula the group evaluates alone, (split, multiple) each 0 or 1 (the Physical
#: model is (1, 1) or (1, 0), Rayleigh (0, 0)): ``shading.specialise``'s steps for the one model
#: (multiple scattering 44 per-point steps of the whole formula's 66, split 16, Rayleigh 9)
MODELS = tuple(itertools.product((0.0, 1.0), repeat=2))


def _model_formulas(ng, gin, sources):
    """shading.RESULTS' sockets: an Index Switch each picking the formula of the cloud's
    model (MODELS, by the Split Phase and Multiple Scattering inputs), or the whole formula
    where either input is neither 0 nor 1. A switch with a single-value index evaluates only the
    input it picks, so a cloud runs its model's steps alone, with the same result (the other
    models' terms enter the whole formula multiplied by 0)."""
    steps, results = shading.PHASE_STEPS + shading.FINISH_STEPS, shading.RESULTS
    formulas = [(steps, {r: r for r in results})]
    formulas += [shading.specialise(steps, {"split": split, "multiple": multiple}, results)
                 for split, multiple in MODELS]
    index = _model_index(ng, gin)
    switches = []
    for i, _result in enumerate(results):
        switch = _new_node(ng.nodes, "GeometryNodeIndexSwitch", 300, -1600 - 250 * i)
        switch.data_type = "VECTOR"
        while len(switch.index_switch_items) < len(formulas):
            switch.index_switch_items.new()
        _link(ng, *index, switch, "Index")
        switches.append(switch)
    for k, (model_steps, out) in enumerate(formulas):
        names = tuple(v for v in out.values() if isinstance(v, str))
        built = dict(zip(names, _formula_nodes(ng, model_steps, sources, names, dy=-1200 * k),
                         strict=True))
        for switch, result in zip(switches, results, strict=True):
            value = out[result]
            if isinstance(value, str):
                ng.links.new(built[value][0].outputs[built[value][1]], switch.inputs[k + 1])
            else:  # the model's result is a constant (zero: no beam or peak but multiple's)
                switch.inputs[k + 1].default_value = value
    return tuple((switch, "Output") for switch in switches)


def _model_index(ng, gin):
    """(node, output): 1 + MODELS' index of (Split Phase, Multiple Scattering) where each is 0
    or 1 exactly, else 0 (the whole formula)."""
    n = ng.nodes
    ok = None
    for k, name in enumerate(("cm_split", "cm_multiple")):
        either = _new_node(n, "ShaderNodeMath", -300, -4000 - 150 * k, "ADD")
        for slot, value in enumerate((0.0, 1.0)):
            same = _new_node(n, "ShaderNodeMath", -500, -4000 - 150 * k - 60 * slot, "COMPARE")
            _link(ng, gin, CONSTANT_LABELS[name], same, 0)
            same.inputs[1].default_value, same.inputs[2].default_value = value, 0.0
            _link(ng, same, "Value", either, slot)
        if ok is not None:
            both = _new_node(n, "ShaderNodeMath", -150, -4000, "MULTIPLY")
            _link(ng, ok, "Value", both, 0)
            _link(ng, either, "Value", both, 1)
            either = both
        ok = either
    # MODELS' order: (split, multiple) -> 2 split + multiple
    which = _new_node(n, "ShaderNodeMath", -300, -4300, "MULTIPLY_ADD")
    _link(ng, gin, CONSTANT_LABELS["cm_split"], which, 0)
    which.inputs[1].default_value = 2.0
    _link(ng, gin, CONSTANT_LABELS["cm_multiple"], which, 2)
    first = _new_node(n, "ShaderNodeMath", -150, -4300, "ADD")
    first.inputs[1].default_value = 1.0
    _link(ng, which, "Value", first, 0)
    index = _new_node(n, "ShaderNodeMath", 0, -4200, "MULTIPLY")
    _link(ng, ok, "Value", index, 0)
    _link(ng, first, "Value", index, 1)
    return index, "Value"


#: the point attributes the instances need not carry: the material reads none of them and the
#: group has read them (cm_radius stays: the instances' scale reads it on the points)
UNREAD_ON_INSTANCES = tuple(v for v in (*POINT_VECTORS, "cm_tau") if v not in RAMP_GRADIENTS)


def _unread_removed(ng, points):
    """Remove UNREAD_ON_INSTANCES from ``points`` so that Instance on Points does not copy them
    to every instance (the material reads only the packs and RAMP_GRADIENTS)."""
    for i, name in enumerate(UNREAD_ON_INSTANCES):
        drop = _new_node(ng.nodes, "GeometryNodeRemoveAttribute", 800 + 150 * i, -1400)
        drop.inputs["Name"].default_value = name
        ng.links.new(points.outputs[0], drop.inputs["Geometry"])
        points = drop
    return points


#: how far (in radii, at most) a billboard is moved toward the camera so that no two share a
#: plane; far below what a render shows (a 1e-4 change of its size on screen at 100 radii away)
OFF_PLANE = 0.01
#: the golden ratio's fraction: index x this, mod 1, spreads neighbouring indices far apart
_GOLDEN = 0.6180339887498949


def _off_plane(ng, points, view_axis, radius):
    """Move each point OFF_PLANE x cm_radius x frac(index x golden ratio) along ``view_axis``
    (the camera's +Z): with billboards parallel to the image plane, a fill's lattice puts many
    in one plane, and a ray tracer's next hit after one of them misses the others there (Cycles
    drew holes: a third of the opacity lost). The instance's centre moves with it, so the
    material's light across the billboard (about Object Info > Location) is unchanged."""
    n = ng.nodes
    node = functools.partial(_new_node, n)
    index = node("GeometryNodeInputIndex", -100, -1200)
    spread = node("ShaderNodeMath", 50, -1200, "MULTIPLY")
    spread.inputs[1].default_value = _GOLDEN
    _link(ng, index, "Index", spread, 0)
    frac = node("ShaderNodeMath", 200, -1200, "FRACT")
    _link(ng, spread, "Value", frac, 0)
    step = node("ShaderNodeMath", 350, -1200, "MULTIPLY")
    _link(ng, frac, "Value", step, 0)
    _link(ng, radius, "Attribute", step, 1)
    offset = node("ShaderNodeVectorMath", 500, -1200, "SCALE")
    _link(ng, view_axis, "Vector", offset, 0)
    scaled = node("ShaderNodeMath", 350, -1350, "MULTIPLY")
    scaled.inputs[1].default_value = OFF_PLANE
    _link(ng, step, "Value", scaled, 0)
    _link(ng, scaled, "Value", offset, "Scale")
    moved = node("GeometryNodeSetPosition", 650, -1200)
    ng.links.new(points.outputs[0], moved.inputs["Geometry"])
    _link(ng, offset, "Vector", moved, "Offset")
    return moved


#: the billboard's shape: an octagon around the disc where its optical depth is above TAU_CUTOFF
#: (nothing is drawn outside it, see _build_material), its inradius rounded up to one of
#: SHAPE_LEVELS steps of the quad's half side, never larger than the quad's inscribed octagon
#: (where the disc reaches past the quad's inscribed circle, tau > TAU_CUTOFF e^8, the Gaussian
#: is cut there, as cm.composite cuts it; docs/rendering.md, "One mesh, scaled"); SHAPE_MARGIN
#: widens each disc's radius so no fragment on its rim is lost
SHAPE_LEVELS = 16
SHAPE_MARGIN = 1.01
#: an octagon's inradius over its circumradius: cos(pi / 8)
_OCTAGON_INRADIUS = math.cos(math.pi / 8)
#: the shape's size (over the quad's inscribed octagon) where tau <= TAU_CUTOFF: nothing is drawn
#: there (the material's opacity is 0), and a size of 0 would make the instance's matrix singular
SHAPE_EMPTY = 1e-4


def _billboard_shape(ng, material, sides=8, y=400):
    """The one mesh every point instances: the quad's inscribed octagon (inradius 1/2 in the unit
    quad's plane and coordinates, side 1, centred; edges facing +-x, +-y and the diagonals),
    carrying ``cm_uv`` = position + 0.5 (the unit quad's UV map). Each instance scales it in
    its plane by the size :func:`_shape_scale` picks and along its normal by the quad's side,
    from which the material recovers the quad's coordinates (``_build_material``). ``sides``:
    a regular polygon of that many sides and the same inradius instead (renders' triangle and quad,
    :func:`_render_shapes`); ``y``: its nodes' place in the editor."""
    n = ng.nodes
    node = functools.partial(_new_node, n)
    octagon = node("GeometryNodeMeshCircle", -1500, y)
    octagon.fill_type = "NGON"
    octagon.inputs["Vertices"].default_value = sides
    inradius = _OCTAGON_INRADIUS if sides == 8 else math.cos(math.pi / sides)
    octagon.inputs["Radius"].default_value = 0.5 / inradius  # inradius 1/2
    turn = node("GeometryNodeTransform", -1300, y)  # edges facing +-x, +-y, and diagonals
    turn.inputs["Rotation"].default_value = (0.0, 0.0, math.pi / sides)
    _link(ng, octagon, "Mesh", turn, "Geometry")
    pos = node("GeometryNodeInputPosition", -1300, y - 150)
    uv = node("ShaderNodeVectorMath", -1100, y - 150, "ADD")
    uv.inputs[1].default_value = (0.5, 0.5, 0.0)
    _link(ng, pos, "Position", uv, 0)
    store = node("GeometryNodeStoreNamedAttribute", -1100, y)
    store.data_type = "FLOAT2"
    store.domain = "CORNER"
    store.inputs["Name"].default_value = "cm_uv"
    _link(ng, turn, "Geometry", store, "Geometry")
    _link(ng, uv, "Vector", store, "Value")
    setmat = node("GeometryNodeSetMaterial", -400, y)
    setmat.inputs["Material"].default_value = material
    _link(ng, store, "Geometry", setmat, "Geometry")
    return setmat


def _shape_size(ng):
    """(node, output): the size of each point's octagon over the quad's inscribed one: the
    smallest octagon around the disc where the optical depth tau exp(-b^2 / 2 sigma^2) exceeds
    TAU_CUTOFF, b < sigma sqrt(2 ln(tau / TAU_CUTOFF)) (cm.composite's reach), its inradius
    rounded up to a multiple of 1 / SHAPE_LEVELS of the quad's half side (QUAD_SIZE sigma), at
    most 1 (the quad's inscribed octagon), tau the stored (near-faded) cm_tau, LIGHT_PACK's alpha;
    SHAPE_EMPTY where tau <= TAU_CUTOFF. _point_colour stores it as COLOUR_PACK's alpha."""
    n = ng.nodes

    def math_node(op, x, b=None, y=-1000):
        m = _new_node(n, "ShaderNodeMath", x, y, op)
        if b is not None:
            m.inputs[1].default_value = b
        return m

    pack = _named_attribute(n, LIGHT_PACK, "FLOAT_COLOR", -1050, -1000)
    tau = _new_node(n, "FunctionNodeSeparateColor", -900, -1000), "Alpha"
    _link(ng, *pack, tau[0], "Color")
    steps = [math_node("DIVIDE", -700, TAU_CUTOFF), math_node("MAXIMUM", -550, 1.0),
             math_node("LOGARITHM", -400, math.e), math_node("MULTIPLY", -250, 2.0),
             math_node("SQRT", -100),
             # the disc's radius over the quad's half side, in levels, rounded up
             math_node("MULTIPLY", 50, SHAPE_LEVELS * SHAPE_MARGIN / QUAD_SIZE),
             math_node("CEIL", 200), math_node("MINIMUM", 350, float(SHAPE_LEVELS)),
             math_node("MULTIPLY", 500, 1.0 / SHAPE_LEVELS)]
    _link(ng, *tau, steps[0], 0)
    for a, b in itertools.pairwise(steps):
        _link(ng, a, "Value", b, 0)
    shape = steps[-1]
    shape.name = shape.label = "Shape Size"
    nonzero = math_node("MAXIMUM", 800, SHAPE_EMPTY, y=-1100)
    _link(ng, shape, "Value", nonzero, 0)
    return nonzero, "Value"


def _shape_scale(ng, size):
    """(node, output): each instance's scale (side s, side s, side), side = ``size``'s value (the
    quad's side) and s the shape's size (:func:`_shape_size`) as COLOUR_PACK's alpha holds it:
    the group's where it evaluated the packs, the bake's where it kept them (nodes version 17)."""
    n = ng.nodes
    pack = _named_attribute(n, COLOUR_PACK, "FLOAT_COLOR", 650, -1200)
    alpha = _new_node(n, "FunctionNodeSeparateColor", 800, -1200)
    _link(ng, *pack, alpha, "Color")
    side = _new_node(n, "ShaderNodeMath", 950, -1100, "MULTIPLY")
    _link(ng, alpha, "Alpha", side, 0)
    _link(ng, size, "Value", side, 1)
    scale = _new_node(n, "ShaderNodeCombineXYZ", 1100, -1100)
    _link(ng, side, "Value", scale, "X")
    _link(ng, side, "Value", scale, "Y")
    _link(ng, size, "Value", scale, "Z")
    return scale, "Vector"


def _near_fade(ng, geometry, to_cam, radius):
    """Store LIGHT_PACK on the points: ``cm_light`` (``cm_beam_grad`` where the group's Multiple
    Scattering input is above 0.5) in RGB and ``cm_tau`` x smoothstep(|to camera| / cm_radius,
    NEAR_FADE) in alpha: a billboard closer than about its radius fades out
    (cm.composite.near_fade, the same rule), so a camera inside the cloud sees no wall of
    billboards and nothing pops as it flies through. ``geometry``: the group's input node (its
    Geometry and Multiple Scattering)."""
    n = ng.nodes
    dist = n.new("ShaderNodeVectorMath")
    dist.location = (-500, -700)
    dist.operation = "LENGTH"
    _link(ng, to_cam, "Vector", dist, 0)
    ratio = n.new("ShaderNodeMath")
    ratio.location = (-300, -700)
    ratio.operation = "DIVIDE"
    _link(ng, dist, "Value", ratio, 0)
    _link(ng, radius, "Attribute", ratio, 1)
    ramp = n.new("ShaderNodeMapRange")
    ramp.location = (-100, -700)
    ramp.data_type = "FLOAT"
    ramp.interpolation_type = "SMOOTHSTEP"
    ramp.clamp = True
    ramp.inputs["From Min"].default_value, ramp.inputs["From Max"].default_value = NEAR_FADE
    _link(ng, ratio, "Value", ramp, "Value")
    tau = _named_attribute(n, "cm_tau", "FLOAT", -100, -550)
    faded = _new_node(n, "ShaderNodeMath", 100, -600, "MULTIPLY")
    _link(ng, *tau, faded, 0)
    _link(ng, ramp, "Result", faded, 1)
    light = _new_node(n, "ShaderNodeSeparateXYZ", 100, -450)
    # a switch, not cm_light + multiple (cm_beam_grad - cm_light): that rounds cm_beam_grad
    # (float32, ~2e-6 relative measured)
    multiple = _new_node(n, "FunctionNodeCompare", -150, -250, "GREATER_THAN")
    multiple.data_type = "FLOAT"
    multiple.inputs["B"].default_value = 0.5
    _link(ng, geometry, CONSTANT_LABELS["cm_multiple"], multiple, "A")
    packed = _new_node(n, "GeometryNodeSwitch", 0, -350)
    packed.input_type = "VECTOR"
    _link(ng, multiple, "Result", packed, "Switch")
    _link(ng, *_named_attribute(n, "cm_light", "FLOAT_VECTOR", -300, -350), packed, "False")
    _link(ng, *_named_attribute(n, "cm_beam_grad", "FLOAT_VECTOR", -300, -450), packed, "True")
    _link(ng, packed, "Output", light, 0)
    rgba = _new_node(n, "FunctionNodeCombineColor", 200, -500)
    for axis, channel in zip("XYZ", ("Red", "Green", "Blue"), strict=True):
        _link(ng, light, axis, rgba, channel)
    _link(ng, faded, "Value", rgba, "Alpha")
    store = _new_node(n, "GeometryNodeStoreNamedAttribute", 300, -600)
    store.data_type, store.domain = "FLOAT_COLOR", "POINT"
    store.inputs["Name"].default_value = LIGHT_PACK
    _link(ng, geometry, "Geometry", store, "Geometry")
    _link(ng, rgba, "Color", store, "Value")
    return store


def _build_material(mat, realized=False) -> None:
    """The billboard material: the instances' (``INSTANCER`` reads, each instance's transform
    and location) or, ``realized``, the realized mesh's (``_realized_fragment``: the same values
    as ``GEOMETRY`` point attributes, the terms linear across a billboard interpolated)."""
    if mat.node_tree is None:  # 5.0 materials always have a tree; use_nodes is deprecated
        mat.use_nodes = True
    mat.surface_render_method = "BLENDED"
    mat.use_backface_culling = False
    nt = mat.node_tree
    nt.nodes.clear()
    n = nt.nodes

    def attr(name, kind, y):
        a = n.new("ShaderNodeAttribute")
        a.attribute_type = kind
        a.attribute_name = name
        a.location = (-1200, y)
        return a

    def math(op, y, x, b=None):
        m = n.new("ShaderNodeMath")
        m.operation = op
        m.location = (x, y)
        if b is not None:
            m.inputs[1].default_value = b
        return m

    def vmath(op, y, x):
        m = n.new("ShaderNodeVectorMath")
        m.operation = op
        m.location = (x, y)
        return m

    if realized:
        return _realized_fragment(nt, attr, math, vmath)
    uv = attr("cm_uv", "GEOMETRY", -500)
    # the colours the group computed per billboard (the shading formula, _point_colour), the
    # near-faded optical depth (LIGHT_PACK's alpha) and the three gradients across it
    kind = "INSTANCER"
    colours = [(attr(name, kind, 1300 + 150 * i), "Vector") for i, name in enumerate(COLOUR_PACKS)]
    light = attr(LIGHT_PACK, kind, 1150)
    tau, beam_grad = (light, "Alpha"), (light, "Vector")
    light_grad, peak_grad = ((attr(name, kind, 1000 - 150 * i), "Vector")
                             for i, name in enumerate(RAMP_GRADIENTS))

    # The fragment in the quad's coordinates (centred, side 1): the shape's cm_uv - 0.5 times the
    # shape's size s (the instance's scale in its plane over its scale along its normal, the
    # quad's side; _shape_scale) and the quad's side in world units
    side, size = _instance_sides(nt)
    shape = math("DIVIDE", -700, -1200)
    _link(nt, side, "Value", shape, 0)
    _link(nt, size, "Value", shape, 1)
    shape, centre = (shape, "Value"), (_new_node(n, "ShaderNodeObjectInfo", 1200, -600),
                                       "Location")
    offset = vmath("SUBTRACT", -500, -1200)
    offset.inputs[1].default_value = (0.5, 0.5, 0.0)
    _link(nt, uv, "Vector", offset, 0)
    centred = vmath("SCALE", -500, -1000)
    _link(nt, offset, "Vector", centred, 0)
    _link(nt, *shape, centred, "Scale")
    b2 = vmath("DOT_PRODUCT", -500, -800)
    _link(nt, centred, "Vector", b2, 0)
    _link(nt, centred, "Vector", b2, 1)
    alpha = _opacity(nt, math, (b2, "Value"), tau)
    # the colour ramped with cm_light_grad, multiple scattering's beam with cm_beam_grad
    # (LIGHT_PACK's RGB there) and its forward peak with cm_peak_grad (zeros in the other models)
    view = _view_depth(nt, tau, (size, "Value"), centre)
    ramps = ((light_grad, LOG_CLAMP), (beam_grad, shading.BEAM_LOG_CLAMP),
             (peak_grad, shading.BEAM_LOG_CLAMP))
    ramped = [_light_across(nt, colour, grad, view, -1400 * i, limit)
              for i, (colour, (grad, limit)) in enumerate(zip(colours, ramps, strict=True))]
    _emit_over(nt, _summed(nt, ramped), alpha)


def _summed(nt, vectors):
    """(node, output): the sum of ``vectors`` ((node, output) each) by Vector Math ADDs."""
    total = vectors[0]
    for i, v in enumerate(vectors[1:]):
        add = _new_node(nt.nodes, "ShaderNodeVectorMath", 3100, 300 - 150 * i, "ADD")
        _link(nt, *total, add, 0)
        _link(nt, *v, add, 1)
        total = add, "Vector"
    return total


def _opacity(nt, math, b2, tau):
    """The Gaussian's opacity, 1 - exp(-tau exp(-b^2 / (2 sigma^2))), and 0 where its optical
    depth is below TAU_CUTOFF; ``b2`` ((node, output)): |q|^2, q the fragment in the quad's
    coordinates (centred, side 1): the quad spans 4 sigma each way, so b / sigma = 8 |q|."""
    arg = math("MULTIPLY", -500, -600, -32.0)
    _link(nt, *b2, arg, 0)
    gauss = math("EXPONENT", -500, -400)
    _link(nt, arg, "Value", gauss, 0)
    depth = math("MULTIPLY", -400, -200)
    _link(nt, gauss, "Value", depth, 0)
    _link(nt, *tau, depth, 1)
    neg = math("MULTIPLY", -400, 0, -1.0)
    _link(nt, depth, "Value", neg, 0)
    trans = math("EXPONENT", -400, 200)
    _link(nt, neg, "Value", trans, 0)
    opacity = math("SUBTRACT", -400, 400)
    opacity.inputs[0].default_value = 1.0
    _link(nt, trans, "Value", opacity, 1)
    # Nothing where the optical depth is below TAU_CUTOFF, as cm.composite's billboards stop
    # there: in EEVEE a fragment of opacity ~0 still took about 3e-4 of the light behind it
    # (measured; about half-float's 2^-11 step below 1), a fine fill's interior a few percent
    # (docs/sources.md, "EEVEE's faint fragments")
    inside = math("GREATER_THAN", -250, 500, TAU_CUTOFF)
    _link(nt, depth, "Value", inside, 0)
    alpha = math("MULTIPLY", -400, 600)
    _link(nt, opacity, "Value", alpha, 0)
    _link(nt, inside, "Value", alpha, 1)
    return alpha, "Value"


def _emit_over(nt, colour, alpha):
    """The material's output: ``colour``'s emission mixed over transparency by ``alpha``."""
    n = nt.nodes
    emit = n.new("ShaderNodeEmission")
    emit.location = (1800, 300)
    emit.inputs["Strength"].default_value = 1.0
    _link(nt, *colour, emit, "Color")
    transparent = n.new("ShaderNodeBsdfTransparent")
    transparent.location = (1800, 0)
    mix = n.new("ShaderNodeMixShader")
    mix.location = (2000, 100)
    _link(nt, *alpha, mix, "Fac")
    _link(nt, transparent, "BSDF", mix, 1)
    _link(nt, emit, "Emission", mix, 2)
    out = n.new("ShaderNodeOutputMaterial")
    out.location = (2200, 100)
    _link(nt, mix, "Shader", out, "Surface")


def _realized_fragment(nt, attr, math, vmath):
    """The realized billboards' fragment (``_build_material``'s, from the mesh's attributes,
    FRAGMENT_PACKS interpolated from the vertices, _fragment_terms): the instanced one's
    opacity and three light ramps with the terms linear across the billboard read, not computed:
    colour x exp(clamp((G s . to eye) sqrt(max(L - |q|^2, 0)) + G . (P - c), +-limit)) per ramp,
    G s a gradient times the quad's side s, L = ln(max(tau, 1)) / (2 QUAD_SIZE^2)."""
    kind = "GEOMETRY"
    q, light, beam, peak = (attr(name, kind, 700 - 150 * i)
                            for i, name in enumerate(FRAGMENT_PACKS))
    b2 = vmath("DOT_PRODUCT", -500, -800)
    _link(nt, q, "Vector", b2, 0)
    _link(nt, q, "Vector", b2, 1)
    alpha = _opacity(nt, math, (b2, "Value"), (attr(LIGHT_PACK, kind, 1150), "Alpha"))
    alpha = _octagon_cut(nt, math, vmath, (q, "Vector"), alpha)
    ahead2 = math("SUBTRACT", -800, 1400)
    _link(nt, beam, "Alpha", ahead2, 0)
    _link(nt, b2, "Value", ahead2, 1)
    ahead2_pos = math("MAXIMUM", -800, 1550, 0.0)
    _link(nt, ahead2, "Value", ahead2_pos, 0)
    ahead = math("SQRT", -800, 1700)
    _link(nt, ahead2_pos, "Value", ahead, 0)
    geo = _new_node(nt.nodes, "ShaderNodeNewGeometry", 1200, -400)
    ramps = ((COLOUR_PACK, (light, "Vector"), (q, "Alpha"), LOG_CLAMP),
             (BEAM_PACK, (beam, "Vector"), (light, "Alpha"), shading.BEAM_LOG_CLAMP),
             (PEAK_PACK, (peak, "Vector"), (peak, "Alpha"), shading.BEAM_LOG_CLAMP))
    ramped = []
    for i, (colour, grad, across, limit) in enumerate(ramps):
        toward = vmath("DOT_PRODUCT", -1000 - 300 * i, 1550)
        _link(nt, *grad, toward, 0)
        _link(nt, geo, "Incoming", toward, 1)
        change = math("MULTIPLY_ADD", -1000 - 300 * i, 2450)
        _link(nt, toward, "Value", change, 0)
        _link(nt, ahead, "Value", change, 1)
        _link(nt, *across, change, 2)
        clamp = _new_node(nt.nodes, "ShaderNodeClamp", 2600, -1000 - 300 * i)
        clamp.inputs["Min"].default_value, clamp.inputs["Max"].default_value = -limit, limit
        _link(nt, change, "Value", clamp, "Value")
        factor = math("EXPONENT", -1000 - 300 * i, 2750)
        _link(nt, clamp, "Result", factor, 0)
        scaled = vmath("SCALE", -1000 - 300 * i, 2900)
        _link(nt, attr(colour, kind, 1300 + 150 * i), "Vector", scaled, 0)
        _link(nt, factor, "Value", scaled, "Scale")
        ramped.append((scaled, "Vector"))
    _emit_over(nt, _summed(nt, ramped), alpha)


#: the quad's inscribed octagon's diagonal edges in the unit quad's coordinates: |x| + |y| there
_OCTAGON_DIAGONAL = math.sqrt(0.5)


def _octagon_cut(nt, math, vmath, q, alpha):
    """(node, output): ``alpha`` and 0 where the fragment lies past the quad's inscribed
    octagon's diagonal edges, |q_x| + |q_y| > sqrt(1/2) (``q`` (node, output): the quad's
    coordinates, 0 in z): a quad (renders' shape of a billboard cut at the octagon,
    :func:`_pick_render_shape`) drawn as that octagon; inside every smaller shape's disc it
    changes nothing."""
    size = vmath("ABSOLUTE", -1100, -800)
    _link(nt, *q, size, 0)
    taxicab = vmath("DOT_PRODUCT", -1100, -600)
    _link(nt, size, "Vector", taxicab, 0)
    taxicab.inputs[1].default_value = (1.0, 1.0, 0.0)
    inside = math("LESS_THAN", -1100, -400, _OCTAGON_DIAGONAL)
    _link(nt, taxicab, "Value", inside, 0)
    cut = math("MULTIPLY", -1100, -200)
    _link(nt, *alpha, cut, 0)
    _link(nt, inside, "Value", cut, 1)
    return cut, "Value"


def _formula_nodes(nt, steps, sources: dict, result: str, dy=0):
    """Math / Vector Math nodes for ``steps`` (cloudmatrix.shading.Step) reading ``sources``
    (name -> (node, output)); returns ``result``'s (node, output) (a tuple of them for a tuple of
    names). Laid out left to right, ``dy`` below the first row."""
    sockets = dict(sources)
    for i, step in enumerate(steps):
        node = nt.nodes.new("ShaderNodeVectorMath" if step.vector else "ShaderNodeMath")
        node.operation = step.op
        node.location = (-600 + 150 * i, 1600 + 120 * (i % 4) + dy)
        slots = (0, "Scale") if step.op == "SCALE" else (0, 1)
        for slot, arg in zip(slots, step.args, strict=True):
            if isinstance(arg, str):
                _link(nt, *sockets[arg], node, slot)
            else:
                node.inputs[slot].default_value = arg
        sockets[step.out] = (node, "Vector" if step.vector else "Value")
    return tuple(sockets[r] for r in result) if isinstance(result, tuple) else sockets[result]


def _instance_sides(nt):
    """(side, size): Vector Math LENGTH nodes of the instance's object-to-world x and z axes: its
    scale in the billboard's plane (the shape's side) and along its normal (the quad's side,
    QUAD_SIZE radii; ``_shape_scale``)."""
    out = []
    for axis, y in (((1.0, 0.0, 0.0), -1400), ((0.0, 0.0, 1.0), -1550)):
        unit = _new_node(nt.nodes, "ShaderNodeVectorTransform", -1200, y)
        unit.vector_type, unit.convert_from, unit.convert_to = "VECTOR", "OBJECT", "WORLD"
        unit.inputs["Vector"].default_value = axis
        length = _new_node(nt.nodes, "ShaderNodeVectorMath", -1000, y, "LENGTH")
        _link(nt, unit, "Vector", length, 0)
        out.append(length)
    return tuple(out)


def _view_depth(nt, tau, size, centre):
    """(Geometry node, P - c, h) that every light ramp of a fragment shares: P the fragment
    (Geometry > Position), c the instance's Object Info > Location, h = sqrt(max(2 ln(tau)
    sigma^2 - |P - c|^2, 0)) how far in front of the billboard the view ray reaches optical
    depth ~1 (cm.composite.visible_height); sigma = ``size`` / (2 QUAD_SIZE), ``size`` ((node,
    output)) the instance's scale along its normal, QUAD_SIZE radii = 2 QUAD_SIZE sigma; ``tau``
    likewise the near-faded optical depth."""
    n = nt.nodes
    node = functools.partial(_new_node, n)
    geo = node("ShaderNodeNewGeometry", 1200, -400)
    offset = node("ShaderNodeVectorMath", 1400, -450, "SUBTRACT")
    _link(nt, geo, "Position", offset, 0)
    _link(nt, *centre, offset, 1)
    # h^2 = 2 ln(max(tau, 1)) sigma^2 - b^2
    sigma = node("ShaderNodeMath", 1550, -800, "DIVIDE")
    sigma.inputs[1].default_value = 2.0 * QUAD_SIZE
    _link(nt, *size, sigma, 0)
    sigma2 = node("ShaderNodeMath", 1700, -800, "MULTIPLY")
    _link(nt, sigma, "Value", sigma2, 0)
    _link(nt, sigma, "Value", sigma2, 1)
    tau1 = node("ShaderNodeMath", 1400, -1000, "MAXIMUM")
    tau1.inputs[1].default_value = 1.0
    _link(nt, *tau, tau1, 0)
    ln_tau = node("ShaderNodeMath", 1550, -1000, "LOGARITHM")
    ln_tau.inputs[1].default_value = math.e
    _link(nt, tau1, "Value", ln_tau, 0)
    front2 = node("ShaderNodeMath", 1850, -900, "MULTIPLY")
    _link(nt, ln_tau, "Value", front2, 0)
    _link(nt, sigma2, "Value", front2, 1)
    b2 = node("ShaderNodeVectorMath", 1550, -600, "DOT_PRODUCT")
    _link(nt, offset, "Vector", b2, 0)
    _link(nt, offset, "Vector", b2, 1)
    h2 = node("ShaderNodeMath", 2000, -800, "MULTIPLY_ADD")  # 2 front2 - b^2 ...
    h2.inputs[1].default_value = 2.0
    _link(nt, front2, "Value", h2, 0)
    neg_b2 = node("ShaderNodeMath", 1850, -650, "MULTIPLY")
    neg_b2.inputs[1].default_value = -1.0
    _link(nt, b2, "Value", neg_b2, 0)
    _link(nt, neg_b2, "Value", h2, 2)
    h2_pos = node("ShaderNodeMath", 2150, -800, "MAXIMUM")
    h2_pos.inputs[1].default_value = 0.0
    _link(nt, h2, "Value", h2_pos, 0)
    ahead = node("ShaderNodeMath", 2300, -800, "SQRT")
    _link(nt, h2_pos, "Value", ahead, 0)
    return geo, (offset, "Vector"), (ahead, "Value")


def _light_across(nt, color, grad, view, dy=0, limit=LOG_CLAMP):
    """``color`` ((node, output)) x exp(clamp(G . (P - c) + (G . to eye) h, +-limit)), G a
    light gradient (``grad``, (node, output): cm_light_grad, cm_beam_grad for the beam's part,
    cm_peak_grad for its forward peak): the light where the eye sees the metaball, as
    cm.composite. ``view``: the fragment's (Geometry node, P - c, h) from :func:`_view_depth`,
    shared by the ramps. ``dy``: the nodes' offset in the editor (a ramp below the one before).
    ``limit``: the clamp (LOG_CLAMP; the beam's and the peak's shading.BEAM_LOG_CLAMP, as
    cm.composite)."""
    n = nt.nodes

    def node(kind, x, y, op=None):
        return _new_node(n, kind, x, y + dy, op)

    geo, offset, ahead = view
    across = node("ShaderNodeVectorMath", 1550, -300, "DOT_PRODUCT")
    _link(nt, *grad, across, 0)
    _link(nt, *offset, across, 1)
    toward = node("ShaderNodeVectorMath", 1550, -150, "DOT_PRODUCT")
    _link(nt, *grad, toward, 0)
    _link(nt, geo, "Incoming", toward, 1)
    change = node("ShaderNodeMath", 2450, -300, "MULTIPLY_ADD")  # toward * h + across
    _link(nt, toward, "Value", change, 0)
    _link(nt, *ahead, change, 1)
    _link(nt, across, "Value", change, 2)
    clamp = node("ShaderNodeClamp", 2600, -300)
    clamp.inputs["Min"].default_value = -limit
    clamp.inputs["Max"].default_value = limit
    _link(nt, change, "Value", clamp, "Value")
    factor = node("ShaderNodeMath", 2750, -300, "EXPONENT")
    _link(nt, clamp, "Result", factor, 0)
    scaled = node("ShaderNodeVectorMath", 2900, 300, "SCALE")
    _link(nt, *color, scaled, 0)
    _link(nt, factor, "Value", scaled, "Scale")
    return scaled, "Vector"


def _up_to_date(idb) -> bool:
    return idb.get(VERSION_KEY, 0) >= VERSION


def ensure_material(realized=False) -> bpy.types.Material:
    """Get or create (and upgrade) the shared billboard material: the instances' or, with
    ``realized``, the realized billboards' (renders: ``_realize_switch``)."""
    kind = "billboard_material_realized" if realized else "billboard_material"
    mat = _find(bpy.data.materials, kind)
    if mat is None:
        mat = bpy.data.materials.new(REALIZED_MATERIAL_NAME if realized else MATERIAL_NAME)
        mat[TAG] = kind
    if not _up_to_date(mat) or mat.node_tree is None or not mat.node_tree.nodes:
        _build_material(mat, realized)
        mat[VERSION_KEY] = VERSION
    return mat


def ensure_group() -> bpy.types.GeometryNodeTree:
    """Get or create (and upgrade) the shared billboard Geometry Nodes group."""
    mat, realized = ensure_material(), ensure_material(realized=True)
    ng = _find(bpy.data.node_groups, "billboard_group")
    if ng is not None and ng.bl_idname != "GeometryNodeTree":
        del ng[TAG]  # a tree of another type took our tag: leave it alone, make ours
        ng = None
    if ng is None:
        ng = bpy.data.node_groups.new(GROUP_NAME, "GeometryNodeTree")
        ng[TAG] = "billboard_group"
    old_version = ng.get(VERSION_KEY, 0)
    if not _up_to_date(ng) or not ng.nodes or not _has_constant_inputs(ng):
        kept = _kept_inputs(ng)
        _build_group(ng, mat, realized)
        ng[INPUTS_KEY] = {item.name: item.identifier for item in _inputs(ng)}
        _carry_inputs(ng, kept, old_version)
        ng[VERSION_KEY] = VERSION
        _GROUP_BUILDS[0] += 1
    return ng


#: how many times this session (re)built the group (``lighting._set_modifier`` keys on it)
_GROUP_BUILDS = [0]
#: group key: each input's identifier by name at the build, so that an input a user renamed is
#: still found (a rebuild gives every socket a new identifier, and a modifier keeps its values by
#: identifier: without the carry every cloud sharing the group would drop to the defaults)
INPUTS_KEY = "cloudmatrix_inputs"
#: what the last rebuild could not carry (an input new or renamed in this version, one whose type
#: changed, one no longer there): one line each, also printed
REBUILD_NOTES: list[str] = []
#: a modifier property beside an input's value: the input read from an attribute instead
_ATTRIBUTE_KEYS = ("_use_attribute", "_attribute_name")


def _inputs(ng):
    return [item for item in ng.interface.items_tree if item.item_type == "SOCKET"
            and item.in_out == "INPUT" and item.socket_type != "NodeSocketGeometry"]


def _kept_inputs(ng) -> dict:
    """What a rebuild carries across: the old inputs {identifier: (name, socket type)}, the
    identifiers the last build gave each name, and each modifier's values by old identifier."""
    old = {item.identifier: (item.name, item.socket_type) for item in _inputs(ng)}
    mods = []
    for ob in bpy.data.objects:
        if ob.library is not None:
            continue  # linked: its modifiers are not ours to write
        for mod in ob.modifiers:
            if mod.type == "NODES" and mod.node_group == ng:
                values = {key: _plain(mod[key]) for ident in old
                          for key in (ident, *(ident + k for k in _ATTRIBUTE_KEYS)) if key in mod}
                mods.append((ob, mod, values))
    return {"old": old, "built": dict(ng.get(INPUTS_KEY, {})), "mods": mods}


def _plain(value):
    return value.to_list() if hasattr(value, "to_list") else value


def _source_of(name, socket_type, kept) -> str | None:
    """The old identifier whose values the new input ``name`` takes: the one the last build gave
    that name (the user may have renamed it since), else an old input of that name; None where
    neither is there or its type differs."""
    old = kept["old"]
    ident = kept["built"].get(name)
    if ident not in old:
        ident = next((i for i, (n, _t) in old.items() if n == name), None)
    return ident if ident is not None and old[ident][1] == socket_type else None


def _carry_inputs(ng, kept, old_version) -> None:
    """Give every modifier of the rebuilt group its old input values by name (identifier for an
    input the user renamed); an input with no old value gets its default, with a note. The
    baked view (VIEW_INPUTS) is not carried: the group evaluates the packs until the next write
    sets the view (packs of an older tree are not this one's); nor is the cull's view
    (CULL_INPUTS): renders draw every billboard until the next render finds the hidden ones."""
    REBUILD_NOTES.clear()
    if not kept["mods"]:
        return
    view = {**dict(VIEW_INPUTS), **dict(CULL_INPUTS)}
    sources = {item.name: None if item.name in view else _source_of(
        item.name, item.socket_type, kept) for item in _inputs(ng)}
    misfits = set()
    for item in _inputs(ng):
        for _ob, mod, values in kept["mods"]:
            if not _carry(mod, item, sources[item.name], values) and sources[item.name]:
                misfits.add(item.name)
    users = ", ".join(sorted({ob.name for ob, _mod, _values in kept["mods"]}))
    REBUILD_NOTES.extend(
        f"input '{name}' is new in node tree version {VERSION} (or its type changed): {users} "
        f"start at its default" for name, src in sources.items() if src is None and name not in view)
    REBUILD_NOTES.extend(
        f"input '{name}' of version {old_version} is gone: its values on {users} are dropped"
        for ident, (name, _t) in kept["old"].items()
        if ident not in sources.values() and name not in view)
    REBUILD_NOTES.extend(f"input '{name}': a value did not fit the new socket, so it starts "
                         f"at its default" for name in sorted(misfits))
    for note in REBUILD_NOTES:
        print(f"CloudMatrix: billboard group rebuilt: {note}")
    for ob, _mod, _values in kept["mods"]:
        ob.update_tag()


def _carry(mod, item, src, values) -> bool:
    """The new input ``item`` of ``mod``: the old values of identifier ``src`` (the value and
    its attribute settings), else the socket's default. True where the old values came across."""
    if src is not None and src in values:
        try:
            for k in ("", *_ATTRIBUTE_KEYS):
                if src + k in values:
                    _assign(mod, item.identifier + k, values[src + k])
            return True
        except (TypeError, ValueError):
            pass  # a value the new socket does not take: its default (noted)
    if hasattr(item, "default_value"):
        mod[item.identifier] = _plain(item.default_value)
    return False


def _assign(mod, key, value) -> None:
    """``mod[key] = value`` in the type of the property there (Blender 5.0 gives a modifier's
    ``_use_attribute`` flags back as ints from a saved file; a new Boolean property refuses an
    int)."""
    old = mod.get(key)
    if isinstance(old, (bool, int, float)) and isinstance(value, (bool, int, float)):
        value = type(old)(value)
    mod[key] = value


def group_builds() -> int:
    return _GROUP_BUILDS[0]


def _has_constant_inputs(ng) -> bool:
    """Every ``CLOUD_CONSTANTS``, ``VIEW_INPUTS`` and ``CULL_INPUTS`` input is there (a user may
    have removed or renamed one)."""
    items = ng.interface.items_tree
    return all(label in items for label in (*CONSTANT_LABELS.values(), *dict(VIEW_INPUTS),
                                            INSTANCED_INPUT, *dict(CULL_INPUTS)))


def ensure_modifier(obj: bpy.types.Object) -> bpy.types.Modifier:
    """Give ``obj`` the billboard modifier (once) pointing at the current group."""
    ng = ensure_group()
    mod = obj.modifiers.get(MODIFIER_NAME)
    if mod is None or mod.type != "NODES":
        mod = obj.modifiers.new(MODIFIER_NAME, "NODES")
    if mod.node_group != ng:
        mod.node_group = ng
    return mod


def set_constants(obj: bpy.types.Object, values: dict) -> bool:
    """Set the cloud's modifier inputs (``CLOUD_CONSTANTS`` by attribute name); True if any
    changed (then the object is tagged for re-evaluation; unchanged values tag nothing)."""
    return _set_inputs(obj, ensure_modifier(obj),
                       {label: float(values[name]) for name, label, _default in CLOUD_CONSTANTS})


def set_baked_view(obj: bpy.types.Object, view) -> bool:
    """Set the modifier's VIEW_INPUTS: ``view`` = (camera location in the cloud's space, the
    cloud's XYZ Euler angles) that the PACKS the points carry were made for, or None (the group
    evaluates them). True if any changed (the object is then tagged). The modifier's group as it
    is where it has these inputs (``set_constants`` has made it the current one)."""
    mod = _modifier_with(obj, VIEW_INPUTS)
    values = {"Baked Packs": 0.0 if view is None else 1.0}
    if view is not None:
        values.update({"Baked Camera": [float(v) for v in view[0]],
                       "Baked Turn": [float(v) for v in view[1]]})
    return _set_inputs(obj, mod, values)


def set_cull_view(obj: bpy.types.Object, view: dict | None) -> bool:
    """Set the modifier's CULL_INPUTS: ``view`` {label: 3 floats} (every one but Cull View) the
    points' HIDDEN was found for, or None (renders draw every billboard). True if any changed
    (the object is then tagged)."""
    mod = _modifier_with(obj, CULL_INPUTS)
    values = {"Cull View": 0.0 if view is None else 1.0}
    if view is not None:
        values.update({label: [float(v) for v in view[label]] for label, _t in CULL_INPUTS[1:]})
    return _set_inputs(obj, mod, values)


def _modifier_with(obj, inputs) -> bpy.types.Modifier:
    """The cloud's modifier as it is where its group has every one of ``inputs`` ((label,
    socket type)), else :func:`ensure_modifier`'s (the current group's)."""
    mod = obj.modifiers.get(MODIFIER_NAME)
    if mod is None or mod.node_group is None or not all(
            label in mod.node_group.interface.items_tree for label, _type in inputs):
        mod = ensure_modifier(obj)
    return mod


def _set_inputs(obj, mod, values: dict) -> bool:
    """Set the modifier's inputs by label (a float or a list of floats each); True if any
    changed (then the object is tagged for re-evaluation; unchanged values tag nothing)."""
    items = mod.node_group.interface.items_tree
    changed = False
    for label, value in values.items():
        ident = items[label].identifier
        old = mod.get(ident)
        if old is None or (list(old) if isinstance(value, list) else old) != value:
            mod[ident] = value
            changed = True
    if changed:
        obj.update_tag()
    return changed


def get_constants(obj: bpy.types.Object) -> dict:
    """The cloud's modifier inputs by attribute name (defaults where the modifier has none)."""
    mod = obj.modifiers.get(MODIFIER_NAME)
    items = mod.node_group.interface.items_tree if mod is not None and mod.node_group else {}
    out = {}
    for name, label, default in CLOUD_CONSTANTS:
        ident = items[label].identifier if label in items else None
        out[name] = float(mod.get(ident, default)) if ident is not None else default
    return out


def upgrade_all() -> None:
    """Upgrade old node groups/materials in the current file (called on load)."""
    if _find(bpy.data.node_groups, "billboard_group") or _find(
        bpy.data.materials, "billboard_material"
    ):
        ensure_group()

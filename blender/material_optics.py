"""The source's volume material -> the cloud's optics (issue 9, item 3).

Reads the shader that the active Material Output's Volume socket gets, when it is one plain node:
Principled Volume, Volume Scatter (Henyey-Greenstein phase) or Volume Absorption, with none of the
inputs that matter linked. The numbers are translated by ``cloudmatrix.volume_optics`` (Cycles'
convention: Density x grid value = extinction per scene unit). Anything else -- a texture or math
node on an input, two shaders mixed, no material -- is reported as the reason the cloud falls back
to its own settings, so the panel can say so.
"""

from __future__ import annotations

from ..cloudmatrix import volume_optics as vo

#: inputs of each plain volume shader that decide the optics (linked ones make it unreadable)
READ_INPUTS = {
    "PRINCIPLED_VOLUME": ("Color", "Density", "Anisotropy", "Absorption Color"),
    "VOLUME_SCATTER": ("Color", "Density", "Anisotropy"),
    "VOLUME_ABSORPTION": ("Color", "Density"),
}


def _output_node(tree):
    outs = [n for n in tree.nodes if n.type == "OUTPUT_MATERIAL" and n.target in {"ALL", "CYCLES"}]
    active = [n for n in outs if n.is_active_output]
    return (active or outs or [None])[0]


def _volume_shader(mat):
    """(shader node, None) or (None, why not) for a material's volume."""
    tree = mat.node_tree
    if tree is None:
        return None, f"material '{mat.name}' has no node tree"
    out = _output_node(tree)
    if out is None:
        return None, f"material '{mat.name}' has no Material Output"
    sock = out.inputs["Volume"]
    if not sock.is_linked:
        return None, f"material '{mat.name}' has nothing in its Volume output"
    node = sock.links[0].from_node
    while node.type == "REROUTE" and node.inputs[0].is_linked:
        node = node.inputs[0].links[0].from_node
    if node.type not in READ_INPUTS:
        return None, f"material '{mat.name}': its volume is a '{node.name}' node, not a plain volume shader"
    if node.mute:
        return None, f"material '{mat.name}': '{node.name}' is muted"
    linked = [n for n in READ_INPUTS[node.type] if node.inputs[n].is_linked]
    if linked:
        return None, f"material '{mat.name}': '{node.name}' input {', '.join(linked)} is linked"
    if node.type == "VOLUME_SCATTER" and node.phase != "HENYEY_GREENSTEIN":
        return None, f"material '{mat.name}': '{node.name}' uses the {node.phase.title()} phase"
    return node, None


def _val(node, name):
    v = node.inputs[name].default_value
    return tuple(v) if hasattr(v, "__len__") else float(v)


def optics_of(mat) -> tuple[vo.VolumeOptics | None, str]:
    """(optics, description) of a material; optics None when it cannot be read (description says
    why)."""
    if mat is None:
        return None, "the source has no material"
    node, why = _volume_shader(mat)
    if node is None:
        return None, why
    if node.type == "PRINCIPLED_VOLUME":
        grid = str(node.inputs["Density Attribute"].default_value)
        opt = vo.from_principled(
            _val(node, "Density"), _val(node, "Color"), _val(node, "Absorption Color"),
            _val(node, "Anisotropy"), grid,
        )
    elif node.type == "VOLUME_SCATTER":
        opt = vo.from_scatter(_val(node, "Density"), _val(node, "Color"), _val(node, "Anisotropy"))
    else:
        opt = vo.from_absorption(_val(node, "Density"), _val(node, "Color"))
    return opt, (
        f"material '{mat.name}' ({node.name}): extinction {opt.density:.3g}/unit, "
        f"albedo {opt.albedo:.2f}, g {opt.g:.2f}"
    )


def source_material(src):
    """The material a Volume object or a fluid domain renders with (its active slot)."""
    return src.active_material if src is not None else None


def cloud_optics(props) -> tuple[vo.VolumeOptics | None, str]:
    """The optics a cloud takes from its source's material, or (None, reason) where it uses its own
    settings (Use Source Material off, a source kind without a volume material, unreadable tree)."""
    src = props.source
    if not props.use_source_material:
        return None, "cloud settings (Use Source Material is off)"
    opt, desc = optics_of(source_material(src))
    if opt is None:
        return None, f"cloud settings: {desc}"
    return opt, desc


def apply(smp, props, values, spacing: float):
    """``smp`` (a volume or fluid fill) with the material's optics when the cloud takes them:
    per-metaball peak extinction keeping each block's optical mass (Density x ``values`` per unit
    over a cube of side ``spacing``), the material's albedo and phase g. Unchanged otherwise."""
    opt, _ = cloud_optics(props)
    if opt is None:
        return smp
    smp.density = vo.block_peak_density(opt.density * values, spacing, smp.radii)
    smp.albedo, smp.g = opt.albedo, opt.g
    return smp

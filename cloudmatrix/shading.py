"""The colour a billboard scatters toward the eye, written once for both pass twos.

The formula is a few lines of arithmetic (:data:`PHASE`, :data:`FINISH`), compiled here into
:class:`Step` s: one Math or Vector Math operation each, named by the operation identifiers of
Blender's Math / Vector Math nodes. :func:`evaluate` runs the steps with NumPy (the CPU
compositor, :func:`cloudmatrix.shade`); the add-on's material builds one node per step
(``blender/nodes.py``). A change to the formula here changes both.

Inputs (per metaball; a scalar may also be one float for all):

- ``cos``: cosine between the light's travel direction and the direction toward the eye
- ``light`` (N, 3): light on the metaball before phase; ``direct`` (N, 3): its unscattered share
- ``split``: 1 = split model (:class:`cloudmatrix.SplitPhase`), 0 = Rayleigh (Eq. 4)
- ``rayleigh_weight``: Rayleigh phase blended with isotropic (1 = Eq. 4, 0 = isotropic)
- ``g_direct``, ``g_diffuse``, ``diffuse_gain``: the split model's lobes and gain
- ``ambient`` (N, 3): ambient light, added without phase; ``albedo``
- ``multiple``: 1 = multiple scattering (:class:`cloudmatrix.MultipleScatteringPhase`), 0 = the
  split / Rayleigh line above; ``peak_g``: the lobe of the light delta-M keeps in the beam
- ``beam_extra`` (N, 3), ``scattered`` (N, 3), ``flux_e``, ``flux_mu``: the solve's per-point
  terms (:class:`cloudmatrix.PointAttributes`): the forward peak's weight, the scattered light's
  fluence, and its mean direction M (flux / fluence) dotted with the direction toward the eye
  (``flux_e`` = M . to_eye) and its length (``flux_mu`` = |M| <= 0.95)

:data:`PHASE` gives ``lit``, ``beam_lit`` and ``peak_lit`` for one light (summed over the
lights); :data:`FINISH` turns the sums into ``colour`` = albedo * (lit + ambient), ``beam_colour``
= albedo * beam_lit and ``peak_colour`` = albedo * peak_lit. ``beam_lit`` is the
multiple-scattering model's beam, which a billboard ramps with the beam's own light gradient
(``PointAttributes.beam_grad``, ``cm_beam_grad``), and ``peak_lit`` its forward peak, ramped with
the peak's (``PointAttributes.peak_grad``, ``cm_peak_grad``); both zero in the other models
(docs/algorithm.md, "Light across a billboard"). A flat billboard shows colour + beam_colour +
peak_colour.
"""

from __future__ import annotations

import ast
import math
from dataclasses import dataclass

import numpy as np

#: the clamp of the beam's and the forward peak's light ramps across a billboard (``beam_colour``
#: x exp(clamp(G . (p - c), +-this)), G = ``cm_beam_grad``; ``peak_colour`` the same with
#: ``cm_peak_grad``; the other light's ramp keeps ``light_gradient.LOG_CLAMP``): cm.composite and
#: the material's beam and peak ramps (blender/nodes.py) all read it
#: (docs/evaluation.md item 13: chosen on the training clouds)
BEAM_LOG_CLAMP = 2.0

#: the scattered light's right-angle term: its lobe times 1 - RIGHT_ANGLE (1 - cos^2), cos the
#: cosine between the (dominant) light's travel and the eye: the views at right angles to the sun
#: were too bright (docs/evaluation.md item 14: chosen on the training clouds; 0 = the model before)
RIGHT_ANGLE = 0.08

#: Henyey-Greenstein phase normalised to mean 1 over the sphere (cloudmatrix.optics)
_HG = "(1 - {g} * {g}) / (1 + {g} * {g} - 2 * {g} * cos) ** 1.5"

#: the multiple-scattering model (cloudmatrix.multiple_scattering, g = g_direct): the beam with
#: the medium's lobe, delta-M's forward peak (peak_lobe, weighted by peak_weight), the scattered light
#: toward the eye: f 4 pi L(e) with L a von Mises-Fisher lobe of the fluence and mean direction
#: (kappa from |M| by Banerjee et al.'s inverse of the Langevin function), plus (1 - f) (phi +
#: 3 g' F . e) of the truncated lobe, the two times the right-angle term. The small constants keep
#: kappa -> 0 and g -> 1 finite.
MULTIPLE = f"""
forward_share = g_direct * g_direct
g_prime = (g_direct - forward_share) / (1 - forward_share + 1e-9)
hg_peak = {_HG.format(g="peak_g")}
hg_prime = {_HG.format(g="g_prime")}
peak = max(hg_peak - (1 - forward_share) * hg_prime, 0)
mu2 = flux_mu * flux_mu
widen = (3 - mu2) / (1 - mu2)
kappa = flux_mu * widen
lobe = (2 * kappa + 1e-6) * exp(flux_e * widen - kappa) / (1 - exp(-2 * kappa) + 1e-6)
right_angle = 1 - {RIGHT_ANGLE!r} * (1 - cos * cos)
ms_shape = (forward_share * lobe + (1 - forward_share) * (1 + 3 * g_prime * flux_e)) * right_angle
ms_beam = direct * hg_direct
ms_peak = beam_extra * peak
ms_lit = scattered * ms_shape
"""

#: one light's scattered light toward the eye: the split model (unscattered beam with the
#: medium's lobe, already-scattered light with a broader lobe and a gain) or Rayleigh, by split
PHASE = f"""
rayleigh = 1 + rayleigh_weight * (0.75 * (1 + cos * cos) - 1)
hg_direct = {_HG.format(g="g_direct")}
hg_diffuse = {_HG.format(g="g_diffuse")}
split_lit = direct * hg_direct + (light - direct) * (diffuse_gain * hg_diffuse)
single_lit = split_lit * split + light * (rayleigh * (1 - split))
{MULTIPLE}
lit = single_lit * (1 - multiple) + ms_lit * multiple
beam_lit = ms_beam * multiple
peak_lit = ms_peak * multiple
"""

#: the lights' summed ``lit`` plus ambient, times albedo; the beam's and the forward peak's parts
#: apart (the billboard ramps ``beam_colour`` with the beam's own gradient, ``peak_colour`` with
#: the peak's, ``colour`` with the scattered light's)
FINISH = """
colour = (lit + ambient) * albedo
beam_colour = beam_lit * albedo
peak_colour = peak_lit * albedo
"""

SCALAR_INPUTS = ("cos", "split", "rayleigh_weight", "g_direct", "g_diffuse", "diffuse_gain",
                 "albedo", "multiple", "peak_g", "flux_e", "flux_mu")
VECTOR_INPUTS = ("light", "direct", "ambient", "beam_extra", "scattered")


@dataclass(frozen=True)
class Step:
    """``out = op(*args)``. ``op``: a Math node operation (scalars: ADD, SUBTRACT, MULTIPLY,
    DIVIDE, POWER, MAXIMUM) or, with ``vector``, a Vector
    Math one (ADD, SUBTRACT of two vectors; SCALE of a vector by a scalar). ``args``: names of
    inputs or earlier steps, or float constants."""

    out: str
    op: str
    args: tuple
    vector: bool = False


_CALLS = {"max": "MAXIMUM", "exp": "POWER"}
_BINARY = {ast.Add: "ADD", ast.Sub: "SUBTRACT", ast.Mult: "MULTIPLY", ast.Div: "DIVIDE",
           ast.Pow: "POWER"}


class _Compiler:
    """Python expressions -> Steps, each operand typed scalar or vector."""

    def __init__(self, vectors):
        self.vectors = set(vectors)
        self.steps: list[Step] = []

    def line(self, target: str, expr: ast.expr) -> None:
        arg = self.expr(expr, target)
        if not isinstance(arg, str) or arg != target:
            raise ValueError(f"shading: '{target}' must be computed, not a copy")

    def expr(self, node, name=None):
        if isinstance(node, ast.Constant):
            return float(node.value)
        if isinstance(node, ast.Name):
            return node.id
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
            if isinstance(node.operand, ast.Constant):
                return -float(node.operand.value)
            node = ast.BinOp(ast.Constant(-1.0), ast.Mult(), node.operand)
        if isinstance(node, ast.Call):
            return self.call(node, name)
        if not isinstance(node, ast.BinOp) or type(node.op) not in _BINARY:
            raise ValueError(f"shading: unsupported expression {ast.unparse(node)!r}")
        a, b = self.expr(node.left), self.expr(node.right)
        out = name or f"_t{len(self.steps)}"
        self.steps.append(self._step(out, _BINARY[type(node.op)], a, b, ast.unparse(node)))
        return out

    def call(self, node, name):
        """``max(a, b)``: Math MAXIMUM; ``exp(x)``: Math POWER of e (both two-input nodes)."""
        fn = node.func.id if isinstance(node.func, ast.Name) else None
        if fn not in _CALLS or len(node.args) != 2 - (fn == "exp") or node.keywords:
            raise ValueError(f"shading: unsupported call {ast.unparse(node)!r}")
        args = [self.expr(a) for a in node.args]
        if fn == "exp":
            args = [math.e] + args
        out = name or f"_t{len(self.steps)}"
        step = self._step(out, _CALLS[fn], *args, ast.unparse(node))
        if step.vector:
            raise ValueError(f"shading: {ast.unparse(node)!r} needs scalar arguments")
        self.steps.append(step)
        return out

    def _step(self, out, op, a, b, text) -> Step:
        va, vb = self._is_vector(a), self._is_vector(b)
        if not (va or vb):
            return Step(out, op, (a, b))
        self.vectors.add(out)
        if va and vb and op in ("ADD", "SUBTRACT"):
            return Step(out, op, (a, b), vector=True)
        if op == "MULTIPLY" and va != vb:
            return Step(out, "SCALE", (a, b) if va else (b, a), vector=True)
        raise ValueError(f"shading: {text!r} is no vector operation of Vector Math")

    def _is_vector(self, arg) -> bool:
        return isinstance(arg, str) and arg in self.vectors


def compile_formula(text: str, vectors=VECTOR_INPUTS) -> tuple[Step, ...]:
    """Steps of ``text``: lines ``name = expression`` of + - * / **, max(a, b) and exp(x) on
    names and numbers;
    ``vectors`` names the vector operands (the results of vector steps are vectors too)."""
    compiler = _Compiler(vectors)
    for stmt in ast.parse(text.strip()).body:
        if not (isinstance(stmt, ast.Assign) and len(stmt.targets) == 1
                and isinstance(stmt.targets[0], ast.Name)):
            raise ValueError(f"shading: expected 'name = expression', got {ast.unparse(stmt)!r}")
        compiler.line(stmt.targets[0].id, stmt.value)
    return tuple(compiler.steps)


#: the compiled formula: PHASE's steps (inputs -> ``lit``), FINISH's (``lit`` -> ``colour``)
PHASE_STEPS = compile_formula(PHASE)
FINISH_STEPS = compile_formula(FINISH, vectors=VECTOR_INPUTS + ("lit", "beam_lit", "peak_lit"))
#: the formula's outputs (FINISH's), in the order :func:`finish_terms` returns them
RESULTS = ("colour", "beam_colour", "peak_colour")

#: a vector step's result that :func:`specialise` found to be zero
ZERO = (0.0, 0.0, 0.0)


def _zero(a) -> bool:
    return a == 0.0 or a == ZERO


def _fold(op: str, a, b):
    """What ``op(a, b)`` reduces to where an operand is a constant 0 or 1 (an argument, a
    constant, or None where nothing folds); exact for finite operands."""
    if op in ("MULTIPLY", "SCALE"):
        if _zero(a) or _zero(b):
            return ZERO if op == "SCALE" else 0.0
        if b == 1.0:
            return a
        if a == 1.0 and op == "MULTIPLY":
            return b
    elif op == "ADD" and (_zero(a) or _zero(b)):
        return b if _zero(a) else a
    elif (op == "SUBTRACT" and _zero(b)) or (op == "DIVIDE" and b == 1.0):
        return a
    if op in ("ADD", "SUBTRACT", "MULTIPLY") and all(isinstance(x, float) for x in (a, b)):
        return float(_NUMPY[op](a, b))
    return None


def specialise(steps, known: dict, results: tuple) -> tuple[tuple[Step, ...], dict]:
    """``steps`` for one model: the inputs ``known`` (name -> float, e.g. ``split`` 1 and
    ``multiple`` 0) folded in (x * 0 -> 0, x * 1 -> x, x + 0 -> x, constants computed) and the
    steps no result reads left out. Returns (steps, results): each result's name in the steps,
    or the constant it became (a float, or :data:`ZERO` for a vector). Evaluates as ``steps``
    does with ``known`` (exactly, for finite inputs): the add-on's group runs the few steps a
    cloud's model needs instead of every model's, blended by zeros."""
    alias: dict = dict(known)
    kept = []
    for step in steps:
        args = tuple(alias.get(a, a) if isinstance(a, str) else a for a in step.args)
        folded = _fold(step.op, *args)
        if folded is None:
            kept.append(Step(step.out, step.op, args, step.vector))
        else:
            alias[step.out] = folded
    out = {r: alias.get(r, r) for r in results}
    need = {v for v in out.values() if isinstance(v, str)}
    live = []
    for step in reversed(kept):
        if step.out in need:
            live.append(step)
            need.update(a for a in step.args if isinstance(a, str))
    return tuple(reversed(live)), out


_NUMPY = {"ADD": np.add, "SUBTRACT": np.subtract, "MULTIPLY": np.multiply, "DIVIDE": np.divide,
          "POWER": np.power, "MAXIMUM": np.maximum}


def _scale(vector, scalar):
    s = np.asarray(scalar, dtype=np.float64)
    return vector * (s[..., None] if s.ndim else s)


def evaluate(steps, values: dict) -> dict:
    """Run ``steps`` with NumPy on ``values`` (name -> float, (N,) or (N, 3) array); returns the
    values with every step's result added."""
    env = dict(values)

    def arg(a):
        return env[a] if isinstance(a, str) else np.asarray(a) if isinstance(a, tuple) else a

    for step in steps:
        a, b = (arg(x) for x in step.args)
        env[step.out] = _scale(a, b) if step.op == "SCALE" else _NUMPY[step.op](a, b)
    return env


def phase_terms(values: dict) -> tuple:
    """One light's (``lit``, ``beam_lit``, ``peak_lit``), each (N, 3), from the PHASE inputs."""
    env = evaluate(PHASE_STEPS, values)
    return env["lit"], env["beam_lit"], env["peak_lit"]


def phase_lit(values: dict) -> np.ndarray:
    """One light's whole light toward the eye (N, 3), ``lit`` + ``beam_lit`` + ``peak_lit`` (a
    flat billboard's), from the PHASE inputs."""
    lit, beam_lit, peak_lit = phase_terms(values)
    return lit + beam_lit + peak_lit


def finish_terms(lit, beam_lit, peak_lit, ambient, albedo) -> tuple:
    """(``colour``, ``beam_colour``, ``peak_colour``), each (N, 3): albedo * (lit + ambient),
    albedo * beam_lit, albedo * peak_lit; ``ambient`` None adds nothing."""
    ambient = np.zeros(3) if ambient is None else ambient
    env = evaluate(FINISH_STEPS, {"lit": lit, "beam_lit": beam_lit, "peak_lit": peak_lit,
                                  "ambient": ambient, "albedo": albedo})
    return tuple(env[r] for r in RESULTS)


def finish(lit, ambient, albedo) -> np.ndarray:
    """``colour`` (N, 3) = albedo * (lit + ambient); ``ambient`` None adds nothing."""
    return finish_terms(lit, np.zeros(3), np.zeros(3), ambient, albedo)[0]

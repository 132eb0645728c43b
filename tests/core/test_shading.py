"""The shading formula written once (cloudmatrix.shading): its steps against the phase functions
of cloudmatrix.optics, and the compiler's limits (only what a Math / Vector Math node does)."""

from __future__ import annotations

import numpy as np
import pytest

from cloudmatrix import optics, shading

RNG = np.random.default_rng(3)
N = 50
COS = np.concatenate([[-1.0, 0.0, 1.0], RNG.uniform(-1, 1, N - 3)])
LIGHT = RNG.uniform(0.5, 2.0, (N, 3))
DIRECT = LIGHT * RNG.uniform(0, 1, (N, 1))


#: the multiple-scattering model's inputs, off
NO_SCATTERING = {"multiple": 0.0, "peak_g": 0.0, "flux_e": 0.0, "flux_mu": 0.0,
                 "beam_extra": np.zeros(3), "scattered": np.zeros(3)}
BEAM_EXTRA = RNG.uniform(0, 0.5, (N, 3))
SCATTERED = RNG.uniform(0, 3, (N, 3))
MU = np.concatenate([[0.0, 0.95, 0.5], RNG.uniform(0, 0.95, N - 3)])
FLUX_E = MU * np.concatenate([[0.3, -1.0, 1.0], RNG.uniform(-1, 1, N - 3)])
SCATTERING = {"multiple": 1.0, "peak_g": 0.7, "flux_e": FLUX_E, "flux_mu": MU,
              "beam_extra": BEAM_EXTRA, "scattered": SCATTERED}


def _lit(**values):
    return shading.phase_lit({"cos": COS, "light": LIGHT, "direct": DIRECT, **NO_SCATTERING,
                              **values})


def test_split_model_is_direct_lobe_plus_gained_diffuse_lobe():
    """Catches a lobe given the other's g, the gain on the wrong share, or a sign of cos flipped
    (HG is not symmetric in cos)."""
    lit = _lit(split=1.0, rayleigh_weight=0.3, g_direct=0.85, g_diffuse=0.5, diffuse_gain=4.9)
    want = (DIRECT * optics.henyey_greenstein(COS, 0.85)[:, None]
            + (LIGHT - DIRECT) * 4.9 * optics.henyey_greenstein(COS, 0.5)[:, None])
    np.testing.assert_allclose(lit, want, rtol=1e-12)


@pytest.mark.parametrize("weight", [0.0, 0.4, 1.0])
def test_rayleigh_blends_eq4_with_isotropic(weight):
    """split = 0: light x (1 + w (rayleigh - 1)); w = 1 is Eq. 4, w = 0 isotropic. Catches the
    split model leaking in or the blend weight inverted."""
    lit = _lit(split=0.0, rayleigh_weight=weight, g_direct=0.85, g_diffuse=0.5,
               diffuse_gain=4.9)
    want = LIGHT * (1 + weight * (optics.rayleigh(COS) - 1))[:, None]
    np.testing.assert_allclose(lit, want, rtol=1e-12)


def test_per_metaball_split_selects_each_model():
    """split is a per-metaball value (an attribute in the shader): each row gets its own model."""
    split = (np.arange(N) % 2).astype(float)
    params = {"rayleigh_weight": 1.0, "g_direct": 0.7, "g_diffuse": 0.2, "diffuse_gain": 2.0}
    mixed = _lit(split=split, **params)
    np.testing.assert_allclose(mixed[1::2], _lit(split=1.0, **params)[1::2], rtol=1e-12)
    np.testing.assert_allclose(mixed[::2], _lit(split=0.0, **params)[::2], rtol=1e-12)


def test_finish_adds_ambient_then_scales_by_albedo():
    albedo = RNG.uniform(0.5, 1.0, N)
    colour = shading.finish(LIGHT, np.array([0.1, 0.2, 0.3]), albedo)
    np.testing.assert_allclose(colour, (LIGHT + [0.1, 0.2, 0.3]) * albedo[:, None], rtol=1e-12)
    np.testing.assert_allclose(shading.finish(LIGHT, None, albedo), LIGHT * albedo[:, None])


def test_steps_are_node_operations_in_order():
    """What blender/nodes.py translates: every op exists on its node type, every name is an input
    or an earlier step, and vector steps take their operands in the node's socket order (vector
    first for SCALE)."""
    scalar_ops = {"ADD", "SUBTRACT", "MULTIPLY", "DIVIDE", "POWER", "MAXIMUM"}
    vector_ops = {"ADD", "SUBTRACT", "SCALE"}
    known = set(shading.SCALAR_INPUTS) | set(shading.VECTOR_INPUTS)
    vectors = set(shading.VECTOR_INPUTS)
    for step in shading.PHASE_STEPS + shading.FINISH_STEPS:
        assert step.op in (vector_ops if step.vector else scalar_ops), step
        names = [a for a in step.args if isinstance(a, str)]
        assert set(names) <= known, step
        if step.op == "SCALE":
            assert step.args[0] in vectors and step.args[1] not in vectors, step
        known.add(step.out)
        if step.vector:
            vectors.add(step.out)
    assert "lit" in vectors and "colour" in vectors


@pytest.mark.parametrize("peak_g", [0.7, 0.9])
def test_multiple_scattering_model_is_beam_peak_and_lobe(peak_g):
    """multiple = 1, written out with cloudmatrix.optics' HG and the exact von Mises-Fisher lobe
    kappa / sinh(kappa) exp(kappa cos) (kappa from mu by Banerjee's inverse): catches a wrong
    delta-M share or g', the peak not clipped at 0, the lobe's normalisation or the flux term's
    sign, or the right-angle term (1 - a sin^2 on the scattered lobe only, a =
    shading.RIGHT_ANGLE) on the wrong term or angle. rtol 1e-5: the formula's 1e-6 guards
    (kappa -> 0). peak_g 0.9 clips the peak."""
    g = 0.85
    f = g * g
    gp = (g - f) / (1 - f)
    hg = optics.henyey_greenstein
    peak = np.maximum(hg(COS, peak_g) - (1 - f) * hg(COS, gp), 0.0)
    kappa = MU * (3 - MU**2) / (1 - MU**2)
    c = np.divide(FLUX_E, MU, out=np.zeros(N), where=MU > 0)
    lobe = np.where(kappa > 0, kappa / np.sinh(np.maximum(kappa, 1e-30)) * np.exp(kappa * c), 1.0)
    right = 1 - shading.RIGHT_ANGLE * (1 - COS**2)
    shape = (f * lobe + (1 - f) * (1 + 3 * gp * FLUX_E)) * right
    want = (DIRECT * hg(COS, g)[:, None] + BEAM_EXTRA * peak[:, None]
            + SCATTERED * shape[:, None])
    lit = _lit(split=0.0, rayleigh_weight=0.0, g_direct=g, g_diffuse=0.0, diffuse_gain=0.0,
               **{**SCATTERING, "peak_g": peak_g})
    np.testing.assert_allclose(lit, want, rtol=1e-5)
    assert (peak > 0).any() and (peak == 0).any() == (peak_g == 0.9)
    assert shading.RIGHT_ANGLE > 0 and np.ptp(right) > 0  # the term is on and varies here


def test_multiple_off_ignores_the_solves_terms():
    """multiple = 0 is the split model whatever the per-point terms hold (a cloud lit without
    the solve has zeros there, one with it switched off in the material must not change)."""
    params = {"split": 1.0, "rayleigh_weight": 0.0, "g_direct": 0.85, "g_diffuse": 0.5,
              "diffuse_gain": 4.9}
    np.testing.assert_allclose(_lit(**params, **{**SCATTERING, "multiple": 0.0}),
                               _lit(**params), rtol=1e-12)


def test_max_and_exp_compile_to_two_input_nodes():
    """max(a, b) is Math MAXIMUM, exp(x) Math POWER with base e (two-input nodes, as the node
    builder links them); catches exp built as one-input EXPONENT or max losing an argument."""
    steps = shading.compile_formula("y = max(cos, 0.5) * exp(-2 * cos)")
    assert [(s.op, s.args[0]) for s in steps[:3]] == [("MAXIMUM", "cos"),
                                                       ("MULTIPLY", -2.0),
                                                       ("POWER", np.e)]
    got = shading.evaluate(steps, {"cos": COS})["y"]
    np.testing.assert_allclose(got, np.maximum(COS, 0.5) * np.exp(-2 * COS), rtol=1e-12)


@pytest.mark.parametrize("text", ["x = light * direct", "x = light / 2", "x = light + 1",
                                  "x = abs(cos)", "x = cos", "x = max(cos)", "x = exp(light)",
                                  "x = max(light, direct)"])
def test_compiler_refuses_what_no_node_does(text):
    """A formula edit the node group cannot build fails here, not as a broken material."""
    with pytest.raises(ValueError, match="shading"):
        shading.compile_formula(text)


@pytest.mark.parametrize("split, multiple", [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)])
def test_a_models_own_steps_give_the_whole_formulas_colours_exactly(split, multiple):
    """specialise folds a model's switches into the steps (the add-on's group runs these):
    fewer steps, the same colours bit for bit, and a colour that is zero for the model (the beam
    colour without multiple scattering) comes back as a constant, not as steps."""
    steps = shading.PHASE_STEPS + shading.FINISH_STEPS
    values = {"cos": COS, "light": LIGHT, "direct": DIRECT, "rayleigh_weight": 0.4,
              "g_direct": 0.8, "g_diffuse": 0.3, "diffuse_gain": 0.9, "albedo": 0.93,
              "ambient": RNG.uniform(0, 0.2, (N, 3)), **SCATTERING}
    values.update(split=split, multiple=multiple)
    whole = shading.evaluate(steps, values)
    own, results = shading.specialise(steps, {"split": split, "multiple": multiple},
                                      shading.RESULTS)
    assert len(own) < len(steps)
    assert not {"split", "multiple"} & {a for s in own for a in s.args if isinstance(a, str)}
    got = shading.evaluate(own, {k: v for k, v in values.items() if k not in ("split", "multiple")})
    for name in shading.RESULTS:
        value = results[name]
        if isinstance(value, str):
            np.testing.assert_array_equal(got[value], whole[name], err_msg=name)
        else:
            assert value == shading.ZERO and not np.any(whole[name]), name
    assert isinstance(results["beam_colour"], str) == (multiple == 1.0)
    assert isinstance(results["peak_colour"], str) == (multiple == 1.0)


def test_specialise_keeps_a_blend_of_models():
    """Switches between 0 and 1 fold only their own arithmetic (1 - split): the blend of the
    models is the whole formula's."""
    steps = shading.PHASE_STEPS + shading.FINISH_STEPS
    known = {"split": 0.5, "multiple": 0.25}
    own, results = shading.specialise(steps, known, shading.RESULTS)
    assert len(own) >= len(steps) - 2 and results == {r: r for r in shading.RESULTS}
    values = {"cos": COS, "light": LIGHT, "direct": DIRECT, "rayleigh_weight": 0.4,
              "g_direct": 0.8, "g_diffuse": 0.3, "diffuse_gain": 0.9, "albedo": 0.93,
              "ambient": np.zeros(3), **SCATTERING}
    whole = shading.evaluate(steps, {**values, **known})
    got = shading.evaluate(own, values)
    for name in results:
        np.testing.assert_allclose(got[name], whole[name], rtol=1e-15, err_msg=name)

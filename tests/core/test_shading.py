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


def _lit(**values):
    return shading.phase_lit({"cos": COS, "light": LIGHT, "direct": DIRECT, **values})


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
    scalar_ops, vector_ops = {"ADD", "SUBTRACT", "MULTIPLY", "DIVIDE", "POWER"}, {"ADD",
                                                                                 "SUBTRACT",
                                                                                 "SCALE"}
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


@pytest.mark.parametrize("text", ["x = light * direct", "x = light / 2", "x = light + 1",
                                  "x = abs(cos)", "x = cos"])
def test_compiler_refuses_what_no_node_does(text):
    """A formula edit the node group cannot build fails here, not as a broken material."""
    with pytest.raises(ValueError, match="shading"):
        shading.compile_formula(text)

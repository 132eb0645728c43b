"""Model constants fitted against path-traced ground truth.

Fitted by ``benchmarks/evaluate.py`` on one study cloud (cumulus_a, five sun directions, the worst
sun's error minimised) against Mitsuba 3 volume path tracing, and evaluated on two other clouds:
docs/evaluation.md has the figures. Use them as::

    res = cm.first_pass(cloud, [sun], **cm.presets.PHYSICAL_FIRST_PASS)
    img = cm.composite(cloud, res, camera, phase=cm.presets.PHYSICAL_PHASE)
"""

from .composite import SplitPhase

#: first_pass keywords of the model: the paper's first pass with its grounded defaults (forward
#: fraction from HG g = 0.85 in a 15-degree cone, ring tan 15 deg), the unscattered beam tracked
#: for pass two; an ambient sky added as the light it sends through the cloud ("transmitted":
#: exact for thin media, which the paper's capped supplement leaves unlit by the sky); the light
#: independent of the metaball size: each write's mass exact on the matrix and each metaball's
#: own layer, as the matrix would show it (first_pass's exact_mass and own_layer;
#: docs/algorithm.md, "The light and the metaball size").
PHYSICAL_FIRST_PASS = {"forward_fraction": None, "ring_factor": None, "sample_depth": 1.0,
                       "direct": True, "sky": "transmitted", "exact_mass": True,
                       "own_layer": True}

#: its pass two: the unscattered beam with the medium's HG lobe (g = 0.85), the scattered light
#: with a broader lobe and the gain that makes up for the light Eq. 3 drops out of the beam
#: (fitted: diffuse g and gain only; a refit with the detail fix was worse on the test clouds:
#: docs/evaluation.md, "The detail fix and the split model").
PHYSICAL_PHASE = SplitPhase(direct_g=0.85, diffuse_g=0.5, diffuse_gain=4.9)

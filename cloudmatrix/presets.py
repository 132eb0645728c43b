"""Model constants fitted against path-traced ground truth.

The shipped model: the split model (fitted by ``benchmarks/evaluate.py`` on cumulus_a, five
suns, the worst sun's error minimised; docs/evaluation.md). Use it as::

    res = cm.first_pass(cloud, [sun], **cm.presets.PHYSICAL_FIRST_PASS)
    img = cm.composite(cloud, res, camera, phase=cm.presets.PHYSICAL_PHASE)

It is also reachable as SPLIT_FIRST_PASS / SPLIT_PHASE.
"""

from .composite import SplitPhase

#: the split model's first pass keywords: the paper's first pass with its grounded defaults
#: (forward fraction from HG g = 0.85 in a 15-degree cone, ring tan 15 deg), the unscattered beam
#: tracked for pass two; an ambient sky added as the light it sends through the cloud
#: ("transmitted": exact for thin media, which the paper's capped supplement leaves unlit by the
#: sky); the light independent of the metaball size: each write's mass exact on the matrix and
#: each metaball's own layer, as the matrix would show it (first_pass's exact_mass and
#: own_layer; docs/algorithm.md, "The light and the metaball size").
SPLIT_FIRST_PASS = {"forward_fraction": None, "ring_factor": None, "sample_depth": 1.0,
                    "direct": True, "sky": "transmitted", "exact_mass": True, "own_layer": True}

#: the split model's pass two: the unscattered beam with the medium's HG lobe (g = 0.85), the
#: scattered light with a broader lobe and the gain that makes up for the light Eq. 3 drops out
#: of the beam (fitted: diffuse g and gain only; a refit with the detail fix was worse on the
#: test clouds: docs/evaluation.md, "The detail fix and the split model").
SPLIT_PHASE = SplitPhase(direct_g=0.85, diffuse_g=0.5, diffuse_gain=4.9)

#: the shipped first pass and pass two: the split model's
PHYSICAL_FIRST_PASS = dict(SPLIT_FIRST_PASS)
PHYSICAL_PHASE = SPLIT_PHASE

"""Model constants fitted against path-traced ground truth.

The shipped model (issue 14): each sun's beam for the shadows from its optical depth by the
additive depth matrix (cloudmatrix.sun_depth; the recording matrix's beam before
docs/evaluation.md item 17) and the scattered light solved on a coarse grid
(cloudmatrix.multiple_scattering), rendered from per-point terms
(cloudmatrix.MultipleScatteringPhase); peak_g and the peak depth's deep-core switch (a ramp from
tau 3 to 9) chosen on the training clouds, the figures against Mitsuba 3 in docs/evaluation.md
items 9, 16, 17 and 17b. Use it as::

    res = cm.first_pass(cloud, [sun], **cm.presets.PHYSICAL_FIRST_PASS)
    img = cm.composite(cloud, res, camera, phase=cm.presets.PHYSICAL_PHASE)

The split model it replaced stays reachable as SPLIT_FIRST_PASS / SPLIT_PHASE (fitted by
``benchmarks/evaluate.py`` on cumulus_a, five suns, the worst sun's error minimised).
"""

from .composite import MultipleScatteringPhase, SplitPhase
from .multiple_scattering import MultipleScattering
from .optics import hg_forward_fraction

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

#: the shipped first pass: the suns' beam alone (forward_fraction 0: their unscattered beam D is
#: this model's single scattering, and pass two shows nothing of Eq. 3's scattered term, which
#: the solve replaces), each sun's D = exp(-tau) from its depth toward it (the additive depth
#: matrix, MultipleScattering.sun_depth; docs/evaluation.md item 17), each sun's scattered light
#: solved on a 16-cell grid (8 source iterations; docs/algorithm.md, "Multiple scattering in
#: pass two"), and the split model's sky,
#: whose sweeps keep their forward share (sky_forward_fraction: HG g = 0.85 in a 15-degree cone;
#: with the beam alone the sky inside a dense cloud fell to 0.45x the brute-force sky,
#: tests/core/test_sky_directions.py). The images are those of the split model's sweep under the
#: solve (docs/evaluation.md item 9); the suns' sweep reads no ring and sweeps one matrix, not
#: two (the cost: docs/evaluation.md item 12).
PHYSICAL_FIRST_PASS = {**SPLIT_FIRST_PASS, "forward_fraction": 0.0,
                       "sky_forward_fraction": hg_forward_fraction(0.85, 15.0),
                       "multiple_scattering": MultipleScattering()}

#: its pass two: the beam with the medium's lobe (g 0.85) ramped with -grad tau, delta-M's
#: forward peak (peak_g 0.7, chosen on the training clouds; its weight per point matched to the
#: forward series in the forward direction on the peak's depth, multiple_scattering.peak_weight
#: and peak_depth, docs/evaluation.md items 9 and 17) ramped with its own log-gradient, and the
#: solved scattered light as a lobe of its fluence and mean direction.
PHYSICAL_PHASE = MultipleScatteringPhase(g=0.85, peak_g=0.7)

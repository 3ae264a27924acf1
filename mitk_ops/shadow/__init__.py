"""Cast-shadow detection and removal (the toolkit's shadow section, with seamless edges).

Three steps, each usable on its own, and `remove_shadow` running all of them:

1. `fit_histogram_mixture`: a two-Gaussian mixture (shadow, lit) fitted by EM on the
   intensity histogram, with a bimodality test, so an image without a shadow says so.
2. `label_shadow`: the MAP binary labelling of an MRF whose data term is the mixture's log
   posterior ratio and whose prior is a contrast-sensitive Potts term, solved exactly by a
   graph cut (PyMaxflow's grid API). `label_shadow_ml` is the pixel-wise labelling it improves
   on (`count_isolated` measures the difference).
3. `correct_shadow`: a linear photometric transform of the shadowed pixels, fitted on the
   image (texture contrast and mean matched on either side of the boundary, locally), applied
   through a soft matte estimated across the penumbra (`estimate_matte`), so pixels near the
   edge get only the part of the correction their partial shadow needs.

The shadow model is the one `mitk_ops.simulate_shadow.apply_shadow` simulates: with the matte
``m`` (0 lit .. 1 full shadow), the transmission ``t`` (diffuse skylight left in the shadow)
and an additive ``o``::

    observed = lit * (1 - m * (1 - t)) + m * o

The correction is stated, like registration's photometric model, as ``lit = gain * observed
+ offset`` in full shadow (``gain = 1 / t``, ``offset = -o / t``); across the penumbra it is
the exact inverse of the model::

    lit = (gain * observed + m * offset) / (gain - m * (gain - 1))

How the matte is found (the part beyond the original toolkit, whose binary correction left
bright and dark fringes along every shadow edge): the graph-cut boundary is only
pixel-accurate and wanders with the texture, and a matte error of a few hundredths already
costs tens of DN. The penumbra's width and the boundary's sub-pixel position are therefore
fitted to the image itself, by averaging intensity along long stretches of the edge, where
texture cancels and the blurred step remains: the cut's contour is split into straight edges
(cast shadows of the arm and the rover are bounded by straight-ish edges; curved boundaries
become many short ones), each long edge is re-fitted as a line in 32 px windows, corners are
re-intersected, and the silhouette is rendered with sub-pixel coverage and blurred by the
fitted penumbra (a shadow edge is the occluder's silhouette blurred by the sun's disc).
Once the correction is fitted, the whole outline is fitted again at once, every line from
all of its pixels against the corrected scene (`mitk_ops.shadow.outline.refine_outline`),
which more than halves the matte's error in the penumbra.

`boundary_weights` gives registration and merging per-pixel weights that are zero on the
shadow edge, so the edge neither drags the homography nor wins the sharpness contest.
"""

from mitk_ops.shadow.band_matte import BandMatte, estimate_band_matte
from mitk_ops.shadow.correction import (
    MATTE_METHODS,
    ShadowCorrection,
    boundary_weights,
    correct_shadow,
)
from mitk_ops.shadow.detection import ShadowDetection, detect_shadow
from mitk_ops.shadow.labelling import (
    absorb_small_regions,
    contrast_weights,
    count_isolated,
    label_shadow,
    label_shadow_ml,
    shadow_data_cost,
    signed_distance,
)
from mitk_ops.shadow.matte import EdgeProfile, MatteFit, estimate_matte, fit_edge_profile
from mitk_ops.shadow.mixture import MixtureFit, fit_histogram_mixture
from mitk_ops.shadow.model import apply_correction
from mitk_ops.shadow.removal import (
    REMOVAL_MATTE_METHODS,
    ShadowResult,
    default_label_binning,
    remove_shadow,
)
from mitk_ops.shadow.seam import SEAM_CAUTION, SEAM_VISIBLE, seam_visibility

#: Products of another version are stale (backfill redoes them). 1.1: the whole outline
#: fitted at once (`mitk_ops.shadow.outline`). 1.2: its lines pass through their rendered
#: corners, merges and prunings checked against the image, coarse first on full frames.
#: 1.3: `detect_shadow` tells cast shadows from bimodal textures first (no false shadows on
#: grains, joints, veins, darker materials; weak shadows found on a smoothed frame).
#: 1.4: looks at texture scale find shadows on bimodal grains (labelled on the same smoothed
#: frame); the band matte replaces an outline fit that leaves the cut.
#: 1.5: the band matte's edge goes straight on out of the frame (no fit to the frame's border,
#: the cut's edge by the border extrapolated from inside).
#: 1.6: the band matte refined by closed-form matting of the shadow's ratio image where the
#: texture is faint (`mitk_ops.shadow.matting`).
#: 1.7: `remove_shadow` measures how much its corrected boundary still shows
#: (`seam_visibility`), takes the band matte where the outline fit's seam shows, and
#: cautions a boundary that still shows.
#: 1.8: the EM and the outline fit reorganised for speed (the same decisions; the fits agree
#: to rounding).
ALGORITHM_VERSION = "shadow-1.8"

__all__ = [
    "ALGORITHM_VERSION",
    "MATTE_METHODS",
    "REMOVAL_MATTE_METHODS",
    "SEAM_CAUTION",
    "SEAM_VISIBLE",
    "BandMatte",
    "EdgeProfile",
    "MatteFit",
    "MixtureFit",
    "ShadowCorrection",
    "ShadowDetection",
    "ShadowResult",
    "absorb_small_regions",
    "apply_correction",
    "boundary_weights",
    "contrast_weights",
    "correct_shadow",
    "count_isolated",
    "default_label_binning",
    "detect_shadow",
    "estimate_band_matte",
    "estimate_matte",
    "fit_edge_profile",
    "fit_histogram_mixture",
    "label_shadow",
    "label_shadow_ml",
    "remove_shadow",
    "seam_visibility",
    "shadow_data_cost",
    "signed_distance",
]

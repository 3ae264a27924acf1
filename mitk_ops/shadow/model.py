"""The shadow's photometric model and its exact inverse.

With the matte ``m`` (0 lit .. 1 full shadow), shadowed pixels are
``observed = lit * (1 - m * (1 - t)) + m * o`` (``t`` the transmission, ``o`` additive
skylight); stated as a correction of fully shadowed pixels, ``lit = gain * observed + offset``
(``gain = 1 / t``, ``offset = -o / t``), its inverse through the matte is
``lit = (gain * observed + m * offset) / (gain - m * (gain - 1))``.
"""

from __future__ import annotations

import numpy as np


def apply_correction(image: np.ndarray, matte: np.ndarray, gain, offset) -> np.ndarray:
    """``(gain * image + matte * offset) / (gain - matte * (gain - 1))``: the model's inverse.

    Parameters
    ----------
    image, matte : (H, W) arrays
        DN; 0 lit .. 1 full shadow.
    gain, offset : float or (H, W) arrays
        Correction of fully shadowed pixels, ``lit = gain * observed + offset``.

    Returns
    -------
    corrected : (H, W) float32 ndarray
    """
    image = np.asarray(image, np.float32)
    matte = np.asarray(matte, np.float32)
    g = np.asarray(gain, np.float32)
    o = np.asarray(offset, np.float32)
    corrected = ((g * image + matte * o) / (g - matte * (g - 1))).astype(np.float32)
    # lit pixels are returned exactly as they were, not up to rounding
    return np.where(matte > 0, corrected, image)

"""Robust statistics shared by the algorithms."""

from __future__ import annotations

import numpy as np

# The median absolute deviation of a normal sample times this is its standard deviation.
MAD_TO_SIGMA = 1.4826


def mad_sigma(values: np.ndarray) -> float:
    """The standard deviation a normal sample would have, from its median absolute deviation.

    Parameters
    ----------
    values : (N,) float array
        Residuals or samples; outliers up to half of them do not move the result.

    Returns
    -------
    float
        ``1.4826 * median(|values - median(values)|)``, in the units of `values`.

    Examples
    --------
    >>> round(mad_sigma(np.array([-1.0, 0.0, 1.0, 50.0])), 4)
    1.4826
    """
    values = np.asarray(values)
    # the deviations are a temporary: their median may partition them in place
    deviations = np.abs(values - np.median(values))
    return MAD_TO_SIGMA * float(np.median(deviations, overwrite_input=True))

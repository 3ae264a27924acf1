"""Robust statistics shared by the algorithms."""

from __future__ import annotations

import numpy as np

# The median absolute deviation of a normal sample times this is its standard deviation.
MAD_TO_SIGMA = 1.4826


def median(values: np.ndarray, *, overwrite_input: bool = False) -> float:
    """`np.median` of all of `values` (NaN if any is NaN), by a single selection.

    For float arrays numpy's median also selects the last element, to find NaNs, and that
    second selection costs it several times the median's own; here the maximum of the upper
    half (where a partial sort puts every NaN) tells instead. The same value, bit for bit.

    Parameters
    ----------
    values : array
    overwrite_input : bool
        `values` may be reordered (a temporary of the caller's): no copy is made.

    Returns
    -------
    float

    Examples
    --------
    >>> median(np.array([3.0, 1.0, 2.0, 10.0], np.float32))
    2.5
    """
    values = np.asarray(values)
    if values.size == 0 or values.dtype not in (np.float32, np.float64):
        return float(np.median(values))
    work = values.reshape(-1) if overwrite_input else values.flatten()
    middle = work.size // 2
    work.partition(middle)
    upper = work[middle]
    if np.isnan(work[middle:].max()):
        return float("nan")
    if work.size % 2:
        return float(upper)
    # the mean of the two middle values, as np.median takes it (in the array's precision)
    return float((work[:middle].max() + upper) / 2)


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
    deviations = np.abs(values - median(values))
    return MAD_TO_SIGMA * median(deviations, overwrite_input=True)

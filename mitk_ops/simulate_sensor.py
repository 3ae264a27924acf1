"""The simulated MI detector: shot and read noise, then 12-bit quantisation.

Shared by every simulator (focus stacks, shadow scenes, stereo pairs, draping), so that all
simulated images carry the same noise model.
"""

from __future__ import annotations

import numpy as np

from mitk_ops.mi import MI_MAX_DN

__all__ = ["add_sensor_noise"]


def add_sensor_noise(
    dn: np.ndarray,
    rng: np.random.Generator,
    electrons_per_dn: float = 30.0,
    read_noise_dn: float = 0.8,
    max_dn: int = MI_MAX_DN,
) -> np.ndarray:
    """Shot (Poisson) and read (Gaussian) noise, then 12-bit quantisation to uint16."""
    electrons = rng.poisson(np.clip(dn, 0, None).astype(np.float64) * electrons_per_dn)
    noisy = electrons / electrons_per_dn + rng.normal(0.0, read_noise_dn, dn.shape)
    return np.clip(np.rint(noisy), 0, max_dn).astype(np.uint16)

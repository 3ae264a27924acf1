"""The Microscopic Imager's fixed figures: detector, data range and optics.

One home for the instrument's constants; the simulator, the planner, the readers and writers
and the registration all take them from here.

References
----------
.. [1] K. E. Herkenhoff et al., "Athena Microscopic Imager investigation", J. Geophys. Res.
   108(E12), 8065, 2003.
.. [2] The CAHVOR model of the real MI frame in tests/data/mer/ (its PDS3 label).
"""

from __future__ import annotations

__all__ = [
    "MI_SHAPE",
    "MI_BITS_PER_PIXEL",
    "MI_MAX_DN",
    "MI_FOCAL_X_PX",
    "MI_FOCAL_Y_PX",
    "MI_CENTER_X_PX",
    "MI_CENTER_Y_PX",
    "MI_LENS_FOCAL_MM",
    "MI_F_NUMBER",
    "MI_PIXEL_PITCH_MM",
]

#: Detector size, (rows, columns) px.
MI_SHAPE: tuple[int, int] = (1024, 1024)
#: Bits of an uncompressed MI sample.
MI_BITS_PER_PIXEL = 12
#: Largest DN of a 12-bit sample.
MI_MAX_DN = 2**MI_BITS_PER_PIXEL - 1

# Linear part of the real MI CAHVOR model [2]: hs = |A x H|, vs = |A x V|, hc = A.H,
# vc = A.V (checked against the label in the tests).
MI_FOCAL_X_PX = 2369.77
MI_FOCAL_Y_PX = 2367.21
MI_CENTER_X_PX = 528.69
MI_CENTER_Y_PX = 521.69

# Optics [1]: 20.2 mm focal length, f/15, 12 um CCD pixels. With the CAHVOR image distance of
# 2370 px = 28.4 mm the thin lens focuses at ~69.8 mm.
MI_LENS_FOCAL_MM = 20.2
MI_F_NUMBER = 15.0
MI_PIXEL_PITCH_MM = 0.012

"""mitk_ops: the MI toolkit's algorithms as a library (numpy arrays in, numpy arrays out).

No Prefect and no product store here; see docs/design.md for the conventions
(coordinates, homography direction, correspondence maps).
"""

__version__ = "0.1.0"

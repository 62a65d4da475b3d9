"""The element tests: their names and loading directions, the one list every layer takes them from.

No heavy imports here: the command line reads this module to build its options.
"""

from __future__ import annotations

TESTS = ("oedometer", "biaxial", "isochoric", "shear")

# dF / d(load) of each test's homogeneous path (compression and shear as the scenes drive them):
# the Gauss options' fallback direction of the rate tangent where the increment is too small
LOADING_DIRECTION = {
    "oedometer": ((0.0, 0.0), (0.0, -1.0)),
    "biaxial": ((0.0, 0.0), (0.0, -1.0)),
    "isochoric": ((1.0, 0.0), (0.0, -1.0)),
    "shear": ((0.0, 1.0), (0.0, 0.0)),
}

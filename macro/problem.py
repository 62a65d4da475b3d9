"""A boundary-value problem: mesh, constraints, follower pressure, load path, platen.

The load factor lambda runs from 0 (reference configuration, prestressed) to 1 (final
prescribed displacements). The follower pressure is constant along the path (it balances the
prestress from step 0 on). The "platen" is the node set whose summed reaction and displacement
component are reported as the load-displacement curve.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .constraints import Constraints, build_constraints
from .mesh import Mesh

__all__ = ["Problem"]


@dataclass(frozen=True)
class Problem:
    """Everything the Newton driver needs besides the material.

    Attributes
    ----------
    mesh : Mesh
    prescribed_dofs : (n_p,) int64
        Prescribed dofs (2 node + component); repeats allowed when values agree.
    prescribed_values : callable
        lambda -> (n_p,) prescribed displacements [m].
    ties : (n_t, 2) int64
        Tie pairs (slave, master): u_slave = coef u_master.
    tie_coefs : (n_t,) float64
    pressure_segments : (n_s, 2) int64
        Boundary segments under the follower pressure, counter-clockwise.
    pressure : float
        Follower pressure p [N/m] (Cauchy traction -p n).
    steps : int
        Nominal number of load steps from lambda = 0 to 1.
    platen_nodes : (k,) int64
        Nodes whose summed reaction is reported.
    platen_component : int
        0 (x) or 1 (y): component of the reported reaction and displacement.
    name : str
        Scene name (``oedometer``, ``biaxial``, ``isochoric``, ``shear`` or a custom label).
    meta : dict
        Free description of the scene (plain values).
    """

    mesh: Mesh
    prescribed_dofs: np.ndarray
    prescribed_values: Callable[[float], np.ndarray]
    ties: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    tie_coefs: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pressure_segments: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    pressure: float = 0.0
    steps: int = 1
    platen_nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    platen_component: int = 1
    name: str = "custom"
    meta: dict = field(default_factory=dict)

    def constraints(self) -> Constraints:
        """The elimination u = T a + g(lambda) of this problem's constraints."""
        coefs = self.tie_coefs if len(self.tie_coefs) == len(self.ties) else np.ones(len(self.ties))
        return build_constraints(self.mesh.n_dofs, self.prescribed_dofs, self.prescribed_values, self.ties, coefs)

"""Macro scale: total-Lagrangian Q4 finite elements driven by a material protocol (docs/design.md section 3).

Modules: :mod:`~macro.mesh` (structured rectangles, node sets), :mod:`~macro.element` (Q4, 2 x 2
Gauss), :mod:`~macro.assembly` (F, internal forces, stiffness, F-bar), :mod:`~macro.loads`
(follower pressure), :mod:`~macro.constraints` (prescribed dofs and ties), :mod:`~macro.scenes`
(the paper's element tests), :mod:`~macro.solver` (incremental Newton-Raphson),
:mod:`~macro.material` (protocol and analytic materials), :mod:`~macro.spec` (scene files),
:mod:`~macro.results` and :mod:`~macro.run`. Nothing here knows the DEM, dask or zarr.
"""

from .material import Material, MaterialResponse, NeoHookean
from .problem import Problem
from .results import FEMResult, StepRecord
from .run import run_scene
from .scenes import build_problem
from .solver import solve
from .spec import SceneSpec, SolverSpec, load_scene

__all__ = [
    "Material",
    "MaterialResponse",
    "NeoHookean",
    "Problem",
    "FEMResult",
    "StepRecord",
    "run_scene",
    "build_problem",
    "solve",
    "SceneSpec",
    "SolverSpec",
    "load_scene",
]

"""Run a validated scene: the spec's mesh, boundary conditions, load path and solver options.

The FEM knows no DEM: :func:`run_scene` builds the analytic material itself when
``material.kind = "neo-hookean"``; for ``dem`` the caller (the services layer) passes a material
that implements :class:`macro.material.Material`.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from .material import Material, NeoHookean
from .results import FEMResult, StepRecord
from .scenes import problem_from_spec
from .solver import solve
from .spec import SceneSpec

__all__ = ["analytic_material", "run_scene"]


def analytic_material(spec: SceneSpec, n_points: int) -> NeoHookean:
    """The neo-Hookean stand-in of a scene: its ``[material.neo-hookean]`` moduli, prestress sigma0.

    Parameters
    ----------
    spec : SceneSpec
    n_points : int
        Gauss points of the mesh (4 per element).
    """
    nh = spec.material.neo_hookean
    return NeoHookean(
        n_points,
        nh.shear_modulus,
        nh.bulk_modulus,
        sigma0=spec.sigma0,
        fibre_modulus=nh.fibre_modulus,
        fibre_angle=math.radians(nh.fibre_angle),
    )


def run_scene(
    spec: SceneSpec,
    material: Material | None = None,
    detq_fn: Callable[[np.ndarray], dict] | None = None,
    store_fields: bool = True,
    callback: Callable[[StepRecord], None] | None = None,
    checkpoint: Callable[[dict], None] | None = None,
    resume: dict | None = None,
) -> FEMResult:
    """Solve a scene.

    Parameters
    ----------
    spec : SceneSpec
        Validated scene (see :func:`macro.spec.load_scene`).
    material : Material, optional
        Required for ``material.kind = "dem"``; built from the spec for ``neo-hookean``.
    detq_fn, store_fields, callback, checkpoint, resume
        Passed to :func:`macro.solver.solve`.

    Returns
    -------
    FEMResult
    """
    problem = problem_from_spec(spec)
    if material is None:
        if spec.material.kind != "neo-hookean":
            raise ValueError(
                f"material.kind = {spec.material.kind!r} needs a material object from the caller; "
                "only 'neo-hookean' is built by macro"
            )
        material = analytic_material(spec, problem.mesh.n_points)
    return solve(
        problem,
        material,
        spec.solver,
        detq_fn=detq_fn,
        store_fields=store_fields,
        callback=callback,
        checkpoint=checkpoint,
        resume=resume,
    )

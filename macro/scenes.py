"""The four element tests of the paper (section 5) as boundary-value problems (docs/design.md section 3).

Domain [0, W] x [0, H], load factor lambda in [0, 1], e the final nominal strain magnitude,
d(lambda) = lambda e H the platen displacement (downward):

| scene      | boundary conditions |
| ---------- | ------------------- |
| oedometer  | left, right u_x = 0; bottom u_y = 0; top u_y = -d; rough platen: top u_x = 0 |
| biaxial    | upper-left quarter: right u_x = 0, bottom u_y = 0 (symmetry lines); follower pressure sigma0 on the left edge; top u_y = -d; rough platen: top u_x = 0 |
| isochoric  | bottom u_y = 0; left u_x = 0; top u_y = -d; right u_x = W (H / (H - d) - 1) |
| shear      | bottom u = 0; top u_x = gamma H with gamma = lambda e; top nodes' u_y tied, follower pressure sigma0 on the top edge; u(W, Y) = u(0, Y) |

Nominal axial strain = platen displacement / H (E_yy = -d / H, shear E_xy = gamma). The platen
(reported load-displacement) is the top edge: its y reaction and u_y, for shear its x reaction
and u_x. The choice of scene is a table entry (:data:`SCENES`), not a branch in the solver.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from .mesh import Mesh, rectangle
from .problem import Problem

__all__ = ["SCENES", "PLATEN_SCENES", "build_problem", "problem_from_spec"]

#: Scenes that have a platen (the only ones accepting ``platen``).
PLATEN_SCENES = ("oedometer", "biaxial")


class _Prescriber:
    """Collects prescribed dofs with their lambda -> value laws."""

    def __init__(self) -> None:
        self._dofs: list[np.ndarray] = []
        self._laws: list[Callable[[float], float]] = []

    def add(self, nodes: np.ndarray, component: int, law: Callable[[float], float]) -> None:
        self._dofs.append(2 * np.asarray(nodes, dtype=np.int64) + component)
        self._laws.append(law)

    def finish(self) -> tuple[np.ndarray, Callable[[float], np.ndarray]]:
        dofs = np.concatenate(self._dofs) if self._dofs else np.zeros(0, dtype=np.int64)
        sizes = [len(d) for d in self._dofs]
        laws = list(self._laws)

        def values(lam: float) -> np.ndarray:
            return (
                np.concatenate([np.full(n, float(law(lam))) for n, law in zip(sizes, laws)]) if sizes else np.zeros(0)
            )

        return dofs, values


def _zero(lam: float) -> float:
    return 0.0


def _platen_test(mesh: Mesh, strain: float, platen: str, held_sides: tuple[str, ...]) -> dict:
    """The platen scenes' supports: ``held_sides`` at u_x = 0, bottom u_y = 0, the top pushed
    down by lambda e H (and held at u_x = 0 under a rough platen)."""
    H, ns = mesh.height, mesh.node_sets
    p = _Prescriber()
    for side in held_sides:
        p.add(ns[side], 0, _zero)
    p.add(ns["bottom"], 1, _zero)
    p.add(ns["top"], 1, lambda lam: -lam * strain * H)
    if platen == "rough":
        p.add(ns["top"], 0, _zero)
    dofs, values = p.finish()
    return dict(prescribed_dofs=dofs, prescribed_values=values, platen_nodes=ns["top"], platen_component=1)


def _oedometer(mesh: Mesh, sigma0: float, strain: float, platen: str) -> dict:
    return _platen_test(mesh, strain, platen, ("left", "right"))


def _biaxial(mesh: Mesh, sigma0: float, strain: float, platen: str) -> dict:
    return dict(_platen_test(mesh, strain, platen, ("right",)), pressure_segments=mesh.edges["left"], pressure=sigma0)


def _isochoric(mesh: Mesh, sigma0: float, strain: float, platen: str) -> dict:
    W, H, ns = mesh.width, mesh.height, mesh.node_sets
    p = _Prescriber()
    p.add(ns["bottom"], 1, _zero)
    p.add(ns["left"], 0, _zero)
    p.add(ns["top"], 1, lambda lam: -lam * strain * H)
    p.add(ns["right"], 0, lambda lam: W * (1.0 / (1.0 - lam * strain) - 1.0))
    dofs, values = p.finish()
    return dict(prescribed_dofs=dofs, prescribed_values=values, platen_nodes=ns["top"], platen_component=1)


def _shear(mesh: Mesh, sigma0: float, strain: float, platen: str) -> dict:
    H, ns = mesh.height, mesh.node_sets
    p = _Prescriber()
    p.add(ns["bottom"], 0, _zero)
    p.add(ns["bottom"], 1, _zero)
    p.add(ns["top"], 0, lambda lam: lam * strain * H)
    dofs, values = p.finish()
    top, left, right = ns["top"], ns["left"], ns["right"]
    tied_top = np.column_stack([2 * top[1:] + 1, np.full(len(top) - 1, 2 * top[0] + 1)])
    periodic = np.concatenate([np.column_stack([2 * right + i, 2 * left + i]) for i in (0, 1)])
    ties = np.concatenate([tied_top, periodic]).astype(np.int64)
    return dict(
        prescribed_dofs=dofs,
        prescribed_values=values,
        ties=ties,
        tie_coefs=np.ones(len(ties)),
        pressure_segments=mesh.edges["top"],
        pressure=sigma0,
        platen_nodes=top,
        platen_component=0,
    )


#: scene name -> builder(mesh, sigma0 [N/m], strain, platen) -> Problem fields
SCENES: dict[str, Callable[..., dict]] = {
    "oedometer": _oedometer,
    "biaxial": _biaxial,
    "isochoric": _isochoric,
    "shear": _shear,
}


def build_problem(
    scene: str, mesh: Mesh, sigma0: float, strain: float, steps: int, platen: str | None = None
) -> Problem:
    """Boundary-value problem of a named scene.

    Parameters
    ----------
    scene : str
        One of :data:`SCENES`.
    mesh : Mesh
        Structured rectangle (see :func:`macro.mesh.rectangle`).
    sigma0 : float
        Confining stress [N/m] (follower pressure where the scene has one).
    strain : float
        Final nominal axial strain (shear strain for ``shear``), magnitude, >= 0.
    steps : int
        Nominal load steps, >= 1.
    platen : {"smooth", "rough"} or None
        Platen of ``oedometer`` and ``biaxial`` (None means smooth); must be None otherwise.

    Returns
    -------
    Problem
    """
    if scene not in SCENES:
        raise ValueError(f"scene must be one of {sorted(SCENES)}, got {scene!r}")
    if platen is not None and scene not in PLATEN_SCENES:
        raise ValueError(f"platen is only defined for scenes {PLATEN_SCENES}, not for {scene!r}")
    platen = platen or "smooth"
    if platen not in ("smooth", "rough"):
        raise ValueError(f"platen must be 'smooth' or 'rough', got {platen!r}")
    if not strain >= 0.0:
        raise ValueError(f"loading.strain must be >= 0, got {strain!r}")
    if scene != "shear" and not strain < 1.0:
        raise ValueError(f"loading.strain must be < 1 for a compression scene, got {strain!r}")
    if int(steps) != steps or steps < 1:
        raise ValueError(f"loading.steps must be an integer >= 1, got {steps!r}")
    fields = SCENES[scene](mesh, float(sigma0), float(strain), platen)
    meta = {
        "scene": scene,
        "platen": platen if scene in PLATEN_SCENES else None,
        "sigma0": float(sigma0),
        "strain": float(strain),
        "height": mesh.height,
        "width": mesh.width,
    }
    return Problem(mesh=mesh, steps=int(steps), name=scene, meta=meta, **fields)


def problem_from_spec(spec) -> Problem:
    """Problem of a validated :class:`macro.spec.SceneSpec`."""
    mesh = rectangle(spec.mesh.width, spec.mesh.height, spec.mesh.nx, spec.mesh.ny)
    return build_problem(
        spec.scene,
        mesh,
        spec.sigma0,
        spec.loading.strain,
        spec.loading.steps,
        spec.platen if spec.scene in PLATEN_SCENES else None,
    )

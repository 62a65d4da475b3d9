"""Registry of RVE models, as data: a name maps to ``"module:drive_function"``.

Modules are imported only when a model is asked for, so a registered model whose module is not
installed (or not written yet) costs nothing until used.

Interface a model module must provide (see ``docs/gauss.md``):

- ``drive(state, F_target, *, nsteps=None, inertial_number=None, tol=1e-5,
  max_relax_steps=None, relax_damping=None, relax_fire=False) -> worker.types.DriveResult``: drive the state from ``state.F`` to
  ``F_target`` along a straight line, relax, return the result (a new state);
- states with a ``.F`` attribute, (2, 2) float64;
- ``steps_for(state, F_target, inertial_number) -> int``: the number of drive steps ``drive``
  uses when ``nsteps`` is None (a pure function), so the tangent runs of one Gauss point can be
  submitted in parallel with a step count known in advance;
- ``STATE_CLASS``: the type of its states, with ``to_dict`` / ``from_dict`` (how the farm's
  tasks store and load them: :func:`get_state_class`);
- optionally ``condensed_tangent(state) -> (2, 2, 2, 2)`` for ``method = "condensed"``.
"""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import Callable

__all__ = ["MODELS", "get_drive", "get_module", "get_attr", "get_state_class"]

MODELS: dict[str, str] = {
    "dem": "worker.rve:drive",
    "standin": "worker.standin:drive",
}


def _entry(name: str) -> tuple[str, str]:
    try:
        module, func = MODELS[name].split(":")
    except KeyError:
        raise ValueError(f"model: unknown RVE model {name!r}; known: {', '.join(sorted(MODELS))}") from None
    return module, func


def get_module(name: str) -> ModuleType:
    """Import and return the module of the registered model ``name``."""
    module, _ = _entry(name)
    return importlib.import_module(module)


def get_drive(name: str) -> Callable:
    """The drive function of the registered model ``name`` (imported on first use)."""
    _, func = _entry(name)
    return getattr(get_module(name), func)


def get_attr(name: str, attr: str):
    """Optional function ``attr`` of model ``name``'s module, or None when it has none."""
    return getattr(get_module(name), attr, None)


def get_state_class(name: str):
    """The state type of the registered model ``name`` (its module's ``STATE_CLASS``)."""
    return get_module(name).STATE_CLASS

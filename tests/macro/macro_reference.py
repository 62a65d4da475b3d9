"""Independent references for the macro tests: the material-point problems of the scenes.

The Cauchy stress of the neo-Hookean stand-in is written here from its closed form (not from
``macro.material``):

    sigma(F) = G / J^2 (b - tr(b)/2 I) + (K ln J / J - sigma0) I + k_f / (2 J) (I4 - 1) (F a) (x) (F a),

and each scene's homogeneous solution is the material point under the scene's mixed control
(docs/design.md section 1), solved with scipy.optimize.brentq.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import brentq

G, K, S0 = 2.0e7, 5.0e7, 1.0e5


def cauchy(F, G=G, K=K, s0=S0, kf=0.0, phi=0.0):
    F = np.asarray(F, dtype=float)
    J = np.linalg.det(F)
    b = F @ F.T
    s = G / J**2 * (b - 0.5 * np.trace(b) * np.eye(2)) + (K * np.log(J) / J - s0) * np.eye(2)
    if kf:
        a = np.array([np.cos(phi), np.sin(phi)])
        Fa = F @ a
        s = s + kf / (2 * J) * (Fa @ Fa - 1.0) * np.outer(Fa, Fa)
    return s


def point_solution(scene, e, **law):
    """(F, sigma) of the material point of a scene at nominal strain e (shear strain for shear)."""
    if scene == "oedometer":
        F = np.diag([1.0, 1.0 - e])
    elif scene == "isochoric":
        F = np.diag([1.0 / (1.0 - e), 1.0 - e])
    elif scene == "biaxial":
        s0 = law.get("s0", S0)
        x = brentq(lambda x: cauchy(np.diag([x, 1.0 - e]), **law)[0, 0] + s0, 0.5, 2.0, xtol=1e-15, rtol=1e-15)
        F = np.diag([x, 1.0 - e])
    elif scene == "shear":
        s0 = law.get("s0", S0)
        y = brentq(lambda y: cauchy(np.array([[1.0, e], [0.0, y]]), **law)[1, 1] + s0, 0.5, 2.0, xtol=1e-15, rtol=1e-15)
        F = np.array([[1.0, e], [0.0, y]])
    else:
        raise KeyError(scene)
    return F, cauchy(F, **law)


def scene_dict(scene, platen=None, nx=2, ny=2, strain=0.1, steps=4, **solver):
    d = {
        "name": f"test-{scene}",
        "scene": scene,
        "sigma0": S0,
        "mesh": {"width": 0.05, "height": 0.10, "nx": nx, "ny": ny},
        "loading": {"strain": strain, "steps": steps},
        "material": {"kind": "neo-hookean", "neo-hookean": {"shear_modulus": G, "bulk_modulus": K}},
        "solver": {"tol": 1e-11, "floor_tol": 1e-6, **solver},
    }
    if platen:
        d["platen"] = platen
    return d

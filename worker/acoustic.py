"""Acoustic tensor of a first Piola-Kirchhoff tangent and its loss of ellipticity.

Rice's localisation condition in Lagrangian form (paper eq. 2.6-2.11). With the tangent
``D[i, J, k, L] = dP_iJ / dF_kL`` (paper eq. 2.10, 2.12-2.13) and a unit reference normal
``N = (cos t, sin t)``, ``t`` in [0, pi), the acoustic tensor is

    Q_ik(N) = N_J D_iJkL N_L        (paper, definition above eq. 2.11; from the linearised
                                     jump condition printed as the second eq. "2.8")

and a band with reference normal N can form when ``det Q(N) = 0`` (paper eq. 2.11). D = dP/dF
already holds the initial-stress terms, so it is never symmetrised here.

Writing ``c = cos t``, ``s = sin t``, each entry of Q is a quadratic form

    Q_ik = A_ik c^2 + B_ik c s + C_ik s^2,
    A_ik = D_i0k0,  B_ik = D_i0k1 + D_i1k0,  C_ik = D_i1k1,

so ``det Q = Q_00 Q_11 - Q_01 Q_10`` is a homogeneous quartic form

    det Q(t) = a_0 c^4 + a_1 c^3 s + a_2 c^2 s^2 + a_3 c s^3 + a_4 s^4,

whose five coefficients are products of entries of D (:func:`detq_coefficients`, exact up to
rounding). It has period pi. Its derivative is again a homogeneous quartic form,

    d det Q / dt = sum_j b_j c^(4-j) s^j,   b_j = (j+1) a_(j+1) - (5-j) a_(j-1)
    (a_-1 = a_5 = 0),

so the critical points off t = pi/2 are ``t = arctan x`` for the real roots x of
``sum_j b_j x^j`` (a polynomial in x = tan t), and t = pi/2 is critical when b_4 = -a_3 = 0.
:func:`min_detq` evaluates det Q at t = 0, t = pi/2 and at ``arctan(Re x)`` for every root
(complex ones included, which costs nothing and catches near-double roots), polishes each with
Newton steps on the derivative, and takes the smallest value. A coarse sampling of 64 angles
checks the result; if it finds a lower value the root finding is deemed ill-conditioned and a
dense sampling (4096 angles) with local refinement is used instead (``method = "sampling"``).

Definitions reported by :func:`min_detq` (see ``docs/gauss.md``):

- ``theta``: reference normal angle t in [0, pi) of the minimiser (ties, such as two
  conjugate bands of a symmetric material, go to the smallest angle);
- ``n``: current band normal, ``n = F^-T N / |F^-T N|`` (Nanson; the band line is carried by
  F, its normal by F^-T);
- ``angle_to_major``: angle in [0, pi/2] between the current band *normal* n and the major
  principal stress direction. Tension is positive, so the major principal stress is the most
  compressive one: the eigenvector of sym(sigma) with the algebraically smallest eigenvalue.
  The angle between the band line and that direction is pi/2 minus it (Mohr-Coulomb:
  angle_to_major = pi/4 + phi/2);
- ``unstable``: ``min det Q <= noise_band``. The band is absolute (units of D^2); by default
  ``rel_noise * max|D|^2`` with ``rel_noise = 1e-6``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "AcousticResult",
    "acoustic_tensor",
    "detq",
    "detq_coefficients",
    "min_detq",
    "DEFAULT_REL_NOISE",
]

DEFAULT_REL_NOISE = 1.0e-6
"""Default relative noise band: noise_band = DEFAULT_REL_NOISE * max|D|^2."""

_N_CHECK = 64  # coarse sampling that checks the root-based minimum
_N_DENSE = 4096  # dense sampling of the fallback
_NEWTON_ITERS = 4


@dataclass(frozen=True)
class AcousticResult:
    """Minimum of det Q over reference normals and its band geometry.

    Attributes
    ----------
    min : float
        Minimum of det Q(theta) over theta in [0, pi) [units of D^2, e.g. (N/m)^2].
    theta : float
        Reference normal angle of the minimiser [rad], in [0, pi).
    N : (2,) float64
        Reference band normal (cos theta, sin theta).
    n : (2,) float64
        Current band normal F^-T N / |F^-T N| (equals N when F is the identity).
    angle_to_major : float or None
        Angle [rad] in [0, pi/2] between the current band normal ``n`` and the major (most
        compressive) principal stress direction of ``sigma``. None when no sigma was given,
        nan when sigma is isotropic (direction undefined).
    normalised : float or None
        ``min / reference``; None when no reference was given.
    unstable : bool
        ``min <= noise_band``.
    noise_band : float
        Absolute band used for the flag [units of D^2].
    coefficients : (5,) float64
        Quartic coefficients a_0..a_4 of det Q (module docstring).
    method : str
        ``"roots"`` (critical points of the quartic) or ``"sampling"`` (fallback).
    """

    min: float
    theta: float
    N: np.ndarray
    n: np.ndarray
    angle_to_major: float | None
    normalised: float | None
    unstable: bool
    noise_band: float
    coefficients: np.ndarray
    method: str


# --------------------------------------------------------------------------- validation


def _check_D(D) -> np.ndarray:
    D = np.asarray(D, dtype=np.float64)
    if D.shape != (2, 2, 2, 2):
        raise ValueError(f"D: expected shape (2, 2, 2, 2), got {D.shape}")
    if not np.all(np.isfinite(D)):
        raise ValueError("D: all entries must be finite (found NaN or inf)")
    return D


def _check_matrix(name: str, A) -> np.ndarray:
    A = np.asarray(A, dtype=np.float64)
    if A.shape != (2, 2):
        raise ValueError(f"{name}: expected shape (2, 2), got {A.shape}")
    if not np.all(np.isfinite(A)):
        raise ValueError(f"{name}: all entries must be finite (found NaN or inf)")
    return A


def _check_theta(theta) -> np.ndarray:
    t = np.asarray(theta, dtype=np.float64)
    if not np.all(np.isfinite(t)):
        raise ValueError("theta: all angles must be finite (found NaN or inf)")
    return t


# --------------------------------------------------------------------------- evaluation


def acoustic_tensor(D, theta) -> np.ndarray:
    """Acoustic tensor Q_ik = N_J D_iJkL N_L for N = (cos theta, sin theta) (paper eq. 2.11).

    Parameters
    ----------
    D : (2, 2, 2, 2) array_like
        Tangent D[i, J, k, L] = dP_iJ/dF_kL [N/m]; used as given (not symmetrised).
    theta : float or array_like of shape (...)
        Reference normal angles [rad].

    Returns
    -------
    Q : (..., 2, 2) float64
        Acoustic tensors [N/m], one per angle.
    """
    D = _check_D(D)
    t = _check_theta(theta)
    N = np.stack([np.cos(t), np.sin(t)], axis=-1)
    return np.einsum("...j,ijkl,...l->...ik", N, D, N)


def detq(D, theta) -> np.ndarray | float:
    """det Q(theta), computed from the acoustic tensor itself.

    Parameters
    ----------
    D : (2, 2, 2, 2) array_like
        Tangent D[i, J, k, L] = dP_iJ/dF_kL [N/m].
    theta : float or array_like of shape (...)
        Reference normal angles [rad].

    Returns
    -------
    det : float or (...) float64
        det Q [(N/m)^2]; a float for a scalar theta.
    """
    Q = acoustic_tensor(D, theta)
    d = Q[..., 0, 0] * Q[..., 1, 1] - Q[..., 0, 1] * Q[..., 1, 0]
    return float(d) if d.ndim == 0 else d


def detq_coefficients(D) -> np.ndarray:
    """Coefficients of det Q as a homogeneous quartic form in (cos t, sin t).

    Parameters
    ----------
    D : (2, 2, 2, 2) array_like
        Tangent D[i, J, k, L] = dP_iJ/dF_kL [N/m].

    Returns
    -------
    a : (5,) float64
        ``det Q(t) = sum_m a[m] cos(t)^(4-m) sin(t)^m`` [(N/m)^2].
    """
    D = _check_D(D)
    A = D[:, 0, :, 0]
    B = D[:, 0, :, 1] + D[:, 1, :, 0]
    C = D[:, 1, :, 1]

    def q(i, k):  # Q_ik as coefficients of (c^2, c s, s^2)
        return np.array([A[i, k], B[i, k], C[i, k]])

    return np.convolve(q(0, 0), q(1, 1)) - np.convolve(q(0, 1), q(1, 0))


def _eval_quartic(a: np.ndarray, t: np.ndarray) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    return (((a[0] * c + a[1] * s) * c + a[2] * s * s) * c + a[3] * s**3) * c + a[4] * s**4


def _fourier(a: np.ndarray) -> tuple[float, float, float, float, float]:
    """det Q = f0 + c2 cos 2t + s2 sin 2t + c4 cos 4t + s4 sin 4t."""
    f0 = (3.0 * a[0] + a[2] + 3.0 * a[4]) / 8.0
    c2 = (a[0] - a[4]) / 2.0
    s2 = (a[1] + a[3]) / 4.0
    c4 = (a[0] - a[2] + a[4]) / 8.0
    s4 = (a[1] - a[3]) / 8.0
    return f0, c2, s2, c4, s4


def _newton_polish(a: np.ndarray, t: np.ndarray) -> list[np.ndarray]:
    """Newton iterates on d(det Q)/dt = 0, each kept as a candidate (extra candidates only help)."""
    _, c2, s2, c4, s4 = _fourier(a)
    out = []
    with np.errstate(divide="ignore", invalid="ignore"):
        for _ in range(_NEWTON_ITERS):
            d1 = -2 * c2 * np.sin(2 * t) + 2 * s2 * np.cos(2 * t) - 4 * c4 * np.sin(4 * t) + 4 * s4 * np.cos(4 * t)
            d2 = -4 * c2 * np.cos(2 * t) - 4 * s2 * np.sin(2 * t) - 16 * c4 * np.cos(4 * t) - 16 * s4 * np.sin(4 * t)
            step = np.where(d2 > 0, d1 / np.where(d2 > 0, d2, 1.0), 0.0)  # only towards minima
            t = t - np.clip(step, -0.1, 0.1)
            out.append(t.copy())
    return out


def _critical_candidates(a: np.ndarray) -> np.ndarray:
    b = np.array(
        [
            a[1],
            2.0 * a[2] - 4.0 * a[0],
            3.0 * a[3] - 3.0 * a[1],
            4.0 * a[4] - 2.0 * a[2],
            -a[3],
        ]
    )
    cands = [np.array([0.0, 0.5 * math.pi])]
    if np.any(b != 0.0):
        roots = np.roots(b[::-1])  # np.roots strips leading zeros (the t = pi/2 root)
        if roots.size:
            cands.append(np.arctan(roots.real))
    t = np.concatenate(cands)
    return np.concatenate([t] + _newton_polish(a, t))


def _sampling_candidates(a: np.ndarray) -> np.ndarray:
    t = np.arange(_N_DENSE) * (math.pi / _N_DENSE)
    f = _eval_quartic(a, t)
    best = t[np.argsort(f, kind="stable")[:8]]
    # golden-section refinement within one sample spacing of each best sample
    h = math.pi / _N_DENSE
    refined = []
    g = (math.sqrt(5.0) - 1.0) / 2.0
    for t0 in best:
        lo, hi = t0 - h, t0 + h
        for _ in range(60):
            x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)
            if _eval_quartic(a, np.array(x1)) <= _eval_quartic(a, np.array(x2)):
                hi = x2
            else:
                lo = x1
        refined.append(0.5 * (lo + hi))
    return np.concatenate([t, np.asarray(refined)])


def _argmin(a: np.ndarray, t: np.ndarray, scale: float) -> tuple[float, float]:
    t = np.mod(t, math.pi)
    t = np.where(t >= math.pi, 0.0, t)
    f = _eval_quartic(a, t)
    fmin = float(np.min(f))
    tie = 64.0 * np.finfo(np.float64).eps * scale
    theta = float(np.min(t[f <= fmin + tie]))
    return float(_eval_quartic(a, np.array(theta))), theta


def min_detq(
    D,
    F=None,
    sigma=None,
    reference: float | None = None,
    noise_band: float | None = None,
    *,
    rel_noise: float = DEFAULT_REL_NOISE,
) -> AcousticResult:
    """Minimum of det Q over reference normals, with band geometry and instability flag.

    Parameters
    ----------
    D : (2, 2, 2, 2) array_like
        Tangent D[i, J, k, L] = dP_iJ/dF_kL [N/m] (paper eq. 2.12-2.13); not symmetrised.
    F : (2, 2) array_like, optional
        Deformation gradient at which D holds, det F > 0; maps the reference normal to the
        current one, n ~ F^-T N. Default: identity.
    sigma : (2, 2) array_like, optional
        Cauchy stress [N/m], tension positive; gives ``angle_to_major``.
    reference : float, optional
        Reference det Q (e.g. its minimum at the start of loading) [(N/m)^2], finite and
        non-zero; gives ``normalised = min / reference``.
    noise_band : float, optional
        Absolute band [(N/m)^2], >= 0: ``unstable = min <= noise_band``.
        Default ``rel_noise * max|D|^2``.
    rel_noise : float, optional
        Relative band used when ``noise_band`` is None, >= 0.

    Returns
    -------
    AcousticResult
    """
    D = _check_D(D)
    F = np.eye(2) if F is None else _check_matrix("F", F)
    if not np.linalg.det(F) > 0.0:
        raise ValueError(f"F: det F must be > 0, got {np.linalg.det(F):.6g}")
    if sigma is not None:
        sigma = _check_matrix("sigma", sigma)
    if reference is not None:
        reference = float(reference)
        if not math.isfinite(reference) or reference == 0.0:
            raise ValueError(f"reference: must be finite and non-zero, got {reference!r}")
    if not (math.isfinite(rel_noise) and rel_noise >= 0.0):
        raise ValueError(f"rel_noise: must be finite and >= 0, got {rel_noise!r}")
    dmax = float(np.max(np.abs(D)))
    if noise_band is None:
        noise_band = rel_noise * dmax * dmax
    else:
        noise_band = float(noise_band)
        if not (math.isfinite(noise_band) and noise_band >= 0.0):
            raise ValueError(f"noise_band: must be finite and >= 0, got {noise_band!r}")

    a = detq_coefficients(D)
    scale = float(np.sum(np.abs(a))) or 1.0
    fmin, theta = _argmin(a, _critical_candidates(a), scale)
    method = "roots"
    check = _eval_quartic(a, np.arange(_N_CHECK) * (math.pi / _N_CHECK))
    if float(np.min(check)) < fmin - 1e-12 * scale:
        fmin, theta = _argmin(a, _sampling_candidates(a), scale)
        method = "sampling"

    N = np.array([math.cos(theta), math.sin(theta)])
    n = np.linalg.solve(F.T, N)
    n = n / np.linalg.norm(n)

    angle = None
    if sigma is not None:
        w, v = np.linalg.eigh(0.5 * (sigma + sigma.T))
        if w[1] - w[0] <= 1e-12 * max(abs(w[0]), abs(w[1])):  # isotropic (or zero) stress
            angle = float("nan")
        else:
            major = v[:, 0]  # most compressive (algebraically smallest, tension positive)
            angle = float(math.acos(min(1.0, abs(float(n @ major)))))

    return AcousticResult(
        min=fmin,
        theta=theta,
        N=N,
        n=n,
        angle_to_major=angle,
        normalised=None if reference is None else fmin / reference,
        unstable=bool(fmin <= noise_band),
        noise_band=float(noise_band),
        coefficients=a,
        method=method,
    )

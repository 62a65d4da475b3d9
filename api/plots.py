"""Plots of result curves (matplotlib, Agg backend)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

SIGN_NOTE = "tension positive; p = -(s1+s2)/2, q = (s1-s2)/2 (q/p = sin phi_mob)"


def _fig():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_element_curves(result: dict, path: str | Path) -> None:
    """Stress-strain, volumetric strain and stress path of a DEM element test (or FEM/FE2 run)."""
    plt = _fig()
    c = result["curves"]
    E = np.array([x["E"] for x in c])
    S = np.array([x["sigma"] for x in c])
    p = np.array([x["p"] for x in c])
    q = np.array([x["q"] for x in c])
    Ev = np.array([x["E_v"] for x in c])
    shear = result.get("test") == "shear"
    strain = E[:, 0, 1] if shear else -E[:, 1, 1]
    xlabel = "shear strain E_xy [-]" if shear else "axial strain -E_yy [-]"
    fig, ax = plt.subplots(2, 2, figsize=(10, 8))
    if shear:
        ax[0, 0].plot(strain, -S[:, 0, 1] / p[0] if p[0] else S[:, 0, 1], label="-sigma_xy / p0")
        ax[0, 0].plot(strain, q / np.where(p > 0, p, np.nan), label="q / p")
    else:
        ax[0, 0].plot(strain, -S[:, 1, 1], label="-sigma_yy")
        ax[0, 0].plot(strain, -S[:, 0, 0], label="-sigma_xx")
    ax[0, 0].set_xlabel(xlabel)
    ax[0, 0].set_ylabel("stress [N/m] (compression shown positive)" if not shear else "stress ratio [-]")
    ax[0, 0].legend()
    ax[0, 1].plot(strain, Ev)
    ax[0, 1].set_xlabel(xlabel)
    ax[0, 1].set_ylabel("E_v = det F - 1 [-] (dilation positive)")
    ax[1, 0].plot(p, q)
    ax[1, 0].set_xlabel("p [N/m]")
    ax[1, 0].set_ylabel("q [N/m]")
    ax[1, 0].set_title("stress path")
    ax[1, 1].plot(strain, q / np.where(p > 0, p, np.nan), label="q/p")
    if "phi" in c[0]:
        ax2 = ax[1, 1].twinx()
        ax2.plot(strain, [x["phi"] for x in c], "g--", label="phi")
        ax2.set_ylabel("solid fraction phi", color="g")
    ax[1, 1].set_xlabel(xlabel)
    ax[1, 1].set_ylabel("q / p [-]")
    fig.suptitle(f"{result.get('kind', '')} {result.get('test', '')}: {SIGN_NOTE}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)

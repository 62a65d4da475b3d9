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
    if isinstance(c, dict):  # one list per quantity (result.json) -> one dict per point
        n = len(c["p"])
        c = [{k: v[i] for k, v in c.items() if isinstance(v, list) and len(v) == n} for i in range(n)]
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


def plot_fe2(doc: dict, out: str | Path) -> None:
    """Macro curves beside the direct-DEM twin, and the det Q map (per Gauss point against load)."""
    plt = _fig()
    out = Path(out)
    c = doc["curves"]
    E = np.array(c["E"])
    S = np.array(c["sigma"])
    shear = doc.get("test") == "shear"
    x = E[:, 0, 1] if shear else -E[:, 1, 1]
    xl = "shear strain E_xy [-]" if shear else "axial strain -E_yy [-]"
    fig, ax = plt.subplots(1, 3, figsize=(14, 4.2))
    qp = np.array(c["q"]) / np.where(np.array(c["p"]) > 0, np.array(c["p"]), np.nan)
    ax[0].plot(
        x,
        -S[:, 1, 1] if not shear else S[:, 0, 1],
        "b-o",
        ms=3,
        label="FE2 " + ("-sigma_yy" if not shear else "sigma_xy"),
    )
    ax[1].plot(x, c["E_v"], "b-o", ms=3, label="FE2")
    ax[2].plot(x, qp, "b-o", ms=3, label="FE2")
    tw = doc.get("twin")
    if tw:
        Et = np.array(tw["E"])
        St = np.array(tw["sigma"])
        xt = Et[:, 0, 1] if shear else -Et[:, 1, 1]
        ax[0].plot(xt, -St[:, 1, 1] if not shear else St[:, 0, 1], "r-", label="direct DEM twin")
        ax[1].plot(xt, tw["E_v"], "r-", label="direct DEM twin")
        ax[2].plot(xt, tw["q_over_p"], "r-", label="direct DEM twin")
    ax[0].set_ylabel("stress [N/m] (compression positive)" if not shear else "sigma_xy [N/m]")
    ax[1].set_ylabel("E_v = det F - 1")
    ax[2].set_ylabel("q / p")
    for a in ax:
        a.set_xlabel(xl)
        a.legend(fontsize=8)
    fig.suptitle(f"{doc.get('kind')} {doc.get('test')} {doc.get('name', '')}: {SIGN_NOTE}", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=90)
    plt.close(fig)
    dq = doc.get("detq")
    if dq and dq["min"]:
        M = np.array(dq["min"])
        U = np.array(dq["unstable"])
        fig, ax = plt.subplots(figsize=(7, 4))
        ref = np.where(M[0] != 0, np.abs(M[0]), 1.0)
        Nrm = np.clip(M / ref, -1.0, 1.0)  # det Q / |det Q at the start|: 1 elastic start, <= 0 unstable
        im = ax.imshow(
            Nrm.T,
            aspect="auto",
            origin="lower",
            cmap="RdBu",
            vmin=-1.0,
            vmax=1.0,
            extent=(-0.5, len(dq["load"]) - 0.5, -0.5, M.shape[1] - 0.5),
        )
        ys, xs = np.nonzero(U.T)
        ax.plot(xs, ys, "kx", ms=6, label="det Q <= noise band")
        ax.set_xlabel(
            "output point with a tangent (load "
            + (f"{dq['load'][0]:.3g} .. {dq['load'][-1]:.3g})" if dq["load"] else ")")
        )
        ax.set_ylabel("Gauss point")
        ax.set_title("min det Q / |min det Q at the start| per Gauss point (clipped to [-1, 1])")
        if xs.size:
            ax.legend(fontsize=8)
        fig.colorbar(im, ax=ax)
        fig.tight_layout()
        fig.savefig(out / "detq.png", dpi=90)
        plt.close(fig)


def _draw_specimen(ax, f: dict, magnify: float, norm) -> None:
    """One step's deformed mesh on ``ax``: elements coloured by the mean normalised det Q of
    their Gauss points, the points as dots, unstable ones as black crosses."""
    from matplotlib.collections import PolyCollection

    X = np.asarray(f["X"])
    conn = np.asarray(f["connectivity"])
    u = np.zeros_like(X) if f.get("u") is None else np.asarray(f["u"])
    x = X + magnify * u
    g = f["gauss"]
    d = np.asarray(g.get("detq_normalised", [np.nan] * (4 * len(conn))), dtype=np.float64)
    elem = np.nanmean(d.reshape(-1, 4), axis=1) if np.isfinite(d).any() else np.full(len(conn), np.nan)
    ax.add_collection(PolyCollection([X[e] for e in conn], facecolors="none", edgecolors="0.75", linestyles=":"))
    pc = PolyCollection([x[e] for e in conn], array=elem, cmap="RdBu", norm=norm, edgecolors="k", linewidths=0.6)
    ax.add_collection(pc)
    from services.dataset import gauss_point_places

    xg = gauss_point_places(x, conn)
    ax.scatter(xg[:, 0], xg[:, 1], c=d, cmap="RdBu", norm=norm, s=14, edgecolors="k", linewidths=0.4)
    unst = np.asarray(g.get("unstable", [False] * len(xg)), dtype=bool)
    if unst.any():
        ax.plot(xg[unst, 0], xg[unst, 1], "kx", ms=7)
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_title(f"step {f['step']}, strain {f['strain']:.3g}\n{int(unst.sum())} unstable", fontsize=8)
    ax.set_xticks([])
    ax.set_yticks([])
    return pc


def plot_specimen(store, run_id: str, out: str | Path, magnify: float = 1.0, strip: int = 5) -> list[Path]:
    """``specimen.png``: the deformed specimen at the last committed step, coloured by det Q over
    its first value (unstable points crossed); ``specimen_strip.png``: ``strip`` steps from the
    first to the last. Nothing for a run without nodal displacements (history ``u``)."""
    from matplotlib.colors import Normalize

    from services.dataset import fields_at

    out = Path(out)
    last = fields_at(store, run_id)
    if last.get("u") is None:
        return []
    plt = _fig()
    norm = Normalize(vmin=-1.0, vmax=1.0)
    written = []
    fig, ax = plt.subplots(figsize=(4.5, 5.5))
    pc = _draw_specimen(ax, last, magnify, norm)
    fig.colorbar(pc, ax=ax, shrink=0.8, label="min det Q / det Q at step 0")
    fig.suptitle(f"{run_id}" + (f" (displacements x{magnify:g})" if magnify != 1 else ""), fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "specimen.png", dpi=90)
    plt.close(fig)
    written.append(out / "specimen.png")
    n = last["steps"]
    steps = sorted(set(np.linspace(0, n - 1, min(strip, n)).round().astype(int).tolist()))
    fig, axs = plt.subplots(1, len(steps), figsize=(2.6 * len(steps), 3.6), squeeze=False)
    for a, s in zip(axs[0], steps):
        pc = _draw_specimen(a, fields_at(store, run_id, s), magnify, norm)
    fig.colorbar(pc, ax=list(axs[0]), shrink=0.8, label="det Q / det Q0")
    fig.savefig(out / "specimen_strip.png", dpi=90)
    plt.close(fig)
    written.append(out / "specimen_strip.png")
    return written

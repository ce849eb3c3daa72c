"""Figures. Matplotlib is imported inside each function and drawn on an Agg canvas, so
nothing here needs a display or touches pyplot's global state."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from densafe.systems.toy import ToyResult

__all__ = ["plot_toy"]


def plot_toy(result: ToyResult, path: str | os.PathLike[str]) -> None:
    """Fig. 3: the toy densities by characteristics, KDE and the adjoint, and KDE - ODE.

    Parameters
    ----------
    result : ToyResult
    path : path
        Output image (format from the suffix).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    g = result.grid
    x0, x1 = g.axes
    extent = (float(x0[0]), float(x0[-1]), float(x1[0]), float(x1[-1]))
    ode, kde, adj = result.rho_ode, result.rho_kde, result.rho_adjoint
    vmax = float(max(ode.max(), kde.max(), adj.max()))
    fig = Figure(figsize=(16, 4.2), constrained_layout=True)
    FigureCanvasAgg(fig)
    axs = fig.subplots(1, 4)
    panels = [
        (ode, "characteristics (ODE)"),
        (kde, "kernel density estimation"),
        (adj, "discrete adjoint"),
    ]
    im = None
    for ax, (rho, title) in zip(axs[:3], panels, strict=True):
        # arrays are [i, j] = (axis_0[i], axis_1[j]): transpose so that x_0 is horizontal
        im = ax.imshow(rho.T, origin="lower", extent=extent, vmin=0.0, vmax=vmax,
                       cmap="viridis", aspect="equal")
        ax.set_title(title)
        ax.set_xlabel("$x_1$")
        ax.set_ylabel("$x_2$")
    assert im is not None
    fig.colorbar(im, ax=axs[:3].tolist(), shrink=0.8, label=r"$\rho_s$")
    d = kde - ode
    lim = float(np.abs(d).max()) or 1.0
    im2 = axs[3].imshow(d.T, origin="lower", extent=extent, vmin=-lim, vmax=lim,
                        cmap="RdBu_r", aspect="equal")
    l1, _ = result.differences[("kde", "characteristics")]
    axs[3].set_title(f"KDE - ODE (rel. L1 {100 * l1:.2f}%)")
    axs[3].set_xlabel("$x_1$")
    fig.colorbar(im2, ax=axs[3], shrink=0.8)
    fig.savefig(os.fspath(path), dpi=110)

"""Figures. Matplotlib is imported inside each function and drawn on an Agg canvas, so
nothing here needs a display or touches pyplot's global state."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from densafe.scenario import SegwayScenario
    from densafe.synthesis import SynthesisResult
    from densafe.systems.toy import ToyResult

__all__ = ["plot_toy", "plot_segway_paths", "plot_segway_inputs", "plot_slices", "plot_history"]


def _figure(figsize: tuple[float, float]) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, constrained_layout=True)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | os.PathLike[str], dpi: int = 110) -> None:
    """Write the figure atomically: a temporary name in the same folder, then a rename."""
    p = os.fspath(path)
    root, ext = os.path.splitext(p)
    tmp = f"{root}.tmp{os.getpid()}{ext}"
    try:
        fig.savefig(tmp, dpi=dpi)
        os.replace(tmp, p)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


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
    _save(fig, path)


def _segway_outline(ax: object, sc: SegwayScenario, x: np.ndarray, color: str,
                    alpha: float) -> None:
    """Wheel and pole of the Segway at state ``x`` (4,), drawn into ``ax``."""
    from matplotlib.patches import Circle

    from densafe.systems.segway import pole_tip

    p = sc.params
    s, th = float(x[0]), float(x[2])
    tip = pole_tip(np.asarray(x, dtype=float)[:, None], p)[:, 0]
    wheel = Circle((s, p.r), p.r, fill=False, color=color, alpha=alpha)
    ax.add_patch(wheel)  # type: ignore[attr-defined]
    # the body from the axle along theta, and the pole to its tip
    top = (s + 0.5 * np.sin(th), p.r + 0.5 * np.cos(th))
    ax.plot([s, top[0]], [p.r, top[1]], color=color, alpha=alpha, lw=3)  # type: ignore[attr-defined]
    ax.plot([s, tip[0]], [p.r, tip[1]], color=color, alpha=alpha, lw=1)  # type: ignore[attr-defined]


def plot_segway_paths(sc: SegwayScenario, t: np.ndarray, x_u0: np.ndarray, x_us: np.ndarray,
                      path: str | os.PathLike[str]) -> None:
    """Fig. 4: the Segway and its pole-tip path past the obstacle, ``u0`` against ``u*``.

    Parameters
    ----------
    t : ndarray, shape (T,)
    x_u0, x_us : ndarray, shape (T, 4)
        Trajectories from the same initial state under ``u0`` and ``u*``.
    """
    from matplotlib.patches import Circle

    from densafe.systems.segway import pole_tip

    fig = _figure((11, 4.5))
    ax = fig.subplots()
    c = sc.danger.obstacle_center
    ax.add_patch(Circle((float(c[0]), float(c[1])), sc.danger.obstacle_radius, color="0.35",
                        alpha=0.6, label="obstacle"))
    for x, col, name in ((x_u0, "tab:blue", "legacy $u_0$"), (x_us, "tab:red", "safe $u^*$")):
        tip = pole_tip(x.T, sc.params)
        ax.plot(tip[0], tip[1], ":", color=col, lw=2, label=f"pole tip, {name}")
        for k in np.linspace(0, len(t) - 1, 7).astype(int):
            _segway_outline(ax, sc, x[k], col, 0.35)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_aspect("equal")
    ax.set_xlabel("horizontal position (m)")
    ax.set_ylabel("height (m)")
    ax.set_ylim(-0.05, 1.4)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("Fig. 4: pole-tip paths past the obstacle")
    _save(fig, path)


def plot_segway_inputs(t: np.ndarray, u_star: np.ndarray, u0_along: np.ndarray,
                       path: str | os.PathLike[str]) -> None:
    """Fig. 6: the safe input ``u*`` and the legacy ``u0`` along the closed loop of ``u*``."""
    fig = _figure((8, 3.5))
    ax = fig.subplots()
    ax.plot(t, u_star, color="tab:red", label="safe $u^*$")
    ax.plot(t, u0_along, color="tab:blue", label="legacy $u_0(x(t))$")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("torque (N m)")
    ax.legend()
    ax.grid(alpha=0.3)
    ax.set_title("Fig. 6: input signals")
    _save(fig, path)


def plot_slices(result: SynthesisResult, path: str | os.PathLike[str],
                v_slice: float = 0.6) -> None:
    """Slices of V, rho_s and sigma in the (s, theta) plane.

    V at the nodes nearest ``v = v_slice``, ``theta_dot = 0``; rho_s and sigma as their
    maxima over (v, theta_dot), with the danger set's outline.
    """
    g = result.grid
    ax_s, ax_v, ax_th, ax_thd = g.axes
    iv = int(np.argmin(np.abs(ax_v - v_slice)))
    ithd = int(np.argmin(np.abs(ax_thd)))
    extent = (float(ax_s[0]), float(ax_s[-1]), float(ax_th[0]), float(ax_th[-1]))
    panels = [
        (result.value[:, iv, :, ithd],
         f"V at v={ax_v[iv]:.2f}, $\\dot\\theta$={ax_thd[ithd]:.2f}"),
        (result.density.max(axis=(1, 3)), r"$\rho_s$, max over v, $\dot\theta$"),
        (result.sigma.max(axis=(1, 3)), r"$\sigma$, max over v, $\dot\theta$"),
    ]
    danger = result.danger.any(axis=(1, 3))
    fig = _figure((15, 4))
    axs = fig.subplots(1, 3)
    for ax, (field, title) in zip(axs, panels, strict=True):
        im = ax.imshow(field.T, origin="lower", extent=extent, aspect="auto", cmap="viridis")
        ax.contour(ax_s, ax_th, danger.T.astype(float), levels=[0.5], colors="w",
                   linewidths=1)
        ax.set_title(title)
        ax.set_xlabel("s (m)")
        ax.set_ylabel(r"$\theta$ (rad)")
        fig.colorbar(im, ax=ax, shrink=0.85)
    _save(fig, path)


def plot_history(history: list[dict[str, float]], path: str | os.PathLike[str]) -> None:
    """Convergence of Algorithm 1: density excess in X_d, costs and multiplier size."""
    k = np.array([h["iteration"] for h in history])
    fig = _figure((12, 3.6))
    axs = fig.subplots(1, 3)
    exc = np.array([h["excess"] for h in history])
    axs[0].semilogy(k, np.maximum(exc, 1e-12), "o-", ms=3)
    axs[0].set_title(r"max$_{X_d}$ $(\rho_s - \rho^{max})^+$")
    axs[1].plot(k, [h["primal_cost"] for h in history], "o-", ms=3,
                label=r"$\langle\phi_+, V\rangle$")
    axs[1].plot(k, [h["dual_cost"] for h in history], "s-", ms=3,
                label=r"$\langle\rho, C_u\rangle$")
    axs[1].legend(fontsize=8)
    axs[1].set_title("costs")
    axs[2].semilogy(k, np.maximum([h["sigma_max"] for h in history], 1e-12), "o-", ms=3)
    axs[2].set_title(r"max $\sigma$")
    for ax in axs:
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
    _save(fig, path)

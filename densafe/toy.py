"""``densafe toy``: the toy example of Fig. 3, a damped rotation fed by a Gaussian supply.

``x' = A x`` with ``A = [[-0.05, 0.6], [-0.6, -0.05]]``, ``phi_+ = N(mu, 0.1 I)``,
``mu = (-2, 2)``, ``kappa = 0.15``; ``kappa + div f = 0.05 > 0`` everywhere, so
Proposition 1 applies. :func:`run_toy` (``densafe toy``) computes ``rho_s`` on a grid over
``[-4, 4]^2`` by KDE, by characteristics and by the discrete adjoint (both schemes), and
compares them (:class:`ToyResult`).

The toy is a closed loop, not a control problem, so it is no system of
:mod:`densafe.systems`: it lives here, in the application layer, with its runner.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from densafe.errors import InvalidInput
from densafe.grid import Grid
from densafe.io import atomic_savez
from densafe.supply import Gaussian

__all__ = ["A_TOY", "MU_TOY", "COV_TOY", "KAPPA_TOY", "toy_closed_loop", "toy_supply",
           "toy_grid", "toy_divergence", "compare", "ToyResult", "run_toy"]

Array = NDArray[np.float64]

A_TOY = np.array([[-0.05, 0.6], [-0.6, -0.05]])
MU_TOY = np.array([-2.0, 2.0])
COV_TOY = 0.1 * np.eye(2)
KAPPA_TOY = 0.15
BOX = 4.0

#: Defaults of :func:`run_toy` (and of ``densafe toy``).
DEFAULT_SAMPLES = 50_000
DEFAULT_GRID = 161
DEFAULT_T_S = 0.025  # the KDE refuses 0.04 (a step moves farther than h = 0.075)


def toy_closed_loop(x: Array) -> Array:
    """``f(x) = A x``, state-first ``(2, *b) -> (2, *b)``."""
    result: Array = np.einsum("ij,j...->i...", A_TOY, x)
    return result


def toy_divergence(x: Array) -> Array:
    """``div f = tr A = -0.1``, shape ``b``."""
    return np.full(np.shape(x)[1:], np.trace(A_TOY))


def toy_supply() -> Gaussian:
    """``phi_+ = N(mu, 0.1 I)`` with unit intensity (``Phi_+ = 1``)."""
    return Gaussian(MU_TOY, COV_TOY)


def toy_grid(n: int = DEFAULT_GRID) -> Grid:
    """``n x n`` nodes over ``[-4, 4]^2``."""
    return Grid([-BOX, -BOX], [BOX, BOX], (n, n))


def compare(a: Array, b: Array) -> tuple[float, float]:
    """Relative L1 and max differences of ``a`` against the reference ``b``."""
    l1 = float(np.abs(a - b).sum() / np.abs(b).sum())
    mx = float(np.abs(a - b).max() / np.abs(b).max())
    return l1, mx


@dataclass
class ToyResult:
    """Everything :func:`run_toy` computed.

    Attributes
    ----------
    grid : Grid
    results : dict of str to DensityResult
        Keyed ``"kde"``, ``"characteristics"``, ``"adjoint"`` (the upwind chain's) and
        ``"adjoint_sl"`` (the semi-Lagrangian chain's, :mod:`densafe.density.semilagrangian`).
    differences : dict of (str, str) to (float, float)
        ``(a, b) -> (relative L1, relative max)`` of ``a`` against ``b``.
    expected_mass : float
        ``Phi_+ / kappa``.
    npz_path, png_path : Path
    seconds : float
    """

    grid: Any
    results: dict[str, Any]
    differences: dict[tuple[str, str], tuple[float, float]]
    expected_mass: float
    npz_path: Path
    png_path: Path | None
    seconds: float
    settings: dict[str, object] = field(default_factory=dict)

    @property
    def rho_kde(self) -> Array:
        return np.asarray(self.results["kde"].density)

    @property
    def rho_ode(self) -> Array:
        return np.asarray(self.results["characteristics"].density)

    @property
    def rho_adjoint(self) -> Array:
        return np.asarray(self.results["adjoint"].density)

    @property
    def rho_adjoint_sl(self) -> Array:
        return np.asarray(self.results["adjoint_sl"].density)

    def summary(self) -> str:
        """A short human-readable report (what ``densafe toy`` prints)."""
        lines = [f"toy example (Fig. 3): grid {self.grid.shape}, Phi_+/kappa = "
                 f"{self.expected_mass:.6g}"]
        for name, r in self.results.items():
            lines.append(
                f"  {name:16s} mass {r.total_mass:.6g} ({100 * r.mass_error:+.3f}% vs "
                f"Phi_+/kappa)  {r.timings.get('total', float('nan')):.2f} s")
        for (a, b), (l1, mx) in self.differences.items():
            lines.append(f"  {a} vs {b}: relative L1 {100 * l1:.3f}%, relative max "
                         f"{100 * mx:.3f}%")
        png = f" and {self.png_path}" if self.png_path else ""
        lines.append(f"  wrote {self.npz_path}{png}")
        lines.append(f"  total {self.seconds:.1f} s")
        return "\n".join(lines)


def run_toy(out_dir: str | Path, *, samples: int | None = None, seed: int | None = 0,
            grid_n: int | None = None, bandwidth: float | None = None,
            t_s: float | None = None, plot: bool = True, progress: bool = True) -> ToyResult:
    """Fig. 3: ``rho_s`` of the toy system by KDE, characteristics and the two adjoints.

    Writes ``toy.npz`` (``axis_0``, ``axis_1``, ``rho_kde``, ``rho_ode``, ``rho_adjoint``
    (upwind), ``rho_adjoint_sl`` (semi-Lagrangian), indexed ``[i, j] = (axis_0[i],
    axis_1[j])``) and ``toy.png`` into ``out_dir``.
    """
    from densafe.density import density_adjoint, density_characteristics, density_kde
    samples = DEFAULT_SAMPLES if samples is None else samples
    grid_n = DEFAULT_GRID if grid_n is None else grid_n
    t_s = DEFAULT_T_S if t_s is None else t_s
    if int(grid_n) != grid_n or grid_n < 3:
        raise InvalidInput(f"`grid_n` must be an integer >= 3, got {grid_n!r}")
    if int(samples) != samples or samples < 1:
        raise InvalidInput(f"`samples` must be a positive integer, got {samples!r}")
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    grid = toy_grid(int(grid_n))
    supply = toy_supply()
    kappa = KAPPA_TOY
    res: dict[str, Any] = {}
    res["kde"] = density_kde(grid, toy_closed_loop, None, supply, kappa,
                             n_trajectories=int(samples), t_s=t_s, bandwidth=bandwidth,
                             rng=seed, progress=progress)
    res["characteristics"] = density_characteristics(
        grid, toy_closed_loop, None, supply, kappa, dt=0.05,
        divergence=toy_divergence)
    res["adjoint"] = density_adjoint(grid, toy_closed_loop, None, supply, kappa)
    res["adjoint_sl"] = density_adjoint(grid, toy_closed_loop, None, supply, kappa,
                                        scheme="semi-lagrangian")
    ode = res["characteristics"].density
    diffs = {
        ("kde", "characteristics"): compare(res["kde"].density, ode),
        ("adjoint", "characteristics"): compare(res["adjoint"].density, ode),
        ("adjoint_sl", "characteristics"): compare(res["adjoint_sl"].density, ode),
        ("kde", "adjoint"): compare(res["kde"].density, res["adjoint"].density),
    }
    npz = out / "toy.npz"
    atomic_savez(npz, axis_0=grid.axes[0], axis_1=grid.axes[1], rho_kde=res["kde"].density,
                 rho_ode=ode, rho_adjoint=res["adjoint"].density,
                 rho_adjoint_sl=res["adjoint_sl"].density)
    result = ToyResult(
        grid=grid, results=res, differences=diffs, expected_mass=supply.total / kappa,
        npz_path=npz, png_path=None, seconds=0.0,
        settings={"samples": samples, "seed": seed, "grid_n": grid_n,
                  "bandwidth": np.asarray(res["kde"].info["bandwidth"]).tolist(), "t_s": t_s})
    if plot:
        from densafe.plots import plot_toy

        result.png_path = out / "toy.png"
        plot_toy(grid.axes, ode, res["kde"].density, res["adjoint"].density, result.png_path,
                 rho_adjoint_sl=res["adjoint_sl"].density)
    result.seconds = time.perf_counter() - t0
    return result

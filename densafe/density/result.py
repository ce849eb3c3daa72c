"""The result object shared by every density method."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["DensityResult"]


@dataclass
class DensityResult:
    """A stationary density ``rho_s`` and how it was computed.

    Attributes
    ----------
    density : ndarray, shape ``grid.shape`` (or the query batch shape)
        ``rho_s`` at the nodes (a density: units of mass per unit volume).
    method : str
        ``"kde"``, ``"adjoint"`` or ``"characteristics"``.
    total_mass : float
        ``sum(density) * cell_volume`` (NaN for scattered query points).
    expected_mass : float
        ``Phi_+ / kappa``, the mass of the exact stationary density (eq. 8 with eq. 10).
    captured_fraction : float
        The fraction of ``expected_mass`` the method can capture: ``1`` for the adjoint,
        ``1 - exp(-kappa T)`` (with the quadrature's exact weights) for a horizon ``T``.
    n_samples : int
        KDE samples (trajectories x recorded times); 0 for the other methods.
    timings : dict of str to float
        Seconds per stage.
    info : dict
        Method-specific details (bandwidth, solver residual, horizon, ...).
    """

    density: NDArray[np.float64]
    method: str
    total_mass: float
    expected_mass: float
    captured_fraction: float = 1.0
    n_samples: int = 0
    timings: dict[str, float] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def mass_error(self) -> float:
        """Relative error of ``total_mass`` against ``expected_mass``."""
        return float(self.total_mass / self.expected_mass - 1.0)

"""The dual: stationary densities of a closed loop (batch rollouts, KDE, characteristics,
and the discrete adjoint of the HJB operator)."""

from densafe.density.kde import default_bandwidth, epanechnikov, kde_at, kde_on_grid
from densafe.density.result import DensityResult
from densafe.density.rollout import Rollout, RolloutError, closed_loop, horizon_steps, rollout
from densafe.density.stationary import (
    METHODS,
    density_adjoint,
    density_characteristics,
    density_kde,
    kde_sample_weights,
    stationary_density,
)

__all__ = [
    "DensityResult",
    "METHODS",
    "Rollout",
    "RolloutError",
    "closed_loop",
    "default_bandwidth",
    "density_adjoint",
    "density_characteristics",
    "density_kde",
    "epanechnikov",
    "horizon_steps",
    "kde_at",
    "kde_on_grid",
    "kde_sample_weights",
    "rollout",
    "stationary_density",
]

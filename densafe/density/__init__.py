"""The dual: stationary densities of a closed loop (batch rollouts, KDE, characteristics,
and the discrete adjoint of the HJB operator)."""

from densafe.density.kde import (
    bandwidth_from_moments,
    default_bandwidth,
    epanechnikov,
    kde_at,
    kde_on_grid,
    kde_scatter,
)
from densafe.density.result import DensityError, DensityResult, MassCheck
from densafe.density.rollout import (
    ENGINES,
    ClosedLoop,
    Rollout,
    RolloutError,
    closed_loop,
    horizon_steps,
    rollout,
)
from densafe.density.stationary import (
    METHODS,
    check_sampling_interval,
    density_adjoint,
    density_characteristics,
    density_kde,
    kde_sample_weights,
    stationary_density,
)

__all__ = [
    "ClosedLoop",
    "DensityError",
    "ENGINES",
    "DensityResult",
    "MassCheck",
    "METHODS",
    "Rollout",
    "RolloutError",
    "bandwidth_from_moments",
    "check_sampling_interval",
    "closed_loop",
    "default_bandwidth",
    "density_adjoint",
    "density_characteristics",
    "density_kde",
    "epanechnikov",
    "horizon_steps",
    "kde_at",
    "kde_on_grid",
    "kde_scatter",
    "kde_sample_weights",
    "rollout",
    "stationary_density",
]

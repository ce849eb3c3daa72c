"""densafe: safe controllers from density functions (Chen, Singletary, Ames)."""

from densafe.grid import Grid
from densafe.problem import ControlAffine, QuadraticCost

__all__ = ["Grid", "ControlAffine", "QuadraticCost"]
__version__ = "0.1.0"

"""The MPI tests: run by `make test-mpi` under `mpiexec -n 1` and `-n 2`.

Without petsc4py and mpi4py (the main environment) nothing here is collected, so the
ordinary `pytest` run of the suite passes over this folder.
"""

from __future__ import annotations

import importlib.util

collect_ignore_glob: list[str] = []
if importlib.util.find_spec("petsc4py") is None or importlib.util.find_spec("mpi4py") is None:
    collect_ignore_glob = ["test_*.py"]

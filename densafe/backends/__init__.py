"""Optional execution backends of the primal-dual loop.

:mod:`densafe.backends.petsc`
    The HJB system on a PETSc DMDA solved by KSP, the discrete adjoint and KDE split over
    MPI ranks, and Algorithm 1 on top (``mpiexec -n K ...``). Needs the ``mpi`` extra
    (petsc4py, mpi4py); ``make test-mpi`` installs a working set on Debian.

Nothing here is imported by ``import densafe``: a backend loads its own dependencies
only when it is used.
"""

__all__: list[str] = []

"""numpy's BLAS held to one thread in every zenform process.

zenform's arrays are tiny (a pose, a few neighbours, one step of fifteen
robots), so BLAS never has work for a second thread. OpenBLAS starts one per
core when numpy is imported all the same, and each spins for a while after
start and after every call: on this project's 2-core machine `import numpy`
alone took 0.19-0.26 s of CPU instead of 0.09-0.11 s, CPU the other processes
of a formation, or the report workers of `zenform simulate`, needed (README,
"Performance"). It must be set before numpy is imported; a value the user set
wins.
"""

from __future__ import annotations

from collections.abc import MutableMapping

# The thread counts that numpy's BLAS builds read at load: OpenBLAS (numpy's
# wheels), OpenMP-threaded builds, MKL.
BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def single_threaded_blas(env: MutableMapping[str, str]) -> MutableMapping[str, str]:
    """Set each BLAS thread count in `env` to 1 unless it is set; returns `env`."""
    for var in BLAS_THREAD_VARS:
        env.setdefault(var, "1")
    return env

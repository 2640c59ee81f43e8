"""numpy's BLAS held to one thread in every zenform process.

zenform's arrays are tiny (a pose, a few neighbours, one step of fifteen
robots), so BLAS never has work for a second thread. OpenBLAS starts one per
core when numpy is imported all the same, and each spins for a while after
start and after every call: on this project's 2-core machine `import numpy`
alone took 0.19-0.26 s of CPU instead of 0.09-0.11 s, CPU the other processes
of a formation, or the report workers of `zenform simulate`, needed
(docs/performance.md, "three changes around the command"). It must be set
before numpy is imported; a thread count the user set, in any of the variables
a BLAS reads, wins.
"""

from __future__ import annotations

from collections.abc import MutableMapping
from typing import TypeVar

Env = TypeVar("Env", bound=MutableMapping[str, str])

# The thread counts that numpy's BLAS builds read at load: OpenBLAS (numpy's
# wheels), OpenMP-threaded builds, MKL.
BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
# Every variable a BLAS takes its thread count from: OpenBLAS reads
# OPENBLAS_NUM_THREADS, then GOTO_NUM_THREADS, then OMP_NUM_THREADS; MKL reads
# MKL_NUM_THREADS before OMP_NUM_THREADS. A user who set any of them chose.
CHOSEN_VARS = (*BLAS_THREAD_VARS, "GOTO_NUM_THREADS")


def single_threaded_blas(env: Env) -> Env:
    """Set the BLAS thread counts in `env` to 1 unless the user chose one
    (any of CHOSEN_VARS set: then `env` is left as it is); returns `env`."""
    if not any(var in env for var in CHOSEN_VARS):
        for var in BLAS_THREAD_VARS:
            env[var] = "1"
    return env

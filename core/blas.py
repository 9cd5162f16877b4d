"""Single-threaded BLAS for the tracker's small matrices.

The tracker multiplies and factors matrices of a few hundred rows at most, many times per
frame. Multi-threaded OpenBLAS spends more time synchronizing its threads than computing at
these sizes, and on a loaded 2-core machine it was seen 30x slower. The command line, the
app, the benchmarks and the tests therefore pin BLAS to one thread (threadpoolctl does this
for every BLAS library loaded in the process, whichever numpy or scipy brought it).
"""

from __future__ import annotations

from threadpoolctl import threadpool_limits

_limiter: object | None = None


def single_threaded_blas() -> None:
    """Limit every loaded BLAS library to one thread for the rest of the process."""
    global _limiter
    import numpy  # noqa: F401  (load the BLAS libraries before limiting them)
    import scipy.linalg  # noqa: F401

    _limiter = threadpool_limits(limits=1, user_api="blas")

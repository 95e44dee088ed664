"""One compute thread: torch and the BLAS libraries that numpy and scipy bring.

statsmodels' ARIMA runs many tiny BLAS calls; with OpenBLAS's default of one thread per core and
other processes on the same two cores, order selection measured 10x slower than with one thread
(19 s against 2 s for three series). ``torch.set_num_threads`` does not reach numpy's or scipy's
OpenBLAS; threadpoolctl does.
"""

from __future__ import annotations

import logging
import os

import torch
from threadpoolctl import threadpool_limits

log = logging.getLogger("predictor.threads")


def limit_threads(threads: int = 1) -> int:
    """Limit torch and every loaded BLAS/OpenMP pool to ``threads`` threads.

    Also sets ``OPENBLAS_NUM_THREADS``/``OMP_NUM_THREADS`` for child processes (when unset).
    Imports scipy's linear algebra first so that its OpenBLAS is loaded and limited too.

    Returns:
        How many thread pools were limited.
    """
    import numpy  # noqa: F401  (loads numpy's OpenBLAS)
    import scipy.linalg  # noqa: F401  (loads scipy's OpenBLAS, which statsmodels uses)

    threads = max(1, int(threads))
    torch.set_num_threads(threads)
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))
    pools = threadpool_limits(limits=threads)
    limited = len(pools.get_original_num_threads())
    log.debug("limited torch and %d thread pools to %d thread(s)", limited, threads)
    return limited

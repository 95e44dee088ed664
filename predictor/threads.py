"""One compute thread: torch and the OpenBLAS copies that numpy and scipy bring.

statsmodels' ARIMA runs many tiny BLAS calls; with OpenBLAS's default of one thread per core and
other processes on the same two cores, order selection measured 10x slower than with one thread
(19 s against 2 s for three series). ``torch.set_num_threads`` does not reach numpy's or scipy's
OpenBLAS, so this module calls their ``*_set_num_threads`` entry points through ctypes (what
threadpoolctl does; that package is not a dependency here).
"""
from __future__ import annotations

import ctypes
import logging
import os

import torch

log = logging.getLogger("predictor.threads")

_SETTERS = (
    "scipy_openblas_set_num_threads64_",
    "scipy_openblas_set_num_threads",
    "openblas_set_num_threads64_",
    "openblas_set_num_threads",
)


def _loaded_openblas() -> list[str]:
    try:
        with open("/proc/self/maps", encoding="utf-8") as maps:
            paths = {line.split()[-1] for line in maps if "openblas" in line.lower() and "/" in line}
    except OSError:  # not Linux: leave the libraries alone
        return []
    return sorted(paths)


def limit_threads(threads: int = 1) -> int:
    """Limit torch and every loaded OpenBLAS to ``threads`` threads.

    Also sets ``OPENBLAS_NUM_THREADS``/``OMP_NUM_THREADS`` for child processes (when unset).
    Imports scipy's linear algebra first so that its OpenBLAS is loaded and limited too.

    Returns:
        How many OpenBLAS libraries were limited.
    """
    import numpy  # noqa: F401  (loads numpy's OpenBLAS)
    import scipy.linalg  # noqa: F401  (loads scipy's OpenBLAS, which statsmodels uses)

    threads = max(1, int(threads))
    torch.set_num_threads(threads)
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))
    limited = 0
    for path in _loaded_openblas():
        try:
            lib = ctypes.CDLL(path)
        except OSError as exc:
            log.debug("cannot open %s: %s", path, exc)
            continue
        for name in _SETTERS:
            setter = getattr(lib, name, None)
            if setter is not None:
                setter(ctypes.c_int(threads))
                limited += 1
                break
    log.debug("limited torch and %d OpenBLAS libraries to %d thread(s)", limited, threads)
    return limited

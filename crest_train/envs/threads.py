"""Keep BLAS single-threaded for simulation.

robosuite's per-substep 7x7 linear algebra is ~17x slower with OpenBLAS's default thread pool on
a 2-core box (106 ms vs 6 ms per lift step, measured).
"""

from __future__ import annotations

import ctypes
import os

_SETTERS = (
    "scipy_openblas_set_num_threads64_",
    "scipy_openblas_set_num_threads",
    "openblas_set_num_threads64_",
    "openblas_set_num_threads",
)
_done = False


def _loaded_blas_paths() -> set[str]:
    """Paths of the OpenBLAS shared libraries loaded into this process (Linux only)."""
    try:
        with open("/proc/self/maps") as maps:
            return {ln.split()[-1] for ln in maps if "openblas" in ln.lower() and "/" in ln}
    except OSError:
        return set()


def limit_blas_threads(n: int = 1) -> None:
    """Set the thread count of every loaded OpenBLAS (numpy's, scipy's) to ``n``, once.

    Args:
        n: number of BLAS threads.
    """
    global _done
    if _done:
        return
    _done = True
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(n))  # for subprocesses started later
    for path in _loaded_blas_paths():
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in _SETTERS:
            if hasattr(lib, name):
                getattr(lib, name)(ctypes.c_int(n))
                break

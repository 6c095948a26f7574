"""crest_train: audit robot policies with CREST and harden them from CREST resets."""

import os as _os

# One BLAS/OpenMP thread per process: multithreaded OpenBLAS made a robosuite step ~17x slower
# on the 2-core machines this runs on. Set before numpy is imported; users can still override.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.1.0"

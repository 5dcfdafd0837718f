"""Test session set-up: one BLAS thread per process (see fleet/__init__.py), set before numpy loads."""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

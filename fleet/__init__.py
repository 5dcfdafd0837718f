"""Many CMPF nodes at once: fleet files, the in-process simulation, metrics, ``mpf-fleet``."""

import os as _os

# The core's matrices are at most 12x12: OpenBLAS's worker threads buy nothing
# there, but they spin between calls and take the second core from the other
# simulation process (measured: half the CPU of a paper-matrix run went to
# them). One BLAS thread per process, unless the user asks for more.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

"""mpf-outer: a Cooperative Moving Path Following outer loop (Reis et al. 2019).

The pure control core (paths, the law, observers, coordination, target
estimator) lives in this package beside the I/O shell; the core never reads a
clock, a socket or a global.
"""

import os as _os

__version__ = "0.1.0"

# The core's matrices are at most 12x12: OpenBLAS's worker threads buy nothing
# there, but they spin between calls and take the second core from the other
# processes of a run (measured: half the CPU of a paper-matrix run went to
# them). One BLAS thread per process, unless the user asks for more. Here,
# before numpy loads, in every process of the project (node, SITL, fleet).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

"""Many CMPF nodes at once: fleet files, the in-process simulation, metrics, ``mpf-fleet``."""

import mpf_outer as _mpf_outer  # noqa: F401  (first: one BLAS thread per process, see mpf_outer/__init__.py)

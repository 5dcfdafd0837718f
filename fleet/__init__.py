"""Many CMPF nodes at once: fleet files, the in-process simulation, metrics, ``mpf-fleet``.

Needs the ``sim`` extra (``python3 -m pip install -e ".[sim]"``); the node (``mpf_outer``) and
the SITL (``sitl``) do not.
"""

import mpf_outer as _mpf_outer  # noqa: F401  (first: one BLAS thread per process, see mpf_outer/__init__.py)

SIM_EXTRA = ("tomli_w", "tqdm")


def missing_sim_extra() -> list:
    """The modules of the ``sim`` extra that are not installed."""
    import importlib.util
    return [m for m in SIM_EXTRA if importlib.util.find_spec(m) is None]

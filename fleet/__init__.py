"""Many CMPF nodes at once: fleet files, the in-process simulation, metrics, ``mpf-fleet``.

Needs the ``sim`` extra (``python3 -m pip install -e ".[sim]"``); the node (``mpf_outer``) and
the SITL (``sitl``) do not.
"""

import mpf_outer as _mpf_outer  # noqa: F401  (first: one BLAS thread per process, see mpf_outer/__init__.py)

try:
    import tomli_w as _tomli_w  # noqa: F401
    import tqdm as _tqdm  # noqa: F401
except ModuleNotFoundError as _exc:
    raise ModuleNotFoundError(f"mpf-fleet (the simulator and launcher) needs the 'sim' extra, which has "
                              f"{_exc.name}: python3 -m pip install -e \".[sim]\"", name=_exc.name) from None

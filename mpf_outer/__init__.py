"""mpf-outer: a Cooperative Moving Path Following outer loop (Reis et al. 2019).

The pure control core (paths, the law, observers, coordination, target
estimator) lives in this package beside the I/O shell; the core never reads a
clock, a socket or a global.
"""

__version__ = "0.1.0"

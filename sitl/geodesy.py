"""Fast NED -> geodetic for telemetry, exact to well under a millimetre.

pymap3d's scalar conversions cost about a millisecond each, far too much for
telemetry at tens of hertz per vehicle. :class:`LocalGeodetic` asks pymap3d
for the geodetic position and the local Jacobian d(lat, lon, alt)/d(n, e, d)
at an anchor point, uses that linearisation nearby, and re-anchors (three
more pymap3d calls) once the point is more than ``reanchor_m`` from the
anchor. The error of the linearisation grows as distance^2 / (2 R_earth):
below 0.2 mm within the default 50 m.
"""

from __future__ import annotations

import math

import pymap3d


class LocalGeodetic:
    def __init__(self, origin: tuple, reanchor_m: float = 50.0):
        self.origin = tuple(float(x) for x in origin)
        self.reanchor_m = float(reanchor_m)
        self._anchor = None
        self.reanchors = 0

    def _set_anchor(self, n: float, e: float, d: float) -> None:
        h = 1.0
        o = self.origin
        p0 = pymap3d.ned2geodetic(n, e, d, *o)
        pn = pymap3d.ned2geodetic(n + h, e, d, *o)
        pe = pymap3d.ned2geodetic(n, e + h, d, *o)
        jac = [[(pn[i] - p0[i]) / h, (pe[i] - p0[i]) / h] for i in range(3)]
        self._anchor = (n, e, d, tuple(float(x) for x in p0), jac)
        self.reanchors += 1

    def geodetic(self, north_m: float, east_m: float, down_m: float = 0.0) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m) of a NED point relative to ``origin``."""
        a = self._anchor
        if a is None or math.hypot(north_m - a[0], east_m - a[1]) > self.reanchor_m or down_m != a[2]:
            self._set_anchor(north_m, east_m, down_m)
            a = self._anchor
        dn, de = north_m - a[0], east_m - a[1]
        p0, J = a[3], a[4]
        return (p0[0] + J[0][0] * dn + J[0][1] * de,
                p0[1] + J[1][0] * dn + J[1][1] * de,
                p0[2] + J[2][0] * dn + J[2][1] * de)

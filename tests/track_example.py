"""The synthetic track that ships with the built-in ``track-example`` scenario
(``mpf_outer/scenarios/track-example.csv``), and how it was made: ``python3 tests/track_example.py``
rewrites it; tests/test_targets.py checks the shipped file is this output.

A small survey boat off Leixoes (the fleet origin of the paper scenarios), 20 minutes at 1 Hz: a
2 m/s lawnmower (two 480 m legs, 80 m crossings, right-angle turns at 6 deg/s peak with 3 deg/s^2
of yaw acceleration), one leg slowed to 1.2 m/s, a ferry-like 30 degree course change at 2 deg/s,
a 120 degree turn, and a stop at the end (speed changes at 0.2 m/s^2). It holds its course over
the ground against a 0.15 m/s tidal stream setting north-east, so its heading crabs a few degrees
off the course (more when slow, down to 1 m/s). Noise-free; rounded as a GNSS receiver prints it (1e-7 deg,
0.01 m/s, 0.1 deg). Made with :class:`sitl.target.StraightTarget`, the model it is replayed against.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pymap3d

from sitl.target import target_from_config

ORIGIN = (41.1850, -8.7050, 0.0)         # paper-dob3's [origin]
STREAM_NED_MS = 0.15 * np.array([math.cos(math.radians(45.0)), math.sin(math.radians(45.0))])
PATH = Path(__file__).resolve().parent.parent / "mpf_outer" / "scenarios" / "track-example.csv"
BOAT = {
    "type": "straight", "start_m": [-170.0, -160.0], "heading_deg": 0.0, "speed_ms": 2.0,
    "accel_ms2": 0.2, "yaw_accel_dps2": 3.0, "turn_rate_dps": 6.0,
    "turns": [{"start_s": 240, "turn_deg": 90}, {"start_s": 297, "turn_deg": 90},
              {"start_s": 554, "turn_deg": -90}, {"start_s": 611, "turn_deg": -90},
              {"start_s": 800, "turn_deg": -30, "rate_dps": 2.0}, {"start_s": 950, "turn_deg": 120}],
    "speeds": [{"start_s": 400, "speed_ms": 1.2}, {"start_s": 700, "speed_ms": 2.0},
               {"start_s": 1150, "speed_ms": 0.0}],
}
DURATION_S = 1200


def rows() -> list[str]:
    """The CSV's lines: a header comment, the column names, one sample a second."""
    boat = target_from_config(BOAT)
    s = boat.initial()
    out = ["# synthetic: a small survey boat off Leixoes, 20 min at 1 Hz (tests/track_example.py)",
           "t_s,lat_deg,lon_deg,sog_ms,cog_deg,heading_deg"]
    for k in range(DURATION_S + 1):
        course = s.yaw_rad                               # the model moves along its yaw: the course here
        sog = boat.speed_at(s.t)
        # holding the course at sog against the stream: the bow points upstream of the course by asin(c_perp / v)
        c_perp = -STREAM_NED_MS[0] * math.sin(course) + STREAM_NED_MS[1] * math.cos(course)
        heading = course - math.asin(c_perp / max(sog, 1.0))   # (held below 1 m/s)
        lat, lon, _ = pymap3d.ned2geodetic(float(s.pos_ned_m[0]), float(s.pos_ned_m[1]), 0.0, *ORIGIN)
        out.append(f"{k},{lat:.7f},{lon:.7f},{sog:.2f},{math.degrees(course) % 360.0:.1f},"
                   f"{math.degrees(heading) % 360.0:.1f}")
        s = boat.step(s, 1.0)
    return out


if __name__ == "__main__":
    PATH.write_text("\n".join(rows()) + "\n")
    print(f"wrote {PATH}")

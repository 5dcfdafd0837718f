"""A navigation solution reported late, and a node told its age (``[node] nav_delay_s``).

A navigation filter reports the vehicle as it was ``delay_s`` before the message's stamp
(``sitl.navigation``). A node that knows this age dead-reckons the pose over it, on a node
(``OwnNavigation``) and in the in-process simulation alike; one that does not steers on a pose that
much behind the boat.
"""

from __future__ import annotations

import math

import numpy as np
import pymap3d
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from fleet.metrics import compute_metrics
from fleet.scenario import load_scenario
from fleet.sim import simulate
from mpf_outer.errors import ConfigError
from mpf_outer.node import NodeConfig
from mpf_outer.ownnav import OwnNavigation

from .nodeloop import ORIGIN


def _one(msg):
    mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
    return mav.decode(bytearray(msg.pack(mav)))


def _gpi(t_ms, north, east, vn, ve):
    lat, lon, alt = pymap3d.ned2geodetic(north, east, 0.0, *ORIGIN)
    return _one(M.MAVLink_global_position_int_message(t_ms, round(lat * 1e7), round(lon * 1e7),
                                                      int(alt * 1000), 0, int(vn * 100), int(ve * 100), 0, 65535))


def _pose_after(nav_delay_s: float):
    """A vehicle at (10, 5) m going 1.5 m/s north-east-ish, its pose heard at 5.4 s, predicted to 5.4 s."""
    nav = OwnNavigation(ORIGIN, latency_compensation=False, nav_delay_s=nav_delay_s)
    nav.handle("ATTITUDE", _one(M.MAVLink_attitude_message(0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0)), 5.0)
    for k in range(5):                       # least delay over five stamps: the last is mapped to 5.4 s
        nav.handle("GLOBAL_POSITION_INT", _gpi(1000 + 100 * k, 10.0, 5.0, 1.2, 0.9), 5.0 + 0.1 * k)
    return nav.pose, nav.predict(5.4)


def test_a_known_navigation_age_moves_the_pose_back_by_it_and_the_prediction_carries_it_forward():
    p0, (t0, pos0, yaw0) = _pose_after(0.0)
    p3, (t3, pos3, yaw3) = _pose_after(0.3)
    assert p3.t_s == pytest.approx(p0.t_s - 0.3)
    assert t0 == t3 == pytest.approx(5.4)                 # both carried to the same instant...
    assert np.allclose(np.subtract(pos3, pos0), [1.2 * 0.3, 0.9 * 0.3], atol=0.015)   # ...0.3 s further along
    assert yaw0 == yaw3 == pytest.approx(0.5)             # no yaw rate measured or sent


@pytest.mark.parametrize("delay, message", [(-0.1, ">= 0"), (1.0, "less than telemetry_timeout_s"),
                                            (float("nan"), ">= 0")])
def test_a_navigation_age_that_cannot_be_is_refused_naming_the_field(delay, message):
    with pytest.raises(ConfigError, match=rf"node\.nav_delay_s: .*{message}"):
        NodeConfig(vehicle_sysid=1, target_sysid=100, origin=ORIGIN, nav_delay_s=delay)


def _worst_p95(res) -> float:
    return max(v["mpf_error_p95_m"] for v in compute_metrics(res)["vehicles"].values())


def test_the_simulated_node_that_knows_its_navigation_age_steers_as_if_there_were_none(tmp_path):
    def run(delay_s, nav_delay_s):
        f = tmp_path / f"late-{delay_s}-{nav_delay_s}.toml"
        f.write_text('extends = "paper-dob3"\nname = "late"\n'
                     f"[navigation]\ndelay_s = {delay_s}\nrate_hz = 10.0\n"
                     f"[node]\nnav_delay_s = {nav_delay_s}\n")
        return _worst_p95(simulate(load_scenario(str(f)).with_overrides(duration_s=300.0)))

    exact = _worst_p95(simulate(load_scenario("paper-dob3").with_overrides(duration_s=300.0)))
    late, told = run(0.6, 0.0), run(0.6, 0.6)
    assert late > 2.0 * exact                 # 0.6 s behind at 1.4 m/s: the error grows by a multiple
    assert told < exact + 0.1 * (late - exact)       # (measured: 0.34 m against 0.33 exact and 1.9 late)
    assert math.isfinite(told)


def test_a_node_told_of_a_delay_its_navigation_does_not_have_is_warned_of_and_simulated_as_a_node_would_be(
        tmp_path):
    """Without ``[navigation]`` the vehicles' poses are the truth, of no age: a node told
    ``nav_delay_s`` over MAVLink dead-reckons them ahead of the boat, and the simulation does the
    same (as it did not before: it gave the truth whatever the node was told). The mismatch is
    said before the run, per vehicle; the sea scenarios, told what their navigation has, say nothing."""
    f = tmp_path / "told-wrong.toml"
    f.write_text('extends = "paper-dob3"\nname = "told-wrong"\n[node]\nnav_delay_s = 0.6\n')
    sc = load_scenario(str(f)).with_overrides(duration_s=300.0)
    said = sc.nav_delay_mismatches()
    assert said == ["vehicles 1, 2, 3' navigation reports its solution 0 s old, but the nodes are told "
                    "[node] nav_delay_s = 0.6 s: they dead-reckon 0.6 s too far ahead (give [navigation] "
                    "delay_s and [node] nav_delay_s the same age)"]
    exact = _worst_p95(simulate(load_scenario("paper-dob3").with_overrides(duration_s=300.0)))
    ahead = _worst_p95(simulate(sc))
    assert ahead > 2.0 * exact                # 0.6 s ahead at 1.4 m/s, as 0.6 s behind is
    for name in ("paper-dob3-sea", "paper-dob3-sea-rtk", "paper-exp2-sea", "paper-dob3"):
        assert load_scenario(name).nav_delay_mismatches() == [], name

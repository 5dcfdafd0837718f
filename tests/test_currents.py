"""The rotating current (sitl.environment.RotatingCurrent): a tidal stream's constant strength and
turning direction, built from its fleet-file table."""

from __future__ import annotations


import numpy as np
import pytest

from mpf_outer.errors import ConfigError
from sitl.environment import current_from_config


def test_rotating_current_keeps_its_strength_and_turns_once_per_period_clockwise():
    c = current_from_config({"type": "rotating", "speed_ms": 0.5, "direction_deg": 90.0, "period_s": 400.0})
    p = np.zeros(2)
    np.testing.assert_allclose(c.velocity_ned(0.0, p), [0.0, 0.5], atol=1e-12)      # towards the east
    np.testing.assert_allclose(c.velocity_ned(100.0, p), [-0.5, 0.0], atol=1e-12)   # a quarter later: south
    np.testing.assert_allclose(c.velocity_ned(400.0, p), [0.0, 0.5], atol=1e-12)    # a full turn
    for t in np.linspace(0.0, 1000.0, 37):
        assert np.linalg.norm(c.velocity_ned(t, p)) == pytest.approx(0.5)
    ccw = current_from_config({"type": "rotating", "speed_ms": 0.5, "direction_deg": 90.0, "period_s": -400.0})
    np.testing.assert_allclose(ccw.velocity_ned(100.0, p), [0.5, 0.0], atol=1e-12)  # anticlockwise: north
    assert c.velocity_ned(3.0, np.zeros(3)).shape == (3,)


@pytest.mark.parametrize("spec, key", [
    ({"type": "rotating", "speed_ms": 0.5, "period_s": 0.0}, "period_s"),
    ({"type": "rotating", "speed_ms": -0.5, "period_s": 60.0}, "speed_ms"),
    ({"type": "rotating", "speed_ms": 0.5}, "period_s"),
    ({"type": "rotating", "speed_ms": 0.5, "period_s": 60.0, "amplitude_ms": 1.0}, "amplitude_ms"),
])
def test_a_bad_rotating_current_names_its_key(spec, key):
    with pytest.raises(ConfigError, match=key):
        current_from_config(spec)

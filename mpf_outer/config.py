"""Frozen, validated configuration of one vehicle's controller.

Defaults are the paper's experimental values (section 4.1-4.2) where the paper
gives them; the rest are ours and marked ``(ours)`` with the reason.

====================  ====================  ====================================================
field                 default               source
====================  ====================  ====================================================
epsilon_m             (1, 0)                paper 4.1
kp                    (0.2, 0.2)            paper 4.1, K_p = diag(0.2, 0.2)
vd_ms                 1.0                   paper 4.1
k_e                   2.0                   paper 4.1
eta_sat_m             0.5                   ours: k_e * eta_sat = v_d, so (21) can at most stop
                                            the virtual point, never run it backwards
k_c                   0.1                   paper 4.1
rho_ms                0.0                   paper 4.2.1 (0.2 in 4.2.2-4.2.3)
eps_w_m               0.5                   paper 4.2.2
observer              False                 paper 4.2.3 turns it on
k1, k2                (2, 2), (1, 1)        the authors' code (the paper gives none)
k_w1, k_w2            2.0, 1.0              the authors' code
neighbour_timeout     5.0 s                 ours: five missed 1 Hz messages
limits                LAUV: 0..1.7 m/s,     paper 4.1 (v_C = 1.7 m/s, w_C = 1 rad/s are
                      +-1 rad/s             "approximately the upper saturation limits")
turn_exit_ms          0.1                   ours: hysteresis of the turning manoeuvre (enter at
                                            v_f < 0, leave at v_f > 0.1 m/s)
turn_flip_m           1.0                   ours: the turn direction reverses only when the point
                                            is more than 1 m on the other side (no left-right chatter)
rotation_correction   "vehicle"             paper (23) on the vehicle's own path; "formation" (ours):
                                            (22) solved over the formation's paths, one value for all;
                                            "feasible" (ours): the formation's, then gamma_dot held to
                                            what the vehicle can follow (coordination docstring)
====================  ====================  ====================================================
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, fields

from .errors import ConfigError


def _number(name: str, value) -> float:
    """A float, NaN refused (inf allowed: "no limit")."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: expected a number, got {value!r}") from None
    if isinstance(value, bool) or math.isnan(v):
        raise ConfigError(f"{name}: expected a number, got {value!r}")
    return v


def _finite(name: str, value, *, positive: bool = False, nonneg: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ConfigError(f"{name}: must be finite, got {value!r}")
    if positive and v <= 0.0:
        raise ConfigError(f"{name}: must be > 0, got {v}")
    if nonneg and v < 0.0:
        raise ConfigError(f"{name}: must be >= 0, got {v}")
    return v


def _vector(name: str, value, dim: int, *, positive: bool = False) -> tuple[float, ...]:
    if isinstance(value, (int, float)):
        value = (value,) * dim
    try:
        items = tuple(value)
    except TypeError:
        raise ConfigError(f"{name}: expected {dim} numbers, got {value!r}") from None
    if len(items) != dim:
        raise ConfigError(f"{name}: expected {dim} numbers for dim={dim}, got {len(items)}")
    return tuple(_finite(f"{name}[{k}]", x, positive=positive) for k, x in enumerate(items))


@dataclass(frozen=True)
class Limits:
    """Actuator limits the setpoints never leave, and the turning manoeuvre of Remark 4.1."""

    speed_min_ms: float = 0.0
    speed_max_ms: float = 1.7
    rate_max_rads: float = 1.0
    turn_speed_ms: float = 1.7  # v_C
    turn_rate_rads: float = 1.0  # w_C
    turn_exit_ms: float = 0.1  # leave the manoeuvre once the law asks for more than this
    turn_flip_m: float = 1.0  # reverse a turn only once the point is this far on the other side
    # Hysteresis on entering it (ours): a law asking a little less than zero (the point a little
    # behind) gets speed_min_ms and waits; only below -turn_enter_ms does the vehicle turn round.
    # Entering at 0 and leaving at +turn_exit_ms let a vehicle held back by its neighbours cycle
    # law (~0 m/s) -> turn (v_C) -> law (~0) every second or two: a 0 <-> v_C bang-bang.
    turn_enter_ms: float = 0.1
    # Bounded rate of change of the commands (ours; inf: none): what the inner loop is asked to
    # follow, so that no switch (manoeuvre in or out, a limit reached) is a step. 0.5 m/s^2 takes
    # 3.4 s from rest to 1.7 m/s, a small craft's acceleration; 2 rad/s^2 reaches the LAUV's
    # 1 rad/s in 0.5 s, quicker than its inner loop (tau 0.3-0.5 s) would anyway.
    speed_slew_ms2: float = 0.5
    rate_slew_rads2: float = 2.0

    def __post_init__(self):
        for f in fields(self):
            if f.name in ("speed_slew_ms2", "rate_slew_rads2"):
                v = _number(f"limits.{f.name}", getattr(self, f.name))
                if not v > 0.0:
                    raise ConfigError(f"limits.{f.name}: must be > 0 (inf: no limit), got {v}")
                object.__setattr__(self, f.name, v)
                continue
            object.__setattr__(self, f.name, _finite(f"limits.{f.name}", getattr(self, f.name)))
        if self.speed_max_ms <= 0.0:
            raise ConfigError(f"limits.speed_max_ms: must be > 0, got {self.speed_max_ms}")
        if not self.speed_min_ms <= self.speed_max_ms:
            raise ConfigError(
                f"limits.speed_min_ms: must be <= speed_max_ms ({self.speed_max_ms}), got {self.speed_min_ms}"
            )
        if self.rate_max_rads <= 0.0:
            raise ConfigError(f"limits.rate_max_rads: must be > 0, got {self.rate_max_rads}")
        if not 0.0 < self.turn_speed_ms <= self.speed_max_ms:
            raise ConfigError(
                f"limits.turn_speed_ms: must be in (0, speed_max_ms={self.speed_max_ms}], got {self.turn_speed_ms}"
            )
        if not 0.0 < self.turn_rate_rads <= self.rate_max_rads:
            raise ConfigError(
                f"limits.turn_rate_rads: must be in (0, rate_max_rads={self.rate_max_rads}], got {self.turn_rate_rads}"
            )
        for name in ("turn_exit_ms", "turn_flip_m", "turn_enter_ms"):
            if getattr(self, name) < 0.0:
                raise ConfigError(f"limits.{name}: must be >= 0, got {getattr(self, name)}")


ROTATION_CORRECTIONS = ("vehicle", "formation", "feasible")


@dataclass(frozen=True)
class ControllerConfig:
    """Gains and options of the CMPF law for one vehicle (see the module table)."""

    dim: int = 2
    epsilon_m: tuple = (1.0, 0.0)
    kp: tuple = (0.2, 0.2)
    vd_ms: float = 1.0
    k_e: float = 2.0
    eta_sat_m: float = 0.5
    k_c: float = 0.1
    rho_ms: float = 0.0
    eps_w_m: float = 0.5
    observer: bool = False
    k1: tuple = (2.0, 2.0)
    k2: tuple = (1.0, 1.0)
    k_w1: float = 2.0
    k_w2: float = 1.0
    neighbour_timeout_s: float = 5.0
    limits: Limits = field(default_factory=Limits)
    # The formation slows together (ours, coordination.ReferenceSpeed): v_d in (6) becomes the
    # progress of the vehicle held back most, v_d + min(0, g_e), flooded over the graph in the
    # neighbour messages; it falls at up to adaptive_down_ms2, recovers at up to
    # adaptive_up_ms2, and an entry ages out after adaptive_expire_s. Off: the paper's constant v_d.
    adaptive_speed: bool = False
    adaptive_down_ms2: float = 0.2
    adaptive_up_ms2: float = 0.05
    adaptive_expire_s: float = 5.0
    adaptive_tau_s: float = 0.5
    # The rotation correction g_w in (7): "vehicle" is the paper's (23), the least-squares solution
    # of (22) on this vehicle's own path; "formation" (ours, coordination.formation_rotation_correction)
    # solves (22) over every path of the formation at once, so that all vehicles get the same g_w
    # and the consensus (24) is not fought by it on paths that are not circles round the target;
    # "feasible" (ours) takes the formation's and then projects gamma_dot onto the rates at which the
    # virtual point moves through the water within speed_max (coordination.feasible_rate_interval).
    rotation_correction: str = "vehicle"

    def __post_init__(self):
        if self.dim not in (2, 3):
            raise ConfigError(f"controller.dim: must be 2 or 3, got {self.dim!r}")
        n = self.dim
        # A 2-vector default for epsilon/kp/k1/k2 is lifted to 3D with a zero / repeated entry.
        eps = self.epsilon_m
        if n == 3 and len(tuple(eps)) == 2:
            eps = (*tuple(eps), 0.0)
        def set_(k, v):  # the dataclass is frozen: write through object
            object.__setattr__(self, k, v)

        set_("epsilon_m", _vector("controller.epsilon_m", eps, n))
        for name in ("kp", "k1", "k2"):
            v = getattr(self, name)
            if n == 3 and not isinstance(v, (int, float)) and len(tuple(v)) == 2:
                v = (*tuple(v), tuple(v)[-1])
            set_(name, _vector(f"controller.{name}", v, n, positive=True))
        for name in ("vd_ms", "k_e", "eta_sat_m", "eps_w_m", "k_w1", "k_w2", "neighbour_timeout_s",
                     "adaptive_down_ms2", "adaptive_up_ms2", "adaptive_expire_s", "adaptive_tau_s"):
            set_(name, _finite(f"controller.{name}", getattr(self, name), positive=True))
        for name in ("k_c", "rho_ms"):
            set_(name, _finite(f"controller.{name}", getattr(self, name), nonneg=True))
        for name in ("observer", "adaptive_speed"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"controller.{name}: expected true or false, got {getattr(self, name)!r}")
        if self.rotation_correction not in ROTATION_CORRECTIONS:
            raise ConfigError(f"controller.rotation_correction: expected one of "
                              f"{', '.join(repr(m) for m in ROTATION_CORRECTIONS)}, got {self.rotation_correction!r}")
        if not isinstance(self.limits, Limits):
            raise ConfigError(f"controller.limits: expected a Limits, got {type(self.limits).__name__}")
        # Delta must be invertible for this epsilon (raises RankDeficientError).
        from .law import delta_pinv

        delta_pinv(self.epsilon_m)

    @property
    def variant(self) -> str:
        """'nominal' (10) with rho = 0, 'sliding' (10)-(11), or 'observer' (17)."""
        if self.observer:
            return "observer"
        return "sliding" if self.rho_ms > 0.0 else "nominal"


def check_keys(cls, spec, *, where: str) -> None:
    """``spec`` is a table whose every key is a field of the dataclass ``cls``; else an error naming
    the key (with a suggestion when one is close)."""
    import difflib

    if not isinstance(spec, dict):
        raise ConfigError(f"{where}: expected a table, got {type(spec).__name__}")
    names = {f.name for f in fields(cls)}
    for key in spec:
        if key not in names:
            close = difflib.get_close_matches(key, sorted(names), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else f"; known keys: {', '.join(sorted(names))}"
            raise ConfigError(f"{where}.{key}: unknown key{hint}")


def from_mapping(cls, spec, *, where: str, nested: dict | None = None):
    """Build the frozen dataclass ``cls`` from a TOML table, naming bad fields.

    Unknown keys are an error (with a suggestion when one is close); lists
    become tuples; ``nested`` maps a field name to the dataclass its sub-table
    builds (e.g. ``{"limits": Limits}``). Validation is the dataclass's own.
    """
    if spec is None:
        spec = {}
    check_keys(cls, spec, where=where)
    kwargs = {}
    for key, value in spec.items():
        if nested and key in nested:
            value = from_mapping(nested[key], value, where=f"{where}.{key}")
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        # A component names its fields under its own prefix ("link.loss: ...");
        # re-anchor that at where this table sits in the file.
        msg = str(exc)
        m = re.match(r"^[A-Za-z_]+\.(\S+?: .*)$", msg, re.S)
        if m and not msg.startswith(where):
            raise type(exc)(f"{where}.{m.group(1)}") from None
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def controller_from_mapping(spec, *, where: str = "controller") -> ControllerConfig:
    """A :class:`ControllerConfig` from a ``[controller]`` table (with ``[controller.limits]``)."""
    return from_mapping(ControllerConfig, spec, where=where, nested={"limits": Limits})

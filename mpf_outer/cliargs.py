"""Command-line argument types shared by ``mpf-outer``, ``mpf-sitl`` and ``mpf-fleet``: each turns
a bad value into an argparse error that names what was expected."""

from __future__ import annotations

import argparse
import math


def floats(text: str, n: int, what: str) -> list[float]:
    """``n`` comma-separated finite numbers."""
    try:
        vals = [float(p) for p in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"{what}: expected {n} comma-separated finite numbers, got {text!r}")
    return vals


def positive(text: str) -> float:
    """A finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def speedup(text: str) -> float | None:
    """A speed-up: a finite number > 0, or ``max`` (None: as fast as the machine allows, lockstep only)."""
    if text.strip().lower() == "max":
        return None
    try:
        return positive(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected a positive number or 'max', got {text!r}") from None


def expect_node(text: str) -> tuple[int, float]:
    """``ID@T``: a vehicle's system id and a simulation time in seconds >= 0."""
    vid, at, t = text.partition("@")
    try:
        v, s = int(vid), float(t)
    except ValueError:
        v, s = -1, -1.0
    if not at or not 1 <= v <= 255 or not (math.isfinite(s) and s >= 0.0):
        raise argparse.ArgumentTypeError(f"expected ID@T (a system id and seconds), got {text!r}")
    return v, s


def udp_port(text: str) -> int:
    """0..65535 (0: any free port)."""
    if not text.isdigit() or not 0 <= int(text) < 65536:
        raise argparse.ArgumentTypeError(f"expected a UDP port 0..65535, got {text!r}")
    return int(text)


def hostport(text: str) -> tuple:
    """``HOST:PORT`` with a port 1..65535."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


__all__ = ["floats", "positive", "speedup", "expect_node", "udp_port", "hostport"]

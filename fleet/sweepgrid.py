"""The grid of a campaign (``mpf-fleet sweep``): ``--param PATH=VALUES`` parsed, laid over a fleet
file, every cell validated by the project's own loader before anything runs.

``PATH`` is any fleet-file key as a dotted path, with ``[i]`` for an array's item:
``controller.k_c``, ``environment.current.speed_ms``, ``vehicles[1].controller.rho_ms``,
``controller.kp[0]``. Tables on the way that the file does not have are created (``estimator.gate_sigma``
in a file without ``[estimator]``); whether the key exists is the loader's to say, and it says it
naming the key (``controller.k_cc: unknown key; did you mean 'k_c'?``).

``VALUES`` is a list ``a,b,c`` or a range ``a:b:n`` (``n >= 2`` evenly spaced points from ``a`` to
``b``, both included; integers stay integers when the step is whole). Each value is a TOML scalar
(``0.1``, ``3``, ``true``, ``"ring"``); a bare word that is not TOML is a string (``ring``). A string
with a comma cannot be swept; one with a colon is quoted (``'"a:b"'``), else it reads as a range.

A value of another kind than the file's (``true`` where the file has a number, a number where it has
a string) is refused here, before the loader, which would take some of them: a TOML bool is a Python
int.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path as FsPath

from mpf_outer.errors import ConfigError
from mpf_outer.fleetfile import read_fleet_file

from .scenario import scenario_from_dict

_STEP = re.compile(r"([A-Za-z_][A-Za-z0-9_-]*)((?:\[\d+\])*)$")
_INDEX = re.compile(r"\[(\d+)\]")
RESERVED = {"seed": "the seeds are --seeds", "extends": "the file's parent is merged before the sweep"}


@dataclass(frozen=True)
class Param:
    """One swept key: its dotted path, the path's steps (keys and array indices) and its values."""

    path: str
    steps: tuple
    values: tuple

    @property
    def spec(self) -> str:
        return f"{self.path}={','.join(toml_text(v) for v in self.values)}"


def toml_text(v) -> str:
    """A scalar as TOML writes it (``true``, ``0.1``, ``"ring"``), for messages and the rows' cells."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    return repr(v)


def cell_text(v) -> str:
    """A value in rows.csv's parameter column: true/false, a number as Python prints it, a string as is."""
    return v if isinstance(v, str) else toml_text(v)


def parse_path(path: str) -> tuple:
    """``vehicles[1].controller.k_c`` -> ``("vehicles", 1, "controller", "k_c")``."""
    steps = []
    for part in path.split("."):
        m = _STEP.match(part)
        if not m:
            raise ConfigError(f"--param {path}: not a dotted path of fleet-file keys (e.g. controller.k_c, "
                              f"vehicles[0].gamma0_m); {part!r} is not a key")
        steps.append(m.group(1))
        steps += [int(i) for i in _INDEX.findall(m.group(2))]
    return tuple(steps)


def parse_scalar(text: str, where: str):
    """A TOML scalar, or a bare word as a string; never an array, a table, a date or a non-finite number."""
    text = text.strip()
    if not text:
        raise ConfigError(f"{where}: an empty value")
    try:
        v = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        if any(c in text for c in "[]{}\"'=#"):
            raise ConfigError(f"{where}: {text!r} is not a TOML scalar (a number, true/false or a string)") from None
        return text
    if isinstance(v, float) and not math.isfinite(v):
        raise ConfigError(f"{where}: {text!r}: expected a finite number")
    if not isinstance(v, (bool, int, float, str)):
        raise ConfigError(f"{where}: {text!r} is not a TOML scalar (a number, true/false or a string)")
    return v


def _range(text: str, where: str) -> tuple:
    parts = text.split(":")
    bad = f"{where}: malformed range {text!r}: expected a:b:n, n >= 2 evenly spaced numbers from a to b inclusive"
    if len(parts) != 3:
        raise ConfigError(bad)
    try:
        a, b, n = (tomllib.loads(f"v = {p.strip()}")["v"] for p in parts)
    except tomllib.TOMLDecodeError:
        raise ConfigError(bad) from None
    if any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in (a, b)) \
            or isinstance(n, bool) or not isinstance(n, int) or n < 2:
        raise ConfigError(bad)
    if isinstance(a, int) and isinstance(b, int) and (b - a) % (n - 1) == 0:
        return tuple(a + (b - a) // (n - 1) * k for k in range(n))
    return tuple(float(f"{a + (b - a) * k / (n - 1):.12g}") for k in range(n))


def parse_param(spec: str) -> Param:
    """``PATH=a,b,c`` or ``PATH=a:b:n``."""
    path, eq, text = spec.partition("=")
    path = path.strip()
    if not eq or not path:
        raise ConfigError(f"--param {spec!r}: expected PATH=VALUES (e.g. controller.k_c=0.05,0.1 or "
                          f"environment.current.speed_ms=0.25:1.0:4)")
    steps = parse_path(path)
    if path in RESERVED:
        raise ConfigError(f"--param {path}: not sweepable here ({RESERVED[path]})")
    where = f"--param {path}"
    text = text.strip()
    if ":" in text and "," not in text and not text.startswith(("'", '"')):
        values = _range(text, where)
    else:
        values = tuple(parse_scalar(t, where) for t in text.split(","))
    same = [(type(v) is bool, v) for v in values]          # 1 and 1.0 are one value, true and 1 two
    for k, v in enumerate(values):
        if same[k] in same[:k]:
            raise ConfigError(f"{where}: value {toml_text(v)} is listed twice")
    return Param(path, steps, values)


def _kind(v) -> str:
    """What a fleet-file value is, with its article: "a number", "an array of 2"."""
    if isinstance(v, bool):
        return "true/false"
    if isinstance(v, (int, float)):
        return "a number"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, list):
        return f"an array of {len(v)}"
    return "a table" if isinstance(v, dict) else f"a {type(v).__name__}"


def _joined(steps) -> str:
    out = ""
    for s in steps:
        out += f"[{s}]" if isinstance(s, int) else (f".{s}" if out else s)
    return out


def set_path(d: dict, p: Param, value) -> None:
    """``d`` at ``p``'s path set to ``value`` (tables on the way created), or a ConfigError naming ``p``."""
    where = f"--param {p.path}"
    cur = d
    for i, step in enumerate(p.steps):
        here = _joined(p.steps[:i]) or "the fleet file"
        if isinstance(step, int):
            if not isinstance(cur, list):
                raise ConfigError(f"{where}: {here} is {_kind(cur)}, not an array")
            if step >= len(cur):
                raise ConfigError(f"{where}: {here} is an array of {len(cur)}, it has no item [{step}]")
        elif not isinstance(cur, dict):
            raise ConfigError(f"{where}: {here} is {_kind(cur)}, not a table")
        if i == len(p.steps) - 1:
            break
        if isinstance(step, str) and step not in cur:
            if isinstance(p.steps[i + 1], int):
                raise ConfigError(f"{where}: the fleet file has no array {_joined(p.steps[:i + 1])}")
            cur[step] = {}
        cur = cur[step]
    if not isinstance(step, str) or step in cur:
        old = cur[step]
        if _kind(old) != _kind(value):
            raise ConfigError(f"{where}={toml_text(value)}: {p.path} is {_kind(old)} in the fleet file, "
                              f"not {_kind(value)}" + (f"; sweep its items as {p.path}[0], ..."
                                                         if isinstance(old, list) else ""))
    cur[step] = value


def fleet_sha256(d: dict) -> str:
    """The hash of a merged fleet file (``extends`` resolved), a recorded track's content with it."""
    h = hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode())
    track = (d.get("target") or {}).get("file") if isinstance(d.get("target"), dict) else None
    if isinstance(track, str) and FsPath(track).is_file():
        h.update(FsPath(track).read_bytes())
    return h.hexdigest()


_CODE_SHA256 = None


def code_sha256() -> str:
    """The hash of the code a run is made by: every source file of ``mpf_outer``, ``fleet`` and
    ``sitl`` (``.py``, and the built-in scenarios' ``.toml``), by path and content. Installed from
    a checkout, a wheel or a worker's copy alike, the same sources give the same hash; an edit
    anywhere gives another (computed once per process)."""
    global _CODE_SHA256
    if _CODE_SHA256 is None:
        import fleet
        import mpf_outer
        import sitl
        h = hashlib.sha256()
        for pkg in (mpf_outer, fleet, sitl):
            root = FsPath(pkg.__file__).parent
            for f in sorted(root.rglob("*")):
                if f.suffix in (".py", ".toml") and "__pycache__" not in f.parts and f.is_file():
                    h.update(f"{pkg.__name__}/{f.relative_to(root).as_posix()}\0".encode())
                    h.update(f.read_bytes())
        _CODE_SHA256 = h.hexdigest()
    return _CODE_SHA256


@dataclass(frozen=True)
class Run:
    """One run: its key, the cell's values (path -> value), its seed and the fleet file it runs."""

    key: str
    cell: tuple
    seed: int
    fleet: dict


@dataclass(frozen=True)
class Grid:
    """A campaign: the base fleet file (merged, the duration override applied), the swept parameters,
    the seeds; ``definition`` is what a rerun in the same directory must repeat."""

    base: str
    base_sha256: str
    fleet: dict
    params: tuple
    seeds: tuple
    duration_s: float | None
    cells: tuple          # one dict (the cell's fleet file) per cell, in grid order
    values: tuple         # the cells' values, same order
    code_sha256: str = ""  # the code the runs are made by (code_sha256())

    @property
    def definition(self) -> dict:
        return {"base": self.base, "base_sha256": self.base_sha256, "duration_s": self.duration_s,
                "params": {p.path: [toml_text(v) for v in p.values] for p in self.params},
                "seeds": list(self.seeds), "code_sha256": self.code_sha256}

    def runs(self) -> list:
        out = []
        for values, fleet in zip(self.values, self.cells):
            for s in self.seeds:
                out.append(Run(run_key(self.base_sha256, self.duration_s, values, s), values, s, fleet))
        return out


def run_key(base_sha256: str, duration_s, values: tuple, seed: int) -> str:
    """A run's identity: the base fleet file's hash, the duration, the cell's values and the seed."""
    text = json.dumps([base_sha256, duration_s, [[p, toml_text(v)] for p, v in values], seed])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _cells(params: tuple) -> list:
    cells = [()]
    for p in params:
        cells = [c + ((p.path, v),) for c in cells for v in p.values]
    return cells


def _validated(d: dict, what: str) -> None:
    try:
        scenario_from_dict(copy.deepcopy(d))
    except ConfigError as exc:
        raise ConfigError(f"{what}: {exc}") from None


def plan(base: str, param_specs, seeds, duration_s: float | None = None) -> Grid:
    """The grid of ``base`` (a fleet file or built-in name) over ``param_specs`` (``PATH=VALUES``), every
    parameter's every value and then every cell built and validated by ``fleet.scenario``'s loader:
    a bad key, value or range is a ConfigError naming the parameter before anything runs."""
    params = tuple(parse_param(s) for s in param_specs)
    paths = [p.path for p in params]
    for p in params:
        if paths.count(p.path) > 1:
            raise ConfigError(f"--param {p.path}: given twice")
        if p.path == "duration_s" and duration_s is not None:
            raise ConfigError("--param duration_s: and --duration both set the duration; give one")
    raw = read_fleet_file(base)
    sha = fleet_sha256(raw)
    try:
        sc = scenario_from_dict(copy.deepcopy(raw))
        fleet = sc.with_overrides(duration_s=duration_s).source if duration_s is not None else sc.source
    except ConfigError as exc:
        raise ConfigError(f"{base}: {exc}") from None
    for p in params:                            # each value alone first: the error names one parameter
        for v in p.values:
            d = copy.deepcopy(fleet)
            set_path(d, p, v)
            _validated(d, f"--param {p.path}={toml_text(v)}")
    cells, values = [], []
    for cell in _cells(params):
        d = copy.deepcopy(fleet)
        for p, (_, v) in zip(params, cell):
            set_path(d, p, v)
        if len(params) > 1:
            _validated(d, "the cell " + " ".join(f"{k}={toml_text(v)}" for k, v in cell))
        cells.append(d)
        values.append(cell)
    seeds = tuple(seeds)
    if not seeds or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in seeds):
        raise ConfigError(f"--seeds: one or more seeds (integers >= 0), got {list(seeds)}")
    return Grid(str(base), sha, fleet, params, seeds, duration_s, tuple(cells), tuple(values), code_sha256())


__all__ = [
    "Grid",
    "Param",
    "Run",
    "cell_text",
    "code_sha256",
    "fleet_sha256",
    "parse_param",
    "parse_path",
    "parse_scalar",
    "plan",
    "run_key",
    "set_path",
    "toml_text",
]

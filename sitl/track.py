"""A recorded track replayed as the target: CSV, GPX 1.1 or a MAVLink telemetry log.

Formats (chosen by the file's suffix, or ``format``):

- **CSV** (``.csv``): a header line naming the columns ``t_s, lat_deg, lon_deg`` and optionally
  ``sog_ms, cog_deg, heading_deg`` (speed and course over the ground, heading; degrees clockwise
  from north), one sample a line, times strictly increasing. Blank lines and lines starting with
  ``#`` are skipped; every other cell is a finite number.
- **GPX 1.1** (``.gpx``): every ``<trkpt lat lon>`` of every ``<trk>``/``<trkseg>``, in file
  order, each with its ``<time>`` (ISO 8601; UTC when it names no zone). Positions only.
- **MAVLink telemetry log** (``.tlog``: each message after its 8-byte big-endian microsecond
  timestamp): the ``GLOBAL_POSITION_INT`` of one vessel, by its ``system_id`` (needed only when
  several systems send them), stamped with its own ``time_boot_ms``; its ``vx, vy`` give SOG and
  COG and its ``hdg`` the heading (when every sample has one). Samples without a fix (lat = lon = 0)
  and repeats of a time are skipped.

A bad file is a :class:`~mpf_outer.errors.ConfigError` naming the file, the line and the column
(CSV: the row and the field; GPX: the element; tlog: the system id with no messages).

Replay (:class:`TrackTarget`): lat/lon are mapped into the fleet's NED frame at its origin, and
the target at run time ``t`` is where the track was at ``t_track = start_s + time_scale t``
(seconds from the first sample): ``time_scale = 0.25`` replays a fast boat four times slower, on
the positions as recorded, with velocities and yaw rates scaled by 0.25. The interpolation is
smooth:

- position: with both ``sog_ms`` and ``cog_deg``, the cubic Hermite spline through the recorded
  positions with the recorded velocities (C1); otherwise a cubic spline through the positions (C2);
  with ``smooth_s > 0`` a smoothing spline instead (scipy's ``make_smoothing_spline``, C2, for noisy
  fixes: it halves an oscillation of period ``smooth_s``). The velocity is its derivative.
- heading: ``heading_deg`` when recorded, else ``cog_deg``, else the course of the position
  spline's velocity at the samples; a course is held through samples slower than
  :data:`COURSE_MIN_SPEED_MS` (where it means nothing); unwrapped, then a cubic spline (smoothing
  too with ``smooth_s``). The yaw rate is its derivative.

Past the end of the track the target stops at its last point with its last heading: velocity and
yaw rate zero. The track is over the ground, so a current passed to :meth:`TrackTarget.step` is
ignored (the recording has it already).
"""

from __future__ import annotations

import csv
import math
import xml.parsers.expat
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Optional

import numpy as np

from mpf_outer.errors import ConfigError
from mpf_outer.geometry import wrap_pi

from .environment import cfg_keys, cfg_number
from .target import TargetTruth

CSV_REQUIRED = ("t_s", "lat_deg", "lon_deg")
CSV_OPTIONAL = ("sog_ms", "cog_deg", "heading_deg")
FORMATS = {".csv": "csv", ".gpx": "gpx", ".tlog": "tlog"}
COURSE_MIN_SPEED_MS = 0.2          # ours: below this a course (COG or the spline's) is noise; held
TRACK_KEYS = {"type", "file", "format", "system_id", "time_scale", "start_s", "smooth_s"}


@dataclass(frozen=True, eq=False)
class Track:
    """A recorded track: sample times (s, from the first sample), lat/lon (deg), and the optional
    speed and course over the ground (m/s, deg) and heading (deg); ``source`` names the file."""

    source: str
    t_s: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    sog_ms: Optional[np.ndarray] = None
    cog_deg: Optional[np.ndarray] = None
    heading_deg: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        if len(self.t_s) < 2:
            raise ConfigError(f"{self.source}: a track needs at least 2 samples, got {len(self.t_s)}")

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])


# --------------------------------------------------------------------------- CSV


def _csv_cell(text: str, name: str, where: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ConfigError(f"{where}: expected a number, got {text.strip()!r}") from None
    if not math.isfinite(v):
        raise ConfigError(f"{where}: expected a finite number, got {text.strip()!r}")
    bounds = {"lat_deg": (-90.0, 90.0), "lon_deg": (-180.0, 180.0), "sog_ms": (0.0, math.inf)}.get(name)
    if bounds is not None and not bounds[0] <= v <= bounds[1]:
        raise ConfigError(f"{where}: {v:g} is out of range [{bounds[0]:g}, {bounds[1]:g}]")
    return v


def _csv_header(row: list, where: str) -> list:
    names = [c.strip() for c in row]
    for k, n in enumerate(names):
        if n not in CSV_REQUIRED + CSV_OPTIONAL:
            raise ConfigError(f"{where}, column {k + 1}: unknown column {n!r} "
                              f"(known: {', '.join(CSV_REQUIRED + CSV_OPTIONAL)})")
        if names.index(n) != k:
            raise ConfigError(f"{where}, column {k + 1}: column {n!r} twice")
    missing = [n for n in CSV_REQUIRED if n not in names]
    if missing:
        raise ConfigError(f"{where}: the header has no column {missing[0]!r} (required: {', '.join(CSV_REQUIRED)})")
    return names


def load_csv(path) -> Track:
    """A track from a CSV file (see the module's docstring)."""
    path = Path(path)
    names, cols = None, None
    with _open(path, newline="") as fh:
        reader = csv.reader(fh)
        for row in reader:
            where = f"{path}: line {reader.line_num}"
            if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
                continue
            if names is None:
                names = _csv_header(row, where)
                cols = {n: [] for n in names}
                continue
            if len(row) != len(names):
                raise ConfigError(f"{where}: {len(row)} fields, the header has {len(names)}")
            for k, (n, text) in enumerate(zip(names, row)):
                cols[n].append(_csv_cell(text, n, f"{where}, column {k + 1} ({n})"))
            t = cols["t_s"]
            if len(t) > 1 and not t[-1] > t[-2]:
                raise ConfigError(f"{where}, column {names.index('t_s') + 1} (t_s): time {t[-1]:g} is not after "
                                  f"the previous sample's {t[-2]:g}")
    if names is None:
        raise ConfigError(f"{path}: no header line (columns {', '.join(CSV_REQUIRED)} and optionally "
                          f"{', '.join(CSV_OPTIONAL)})")
    arr = {n: np.array(v, dtype=float) for n, v in cols.items()}
    return Track(str(path), arr["t_s"] - arr["t_s"][0] if len(arr["t_s"]) else arr["t_s"], arr["lat_deg"],
                 arr["lon_deg"], arr.get("sog_ms"), arr.get("cog_deg"), arr.get("heading_deg"))


def _open(path: Path, mode: str = "r", **kw):
    try:
        return open(path, mode, **({} if "b" in mode else {"encoding": "utf-8"}), **kw)
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the track: {e.strerror}") from None


# --------------------------------------------------------------------------- GPX


class _GpxReader:
    """An expat handler collecting every ``trkpt`` (lat, lon, time) with where it starts."""

    def __init__(self, path: Path, parser) -> None:
        self.path, self.parser = path, parser
        self.stack: list = []
        self.points: list = []           # (lat, lon, time text, where)
        self.text: Optional[list] = None

    def where(self, name: str) -> str:
        p = self.parser
        return f"{self.path}: line {p.CurrentLineNumber}, column {p.CurrentColumnNumber + 1}: <{name}>"

    def start(self, tag: str, attrs: dict) -> None:
        name = tag.rsplit(" ", 1)[-1]
        if name == "trkpt" and self.stack[-2:] == ["trk", "trkseg"]:
            w = f"{self.where(name)} (track point {len(self.points) + 1})"
            lat, lon = (self._coord(attrs, k, w) for k in ("lat", "lon"))
            self.points.append([lat, lon, None, w])
        elif name == "time" and self.stack[-3:] == ["trk", "trkseg", "trkpt"]:
            self.text = []
        self.stack.append(name)

    def _coord(self, attrs: dict, key: str, where: str) -> float:
        if key not in attrs:
            raise ConfigError(f"{where}: no {key} attribute")
        try:
            v = float(attrs[key])
        except ValueError:
            raise ConfigError(f"{where}: {key}={attrs[key]!r} is not a number") from None
        limit = 90.0 if key == "lat" else 180.0
        if not -limit <= v <= limit:
            raise ConfigError(f"{where}: {key}={v:g} is out of range [-{limit:g}, {limit:g}]")
        return v

    def chars(self, data: str) -> None:
        if self.text is not None:
            self.text.append(data)

    def end(self, tag: str) -> None:
        name = self.stack.pop()
        if name == "time" and self.text is not None:
            self.points[-1][2] = ("".join(self.text).strip(), self.where(name))
            self.text = None


def _gpx_time(text: str, where: str) -> float:
    try:
        t = datetime.fromisoformat(text)
    except ValueError:
        raise ConfigError(f"{where}: {text!r} is not an ISO 8601 time") from None
    return (t if t.tzinfo is not None else t.replace(tzinfo=timezone.utc)).timestamp()


def load_gpx(path) -> Track:
    """A track from the ``<trk>`` of a GPX 1.1 file (see the module's docstring)."""
    path = Path(path)
    parser = xml.parsers.expat.ParserCreate(namespace_separator=" ")
    r = _GpxReader(path, parser)
    parser.StartElementHandler, parser.EndElementHandler, parser.CharacterDataHandler = r.start, r.end, r.chars
    with _open(path, mode="rb") as fh:
        try:
            parser.ParseFile(fh)
        except xml.parsers.expat.ExpatError as e:
            raise ConfigError(f"{path}: line {e.lineno}, column {e.offset + 1}: not GPX (XML): "
                              f"{xml.parsers.expat.ErrorString(e.code)}") from None
    if not r.points:
        raise ConfigError(f"{path}: no <trkpt> in a <trk><trkseg> (a GPX 1.1 track)")
    times = []
    for lat, lon, tm, where in r.points:
        if tm is None:
            raise ConfigError(f"{where}: no <time>")
        times.append(_gpx_time(tm[0], tm[1]))
        if len(times) > 1 and not times[-1] > times[-2]:
            raise ConfigError(f"{tm[1]}: {tm[0]} is not after the previous track point's time")
    t = np.array(times)
    return Track(str(path), t - t[0], np.array([p[0] for p in r.points]), np.array([p[1] for p in r.points]))


# --------------------------------------------------------------------------- MAVLink tlog


def _tlog_positions(path: Path) -> dict:
    """``{system id: [(t_s, lat, lon, vn, ve, hdg_deg or None), ...]}`` of a tlog's GLOBAL_POSITION_INT."""
    from pymavlink import mavutil

    if not path.is_file():
        raise ConfigError(f"{path}: cannot read the track: no such file")
    log = mavutil.mavlogfile(str(path), robust_parsing=True)
    found: dict = {}
    try:
        while (m := log.recv_match(type="GLOBAL_POSITION_INT")) is not None:
            if m.lat == 0 and m.lon == 0:                 # no fix yet
                continue
            rows = found.setdefault(m.get_srcSystem(), [])
            t = m.time_boot_ms * 1e-3
            if rows and t <= rows[-1][0]:
                if t < rows[-1][0]:
                    raise ConfigError(f"{path}: system {m.get_srcSystem()}: GLOBAL_POSITION_INT time_boot_ms "
                                      f"went back from {rows[-1][0] * 1e3:.0f} to {m.time_boot_ms} (a reboot?)")
                continue                                 # the same sample twice
            rows.append((t, m.lat * 1e-7, m.lon * 1e-7, m.vx * 0.01, m.vy * 0.01,
                         None if m.hdg == 65535 else m.hdg * 0.01))
    finally:
        log.close()
    return found


def load_tlog(path, system_id: Optional[int] = None) -> Track:
    """A vessel's track from a MAVLink telemetry log (see the module's docstring)."""
    path = Path(path)
    found = _tlog_positions(path)
    seen = ", ".join(map(str, sorted(found))) or "none"
    if system_id is None:
        if len(found) != 1:
            raise ConfigError(f"{path}: GLOBAL_POSITION_INT from systems {seen}: give the vessel's system_id")
        system_id = next(iter(found))
    rows = found.get(system_id)
    if not rows:
        raise ConfigError(f"{path}: no GLOBAL_POSITION_INT from system id {system_id} (systems that sent them: {seen})")
    a = np.array([r[:5] for r in rows], dtype=float)
    hdg = None if any(r[5] is None for r in rows) else np.array([r[5] for r in rows])
    return Track(str(path), a[:, 0] - a[0, 0], a[:, 1], a[:, 2], np.hypot(a[:, 3], a[:, 4]),
                 np.degrees(np.arctan2(a[:, 4], a[:, 3])), hdg)


def load_track(path, fmt: Optional[str] = None, system_id: Optional[int] = None) -> Track:
    """A track from ``path`` in ``fmt`` ("csv", "gpx", "tlog"; default: by the file's suffix)."""
    path = Path(path)
    fmt = fmt or FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise ConfigError(f"{path}: unknown track format {path.suffix!r}: name a .csv, .gpx or .tlog file, "
                          "or give its format")
    if fmt == "tlog":
        return load_tlog(path, system_id)
    if system_id is not None:
        raise ConfigError(f"TrackTarget.system_id: only for a tlog track, not {fmt}")
    return load_csv(path) if fmt == "csv" else load_gpx(path)


# --------------------------------------------------------------------------- replay


def _course_held(course_rad: np.ndarray, speed_ms: np.ndarray) -> np.ndarray:
    """The course where the speed is at least :data:`COURSE_MIN_SPEED_MS`, held (back to the first
    valid one at the start) where it is slower; zeros if it never is."""
    ok = speed_ms >= COURSE_MIN_SPEED_MS
    if not ok.any():
        return np.zeros_like(course_rad)
    idx = np.where(ok, np.arange(len(ok)), 0)
    np.maximum.accumulate(idx, out=idx)
    idx[: int(np.argmax(ok))] = int(np.argmax(ok))
    return course_rad[idx]


def _spline(t: np.ndarray, y: np.ndarray, smooth_s: float, dydt: Optional[np.ndarray] = None):
    """C2 interpolating (``smooth_s = 0``), C1 Hermite (with ``dydt``) or C2 smoothing spline of ``y(t)``."""
    from scipy.interpolate import CubicHermiteSpline, CubicSpline, make_smoothing_spline

    if smooth_s > 0.0:
        if len(t) < 5:
            raise ConfigError(f"TrackTarget.smooth_s: smoothing needs at least 5 samples, the track has {len(t)}")
        lam = float(np.median(np.diff(t))) * (smooth_s / (2.0 * math.pi)) ** 4   # 1 / (dt w_c^4)
        return make_smoothing_spline(t, y, lam=lam)
    if dydt is not None:
        return CubicHermiteSpline(t, y, dydt)
    return CubicSpline(t, y)


@dataclass(frozen=True, eq=False)
class TrackTarget:
    """A recorded :class:`Track` replayed as the target (see the module's docstring): the same
    interface as :mod:`sitl.target`'s models, ``initial(t_s)`` and ``step(truth, dt)``; the state at
    a time is the track's there, so steps compose exactly."""

    track: Track
    origin: Optional[tuple] = None       # (lat_deg, lon_deg, alt_m); None: the track's first point
    time_scale: float = 1.0
    start_s: float = 0.0
    smooth_s: float = 0.0
    _fit: Any = field(init=False, repr=False)

    def __post_init__(self) -> None:
        tr = self.track
        if not (self.time_scale > 0.0 and math.isfinite(self.time_scale)):
            raise ConfigError(f"TrackTarget.time_scale: must be > 0, got {self.time_scale!r}")
        if not 0.0 <= self.start_s < tr.duration_s:
            raise ConfigError(f"TrackTarget.start_s: must be in [0, {tr.duration_s:g}) s (the track's length), "
                              f"got {self.start_s!r}")
        if self.origin is None:
            object.__setattr__(self, "origin", (float(tr.lat_deg[0]), float(tr.lon_deg[0]), 0.0))
        object.__setattr__(self, "_fit", self._fitted())

    def _fitted(self) -> tuple:
        import pymap3d

        tr = self.track
        n, e, _ = pymap3d.geodetic2ned(tr.lat_deg, tr.lon_deg, 0.0, *self.origin)
        ne = np.column_stack((n, e))
        vel = None
        if tr.sog_ms is not None and tr.cog_deg is not None:
            cog = np.radians(tr.cog_deg)
            vel = np.column_stack((tr.sog_ms * np.cos(cog), tr.sog_ms * np.sin(cog)))
        pos = _spline(tr.t_s, ne, self.smooth_s, vel)
        if tr.heading_deg is not None:
            hdg = np.radians(tr.heading_deg)
        elif tr.cog_deg is not None and tr.sog_ms is not None:
            hdg = _course_held(np.radians(tr.cog_deg), tr.sog_ms)
        else:
            v = pos(tr.t_s, 1)
            hdg = _course_held(np.arctan2(v[:, 1], v[:, 0]), np.hypot(v[:, 0], v[:, 1]))
        yaw = _spline(tr.t_s, np.unwrap(hdg), self.smooth_s)
        return pos, pos.derivative(), yaw, yaw.derivative()

    def truth_at(self, t_s: float) -> TargetTruth:
        """The target at run time ``t_s``: the track at ``start_s + time_scale t_s``, stopped at
        its ends."""
        pos, vel, yaw, rate = self._fit
        u = self.start_s + self.time_scale * float(t_s)
        end = self.track.duration_s
        moving = 0.0 <= u <= end
        u = min(max(u, 0.0), end)
        p = pos(u)
        v = vel(u) * self.time_scale if moving and u < end else np.zeros(2)
        w = float(rate(u)) * self.time_scale if moving and u < end else 0.0
        buf = np.array((p[0], p[1], v[0], v[1]), dtype=float)
        buf.setflags(write=False)
        return TargetTruth(float(t_s), buf[:2], wrap_pi(float(yaw(u))), buf[2:], w)

    def initial(self, t_s: float = 0.0) -> TargetTruth:
        return self.truth_at(t_s)

    def step(self, s: TargetTruth, dt: float, current_ned_ms=None) -> TargetTruth:
        """The track ``dt`` later (``dt <= 0``: ``s``); ``current_ned_ms`` is ignored (the track is over
        the ground)."""
        dt = float(dt)
        return self.truth_at(s.t + dt) if dt > 0.0 else s


def track_from_config(spec, *, where: str = "target", origin=None, base_dir=None) -> TrackTarget:
    """``[target] type = "track"``: ``file`` (relative to ``base_dir``, else the working directory),
    ``format``, ``system_id`` (tlog), ``time_scale``, ``start_s``, ``smooth_s``."""
    cfg_keys(spec, TRACK_KEYS, where)
    f = spec.get("file")
    if not isinstance(f, str) or not f:
        raise ConfigError(f"{where}.file: required, the track's path (a .csv, .gpx or .tlog file)")
    path = Path(f).expanduser()
    if not path.is_absolute() and base_dir is not None:
        path = Path(base_dir) / path
    fmt = spec.get("format")
    if fmt is not None and fmt not in FORMATS.values():
        raise ConfigError(f"{where}.format: 'csv', 'gpx' or 'tlog', got {fmt!r}")
    sysid = spec.get("system_id")
    if sysid is not None and (isinstance(sysid, bool) or not isinstance(sysid, int) or not 1 <= sysid <= 255):
        raise ConfigError(f"{where}.system_id: a MAVLink system id 1..255, got {sysid!r}")
    if not path.is_file():
        raise ConfigError(f"{where}.file: no such file {str(path)!r}")
    try:
        return TrackTarget(load_track(path, fmt, sysid), origin=origin,
                           time_scale=cfg_number(spec, "time_scale", where, 1.0, positive=True),
                           start_s=cfg_number(spec, "start_s", where, 0.0, nonneg=True),
                           smooth_s=cfg_number(spec, "smooth_s", where, 0.0, nonneg=True))
    except ConfigError as e:
        raise ConfigError(str(e).replace("TrackTarget.", f"{where}.", 1)) from None

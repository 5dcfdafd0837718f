"""A campaign's summary and plots, from its rows.csv (``fleet.sweep``).

Every statistic is over the rows that share a parameter's value: the seeds and the other
parameters' values pooled. A plot per swept parameter, ``sweep-<parameter>.png``, a panel per
metric (a per-vehicle metric one line per vehicle), the median and the 5-95 % band against the
parameter's values; a string or true/false parameter's values are categories. ``wall_s`` (the
machine's, not the run's) is neither plotted nor summarised.
"""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path

import numpy as np

from mpf_outer.errors import MpfError

from .sweepgrid import Grid, cell_text

NOT_PLOTTED = {"wall_s"}
HEADLINE = (("mpf_error_rms_m", "err rms [m]"), ("mpf_error_p95_m", "err p95 [m]"),
            ("gamma_disagreement_p95_m", "gamma p95 [m]"), ("yaw_rate_total_variation_rads", "yaw TV [1/s2]"),
            ("saturated_fraction", "sat [%]"))
_VEHICLE = re.compile(r"vehicles\.([^.]+)\.(.+)$")


def read_rows(path) -> list:
    """rows.csv as a list of dicts of strings (none when it does not exist)."""
    p = Path(path)
    if not p.is_file():
        return []
    with open(p, newline="") as fh:
        return list(csv.DictReader(fh))


def _num(text) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def metric_groups(columns) -> dict:
    """``{metric: [(label, column), ...]}``: a per-vehicle metric's columns together, labelled by vehicle."""
    groups: dict = {}
    for c in columns:
        if c in NOT_PLOTTED:
            continue
        m = _VEHICLE.match(c)
        groups.setdefault(m.group(2) if m else c, []).append((f"vehicle {m.group(1)}" if m else None, c))
    return groups


def _band(values) -> tuple:
    """(p5, median, p95) of the finite values, NaNs when there are none."""
    x = np.array([v for v in values if math.isfinite(v)])
    if not x.size:
        return (math.nan,) * 3
    p5, med, p95 = np.percentile(x, [5, 50, 95])
    return float(p5), float(med), float(p95)


def _fleet_mean(row: dict, metric: str) -> float:
    """The mean over the vehicles of a per-vehicle metric, or the fleet-level metric itself."""
    cols = [c for c in row if (m := _VEHICLE.match(c)) and m.group(2) == metric]
    vals = [_num(row[c]) for c in cols] if cols else [_num(row.get(metric))]
    vals = [v for v in vals if math.isfinite(v)]
    return float(np.mean(vals)) if vals else math.nan


def summary_lines(grid: Grid, rows: list, report) -> list:
    """What the sweep did, and per swept parameter's value the median over its rows of the headline
    metrics (a per-vehicle metric as the fleet's mean)."""
    lines = [(f"sweep: {report.done} run(s) now, {report.skipped} skipped (done before), {len(report.failed)} "
              f"failed, in {report.wall_s:.0f} s; {len(rows)} of {report.total} runs in {report.out}/rows.csv")]
    for key, err in report.failed[:5]:
        lines.append(f"  failed {key}: {err}")
    if len(report.failed) > 5:
        lines.append(f"  ... and {len(report.failed) - 5} more (failed.jsonl)")
    if not rows:
        return lines
    heads = [(m, h) for m, h in HEADLINE if any(c == m or c.endswith(f".{m}") for c in rows[0])]
    for p in grid.params:
        width = max(len(p.path), *(len(cell_text(v)) for v in p.values))
        lines += ["", f"{p.path:>{width}s} {'runs':>5s} " + " ".join(f"{h:>13s}" for _, h in heads)]
        for v in p.values:
            sel = [r for r in rows if r.get(p.path) == cell_text(v)]
            meds = [_band([_fleet_mean(r, m) for r in sel])[1] for m, _ in heads]
            meds = [100 * x if m == "saturated_fraction" else x for (m, _), x in zip(heads, meds)]
            lines.append(f"{cell_text(v):>{width}s} {len(sel):5d} "
                         + " ".join(f"{x:13.4g}" for x in meds))
    if grid.params:
        lines.append("(medians over the seeds and the other parameters; per-vehicle metrics as the fleet's mean)")
    return lines


def _axis(p) -> tuple:
    """The x positions of a parameter's values, and tick labels for categories (None for numbers)."""
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p.values):
        return [float(v) for v in p.values], None
    return list(range(len(p.values))), [cell_text(v) for v in p.values]


def _panel(ax, p, rows: list, series: list, metric: str) -> None:
    xs, labels = _axis(p)
    texts = [cell_text(v) for v in p.values]
    for label, col in series:
        bands = [_band([_num(r[col]) for r in rows if r.get(p.path) == t]) for t in texts]
        lo, med, hi = (np.array(b) for b in zip(*bands))
        line, = ax.plot(xs, med, marker="o", ms=3, lw=1.2, label=label)
        ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
    ax.set_title(metric, fontsize=9)
    ax.set_xlabel(p.path, fontsize=8)
    ax.tick_params(labelsize=7)
    if labels is not None:
        ax.set_xticks(xs, labels)
    if len(series) > 1:
        ax.legend(fontsize=6)
    ax.grid(alpha=0.3)


def plot_sweep(grid: Grid, rows: list, out) -> list:
    """``sweep-<parameter>.png`` in ``out`` for each swept parameter; MpfError without matplotlib."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise MpfError("matplotlib is not installed (the 'plot' extra: python3 -m pip install -e \".[plot]\")") \
            from None
    if not rows or not grid.params:
        return []
    groups = metric_groups([c for c in rows[0] if c not in {"run", "seed", *(p.path for p in grid.params)}])
    ncol = min(4, len(groups))
    nrow = math.ceil(len(groups) / ncol)
    pngs = []
    for p in grid.params:
        height = 2.8 * nrow + 0.5
        fig, axes = plt.subplots(nrow, ncol, figsize=(3.6 * ncol, height), squeeze=False,   # no tight_layout:
                                 gridspec_kw={"left": 0.06, "right": 0.98, "bottom": 0.5 / height,  # a third
                                              "top": 1.0 - 0.75 / height, "wspace": 0.3, "hspace": 0.55})  # of the time
        for ax, (metric, series) in zip(axes.flat, groups.items()):
            _panel(ax, p, rows, series, metric)
        for ax in list(axes.flat)[len(groups):]:
            ax.set_visible(False)
        fig.suptitle(f"{grid.fleet.get('name', grid.base)}: against {p.path} (median, 5-95 % band over {len(grid.seeds)} seeds"
                     + (" and the other parameters)" if len(grid.params) > 1 else ")"), fontsize=10)
        path = Path(out) / f"sweep-{re.sub(r'[^A-Za-z0-9_.-]+', '_', p.path)}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        pngs.append(path)
    return pngs


__all__ = ["metric_groups", "plot_sweep", "read_rows", "summary_lines"]

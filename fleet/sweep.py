"""Campaigns: a grid of fleet-file parameters times seeds, each run the in-process simulation
``mpf-fleet sim`` runs, with its metrics, one row per run.

    mpf-fleet sweep FLEET.toml --param controller.k_c=0.05,0.1,0.2 \\
        --param environment.current.speed_ms=0.25:1.0:4 --seeds 20 --out DIR
        [--duration S] [--workers N | --scheduler tcp://HOST:8786 [--retries N]] [--no-plots] [--no-progress]

The grid (``fleet.sweepgrid``: any key as a dotted path, lists and ranges) is the cartesian product
of every ``--param``; each cell runs seeds 1..N (``mpf-fleet sim --seed``'s seed, the scenario's
``SeedSequence``), so a run's metrics depend on the fleet file, the cell's values and the seed only,
wherever it runs. Every cell is validated by the project's loader before anything runs.

``DIR`` holds:

* ``sweep.json``: the sweep's definition (the base fleet file's hash, the duration, the parameters and
  their values, the seeds, and the hash of the code that makes the runs, ``fleet.sweepgrid.code_sha256``)
  and the merged base fleet file; a rerun with another definition in the same DIR is refused, so
  results of two sweeps, or of two versions of the code, never mix;
* ``fleet.toml``: the base fleet file as run (``extends`` resolved, the duration applied);
* ``rows.csv``: one row per finished run, appended and flushed as each finishes: ``run`` (the run's
  key, a hash of the base file, the duration, the cell's values and the seed), ``seed``, one column
  per parameter, then every metric of ``fleet.metrics.compute_metrics`` flattened
  (``vehicles.2.mpf_error_p95_m``; the run's own set-up, its scenario name, duration and transient,
  follows from sweep.json and is not repeated). ``wall_s`` is the one column that is not a function of
  the run's inputs. A rerun skips the runs whose key is in it, and a run is written once however
  often an executor delivers it;
* ``failed.jsonl``: the runs of the last invocation that raised (retried by the next);
* ``sweep-<parameter>.png``: each metric against each swept parameter, median and 5-95 % band over
  the seeds and the other parameters (``fleet.sweepplot``; needs the ``plot`` extra).

Executors: a local process pool (``--workers``, default ``os.cpu_count()``), or a Dask distributed
cluster (``--scheduler``; the ``sweep`` extra), whose workers must have this package installed. A worker lost mid-run is Dask's to handle: the scheduler re-runs
its tasks (``distributed.scheduler.allowed-failures``, the cluster's setting), and ``--retries``
re-runs a task that raised.
"""

from __future__ import annotations

import copy
import csv
import io
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from mpf_outer.errors import MpfError

from .sweepgrid import Grid, Run, cell_text, toml_text

SETUP_KEYS = ("scenario", "seed", "duration_s", "transient_s")     # the run's set-up, in sweep.json
HEAD = ("run", "seed")


# -- one run (in a worker) ----------------------------------------------------------

def flatten(m: dict, prefix: str = "") -> dict:
    """Nested metrics as one level: ``{"vehicles": {"1": {"x": 1}}}`` -> ``{"vehicles.1.x": 1}``."""
    out = {}
    for k, v in m.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def run_one(fleet: dict, seed: int) -> dict:
    """The metrics of one run, flattened: ``mpf-fleet sim``'s simulation of ``fleet`` with ``seed``
    (``Scenario.with_overrides(seed=...)`` does the same: the seed set, the file loaded)."""
    from .metrics import compute_metrics
    from .scenario import scenario_from_dict
    from .sim import simulate

    d = copy.deepcopy(fleet)
    d["seed"] = seed
    m = compute_metrics(simulate(scenario_from_dict(d)))
    return flatten({k: v for k, v in m.items() if k not in SETUP_KEYS})


def _probe() -> str:
    """What a Dask worker answers before the runs: that it can import the simulation, and the hash of
    the code it would run them with."""
    from . import sim  # noqa: F401
    from .sweepgrid import code_sha256
    return code_sha256()


# -- the directory ------------------------------------------------------------------

def _metric_text(v) -> str:
    return "" if v is None else (toml_text(v) if isinstance(v, bool) else str(v))


class SweepDir:
    """DIR of a sweep: its definition checked or written, the finished runs' keys, rows appended."""

    def __init__(self, out, grid: Grid):
        self.path = Path(out)
        self.path.mkdir(parents=True, exist_ok=True)
        self._lock = open(self.path / ".sweep.lock", "w")       # noqa: SIM115 (held until close())
        try:
            import fcntl
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            raise MpfError(f"{out}: another sweep is writing this directory") from None
        except ImportError:                      # not POSIX: no lock
            pass
        self.head = [*HEAD, *(p.path for p in grid.params)]
        self.rows_path = self.path / "rows.csv"
        try:
            self._definition(grid)
            self.columns, self.done = self._read_rows()
        except BaseException:
            self._lock.close()
            raise
        self._rows = open(self.rows_path, "a", newline="")     # noqa: SIM115 (appended run by run, closed by close())
        self._failed = open(self.path / "failed.jsonl", "w")   # noqa: SIM115

    def _definition(self, grid: Grid) -> None:
        f = self.path / "sweep.json"
        new = json.loads(json.dumps(grid.definition))
        if f.is_file():
            old = json.loads(f.read_text()).get("definition", {})
            diff = [k for k in new if old.get(k) != new[k]]
            if diff:
                words = {"base": "the fleet file's name", "base_sha256": "the fleet file's content",
                         "duration_s": "--duration", "params": "the --param grid", "seeds": "--seeds",
                         "code_sha256": "the code (mpf-outer's sources: an edit, or another version)"}
                raise MpfError(f"{self.path}: holds a sweep of another definition ({', '.join(words[k] for k in diff)}"
                               f" differ{'s' if len(diff) == 1 else ''}; sweep.json has what it was): give another "
                               f"--out, or repeat that sweep's arguments to resume it")
            return
        if (self.path / "rows.csv").exists():
            raise MpfError(f"{self.path}: has a rows.csv but no sweep.json: not a sweep directory this can resume")
        record = {"definition": new, "fleet": grid.fleet, "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ",
                                                                                        time.gmtime())}
        tmp = f.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(record, indent=2, default=str))
        tmp.replace(f)
        try:
            import tomli_w
            (self.path / "fleet.toml").write_text(tomli_w.dumps(grid.fleet))
        except (ImportError, TypeError, ValueError):   # a reader's copy only: sweep.json holds the fleet
            pass

    def _read_rows(self) -> tuple:
        """(columns or None, keys of the finished runs); a last line cut short by a kill is dropped."""
        if not self.rows_path.is_file():
            return None, set()
        data = self.rows_path.read_bytes()
        if data and not data.endswith(b"\n"):
            data = data[:data.rfind(b"\n") + 1]
            with open(self.rows_path, "r+b") as fh:
                fh.truncate(len(data))
        rows = list(csv.reader(io.StringIO(data.decode())))
        if not rows:
            return None, set()
        columns = rows[0]
        if columns[:len(self.head)] != self.head:
            raise MpfError(f"{self.rows_path}: its columns {columns[:len(self.head)]} are not this sweep's "
                           f"{self.head}")
        return columns, {r[0] for r in rows[1:] if len(r) == len(columns)}

    def append(self, run: Run, metrics: dict) -> None:
        """One finished run, flushed (a run already written is not written again)."""
        if run.key in self.done:
            return
        if self.columns is None:
            self.columns = [*self.head, *metrics]
            self._write(self.columns)
        known = self.columns[len(self.head):]
        extra = [k for k in metrics if k not in known]
        if extra:
            raise MpfError(f"run {run.key}: metrics {extra} are not columns of {self.rows_path} "
                           f"(the metrics changed within one sweep)")
        self._write([run.key, run.seed, *(cell_text(v) for _, v in run.cell),
                     *(_metric_text(metrics.get(k)) for k in known)])
        self.done.add(run.key)

    def _write(self, row: list) -> None:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(row)
        self._rows.write(buf.getvalue())
        self._rows.flush()

    def failed(self, run: Run, exc: BaseException) -> None:
        rec = {"run": run.key, "seed": run.seed, "cell": {k: cell_text(v) for k, v in run.cell},
               "error": f"{type(exc).__name__}: {exc}"}
        self._failed.write(json.dumps(rec) + "\n")
        self._failed.flush()

    def close(self) -> None:
        for fh in (self._rows, self._failed, self._lock):
            fh.close()


# -- progress -----------------------------------------------------------------------

class Progress:
    """``done/total``, runs per minute and the time left, on one line redrawn on a terminal, else a
    line every 5 % of the runs."""

    def __init__(self, total: int, skipped: int, stream=None, tty: bool | None = None, clock=time.monotonic):
        self.total, self.skipped, self.n = total, skipped, 0
        self.stream = sys.stderr if stream is None else stream
        self.tty = self.stream.isatty() if tty is None else tty
        self._clock, self._t0 = clock, clock()
        self._step = max(1, math.ceil((total - skipped) / 20))
        self._width = 0

    def line(self) -> str:
        done = self.skipped + self.n
        dt = self._clock() - self._t0
        rate = 60.0 * self.n / dt if dt > 0 and self.n else 0.0
        left = self.total - done
        eta = f"{_duration(60.0 * left / rate)} left" if rate > 0 else "time left unknown"
        pct = 100.0 * done / self.total if self.total else 100.0
        return f"sweep: {done}/{self.total} runs ({pct:.0f} %), {rate:.1f} runs/min, {eta}"

    def update(self, n: int) -> None:
        self.n = n
        if self.tty:
            text = self.line()
            self.stream.write("\r" + text.ljust(self._width))
            self._width = len(text)
            self.stream.flush()
        elif n % self._step == 0 or self.skipped + n == self.total:
            print(self.line(), file=self.stream, flush=True)

    def close(self) -> None:
        if self.tty and self._width:
            self.stream.write("\n")
            self.stream.flush()


def _duration(s: float) -> str:
    s = round(s)
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


# -- executors ------------------------------------------------------------------------

def _pool_context():
    """How the pool's processes start: forked from this process when it runs no other thread (the CLI:
    the cheapest, the project already imported), else from a fork server that has imported the
    simulation (forking a process with threads, a Dask client's say, can deadlock the child). A
    run's result is the same either way: it depends on its arguments only (tested against Dask's
    spawned workers)."""
    import multiprocessing
    import threading

    if sys.platform.startswith("linux") and threading.active_count() == 1:
        return multiprocessing.get_context("fork")
    ctx = multiprocessing.get_context("forkserver" if sys.platform.startswith("linux") else "spawn")
    if ctx.get_start_method() == "forkserver":
        ctx.set_forkserver_preload(["fleet.sweep", "fleet.sim", "fleet.metrics"])
    return ctx


def _die_with_parent(parent_pid: int | None) -> None:
    """A pool process's first act: SIGTERM when its parent dies (Linux ``PR_SET_PDEATHSIG``, as
    ``mpf_outer.lifeline``'s children ask), its parent being the driver or the fork server, which
    leaves with the driver. A driver killed outright (SIGKILL, a CI timeout) left its forked workers
    running, then waiting for runs that never come, for good. ``parent_pid``: the driver's, for a
    forked process, which stops at once if the driver has gone before it asked.

    SIGTERM gets its default action back: a forked process inherits ``mpf-fleet``'s handler, which
    raises KeyboardInterrupt, and the pool's worker loop takes that for the run's error, reports it
    to nobody and waits for the next run."""
    import signal

    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    from mpf_outer.lifeline import PR_SET_PDEATHSIG
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        return
    if parent_pid is not None and os.getppid() != parent_pid:
        os.kill(os.getpid(), signal.SIGTERM)


def run_local(runs: list, workers: int, deliver, timeout_s: float | None = None) -> None:
    """Every run on a pool of ``workers`` processes (:func:`_pool_context`; in this process for one worker
    without ``timeout_s``), ``deliver(run, metrics_or_exception)`` as each finishes. Past ``timeout_s``
    the pool's processes are stopped, a hung run with them, and TimeoutError raised."""
    if workers <= 1 and timeout_s is None:
        for r in runs:
            try:
                m = run_one(r.fleet, r.seed)
            except Exception as exc:         # noqa: BLE001 (a run that raises is reported, the others go on)
                m = exc
            deliver(r, m)
        return
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    ctx = _pool_context()
    parent = os.getpid() if ctx.get_start_method() == "fork" else None
    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=ctx, initializer=_die_with_parent,
                             initargs=(parent,)) as pool:
        futures = {pool.submit(run_one, r.fleet, r.seed): r for r in runs}
        try:
            for f in as_completed(futures, timeout=timeout_s):
                exc = f.exception()
                if isinstance(exc, BrokenProcessPool):
                    raise MpfError("a process of the pool died (killed?): the runs finished are in rows.csv; "
                                   "rerun the same command to run the rest")
                deliver(futures[f], f.result() if exc is None else exc)
        except TimeoutError:
            # the pool's exit waits for the runs still going, a hung one for good: stop its processes
            # (Python 3.11 has no public call for it; 3.14's terminate_workers does the same)
            for proc in list((getattr(pool, "_processes", None) or {}).values()):
                proc.terminate()
            raise
        finally:
            for f in futures:
                f.cancel()


def run_dask(runs: list, scheduler: str, deliver, retries: int = 2, timeout_s: float | None = None,
             connect_timeout_s: float = 30.0, code_sha256: str | None = None) -> None:
    """Every run as a task of the Dask cluster at ``scheduler`` (``distributed.Client``), keyed by the
    run's key; ``deliver`` as each finishes. Lost workers' tasks are re-run by the scheduler. With
    ``code_sha256``, a worker that would run other code (``_probe``) is refused before any run."""
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise MpfError("--scheduler needs dask.distributed (the 'sweep' extra): "
                       "python3 -m pip install -e \".[sweep]\"") from None
    try:
        client = Client(scheduler, timeout=connect_timeout_s)
    except (OSError, TimeoutError, ValueError) as exc:
        raise MpfError(f"--scheduler {scheduler}: cannot connect: {exc}") from None
    try:
        workers = len(client.scheduler_info().get("workers", {}))
        print(f"sweep: Dask scheduler {scheduler}, {workers} worker(s) now", file=sys.stderr, flush=True)
        if workers:
            try:
                client.submit(_probe, pure=False).result(timeout=connect_timeout_s * 4)
                theirs = client.run(_probe)           # every worker's, not only the one that ran the task
            except Exception as exc:     # noqa: BLE001 (whatever it is, it is said, with the scheduler)
                raise MpfError(f"--scheduler {scheduler}: its workers cannot run the simulation (is mpf-outer "
                               f"installed there?): {type(exc).__name__}: {exc}") from None
            other = sorted(w for w, h in theirs.items() if h != code_sha256)
            if code_sha256 is not None and other:
                raise MpfError(f"--scheduler {scheduler}: {len(other)} of {len(theirs)} workers run other code "
                               f"than this sweep (sources' hash {str(theirs[other[0]])[:12]} at {other[0]}, "
                               f"{code_sha256[:12]} here): install this version on the workers, so that the "
                               f"rows are this code's")
        by_key = {f"mpf-run-{r.key}": r for r in runs}
        futures = client.map(run_one, [r.fleet for r in runs], [r.seed for r in runs], key=list(by_key),
                             retries=retries, pure=False)
        try:
            _deliver_as_completed(as_completed(futures, timeout=timeout_s, loop=client.loop), by_key, deliver)
        finally:
            client.cancel(futures)
    finally:
        client.close()


def _deliver_as_completed(done, by_key: dict, deliver, tries: int = 3) -> None:
    """``deliver`` each future of the ``distributed.as_completed`` ``done`` as it finishes. A result lost
    between its task's end and its fetch (its worker killed: the scheduler computes it again) is waited
    for again, up to ``tries`` times; a task's own error (or KilledWorker past allowed-failures) is
    delivered as the run's."""
    lost: dict = {}
    for f in done:
        try:
            m = f.result()
        except Exception as exc:            # noqa: BLE001 (a run's error, or its result lost in transit)
            if f.status != "error" and lost.get(f.key, 0) < tries:
                lost[f.key] = lost.get(f.key, 0) + 1
                done.add(f)
                continue
            m = exc
        deliver(by_key[f.key], m)
        f.release()


# -- the driver --------------------------------------------------------------------------

@dataclass
class SweepReport:
    total: int
    skipped: int
    done: int = 0
    failed: list = field(default_factory=list)        # (run key, error text)
    wall_s: float = 0.0
    out: Path = None


def run_sweep(grid: Grid, out, *, workers: int | None = None, scheduler: str | None = None, retries: int = 2,
              progress: bool | None = None, on_row=None, timeout_s: float | None = None) -> SweepReport:
    """Run every run of ``grid`` not yet in ``out``'s rows.csv, on a local pool of ``workers`` (default
    ``os.cpu_count()``) or on the Dask ``scheduler``; ``on_row(n)`` after the n-th row of this invocation.
    ``progress``: None for the redrawn line on a terminal and a line every 5 % otherwise, True for the
    redrawn line, False for none. ``timeout_s`` bounds a pool's or Dask's whole (TimeoutError)."""
    d = SweepDir(out, grid)
    runs = grid.runs()
    todo = [r for r in runs if r.key not in d.done]
    report = SweepReport(total=len(runs), skipped=len(runs) - len(todo), out=d.path)
    bar = Progress(len(runs), report.skipped, tty=None if progress is None else progress) \
        if progress is not False else None
    t0 = time.monotonic()

    def deliver(run: Run, result) -> None:
        if run.key in d.done:                   # delivered twice (a re-run task): written once
            return
        if isinstance(result, BaseException):
            d.failed(run, result)
            report.failed.append((run.key, f"{type(result).__name__}: {result}"))
        else:
            d.append(run, result)
            report.done += 1
        if bar is not None:
            bar.update(report.done + len(report.failed))
        if on_row is not None and not isinstance(result, BaseException):
            on_row(report.done)

    if report.skipped:
        print(f"sweep: {report.skipped} of {len(runs)} runs already in {d.rows_path}, skipped", file=sys.stderr,
              flush=True)
    try:
        if todo and scheduler:
            run_dask(todo, scheduler, deliver, retries=retries, timeout_s=timeout_s, code_sha256=grid.code_sha256)
        elif todo:
            run_local(todo, min(workers or os.cpu_count() or 1, len(todo)), deliver, timeout_s=timeout_s)
    except KeyboardInterrupt:
        print(f"\nsweep: interrupted; {len(d.done)} runs are in {d.rows_path}: the same command resumes",
              file=sys.stderr, flush=True)
        raise
    finally:
        if bar is not None:
            bar.close()
        d.close()
    report.wall_s = time.monotonic() - t0
    return report


def cmd_sweep(args) -> int:
    """``mpf-fleet sweep``: plan (every cell validated), run, summarise, plot."""
    from .sweepgrid import plan
    from .sweepplot import plot_sweep, read_rows, summary_lines

    grid = plan(args.fleet, args.param, range(1, args.seeds + 1), args.duration)
    n = len(grid.cells) * len(grid.seeds)
    print(f"sweep of {grid.base}: {len(grid.cells)} cell(s) x {len(grid.seeds)} seed(s) = {n} runs"
          + "".join(f"\n  {p.spec}" for p in grid.params), flush=True)
    report = run_sweep(grid, args.out, workers=args.workers, scheduler=args.scheduler, retries=args.retries,
                       progress=False if args.no_progress else None)
    rows = read_rows(report.out / "rows.csv")
    for line in summary_lines(grid, rows, report):
        print(line)
    if not args.no_plots:
        try:
            pngs = plot_sweep(grid, rows, report.out)
            print(f"plots: {', '.join(p.name for p in pngs)}" if pngs else "plots: none (no swept parameter)")
        except MpfError as exc:
            print(f"no plots: {exc}")
    print(f"everything is in {report.out}/ (sweep.json, fleet.toml, rows.csv, failed.jsonl, sweep-*.png)")
    bad = sum(float(r.get("setpoints_nan") or 0) + float(r.get("setpoints_out_of_limits") or 0) > 0 for r in rows)
    if bad:
        print(f"PROBLEM: {bad} run(s) with NaN or out-of-limit setpoints")
    return 1 if report.failed or bad else 0


__all__ = ["Progress", "SweepDir", "SweepReport", "cmd_sweep", "flatten", "run_dask", "run_local", "run_one",
           "run_sweep"]

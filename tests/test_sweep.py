"""Campaigns (``mpf-fleet sweep``, fleet/sweep.py): the grid's parsing and its errors, the runs as
``mpf-fleet sim`` runs them, one row each, identical on the local pool and on a Dask LocalCluster,
resumed after deletions and an interruption, complete once a Dask worker is killed mid-sweep, and
the CLI end to end.

Runs are short (a two-vehicle fleet, 6-20 s simulated) so that the file stays well under a minute
on two busy cores. Every sweep has a time bound (``run_sweep(timeout_s=...)``, a subprocess's
timeout) and every cluster is a context manager, closed however the test ends. Nothing waits on
wall-clock timing: the worker is killed when the k-th row is in, not after some seconds.
"""

import csv
import io
import itertools
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from fleet.metrics import compute_metrics
from fleet.scenario import load_scenario
from fleet.sim import simulate
from fleet.sweep import Progress, SweepDir, flatten, run_sweep
from fleet.sweepgrid import parse_param, parse_path, plan
from mpf_outer.errors import ConfigError, MpfError

ROOT = Path(__file__).resolve().parent.parent
GRID = ["controller.k_c=0.05,0.1,0.2", "environment.current.speed_ms=0.25:1.0:4"]     # 3 x 4
BOUND_S = 150.0                 # any one sweep here takes a few seconds; this only stops a hang

SMALL = textwrap.dedent("""\
    extends = "paper-dob3"
    name = "sweep-small"
    duration_s = 6.0

    [[vehicles]]
    id = 1
    start = { north_m = -90.0, east_m = -110.0, yaw_deg = 45.0 }
    path = { type = "circle", radius_m = 25.0, phase_deg = 0.0 }

    [[vehicles]]
    id = 2
    start = { north_m = -95.0, east_m = -100.0, yaw_deg = 45.0 }
    path = { type = "circle", radius_m = 25.0, phase_deg = 180.0 }
    """)


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> str:
    """A two-vehicle fleet file (paper-dob3's law), 6 s long."""
    p = tmp_path_factory.mktemp("fleet") / "small.toml"
    p.write_text(SMALL)
    return str(p)


def _rows(out) -> list:
    with open(Path(out) / "rows.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _by_key(rows) -> dict:
    keys = [r["run"] for r in rows]
    assert len(keys) == len(set(keys)), "a run written twice"
    return {r["run"]: {k: v for k, v in r.items() if k != "wall_s"} for r in rows}


@pytest.fixture
def dask_cluster():
    """A 2-worker LocalCluster (processes, one thread each) and a client of the test's own, closed however
    the test ends; one per test, so that no test sees another's killed worker."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        client.wait_for_workers(2, timeout=60)
        yield cluster, client


# -- the grid ---------------------------------------------------------------------------------

def test_lists_ranges_and_scalars():
    assert parse_param("controller.k_c=0.05,0.1,0.2").values == (0.05, 0.1, 0.2)
    assert parse_param("environment.current.speed_ms=0.25:1.0:4").values == (0.25, 0.5, 0.75, 1.0)
    r = parse_param("transient_s=0:10:6").values                  # a whole step keeps integers
    assert r == (0, 2, 4, 6, 8, 10) and all(type(v) is int for v in r)
    assert parse_param("x.y=0:1:4").values == (0.0, 0.333333333333, 0.666666666667, 1.0)
    assert parse_param("x.y=1:0:3").values == (1.0, 0.5, 0.0)
    b = parse_param("controller.observer=true,false").values
    assert b == (True, False) and all(type(v) is bool for v in b)
    assert parse_param('communication.graph=ring,"line"').values == ("ring", "line")   # bare or TOML
    assert parse_param("a=3, 1e-2 ,-4").values == (3, 0.01, -4)
    assert parse_path("vehicles[1].controller.kp[0]") == ("vehicles", 1, "controller", "kp", 0)


@pytest.mark.parametrize("spec, words", [
    ("controller.k_cc=1,2", ["--param controller.k_cc=1", "unknown key", "k_c"]),
    ("environment.current.speedms=0.5", ["--param environment.current.speedms", "speedms"]),
    ("bogus.x=1", ["--param bogus.x=1", "unknown top-level key", "bogus"]),
    ("controller.k_c=true", ["--param controller.k_c=true", "a number in the fleet file", "true/false"]),
    ("controller.k_c=fast", ["--param controller.k_c", "a number", "a string"]),
    ("controller.observer=1", ["--param controller.observer=1", "true/false"]),
    ("controller.k_c=-1,0.1", ["--param controller.k_c=-1", "controller.k_c", ">= 0"]),
    ("controller.kp=0.3", ["--param controller.kp", "an array of 2", "controller.kp[0]"]),
    ("vehicles[2].gamma0_m=1", ["--param vehicles[2].gamma0_m", "an array of 2", "no item [2]"]),
    ("controller.k_c.x=1", ["--param controller.k_c.x", "controller.k_c is a number, not a table"]),
    ("controller.k_c=0.1:0.2", ["--param controller.k_c", "malformed range '0.1:0.2'", "a:b:n"]),
    ("controller.k_c=0.1:0.2:1", ["--param controller.k_c", "malformed range", "n >= 2"]),
    ("controller.k_c=0.1:x:3", ["--param controller.k_c", "malformed range"]),
    ("controller.k_c=0.1,,0.2", ["--param controller.k_c", "an empty value"]),
    ("controller.k_c=0.1,0.10", ["--param controller.k_c", "0.1 is listed twice"]),
    ("controller.k_c=nan", ["--param controller.k_c", "finite"]),
    ("controller.k_c=[1]", ["--param controller.k_c", "not a TOML scalar"]),
    ("controller..k_c=1", ["--param controller..k_c", "not a dotted path"]),
    ("controller.k_c", ["--param 'controller.k_c'", "PATH=VALUES"]),
    ("seed=1,2", ["--param seed", "--seeds"]),
])
def test_a_bad_parameter_is_an_error_naming_it(small, spec, words):
    with pytest.raises(ConfigError) as e:
        plan(small, [spec, "controller.k_e=1.0,2.0"], range(1, 3))
    for w in words:
        assert w in str(e.value), (w, str(e.value))


def test_every_cell_is_validated_before_anything_runs(small, tmp_path, capsys):
    """Values each fine alone, wrong together: the cell is named, the CLI says so and exits 2, no DIR."""
    with pytest.raises(ConfigError, match=r"the cell duration_s=5 transient_s=5.5: transient_s"):
        plan(small, ["duration_s=5,20", "transient_s=1,5.5"], range(1, 2))
    from fleet.cli import main as fleet_main
    out = tmp_path / "never"
    rc = fleet_main(["sweep", small, "--param", "controller.k_cc=1", "--seeds", "2", "--out", str(out)])
    assert rc == 2 and "--param controller.k_cc=1: controller.k_cc: unknown key" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(ConfigError, match="--param duration_s: and --duration"):
        plan(small, ["duration_s=5,20"], range(1, 2), duration_s=30.0)


def test_progress_counts_rate_and_time_left():
    now = [0.0]
    s = io.StringIO()
    p = Progress(total=50, skipped=10, stream=s, tty=False, clock=lambda: now[0])
    for n in range(1, 41):
        now[0] = 6.0 * n                                    # 10 runs a minute
        p.update(n)
    lines = s.getvalue().splitlines()
    assert len(lines) == 20                                  # every 5 % of the 40 to run
    assert lines[4] == "sweep: 20/50 runs (40 %), 10.0 runs/min, 3 min 00 s left"
    assert lines[-1].startswith("sweep: 50/50 runs (100 %)") and lines[-1].endswith("0 s left")
    t = io.StringIO()
    p = Progress(total=3, skipped=0, stream=t, tty=True, clock=lambda: now[0])
    for n in (1, 2, 3):                                      # one line, redrawn
        now[0] += 20.0
        p.update(n)
    p.close()
    assert t.getvalue().count("\r") == 3 and t.getvalue().count("\n") == 1
    assert t.getvalue().split("\r")[-1].rstrip() == "sweep: 3/3 runs (100 %), 3.0 runs/min, 0 s left"


# -- the runs, on the pool and on Dask --------------------------------------------------------

@pytest.fixture(scope="module")
def local_3x4x5(small, tmp_path_factory):
    """The 3 x 4 grid x 5 seeds on the local pool of 2 processes: (grid, out, report)."""
    grid = plan(small, GRID, range(1, 6))
    out = tmp_path_factory.mktemp("local")
    report = run_sweep(grid, out, workers=2, progress=False, timeout_s=BOUND_S)
    return grid, out, report


def test_a_row_per_run_with_the_simulations_own_metrics(local_3x4x5, small):
    _, out, report = local_3x4x5
    rows = _rows(out)
    assert (report.total, report.done, report.skipped, report.failed) == (60, 60, 0, [])
    assert len(_by_key(rows)) == 60
    cells = {(r["controller.k_c"], r["environment.current.speed_ms"], r["seed"]) for r in rows}
    assert cells == set(itertools.product(["0.05", "0.1", "0.2"], ["0.25", "0.5", "0.75", "1.0"],
                                          ["1", "2", "3", "4", "5"]))
    # a row holds what `mpf-fleet sim` reports for that cell and seed, every metric flattened
    r = next(r for r in rows if r["controller.k_c"] == "0.2" and r["environment.current.speed_ms"] == "0.75"
             and r["seed"] == "4")
    sc = load_scenario(small).with_overrides(seed=4, patch={"controller": {"k_c": 0.2},
                                                            "environment": {"current": {"speed_ms": 0.75}}})
    m = flatten(compute_metrics(simulate(sc)))
    for k in ("scenario", "seed", "duration_s", "transient_s", "wall_s"):
        m.pop(k)
    assert set(r) == {"run", "seed", "controller.k_c", "environment.current.speed_ms", "wall_s", *m}
    assert {k: r[k] for k in m} == {k: str(v) for k, v in m.items()}
    assert "vehicles.2.mpf_error_p95_m" in m and "gamma_disagreement_p95_m" in m
    # the seeds and the parameters all matter: no two runs' metrics alike
    assert len({tuple(x[k] for k in m) for x in rows}) == 60


def test_the_local_pool_and_a_dask_cluster_give_identical_rows(local_3x4x5, dask_cluster, tmp_path):
    grid, local_out, _ = local_3x4x5
    cluster, client = dask_cluster
    assert len(client.scheduler_info()["workers"]) == 2
    report = run_sweep(grid, tmp_path / "dask", scheduler=cluster.scheduler_address, progress=False,
                       timeout_s=BOUND_S)
    assert (report.done, report.failed) == (60, [])
    assert _by_key(_rows(tmp_path / "dask")) == _by_key(_rows(local_out))


def test_a_dask_worker_killed_mid_sweep(small, dask_cluster, tmp_path):
    """SIGKILL to a worker holding a task once 4 rows are in (of those, the one holding the most results
    not yet fetched): every run still there exactly once."""
    grid = plan(small, GRID, range(1, 3), duration_s=12.0)            # 24 runs
    cluster, client = dask_cluster
    pids = client.run(os.getpid)
    assert len(pids) == 2
    killed = {}

    def on_row(n):
        if n >= 4 and not killed:
            held = client.has_what()
            busy = sorted((w for w, keys in client.processing().items() if keys), key=lambda w: -len(held.get(w, ())))
            if busy:                        # else at the next row
                killed[busy[0]] = pids[busy[0]]
                os.kill(pids[busy[0]], signal.SIGKILL)

    report = run_sweep(grid, tmp_path / "out", scheduler=cluster.scheduler_address, progress=False,
                       on_row=on_row, timeout_s=BOUND_S)
    (victim, _pid), = killed.items()
    assert (report.done, report.failed) == (24, [])
    assert sorted(_by_key(_rows(tmp_path / "out"))) == sorted(r.key for r in grid.runs())
    deadline = time.monotonic() + 60.0              # bounded; the sweep's end does not wait for the scheduler
    while victim in client.scheduler_info()["workers"] and time.monotonic() < deadline:
        time.sleep(0.1)
    assert victim not in client.scheduler_info()["workers"]         # gone: the nanny's new one has a new address


# -- resuming --------------------------------------------------------------------------------

def test_a_rerun_skips_what_is_done_and_completes_the_rest(small, tmp_path, capsys):
    grid = plan(small, ["controller.k_c=0.05,0.2", "controller.k_e=1.0,2.0"], range(1, 4))     # 12 runs
    out = tmp_path / "out"
    first = run_sweep(grid, out, workers=1, progress=False)
    assert (first.done, first.skipped) == (12, 0)
    full = (out / "rows.csv").read_text()
    lines = full.splitlines(keepends=True)
    # five rows deleted, and a sixth cut short as a kill in the middle of a write leaves it
    kept = lines[:1] + lines[1:4] + lines[7:10]
    (out / "rows.csv").write_text("".join(kept) + lines[10][:25])
    again = run_sweep(grid, out, workers=1, progress=False)
    assert (again.skipped, again.done, again.failed) == (6, 6, [])
    assert f"sweep: 6 of 12 runs already in {out / 'rows.csv'}, skipped" in capsys.readouterr().err
    now = (out / "rows.csv").read_text()
    assert now.startswith("".join(kept))                     # what was there is not rewritten
    assert _by_key(_rows(out)) == _by_key(list(csv.DictReader(io.StringIO(full))))
    third = run_sweep(grid, out, workers=1, progress=False)
    assert (third.skipped, third.done) == (12, 0) and (out / "rows.csv").read_text() == now


def test_an_interrupted_sweep_resumes(small, tmp_path):
    """Ctrl-C (KeyboardInterrupt in the driver) after 5 rows on the pool: the rerun does the rest."""
    grid = plan(small, ["controller.k_c=0.05,0.1,0.2"], range(1, 5))                    # 12 runs

    def stop(n):
        if n == 5:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        run_sweep(grid, tmp_path, workers=2, progress=False, on_row=stop, timeout_s=BOUND_S)
    assert len(_rows(tmp_path)) == 5
    again = run_sweep(grid, tmp_path, workers=2, progress=False, timeout_s=BOUND_S)
    assert (again.skipped, again.done) == (5, 7)
    assert sorted(_by_key(_rows(tmp_path))) == sorted(r.key for r in grid.runs())


def test_a_run_that_raises_is_reported_and_the_next_sweep_runs_it(small, tmp_path, monkeypatch):
    import json

    import fleet.sweep
    real = fleet.sweep.run_one

    def flaky(fleet_dict, seed):
        if seed == 2 and fleet_dict["controller"]["k_c"] == 0.2:
            raise FloatingPointError("diverged")
        return real(fleet_dict, seed)

    grid = plan(small, ["controller.k_c=0.05,0.2"], range(1, 4))                       # 6 runs
    monkeypatch.setattr(fleet.sweep, "run_one", flaky)
    first = run_sweep(grid, tmp_path, workers=1, progress=False)
    assert (first.done, len(first.failed)) == (5, 1) and "FloatingPointError: diverged" in first.failed[0][1]
    (rec,) = [json.loads(x) for x in (tmp_path / "failed.jsonl").read_text().splitlines()]
    assert (rec["seed"], rec["cell"], rec["error"]) == (2, {"controller.k_c": "0.2"}, "FloatingPointError: diverged")
    assert len(_rows(tmp_path)) == 5
    monkeypatch.setattr(fleet.sweep, "run_one", real)
    again = run_sweep(grid, tmp_path, workers=1, progress=False)
    assert (again.skipped, again.done, again.failed) == (5, 1, [])
    assert sorted(_by_key(_rows(tmp_path))) == sorted(r.key for r in grid.runs())
    assert (tmp_path / "failed.jsonl").read_text() == ""


def test_a_sweep_killed_outright_leaves_whole_rows_and_no_process(small, tmp_path):
    """SIGKILL to `mpf-fleet sweep` once 2 rows are in: its pool's processes go too (they used to
    wait for runs for good), and rows.csv holds whole rows, each once, that a rerun would skip."""
    from mpf_outer.lifeline import child_env
    from tests.procs import Procs, processes_mentioning

    out = tmp_path / "killed"
    params = ["controller.k_c=0.05,0.1,0.2"]
    argv = ["-m", "fleet.cli", "sweep", small, "--param", params[0], "--seeds", "20", "--duration", "60",
            "--out", str(out), "--workers", "2", "--no-plots", "--no-progress"]         # 60 runs, ~10 s
    env = child_env(dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])))
    with Procs() as procs:
        p = procs.start("sweep", argv, cwd=ROOT, env=env)
        deadline = time.monotonic() + BOUND_S
        while not ((out / "rows.csv").is_file() and (out / "rows.csv").read_text().count("\n") >= 3):
            assert p.poll() is None and time.monotonic() < deadline, procs.wait("sweep", 10)
            time.sleep(0.02)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
        grid = plan(small, params, range(1, 21), duration_s=60.0)
        deadline = time.monotonic() + 30.0          # the pool's processes hold the directory's lock till they go
        while True:
            try:
                d = SweepDir(out, grid)             # what a rerun opens first
                break
            except MpfError:
                assert time.monotonic() < deadline, processes_mentioning(str(out))
                time.sleep(0.1)
        try:
            while processes_mentioning(str(out)) and time.monotonic() < deadline:
                time.sleep(0.1)
            assert processes_mentioning(str(out)) == []
            text = (out / "rows.csv").read_text()
            rows = _rows(out)
            assert text.endswith("\n") and 2 <= len(rows) < 60
            assert all(None not in r.values() and len(r) == len(rows[0]) for r in rows)
            assert d.done == set(_by_key(rows))     # a rerun would skip these
        finally:
            d.close()


def test_another_sweep_in_the_same_directory_is_refused(small, tmp_path):
    out = tmp_path / "out"
    run_sweep(plan(small, ["controller.k_c=0.05,0.2"], range(1, 2)), out, workers=1, progress=False)
    rows = (out / "rows.csv").read_text()
    for args, what in [((["controller.k_c=0.05,0.3"], range(1, 2)), "the --param grid"),
                       ((["controller.k_c=0.05,0.2"], range(1, 3)), "--seeds"),
                       ((["controller.k_c=0.05,0.2"], range(1, 2), 20.0), "--duration")]:
        with pytest.raises(MpfError, match=f"another definition \\({what}"):
            run_sweep(plan(small, *args), out, workers=1, progress=False)
    other = tmp_path / "elsewhere"                      # the same file name, another content: refused too
    other.mkdir()
    (other / "small.toml").write_text(SMALL)
    run_sweep(plan(str(other / "small.toml"), ["controller.k_c=0.05"], range(1, 2)), other / "o", workers=1,
              progress=False)
    (other / "small.toml").write_text(SMALL.replace("phase_deg = 180.0", "phase_deg = 170.0"))
    with pytest.raises(MpfError, match="the fleet file's content differs"):
        run_sweep(plan(str(other / "small.toml"), ["controller.k_c=0.05"], range(1, 2)), other / "o", workers=1,
                  progress=False)
    assert (out / "rows.csv").read_text() == rows
    same = plan(small, ["controller.k_c=0.05,0.2"], range(1, 2))
    holder = SweepDir(out, same)                        # a sweep still writing there
    try:
        with pytest.raises(MpfError, match="another sweep is writing this directory"):
            run_sweep(same, out, workers=1, progress=False)
    finally:
        holder.close()
    assert run_sweep(same, out, workers=1, progress=False).skipped == 2


def test_rows_of_other_code_are_not_resumed_into(small, tmp_path, monkeypatch):
    """The code that makes the runs is part of the definition: an edit to mpf-outer between two
    invocations would otherwise mix two codes' rows in one rows.csv under the same run keys."""
    import fleet.sweepgrid
    out = tmp_path / "out"
    grid = plan(small, ["controller.k_c=0.05"], range(1, 2))
    assert len(grid.code_sha256) == 64 and grid.code_sha256 == fleet.sweepgrid.code_sha256()
    run_sweep(grid, out, workers=1, progress=False)
    monkeypatch.setattr(fleet.sweepgrid, "_CODE_SHA256", "0" * 64)      # as after an edit
    with pytest.raises(MpfError, match=r"another definition \(the code \(mpf-outer's sources"):
        run_sweep(plan(small, ["controller.k_c=0.05"], range(1, 2)), out, workers=1, progress=False)


def test_a_dask_worker_with_other_code_is_refused_before_any_run(small, dask_cluster, tmp_path, monkeypatch):
    import fleet.sweepgrid
    _, client = dask_cluster
    monkeypatch.setattr(fleet.sweepgrid, "_CODE_SHA256", "0" * 64)      # this side edited, the workers not
    grid = plan(small, ["controller.k_c=0.05"], range(1, 3))
    with pytest.raises(MpfError, match=r"2 of 2 workers run other code than this sweep"):
        run_sweep(grid, tmp_path, scheduler=client.scheduler.address, progress=False, timeout_s=BOUND_S)
    assert _rows(tmp_path) == []


def _hang(fleet_dict, seed):
    """A run that never returns, which says where it runs: its pid in a file named for the fleet."""
    import tempfile
    Path(tempfile.gettempdir(), f"{fleet_dict['name']}-{seed}.pid").write_text(str(os.getpid()))
    time.sleep(3600)


def _running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except (FileNotFoundError, ProcessLookupError):
        return False


def test_a_hung_run_is_stopped_at_the_time_bound_with_its_process(tmp_path, monkeypatch):
    """``timeout_s`` bounds the sweep even when a run never returns: the pool's exit used to wait for
    it for good. Its process is stopped, on one worker (which then runs in a pool) as on two."""
    import tempfile

    import fleet.sweep
    monkeypatch.setattr(fleet.sweep, "run_one", _hang)
    for workers in (1, 2):
        name = f"mpf-hang-{os.getpid()}-{workers}"
        f = tmp_path / f"{name}.toml"
        f.write_text(SMALL.replace('name = "sweep-small"', f'name = "{name}"'))
        t0 = time.monotonic()
        with pytest.raises(TimeoutError):
            run_sweep(plan(str(f), ["controller.k_c=0.05"], range(1, 3)), tmp_path / f"w{workers}",
                      workers=workers, progress=False, timeout_s=5.0)
        assert time.monotonic() - t0 < 40.0
        pids = [int(p.read_text()) for p in Path(tempfile.gettempdir()).glob(f"{name}-*.pid")]
        assert 1 <= len(pids) <= workers                # (a pool slow to start on a loaded machine: fewer)
        deadline = time.monotonic() + 10.0
        while any(_running(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(_running(p) for p in pids), pids
        for p in Path(tempfile.gettempdir()).glob(f"{name}-*.pid"):
            p.unlink()


# -- the command line -------------------------------------------------------------------------

def test_without_matplotlib_the_sweep_says_so_and_draws_nothing(small, tmp_path, monkeypatch, capsys):
    from fleet.cli import main as fleet_main

    monkeypatch.setitem(sys.modules, "matplotlib", None)          # import matplotlib: ImportError
    rc = fleet_main(["sweep", small, "--param", "controller.k_c=0.05,0.2", "--seeds", "1", "--workers", "1",
                     "--out", str(tmp_path), "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0 and "no plots: matplotlib is not installed (the 'plot' extra" in out
    assert len(_rows(tmp_path)) == 2 and not list(tmp_path.glob("*.png"))


def test_cli_end_to_end(small, tmp_path):
    out = tmp_path / "campaign"
    argv = [sys.executable, "-m", "fleet.cli", "sweep", small, "--param", "vehicles[1].controller.k_c=0.05,0.2",
            "--seeds", "3", "--duration", "8", "--out", str(out), "--workers", "2"]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run(argv, capture_output=True, text=True, timeout=180, check=False, cwd=ROOT, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "2 cell(s) x 3 seed(s) = 6 runs" in r.stdout
    assert "sweep: 6/6 runs (100 %)" in r.stderr                           # the progress, not a terminal
    assert "vehicles[1].controller.k_c" in r.stdout and "err rms [m]" in r.stdout        # the summary
    rows = _rows(out)
    assert len(_by_key(rows)) == 6 and {(x["vehicles[1].controller.k_c"], x["seed"]) for x in rows} == \
        set(itertools.product(["0.05", "0.2"], ["1", "2", "3"]))
    assert (out / "sweep-vehicles_1_.controller.k_c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert {p.name for p in out.iterdir()} >= {"sweep.json", "fleet.toml", "rows.csv", "failed.jsonl"}

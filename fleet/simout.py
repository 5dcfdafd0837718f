"""``mpf-fleet sim --out DIR``: an in-process run written as a run directory, as ``mpf-fleet run`` writes one.

:class:`RunDirWriter` is :func:`fleet.sim.simulate`'s ``on_step``: at every control instant it
writes a row per vehicle and the target to ``truth.csv`` (the columns of
``fleet.cli.TruthLog``: ``t_s, t_fleet_s, sysid, north_m, east_m, yaw_rad, vn_ms, ve_ms,
yaw_rate_rads, speed_ms``) and a row per vehicle to ``node<id>.csv`` (the node's columns,
``mpf_outer.run.CSV_FIELDS``), and :meth:`RunDirWriter.finish` writes ``metrics.json`` (the
simulation's own metrics, computed on its exact trace), ``run.json``, the plots of
``fleet.plots.plot_run`` and, from the start, ``fleet.toml`` (the scenario as run: ``mpf-fleet
sim DIR/fleet.toml`` runs it again). Fleet time is ``sitl.rover.UNIX_EPOCH_AT_BOOT_S`` plus
simulation time, the SITL's time base. ``mpf-fleet report DIR`` and ``mpf-fleet plot DIR`` read
the directory like a MAVLink run's (``fleet.report.load_run``).

What differs from a MAVLink run's directory: no ``node<id>.tlog``, ``node<id>.log`` or
``sitl.json`` (nothing went over MAVLink); ``run.json`` says ``"clock": "in-process"`` and
``"target_input"`` (``"estimate"``, or ``"truth"`` with ``--true-target``); in ``node<id>.csv``
``state`` is ``engaged`` throughout (the in-process controllers run from t = 0, with no node's
state machine before them: ``mode`` says ``no_target`` until the estimate is valid), the
target columns are the vehicle's estimate (also with ``--true-target``, where the controller
was fed the truth instead), ``pos`` is the true position (the simulation's controllers use
it) and ``separation`` is 0; planar runs only (``dim = 2``, as the SITL). ``report DIR``
recomputes ``metrics.json`` from the CSVs on its 0.1 s grid, which agrees with the
simulation's to interpolation error, not bit for bit.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from mpf_outer.errors import MpfError
from mpf_outer.run import CSV_FIELDS
from sitl.rover import UNIX_EPOCH_AT_BOOT_S

from .cli import TruthLog
from .scenario import Scenario

TRUTH_FIELDS = TruthLog.FIELDS              # the SITL's truth.csv, column for column
NAN = float("nan")


class RunDirWriter:
    """Writes an in-process run into ``out`` as it goes (see the module docstring)."""

    def __init__(self, out, sc: Scenario, *, true_target: bool = False):
        if sc.dim != 2:
            raise MpfError("--out: a run directory's logs are planar, as a MAVLink run's (dim = 2); this scenario "
                           "has dim = 3")
        import tomli_w                      # the 'sim' extra

        self.out, self.sc, self.true_target = Path(out), sc, true_target
        self.out.mkdir(parents=True, exist_ok=True)
        for stale in ("sitl.json", "clock", *[f"node{v.id}.tlog" for v in sc.vehicles]):
            (self.out / stale).unlink(missing_ok=True)      # a MAVLink run's, left in a reused directory
        (self.out / "fleet.toml").write_text(tomli_w.dumps(sc.source))
        self.epoch = UNIX_EPOCH_AT_BOOT_S
        self._files = []
        self._truth = self._open("truth.csv", TRUTH_FIELDS)
        self._nodes = [self._open(f"node{v.id}.csv", CSV_FIELDS) for v in sc.vehicles]
        self._heading = [None] * len(sc.vehicles)

    def _open(self, name: str, header) -> csv.writer:
        fh = open(self.out / name, "w", newline="")
        self._files.append(fh)
        w = csv.writer(fh)
        w.writerow(header)
        return w

    def __call__(self, k: int, t: float, tgt, fleet, sps: list, ests: list) -> None:
        """One control instant (``fleet.sim.simulate``'s ``on_step``)."""
        t_s, t_fleet = f"{t:.3f}", f"{self.epoch + t:.3f}"
        vn, ve = float(tgt.vel_ned_ms[0]), float(tgt.vel_ned_ms[1])
        self._truth.writerow([t_s, t_fleet, self.sc.target_link.sysid, *(f"{float(x):.4f}" for x in (
            tgt.pos_ned_m[0], tgt.pos_ned_m[1], tgt.yaw_rad, vn, ve, tgt.yaw_rate_rads, math.hypot(vn, ve)))])
        for i, (v, st) in enumerate(zip(self.sc.vehicles, fleet.states)):
            yaw = math.atan2(st.R[1, 0], st.R[0, 0])
            vel = st.speed_ms * st.R[:, 0]
            self._truth.writerow([t_s, t_fleet, v.id, *(f"{float(x):.4f}" for x in (
                st.pos_ned_m[0], st.pos_ned_m[1], yaw, vel[0], vel[1], st.rates_rads[-1], st.speed_ms))])
            prev = self._heading[i]
            self._heading[i] = yaw if prev is None else prev + math.remainder(yaw - prev, math.tau)
            self._nodes[i].writerow(self._node_row(t_s, t_fleet, st, sps[i], ests[i], fleet.ctrls[i], t,
                                                   self._heading[i]))

    @staticmethod
    def _node_row(t_s, t_fleet, st, sp, est, ctrl, t: float, heading: float) -> list:
        """The columns of ``mpf_outer.run._csv_row`` from the simulation's controller and estimator."""
        e = sp.e_body_m or (NAN,) * 2
        d_v = sp.d_v_hat_ned_ms or (NAN,) * 2
        d_w = sp.d_w_hat_rads or (NAN,)
        tgt = (NAN,) * 6 if est is None else (*est.pos_ned_m[:2], est.yaw_rad, *est.vel_ned_ms[:2], est.yaw_rate_rads)
        return [t_s, t_fleet, "engaged", sp.mode, sp.speed_ms, sp.yaw_rate_rads, sp.law_speed_ms,
                (sp.law_rates_rads or (NAN,))[-1], e[0], e[1], sp.gamma, sp.gamma_dot, sp.v_r, sp.g_e, sp.g_w,
                d_v[0], d_v[1], d_w[-1], int(sp.saturated), st.pos_ned_m[0], st.pos_ned_m[1], heading,
                *tgt, len(ctrl.neighbours.estimates(t)), 0]

    def close(self) -> None:
        for fh in self._files:
            fh.close()
        self._files = []

    def finish(self, result, metrics: dict) -> list:
        """Close the CSVs and write ``run.json``, ``metrics.json`` and the plots; the PNGs written (none,
        with a printed reason, without matplotlib)."""
        self.close()
        sc = self.sc
        healthy = metrics["setpoints_nan"] == 0 and metrics["setpoints_out_of_limits"] == 0
        record = {"scenario": sc.name, "clock": "in-process", "speedup": None, "seed": sc.seed,
                  "duration_s": sc.duration_s, "epoch_s": self.epoch, "vehicles": [v.id for v in sc.vehicles],
                  "target_input": "truth" if self.true_target else "estimate", "wall_s": round(result.wall_s, 3),
                  "healthy": healthy, "problems": [] if healthy else ["NaN or out-of-limit setpoints"],
                  "exit_codes": {}}
        (self.out / "run.json").write_text(json.dumps(record, indent=1))
        full = dict(metrics, run={k: record[k] for k in ("clock", "speedup", "wall_s", "healthy", "problems")},
                    truth="in-process simulation", target_input=record["target_input"])
        (self.out / "metrics.json").write_text(json.dumps(full, indent=2))
        from .plots import plot_run
        try:
            return plot_run(result, self.out)
        except MpfError as exc:
            print(f"no plots: {exc}")
            return []


__all__ = ["RunDirWriter", "TRUTH_FIELDS"]

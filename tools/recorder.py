"""``opspace record``: the stack's zenoh streams into a rerun recording (file or viewer).

Inputs (zenoh, under ``opspace/<robot>/``): the servo's task records and timing batches, the
parameter level's timing, the emulator's bus load, every process's events and, optionally, the
emulator's ground truth. Output: a rerun recording - ``DIR/recording.rrd`` (``--out``), a
viewer (``--connect URL``) or a gRPC server a viewer connects to (``--serve``) - with a blueprint:

* ``arm``: the PUMA 560 in 3-D from its URDF, its joints following the *measured* angles;
  ``paths/desired`` and ``paths/measured`` (estimated) end-effector positions;
* ``timing/servo/*``: period, wake-up lateness, compute, SYNC -> feedback, SYNC -> command,
  coefficient age; ``timing/params/eval_us``; ``timing/bus/load``; ``timing/histogram``;
* ``torque/joint<i>`` with ``torque/limit<i>``; ``wrench/*`` (F/T sensor, sensor frame);
  ``force/reference_*_N`` and ``force/phase`` while force tasks run (applied by the tool, world);
* ``events``: text log of the processes' events (faults, EMCY, segments, safe hold).

Every series arrives in batches and is logged column-wise (``rr.send_columns``); batches are
coalesced to ~1000 rows (or ``FLUSH_PERIOD_S``) before logging, one call per entity per
coalesced batch, so the recorder's work per row is small and does not grow with the rate. Timeline:
``time`` (seconds of servo time: SYNC count x period in lockstep, monotonic since start in
real time). Before its first message the recorder has logged the robot model and the blueprint.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun.urdf import UrdfTree

from bus import messages
from bus.errors import DecodeError
from bus.proc import stop_on_signals
from bus.topics import Topics, ZenohConfig
from robots.description import RobotDescription

APP_ID = "opspace-hil"
FLUSH_PERIOD_S = 0.5  # pending batches reach the recording (and a live viewer) at least this often
HIST_EDGES_US = np.array([0, 25, 50, 100, 200, 400, 800, 1600, 3200, 6400, 12800, 1e9])


@dataclass(frozen=True)
class RecordRun:
    robot: RobotDescription
    topics: Topics
    zenoh: ZenohConfig
    out: Path | None = None
    connect: str | None = None
    serve: bool = False
    truth: bool = False
    memory_report: Path | None = None


def blueprint(n: int) -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name="arm", origin="/", contents=["/arm/**", "/paths/**"]),
                rrb.TextLogView(name="events", origin="/events"),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="servo timing (us)", origin="/timing/servo"),
                rrb.TimeSeriesView(name="coefficient age (ms), params eval (us), bus load",
                                   contents=["/timing/coeff_age_ms", "/timing/params/**", "/timing/bus/**"]),
                rrb.BarChartView(name="servo wake-up lateness histogram", origin="/timing/histogram"),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="joint torques vs limits (N m)", origin="/torque"),
                rrb.TimeSeriesView(name="wrench (sensor frame)", origin="/wrench"),
                rrb.TimeSeriesView(name="force tasks: reference (N, world), phase", origin="/force"),
                rrb.TimeSeriesView(name="position error (mm)", origin="/error"),
            ),
            column_shares=[2, 2, 2],
        ),
        collapse_panels=True,
    )


class Recorder:
    """Decodes the stack's batches and logs them column-wise to ``rec``.

    Incoming batches (50-100 records each from the servo) are held per stream and logged
    together once ``coalesce_rows`` records are pending or :meth:`flush` is called (the run
    loop calls it every ``FLUSH_PERIOD_S``): each ``send_columns`` call costs the same whatever
    its length, and the rerun SDK's memory grows per call as well as per row (rerun issue
    #12623), so a 10x larger call makes the recorder ~6x cheaper in CPU and its memory growth
    several times smaller (``opspace bench recorder``)."""

    def __init__(self, rec: rr.RecordingStream, robot: RobotDescription, coalesce_rows: int = 1000) -> None:
        self.rec = rec
        self.robot = robot
        self.n = robot.nq
        self.coalesce_rows = coalesce_rows
        self.lock = threading.Lock()
        self.counts: dict[str, int] = {}
        self.hist = np.zeros(HIST_EDGES_US.size - 1)
        self.rejected = 0
        self.pending: dict[str, list[dict]] = {}
        self.tree = UrdfTree.from_file_path(robot.urdf_path, entity_path_prefix="arm")
        self.joints = [j for j in self.tree.joints() if j.joint_type in ("revolute", "continuous", "prismatic")]

    def start(self) -> None:
        rr.send_blueprint(blueprint(self.n), recording=self.rec)
        self.tree.log_urdf_to_recording(self.rec)
        for j in range(self.n):
            lim = float(self.robot.drives.torque_limit_Nm[j])
            rr.log(f"torque/limit{j + 1}", rr.SeriesLines(colors=[200, 60, 60], names=f"limit {j + 1}"), static=True,
                   recording=self.rec)
            rr.send_columns(f"torque/limit{j + 1}", indexes=[rr.TimeColumn("time", duration=[0.0])],
                            columns=rr.Scalars.columns(scalars=[lim]), recording=self.rec)

    def _count(self, entity: str, rows: int) -> None:
        self.counts[entity] = self.counts.get(entity, 0) + rows

    @staticmethod
    def _indexes(t: np.ndarray, cycle: np.ndarray | None) -> list:
        """The timelines of a column batch: ``time`` (the servo's clock), and ``cycle`` (the SYNC
        count, a sequence) for the streams that carry it."""
        out = [rr.TimeColumn("time", duration=t)]
        if cycle is not None:
            out.append(rr.TimeColumn("cycle", sequence=np.asarray(cycle, dtype=np.int64)))
        return out

    def _scalars(self, entity: str, t: np.ndarray, values: np.ndarray, cycle: np.ndarray | None = None) -> None:
        keep = np.isfinite(values)
        if not keep.any():
            return
        rr.send_columns(entity, indexes=self._indexes(t[keep], None if cycle is None else cycle[keep]),
                        columns=rr.Scalars.columns(scalars=values[keep]), recording=self.rec)
        self._count(entity, int(keep.sum()))

    # --- coalescing ------------------------------------------------------------------------------

    def _hold(self, stream: str, d: dict) -> None:
        """Queue a decoded batch (under the lock); log the stream once enough rows are pending."""
        batches = self.pending.setdefault(stream, [])
        batches.append(d)
        if sum(b["records"] for b in batches) >= self.coalesce_rows:
            self._log(stream)

    def _log(self, stream: str) -> None:
        batches = self.pending.pop(stream, [])
        if not batches:
            return
        d = batches[0] if len(batches) == 1 else {
            k: np.concatenate([b[k] for b in batches]) for k, v in batches[0].items() if isinstance(v, np.ndarray)}
        {"task": self._log_task, "servo": self._log_servo_timing, "bus_load": self._log_bus_load}.get(
            stream, lambda d: self._log_loop_timing(stream, d))(d)

    def flush(self) -> None:
        """Log everything pending (periodically, so a live viewer lags by at most the period)."""
        with self.lock:
            for stream in list(self.pending):
                self._log(stream)

    # --- streams ---------------------------------------------------------------------------------

    def _take(self, schema: messages.Schema, stream: str, sample, expect_n: int | None = None) -> None:
        """Decode a batch (a malformed one is counted in ``rejected``) and queue it."""
        try:
            d = schema.decode(sample.payload.to_bytes(), expect_n=expect_n)
        except DecodeError:
            self.rejected += 1
            return
        with self.lock:
            self._hold(stream, d)

    def on_task(self, sample) -> None:
        self._take(messages.TASK_STATE, "task", sample, self.n)

    def _log_task(self, d: dict) -> None:
        t = np.asarray(d["t_s"])
        c = np.asarray(d["cycle"])
        running = d["mode"] >= 1.0
        q = d["q_rad"]
        for j, joint in enumerate(self.joints[: self.n]):
            rr.send_columns(f"arm/joints/{joint.name}", indexes=self._indexes(t, c),
                            columns=joint.compute_transform_columns(q[:, j], clamp=False), recording=self.rec)
            self._count(f"arm/joints/{joint.name}", t.size)
            self._scalars(f"torque/joint{j + 1}", t, d["tau_Nm"][:, j], c)
        if running.any():
            tt, cc = t[running], c[running]
            for name, key in (("desired", "p_des_m"), ("measured", "p_m")):
                rr.send_columns(f"paths/{name}", indexes=self._indexes(tt, cc),
                                columns=rr.Points3D.columns(positions=d[key][running]), recording=self.rec)
                self._count(f"paths/{name}", tt.size)
            self._scalars("error/position_mm", tt, 1e3 * np.linalg.norm(d["p_m"][running] - d["p_des_m"][running], axis=1),
                          cc)
            self._scalars("error/orientation_deg", tt, np.degrees(np.linalg.norm(d["ori_err_rad"][running], axis=1)), cc)
        w = d["wrench_S"]
        for k, name in enumerate(("Fx_N", "Fy_N", "Fz_N", "Tx_Nm", "Ty_Nm", "Tz_Nm")):
            self._scalars(f"wrench/{name}", t, w[:, k], c)
        forced = d["force_phase"] > 0.0  # force tasks: the force reference (applied by the tool, world)
        if forced.any():
            for k, axis in enumerate("xyz"):
                self._scalars(f"force/reference_{axis}_N", t[forced], d["f_des_W"][forced, k], c[forced])
            self._scalars("force/phase", t[forced], d["force_phase"][forced], c[forced])

    def on_timing(self, process: str, sample) -> None:
        self._take(messages.TIMING, process, sample)

    def _log_servo_timing(self, d: dict) -> None:
        t = np.asarray(d["scheduled_s"])
        c = np.asarray(d["cycle"])
        late = (d["woke_s"] - d["scheduled_s"]) * 1e6
        self._scalars("timing/servo/period_us", t, d["period_s"] * 1e6, c)
        self._scalars("timing/servo/lateness_us", t, late, c)
        self._scalars("timing/servo/compute_us", t, d["compute_s"] * 1e6, c)
        self._scalars("timing/servo/cpu_us", t, d["cpu_s"] * 1e6, c)
        self._scalars("timing/servo/feedback_latency_us", t, d["feedback_latency_s"] * 1e6, c)
        self._scalars("timing/servo/command_latency_us", t, d["command_latency_s"] * 1e6, c)
        self._scalars("timing/servo/deadline_missed", t, d["deadline_missed"], c)
        self._scalars("timing/coeff_age_ms", t, d["coeff_age_s"] * 1e3, c)
        self.hist += np.histogram(np.clip(late[np.isfinite(late)], 0, None), HIST_EDGES_US)[0]
        if t.size:  # the histogram so far, at the batch's last cycle (a time, not a timeless row)
            rr.send_columns("timing/histogram", indexes=self._indexes(t[-1:], c[-1:]),
                            columns=rr.BarChart.columns(values=self.hist[np.newaxis, :]), recording=self.rec)
            self._count("timing/histogram", 1)

    def _log_loop_timing(self, process: str, d: dict) -> None:
        t = np.asarray(d["scheduled_s"])
        self._scalars(f"timing/{process}/eval_us", t, d["compute_s"] * 1e6)
        self._scalars(f"timing/{process}/eval_cpu_us", t, d["cpu_s"] * 1e6)
        self._scalars(f"timing/{process}/period_us", t, d["period_s"] * 1e6)

    def on_bus_load(self, sample) -> None:
        self._take(messages.BUS_LOAD, "bus_load", sample)

    def _log_bus_load(self, d: dict) -> None:
        t = np.asarray(d["t_s"])
        self._scalars("timing/bus/load", t, d["load"])
        self._scalars("timing/bus/feedback_done_us", t, d["feedback_done_s"] * 1e6)

    def on_truth(self, sample) -> None:
        try:
            d = messages.PLANT_TRUTH.decode(sample.payload.to_bytes(), expect_n=self.n)
        except DecodeError:
            self.rejected += 1
            return
        with self.lock:
            t = np.asarray(d["t_s"])
            for j in range(self.n):
                self._scalars(f"debug/truth/q{j + 1}_rad", t, d["q_rad"][:, j])

    def on_event(self, sample) -> None:
        try:
            ev = json.loads(sample.payload.to_bytes())
        except ValueError:
            self.rejected += 1
            return
        level = "ERROR" if ev.get("type") in ("fault", "emcy") else "INFO"
        t_s = float(ev.get("t_s", 0.0))
        cycle = ev.get("cycle")
        with self.lock:  # on the event's own time, left set on no thread
            rr.send_columns("events", indexes=self._indexes(np.array([t_s]), None if cycle is None else np.array([cycle])),
                            columns=rr.TextLog.columns(text=[json.dumps(ev, default=str)], level=[level]),
                            recording=self.rec)
            self._count("events", 1)


def _rss_mb() -> float:
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def run(r: RecordRun, stop: threading.Event | None = None) -> int:
    stop = stop or threading.Event()
    restore_signals = stop_on_signals(stop.set)
    try:
        return _record(r, stop)
    finally:
        restore_signals()


def _record(r: RecordRun, stop: threading.Event) -> int:
    from bus.zenoh_session import open_session
    rec = rr.RecordingStream(APP_ID, recording_id=f"{r.topics.robot}-{int(time.time())}")
    if r.out is not None:
        r.out.parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(r.out))
    elif r.connect:
        rec.connect_grpc(r.connect)
    elif r.serve:
        rec.serve_grpc()
    recorder = Recorder(rec, r.robot)
    recorder.start()
    session = open_session(r.zenoh)
    t = r.topics
    subs: list = []
    token = None
    peak = 0.0
    try:  # whatever fails from here, the session is closed (see open_session)
        subs += [session.declare_subscriber(t.task_state, recorder.on_task),
                 session.declare_subscriber(t.timing("servo"), lambda s: recorder.on_timing("servo", s)),
                 session.declare_subscriber(t.timing("params"), lambda s: recorder.on_timing("params", s)),
                 session.declare_subscriber(t.bus_load, recorder.on_bus_load),
                 session.declare_subscriber(t.servo_events, recorder.on_event),
                 session.declare_subscriber(t.plant_events, recorder.on_event)]
        if r.truth:
            subs.append(session.declare_subscriber(t.plant_truth, recorder.on_truth))
        token = session.liveliness().declare_token(t.alive("record"))
        where = r.out or r.connect or "a gRPC server (--serve)"
        print(f"record ready: recording to {where}", flush=True)
        while not stop.wait(FLUSH_PERIOD_S):
            recorder.flush()
            peak = max(peak, _rss_mb())
    finally:
        for s in subs:
            s.undeclare()
        if token is not None:
            token.undeclare()
        session.close()
        recorder.flush()
        rec.flush()
        rec.disconnect()
        summary = {"rows": dict(sorted(recorder.counts.items())), "rejected": recorder.rejected,
                   "peak_rss_mb": round(max(peak, _rss_mb()), 1), "file": str(r.out) if r.out else None}
        if r.memory_report:
            r.memory_report.write_text(json.dumps(summary, indent=1))
        print("record stopped: " + json.dumps({k: summary[k] for k in ("rejected", "peak_rss_mb", "file")}), flush=True)
    return 0


def _chunks(path: Path):
    """The chunks of an ``.rrd`` file (rerun's own reader); a file it cannot read is a
    :class:`DecodeError` naming the file, not rerun's RuntimeError."""
    from rerun.chunk import RrdReader
    try:
        yield from RrdReader(path).stream()
    except RuntimeError as exc:
        raise DecodeError(str(path), f"not a readable rerun recording ({exc})") from exc


def entity_rows(path: Path) -> dict[str, int]:
    """Rows per entity in an ``.rrd`` file."""
    counts: dict[str, int] = {}
    for chunk in _chunks(path):
        counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    return counts


def read_scalars(path: Path, prefix: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{entity: (time_s, values)}`` for the scalar series under ``prefix`` in an ``.rrd``."""
    out: dict[str, list] = {}
    for chunk in _chunks(path):
        entity = chunk.entity_path
        if not entity.startswith(prefix) or chunk.is_static or "time" not in chunk.timeline_names:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        col = next((c for c in names if c.endswith("Scalars:scalars")), None)
        if col is None:
            continue
        t = batch.column("time").to_numpy(zero_copy_only=False).astype("timedelta64[ns]").astype(np.int64) * 1e-9
        v = np.array([x[0] if x is not None and len(x) else np.nan for x in batch.column(col).to_pylist()])
        out.setdefault(entity, []).append((t, v))
    result = {}
    for entity, parts in out.items():
        t = np.concatenate([p[0] for p in parts])
        v = np.concatenate([p[1] for p in parts])
        order = np.argsort(t, kind="stable")
        result[entity] = (t[order], v[order])
    return result

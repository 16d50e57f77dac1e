"""The servo control level: one cycle of it (``controller/servo/process.py`` runs the cycles on
their schedule, real time on absolute deadlines or lockstep).

Each cycle ``k`` is one call of :meth:`ServoLoop.step` (read -> update -> write)::

    drain late frames | SYNC | collect TPDOs | estimate q, qd | pick coefficients | law | RPDOs

and records its timing (scheduled vs actual wake-up, period, compute time, SYNC -> last feedback
frame, SYNC -> commands sent, coefficient age) in fixed-size buffers shipped over zenoh in
batches.

Declared behaviour (modes):

* before the first coefficients (WAIT_COEFFS) the drives are kept in READY_TO_SWITCH_ON: no
  torque, brakes closed; SYNC already runs;
* ENABLING: each drive is stepped to OPERATION_ENABLED while commanding the hold torque at the
  current pose (gravity from the first coefficients), so the arm does not drop when its brakes
  open. A drive found in FAULT here (left by an earlier master, e.g. its watchdog after a servo
  crash) gets one fault reset (event ``fault_reset``); a new EMCY, or not all drives enabled
  within ``enable_timeout_s``, is a FAULT. Then SETTLING for ``settle_cycles``; then RUNNING the tasks;
* coefficients older than ``coefficient_max_age_s`` (real time): SAFE_HOLD, a joint-space hold
  at the angles where it began, with the last coefficients' A and g; the task clock pauses and
  resumes when fresh coefficients arrive. In lockstep the servo waits for the coefficients of
  cycle ``k - d`` instead, so the coefficient latency is exactly ``d`` cycles;
* a TPDO that did not arrive by the feedback deadline: the joint's observer predicts its angle,
  the cycle is counted as ``feedback_incomplete`` (and the torque computed from predicted data is
  counted, never silent); when it arrives late, the next cycle applies it to the observer as the
  sample of its own SYNC (``late_feedback_frames``); ``feedback_loss_fault_s`` in a row
  without any frame -> FAULT;
* any drive in FAULT, an EMCY from a drive, a sample farther from the observer's prediction than
  twice ``max_joint_speed_rad_s`` over its interval allows (an encoder jump, ``watch.encoder_jump``),
  an implausible joint speed estimate (``max_joint_speed_rad_s``), a following error beyond ``max_following_error_m``, or a law that
  fails (NaN, overflow): FAULT in that very cycle - quick stop to all drives while the arm moves
  (at most ``modes.FAULT_QUICK_STOP_S``), then disable voltage (brakes on); the run ends, with the fault
  reported, once the drives say so;
* a stop request (SIGINT/SIGTERM, scenario done): STOPPING - hold the current pose until the arm
  is still (or ``stop_timeout_s``), then shutdown (drives READY_TO_SWITCH_ON, brakes on) - DONE.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bus import codec, ids, messages
from bus.cia402 import CW_ENABLE_OPERATION, CW_SHUTDOWN, LIVE, State, state_of
from bus.claim import claim_as_master
from bus.factory import BusConfig
from bus.proc import DutyCycle, just_below_the_loop
from bus.topics import Topics, ZenohConfig
from bus.zenoh_session import AsyncPublisher, congestion, links
from controller.config import ServoConfig
from controller.params.quantities import Coefficients, ModelQuantities, qd_products
from controller.servo.estimator import JointObserver, OperationalEstimator, model_acceleration
from controller.servo.force import (
    ForceCommand, ForceControl, ForceGains, ForcePhase, alignment_fault, applied_force_W, applied_moment_W,
    compliance_fault, sensor_fault,
)
from controller.servo import modes, watch
from controller.servo.inbox import CoefficientInbox
from controller.servo.live import LiveTasks
from controller.servo.law import (
    FrictionModel, Gains, LawTerms, Reference, TaskMatrices, joint_computed_torque, joint_pd_gravity, log_so3,
    motion_command, orientation_error, saturate, unified_torque,
)
from controller.servo.master import Cia402Master, Feedback
from controller.servo.modes import ACTING, ENDED, STOPPABLE, Mode
from controller.servo.phases import CyclePhases
from controller.servo.planning import Planner
from controller.servo.records import CycleRecords
from controller.servo.sequence import TaskSequence, still
from controller.servo.tasks import Limits, Scenario, Segment, TaskRejected, plan_all, rebase_joint_goto
from robots.description import FT_SENSOR_FRAME, TOOL_FRAME, RobotDescription


START_COEFFICIENT_TOLERANCE_RAD = 0.01  # first coefficients must be evaluated this close to the arm's q
# pipelined: a gap since the last SYNC longer than both computes on this SYNC's samples instead
PIPELINE_MAX_GAP_PERIODS = 1.5
PIPELINE_MAX_GAP_S = 0.010
# the encoder-jump rule's allowance beyond 2 x max speed x interval: encoder quantization
# (~1e-4 rad an increment on the PUMA's joints) and a sample taken for its neighbour SYNC
ENCODER_JUMP_MARGIN_RAD = 0.002
LOCKSTEP_FT_GRACE_S = 0.2  # lockstep: after the drives' frames, wait this long for the F/T sample of the SYNC


@dataclass(frozen=True)
class ServoRun:
    cfg: ServoConfig
    bus: BusConfig
    topics: Topics
    zenoh: ZenohConfig | None
    robot: RobotDescription
    lockstep: bool
    period_s: float
    params_every: int  # cycles between coefficient evaluations (servo rate / params rate)
    coefficient_delay: int  # lockstep: coefficients of cycle k are used from k + d
    scenario: Scenario | None = None
    out_dir: Path | None = None
    duration_s: float | None = None  # live mode: stop after this long (None: until a stop request)


def predict_across(gap_s: float, period_s: float) -> bool:
    """Pipelined: may the torque of a SYNC ``gap_s`` after the last one come from the observer's
    prediction across that gap? A skipped deadline or two is a short extrapolation with the known
    applied torque; after a stall (an 80 ms one at 250 Hz ended in a 52 mm following error) the
    cycle waits for its own samples instead. Not for a single skip: at 1 kHz that wait for the
    feedback wire (~0.5 ms) made nearly every cycle after a skip miss its deadline."""
    return gap_s <= max(PIPELINE_MAX_GAP_PERIODS * period_s, PIPELINE_MAX_GAP_S)


def sensor_placement(robot: RobotDescription) -> tuple[np.ndarray, np.ndarray] | None:
    """``(R_TS, p_TS)``, the wrist F/T sensor's axes and origin in the tool frame, from the
    controller's model (both frames are fixed to the last link); None when the model has no such
    frames (no force tasks)."""
    model = robot.model
    if not (model.existFrame(FT_SENSOR_FRAME) and model.existFrame(TOOL_FRAME)):
        return None
    S, T = model.frames[model.getFrameId(FT_SENSOR_FRAME)], model.frames[model.getFrameId(TOOL_FRAME)]
    if S.parentJoint != T.parentJoint:
        return None
    X_TS = T.placement.inverse() * S.placement
    return X_TS.rotation.copy(), X_TS.translation.copy()


class ServoLoop:
    def __init__(self, run: ServoRun, bus, session=None) -> None:
        self.run = run
        self.cfg = run.cfg
        self.n = run.robot.nq
        self.bus = bus
        self.session = session
        self.master = Cia402Master(bus, run.bus.fd, self.n, run.bus.host_clock_timestamps)
        self.coeffs = CoefficientInbox(self.n, need_derivatives=self.cfg.estimator == "second_order",
                                       lockstep=run.lockstep)
        self.observer = JointObserver(self.n, run.period_s, self.cfg.velocity_filter_hz)
        self.op = OperationalEstimator(second_order=self.cfg.estimator == "second_order")
        self.fb = Feedback(self.n)
        self.mode = Mode.WAIT_COEFFS
        self.k = 0
        self.stop_requested = threading.Event()
        self.result: dict = {"ok": True, "faults": [], "rejections": []}
        d = run.robot.drives
        self.friction = FrictionModel(d.viscous_link_Nms, d.coulomb_pos_link_Nm, np.abs(d.coulomb_neg_link_Nm))
        # real time: planning runs in helper threads under FIFO, paced so that it never spins
        self.planner = Planner(ModelQuantities(run.robot), pace=None if run.lockstep else DutyCycle())
        self.seq = TaskSequence(None)  # the scenario's, once planned; live tasks join it
        self.hold_q: np.ndarray | None = None
        self.enable_cycles = 0
        self.fault_resets: dict[int, int] = {}  # drive index -> ENABLING cycle of its fault reset
        self.hold_ref: Reference | None = None  # enabling, settling, stopping: hold this pose
        self.tau = np.zeros(self.n)
        self.tau_history = (np.zeros(self.n), np.zeros(self.n))  # commands of cycles k-2, k-1
        self.cw = np.full(self.n, CW_SHUTDOWN)
        self.settle = 0
        self.stop_cycles = self.shutdown_cycles = 0
        self.fault_cycles = 0
        self.drive_states: list[State] = []
        self.feedback_missing = np.zeros(self.n, dtype=int)
        self.counters = {"cycles": 0, "deadline_misses": 0, "feedback_incomplete": 0, "late_feedback_frames": 0,
                         "torque_saturated": 0,
                         "stale_feedback_torque": 0, "safe_hold_cycles": 0, "coefficients_used": 0,
                         "skipped_cycles": 0, "same_cycle_after_gap": 0, "contacts_made": 0, "contacts_lost": 0,
                         "ft_stale_cycles": 0, "other_node_emcy": 0}
        self._emcy_said: set[tuple[int, int]] = set()  # (node, code) of the other nodes' EMCYs evented
        self._heartbeat_ms: dict[int, int] = {}  # each drive's heartbeat producer time (0x1017), from setup
        self.terms: LawTerms | None = None  # the coefficient set in use (terms.c) and the law's terms of it
        self._ready: LawTerms | None = None  # those of the inbox's latest set, formed after a SYNC (background)
        self.coeff_cycle = -1
        self.coeff_t = math.nan
        self.q = np.zeros(self.n)
        self.qd = np.zeros(self.n)
        self.wrench_S = np.full(6, math.nan)
        self.records = CycleRecords(self.n, self.cfg.timing_batch, self.cfg.task_record_batch)
        self.t0 = 0.0
        self.last_woke = math.nan
        self._pubs: dict = {}
        self._subs: list = []
        self._motion = {3: TaskMatrices.motion(3), 6: TaskMatrices.motion(6)}
        self.next_accel: np.ndarray | None = None
        self._pending_record: tuple | None = None
        self._planner_thread: threading.Thread | None = None
        self.async_pub: AsyncPublisher | None = None
        self.phases = CyclePhases()
        self.pipelined = self.cfg.pipelined == "on" or (self.cfg.pipelined == "auto" and not run.lockstep)
        self._unsampled = np.zeros(self.n, dtype=bool)  # pipelined: drives whose last TPDO1 was not in by the deadline
        self._late_taken = np.zeros(self.n, dtype=bool)  # late frames of this cycle already given to the observer
        self._no_late = np.zeros(self.n, dtype=bool)  # what _take_late returns when none came (read-only)
        self._no_late.setflags(write=False)
        self._statusword_key = b""
        self.loss_fault_cycles = max(1, math.ceil(self.cfg.feedback_loss_fault_s / run.period_s - 1e-9))
        self._states: list[State] = [state_of(0)] * self.n  # the drives' states, from the last statuswords
        self._driven = np.zeros(self.n, dtype=bool)  # which of them apply torque (OPERATION_ENABLED)
        self.last_sync = math.nan
        self.dt = run.period_s  # time between the last two samples (the observer's step)
        self.last_law_t = math.nan  # the time of the state the last law ran on: its SYNC, or its deadline
        self.law_dt = run.period_s  # since the law before (the task clock's step)
        # pipelined real time: the cycle starts this long before its SYNC deadline (the law runs then)
        self.lead_s = self.cfg.pipelined_lead_fraction * run.period_s if self.pipelined and not run.lockstep else 0.0
        self.wrench_frames: tuple | None = None  # the F/T sensor's last whole sample (its two frames)
        self._wrench_decoded: tuple | None = None  # the frames wrench_S was decoded from
        self.products = (np.zeros(self.n * (self.n - 1) // 2), np.zeros(self.n))
        self.pose = None
        self.ori_err: np.ndarray | None = None
        self.ref_now: Reference | None = None  # the reference the last law ran on (for the records)
        self.saturated = False  # the last command hit a torque limit
        # force tasks (controller/servo/force.py)
        self.force: ForceControl | None = None  # while force segments run
        g = self.cfg.gains
        c = self.cfg
        self.force_gains = ForceGains(
            kpf=g.kpf, kif=g.kif, integral_limit_N=c.force_integral_limit_N, loss_s=c.contact_loss_s,
            kpm=g.kpm, kim=g.kim, integral_limit_Nm=c.moment_integral_limit_Nm,
            kam=g.kam, max_align_speed_rad_s=c.max_align_speed_rad_s, kac=g.kac, max_comply_speed_m_s=c.max_comply_speed_m_s)
        self.force_cmd: ForceCommand | None = None  # this cycle's, for the records
        self.X_TS = sensor_placement(run.robot)
        self.ft_status = 0
        self.ft_silent_cycles = 0  # cycles since the last whole F/T sample

    # --- setup ---------------------------------------------------------------------------------

    def setup(self) -> None:
        cfg = self.cfg
        claim_as_master(self.bus, self.run.bus.describe())  # before its first frame: no other master here
        self.bus.set_filters(ids.MASTER_ACCEPTANCE)  # then what a master consumes: no other master's SYNCs
        self.master.configure(cfg.use_drive_velocity, cfg.drive_heartbeat_consumer_ms)
        self.inc_per_rad = np.array([d.inc_per_rad for d in self.master.drives])
        self.nm_per_permille = np.array([d.Nm_per_permille for d in self.master.drives])
        self.torque_limit = np.array([d.torque_limit_Nm for d in self.master.drives])
        self._heartbeat_ms = {d.node: d.heartbeat_ms for d in self.master.drives}  # producer times (0x1017)
        r = self.run.robot
        shoulder = self.planner.mq.model.jointPlacements[2].translation.copy() if r.nq >= 2 else np.zeros(3)
        self.limits = Limits(cfg.max_speed_m_s, cfg.max_angular_speed_rad_s, cfg.max_acceleration_m_s2,
                             cfg.max_force_N, cfg.max_approach_speed_m_s,
                             cfg.workspace_radius_m, cfg.workspace_min_z_m, shoulder, r.q_min_rad, r.q_max_rad,
                             self.master.ft_every_sync and self.X_TS is not None)
        self.live = LiveTasks(self.limits, self.planner, self.run.period_s, self.run.lockstep)
        if self.session is not None:
            t = self.run.topics
            # lockstep: never lose a record (reports are complete and reproducible); real time:
            # never wait for telemetry - a congested link drops records, the loop keeps its deadline
            cc = congestion(self.run.lockstep)
            keys = {"joint_state": t.joint_state, "task_state": t.task_state, "timing": t.timing("servo"),
                    "events": t.servo_events, "task_reply": t.task_reply}
            if self.run.lockstep:
                self._pubs = {name: self.session.declare_publisher(key, congestion_control=cc) for name, key in keys.items()}
            else:  # real time: puts by a worker thread, never in the loop
                self.async_pub = AsyncPublisher(self.session)
                self._pubs = {name: self.async_pub.declare(key, cc) for name, key in keys.items()}
            self._subs = [self.session.declare_subscriber(t.coefficients, self.coeffs.on_sample),
                          self.session.declare_subscriber(t.task_command, self.live.on_sample),
                          self.session.declare_subscriber(t.control, self._on_control)]
        if cfg.ft_bias_on_start and self.master.ft_present:
            self.master.ft_command(codec.FT_CMD_BIAS)

    def _on_control(self, sample) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if msg.get("command") == "stop":
            self.stop_requested.set()

    def event(self, event_type: str, **fields) -> None:
        ev = {"schema": "opspace.event/1", "process": "servo", "type": event_type, "cycle": self.k,
              "t_s": self.k * self.run.period_s if self.run.lockstep else time.monotonic() - self.t0, **fields}
        print(f"servo: {event_type} {json.dumps(fields, default=str)}", file=sys.stderr, flush=True)
        if "events" in self._pubs:
            self._pubs["events"].put(json.dumps(ev, default=str).encode())

    # --- one cycle -----------------------------------------------------------------------------

    def step(self, t_sched: float, woke: float) -> Mode:
        """One servo cycle: read, update, SYNC, write. ``t_sched`` is this cycle's SYNC deadline and
        ``woke`` when the cycle started, on the monotonic clock (real time: the pipelined loop wakes
        :attr:`lead_s` before the deadline); in lockstep both are the virtual time.

        Same-cycle (default): SYNC, wait for this SYNC's TPDOs, estimate, law, RPDOs - the torque
        applied at SYNC k+1 comes from the samples of SYNC k. Pipelined (``servo.pipelined``): the
        law on the observer's prediction to this SYNC (from the samples up to SYNC k-1, late ones
        included), computed before the deadline; at it SYNC and RPDOs together; then this SYNC's
        TPDOs correct the observer. One period more latency, and both the wait for the wire and
        the law off the path from the SYNC to its commands (see docs/controller.md)."""
        run, cfg, master, fb = self.run, self.cfg, self.master, self.fb
        self.k += 1
        k = self.k
        self.phases.start()
        fb.reset()
        self._late_taken[:] = False
        master.drain(fb)  # what came after the last cycle's deadline: its late frames, EMCY, heartbeats
        self.phases.mark("drain")
        # when this SYNC goes out (lockstep: one period after the last; real time: at its deadline,
        # or now if that has passed), and so how far the pipelined law predicts
        t_due = t_sched if run.lockstep else max(t_sched, time.monotonic())
        gap = self._since(self.last_sync, t_due)
        pipelined = self.pipelined and predict_across(gap, run.period_s)
        fraction = cfg.pipelined_feedback_timeout_fraction if pipelined else cfg.feedback_timeout_fraction
        deadline = None if run.lockstep else t_sched + fraction * run.period_s
        if self.pipelined and not pipelined:
            self.counters["same_cycle_after_gap"] += 1
        if pipelined:
            if self._pending_record is not None:  # from a same-cycle cycle before this one
                self._record(*self._pending_record)
                self._pending_record = None
            late_q, late = self._take_late()
            self.observer.correct_late(late_q, late)
            self._check_encoders(on_time=False)  # before the law runs on them
            x, v = self.observer.predict(self.next_accel, gap)
            self._set_state(x, v)
            self.law_dt = self._since(self.last_law_t, t_due)
            self.last_law_t = t_due
            # stale: a drive's sample of the last SYNC neither on time nor among the late frames
            if self.counters["cycles"] and (self._unsampled & ~late).any() and self._acting():
                self.counters["stale_feedback_torque"] += 1
            self.phases.mark("estimate")
            self._act(k)
            self._stage()
            self._sleep_until(t_sched)
            # frames of the last SYNC that came during the law, for the observer below: a bus that
            # stamps frames on this host's clock has collect tell them by their stamps (one receive
            # call less a cycle, and at 1 kHz none in two cycles of three)
            if not master.host_clock_timestamps:
                master.drain(fb)
            t_cmd = time.monotonic()
            t_sync = t_sent = self._sync(with_commands=True)  # SYNC and RPDOs at once
            self._written()
            self.background()
            self.phases.mark("overlapped")
            complete = self._collect(deadline)
            self._sense(complete, *self._take_late(), for_next_cycle=True)
            self.phases.mark("estimate")
        else:
            self._sleep_until(t_sched)
            t_sync = self._sync()
            self._overlapped()  # the last cycle's records and background work, while the drives answer
            self.phases.mark("overlapped")
            complete = self._collect(deadline)
            self._sense(complete, *self._take_late(), for_next_cycle=False)
            if not complete and self._acting():
                self.counters["stale_feedback_torque"] += 1
            self.phases.mark("estimate")
            self.law_dt = self.dt
            self.last_law_t = t_sync
            self._act(k)
            self._stage()
            t_cmd = time.monotonic()
            self.master.send_commands()
            t_sent = time.monotonic()
            self._written()
        self._unsampled = ~fb.got_position  # for the next pipelined cycle's stale count
        if k % run.params_every == 0 and not run.lockstep:
            self._publish_joint_state(t_sync)
        self.next_accel = self._model_acceleration()  # for the observer's next prediction
        self.phases.end(k)
        if k % max(1, round(cfg.heartbeat_period_ms * 1e-3 / run.period_s)) == 0:
            master.send_heartbeat()
        self.counters["cycles"] += 1
        # a miss: the commands were not on their way before the next SYNC
        missed = (not run.lockstep) and t_sent > t_sched + run.period_s
        self.counters["deadline_misses"] += int(missed)
        # the cycle's own work up to its commands, without the wait for the SYNC deadline
        compute = t_sent - t_sync if run.lockstep else t_sent - woke - self.phases["ahead"]
        record = (k, t_sched - self.lead_s, woke, t_sync, fb.last_frame_s, t_cmd, compute, self.phases.last_cpu_s, missed,
                  self.coefficient_age_s())
        if pipelined:  # this cycle's state is final now: record it (off the deadline path)
            self._record(*record)
        else:  # recorded next cycle, while the drives answer
            self._pending_record = record
        return self.mode

    def _collect(self, deadline: float | None) -> bool:
        """This SYNC's feedback, until ``deadline`` (lockstep: until it is all in, the F/T sensor's
        sample too if it samples at every SYNC - the trace is then the same every run)."""
        # (not after a cycle whose sample never came: a silent sensor - lost frames, a fault
        # injected - must not cost every cycle the grace; the servo's silence rule handles it)
        grace = LOCKSTEP_FT_GRACE_S if self.run.lockstep and self.ft_silent_cycles == 0 else None
        # lockstep: a drive silent last cycle (its frame dropped) is not waited for again - with no
        # sensor sample to close the answer, each cycle would wait the stall timeout for it
        expect = (self.feedback_missing == 0) if self.run.lockstep and self.feedback_missing.any() else None
        self.before_blocking()
        complete = self.master.collect(self.fb, deadline, self.cfg.lockstep_stall_timeout_s, grace,
                                       sample_closes_answer=self.run.lockstep, expect=expect)
        self.phases.mark("collect")
        return complete

    def _sleep_until(self, t_sync_due: float) -> None:
        """Real time: wait for the SYNC deadline if the cycle's work before it ended early."""
        if not self.run.lockstep:
            wait = t_sync_due - time.monotonic()
            if wait > 0.0:
                self.before_blocking()
                time.sleep(wait)
            self.phases.mark("ahead")

    def before_blocking(self) -> None:
        """The loop is about to block (on the bus, on a deadline): the telemetry worker may take
        the GIL now to send what the cycle queued (:class:`~bus.zenoh_session.AsyncPublisher`)."""
        if self.async_pub is not None:
            self.async_pub.wake()

    def _since(self, t_last: float, t: float) -> float:
        """Time from ``t_last`` to ``t``: the period in lockstep (virtual time) and at the first."""
        return self.run.period_s if self.run.lockstep or math.isnan(t_last) else t - t_last

    def _sync(self, with_commands: bool = False) -> float:
        """Send this cycle's SYNC (``with_commands``: and the staged RPDOs with it); ``self.dt``
        becomes the time since the last one (the observer's step: the period in lockstep; in
        real time what really elapsed)."""
        t_sync = self.master.send_sync(with_commands)
        self.dt = self._since(self.last_sync, t_sync)
        self.last_sync = t_sync
        self.phases.mark("sync")
        return t_sync

    def _check_encoders(self, on_time: bool) -> None:
        """The encoder-jump rule (watch.encoder_jump) on the observer's corrections: the late
        samples applied since the last look, and (``on_time``) this SYNC's."""
        obs, vmax = self.observer, self.cfg.max_joint_speed_rad_s
        late = obs.take_late_errors()
        if self.mode in ENDED or not obs.initialised:
            return
        why = watch.encoder_jump(obs.error_rad, obs.error_over_s, vmax, ENCODER_JUMP_MARGIN_RAD) if on_time else None
        for e, over in late:
            why = why or watch.encoder_jump(e, over, vmax, ENCODER_JUMP_MARGIN_RAD, late=True)
        if why:
            self._fault(why)

    def _acting(self) -> bool:
        return self.mode in ACTING

    def _take_late(self) -> tuple[np.ndarray | None, np.ndarray]:
        """The previous SYNC's TPDO1s that came after its deadline and were not taken yet this
        cycle: counted, their statuswords taken, and returned for the observer as (angles, or
        None when there were none; which drives)."""
        fb = self.fb
        if not fb.late_frames:  # the usual case: none came
            return None, self._no_late
        heard = fb.got_late & ~self._late_taken
        if not heard.any():
            return None, heard
        self._late_taken |= heard
        self.counters["late_feedback_frames"] += int(heard.sum())
        fb.statusword[:] = np.where(fb.got_position | ~heard, fb.statusword, fb.late_statusword)
        return fb.late_position_inc / self.inc_per_rad, heard

    def _set_state(self, q: np.ndarray, qd: np.ndarray) -> None:
        self.q, self.qd = q, qd
        self.products = qd_products(qd)
        self.pose = None  # estimated pose of this cycle, computed once when first needed
        self.ori_err = None

    def _sense(self, complete: bool, late_q: np.ndarray | None, late: np.ndarray, for_next_cycle: bool) -> None:
        """What this SYNC's frames say: faults (EMCY, drive FAULT, silence), the drives' states,
        and the joint state (same-cycle: for this cycle's law; pipelined, ``for_next_cycle``: for
        the records, and for the next law to predict on from the observer). ``late_q``/``late``:
        the last SYNC's late frames not given to the observer yet, applied before this sample."""
        run, cfg, fb = self.run, self.cfg, self.fb
        if run.lockstep and not complete and not fb.answer_closed:  # closed: a lost frame, the rules below
            self._fault("lockstep: feedback did not arrive within the stall timeout")
        if not complete:
            self.counters["feedback_incomplete"] += 1
        self.feedback_missing = watch.feedback_silence(self.feedback_missing, fb.got_position | fb.got_late)
        if self.mode not in ENDED and (why := watch.feedback_loss(self.feedback_missing,
                                                                                      self.loss_fault_cycles)):
            self._fault(why)
        q_meas = fb.position_inc / self.inc_per_rad
        q, qd_obs = self.observer.update(q_meas, fb.got_position, self.next_accel, self.dt, late_q, late)
        self._check_encoders(on_time=True)
        qd = fb.velocity_inc_s / self.inc_per_rad if (cfg.use_drive_velocity and fb.got_velocity.all()) else qd_obs
        if for_next_cycle:
            self.q, self.qd = q, qd  # recorded and published; the next law predicts on from the observer
        else:
            self._set_state(q, qd)
        self.wrench_frames = fb.wrench
        self.ft_silent_cycles = 0 if fb.got_wrench else self.ft_silent_cycles + 1
        if fb.emcy:
            if self.mode not in ENDED and (why := watch.drive_emcy(fb.emcy, self.n)):
                self._fault(why)
            for node, code, what in watch.other_node_emcys(fb.emcy, self.n):  # counted, the first of each said
                self.counters["other_node_emcy"] += 1
                if (node, code) not in self._emcy_said:
                    self._emcy_said.add((node, code))
                    self.event("other_node_emcy", node=node, what=what)
        # the drives' heartbeats, consumed while they are enabled (before: one sent before the NMT
        # start may still be on its way); their silence judged every params period
        if self.mode in (Mode.SETTLING, Mode.RUNNING, Mode.SAFE_HOLD):
            why = watch.heartbeat_state(fb.heartbeats, self.n)
            if why is None and self.k % self.run.params_every == 0:
                why = watch.heartbeat_silence(self._heartbeat_ms, self.master.heartbeat_seen, self.master.cycle,
                                              self.run.period_s, self.cfg.drive_heartbeat_timeout_periods)
            if why:
                self._fault(why)
        key = fb.statusword.tobytes()
        if key != self._statusword_key:  # decoded only when a statusword changed
            self._statusword_key = key
            self._states = [state_of(int(sw)) for sw in fb.statusword]
            self._driven = np.array([s == State.OPERATION_ENABLED for s in self._states])
        if self.mode not in (Mode.FAULT, Mode.DONE, Mode.WAIT_COEFFS, Mode.ENABLING) and \
                (why := watch.drive_in_fault(self._states)):
            self._fault(why)

    def _act(self, k: int) -> None:
        """Coefficients, tasks and the law per mode: this cycle's torques and controlwords."""
        run = self.run
        states = self._states
        # coefficients (lockstep: the parameter level must see this cycle's q before we wait)
        if k % run.params_every == 0 and run.lockstep:
            self._publish_joint_state(k * run.period_s)
        self._select_coefficients()
        self._handle_tasks()
        was_fault = self.mode == Mode.FAULT
        try:
            self._update(states)
        except (ArithmeticError, ValueError) as exc:  # includes numpy's LinAlgError: never a crash
            self._fault(f"control law failed: {exc!r}")
        if self.mode != Mode.FAULT and not np.isfinite(self.tau).all():
            self._fault("non-finite torque from the control law")
        if self.mode == Mode.FAULT and not was_fault:
            self._fault_outputs(states)  # the cycle that detects a fault already sends the quick stop
        self.phases.mark("law")

    def _stage(self) -> None:
        """Encode :meth:`_act`'s commands into the RPDOs (pipelined: before the deadline, so that
        at it only the send is left)."""
        torque_permille = np.where(self.nm_per_permille != 0, self.tau / self.nm_per_permille, 0.0)
        self.master.stage_commands(self.cw, torque_permille)

    def _written(self) -> None:
        """After the RPDOs went out: the torques the drives apply from the next SYNC on."""
        self.phases.mark("send")
        applies = self.tau if self.mode in (Mode.ENABLING, Mode.SETTLING, Mode.RUNNING, Mode.SAFE_HOLD, Mode.STOPPING) \
            and self.cw[0] == CW_ENABLE_OPERATION else np.zeros(self.n)
        self.tau_history = (self.tau_history[1], applies.copy())

    def _publish_joint_state(self, t_s: float) -> None:
        """``t_s``: the sample's time (real time: its SYNC, monotonic; lockstep: virtual)."""
        if "joint_state" in self._pubs and self.observer.initialised:  # never a partial first sample
            k, run = self.k, self.run
            self._pubs["joint_state"].put(messages.JOINT_STATE.encode(
                {"seq": k // run.params_every, "cycle": k, "t_s": t_s,
                 "q_rad": self.q, "qd_rad_s": self.qd, "tau_cmd_Nm": self.tau, "evaluate": 1.0}, self.n))

    def _overlapped(self) -> None:
        """Everything of the last cycle that has no deadline: its records, new coefficients, the
        observer's next model acceleration, full batches. Runs right after SYNC, while the drives
        sample and the feedback is on the wire (time the servo would otherwise spend waiting)."""
        if self._pending_record is not None:
            self._record(*self._pending_record)
            self._pending_record = None
        self.background()

    def _model_acceleration(self) -> np.ndarray | None:
        """The joint acceleration over the coming period, for the observer's next prediction: from
        the model, this cycle's velocity and the torque acting over that period - the command
        sent in the previous cycle (CST applies a command at the SYNC after it was sent). It needs
        this cycle's samples and commands, so it runs at the end of the step, in either order."""
        c = self.current_coeffs
        if c is None or not self.cfg.observer_model_acceleration:
            return None
        # this cycle's measured qd (pipelined: the law's is a prediction); joints not driven: 0
        return model_acceleration(c, self.tau_history[0], self.qd, self.friction.torque(self.qd), self._driven)

    def _wrench(self) -> None:
        """The sensor's last whole sample in N and N m (decoded once per sample: a force task's law
        and the cycle's record both ask for it)."""
        if self.wrench_frames is not None and self.wrench_frames is not self._wrench_decoded:
            self._wrench_decoded = self.wrench_frames
            (fx, tx, fy, ty), b = self.wrench_frames
            fz, tz, self.ft_status, _ = b
            kf, kt = 1.0 / codec.FT_COUNTS_PER_N, 1.0 / codec.FT_COUNTS_PER_NM
            self.wrench_S = np.array([fx * kf, fy * kf, fz * kf, tx * kt, ty * kt, tz * kt])

    # --- coefficients --------------------------------------------------------------------------

    def _select_coefficients(self) -> None:
        run = self.run
        if run.lockstep:
            need = run.params_every * ((self.k - run.coefficient_delay) // run.params_every)
            if need <= 0:
                return
            if need != self.coeff_cycle:
                c = self.coeffs.wait_for(need, self.cfg.lockstep_stall_timeout_s)
                if c is None:
                    self._fault(f"lockstep: coefficients of cycle {need} did not arrive")
                    return
                self._use(c, need, need * run.period_s)
            return
        latest = self.coeffs.latest
        if latest is not None and latest[0] != self.coeff_t:
            self._use(latest[1], -1, latest[0])
            self.coeffs.latency_s["used"].append(time.monotonic() - latest[0])

    @property
    def current_coeffs(self) -> Coefficients | None:
        return None if self.terms is None else self.terms.c

    def _use(self, c: Coefficients, cycle: int, t_eval: float) -> None:
        self.coeff_cycle = cycle
        self.coeff_t = t_eval
        self.op.set(c)
        # real time: formed already, after the SYNC that took the set in (background), off the
        # path from a cycle's start to its SYNC
        self.terms = self._ready if self._ready is not None and self._ready.c is c else LawTerms.of(c)
        self.counters["coefficients_used"] += 1

    def estimated_pose(self) -> tuple[np.ndarray, np.ndarray]:
        if self.pose is None:
            self.pose = self.op.pose(self.q)
        return self.pose

    def coefficient_age_s(self) -> float:
        if self.current_coeffs is None:
            return math.nan
        if self.run.lockstep:
            return (self.k - self.coeff_cycle) * self.run.period_s
        return time.monotonic() - self.coeff_t

    # --- tasks ---------------------------------------------------------------------------------

    def _plan_scenario(self, p: np.ndarray, R: np.ndarray, q: np.ndarray) -> None:
        """Runs in a worker thread while the loop keeps the drives disabled, one FIFO priority below
        the loop: at normal priority any other process could preempt it while it holds the GIL,
        the loop waiting for the GIL meanwhile (at 1 kHz: 1-4 ms late wake-ups, a dozen missed
        deadlines in the first 0.1 s of every run). Its IK is paced (``Planner.pace``); a minute
        of Cartesian tasks validates in ~2 ms."""
        just_below_the_loop()
        self.hold_ref = still(p, R)
        sc = self.run.scenario
        try:
            segments = [] if sc is None else plan_all(sc.tasks, p, R, q, self.limits, self.planner, self.run.period_s)
        except TaskRejected as exc:
            segments = []
            self.result["rejections"].append(str(exc))
            self.event("task_rejected", message=str(exc))
        self.seq = TaskSequence(self.hold_ref, segments)

    def _handle_tasks(self) -> None:
        """Live tasks (controller/servo/live.py): this cycle's replies, said and counted."""
        for reply in self.live.poll(self.mode, self.seq, self.q):
            if not reply["accepted"]:
                self.result["rejections"].append(reply["message"])
            if "task_reply" in self._pubs:
                self._pubs["task_reply"].put(json.dumps(reply).encode())
            self.event("task_reply", **reply)

    # --- the law, per mode ---------------------------------------------------------------------

    def _update(self, states: list[State]) -> None:
        cfg = self.cfg
        c = self.current_coeffs
        mode = self.mode
        if self.stop_requested.is_set() and mode in STOPPABLE:
            self._enter_stopping()
            mode = self.mode
        if mode == Mode.WAIT_COEFFS:
            self.cw[:] = CW_SHUTDOWN
            self.tau[:] = 0.0
            if self.stop_requested.is_set():
                self.mode = Mode.DONE
            elif c is None and not self.run.lockstep and time.monotonic() - self.t0 > cfg.start_timeout_s:
                self._fault(f"no coefficients {cfg.start_timeout_s:g} s after the start: " + (
                    "the joint state is published; is the parameter level running, on the same zenoh?"
                    if self.observer.initialised else
                    "no whole feedback sample from the drives yet, so no joint state was published"))
            elif c is not None and self.observer.initialised and self._planner_thread is None \
                    and np.abs(self.q - c.q).max() < START_COEFFICIENT_TOLERANCE_RAD:
                # the estimator extrapolates from q_k: plan from coefficients evaluated where the
                # arm is (a start-up sample with frames missing may have been evaluated elsewhere)
                # planning and validating a scenario takes tens of ms: in real time never inside a
                # cycle (a worker thread); in lockstep inline (no deadlines, and the cycle count
                # must not depend on how long the host took)
                p, R = self.estimated_pose()
                self._planner_thread = threading.Thread(target=self._plan_scenario, args=(p, R, self.q.copy()),
                                                        daemon=True, name="planner")
                self._planner_thread.start()
                if self.run.lockstep:
                    self._planner_thread.join()
            elif self._planner_thread is not None and not self._planner_thread.is_alive():
                if self.result["rejections"]:
                    self._fault(f"scenario rejected: {self.result['rejections'][0]}")
                else:
                    self.mode = Mode.ENABLING
                    self.enable_cycles, self.fault_resets = 0, {}
                    self.event("enabling")
            return
        if mode in ENDED:
            self._fault_outputs(states)
            return
        speed = np.abs(self.qd).max()
        if not math.isfinite(speed) or not np.isfinite(self.q).all():
            self._fault("non-finite joint state")
            return
        if speed > cfg.max_joint_speed_rad_s:
            j = int(np.argmax(np.abs(self.qd)))
            self._fault(f"joint {j + 1} velocity estimate {self.qd[j]:.2f} rad/s beyond the plausible "
                        f"{cfg.max_joint_speed_rad_s} rad/s")
            return
        if not self.run.lockstep and mode in (Mode.RUNNING, Mode.SETTLING, Mode.SAFE_HOLD) \
                and self.coefficient_age_s() > cfg.coefficient_max_age_s:
            if mode != Mode.SAFE_HOLD:
                self.safe_from = mode
                self.hold_q = self.q.copy()
                self.mode = mode = Mode.SAFE_HOLD
                self.event("safe_hold", coefficient_age_s=self.coefficient_age_s())
        elif mode == Mode.SAFE_HOLD:
            self.mode = mode = self.safe_from
            self.event("resume", coefficient_age_s=self.coefficient_age_s())
            if self.force is not None:  # the joint hold let the force drift: ramp back from it
                self.force.ramp_from_measured()
        if mode == Mode.ENABLING:
            self.enable_cycles += 1
            step = modes.enabling(states, self.enable_cycles, self.fault_resets, self.run.period_s,
                                  cfg.enable_timeout_s)
            for j in step.fault_resets:
                self.event("fault_reset", drive=j + 1)
            if step.fault:
                self._fault(step.fault)
                return
            self.cw[:] = step.controlwords
            self.tau = self._opspace(self.hold_ref, 6, cfg.gains, None)
            if step.enabled:
                self.mode = Mode.SETTLING
                self.settle = 0
                self.event("enabled")
            return
        self.cw[:] = CW_ENABLE_OPERATION
        if mode == Mode.SAFE_HOLD:
            self.counters["safe_hold_cycles"] += 1
            e = self.hold_q - self.q
            self.tau = c.A @ (cfg.safe_hold_kp * e - cfg.safe_hold_kv * self.qd) + c.g
        elif mode == Mode.SETTLING:
            self.tau = self._opspace(self.hold_ref, 6, cfg.gains, None)
            self.settle += 1
            if self.settle >= cfg.settle_cycles:
                self.mode = Mode.RUNNING
                self.seq.restart()
                self._segment_started()
        elif mode == Mode.RUNNING:
            self.tau = self._running()
        elif mode == Mode.STOPPING:
            self.stop_cycles += 1
            if self.shutdown_cycles == 0:
                self.tau = self._opspace(self.hold_ref, 6, cfg.gains, None)
                if not modes.stop_holding(self.stop_cycles, self.qd, self.run.period_s, cfg.stop_timeout_s):
                    self.shutdown_cycles = 1
            if self.shutdown_cycles:
                # one way: once shut down, never re-enable (the unbraked wrist moving as its torque
                # goes off must not read as "not still" and send 0x0F again)
                self.cw[:] = CW_SHUTDOWN  # torque off, brakes on
                self.tau[:] = 0.0
                done, why = modes.shutdown_done(states, self.shutdown_cycles)
                if done:
                    self.mode = Mode.DONE
                    self.event("stopped")
                elif why:
                    self._fault(why)
                self.shutdown_cycles += 1
        self.tau, sat = saturate(self.tau, self.torque_limit)
        if sat:
            self.counters["torque_saturated"] += 1
        self.saturated = sat

    def _segment_started(self) -> None:
        seg = self.seq.current
        if seg is not None:
            self.event("segment_start", segment=self.seq.index, name=seg.name, kind=seg.spec.kind, duration_s=seg.duration)
            if seg.joint_space or seg.spec.controller == "joint_pd":
                self.seq.absolute()
            if seg.spec.kind == "joint_goto":
                # from where the arm is (the plan's q0 is its estimate of that): never a step in q
                try:
                    rebase_joint_goto(seg, self.q, self.limits)
                except TaskRejected as exc:
                    self._fault(str(exc))

    def _running(self) -> np.ndarray:
        cfg = self.cfg
        seq = self.seq
        while (seg := seq.expired()) is not None:
            self.event("segment_end", segment=seq.index, name=seg.name)
            nxt = seq.following
            if seg.force is not None and self.force is not None and self.force.phase == ForcePhase.APPROACH \
                    and (nxt is None or nxt.force is None or nxt.slides):
                # only another press may go on approaching: a slide needs the surface, and after
                # the force tasks the references would follow the tool into the void
                self._fault(f"force task {seg.name} ended without contact"
                            + (f"; {nxt.name} slides along a surface it has not found" if nxt is not None and nxt.slides else ""))
                return np.zeros(self.n)
            if seg.force is not None:  # the frame the tool's contact leaves for what follows
                p, R = self.estimated_pose()
                if seg.force.align and (nxt is None or nxt.force is None or not nxt.force.align):
                    seq.keep_alignment(seg, R)
                if nxt is None or nxt.force is None:
                    seq.leave_force(seg, p)
                    self.force = None
                    self.force_cmd = None
            seq.advance()
            self._segment_started()
        seg = seq.current
        if seg is None:
            if self.run.scenario is not None and not self.stop_requested.is_set():
                self.stop_requested.set()  # scenario done
            return self._opspace(seq.final_ref, 6, cfg.gains, None)
        t = seq.tick(self.law_dt)  # the task clock follows the states the law runs on (their SYNCs)
        gains = cfg.gains if seg.spec.kvq is None else Gains(**{**cfg.gains.__dict__, "kvq": seg.spec.kvq})
        kick = None
        if seg.spec.perturb_qd_rad_s is not None and t < 0.1:
            kick = np.asarray(seg.spec.perturb_qd_rad_s, float) / 0.1  # joint acceleration for 0.1 s
        if seg.joint_space or seg.spec.controller == "joint_pd":
            q_d, qd_d, qdd_d = seg.joint_reference(t)
            if seg.joint_space:  # the pose of the joint reference (the estimator's, at q_d)
                p_d, R_d = self.op.pose_of(q_d)
                self.ref_now = still(p_d, R_d)
            else:  # the baseline tracks the Cartesian task's reference
                self.ref_now = seg.reference(t)
            c = self.current_coeffs
            if seg.spec.controller == "joint_pd":
                tau = joint_pd_gravity(c.g, self.q, self.qd, q_d, qd_d, np.array(cfg.joint_pd_kp_Nm_rad),
                                       np.array(cfg.joint_pd_kd_Nms_rad))
            else:
                tau = joint_computed_torque(c.A, c.Bj, c.Cj, c.g, self.q, self.qd, q_d, qd_d, qdd_d, gains)
            return tau + self._friction(qd_d)
        ref = seq.shifted(seg.reference(t))
        if seg.force is not None:
            return self._force(seg, ref, gains)
        return self._opspace(ref, seg.m, gains, kick)

    def _friction(self, qd_desired: np.ndarray) -> np.ndarray:
        mode = self.cfg.friction_compensation
        if mode == "off":
            return np.zeros(self.n)
        return self.friction.torque(qd_desired if mode == "desired" else self.qd)

    def _force(self, seg: Segment, ref: Reference, gains: Gains) -> np.ndarray:
        """A force segment: the force-controlled direction from the wrist sensor's last sample
        (controller/servo/force.py), motion across it and the orientation from the reference."""
        cfg = self.cfg
        if self.force is None:
            self.force = ForceControl(seg.force, self.force_gains)
        elif self.force.spec is not seg.force:
            self.force.retarget(seg.force)  # planning made sure it is along the same direction
        if self.ft_silent_cycles:
            self.counters["ft_stale_cycles"] += 1  # the last sample held (and counted)
        self._wrench()
        if why := sensor_fault(self.ft_silent_cycles, self.run.period_s, cfg.ft_silence_fault_s, self.wrench_S,
                               self.ft_status):
            self._fault(why)
            return np.zeros(self.n)
        p, R = self.estimated_pose()
        made, lost = self.force.contacts_made, self.force.contacts_lost
        R_TS, p_TS = self.X_TS
        R_WS = R @ R_TS
        moment = applied_moment_W(self.wrench_S, R_WS, R @ p_TS) if seg.force.align else None
        cmd = self.force.step(applied_force_W(self.wrench_S, R_WS), p, self.law_dt, moment)
        if self.force.no_contact:
            self._fault(f"force task {seg.name}: no contact within approach_limit_m = {seg.force.approach_limit_m} m")
            return np.zeros(self.n)
        if self.force.contacts_made != made:
            self.counters["contacts_made"] += 1
            self.event("contact", segment=self.seq.index, force_N=round(self.force.f_contact, 3))
        if self.force.contacts_lost != lost:
            self.counters["contacts_lost"] += 1
            self.event("contact_lost", segment=self.seq.index)
        if seg.force.comply and self.force.engaged:
            if why := compliance_fault(seg.name, p, ref.p_m, seg.force.n, cfg.max_comply_m):
                self._fault(why)
                return np.zeros(self.n)
            self.seq.complied()
        if seg.force.align and (why := alignment_fault(seg.name, R, ref.R, cfg.max_align_angle_deg)):
            self._fault(why)
            return np.zeros(self.n)
        self.force_cmd = cmd
        return self._opspace(ref, 6, gains, None, cmd)

    def _opspace(self, ref: Reference, m: int, gains: Gains, posture_kick, force: ForceCommand | None = None) -> np.ndarray:
        """eq. 32 for a motion task (``force`` None: Omega = I) or a force task (Omega of its
        force direction; ``force`` this cycle's terms)."""
        c = self.current_coeffs
        self.ref_now = ref
        p, R = self.estimated_pose()
        d = p - ref.p_m
        if force is not None:  # the position along the force direction is the force's to decide
            n = self.force.spec.n
            d = d - float(d @ n) * n
        # complying, across it too (bounded by servo.max_comply_m in _force instead)
        free = force is not None and self.force.spec.comply and self.force.engaged
        err = 0.0 if free else math.sqrt(float(d @ d))
        if self.mode == Mode.RUNNING and err > self.cfg.max_following_error_m:
            self._fault(f"following error {1e3 * err:.1f} mm beyond {1e3 * self.cfg.max_following_error_m:.1f} mm")
        v, w = self.op.twist(self.qd)
        self.ori_err = orientation_error(R, ref.R)
        f_m = motion_command(p, R, v, w, ref, gains, m, self.ori_err)
        J6 = self.op.J  # J(q_k), or J(q) to first order with the second-order estimator
        if m == 6:
            J, Lam, B, C = J6, c.Lambda6, c.B6, c.C6
            xdot = np.concatenate([v, w])
            xd_des = np.concatenate([ref.v_m_s, ref.w_rad_s])
        else:
            J, Lam, B, C = J6[:3], c.Lambda3, c.B3, c.C3
            xdot = v
            xd_des = ref.v_m_s
        if posture_kick is None and force is None and not self.op.second_order:
            tau = self.terms.laws[m].torque(self.qd, xdot, f_m, gains.kvq, self.products)
        else:
            g = c.g + c.dg @ (self.q - c.q) if self.op.second_order and c.dg is not None else c.g
            tm = self._motion[m] if force is None else self.force.tm
            tau = unified_torque(J, Lam, c.A, B, C, g, self.qd, xdot, f_m, gains, tm,
                                 f_a=None if force is None else force.f_a, posture=posture_kick, A_inv=c.A_inv,
                                 products=self.products, xdot_f=None if force is None else force.xdot_f_des)
        # friction feedforward at the joint velocity the reference asks for
        if force is not None:  # and at the approach velocity of a guarded move
            xd_des = xd_des + force.xdot_f_des
        qd_des = self.terms.qd_per_xd[m] @ xd_des
        return tau + self._friction(qd_des)

    def _enter_stopping(self) -> None:
        if self.mode in (Mode.WAIT_COEFFS,):
            self.mode = Mode.DONE
            return
        if self.current_coeffs is not None and self.observer.initialised:
            p, R = self.estimated_pose()
            self.hold_ref = still(p, R)
        self.mode = Mode.STOPPING
        self.stop_cycles = self.shutdown_cycles = 0
        self.event("stopping")

    def _fault_outputs(self, states: list[State]) -> None:
        """No torque from the law. DONE: shutdown. FAULT: the CiA 402 fault reaction
        (:func:`~controller.servo.modes.fault_reaction`) until the drives say they are safe
        (:attr:`drives_safe`)."""
        self.tau[:] = 0.0
        if self.mode != Mode.FAULT:
            self.cw[:] = CW_SHUTDOWN
            return
        self.fault_cycles += 1
        self.cw[:] = modes.fault_reaction(self.fault_cycles, self.qd, self.run.period_s)
        self.drive_states = list(states)

    @property
    def drives_safe(self) -> bool:
        """No drive enabled or braking any more (after a fault, or at the end)."""
        return not any(s in LIVE for s in self.drive_states)

    def _fault(self, why: str) -> None:
        if self.mode == Mode.FAULT:
            return
        self.mode = Mode.FAULT
        self.fault_cycles = 0
        self.result["ok"] = False
        self.result["faults"].append({"cycle": self.k, "reason": why})
        self.event("fault", reason=why)

    # --- records -------------------------------------------------------------------------------

    def _record(self, k, t_sched, woke, t_sync, t_fb, t_cmd, compute, cpu, missed, age) -> None:
        """Cycle ``k``'s timing and task record (written during the next cycle's feedback wait,
        from state that the next cycle has not touched yet)."""
        run = self.run
        tm = self.records.timing
        i = tm.i
        lock = run.lockstep
        tm.cols["cycle"][i] = k
        tm.cols["scheduled_s"][i] = t_sched - self.t0
        tm.cols["woke_s"][i] = woke - self.t0
        tm.cols["period_s"][i] = (woke - self.last_woke) if not math.isnan(self.last_woke) else run.period_s
        tm.cols["compute_s"][i] = compute
        tm.cols["cpu_s"][i] = cpu
        tm.cols["feedback_latency_s"][i] = (t_fb - t_sync) if not math.isnan(t_fb) else math.nan
        tm.cols["command_latency_s"][i] = t_cmd - t_sync
        tm.cols["coeff_age_s"][i] = age
        tm.cols["deadline_missed"][i] = float(missed)
        tm.advance()
        self.last_woke = woke
        ts = self.records.tasks
        j = ts.i
        ref = self.ref_now
        ts.cols["cycle"][j] = k
        ts.cols["t_s"][j] = k * run.period_s if lock else t_sync - self.t0
        ts.cols["segment"][j] = self.seq.index if self.mode == Mode.RUNNING else -1
        ts.cols["mode"][j] = self.mode.value
        ts.cols["saturated"][j] = float(self.saturated)
        ts.cols["coeff_age_cycles"][j] = age / run.period_s if math.isfinite(age) else -1
        if self.current_coeffs is not None and ref is not None:
            p, R = self.estimated_pose()
            ts.cols["p_des_m"][j] = ref.p_m
            ts.cols["r_des"][j] = log_so3(ref.R)
            ts.cols["p_m"][j] = p
            ts.cols["ori_err_rad"][j] = self.ori_err if self.ori_err is not None else orientation_error(R, ref.R)
        else:
            ts.cols["p_des_m"][j] = ts.cols["r_des"][j] = ts.cols["p_m"][j] = ts.cols["ori_err_rad"][j] = 0.0
        ts.cols["q_rad"][j] = self.q
        ts.cols["tau_Nm"][j] = self.tau
        self._wrench()
        ts.cols["wrench_S"][j] = self.wrench_S
        fc = self.force_cmd if self.mode == Mode.RUNNING else None
        ts.cols["f_des_W"][j] = fc.f_ref_W if fc is not None else 0.0
        ts.cols["force_phase"][j] = float(fc.phase if fc is not None else ForcePhase.NONE)
        ts.advance()

    def background(self) -> None:
        """Work that has no deadline: decode new coefficients, ship full record batches (same-cycle:
        while the drives answer; pipelined: after the commands went out)."""
        self.coeffs.process(None if self.run.lockstep else CoefficientInbox.PER_CYCLE)
        latest = self.coeffs.latest  # (lockstep uses the set of cycle k - d instead, see _select_coefficients)
        if not self.run.lockstep and latest is not None and (self._ready is None or self._ready.c is not latest[1]):
            self._ready = LawTerms.of(latest[1])  # for the cycle that will use the set
        self.records.ship(self._put_record if self._pubs else None)

    def _put_record(self, topic: str, payload: bytes) -> None:
        self._pubs[topic].put(payload)

    def finish(self) -> dict:
        if self._pending_record is not None:
            self._record(*self._pending_record)
        self.coeffs.process()
        self.records.ship(self._put_record if self._pubs else None, everything=True)
        out = dict(self.result)
        out.update(t0_monotonic_s=None if self.run.lockstep else self.t0,  # timing.npz times are from here
                   lead_s=self.lead_s,  # a cycle starts this long before its SYNC deadline (scheduled_s)
                   counters=dict(self.counters), master=dict(self.master.counters),
                   coefficients={"received": self.coeffs.received, "rejected": dict(self.coeffs.rejected),
                                 "dropped": self.coeffs.dropped,
                                 "latency_ms": None if self.run.lockstep else
                                 {k: v.summary_ms() for k, v in self.coeffs.latency_s.items()}},
                   slowest_cycles=self.phases.slowest(), phase_us=self.phases.percentiles_us(),
                   mode=self.mode.name, segments=[{"index": s.index, "name": s.name, "kind": s.spec.kind,
                                                    "duration_s": s.duration} for s in self.seq.segments])
        if self.session is not None:
            out["zenoh"] = links(self.session)
        if self.seq.pending and self.mode != Mode.FAULT and self.run.scenario:
            out["ok"] = False
            out.setdefault("faults", []).append({"cycle": self.k, "reason": "stopped before the scenario ended"})
        return out

"""The emulated CAN nodes: six CiA 402 drives and the wrist F/T sensor behind one bus handle.

This is the only module of the emulator that touches python-can. It turns received frames into
inputs of the drives, the sensor and the dictionaries, advances the arm in fixed physics steps,
and queues every answer on the modelled wire (:mod:`plant_emulator.wire`), sending it when it
would have finished on a real bus.

Inputs:  NMT (0x000), SYNC (0x080), RPDO1 (0x201-0x206), F/T command (0x207), SDO requests
         (0x601-0x607), the master's heartbeat (0x77F). The process sets these as the bus's
         acceptance filters (:func:`bus.ids.slave_acceptance`); anything else that reaches the
         node (another bus's filters, a test) is counted and ignored.
Outputs: boot-up and heartbeats (0x701-0x707), TPDO1/TPDO2 of each drive at SYNC, the sensor's
         two frames (0x187, 0x287), EMCY (0x081-0x087), SDO answers (0x581-0x587).

Before its first input the emulator has booted (boot-up frames sent), every node is NMT
pre-operational, every drive "switch on disabled" with brakes engaged, and the arm rests at
its initial configuration under the brakes (the unbraked wrist sags under gravity).

Every received frame is counted once in exactly one of: ``rx_<kind>`` (used), ``rx_malformed``
(a frame we consume with the wrong length or content: answered with EMCY 0x8210 for a PDO, as
a drive does), ``rx_not_for_us`` (other ids, remote, error and FD-on-classic frames) or
``rx_dropped_injected`` (fault injection). ``rx_frames`` is their sum.
"""

from __future__ import annotations

import math
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np
import pinocchio as pin

from bus import codec, ids
from bus.canmsg import data_frame
from bus.cia402 import (
    EMCY_BUS_OFF_RECOVERED, EMCY_COMMUNICATION, EMCY_PDO_LENGTH, ERR_REG_COMMUNICATION, ERR_REG_GENERIC, State,
    emcy_manufacturer,
)
from bus.errors import DecodeError
from bus.timing import BusTiming
from plant_emulator.config import PlantConfig
from plant_emulator.dictionary import DriveDictionary, SensorDictionary, WireAdapter
from tests.oracles.plant.drive import Drive, DriveParams, EmcyRecord
from tests.oracles.plant.dynamics import ArmDynamics, ArmState
from tests.oracles.plant.environment import ContactModel, sensor_wrench_S
from tests.oracles.plant.faults import FaultEvent, FaultInjector
from tests.oracles.plant.ft_sensor import FtSensor
from tests.oracles.plant.wire import PeriodLoad, Wire
from robots.description import FT_SENSOR_FRAME, RobotDescription

_all = np.logical_and.reduce  # without ndarray.all's Python wrapper: ~1 us less, at every physics step
_CONSUMED = ("NMT", "SYNC", "RPDO1", "FT_CMD", "SDO_RX", "MASTER_HEARTBEAT")
_RX_COUNTER = {kind: f"rx_{kind}" for kind in _CONSUMED}
_TX_KIND: dict[int, str] = {}  # COB-ID -> the fault injector's frame kind (PlantNode._tx_kind)


@dataclass
class Sinks:
    """Where the node reports (the process wires these to zenoh; tests to lists)."""

    truth: Callable[[dict], None] = lambda values: None
    bus_load: Callable[[PeriodLoad, int], None] = lambda load, sync_count: None
    event: Callable[[dict], None] = lambda event: None


@dataclass
class Counters:
    values: dict[str, int] = field(default_factory=dict)

    def inc(self, key: str, by: int = 1) -> None:
        self.values[key] = self.values.get(key, 0) + by


class PlantNode:
    def __init__(self, cfg: PlantConfig, robot: RobotDescription, bus: can.BusABC, timing: BusTiming,
                 sync_period_s: float, lockstep: bool, sinks: Sinks | None = None) -> None:
        self.cfg = cfg
        self.robot = robot
        self.bus = bus
        self._send_burst = getattr(bus, "send_burst", None)
        self.lockstep = lockstep
        self.sync_period_s = sync_period_s
        self.sinks = sinks or Sinks()
        self.counters = Counters()
        self._kinds: dict[int, str | None] = {}  # COB-ID -> what it is to this node (see _kind)
        n = robot.nq
        self.arm = ArmDynamics(robot, cfg.friction, cfg.brakes, cfg.hard_stops)
        q0 = robot.configuration(cfg.initial_q) if isinstance(cfg.initial_q, str) else np.array(cfg.initial_q, float)
        self.state = ArmState.at_rest(q0)
        # a whole number of physics steps per SYNC period: step = period / round(period / physics_dt_s)
        self.dt = sync_period_s / max(1, round(sync_period_s / cfg.physics_dt_s))
        self.alpha = 1.0 - math.exp(-self.dt / cfg.drive.current_loop_tau_s) if cfg.drive.current_loop_tau_s > 0 else 1.0
        self.adapter_queue: list[tuple[int, bytes]] = []
        self.wire = Wire(timing, feedback_ids=frozenset(base + i for base in (ids.TPDO1_BASE, ids.TPDO2_BASE)
                                                      for i in (*ids.DRIVE_NODES, ids.FT_NODE)))
        adapter = WireAdapter(lambda cid, data: self.adapter_queue.append((cid, data)))
        self.drives: list[Drive] = []
        self.dictionaries: list[DriveDictionary] = []
        d = robot.drives
        cpr = cfg.drive.encoder_cpr or tuple(d.encoder_cpr)
        for j, node_id in enumerate(ids.DRIVE_NODES[:n]):
            peak = d.torque_limit_Nm[j]
            rated_mNm = round(cfg.drive.rated_torque_fraction * peak / abs(d.gear_ratio[j]) * 1000.0)
            max_permille = round(1000.0 * peak / (rated_mNm * 1e-3 * abs(d.gear_ratio[j])))
            inc_per_rad = d.gear_ratio[j] * cpr[j] / (2 * math.pi)
            lim = sorted((int(robot.q_min_rad[j] * inc_per_rad), int(robot.q_max_rad[j] * inc_per_rad)))
            params = DriveParams(
                node=node_id, gear_ratio=float(d.gear_ratio[j]), encoder_cpr=int(cpr[j]), rated_torque_mNm=rated_mNm,
                max_torque_permille=max_permille, current_loop_tau_s=cfg.drive.current_loop_tau_s,
                rpdo_watchdog_periods=cfg.drive.rpdo_watchdog_periods, sync_timeout_s=cfg.drive.sync_timeout_s,
                quick_stop_option=cfg.drive.quick_stop_option,
                quick_stop_damping_Nms=cfg.drive.quick_stop_damping_Nms[j] if j < len(cfg.drive.quick_stop_damping_Nms) else 1.0,
                over_torque_fault=cfg.drive.over_torque_fault,
                position_limit_inc=(lim[0], lim[1]) if cfg.drive.position_limit_fault else None,
                has_brake=bool(self.arm.has_brake[j]),
            )
            drive = Drive(params, heartbeat_producer_ms=cfg.drive.heartbeat_producer_ms)
            self.drives.append(drive)
            self.dictionaries.append(DriveDictionary(drive, adapter, (lim[0], lim[1])))
        self.ft = FtSensor(cfg.ft_sensor, cfg.seed)
        self.ft_nmt = ids.NmtState.PRE_OPERATIONAL
        self.ft_heartbeat_ms = cfg.drive.heartbeat_producer_ms
        self.ft_every_sync = cfg.ft_sensor.trigger == "sync"  # 0x1800:2, which the dictionary sets
        self.ft_dict = SensorDictionary(ids.FT_NODE, adapter, lambda: (self.ft.last_counts, self.ft.status, self.ft.sample),
                                        self._ft_command, self, cfg.ft_sensor.cutoff_hz) if cfg.ft_sensor.enabled else None
        self._node_ids = tuple(dr.p.node for dr in self.drives) + ((ids.FT_NODE,) if self.ft_dict else ())
        self.faults = FaultInjector(cfg.faults, cfg.seed, self._on_fault_event)
        self.fault_log: list[FaultEvent] = []
        self.emcy_log: list[EmcyRecord] = []
        self.sync_count = 0
        self.last_sync_s: float | None = None
        self.next_heartbeat_s: dict[int, float] = {}
        # lower bounds of the next heartbeat due and the next consumer timeout (-inf: look again);
        # advance() runs for every frame and every wake-up, and scanning the nodes each time was
        # the emulator's largest single cost
        self._heartbeat_due_s = -math.inf
        self._consumer_trip_s = -math.inf
        self.f_ext_W = np.zeros(6)
        self.contact = ContactModel(cfg.contacts, cfg.tool_face_radius_m)
        self._clearance_m = 0.0  # how far the tool is surely clear of every plane (0: evaluate)
        # a bound on any contact point's travel in one physics step per rad/s of sum |qd|: 1.5x the
        # farthest it can be from a joint axis (the chain's length and the face's radius), times dt
        self._travel_m_per_rad_s = 1.5 * self.dt * (self.arm.chain_length_m + cfg.tool_face_radius_m)
        self.wrench_S = np.zeros(6)
        self.tau_motor = np.zeros(n)
        self.ft_payload = cfg.payload_kg
        self.ft_frame = robot.frame_id(FT_SENSOR_FRAME)
        self.bus_off = False
        self._reported_internal: set[str] = set()
        self._states: tuple = ()
        self.pending_truth: dict | None = None
        self.pending_ft: tuple | None = None
        self._inc_per_rad = np.array([dr.p.increments_per_rad for dr in self.drives])
        self._qs_damping = np.array([dr.p.quick_stop_damping_Nms for dr in self.drives])
        limits = [dr.p.position_limit_inc for dr in self.drives]
        self._limit_check = (np.array([min(l) for l in limits]), np.array([max(l) for l in limits])) \
            if all(l is not None for l in limits) else None
        self._inside_mid, self._inside_half = self._inside_box()
        self._inside_mid_l, self._inside_half_l = self._inside_mid.tolist(), self._inside_half.tolist()
        self.refresh_drives()

    def _inside_box(self) -> tuple[np.ndarray, np.ndarray]:
        """Centre and half-width of the joint box strictly inside both the hard stops and the
        drives' position limits (1e-9 rad in). An arm inside it needs neither the stop torques
        nor the exact limit test (increments against the limits), and one test of all six costs
        a fifth of those two: it runs at every physics step."""
        lo, hi = self.robot.q_min_rad.astype(float), self.robot.q_max_rad.astype(float)
        if self._limit_check is not None:
            a, b = self._limit_check[0] / self._inc_per_rad, self._limit_check[1] / self._inc_per_rad
            lo, hi = np.maximum(lo, np.minimum(a, b)), np.minimum(hi, np.maximum(a, b))
        lo, hi = lo + 1e-9, hi - 1e-9
        return (lo + hi) / 2.0, (hi - lo) / 2.0

    # --- time ------------------------------------------------------------------------------------

    @property
    def t(self) -> float:
        return self.state.t_s

    def boot(self) -> None:
        """Power-on: every node sends its boot-up frame and enters NMT pre-operational."""
        for nid in self.node_ids():
            self._queue(self.t, ids.cob_id(ids.Function.HEARTBEAT, nid), codec.encode_heartbeat(ids.NmtState.BOOTUP))
            self.next_heartbeat_s[nid] = self.t
        self.refresh_drives()

    def node_ids(self) -> list[int]:
        return list(self._node_ids)

    def advance(self, t_target_s: float) -> None:
        """Integrate the arm in fixed steps up to ``t_target_s`` (physics time).

        The drives' power stages (current-loop lag, quick-stop braking, torque off) are integrated
        for all joints at once every step. Everything that changes a drive's behaviour happens at a
        known physics time - a SYNC watchdog deadline, a timed fault, a bus-off edge - so the step
        loop only stops for those (at the step where they fall). Heartbeats and the heartbeat
        consumer are handled once per call, at their exact due times."""
        dt = self.dt
        st = self.state
        while st.t_s + 0.5 * dt <= t_target_s:
            if self._free() and self._free_steps(t_target_s):
                continue
            t = st.t_s
            if t >= self._next_event_s:
                self._timed_events(t)
            tau = self.tau_motor
            cmd = self._cmd
            if self._any_quick_stop:
                brake = np.clip(-self._qs_damping * st.qd_rad_s, -self._peak, self._peak)
                cmd = np.where(self._quick_stop, brake, cmd)
            tau += self.alpha * (cmd - tau)
            if self._any_power_off:
                tau[self._power_off] = 0.0
            inside = bool(_all(np.abs(st.q_rad - self._inside_mid) < self._inside_half))
            if not inside and self._limit_check is not None:
                inc = st.q_rad * self._inc_per_rad
                out = self._enabled & ((inc < self._limit_check[0]) | (inc > self._limit_check[1]))
                if out.any():
                    self._watchdog(t)
            if self.cfg.contacts:
                self._contact_step()
            self.arm.step(st, tau, dt, inside_stops=inside)
        self._heartbeats(st.t_s)
        self._heartbeat_consumers(st.t_s)
        if self._any_quick_stop:
            changed = False
            for j, dr in enumerate(self.drives):
                before = dr.state
                dr.quick_stop_done(st.qd_rad_s[j])
                changed |= dr.state != before
            if changed:
                self.refresh_drives()

    def _free(self) -> bool:
        """Free motion: no quick stop, every power stage on, no contact model, no brake closed."""
        return not (self._any_quick_stop or self._any_power_off or self.cfg.contacts or self.arm.brakes_closed)

    def _free_steps(self, t_target_s: float) -> int:
        """The steps of :meth:`advance` in free motion, in Python floats: the same arithmetic as
        the general step without its ~15 numpy calls on six numbers (the parts alone: ~21 -> ~10
        us a step, four steps a SYNC at 1 kHz; the node logic at 1 kHz, ``opspace bench plant``'s
        in-process figure, 162-315 -> 152-262 us a SYNC, median 189 -> 159, eight interleaved
        runs each). ``math.tanh`` against numpy's moves the true state in the last bit only.
        Stops, before its step, at a timed event or as the arm leaves the box inside the joint
        limits: the general step takes it from there. Returns the steps taken."""
        dt, st, arm, a = self.dt, self.state, self.arm, self.alpha
        tau, cmd = self.tau_motor.tolist(), self._cmd.tolist()
        mid, half = self._inside_mid_l, self._inside_half_l
        steps = 0
        while st.t_s + 0.5 * dt <= t_target_s and st.t_s < self._next_event_s:
            if not all(abs(x - m) < h for x, m, h in zip(st.q_rad.tolist(), mid, half)):
                break
            tau = [x + a * (c - x) for x, c in zip(tau, cmd)]
            friction = arm.friction_floats(st.qd_rad_s.tolist())
            arm.integrate(st, [x + f for x, f in zip(tau, friction)], dt)
            steps += 1
        self.tau_motor[:] = tau
        return steps

    def _contact_step(self) -> None:
        """The environment's wrench at this step's start. While the tool is provably clear of
        every plane - its clearance at the last evaluation, less a bound on how far any of its
        points has moved since (the chain's length times sum |qd| per step, 1.5x, and 1 mm) - the
        wrench is exactly zero and the kinematics are not evaluated: they were ~30 us a step, at
        8 steps a SYNC at 500 Hz, in every scenario with a contact plane."""
        st = self.state
        if self._clearance_m > 0.0:
            self._clearance_m -= self._travel_m_per_rad_s * float(np.abs(st.qd_rad_s).sum())
            if self._clearance_m > 0.0:
                return  # f_ext_W is already zero: it was when the clearance was taken
        p, R, v, w = self.arm.tool_kinematics(st.q_rad, st.qd_rad_s)  # floats: this runs at every step
        f = self.contact.wrench(p, v, R, w)
        self.f_ext_W = np.array(f)
        self.arm.set_tool_wrench(p, f)
        self._clearance_m = self.contact.clearance_m(p) - 1e-3 if not any(f) else 0.0

    def refresh_commands(self) -> None:
        """After a SYNC: the drives' new torque commands (states unchanged) into the step arrays."""
        states = tuple(dr.state for dr in self.drives)
        if states != self._states:
            self.refresh_drives()
            return
        cmd = self._cmd
        for j, dr in enumerate(self.drives):
            cmd[j] = dr.torque_cmd_link_Nm if self._enabled[j] else 0.0

    def refresh_drives(self) -> None:
        """Mirror the drives' states into the arrays the step loop uses; close/open brakes.
        Heartbeat times are looked at again (an SDO write or an NMT command may have changed them)."""
        self._heartbeat_due_s = self._consumer_trip_s = -math.inf
        states = [dr.state for dr in self.drives]
        self._states = tuple(states)
        self._enabled = np.array([s == State.OPERATION_ENABLED for s in states])
        self._quick_stop = np.array([s == State.QUICK_STOP_ACTIVE for s in states])
        self._any_quick_stop = bool(self._quick_stop.any())
        self._power_off = np.array([s in (State.FAULT, State.FAULT_REACTION_ACTIVE, State.SWITCH_ON_DISABLED)
                                    for s in states])
        self._any_power_off = bool(self._power_off.any())
        self._cmd = np.where(self._enabled, [dr.torque_cmd_link_Nm for dr in self.drives], 0.0)
        self._peak = np.abs([dr.max_torque_permille * dr.link_Nm_per_permille for dr in self.drives])
        self.arm.set_brakes(self.state, np.array([dr.brake_engaged for dr in self.drives]))
        self._next_event_s = min(self.faults.next_event_s(self.t),
                                 min((dr.last_sync_s + dr.p.sync_timeout_s for dr in self.drives
                                      if dr.state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)
                                      and dr.p.sync_timeout_s > 0 and dr.last_sync_s is not None), default=math.inf))

    def _timed_events(self, t: float) -> None:
        for spec in self.faults.due(t):
            self._fault_drive(spec.node, spec.code, "injected")
        bus_off = self.faults.bus_off(t)
        if bus_off != self.bus_off:
            self.bus_off = bus_off
            if not bus_off:
                for dr in self.drives:
                    self._send_emcy(EmcyRecord(dr.p.node, t, EMCY_BUS_OFF_RECOVERED, ERR_REG_COMMUNICATION, "bus_off"))
        self._watchdog(t)

    def _watchdog(self, t: float) -> None:
        for j, dr in enumerate(self.drives):
            rec = dr.check_watchdogs(t, self.state.q_rad[j])
            if rec:
                self._send_emcy(rec)
        self.refresh_drives()

    def _heartbeat_consumers(self, t: float) -> None:
        if t < self._consumer_trip_s:
            return
        trips = [dr.last_master_heartbeat_s + dr.heartbeat_consumer_ms * 1e-3 for dr in self.drives
                 if dr.heartbeat_consumer_ms > 0 and dr.last_master_heartbeat_s is not None]
        # a lower bound (the exact test below is the drive's own): no consumer can trip before it
        self._consumer_trip_s = min(trips, default=math.inf) - 1e-6
        for dr in self.drives:
            if dr.heartbeat_consumer_ms > 0 and dr.last_master_heartbeat_s is not None \
                    and t - dr.last_master_heartbeat_s > dr.heartbeat_consumer_ms * 1e-3:
                trip = dr.last_master_heartbeat_s + dr.heartbeat_consumer_ms * 1e-3
                rec = dr.check_watchdogs(trip + 1e-9, self.state.q_rad[dr.p.node - 1])
                if rec:
                    self._send_emcy(rec)
                self.refresh_drives()

    def _heartbeats(self, t: float) -> None:
        """Queue every heartbeat due by ``t`` at its exact due time."""
        if t < self._heartbeat_due_s:
            return
        due = math.inf
        for nid in self._node_ids:
            period_ms = self.ft_heartbeat_ms if nid == ids.FT_NODE else self.drives[nid - 1].heartbeat_producer_ms
            last = self.next_heartbeat_s.get(nid)
            if period_ms <= 0 or last is None:
                continue
            period = period_ms * 1e-3
            while last + period <= t:
                last += period
                state = self.ft_nmt if nid == ids.FT_NODE else self.drives[nid - 1].nmt
                self._queue(last, ids.cob_id(ids.Function.HEARTBEAT, nid), codec.encode_heartbeat(state))
            self.next_heartbeat_s[nid] = last
            due = min(due, last + period)
        self._heartbeat_due_s = due

    # --- receive ---------------------------------------------------------------------------------

    def handle(self, msg: can.Message, t: float) -> None:
        """Process one received frame at (physics) time ``t``. Never raises for bad input."""
        c = self.counters
        c.inc("rx_frames")
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or (msg.is_fd and not self.wire.timing.fd):
            c.inc("rx_not_for_us")
            return
        cid = msg.arbitration_id
        data = bytes(msg.data)
        kind = self._kind(cid)
        if kind is None:
            c.inc("rx_not_for_us")
            return
        if kind != "SYNC":  # a SYNC opens a new period and is accounted there (on_sync)
            self.wire.observe_foreign(None if self.lockstep else t, cid, data)
        if self.bus_off:
            c.inc("rx_dropped_injected")
            return
        keep, data = self.faults.incoming(t, kind, cid & ids.NODE_MASK, data)
        if not keep:
            c.inc("rx_dropped_injected")
            return
        try:
            self._dispatch(kind, cid, data, t)
        except DecodeError:
            c.inc("rx_malformed")
            if kind in ("RPDO1", "FT_CMD"):
                node = cid & ids.NODE_MASK
                self._send_emcy(EmcyRecord(node, t, EMCY_PDO_LENGTH, ERR_REG_GENERIC | ERR_REG_COMMUNICATION, "pdo_length"))
            return
        except Exception as exc:  # a bug of ours: count it, say where once per kind, keep the bus alive
            c.inc("internal_errors")
            if kind not in self._reported_internal:
                self._reported_internal.add(kind)
                traceback.print_exception(exc)
            return
        c.inc(_RX_COUNTER[kind])

    def _kind(self, cid: int) -> str | None:
        """What a received standard frame is to this node (None: not ours); looked up once per
        COB-ID (it depends only on the nodes, which are fixed)."""
        try:
            return self._kinds[cid]
        except KeyError:
            kind = self._kinds[cid] = self._classify(cid)
            return kind

    def _classify(self, cid: int) -> str | None:
        if cid == ids.NMT_ID:
            return "NMT"
        if cid == ids.SYNC_ID:
            return "SYNC"
        if cid == ids.cob_id(ids.Function.HEARTBEAT, ids.MASTER_NODE):
            return "MASTER_HEARTBEAT"
        node = cid & ids.NODE_MASK
        base = cid & ids.FUNCTION_MASK
        if node in ids.DRIVE_NODES[:len(self.drives)]:
            if base == ids.Function.RPDO1:
                return "RPDO1"
            if base == ids.Function.SDO_RX:
                return "SDO_RX"
        if node == ids.FT_NODE and self.ft_dict is not None:
            if base == ids.Function.RPDO1:
                return "FT_CMD"
            if base == ids.Function.SDO_RX:
                return "SDO_RX"
        return None

    def _dispatch(self, kind: str, cid: int, data: bytes, t: float) -> None:
        if kind == "SYNC":
            if len(data) > 1:
                raise DecodeError("SYNC (0x080)", f"data length {len(data)}, expected 0 or 1")
            self.on_sync(t)
        elif kind == "RPDO1":
            cw, target = codec.decode_drive_command(data, cid)
            self.drives[(cid & ids.NODE_MASK) - 1].on_rpdo(cw, target)
        elif kind == "NMT":
            command, node = codec.decode_nmt(data)
            self._nmt(command, node, t)
        elif kind == "SDO_RX":
            if len(data) != 8:
                raise DecodeError(f"SDO_RX (0x{cid:03X})", f"data length {len(data)}, expected 8")
            node = cid & ids.NODE_MASK
            if self._nmt_state(node) == ids.NmtState.STOPPED:
                return  # SDO is not served in NMT stopped
            target = self.ft_dict if node == ids.FT_NODE else self.dictionaries[node - 1]
            if not target.on_request(cid, data, t):
                self.counters.inc("sdo_protocol_errors")
            self._flush_adapter(t)
            self.refresh_drives()  # an SDO write may have changed a drive (controlword, limits)
        elif kind == "FT_CMD":
            cmd = codec.decode_ft_command(data, cid)
            if self.ft_nmt == ids.NmtState.OPERATIONAL:
                self._ft_command(cmd)
        elif kind == "MASTER_HEARTBEAT":
            codec.decode_heartbeat(data, cid)
            for dr in self.drives:
                dr.on_master_heartbeat(t)
            self._consumer_trip_s = -math.inf

    def _nmt_state(self, node: int) -> ids.NmtState:
        return self.ft_nmt if node == ids.FT_NODE else self.drives[node - 1].nmt

    def _nmt(self, command: int, node: int, t: float) -> None:
        targets = self.node_ids() if node == 0 else [node] if node in self.node_ids() else []
        states = {ids.NmtCommand.START: ids.NmtState.OPERATIONAL, ids.NmtCommand.STOP: ids.NmtState.STOPPED,
                  ids.NmtCommand.ENTER_PRE_OPERATIONAL: ids.NmtState.PRE_OPERATIONAL}
        if command not in (*states, ids.NmtCommand.RESET_NODE, ids.NmtCommand.RESET_COMMUNICATION):
            raise DecodeError("NMT (0x000)", f"unknown command 0x{command:02X}")
        for nid in targets:
            if command in states:
                new = states[ids.NmtCommand(command)]
            else:
                new = ids.NmtState.PRE_OPERATIONAL
                self._queue(t, ids.cob_id(ids.Function.HEARTBEAT, nid), codec.encode_heartbeat(ids.NmtState.BOOTUP))
                self.next_heartbeat_s[nid] = t
            if nid == ids.FT_NODE:
                self.ft_nmt = new
                continue
            dr = self.drives[nid - 1]
            if new != ids.NmtState.OPERATIONAL and dr.state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
                self._send_emcy(dr.fault(EMCY_COMMUNICATION, ERR_REG_GENERIC | ERR_REG_COMMUNICATION, t, "nmt"))
            if command == ids.NmtCommand.RESET_NODE:
                dr.state = State.SWITCH_ON_DISABLED
                dr.error_code = dr.error_register = 0
                dr.heartbeat_consumer_ms = 0
            dr.on_nmt(new)
        self.refresh_drives()

    # --- SYNC ------------------------------------------------------------------------------------

    def on_sync(self, t: float) -> None:
        """Sample every encoder and the F/T sensor at ``t``, send the TPDOs, then apply the
        commands latched during the last period (CST: received in period k, applied at SYNC k+1)."""
        self.sync_count += 1
        if self.sync_count == 1:
            # configuration traffic before the first SYNC has long finished on a real wire (in
            # lockstep virtual time stood still meanwhile): the wire is idle at the first SYNC
            self.wire.busy_until_s = min(self.wire.busy_until_s, t)
        dt_sync = t - self.last_sync_s if self.last_sync_s is not None else self.sync_period_s
        self.last_sync_s = t
        load = self.wire.new_period(t)
        self.wire.observe_foreign(None if self.lockstep else t, ids.SYNC_ID, b"")
        if self.sync_count > 1:
            self.sinks.bus_load(load, self.sync_count - 1)
        q = self.state.q_rad
        for j, dr in enumerate(self.drives):
            dr.encoder_offset_inc = self.faults.encoder_offset(t, dr.p.node)
            dr.sample(q[j], t)
            dr.torque_link_Nm = float(self.tau_motor[j])
        for j, dr in enumerate(self.drives):
            if dr.nmt == ids.NmtState.OPERATIONAL:
                self._queue(t, ids.TPDO1_BASE + dr.p.node, codec.encode_drive_feedback(dr.statusword, dr.position_inc))
                if dr.tpdo2_enabled:
                    self._queue(t, ids.TPDO2_BASE + dr.p.node, codec.encode_drive_feedback2(dr.velocity_inc_s, dr.torque_actual_permille))
            rec = dr.on_sync(t)
            if rec:
                self._send_emcy(rec)
        self.refresh_commands()
        if self.ft_dict is not None and self.ft_every_sync and self.ft_nmt == ids.NmtState.OPERATIONAL:
            # the sensor's frames come last in arbitration order: sample from the state at SYNC
            # once the drives' frames are queued (see :meth:`after_sync`)
            self.pending_ft = (t, dt_sync, self.state.q_rad.copy(), self.f_ext_W.copy())
        n_truth = self.cfg.truth_every_n_syncs
        if n_truth and self.sync_count % n_truth == 0:
            self.pending_truth = self.truth()  # published once the feedback is on the wire

    def after_sync(self) -> None:
        """The SYNC work that can follow the first frame out: the F/T sample (state at SYNC).

        After a stall the real-time loop handles a backlog of SYNCs at once. The drives answer
        each of them; the sensor only the last, on purpose: a sample is two frames the master
        pairs in order (0x187 then 0x287), and the samples of a backlog, queued together, would
        arbitrate every 0x187 before any 0x287 and pair one sample's forces with another's."""
        if self.pending_ft is not None:
            t, dt, q, f_ext = self.pending_ft
            self.pending_ft = None
            self._ft_sample(t, dt, q, f_ext)

    def _ft_sample(self, t: float, dt: float, q: np.ndarray | None = None, f_ext: np.ndarray | None = None) -> None:
        self.wrench_S = self._sensor_wrench(q if q is not None else self.state.q_rad,
                                            f_ext if f_ext is not None else self.f_ext_W)
        counts, status, sample = self.ft.measure(self.wrench_S, dt)
        a, b = codec.encode_wrench(counts, status, sample)
        self._queue(t, ids.TPDO1_BASE + ids.FT_NODE, a)
        self._queue(t, ids.TPDO2_BASE + ids.FT_NODE, b)

    def _sensor_wrench(self, q: np.ndarray, f_ext_W: np.ndarray) -> np.ndarray:
        if not self.ft_payload and not f_ext_W.any():
            # nothing on the tool: zero, whatever the pose (the kinematics below cost ~20 us at
            # every SYNC of every free-space motion); the sensor's offset and noise come on top
            return np.zeros(6)
        data = self.arm.data
        pin.forwardKinematics(self.arm.model, data, q)
        pin.updateFramePlacement(self.arm.model, data, self.ft_frame)
        pin.updateFramePlacement(self.arm.model, data, self.arm.tool_frame)
        X_WS = data.oMf[self.ft_frame]
        X_WT = data.oMf[self.arm.tool_frame]
        weight = np.array([0.0, 0.0, -9.81 * self.ft_payload]) if self.ft_payload else None
        com = (X_WT.act(np.asarray(self.cfg.payload_com_m, dtype=float))) if self.ft_payload else None
        # the environment pushes on the tool; the sensor reads what the tool side applies to it
        return sensor_wrench_S(f_ext_W, X_WS.rotation, X_WS.translation, X_WT.translation, weight, com)

    def _ft_command(self, cmd: int) -> bool:
        ok = self.ft.command(cmd)
        if ok and cmd == codec.FT_CMD_REQUEST_SAMPLE:
            self._ft_sample(self.t, self.sync_period_s)
        self.counters.inc("ft_commands" if ok else "ft_commands_unknown")
        return ok

    # --- faults and EMCY -------------------------------------------------------------------------

    def _fault_drive(self, node: int, code: int, source: str) -> None:
        for dr in self.drives:
            if node in (0, dr.p.node):
                self._send_emcy(dr.fault(code, ERR_REG_GENERIC, self.t, source))

    def _send_emcy(self, rec: EmcyRecord) -> None:
        self.emcy_log.append(rec)
        self.counters.inc("emcy_sent")
        manufacturer = emcy_manufacturer(rec.source, rec.t_s)
        self._queue(rec.t_s, ids.cob_id(ids.Function.EMCY, rec.node), codec.encode_emergency(rec.error_code, rec.error_register, manufacturer))
        self.refresh_drives()
        ev = {"type": "emcy", "t_s": rec.t_s, "node": rec.node, "code": rec.error_code, "register": rec.error_register,
              "source": rec.source, "sync_count": self.sync_count}
        if rec.node in ids.DRIVE_NODES[:len(self.drives)]:
            dr = self.drives[rec.node - 1]
            ev.update(last_sync_s=dr.last_sync_s, state=dr.state.name, torque_cmd_Nm=dr.torque_cmd_link_Nm,
                      brake_engaged=dr.brake_engaged)
        self.sinks.event(ev)

    def _on_fault_event(self, ev: FaultEvent) -> None:
        self.fault_log.append(ev)
        self.counters.inc("faults_injected")
        self.sinks.event({"type": "fault_injected", "t_s": ev.t_s, "kind": ev.kind, "node": ev.node, "frame": ev.frame,
                          "detail": ev.detail})

    # --- transmit --------------------------------------------------------------------------------

    def _queue(self, t: float, can_id: int, data: bytes) -> None:
        """One of our frames, ready for the wire at ``t`` (later if a ``delay`` fault holds it back)."""
        if self.faults.delays:
            latency = self.faults.delay_s(t, self._tx_kind(can_id), can_id & ids.NODE_MASK)
            if latency > 0.0:
                t += latency
                self.counters.inc("tx_delayed_injected")
        self.wire.submit(t, can_id, data)

    def _flush_adapter(self, t: float) -> None:
        for cid, data in self.adapter_queue:
            self._queue(t, cid, data)
        self.adapter_queue.clear()

    def next_release_s(self) -> float | None:
        return self.wire.next_release_s()

    def background(self, now_s: float) -> None:
        """Work without a deadline, done when none of our frames is on the wire or ready for it at
        ``now_s``: ground truth. (Not "when nothing is queued": a frame held back by a ``delay``
        fault is queued for its whole window, and the truth went unpublished.)"""
        if self.pending_truth is not None and self.wire.idle_at(now_s):
            truth, self.pending_truth = self.pending_truth, None
            self.sinks.truth(truth)

    def release(self, now_s: float) -> int:
        """Send every frame that has finished on the modelled wire by ``now_s``: frames due
        together go out as one burst where the bus offers ``send_burst`` (udp_loopback: one
        datagram, one wake-up of each receiver), else one by one."""
        done = self.wire.release(now_s)
        if not done:
            return 0
        out: list[can.Message] = []
        fd = self.wire.timing.fd
        for cid, data, t_end in done:
            kind = self._tx_kind(cid)
            if self.bus_off:
                self.counters.inc("tx_lost_bus_off")
                continue
            ok, data = self.faults.outgoing(t_end, kind, cid & ids.NODE_MASK, data)
            if not ok:
                self.counters.inc("tx_dropped_injected")
                continue
            out.append(data_frame(cid, data, fd))
        if not out:
            return 0
        sent = 0
        try:
            if len(out) > 1 and self._send_burst is not None:
                self._send_burst(out)
                sent = len(out)
            else:
                for msg in out:
                    self.bus.send(msg)
                    sent += 1
        except can.CanError:
            self.counters.inc("tx_errors", len(out) - sent)  # a failed burst: all of it
        self.counters.inc("tx_frames", sent)
        return sent

    @staticmethod
    def _tx_kind(cid: int) -> str:
        """The fault injector's name for one of our frames (looked up once per COB-ID)."""
        try:
            return _TX_KIND[cid]
        except KeyError:
            base, node = cid & ids.FUNCTION_MASK, cid & ids.NODE_MASK
            if node == ids.FT_NODE and base in (ids.Function.TPDO1, ids.Function.TPDO2):
                kind = "FT"
            else:
                kind = {ids.Function.TPDO1: "TPDO1", ids.Function.TPDO2: "TPDO2", ids.Function.EMCY: "EMCY",
                        ids.Function.HEARTBEAT: "HEARTBEAT", ids.Function.SDO_TX: "SDO_TX"}.get(base, "OTHER")
            _TX_KIND[cid] = kind
            return kind

    # --- reporting -------------------------------------------------------------------------------

    def truth(self) -> dict:
        """The true state now (copies: it may be published later)."""
        return {"t_s": self.t, "sync_count": self.sync_count, "q_rad": self.state.q_rad.copy(),
                "qd_rad_s": self.state.qd_rad_s.copy(), "tau_applied_Nm": self.tau_motor.copy(),
                "f_ext_W": self.f_ext_W.copy(),
                "drive_state": [int(dr.state) for dr in self.drives],
                "brake_engaged": [float(b) for b in self.state.brake_engaged]}

    def status(self) -> dict:
        per_drive = {}
        for dr in self.drives:
            per_drive[str(dr.p.node)] = {"state": dr.state.name, "nmt": dr.nmt.name, "error_code": dr.error_code,
                                         **dr.counters}
        return {"t_s": self.t, "sync_count": self.sync_count, "counters": dict(sorted(self.counters.values.items())),
                "drives": per_drive, "faults_injected": len(self.fault_log), "emcy_sent": len(self.emcy_log),
                "ft": {"nmt": self.ft_nmt.name, "sample": self.ft.sample, "biased": self.ft.biased}}

"""One emulated CiA 402 joint drive in cyclic synchronous torque mode (pure logic, no I/O).

Inputs (from the node): NMT state, the controlword and target torque of each RPDO1 (latched
until the next SYNC, as transmission type 1 requires), SDO writes, SYNC events with the true
joint angle, and the time (physics time: real or virtual).

Outputs: the statusword, position actual value (encoder increments, sampled at SYNC), velocity
and torque actual, the link torque it applies to the arm, whether its holding brake is engaged,
and EMCY records when it faults.

Before its first input a drive is in NMT pre-operational (after boot-up) and in CiA 402
"switch on disabled": no torque, brake engaged. It only follows PDOs in NMT operational.

State machine (CiA 402, controlword bits 0-3 and 7)::

    SWITCH_ON_DISABLED --shutdown(0x06)--> READY_TO_SWITCH_ON --switch on(0x07)--> SWITCHED_ON
    SWITCHED_ON --enable(0x0F)--> OPERATION_ENABLED    (0x0F from READY goes straight through 3+4)
    OPERATION_ENABLED --quick stop(bit2=0)--> QUICK_STOP_ACTIVE --(option 2)--> SWITCH_ON_DISABLED
    any --disable voltage(bit1=0)--> SWITCH_ON_DISABLED ;  fault --> FAULT --reset(bit7 rising)--> SWITCH_ON_DISABLED

A controlword that names no transition from the current state is ignored and counted. Torque is
produced only in OPERATION_ENABLED (and the damping of a quick stop); the brake is open only then.

Torque path: target (per mille of rated torque 0x6076) x rated x G -> link torque, clamped at
max torque 0x6072 (``torque_cmd_link_Nm``); the power stage that follows - a first-order
current-loop lag with time constant ``current_loop_tau_s``, the braking of a quick stop, torque
off in FAULT / SWITCH_ON_DISABLED - is integrated for all drives at once by the node.
Encoder: ``floor(q G cpr / 2 pi)`` increments of the motor-side encoder (G signed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from bus.cia402 import (
    CW_FAULT_RESET, EMCY_COMMUNICATION, EMCY_EXCESS_TORQUE, EMCY_HEARTBEAT, EMCY_POSITION_LIMIT, EMCY_RPDO_TIMEOUT,
    ERR_REG_COMMUNICATION, ERR_REG_GENERIC, ERR_REG_PROFILE, MODE_CST, State, command_of, encode_statusword,
)
from bus.ids import NmtState


# the states in which the drive reports its power stage's voltage enabled (statusword bit 4)
_VOLTAGE_ENABLED = frozenset({State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE})

# (state, command) -> next state: the transitions of CiA 402 figure "state machine".
_TRANSITIONS: dict[tuple[State, str], State] = {
    (State.SWITCH_ON_DISABLED, "shutdown"): State.READY_TO_SWITCH_ON,  # 2
    (State.READY_TO_SWITCH_ON, "switch_on"): State.SWITCHED_ON,  # 3
    (State.READY_TO_SWITCH_ON, "enable_operation"): State.OPERATION_ENABLED,  # 3 + 4
    (State.READY_TO_SWITCH_ON, "disable_voltage"): State.SWITCH_ON_DISABLED,  # 7
    (State.READY_TO_SWITCH_ON, "quick_stop"): State.SWITCH_ON_DISABLED,  # 7
    (State.SWITCHED_ON, "enable_operation"): State.OPERATION_ENABLED,  # 4
    (State.SWITCHED_ON, "shutdown"): State.READY_TO_SWITCH_ON,  # 6
    (State.SWITCHED_ON, "disable_voltage"): State.SWITCH_ON_DISABLED,  # 10
    (State.SWITCHED_ON, "quick_stop"): State.SWITCH_ON_DISABLED,  # 10
    (State.OPERATION_ENABLED, "switch_on"): State.SWITCHED_ON,  # 5 (disable operation)
    (State.OPERATION_ENABLED, "shutdown"): State.READY_TO_SWITCH_ON,  # 8
    (State.OPERATION_ENABLED, "disable_voltage"): State.SWITCH_ON_DISABLED,  # 9
    (State.OPERATION_ENABLED, "quick_stop"): State.QUICK_STOP_ACTIVE,  # 11
    (State.QUICK_STOP_ACTIVE, "disable_voltage"): State.SWITCH_ON_DISABLED,  # 12
    (State.QUICK_STOP_ACTIVE, "enable_operation"): State.OPERATION_ENABLED,  # 16 (options 5-8)
}
# The command a master keeps sending while it wants to stay in a state.
_HOLD: dict[State, str] = {
    State.SWITCH_ON_DISABLED: "quick_stop",
    State.READY_TO_SWITCH_ON: "shutdown",
    State.SWITCHED_ON: "switch_on",
    State.OPERATION_ENABLED: "enable_operation",
    State.QUICK_STOP_ACTIVE: "quick_stop",
}


@dataclass(frozen=True)
class DriveParams:
    node: int
    gear_ratio: float  # signed, motor rad per link rad
    encoder_cpr: int
    rated_torque_mNm: int  # motor side, 0x6076
    max_torque_permille: int  # 0x6072
    current_loop_tau_s: float
    rpdo_watchdog_periods: int
    sync_timeout_s: float
    quick_stop_option: int
    quick_stop_damping_Nms: float
    over_torque_fault: bool
    position_limit_inc: tuple[int, int] | None
    has_brake: bool

    @property
    def link_Nm_per_permille(self) -> float:
        return self.rated_torque_mNm * 1e-6 * self.gear_ratio

    @property
    def increments_per_rad(self) -> float:
        return self.gear_ratio * self.encoder_cpr / (2.0 * math.pi)


@dataclass(frozen=True)
class EmcyRecord:
    node: int
    t_s: float
    error_code: int
    error_register: int
    source: str


@dataclass
class Drive:
    p: DriveParams
    state: State = State.SWITCH_ON_DISABLED
    nmt: NmtState = NmtState.PRE_OPERATIONAL
    mode: int = 0
    mode_display: int = 0
    rated_torque_mNm: int = 0
    max_torque_permille: int = 0
    # latched by RPDO1, applied at the next SYNC
    pending_controlword: int | None = None
    pending_target: int | None = None
    rpdo_since_sync: int = 0
    # applied
    controlword: int = 0
    target_permille: int = 0
    torque_cmd_link_Nm: float = 0.0
    torque_link_Nm: float = 0.0  # after the current-loop lag (the node's power stage writes it at SYNC)
    saturated: bool = False
    # watchdogs
    last_sync_s: float | None = None
    missed_rpdo: int = 0
    heartbeat_consumer_ms: int = 0
    heartbeat_producer_ms: int = 100
    last_master_heartbeat_s: float | None = None
    # encoder
    position_inc: int = 0
    encoder_offset_inc: int = 0
    last_position_inc: int | None = None
    last_sample_s: float | None = None
    velocity_inc_s: float = 0.0
    error_code: int = 0
    error_register: int = 0
    counters: dict[str, int] = field(default_factory=lambda: {"ignored_controlwords": 0, "saturated_commands": 0,
                                                              "rpdo_while_not_operational": 0, "faults": 0})
    tpdo2_enabled: bool = False

    def __post_init__(self) -> None:
        self.rated_torque_mNm = self.p.rated_torque_mNm
        self.max_torque_permille = self.p.max_torque_permille

    # --- status --------------------------------------------------------------------------------

    @property
    def statusword(self) -> int:
        s = self.state
        return encode_statusword(s, voltage_enabled=s in _VOLTAGE_ENABLED, remote=self.nmt == NmtState.OPERATIONAL,
                                 internal_limit=self.saturated,
                                 target_reached=s == State.OPERATION_ENABLED and self.mode_display == MODE_CST)

    @property
    def enabled(self) -> bool:
        return self.state == State.OPERATION_ENABLED

    @property
    def brake_engaged(self) -> bool:
        return self.p.has_brake and self.state not in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)

    @property
    def link_Nm_per_permille(self) -> float:
        return self.rated_torque_mNm * 1e-6 * self.p.gear_ratio

    # --- inputs --------------------------------------------------------------------------------

    def on_rpdo(self, controlword: int, target_permille: int) -> None:
        if self.nmt != NmtState.OPERATIONAL:
            self.counters["rpdo_while_not_operational"] += 1
            return
        self.pending_controlword = controlword
        self.pending_target = target_permille
        self.rpdo_since_sync += 1

    def write_controlword(self, cw: int, t_s: float = 0.0) -> None:
        """Apply a controlword now (SDO write, or the RPDO latched at SYNC)."""
        old = self.controlword
        self.controlword = cw
        s = self.state
        if s == State.FAULT:
            if cw & CW_FAULT_RESET and not old & CW_FAULT_RESET:  # transition 15 on the rising edge
                self.state = State.SWITCH_ON_DISABLED
                self.error_code = self.error_register = 0
            return
        command = command_of(cw)
        if command == _HOLD.get(s) or (command == "disable_voltage" and s == State.SWITCH_ON_DISABLED):
            return  # the master re-sending the command of the state we are in
        new = _TRANSITIONS.get((s, command))
        if new == State.OPERATION_ENABLED and s == State.QUICK_STOP_ACTIVE and self.p.quick_stop_option != 6:
            new = None
        if new == State.QUICK_STOP_ACTIVE and self.p.quick_stop_option == 0:
            new = State.SWITCH_ON_DISABLED
        if new is None:
            self.counters["ignored_controlwords"] += 1
            return
        self.state = new
        self.torque_cmd_link_Nm = 0.0  # a new state starts from zero torque; OE takes the next target
        if new == State.OPERATION_ENABLED:
            self.missed_rpdo = 0

    def set_mode(self, mode: int) -> bool:
        if mode not in (0, MODE_CST):
            return False
        self.mode = mode
        self.mode_display = mode
        return True

    def on_master_heartbeat(self, t_s: float) -> None:
        self.last_master_heartbeat_s = t_s

    def on_nmt(self, state: NmtState) -> None:
        self.nmt = state
        if state != NmtState.OPERATIONAL:
            self.pending_controlword = self.pending_target = None

    # --- SYNC ------------------------------------------------------------------------------------

    def sample(self, q_rad: float, t_s: float) -> None:
        """Encoder sample at SYNC (position and a velocity from the last two samples)."""
        pos = math.floor(q_rad * self.p.increments_per_rad) + self.encoder_offset_inc
        if self.last_position_inc is not None and self.last_sample_s is not None and t_s > self.last_sample_s:
            self.velocity_inc_s = (pos - self.last_position_inc) / (t_s - self.last_sample_s)
        self.last_position_inc = pos
        self.last_sample_s = t_s
        self.position_inc = pos

    def on_sync(self, t_s: float) -> EmcyRecord | None:
        """Apply the RPDO latched during the last period; run the RPDO watchdog."""
        self.last_sync_s = t_s
        emcy = None
        if self.pending_controlword is not None:
            self.write_controlword(self.pending_controlword, t_s)
        if self.pending_target is not None:
            self.target_permille = self.pending_target
        if self.state == State.OPERATION_ENABLED:
            if self.rpdo_since_sync == 0:
                self.missed_rpdo += 1
                if 0 < self.p.rpdo_watchdog_periods <= self.missed_rpdo:
                    emcy = self.fault(EMCY_RPDO_TIMEOUT, ERR_REG_GENERIC | ERR_REG_COMMUNICATION, t_s, "rpdo")
            else:
                self.missed_rpdo = 0
            if emcy is None:
                emcy = self._update_torque_command(t_s)
        self.pending_controlword = self.pending_target = None
        self.rpdo_since_sync = 0
        return emcy

    def _update_torque_command(self, t_s: float) -> EmcyRecord | None:
        target = self.target_permille if self.mode_display == MODE_CST else 0
        limit = self.max_torque_permille
        self.saturated = abs(target) > limit
        if self.saturated:
            self.counters["saturated_commands"] += 1
            if self.p.over_torque_fault:
                return self.fault(EMCY_EXCESS_TORQUE, ERR_REG_GENERIC | ERR_REG_PROFILE, t_s, "torque")
            target = limit if target > 0 else -limit
        self.torque_cmd_link_Nm = target * self.link_Nm_per_permille
        return None

    # --- continuous-time checks (every physics step) -------------------------------------------

    def check_watchdogs(self, t_s: float, q_rad: float) -> EmcyRecord | None:
        if self.state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
            if self.p.sync_timeout_s > 0 and self.last_sync_s is not None and t_s - self.last_sync_s > self.p.sync_timeout_s:
                return self.fault(EMCY_COMMUNICATION, ERR_REG_GENERIC | ERR_REG_COMMUNICATION, t_s, "sync")
            if self.p.position_limit_inc is not None:
                inc = q_rad * self.p.increments_per_rad
                lo, hi = sorted(self.p.position_limit_inc)
                if not lo <= inc <= hi:
                    return self.fault(EMCY_POSITION_LIMIT, ERR_REG_GENERIC | ERR_REG_PROFILE, t_s, "limit")
        if self.heartbeat_consumer_ms > 0 and self.last_master_heartbeat_s is not None \
                and t_s - self.last_master_heartbeat_s > self.heartbeat_consumer_ms * 1e-3:
            self.last_master_heartbeat_s = None  # report once; monitoring restarts with the next heartbeat
            if self.state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
                return self.fault(EMCY_HEARTBEAT, ERR_REG_GENERIC | ERR_REG_COMMUNICATION, t_s, "heartbeat")
            return EmcyRecord(self.p.node, t_s, EMCY_HEARTBEAT, ERR_REG_COMMUNICATION, "heartbeat")
        return None

    def fault(self, code: int, register: int, t_s: float, source: str) -> EmcyRecord:
        """Fault reaction: torque off and brake on at once, then FAULT (the reaction is instantaneous)."""
        self.state = State.FAULT
        self.torque_cmd_link_Nm = 0.0
        self.target_permille = 0
        self.error_code = code
        self.error_register = register
        self.counters["faults"] += 1
        return EmcyRecord(self.p.node, t_s, code, register, source)

    def quick_stop_done(self, qd_rad_s: float) -> None:
        """Option 2: once stopped, a quick stop ends in SWITCH_ON_DISABLED (brake closes)."""
        if self.state == State.QUICK_STOP_ACTIVE and self.p.quick_stop_option == 2 and abs(qd_rad_s) < 1e-3:
            self.state = State.SWITCH_ON_DISABLED

    @property
    def torque_actual_permille(self) -> float:
        k = self.link_Nm_per_permille
        return self.torque_link_Nm / k if k else 0.0

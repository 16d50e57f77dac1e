"""The CiA 402 drive profile as both ends see it: states, statusword, controlword, EMCY codes.

One definition for two roles, as the DBC is for the frames: the emulated drive
(plant_emulator/drive.py) encodes its state into the statusword with :func:`encode_statusword` and
decodes the master's controlword with :func:`command_of`; the servo's master decodes the
statusword with :func:`state_of` and drives the enable sequence with :data:`NEXT_CONTROLWORD`.
Pure functions and tables, no I/O (the EMCY codes' names come from the DBC's value table);
tests/test_cia402.py checks them against the bit patterns of CiA 402's tables and each against
the other.

Statusword (0x6041), the bits used here: 0 ready to switch on, 1 switched on, 2 operation
enabled, 3 fault, 4 voltage enabled, 5 quick stop (active low), 6 switch on disabled, 7 warning,
9 remote, 10 target reached, 11 internal limit active. The state is in bits 0-3, 5 and 6.

Controlword (0x6040): bit 0 switch on, 1 enable voltage, 2 quick stop (active low), 3 enable
operation, 7 fault reset (acted on at its rising edge).
"""

from __future__ import annotations

import struct
from enum import IntEnum

from bus.codec import DATABASE


class State(IntEnum):
    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


# the state bits (0-3, 5, 6) of each state, and the mask that reads them (CiA 402 table 30)
STATE_BITS: dict[State, int] = {
    State.NOT_READY_TO_SWITCH_ON: 0x0000,
    State.SWITCH_ON_DISABLED: 0x0040,
    State.READY_TO_SWITCH_ON: 0x0021,
    State.SWITCHED_ON: 0x0023,
    State.OPERATION_ENABLED: 0x0027,
    State.QUICK_STOP_ACTIVE: 0x0007,
    State.FAULT_REACTION_ACTIVE: 0x000F,
    State.FAULT: 0x0008,
}
# states told apart without bit 5 (quick stop), and those that need it
_MASK_WITHOUT_QS, _MASK_WITH_QS = 0x4F, 0x6F
_WITHOUT_QS = (State.NOT_READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED, State.FAULT_REACTION_ACTIVE, State.FAULT)

SW_VOLTAGE_ENABLED = 0x0010
SW_REMOTE = 0x0200
SW_TARGET_REACHED = 0x0400
SW_INTERNAL_LIMIT = 0x0800  # torque limited (saturation) in this period

# the states with the power stage on (torque, a quick stop's braking, or ready for either): a
# drive left in one after a stop or a fault is not safe
LIVE = frozenset({State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE})

CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_FAULT_RESET = 0x80

DEVICE_PROFILE = 402  # the low 16 bits of the device type 0x1000 of a CiA 402 drive
MODE_CST = 10  # modes of operation 0x6060: cyclic synchronous torque
SUPPORTED_MODES_CST_BIT = 0x200  # its bit in the supported drive modes 0x6502

# the controlword that moves a drive one step towards OPERATION ENABLED (0x0F from READY TO
# SWITCH ON goes through SWITCHED ON in one step: transitions 3 + 4)
NEXT_CONTROLWORD: dict[State, int] = {
    State.SWITCH_ON_DISABLED: CW_SHUTDOWN, State.READY_TO_SWITCH_ON: CW_ENABLE_OPERATION,
    State.SWITCHED_ON: CW_ENABLE_OPERATION, State.OPERATION_ENABLED: CW_ENABLE_OPERATION,
    State.QUICK_STOP_ACTIVE: CW_ENABLE_OPERATION, State.FAULT: CW_FAULT_RESET,
    State.FAULT_REACTION_ACTIVE: CW_DISABLE_VOLTAGE, State.NOT_READY_TO_SWITCH_ON: CW_DISABLE_VOLTAGE,
}


def encode_statusword(state: State, *, voltage_enabled: bool = False, remote: bool = False,
               internal_limit: bool = False, target_reached: bool = False) -> int:
    """The statusword of a drive in ``state`` with the given flag bits."""
    return (STATE_BITS[state] | (SW_VOLTAGE_ENABLED if voltage_enabled else 0) | (SW_REMOTE if remote else 0)
            | (SW_INTERNAL_LIMIT if internal_limit else 0) | (SW_TARGET_REACHED if target_reached else 0))


def state_of(sw: int) -> State:
    """The CiA 402 state a statusword reports (bits 0-3, 5, 6; the flag bits do not matter)."""
    for s in _WITHOUT_QS:
        if sw & _MASK_WITHOUT_QS == STATE_BITS[s]:
            return s
    for s in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
        if sw & _MASK_WITH_QS == STATE_BITS[s]:
            return s
    return State.NOT_READY_TO_SWITCH_ON  # a pattern of no state: treated as not ready (no torque)


def command_of(cw: int) -> str:
    """The device-control command in controlword bits 0-3 and 7 (CiA 402 table 28). A fault reset
    is bit 7's rising edge, which a drive in FAULT acts on whatever this says; in any other state
    0x80 is disable voltage (bit 1 low)."""
    if not cw & 0x02:
        return "disable_voltage"
    if cw & 0x06 == 0x02:
        return "quick_stop"
    if cw & 0x87 == 0x06:
        return "shutdown"
    if cw & 0x8F == 0x07:
        return "switch_on"
    if cw & 0x8F == 0x0F:
        return "enable_operation"
    return "fault_reset"


# EMCY error codes (CiA 301 / CiA 402) and error register bits (0x1001)
EMCY_GENERIC = 0x1000
EMCY_COMMUNICATION = 0x8100  # also SYNC loss (manufacturer byte 0 = FAULT_SOURCE["sync"])
EMCY_CAN_OVERRUN = 0x8110
EMCY_HEARTBEAT = 0x8130
EMCY_BUS_OFF_RECOVERED = 0x8140
EMCY_PDO_LENGTH = 0x8210
EMCY_RPDO_TIMEOUT = 0x8250
EMCY_EXCESS_TORQUE = 0x8311
EMCY_ENCODER = 0x7305
EMCY_POSITION_LIMIT = 0x8612
# their names: the DBC's value table of the EMCY error code (one per node, all the same), which
# `opspace bus dump --decode` prints too
EMCY_NAMES: dict[int, str] = {int(v): str(n) for v, n in
                              DATABASE.get_message_by_name("DRIVE1_EMCY").get_signal_by_name("DRIVE1_ErrorCode").choices.items()}

ERR_REG_GENERIC = 0x01
ERR_REG_COMMUNICATION = 0x10
ERR_REG_PROFILE = 0x20

# this project's manufacturer-specific EMCY byte 0: what tripped (bytes 1-4: the drive's time,
# u32 in 0.1 ms)
FAULT_SOURCE: dict[str, int] = {"sync": 1, "rpdo": 2, "heartbeat": 3, "torque": 4, "limit": 5, "injected": 6,
                                "encoder": 7, "pdo_length": 8, "bus_off": 9, "nmt": 10}
_SOURCE_NAMES = {v: k for k, v in FAULT_SOURCE.items()}
_MANUFACTURER = struct.Struct("<BI")


def emcy_manufacturer(source: str, t_s: float) -> bytes:
    """The 5 manufacturer bytes of an EMCY: the source's code (0: unknown) and the time, 0.1 ms."""
    return _MANUFACTURER.pack(FAULT_SOURCE.get(source, 0), min(max(int(t_s * 1e4), 0), 0xFFFFFFFF))


def emcy_source(manufacturer: bytes) -> tuple[str | None, float | None]:
    """``(source, t_s)`` of :func:`emcy_manufacturer`'s bytes; None for what they do not say."""
    if len(manufacturer) < _MANUFACTURER.size:
        return (_SOURCE_NAMES.get(manufacturer[0]) if manufacturer else None), None
    code, t = _MANUFACTURER.unpack_from(manufacturer)
    return _SOURCE_NAMES.get(code), t * 1e-4


def describe_emcy(error_code: int, error_register: int, manufacturer: bytes) -> str:
    """An EMCY for a person: ``0x8100 communication (source: sync), register 0x11``."""
    name = EMCY_NAMES.get(error_code, "unknown code")
    source, _ = emcy_source(manufacturer)
    return f"0x{error_code:04X} {name}" + (f" (source: {source})" if source else "") + f", register 0x{error_register:02X}"

"""bus/cia402.py, the drive profile both ends share: exact bits, python canopen's p402 tables as
the independent reference, and the master's enable sequence run against the emulated drive."""

from __future__ import annotations

import itertools

import pytest
from canopen.profiles.p402 import State402

from bus import cia402, codec
from bus.cia402 import State, command_of, describe_emcy, encode_statusword, state_of
from bus.ids import NmtState
from tests.test_plant_units import make_drive


def canopen_name(s: State) -> str:
    return s.name.replace("_", " ")


def canopen_state(sw: int) -> str | None:
    for name, (mask, value) in State402.SW_MASK.items():
        if sw & mask == value:
            return name
    return None


def test_statusword_exact_bits():
    assert encode_statusword(State.SWITCH_ON_DISABLED) == 0x0040
    assert encode_statusword(State.READY_TO_SWITCH_ON, voltage_enabled=True, remote=True) == 0x0231
    assert encode_statusword(State.OPERATION_ENABLED, voltage_enabled=True, remote=True, target_reached=True) == 0x0637
    assert encode_statusword(State.OPERATION_ENABLED, voltage_enabled=True, remote=True, internal_limit=True,
                             target_reached=True) == 0x0E37
    assert encode_statusword(State.FAULT, remote=True) == 0x0208
    assert encode_statusword(State.QUICK_STOP_ACTIVE, voltage_enabled=True) == 0x0017


@pytest.mark.parametrize("state", list(State))
def test_every_state_reads_back_whatever_its_flags(state: State):
    for flags in itertools.product((False, True), repeat=4):
        sw = encode_statusword(state, **dict(zip(("voltage_enabled", "remote", "internal_limit", "target_reached"), flags)))
        assert state_of(sw) == state, hex(sw)
        assert canopen_state(sw) == canopen_name(state), hex(sw)  # and python canopen reads the same state


def test_state_of_agrees_with_canopen_on_every_statusword():
    for sw in range(0x10000):
        theirs = canopen_state(sw)
        if theirs is not None:
            assert canopen_name(state_of(sw)) == theirs, hex(sw)
        else:  # a pattern of no state: no torque from it
            assert state_of(sw) == State.NOT_READY_TO_SWITCH_ON, hex(sw)


def test_controlwords_are_canopens_and_decode_to_their_command():
    codes = State402.CW_COMMANDS_CODE
    assert (cia402.CW_DISABLE_VOLTAGE, cia402.CW_QUICK_STOP, cia402.CW_SHUTDOWN, cia402.CW_SWITCH_ON,
            cia402.CW_ENABLE_OPERATION, cia402.CW_FAULT_RESET) == (
        codes["DISABLE VOLTAGE"], codes["QUICK STOP ACTIVE"], codes["READY TO SWITCH ON"], codes["SWITCHED ON"],
        codes["OPERATION ENABLED"], codes["SWITCH ON DISABLED"])
    assert [command_of(cw) for cw in (0x00, 0x02, 0x06, 0x07, 0x0F)] == [
        "disable_voltage", "quick_stop", "shutdown", "switch_on", "enable_operation"]
    # a fault reset is bit 7's rising edge, acted on by a drive in FAULT; to any other state 0x80
    # (bit 1 low) is disable voltage, and bit 7 beside another command's bits is no command
    assert command_of(0x80) == "disable_voltage" and command_of(0x86) == "fault_reset"
    # bits outside 0-3 and 7 do not matter; "x0xx" quick stop and "xx0x" disable voltage win
    assert command_of(0x0F | 0x7F00) == "enable_operation" and command_of(0x0B) == "quick_stop"
    assert command_of(0x0D) == "disable_voltage"


def test_each_state_on_the_way_gets_canopens_controlword_for_its_next_state():
    # the master's table against python canopen's own transition table (READY TO SWITCH ON: we
    # send 0x0F, transitions 3 + 4 at once, which canopen reaches with 0x07 then 0x0F)
    for state, cw in cia402.NEXT_CONTROLWORD.items():
        nxt = State402.NEXTSTATE2ANY.get(canopen_name(state))
        if state == State.FAULT:
            assert cw == State402.TRANSITIONTABLE[("FAULT", "SWITCH ON DISABLED")]
        elif state in (State.SWITCH_ON_DISABLED, State.SWITCHED_ON):
            assert cw == State402.TRANSITIONTABLE[(canopen_name(state), nxt)], state
        elif state == State.QUICK_STOP_ACTIVE:
            assert cw == State402.TRANSITIONTABLE[("QUICK STOP ACTIVE", "OPERATION ENABLED")]
        elif state == State.READY_TO_SWITCH_ON:
            assert cw == cia402.CW_ENABLE_OPERATION
    assert set(cia402.NEXT_CONTROLWORD) == set(State)


@pytest.mark.parametrize("start", [State.SWITCH_ON_DISABLED, State.FAULT, State.QUICK_STOP_ACTIVE])
def test_the_masters_sequence_enables_the_emulated_drive(start: State):
    """One role against the other: the controlword the master picks from each statusword, sent to
    the emulator's drive as RPDOs and applied at SYNCs, ends in OPERATION ENABLED."""
    d = make_drive()
    if start == State.FAULT:
        d.fault(cia402.EMCY_GENERIC, cia402.ERR_REG_GENERIC, 0.0, "injected")
    elif start == State.QUICK_STOP_ACTIVE:
        for cw in (0x06, 0x0F, 0x02):
            d.write_controlword(cw)
    assert d.state == start
    seen = [state_of(d.statusword)]
    for k in range(6):
        d.on_rpdo(cia402.NEXT_CONTROLWORD[seen[-1]], 0)
        d.on_sync(0.001 * (k + 1))
        seen.append(state_of(d.statusword))
        if seen[-1] == State.OPERATION_ENABLED:
            break
    assert seen[-1] == State.OPERATION_ENABLED and len(seen) <= 4, seen
    assert d.counters["ignored_controlwords"] == 0 and not d.brake_engaged


def test_live_states_are_those_with_the_power_stage_on():
    d = make_drive()
    for cw in (0x06, 0x07, 0x0F):
        d.write_controlword(cw)
        assert (state_of(d.statusword) in cia402.LIVE) == (d.state != State.READY_TO_SWITCH_ON)
    d.write_controlword(0x02)
    assert state_of(d.statusword) in cia402.LIVE  # braking
    d.fault(cia402.EMCY_GENERIC, cia402.ERR_REG_GENERIC, 0.0, "injected")
    assert state_of(d.statusword) not in cia402.LIVE


def test_emcy_manufacturer_bytes():
    assert cia402.emcy_manufacturer("sync", 1.23456) == bytes([1]) + (12345).to_bytes(4, "little")
    assert cia402.emcy_manufacturer("nobody", -1.0) == bytes(5)  # unknown source, clamped time
    assert cia402.emcy_manufacturer("nmt", 1e9) == bytes([10, 0xFF, 0xFF, 0xFF, 0xFF])  # saturates
    assert cia402.emcy_source(cia402.emcy_manufacturer("torque", 2.5)) == ("torque", 2.5)
    assert cia402.emcy_source(b"") == (None, None) and cia402.emcy_source(bytes([3])) == ("heartbeat", None)


def test_emcy_described_by_code_and_source():
    assert describe_emcy(0x8100, 0x11, bytes([1, 0, 0, 0, 0])) == "0x8100 communication (source: sync), register 0x11"
    assert describe_emcy(0x8250, 0x11, bytes([2, 9, 9, 9, 9])) == "0x8250 RPDO timeout (source: rpdo), register 0x11"
    assert describe_emcy(0x1234, 0x01, bytes(5)) == "0x1234 unknown code, register 0x01"
    assert describe_emcy(0x8311, 0x21, b"") == "0x8311 excess torque, register 0x21"


def test_the_dbc_names_every_emcy_code_and_nmt_state_as_the_profile_does():
    """One definition: each EMCY_* code of the profile has its name in every node's EMCY value
    table of the DBC (which bus dump --decode prints), all seven tables are the same, and the
    DBC's NMT state tables are bus/ids.py's NmtState."""
    codes = {v for k, v in vars(cia402).items() if k.startswith("EMCY_") and isinstance(v, int)}
    assert codes == set(cia402.EMCY_NAMES)
    for name in [f"DRIVE{n}" for n in range(1, 7)] + ["FTS"]:
        m = codec.DATABASE.get_message_by_name(f"{name}_EMCY")
        choices = {int(v): str(n) for v, n in m.get_signal_by_name(f"{name}_ErrorCode").choices.items()}
        assert choices == cia402.EMCY_NAMES, name
        hb = codec.DATABASE.get_message_by_name(f"{name}_HEARTBEAT").get_signal_by_name(f"{name}_NmtState")
        assert {int(v): str(n) for v, n in hb.choices.items()} == {s.value: s.name for s in NmtState}, name
    decoded = codec.DATABASE.decode_message(0x83, bytes([0x50, 0x82, 0x11, 2, 0, 0, 0, 0]), decode_choices=True)
    assert decoded["DRIVE3_ErrorCode"] == "RPDO timeout"

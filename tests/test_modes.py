"""The servo's mode rules (tests/oracles/servo/modes.py, the oracle of the core's), each on its own; where a drive answers,
the emulator's real CiA 402 state machine does (tests/oracles/plant/drive.py), as on the bus."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus import ids
from bus.cia402 import CW_DISABLE_VOLTAGE, CW_FAULT_RESET, CW_QUICK_STOP, CW_SHUTDOWN, State, state_of
from tests.oracles.servo import modes
from tests.oracles.servo.modes import FAULT_QUICK_STOP_S, FAULT_RESET_CYCLES, SHUTDOWN_ACK_CYCLES, Mode
from tests.oracles.plant.drive import Drive, DriveParams

T = 1e-3


def drive(node: int) -> Drive:
    d = Drive(DriveParams(node=node, gear_ratio=50.0, encoder_cpr=1000, rated_torque_mNm=400, max_torque_permille=2000,
                          current_loop_tau_s=0.0003, rpdo_watchdog_periods=0, sync_timeout_s=0.0, quick_stop_option=6,
                          quick_stop_damping_Nms=50.0, over_torque_fault=False, position_limit_inc=None, has_brake=True))
    d.on_nmt(ids.NmtState.OPERATIONAL)
    d.set_mode(10)
    return d


def states_of(drives: list[Drive]) -> list[State]:
    return [state_of(d.statusword) for d in drives]


def enable(drives: list[Drive], timeout_s: float = 1.0, cycles: int = 100):
    """The servo's ENABLING cycles against real drives: controlwords latched, applied at SYNC.
    Returns (the cycle it ended at, its last step, the fault resets)."""
    resets: dict[int, int] = {}
    for k in range(1, cycles + 1):
        step = modes.enabling(states_of(drives), k, resets, T, timeout_s)
        if step.fault or step.enabled:
            return k, step, resets
        for d, cw in zip(drives, step.controlwords):
            d.on_rpdo(cw, 0)
            d.on_sync(k * T)
    return cycles, step, resets


def test_enabling_steps_every_drive_through_cia402_to_operation_enabled():
    drives = [drive(n) for n in range(1, 7)]
    k, step, resets = enable(drives)
    assert step.enabled and step.fault is None and not resets
    assert k == 3  # shutdown, then enable operation (switch on and enable at once), then seen enabled
    assert all(d.enabled for d in drives)


def test_a_drive_found_in_fault_gets_one_reset_and_is_enabled_after_it():
    drives = [drive(n) for n in range(1, 4)]
    drives[1].fault(0x8100, 0x11, 0.0, "sync")  # left in FAULT by an earlier master's crash
    resets: dict[int, int] = {}
    first = modes.enabling(states_of(drives), 1, resets, T, 1.0)
    assert first.fault_resets == [1] and resets == {1: 1} and first.controlwords[1] == CW_FAULT_RESET
    assert first.fault is None and not first.enabled
    k, step, resets = enable(drives)
    assert step.enabled and resets == {1: 1}  # reset once, not again
    assert all(d.enabled for d in drives)


def test_a_drive_that_stays_in_fault_after_its_reset_is_a_fault_naming_it():
    states = [State.OPERATION_ENABLED, State.FAULT]
    resets = {1: 3}  # reset at cycle 3
    assert modes.enabling(states, 3 + FAULT_RESET_CYCLES, resets, T, 1.0).fault is None
    step = modes.enabling(states, 4 + FAULT_RESET_CYCLES, resets, T, 1.0)
    assert step.fault == "drive 2 stays in FAULT after a fault reset" and not step.enabled and not step.controlwords


def test_enabling_past_its_timeout_is_a_fault_listing_the_states():
    states = [State.OPERATION_ENABLED, State.SWITCHED_ON]
    assert modes.enabling(states, 500, {}, T, 0.5).fault is None
    step = modes.enabling(states, 501, {}, T, 0.5)
    assert step.fault == "drives not OPERATION_ENABLED within 0.5 s: ['OPERATION_ENABLED', 'SWITCHED_ON']"


def test_stopping_holds_until_the_arm_is_still_after_a_few_cycles_or_the_timeout():
    still, moving = np.full(6, 0.01), np.array([0.0, 0.0, 0.3, 0.0, 0.0, 0.0])
    assert modes.stop_holding(modes.STOP_MIN_CYCLES, still, T, 2.0)  # still, but only just begun
    assert not modes.stop_holding(modes.STOP_MIN_CYCLES + 1, still, T, 2.0)
    assert modes.stop_holding(2000, moving, T, 2.0)
    assert not modes.stop_holding(2001, moving, T, 2.0)  # moving, but out of time


def test_shutdown_is_done_when_every_drive_says_so_and_a_fault_when_they_do_not():
    drives = [drive(n) for n in range(1, 3)]
    enable(drives)
    for d in drives:  # the shutdown, latched, applied at the next SYNC
        d.on_rpdo(CW_SHUTDOWN, 0)
    assert modes.shutdown_done(states_of(drives), 1) == (False, None)
    for d in drives:
        d.on_sync(1.0)
    assert modes.shutdown_done(states_of(drives), 2) == (True, None)
    stuck = [State.READY_TO_SWITCH_ON, State.OPERATION_ENABLED]
    assert modes.shutdown_done(stuck, SHUTDOWN_ACK_CYCLES) == (False, None)
    done, why = modes.shutdown_done(stuck, SHUTDOWN_ACK_CYCLES + 1)
    assert not done and why == (f"drives did not acknowledge the shutdown within {SHUTDOWN_ACK_CYCLES} cycles: "
                                "['READY_TO_SWITCH_ON', 'OPERATION_ENABLED']")


@pytest.mark.parametrize("qd, quick_stop_cycles", [
    (np.zeros(6), 3),  # still: quick stop for three cycles (the drives latch at SYNC), then off
    (np.full(6, 0.5), round(FAULT_QUICK_STOP_S / T) - 1),  # moving: braking for at most 0.3 s
    (np.full(6, math.nan), round(FAULT_QUICK_STOP_S / T) - 1),  # no trustworthy speed: as moving
])
def test_the_fault_reaction_brakes_while_the_arm_moves_then_disables_voltage(qd, quick_stop_cycles):
    words = [modes.fault_reaction(k, qd, T) for k in range(1, 400)]
    assert words[:quick_stop_cycles] == [CW_QUICK_STOP] * quick_stop_cycles
    assert set(words[quick_stop_cycles:]) == {CW_DISABLE_VOLTAGE}


def test_the_fault_reaction_takes_a_real_drive_to_a_safe_state():
    d = drive(1)
    enable([d])
    k = 0
    for k in range(1, 400):
        d.on_rpdo(modes.fault_reaction(k, np.zeros(6), T), 0)
        d.on_sync(k * T)
        if state_of(d.statusword) not in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE, State.SWITCHED_ON):
            break
    assert state_of(d.statusword) == State.SWITCH_ON_DISABLED and d.brake_engaged and k <= 5


def test_mode_sets():
    assert Mode.WAIT_COEFFS not in modes.ACTING and Mode.STOPPING not in modes.ACTING  # no law torque
    assert modes.ENDED == {Mode.FAULT, Mode.DONE} and not modes.ENDED & modes.STOPPABLE

"""The servo's modes and the rules that move between them (pure functions, no I/O).

the servo core (core/src/servo_core.cpp) runs one mode per cycle (its docstring and docs/controller.md,
"Declared behaviour"); the rules that decide when the drives are enabled, when a stop is
complete, how a fault brakes and when stale coefficients force a safe hold live here, each
taking what the cycle knows and returning what to do, so that each is tested on its own
(tests/test_modes.py) beside the scenarios that drive them through the real emulator.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from bus.cia402 import CW_DISABLE_VOLTAGE, CW_QUICK_STOP, NEXT_CONTROLWORD, State

# A fault reset (controlword 0x80) takes effect at the drive's next SYNC and shows in the feedback
# one SYNC later; a drive still in FAULT this many cycles after its reset will not recover.
FAULT_RESET_CYCLES = 10
SHUTDOWN_ACK_CYCLES = 20  # cycles for every drive to report the shutdown (it needs 2: latched at SYNC)
FAULT_QUICK_STOP_S = 0.3  # fault reaction: quick stop at most this long, then disable voltage
STILL_RAD_S = 0.02  # stopping: the arm is still when no joint moves faster than this
STOP_MIN_CYCLES = 5  # ... and it has been held for more cycles than this
BRAKING_RAD_S = 0.05  # fault reaction: the arm still moves (quick stop goes on) above this


class Mode(Enum):
    WAIT_COEFFS = 0
    ENABLING = 1
    SETTLING = 2
    RUNNING = 3
    SAFE_HOLD = 4
    STOPPING = 5
    DONE = 6
    FAULT = 7


ACTING = frozenset({Mode.RUNNING, Mode.SETTLING, Mode.SAFE_HOLD, Mode.ENABLING})  # torque from the law
STOPPABLE = frozenset({Mode.WAIT_COEFFS, Mode.ENABLING, Mode.SETTLING, Mode.RUNNING, Mode.SAFE_HOLD})
ENDED = frozenset({Mode.FAULT, Mode.DONE})


def names(states: list[State]) -> list[str]:
    return [s.name for s in states]


@dataclass(frozen=True)
class EnableStep:
    """One ENABLING cycle: the controlwords, the drives that got their one fault reset now, and
    either a fault or whether every drive is OPERATION_ENABLED."""
    controlwords: list[int]
    fault_resets: list[int]  # drive indices, reset this cycle
    fault: str | None
    enabled: bool


def enabling(states: list[State], cycle: int, fault_resets: dict[int, int], period_s: float,
             timeout_s: float) -> EnableStep:
    """Cycle ``cycle`` (1, 2, ...) of stepping every drive to OPERATION_ENABLED (CiA 402's
    sequence, :data:`~bus.cia402.NEXT_CONTROLWORD`). A drive found in FAULT (left by an earlier
    master) gets one fault reset, recorded in ``fault_resets`` (drive -> cycle); still in FAULT
    :data:`FAULT_RESET_CYCLES` after it, or not all enabled within ``timeout_s``: a fault."""
    reset_now: list[int] = []
    for j, s in enumerate(states):
        if s != State.FAULT:
            continue
        if j not in fault_resets:
            fault_resets[j] = cycle
            reset_now.append(j)
        elif cycle - fault_resets[j] > FAULT_RESET_CYCLES:
            return EnableStep([], reset_now, f"drive {j + 1} stays in FAULT after a fault reset", False)
    if cycle * period_s > timeout_s:
        return EnableStep([], reset_now, f"drives not OPERATION_ENABLED within {timeout_s} s: {names(states)}", False)
    return EnableStep([NEXT_CONTROLWORD[s] for s in states], reset_now, None,
                      all(s == State.OPERATION_ENABLED for s in states))


def stop_holding(stop_cycle: int, qd: np.ndarray, period_s: float, timeout_s: float) -> bool:
    """STOPPING, cycle ``stop_cycle`` of holding the pose: go on holding? Until the arm is still
    (after a few cycles), or for at most ``timeout_s``; then the drives are shut down."""
    still = np.abs(qd).max() < STILL_RAD_S
    return not ((still and stop_cycle > STOP_MIN_CYCLES) or stop_cycle * period_s > timeout_s)


def shutdown_done(states: list[State], shutdown_cycle: int) -> tuple[bool, str | None]:
    """STOPPING after the shutdown was sent (cycle ``shutdown_cycle``, 1, 2, ...): (every drive
    says so: DONE, or a fault when they do not within :data:`SHUTDOWN_ACK_CYCLES`)."""
    if all(s in (State.READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED) for s in states):
        return True, None
    if shutdown_cycle > SHUTDOWN_ACK_CYCLES:
        return False, f"drives did not acknowledge the shutdown within {SHUTDOWN_ACK_CYCLES} cycles: {names(states)}"
    return False, None


def fault_reaction(fault_cycle: int, qd: np.ndarray, period_s: float) -> int:
    """The controlword of cycle ``fault_cycle`` (1, 2, ...) in FAULT, CiA 402's fault reaction in
    two steps: quick stop (the drives brake the joints) while the arm still moves, for at most
    :data:`FAULT_QUICK_STOP_S` (and for at least 3 cycles); then disable voltage (power stage off,
    brakes on), the state the run ends in."""
    moving = not np.isfinite(qd).all() or np.abs(qd).max() > BRAKING_RAD_S
    braking = fault_cycle * period_s < FAULT_QUICK_STOP_S and (fault_cycle <= 3 or moving)
    return CW_QUICK_STOP if braking else CW_DISABLE_VOLTAGE


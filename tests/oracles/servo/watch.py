"""The servo's declared rules for what the nodes on the bus say (pure functions, no I/O).

Each takes what one cycle heard (or the state kept across cycles) and returns the reason of a
FAULT, or None; the loop decides in which of its modes a rule applies (docs/controller.md,
"Declared behaviour") and what a fault then does. Kept apart so that every rule is tested on its
own (tests/test_watch.py), beside the scenarios that trip them through the real emulator.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from bus.cia402 import State, describe_emcy
from bus.ids import NmtState


def feedback_silence(missing: np.ndarray, answered: np.ndarray) -> np.ndarray:
    """Cycles without a frame from each drive: reset by any answer, even a late one (loss is
    silence, not lateness)."""
    return np.where(answered, 0, missing + 1)


def feedback_loss(missing: np.ndarray, limit_cycles: int) -> str | None:
    """A drive silent for ``limit_cycles`` (``servo.feedback_loss_fault_s``)."""
    if missing.max() < limit_cycles:
        return None
    j = int(np.argmax(missing))
    return f"feedback lost from drive {j + 1} for {int(missing[j])} cycles"


def encoder_jump(error_rad: np.ndarray, over_s: np.ndarray | float, max_speed_rad_s: float,
                 margin_rad: float, late: bool = False) -> str | None:
    """A sample farther from the observer's prediction than any real motion takes it: over an
    interval T a joint moves at most ``max_speed * T`` and the prediction at most as far, so
    ``|sample - prediction| > 2 max_speed T + margin`` is an encoder (or its frame) gone wrong -
    named as such, not as the velocity estimate it becomes a cycle later. ``over_s``: the
    interval each joint was predicted over (a scalar when one for all)."""
    worst = np.abs(error_rad)
    shortest = over_s if isinstance(over_s, float) else float(over_s.min())
    if float(worst.max()) <= 2.0 * max_speed_rad_s * shortest + margin_rad:  # the usual case: ~2 us
        return None
    T = np.broadcast_to(np.asarray(over_s, dtype=float), worst.shape)
    limit = 2.0 * max_speed_rad_s * T + margin_rad
    j = int(np.argmax(worst - limit))
    if worst[j] <= limit[j]:
        return None
    return (f"joint {j + 1}: its {'late ' if late else ''}sample is {error_rad[j]:+.4f} rad from the prediction "
            f"after {1e3 * T[j]:.1f} ms, beyond the {limit[j]:.4f} rad that {max_speed_rad_s:g} rad/s allows "
            f"(an encoder jump?)")


def drive_emcy(emcy: Iterable[tuple[int, int, int, bytes]], n_drives: int) -> str | None:
    """The first EMCY of a drive this cycle (code 0, "error reset / no error", is none)."""
    for node, code, register, manufacturer in emcy:
        if code != 0 and node <= n_drives:
            return f"EMCY from drive {node}: {describe_emcy(code, register, manufacturer)}"
    return None


def other_node_emcys(emcy: Iterable[tuple[int, int, int, bytes]], n_drives: int) -> list[tuple[int, int, str]]:
    """``(node, code, description)`` of the EMCYs of the other nodes (the F/T sensor): no fault of
    the drives, but counted and said."""
    return [(node, code, describe_emcy(code, register, manufacturer))
            for node, code, register, manufacturer in emcy if code != 0 and node > n_drives]


def drive_in_fault(states: list[State]) -> str | None:
    """A drive whose statusword says FAULT."""
    return f"drive {states.index(State.FAULT) + 1} reports FAULT" if State.FAULT in states else None


def nmt_name(state: int) -> str:
    try:
        return NmtState(state).name
    except ValueError:
        return f"state 0x{state:02X} (not CiA 301's)"


def heartbeat_state(heartbeats: Iterable[tuple[int, int]], n_drives: int) -> str | None:
    """A drive's heartbeat that says it left NMT operational (a reset, a stop)."""
    for node, state in heartbeats:
        if node <= n_drives and state != NmtState.OPERATIONAL:
            return f"drive {node}: its heartbeat reports NMT {nmt_name(state)}"
    return None


def heartbeat_silence(producer_ms: Mapping[int, int], seen_at_sync: Mapping[int, int], sync_count: int,
                      period_s: float, timeout_periods: float) -> str | None:
    """A drive heard once and then silent for ``timeout_periods`` of its producer time (0x1017);
    its age counts the SYNCs sent since (a skipped deadline is not counted: a stall of the servo
    itself never reads as a silent drive). ``timeout_periods`` 0: off."""
    if timeout_periods <= 0:
        return None
    for node, ms in producer_ms.items():
        seen = seen_at_sync.get(node)
        if ms <= 0 or seen is None:
            continue
        silent_s = (sync_count - seen) * period_s
        if silent_s > timeout_periods * ms * 1e-3:
            return f"drive {node}: no heartbeat for {silent_s * 1e3:.0f} ms (its producer time {ms} ms)"
    return None

"""Listen before talking: a role that joins a bus already taken by another of its kind says so.

Two emulators on one bus answer every SYNC twice; two masters each SYNC and command the same
drives. Runs side by side on one channel used to corrupt each other without a word (two
``opspace run`` on the default channel: a following-error fault in one, an SDO error about
"another SDO client" in the other). So before its first frame each role listens for
``LISTEN_S``: the emulator for frames that a node with one of its node ids sends (its
heartbeats come every 100 ms, TPDOs at every SYNC), the master for frames only a master sends
(NMT, SYNC, RPDOs, SDO requests, node 127's heartbeat). Either heard is an :class:`InitError`
naming the frame. It cannot see a peer that is silent in that window (a lockstep emulator
whose master has not started): a check at start-up, not an arbitration.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable

import can

from bus import ids
from bus.errors import InitError

LISTEN_S = 0.2  # two heartbeat periods of the emulated nodes


def first_heard(bus: can.BusABC, window_s: float, taken: Callable[[int], bool]) -> can.Message | None:
    """The first standard data frame within ``window_s`` whose COB-ID ``taken`` accepts, or None."""
    end = time.monotonic() + window_s
    while (left := end - time.monotonic()) > 0:
        msg = bus.recv(left)
        if msg is not None and not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id) \
                and taken(msg.arbitration_id):
            return msg
    return None


def _name(msg: can.Message) -> str:
    kind, node = ids.classify(msg.arbitration_id) or ("frame", 0)
    return f"{kind} 0x{msg.arbitration_id:03X}" + (f" from node {node}" if node else "")


def claim_as_nodes(bus: can.BusABC, node_ids: Iterable[int], where: str, window_s: float = LISTEN_S) -> None:
    """Before the emulator's boot-up frames: no other node may answer with one of ``node_ids``."""
    mine = set(node_ids)
    msg = first_heard(bus, window_s, lambda cid: ids.sent_by_node(cid) and (cid & 0x7F) in mine)
    if msg is not None:
        raise InitError(f"the bus {where} is in use: {_name(msg)} heard, one of this emulator's node ids "
                        "(another emulator on it? give this one another --can-channel)")


def claim_as_master(bus: can.BusABC, where: str, window_s: float = LISTEN_S) -> None:
    """Before the master's first frame: no other master may be driving the bus."""
    msg = first_heard(bus, window_s, ids.sent_by_master)
    if msg is not None:
        raise InitError(f"the bus {where} has another CANopen master: {_name(msg)} heard "
                        "(another servo or run on it? give this one another --can-channel)")

"""CANopen COB-IDs (function code + node id) used on the opspace bus, and their priorities.

The bus follows the CANopen predefined connection set: an 11-bit identifier is a 4-bit function
code followed by a 7-bit node id, and a lower identifier wins arbitration. So NMT beats SYNC,
SYNC beats every EMCY, EMCY beats feedback (TPDO1), feedback beats commands (RPDO1), and
configuration traffic (SDO) and heartbeats come last, as on a real CiA 402 network.

Nodes: the joint drives are 1..n (drive j on node j + 1), the wrist force/torque sensor is the
node after the last drive (7 for a six-joint arm, 8 for a seven-joint one), and the master (the
servo level) produces its heartbeat as node 127. Up to 8 drives (the core's kMaxJoints).
"""

from __future__ import annotations

from enum import IntEnum


class Function(IntEnum):
    """CANopen function codes (the COB-ID of node 0)."""

    NMT = 0x000
    SYNC = 0x080
    EMCY = 0x080
    TPDO1 = 0x180
    RPDO1 = 0x200
    TPDO2 = 0x280
    RPDO2 = 0x300
    SDO_TX = 0x580  # server -> client (drive answers)
    SDO_RX = 0x600  # client -> server (master requests)
    HEARTBEAT = 0x700


class NmtCommand(IntEnum):
    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(IntEnum):
    """States as reported in the heartbeat byte."""

    BOOTUP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


MAX_DRIVES = 8
MASTER_NODE = 127


def drive_nodes(n_drives: int) -> tuple[int, ...]:
    """The drives' node ids for an arm of ``n_drives`` joints."""
    return tuple(range(1, n_drives + 1))


def ft_node(n_drives: int) -> int:
    """The wrist F/T sensor's node id: the one after the last drive's."""
    return n_drives + 1


# the six-joint layout (the PUMA 560's, the UR5's; what tests of a six-joint bus address)
DRIVE_NODES: tuple[int, ...] = drive_nodes(6)
FT_NODE = ft_node(6)

NMT_ID = Function.NMT.value
SYNC_ID = Function.SYNC.value
# the function-code bases as plain ints, and the masks that split a COB-ID (for per-frame paths)
EMCY_BASE, TPDO1_BASE, RPDO1_BASE, TPDO2_BASE = (Function.EMCY.value, Function.TPDO1.value, Function.RPDO1.value,
                                                 Function.TPDO2.value)
HEARTBEAT_BASE = Function.HEARTBEAT.value
FUNCTION_MASK, NODE_MASK = 0x780, 0x07F


def cob_id(function: Function, node: int) -> int:
    """COB-ID of ``function`` for ``node`` (1..127)."""
    if function in (Function.NMT,) or (function == Function.SYNC and node == 0):
        return int(function)
    if not 1 <= node <= 127:
        raise ValueError(f"CANopen node id must be 1..127, got {node}")
    return int(function) + node


_BY_BASE = {
    Function.EMCY.value: "EMCY",
    Function.TPDO1.value: "TPDO1",
    Function.RPDO1.value: "RPDO1",
    Function.TPDO2.value: "TPDO2",
    Function.RPDO2.value: "RPDO2",
    Function.SDO_TX.value: "SDO_TX",
    Function.SDO_RX.value: "SDO_RX",
    Function.HEARTBEAT.value: "HEARTBEAT",
}


def classify(can_id: int) -> tuple[str, int] | None:
    """``(kind, node)`` for an 11-bit COB-ID of the predefined set, or ``None``.

    ``kind`` is one of NMT, SYNC, EMCY, TPDO1, RPDO1, TPDO2, RPDO2, SDO_TX, SDO_RX, HEARTBEAT.
    """
    if can_id == NMT_ID:
        return ("NMT", 0)
    if can_id == SYNC_ID:
        return ("SYNC", 0)
    if not 0 <= can_id <= 0x7FF:
        return None
    base, node = can_id & 0x780, can_id & 0x07F
    if node == 0:
        return None
    kind = _BY_BASE.get(base)
    return (kind, node) if kind else None


# Frames a slave node transmits (drives 1-6, F/T sensor 7); the master sends the rest.
_NODE_KINDS = {"EMCY", "TPDO1", "TPDO2", "SDO_TX", "HEARTBEAT"}
_MASTER_KINDS = {"NMT", "SYNC", "RPDO1", "RPDO2", "SDO_RX"}


def sent_by_node(can_id: int) -> bool:
    """True for a frame a slave node sends (EMCY, TPDOs, SDO answers, its heartbeat), False for
    the master's (NMT, SYNC, RPDOs, SDO requests, its heartbeat as node 127) and unknown ids."""
    kind = classify(can_id)
    return kind is not None and kind[0] in _NODE_KINDS and kind[1] != MASTER_NODE


def sent_by_master(can_id: int) -> bool:
    """True for a frame only a CANopen master sends: NMT, SYNC, RPDOs, SDO requests, or the
    heartbeat of node 127."""
    kind = classify(can_id)
    return kind is not None and (kind[0] in _MASTER_KINDS or kind == ("HEARTBEAT", MASTER_NODE))


def _exact(can_id: int) -> dict:
    return {"can_id": can_id, "can_mask": 0x7FF, "extended": False}


def slave_acceptance(nodes: list[int] | tuple[int, ...]) -> list[dict]:
    """python-can ``can_filters`` for what the slave ``nodes`` consume (the emulator): NMT, SYNC,
    the master's heartbeat, and each node's RPDO1 and SDO requests. Set on the bus, as a CAN
    controller's acceptance filters, the others' traffic does not wake the node (in the kernel
    on socketcan and udp_loopback)."""
    out = [_exact(NMT_ID), _exact(SYNC_ID), _exact(cob_id(Function.HEARTBEAT, MASTER_NODE))]
    for n in nodes:
        out += [_exact(cob_id(Function.RPDO1, n)), _exact(cob_id(Function.SDO_RX, n))]
    return out


# what a master consumes: every node's EMCY, TPDO1/2, SDO answers and heartbeat (the function
# code under the 0x780 mask, any node; its own SYNC 0x080 shares EMCY's code and is its own echo)
MASTER_ACCEPTANCE = [{"can_id": f.value, "can_mask": FUNCTION_MASK, "extended": False}
                     for f in (Function.EMCY, Function.TPDO1, Function.TPDO2, Function.SDO_TX, Function.HEARTBEAT)]

"""A minimal CiA 402 master for tests: NMT, SYNC, RPDO1 and a feedback collector.

Built on the real codec (bus/codec.py), so the tests exercise the same frame definitions as the
servo. Used to drive ``opspace plant`` step by step in lockstep.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import can

from bus import codec, ids

DRIVES = ids.DRIVE_NODES
FEEDBACK_IDS = {0x180 + n for n in DRIVES} | {0x187, 0x287}


@dataclass
class Cycle:
    """What came back after one SYNC."""

    statusword: dict[int, int] = field(default_factory=dict)
    position: dict[int, int] = field(default_factory=dict)
    frames: list[can.Message] = field(default_factory=list)


class ScriptedMaster:
    def __init__(self, bus: can.BusABC, fd: bool) -> None:
        self.bus = bus
        self.fd = fd
        self.log: list[can.Message] = []  # every frame received, in order

    def send(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_fd=self.fd,
                                  bitrate_switch=self.fd))

    def nmt(self, command: int, node: int = 0) -> None:
        self.send(ids.NMT_ID, codec.encode_nmt(command, node))

    def rpdo(self, node: int, controlword: int, torque_permille: float = 0) -> None:
        data, _ = codec.encode_drive_command(controlword, torque_permille)
        self.send(0x200 + node, data)

    def all_rpdo(self, controlword: int, torques: dict[int, float] | None = None) -> None:
        for n in DRIVES:
            self.rpdo(n, controlword, (torques or {}).get(n, 0))

    def recv_until(self, predicate, timeout: float = 5.0) -> list[can.Message]:
        deadline = time.monotonic() + timeout
        got = []
        while time.monotonic() < deadline:
            m = self.bus.recv(0.05)
            if m is None:
                continue
            self.log.append(m)
            got.append(m)
            if predicate(got):
                return got
        raise AssertionError(f"timed out; received {[hex(m.arbitration_id) for m in got]}")

    def sync(self, expect_feedback: bool = True, ft: bool = True, timeout: float = 5.0) -> Cycle:
        self.send(ids.SYNC_ID, b"")
        want = {0x180 + n for n in DRIVES} | ({0x187, 0x287} if ft else set())
        cycle = Cycle()
        if not expect_feedback:
            return cycle

        def done(frames):
            return want <= {f.arbitration_id for f in frames}

        frames = self.recv_until(done, timeout)
        cycle.frames = frames
        for f in frames:
            if 0x181 <= f.arbitration_id <= 0x186:
                sw, pos = codec.decode_drive_feedback(bytes(f.data))
                cycle.statusword[f.arbitration_id - 0x180] = sw
                cycle.position[f.arbitration_id - 0x180] = pos
        return cycle

    def drain(self, quiet: float = 0.2, max_s: float = 2.0) -> list[can.Message]:
        """Receive until ``quiet`` s pass without a frame, or ``max_s`` in all (heartbeats never stop)."""
        out = []
        deadline = time.monotonic() + max_s
        while time.monotonic() < deadline and (m := self.bus.recv(quiet)) is not None:
            self.log.append(m)
            out.append(m)
        return out


def sdo_read(master: ScriptedMaster, node: int, index: int, subindex: int = 0, timeout: float = 5.0) -> int:
    """Expedited SDO upload (CiA 301): request 0x40, answer 0x4F/0x4B/0x43 with 1/2/4 bytes."""
    import struct
    master.send(0x600 + node, bytes([0x40, index & 0xFF, index >> 8, subindex, 0, 0, 0, 0]))
    frames = master.recv_until(lambda fs: any(f.arbitration_id == 0x580 + node for f in fs), timeout)
    data = bytes(next(f for f in frames if f.arbitration_id == 0x580 + node).data)
    if data[0] == 0x80:
        raise AssertionError(f"SDO abort 0x{struct.unpack('<I', data[4:8])[0]:08X} for 0x{index:04X}:{subindex}")
    size = 4 - ((data[0] >> 2) & 0x3)
    return int.from_bytes(data[4:4 + size], "little", signed=False)


def sdo_write(master: ScriptedMaster, node: int, index: int, subindex: int, value: int, size: int, timeout: float = 5.0) -> None:
    """Expedited SDO download of ``size`` (1, 2 or 4) bytes; raises on an abort."""
    import struct
    cmd = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
    payload = (value & ((1 << (8 * size)) - 1)).to_bytes(size, "little").ljust(4, b"\0")
    master.send(0x600 + node, bytes([cmd, index & 0xFF, index >> 8, subindex]) + payload)
    frames = master.recv_until(lambda fs: any(f.arbitration_id == 0x580 + node for f in fs), timeout)
    data = bytes(next(f for f in frames if f.arbitration_id == 0x580 + node).data)
    if data[0] != 0x60:
        raise AssertionError(f"SDO write 0x{index:04X}:{subindex} answered {data.hex()} "
                             f"(abort 0x{struct.unpack('<I', data[4:8])[0]:08X})")

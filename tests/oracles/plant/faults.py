"""Fault injection from the ``[[plant.faults]]`` plan (pure logic, seeded).

The node asks the injector about every frame it queues (:meth:`delay_s`), is about to send
(:meth:`outgoing`) or has just received (:meth:`incoming`), and once per physics step about timed
faults (:meth:`due`). Every fault that actually happens is recorded as a :class:`FaultEvent` with
its (physics) time and handed to the ``log`` callback, so a run's fault log lists exactly what
was injected, when.

Frame kinds: the emulator sends TPDO1, TPDO2, EMCY, HEARTBEAT, SDO_TX and FT (the sensor's two
frames); it receives SYNC, RPDO1, SDO_RX, NMT, FT_CMD and MASTER_HEARTBEAT. ``any`` matches all.
The random draws use their own generator seeded from the plant seed, so lockstep runs repeat.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass

from plant_emulator.config import FaultSpec


@dataclass(frozen=True)
class FaultEvent:
    t_s: float
    kind: str
    node: int
    frame: str
    detail: str


class FaultInjector:
    def __init__(self, specs: tuple[FaultSpec, ...], seed: int, log: Callable[[FaultEvent], None]) -> None:
        self.specs = specs
        # the specs each per-frame hook looks at (none, the usual case: it returns at once)
        self._frame_specs = tuple(s for s in specs if s.kind in ("drop", "corrupt"))
        self._delay_specs = tuple(s for s in specs if s.kind == "delay")
        self.delays = bool(self._delay_specs)  # the node asks :meth:`delay_s` only then
        self._glitch_specs = tuple((i, s) for i, s in enumerate(specs) if s.kind == "encoder_glitch")
        self.rng = random.Random(seed ^ 0x5EED)
        self.log = log
        self._fired: set[int] = set()
        self._active_end: dict[int, bool] = {}
        self.count = 0

    @staticmethod
    def _window(spec: FaultSpec, t: float) -> bool:
        return spec.at_s <= t < spec.at_s + spec.duration_s

    @staticmethod
    def _matches(spec: FaultSpec, kind: str, node: int) -> bool:
        return spec.frame in ("any", kind) and spec.node in (0, node)

    def _emit(self, t: float, kind: str, node: int, frame: str, detail: str) -> None:
        self.count += 1
        self.log(FaultEvent(t, kind, node, frame, detail))

    def outgoing(self, t: float, kind: str, node: int, data: bytes) -> tuple[bool, bytes]:
        """(send?, payload) for a frame the emulator is about to put on the wire (drop, corrupt)."""
        if not self._frame_specs:
            return True, data
        return self._frame(t, kind, node, data)

    def delay_s(self, t: float, kind: str, node: int) -> float:
        """How long a frame the emulator queues at ``t`` is held back before it may take the wire.

        Asked once per frame, when it is queued: a delayed frame is not delayed again when its
        time comes (asked at each release, a frame in the window was held back for ever)."""
        latency = 0.0
        for spec in self._delay_specs:
            if self._window(spec, t) and self._matches(spec, kind, node):
                latency += spec.latency_s
                self._emit(t, "delay", node, kind, f"+{spec.latency_s * 1e3:.3f} ms")
        return latency

    def incoming(self, t: float, kind: str, node: int, data: bytes) -> tuple[bool, bytes]:
        """(keep?, payload) for a frame the emulator has just received (drop, corrupt)."""
        if not self._frame_specs:
            return True, data
        return self._frame(t, kind, node, data)

    def _frame(self, t: float, kind: str, node: int, data: bytes) -> tuple[bool, bytes]:
        for spec in self._frame_specs:
            if not self._window(spec, t) or not self._matches(spec, kind, node):
                continue
            if self.rng.random() >= spec.probability:
                continue
            if spec.kind == "drop":
                self._emit(t, "drop", node, kind, "frame dropped")
                return False, data
            if data:
                bit = self.rng.randrange(8 * len(data))
                buf = bytearray(data)
                buf[bit // 8] ^= 1 << (bit % 8)
                data = bytes(buf)
                self._emit(t, "corrupt", node, kind, f"bit {bit} flipped")
        return True, data

    def due(self, t: float) -> list[FaultSpec]:
        """One-shot faults whose time has come (drive_fault), each returned once."""
        out = []
        for i, spec in enumerate(self.specs):
            if spec.kind == "drive_fault" and i not in self._fired and t >= spec.at_s:
                self._fired.add(i)
                self._emit(t, "drive_fault", spec.node, "-", f"EMCY 0x{spec.code:04X}")
                out.append(spec)
        return out

    def next_event_s(self, t: float) -> float:
        """The next physics time at which a timed fault starts or ends (inf if none)."""
        times = []
        for i, spec in enumerate(self.specs):
            if spec.kind == "drive_fault" and i not in self._fired:
                times.append(spec.at_s)
            elif spec.kind == "bus_off":
                times += [x for x in (spec.at_s, spec.at_s + spec.duration_s) if x > t]
        return min(times, default=float("inf"))

    def encoder_offset(self, t: float, node: int) -> int:
        off = 0
        for i, spec in self._glitch_specs:
            if spec.node in (0, node):
                active = self._window(spec, t)
                if active != self._active_end.get(i * 100 + node, False):
                    self._active_end[i * 100 + node] = active
                    self._emit(t, "encoder_glitch", node, "TPDO1", ("start " if active else "end ") + f"{spec.offset_inc:+d} inc")
                if active:
                    off += spec.offset_inc
        return off

    def bus_off(self, t: float) -> bool:
        for i, spec in enumerate(self.specs):
            if spec.kind == "bus_off":
                active = self._window(spec, t)
                key = -1 - i
                if active != self._active_end.get(key, False):
                    self._active_end[key] = active
                    self._emit(t, "bus_off", 0, "-", "bus-off" if active else "recovered from bus-off")
                if active:
                    return True
        return False

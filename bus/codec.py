"""Pure, precompiled codecs for the cyclic frames, compiled from ``bus/opspace.dbc``.

The DBC is the one definition of every frame. At import, each cyclic message's signal layout
(start bit, length, signedness, byte order) is compiled once into a :class:`struct.Struct`, and
the layouts of the six drives are checked to be identical. The hot path then packs and unpacks
with ``struct`` only: no per-signal dictionaries, no allocation beyond the result tuple.

Every decoder checks the data length and raises :class:`DecodeError` naming the frame; every
encoder refuses NaN/inf with :class:`EncodeError` and saturates integers to the signal's range
(reporting that it did). Nothing here does I/O.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cantools

from bus.errors import DecodeError, EncodeError, InitError

DBC_PATH = Path(__file__).with_name("opspace.dbc")

try:
    DATABASE = cantools.database.load_file(str(DBC_PATH), strict=True)
except Exception as exc:  # a broken package is an init failure, not a decode error
    raise InitError(f"cannot load the bus definition {DBC_PATH}: {exc}") from exc

_STRUCT_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
                 (32, False): "I", (32, True): "i", (64, False): "Q", (64, True): "q"}


@dataclass(frozen=True)
class FrameLayout:
    """A message's byte layout, compiled from the DBC."""

    name: str
    dlc: int
    fields: tuple[str, ...]
    packer: struct.Struct
    raw_min: tuple[int, ...]
    raw_max: tuple[int, ...]
    scale: tuple[float, ...]

    def check_length(self, data: bytes | bytearray | memoryview, can_id: int) -> None:
        if len(data) != self.dlc:
            raise DecodeError(f"{self.name} (0x{can_id:03X})", f"data length {len(data)}, expected {self.dlc}")


def compile_layout(message_name: str, prefix: str = "") -> FrameLayout:
    """Compile ``message_name``'s signals into a little-endian struct (byte-aligned signals only)."""
    msg = DATABASE.get_message_by_name(message_name)
    fmt = ["<"]
    cursor = 0
    fields, mins, maxs, scales = [], [], [], []
    for sig in sorted(msg.signals, key=lambda s: s.start):
        if sig.byte_order != "little_endian" or sig.start % 8:
            raise InitError(f"{message_name}.{sig.name}: only byte-aligned little-endian signals are compiled")
        if sig.start > cursor:
            fmt.append(f"{(sig.start - cursor) // 8}x")
        if (sig.length, sig.is_signed) in _STRUCT_CODES:
            fmt.append(_STRUCT_CODES[(sig.length, sig.is_signed)])
        elif not sig.is_signed and sig.length % 8 == 0:
            fmt.append(f"{sig.length // 8}s")  # opaque bytes (EMCY manufacturer field)
        else:
            raise InitError(f"{message_name}.{sig.name}: unsupported signal length {sig.length}")
        cursor = sig.start + sig.length
        fields.append(sig.name[len(prefix):] if prefix and sig.name.startswith(prefix) else sig.name)
        lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
        hi = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
        mins.append(lo)
        maxs.append(hi)
        scales.append(float(sig.scale))
    if cursor < 8 * msg.length:
        fmt.append(f"{msg.length - cursor // 8}x")
    packer = struct.Struct("".join(fmt))
    if packer.size != msg.length:
        raise InitError(f"{message_name}: compiled size {packer.size} != DLC {msg.length}")
    return FrameLayout(message_name, msg.length, tuple(fields), packer, tuple(mins), tuple(maxs), tuple(scales))


def _shared_layout(kind: str, nodes: range) -> FrameLayout:
    """The layout of ``DRIVE{n}_{kind}``, checked to be identical for every drive."""
    layouts = [compile_layout(f"DRIVE{n}_{kind}", prefix=f"DRIVE{n}_") for n in nodes]
    first = layouts[0]
    for other in layouts[1:]:
        if (other.packer.format, other.fields, other.scale) != (first.packer.format, first.fields, first.scale):
            raise InitError(f"{other.name} differs from {first.name}: every drive must share one layout")
    return first


DRIVE_COMMAND = _shared_layout("RPDO1", range(1, 7))      # controlword u16, target torque i16
DRIVE_FEEDBACK = _shared_layout("TPDO1", range(1, 7))     # statusword u16, position actual i32
DRIVE_FEEDBACK2 = _shared_layout("TPDO2", range(1, 7))    # velocity actual i32, torque actual i16
EMERGENCY = _shared_layout("EMCY", range(1, 7))           # error code u16, register u8, 5 bytes
HEARTBEAT = compile_layout("MASTER_HEARTBEAT", prefix="MASTER_")
NMT = compile_layout("NMT", prefix="NMT_")
WRENCH_A = compile_layout("FTS_TPDO1", prefix="FTS_")      # Fx, Tx, Fy, Ty counts
WRENCH_B = compile_layout("FTS_TPDO2", prefix="FTS_")      # Fz, Tz counts, status, sample
FT_COMMAND = compile_layout("FTS_RPDO1", prefix="FTS_")

#: F/T calibration implied by the DBC scale factors (counts per unit).
FT_COUNTS_PER_N = round(1.0 / WRENCH_A.scale[WRENCH_A.fields.index("Fx")])
FT_COUNTS_PER_NM = round(1.0 / WRENCH_A.scale[WRENCH_A.fields.index("Tx")])

FT_STATUS_SATURATED = 0x0001
FT_STATUS_BIASED = 0x0002
FT_STATUS_FAULT = 0x8000
FT_CMD_REQUEST_SAMPLE = 0x02
FT_CMD_BIAS = 0x04
FT_CMD_CLEAR_BIAS = 0x05

_I16 = (-(1 << 15), (1 << 15) - 1)
_I32 = (-(1 << 31), (1 << 31) - 1)


def saturate(value: float, lo: int, hi: int, what: str) -> tuple[int, bool]:
    """Round ``value`` to the nearest integer in [lo, hi]; ``(int, saturated)``.

    Raises :class:`EncodeError` for NaN or infinity: a garbage value never becomes a command.
    """
    if not math.isfinite(value):
        raise EncodeError(f"{what}: {value!r} is not a finite number; nothing was encoded")
    r = round(value)
    if r < lo:
        return lo, True
    if r > hi:
        return hi, True
    return int(r), False


# --- drives -----------------------------------------------------------------------------------

_CMD = DRIVE_COMMAND.packer
_FB = DRIVE_FEEDBACK.packer
_FB2 = DRIVE_FEEDBACK2.packer


def encode_drive_command(controlword: int, torque_permille: float) -> tuple[bytes, bool]:
    """RPDO1 payload; the torque (per mille of rated) saturates at the i16 range."""
    t, sat = saturate(torque_permille, *_I16, what="target torque")
    return _CMD.pack(controlword & 0xFFFF, t), sat


def decode_drive_command(data: bytes, can_id: int = 0x200) -> tuple[int, int]:
    DRIVE_COMMAND.check_length(data, can_id)
    return _CMD.unpack(data)


def encode_drive_feedback(statusword: int, position_inc: int) -> bytes:
    p, _ = saturate(position_inc, *_I32, what="position actual")
    return _FB.pack(statusword & 0xFFFF, p)


def decode_drive_feedback(data: bytes, can_id: int = 0x180) -> tuple[int, int]:
    DRIVE_FEEDBACK.check_length(data, can_id)
    return _FB.unpack(data)


def encode_drive_feedback2(velocity_inc_s: float, torque_permille: float) -> bytes:
    v, _ = saturate(velocity_inc_s, *_I32, what="velocity actual")
    t, _ = saturate(torque_permille, *_I16, what="torque actual")
    return _FB2.pack(v, t)


def decode_drive_feedback2(data: bytes, can_id: int = 0x280) -> tuple[int, int]:
    DRIVE_FEEDBACK2.check_length(data, can_id)
    return _FB2.unpack(data)


# --- emergency, heartbeat, NMT ------------------------------------------------------------------

def encode_emergency(error_code: int, error_register: int, manufacturer: bytes = b"\0" * 5) -> bytes:
    return EMERGENCY.packer.pack(error_code & 0xFFFF, error_register & 0xFF, bytes(manufacturer[:5]).ljust(5, b"\0"))


def decode_emergency(data: bytes, can_id: int = 0x080) -> tuple[int, int, bytes]:
    EMERGENCY.check_length(data, can_id)
    return EMERGENCY.packer.unpack(data)


def encode_heartbeat(state: int) -> bytes:
    return HEARTBEAT.packer.pack(state & 0x7F)


def decode_heartbeat(data: bytes, can_id: int = 0x700) -> int:
    HEARTBEAT.check_length(data, can_id)
    return HEARTBEAT.packer.unpack(data)[0]


def encode_nmt(command: int, node: int) -> bytes:
    return NMT.packer.pack(command & 0xFF, node & 0x7F)


def decode_nmt(data: bytes) -> tuple[int, int]:
    NMT.check_length(data, 0x000)
    return NMT.packer.unpack(data)


# --- force/torque sensor ---------------------------------------------------------------------

def encode_wrench(counts: tuple[int, int, int, int, int, int], status: int, sample: int) -> tuple[bytes, bytes]:
    """The two frames of one F/T sample; ``counts`` is (Fx, Fy, Fz, Tx, Ty, Tz), already saturated."""
    fx, fy, fz, tx, ty, tz = counts
    return (WRENCH_A.packer.pack(fx, tx, fy, ty), WRENCH_B.packer.pack(fz, tz, status & 0xFFFF, sample & 0xFFFF))


def decode_wrench_a(data: bytes, can_id: int = 0x187) -> tuple[int, int, int, int]:
    """(Fx, Tx, Fy, Ty) counts."""
    WRENCH_A.check_length(data, can_id)
    return WRENCH_A.packer.unpack(data)


def decode_wrench_b(data: bytes, can_id: int = 0x287) -> tuple[int, int, int, int]:
    """(Fz, Tz, status, sample)."""
    WRENCH_B.check_length(data, can_id)
    return WRENCH_B.packer.unpack(data)


def wrench_counts(wrench_S: Sequence[float]) -> tuple[tuple[int, ...], bool]:
    """Quantize a wrench (Fx, Fy, Fz [N], Tx, Ty, Tz [N m]) to saturated 16-bit counts.
    An array is taken as floats first: rounding numpy scalars made this ~18 us a sample."""
    values = wrench_S.tolist() if hasattr(wrench_S, "tolist") else wrench_S
    lo, hi = _I16
    out, any_sat = [], False
    for i, value in enumerate(values):
        c, sat = saturate(value * (FT_COUNTS_PER_N if i < 3 else FT_COUNTS_PER_NM), lo, hi, "wrench")
        out.append(c)
        any_sat |= sat
    return tuple(out), any_sat


def encode_ft_command(command: int) -> bytes:
    return FT_COMMAND.packer.pack(command & 0xFF)


def decode_ft_command(data: bytes, can_id: int = 0x207) -> int:
    FT_COMMAND.check_length(data, can_id)
    return FT_COMMAND.packer.unpack(data)[0]

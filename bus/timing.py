"""CAN and CAN FD frame lengths with bit stuffing, arbitration and bus load (pure functions).

vcan and udp_loopback deliver frames instantly; a real bus does not. This module computes, for
one concrete frame (its id and data bytes), the exact number of bits on the wire and how long
they take, so the emulator can release its answers when they would have finished on a real bus.

Classic CAN (ISO 11898-1), data frame, 11-bit id::

    SOF ID[11] RTR IDE r0 DLC[4] DATA[8n] CRC[15] | CRCdel ACK ACKdel EOF[7] | IFS[3]
    \\_________ dynamically stuffed: 34 + 8n bits ________/   \\__ 10 fixed __/   \\_3_/

(29-bit id: ``SOF ID[11] SRR IDE ID[18] RTR r1 r0 DLC ...``, 54 + 8n stuffed bits.) After five
equal bits a complementary stuff bit is inserted; stuff bits count towards the next run. The
CRC-15 (polynomial 0x4599, initial value 0) is computed over the unstuffed SOF..DATA bits, and
is itself stuffed, so it is computed here too. The 3-bit intermission is included in a frame's
length, so back-to-back frames tile the wire exactly.

CAN FD (ISO 11898-1:2015)::

    SOF ID[11] RRS IDE FDF res BRS | ESI DLC[4] DATA[8n] | SC[4] CRC[17|21] CRCdel | ACK ACKdel EOF[7] IFS[3]
    \\____ nominal rate _________/  \\________________ data rate ________________/  \\___ nominal rate ___/

Dynamic stuffing covers SOF..DATA; the stuff count and CRC use fixed stuff bits (one before
the stuff count, then one after every four bits), so their bit values do not change the length
and the FD CRC need not be computed. CRC-17 up to 16 data bytes, CRC-21 above. Convention for
the bit-rate switch: the BRS bit is counted at the nominal rate and the CRC delimiter at the data
rate (the real switch points are the sample points within those two bits).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def fd_dlc(length: int) -> int:
    """DLC code for an FD payload of ``length`` bytes (which must be a valid FD length)."""
    try:
        return FD_LENGTHS.index(length)
    except ValueError:
        raise ValueError(f"{length} bytes is not a CAN FD payload length; valid: {FD_LENGTHS}") from None


def _bits(value: int, width: int) -> list[int]:
    return [(value >> (width - 1 - i)) & 1 for i in range(width)]


def crc15(bits: Iterable[int]) -> int:
    """CAN CRC-15 over a bit sequence (polynomial 0x4599, initial value 0)."""
    crc = 0
    for bit in bits:
        nxt = bit ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def count_stuff_bits(bits: Sequence[int], stuff_after_last: bool = True) -> int:
    """Number of stuff bits a transmitter inserts into ``bits`` (5 equal bits -> 1 stuff bit).

    ``stuff_after_last=False`` is for the CAN FD dynamic region: a stuff condition on its very
    last bit is met by the fixed stuff bit that precedes the stuff count, not by a second bit.
    """
    stuffed = 0
    run_bit, run_len = -1, 0
    last = len(bits) - 1
    for i, bit in enumerate(bits):
        if bit == run_bit:
            run_len += 1
        else:
            run_bit, run_len = bit, 1
        if run_len == 5:
            if i < last or stuff_after_last:
                stuffed += 1
            run_bit, run_len = 1 - bit, 1  # the stuff bit starts the next run
    return stuffed


@dataclass(frozen=True)
class FrameBits:
    """Bits of one frame on the wire, split by the rate they are sent at."""

    nominal_bits: int  # at the arbitration (nominal) bit rate, including stuff bits and IFS
    data_bits: int  # at the data bit rate (CAN FD with BRS only), including stuff bits
    stuff_bits: int  # of which: stuff bits (dynamic + fixed)

    @property
    def total_bits(self) -> int:
        return self.nominal_bits + self.data_bits

    def duration_s(self, bitrate: float, data_bitrate: float | None = None) -> float:
        return self.nominal_bits / bitrate + (self.data_bits / (data_bitrate or bitrate))


def _header_bits(can_id: int, extended: bool) -> list[int]:
    if extended:
        return [0] + _bits(can_id >> 18, 11) + [1, 1] + _bits(can_id & 0x3FFFF, 18)
    return [0] + _bits(can_id, 11)


def classic_frame_bits(can_id: int, data: bytes, extended: bool = False, remote: bool = False, dlc: int | None = None) -> FrameBits:
    """Exact bits of a classic CAN frame carrying ``data`` (or a remote frame of ``dlc``)."""
    n = len(data)
    if n > 8:
        raise ValueError(f"classic CAN carries at most 8 data bytes, got {n}")
    code = (dlc if dlc is not None else n) if remote else n
    head = _header_bits(can_id, extended)
    if extended:
        head += [1 if remote else 0, 0, 0]  # RTR r1 r0
    else:
        head += [1 if remote else 0, 0, 0]  # RTR IDE r0
    head += _bits(code, 4)
    payload = [] if remote else [b for byte in data for b in _bits(byte, 8)]
    body = head + payload
    stuffed_region = body + _bits(crc15(body), 15)
    stuff = count_stuff_bits(stuffed_region)
    nominal = len(stuffed_region) + stuff + 10 + 3  # CRCdel ACK ACKdel EOF(7) + IFS(3)
    return FrameBits(nominal, 0, stuff)


def fd_frame_bits(can_id: int, data: bytes, extended: bool = False, brs: bool = True) -> FrameBits:
    """Exact bits of a CAN FD frame carrying ``data`` (length must be a valid FD length)."""
    n = len(data)
    code = fd_dlc(n)
    arb = _header_bits(can_id, extended)
    arb += [0, 0, 1, 0, 1 if brs else 0] if not extended else [0, 1, 0, 1 if brs else 0]
    # base: RRS IDE FDF res BRS ; extended: RRS FDF res BRS (SRR/IDE already in the header)
    data_phase = [0] + _bits(code, 4) + [b for byte in data for b in _bits(byte, 8)]  # ESI DLC DATA
    dynamic_region = arb + data_phase
    dyn_stuff = count_stuff_bits(dynamic_region, stuff_after_last=False)
    crc_len = 17 if n <= 16 else 21
    fixed_field = 4 + crc_len  # stuff count + CRC
    fixed_stuff = 1 + (fixed_field - 1) // 4  # one before the stuff count, then one per 4 bits
    # split the dynamic stuff bits between the phases by where they fall
    arb_stuff = count_stuff_bits(arb)
    data_stuff = dyn_stuff - arb_stuff
    tail_nominal = 2 + 7 + 3  # ACK ACKdel EOF IFS
    data_bits = len(data_phase) + data_stuff + fixed_field + fixed_stuff + 1  # + CRC delimiter
    nominal_bits = len(arb) + arb_stuff + tail_nominal
    if not brs:
        return FrameBits(nominal_bits + data_bits, 0, dyn_stuff + fixed_stuff)
    return FrameBits(nominal_bits, data_bits, dyn_stuff + fixed_stuff)


def frame_bits(can_id: int, data: bytes, *, extended: bool = False, fd: bool = False, brs: bool = True,
               remote: bool = False, dlc: int | None = None) -> FrameBits:
    """Exact bits of a frame; the fast, table-driven path (see :func:`fast_frame_bits`)."""
    if remote:
        return classic_frame_bits(can_id, data, extended, remote, dlc)
    return fast_frame_bits(can_id, bytes(data), extended, fd, brs)


# --- table-driven stuffing and CRC (the same arithmetic as above, a byte at a time) ------------
#
# Stuffing state after some bits: 0 = no bit yet, else 1 + 4*last_bit + (run - 1), run in 1..4
# (a run of 5 inserts a stuff bit, which starts a run of 1 of the opposite value).

def _step(state: int, bit: int) -> tuple[int, int]:
    if state == 0:
        return 1 + 4 * bit, 0
    last, run = (state - 1) // 4, (state - 1) % 4 + 1
    if bit != last:
        return 1 + 4 * bit, 0
    if run == 4:
        return 1 + 4 * (1 - bit), 1
    return state + 1, 0


def _chunk_tables() -> dict[int, list[list[tuple[int, int, int]]]]:
    """TABLE[width][state][value] = (state', stuff bits, 1 if the last bit caused a stuff)."""
    tables: dict[int, list[list[tuple[int, int, int]]]] = {}
    for width in range(1, 9):
        rows = []
        for state in range(9):
            row = []
            for value in range(1 << width):
                st, n, last = state, 0, 0
                for i in range(width - 1, -1, -1):
                    st, k = _step(st, (value >> i) & 1)
                    n += k
                    last = k
                row.append((st, n, last))
            rows.append(row)
        tables[width] = rows
    return tables


_TABLES = _chunk_tables()
_T8 = _TABLES[8]


def _crc15_table() -> list[int]:
    table = []
    for byte in range(256):
        crc = byte << 7
        for _ in range(8):
            crc = ((crc << 1) ^ 0x4599) if crc & 0x4000 else (crc << 1)
            crc &= 0x7FFF
        table.append(crc)
    return table


_CRC15 = _crc15_table()


def _bits_state(bits: Sequence[int], state: int = 0) -> tuple[int, int, int]:
    n = last = 0
    for b in bits:
        state, k = _step(state, b)
        n += k
        last = k
    return state, n, last


_HEAD_CACHE: dict[tuple, tuple] = {}


def _classic_head(can_id: int, extended: bool, n: int) -> tuple[int, int, int, int]:
    """(stuff state, stuff bits, CRC register, bit count) after SOF..DLC of a data frame."""
    key = (0, can_id, extended, n)
    v = _HEAD_CACHE.get(key)
    if v is None:
        head = _header_bits(can_id, extended) + [0, 0, 0] + _bits(n, 4)
        st, k, _ = _bits_state(head)
        v = (st, k, crc15(head), len(head))
        _HEAD_CACHE[key] = v
    return v


def _fd_head(can_id: int, extended: bool, n: int, brs: bool) -> tuple[int, int, int, int, int, int]:
    """(state, arbitration-phase stuff, data-phase stuff so far, arbitration bits, data-phase
    bits, 1 if the DLC's last bit caused a stuff)."""
    key = (1, can_id, extended, n, brs)
    v = _HEAD_CACHE.get(key)
    if v is None:
        arb = _header_bits(can_id, extended) + ([0, 0, 1, 0, 1 if brs else 0] if not extended else [0, 1, 0, 1 if brs else 0])
        st, k_arb, _ = _bits_state(arb)
        esi_dlc = [0] + _bits(fd_dlc(n), 4)
        st, k_dat, last = _bits_state(esi_dlc, st)
        v = (st, k_arb, k_dat, len(arb), len(esi_dlc), last)
        _HEAD_CACHE[key] = v
    return v


def fast_frame_bits(can_id: int, data: bytes, extended: bool = False, fd: bool = False, brs: bool = True) -> FrameBits:
    """Exact bits of a data frame, computed with cached headers and per-byte tables (a few us)."""
    n = len(data)
    T8 = _T8
    if not fd:
        if n > 8:
            raise ValueError(f"classic CAN carries at most 8 data bytes, got {n}")
        st, stuff, crc, nbits = _classic_head(can_id, extended, n)
        for byte in data:
            st, k, _ = T8[st][byte]
            stuff += k
            crc = ((crc << 8) & 0x7FFF) ^ _CRC15[((crc >> 7) ^ byte) & 0xFF]
        st, k, _ = _TABLES[7][st][crc >> 8]
        stuff += k
        st, k, _ = T8[st][crc & 0xFF]
        stuff += k
        return FrameBits(nbits + 8 * n + 15 + stuff + 13, 0, stuff)
    st, arb_stuff, data_stuff, arb_bits, head_data_bits, last = _fd_head(can_id, extended, n, brs)
    for byte in data:
        st, k, last = T8[st][byte]
        data_stuff += k
    if last:
        data_stuff -= 1  # a stuff condition on the region's last bit is met by the fixed stuff bit
    crc_len = 17 if n <= 16 else 21
    fixed_field = 4 + crc_len
    fixed_stuff = 1 + (fixed_field - 1) // 4
    data_bits = head_data_bits + 8 * n + data_stuff + fixed_field + fixed_stuff + 1
    nominal_bits = arb_bits + arb_stuff + 12
    if not brs:
        return FrameBits(nominal_bits + data_bits, 0, arb_stuff + data_stuff + fixed_stuff)
    return FrameBits(nominal_bits, data_bits, arb_stuff + data_stuff + fixed_stuff)


@dataclass(frozen=True)
class BusTiming:
    """Bit rates of the modelled bus. ``data_bitrate`` applies to FD frames with BRS."""

    bitrate: float = 1_000_000.0
    fd: bool = False
    data_bitrate: float = 5_000_000.0

    def frame_bits(self, can_id: int, data: bytes, extended: bool = False) -> FrameBits:
        """Bits of a frame on this bus: every frame is FD (with BRS) on an FD bus."""
        return frame_bits(can_id, data, extended=extended, fd=self.fd, brs=self.fd)

    def duration_s(self, can_id: int, data: bytes, extended: bool = False) -> float:
        return self.frame_bits(can_id, data, extended).duration_s(self.bitrate, self.data_bitrate if self.fd else None)


@dataclass(frozen=True)
class Pending:
    """A frame waiting for the wire: ready at ``ready_s``; lower ``can_id`` wins arbitration."""

    ready_s: float
    can_id: int
    duration_s: float
    key: object = None


@dataclass(frozen=True)
class Slot:
    start_s: float
    end_s: float
    frame: Pending


def arbitrate(frames: Iterable[Pending], busy_until_s: float = float("-inf")) -> list[Slot]:
    """Serialize frames on one wire: whenever the wire goes idle, the lowest id among the frames
    ready by then is sent next (non-preemptive, as CAN arbitration is). Deterministic: ties in id
    keep input order. Returns the slots in wire order."""
    waiting = sorted(frames, key=lambda f: f.ready_s)
    slots: list[Slot] = []
    t = busy_until_s
    i = 0
    ready: list[tuple[int, int, Pending]] = []
    seq = 0
    while i < len(waiting) or ready:
        if not ready:
            t = max(t, waiting[i].ready_s)
        while i < len(waiting) and waiting[i].ready_s <= t:
            ready.append((waiting[i].can_id, seq, waiting[i]))
            seq += 1
            i += 1
        ready.sort(key=lambda e: (e[0], e[1]))
        _, _, frame = ready.pop(0)
        start = max(t, frame.ready_s)
        end = start + frame.duration_s
        slots.append(Slot(start, end, frame))
        t = end
    return slots

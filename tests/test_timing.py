"""Frame-length arithmetic against hand-computed frames and an independent bit-string model; a
servo cycle's frames against its period (bus/budget.py)."""

from __future__ import annotations

import random
import re

import pytest

from bus.budget import check_cycle_fits, cycle_frames, cycle_wire_s
from bus.errors import ConfigError
from bus.timing import BusTiming, Pending, arbitrate, classic_frame_bits, crc15, fd_frame_bits


def test_sync_frame_by_hand():
    """SYNC, id 0x080, no data. Unstuffed SOF..DLC (19 bits):

        SOF 0 | ID 000 1000 0000 | RTR 0 IDE 0 r0 0 | DLC 0000
        CRC-15 of those bits = 0x1C05 = 001110000000101

    Stuffed (S = stuff bit), 34 + 4 = 38 bits:
        00001 00000S 00000S 00000S 0 111 00000S 00 101
    + CRC delimiter, ACK slot, ACK delimiter, 7 EOF = 10, + 3 intermission = 51 bits."""
    body = "0" + "00010000000" + "000" + "0000"
    assert crc15(int(b) for b in body) == 0x1C05
    stuffed = "0000100000" "1" "00000" "1" "00000" "1" "0111" "00000" "1" "00101"
    assert len(stuffed) == 38
    bits = classic_frame_bits(0x080, b"")
    assert (bits.nominal_bits, bits.stuff_bits, bits.data_bits) == (51, 4, 0)
    assert BusTiming(1_000_000).duration_s(0x080, b"") == pytest.approx(51e-6)


def test_fd_feedback_frame_by_hand():
    """TPDO1 of drive 1 on CAN FD (0x181, 6 zero bytes, BRS), 1 / 5 Mbit/s.

    Arbitration phase: SOF + 11 id + RRS IDE FDF res BRS = 17 bits,
        0 00110000001 0 0 1 0 1: one run of six zeros -> 1 stuff bit; + ACK, ACKdel, 7 EOF, 3 IFS = 12.
        => 17 + 1 + 12 = 30 nominal bits.
    Data phase: ESI 0, DLC 0110, 48 data bits = 53 bits; the zero run from the last DLC bit
        through the data is 49 long -> 9 dynamic stuff bits (none after the final bit);
        stuff count 4 + CRC-17 = 21 bits with 6 fixed stuff bits; CRC delimiter 1.
        => 53 + 9 + 21 + 6 + 1 = 90 data-rate bits.
    Duration: 30 / 1e6 + 90 / 5e6 = 48 us."""
    bits = fd_frame_bits(0x181, bytes(6))
    assert (bits.nominal_bits, bits.data_bits) == (30, 90)
    assert BusTiming(1_000_000, fd=True, data_bitrate=5_000_000).duration_s(0x181, bytes(6)) == pytest.approx(48e-6)


def _reference_classic_bits(can_id: int, data: bytes) -> int:
    """Independent model: build the frame as a '0'/'1' string and stuff it with a regex."""
    body = "0" + format(can_id, "011b") + "000" + format(len(data), "04b") + "".join(format(b, "08b") for b in data)
    crc = 0
    for ch in body:  # the ISO 11898-1 pseudo-code, written out again
        crcnxt = int(ch) ^ (crc >> 14)
        crc = (crc << 1) & 0x7FFF
        if crcnxt:
            crc ^= 0x4599
    region = body + format(crc, "015b")
    stuffed, run = [], ""
    for ch in region:
        stuffed.append(ch)
        run = run + ch if run.endswith(ch) or not run else ch
        if re.fullmatch(r"0{5}|1{5}", run):
            s = "1" if ch == "0" else "0"
            stuffed.append(s)
            run = s
    return len(stuffed) + 13


def test_classic_lengths_match_independent_model_and_bounds():
    rng = random.Random(2024)
    for _ in range(500):
        n = rng.randint(0, 8)
        cid = rng.randint(0, 0x7FF)
        data = bytes(rng.randint(0, 255) for _ in range(n))
        bits = classic_frame_bits(cid, data)
        assert bits.nominal_bits == _reference_classic_bits(cid, data)
        # Davis et al. (2007): 47 + 8n <= bits <= 47 + 8n + floor((34 + 8n - 1) / 4)
        assert 47 + 8 * n <= bits.nominal_bits <= 47 + 8 * n + (34 + 8 * n - 1) // 4


def test_extended_and_fd_sizes():
    assert classic_frame_bits(0x1234567, bytes(8), extended=True).nominal_bits >= 67 + 64
    short = fd_frame_bits(0x100, bytes(16))
    long = fd_frame_bits(0x100, bytes(20))
    # CRC-21 (4 more bits and one more fixed stuff bit) above 16 bytes
    assert long.data_bits - short.data_bits >= 32 + 5
    with pytest.raises(ValueError, match="not a CAN FD payload length"):
        fd_frame_bits(0x100, bytes(9))


def test_arbitration_lowest_id_first_and_non_preemptive():
    a = Pending(0.0, 0x185, 100e-6, "a")
    b = Pending(0.0, 0x181, 100e-6, "b")
    late_high_priority = Pending(50e-6, 0x080, 50e-6, "sync")
    slots = arbitrate([a, b, late_high_priority])
    assert [s.frame.key for s in slots] == ["b", "sync", "a"]
    assert slots[0].start_s == 0.0 and slots[0].end_s == pytest.approx(100e-6)
    assert slots[1].start_s == pytest.approx(100e-6)  # waits for the frame on the wire
    assert slots[2].end_s == pytest.approx(250e-6)


def test_arbitration_respects_busy_wire():
    slots = arbitrate([Pending(0.0, 0x181, 10e-6)], busy_until_s=30e-6)
    assert slots[0].start_s == pytest.approx(30e-6)


def test_a_cycles_frames_fit_1khz_on_can_fd_but_not_on_classic_can():
    """The default cycle (SYNC, 6 commands, 6 feedback, 2 F/T), as the codecs fill it: it does
    not fit 1 ms at 1 Mbit/s, it does on CAN FD 1/5 Mbit/s, and 2 kHz does not fit either; a rate
    the bus cannot carry is a configuration error naming the highest it can."""
    frames = [(0x080, b"")] + [(0x200 + n, bytes(4)) for n in range(1, 7)] \
        + [(0x180 + n, bytes(6)) for n in range(1, 7)] + [(0x187, bytes(8)), (0x287, bytes(8))]
    assert [(i, len(d)) for i, d in cycle_frames(6)] == [(i, len(d)) for i, d in frames]
    classic = BusTiming(1_000_000)
    fd = BusTiming(1_000_000, fd=True, data_bitrate=5_000_000)
    t_classic, t_fd = cycle_wire_s(classic, 6), cycle_wire_s(fd, 6)
    assert t_classic == sum(classic.duration_s(i, d) for i, d in frames)
    assert 1.2e-3 < t_classic < 1.6e-3  # -> classic CAN runs this cycle at 500 Hz (2 ms)
    assert 0.5e-3 < t_fd < 0.8e-3  # -> CAN FD 1/5 Mbit/s fits it in 1 ms, not in 0.5
    assert check_cycle_fits(fd, 1e-3, 6, False, True, "fd") == pytest.approx(t_fd / 1e-3)
    with pytest.raises(ConfigError) as exc:
        check_cycle_fits(fd, 0.5e-3, 6, False, True, "CAN FD 1000k/5000k")
    assert str(exc.value) == (f"servo_rate_hz 2000: one cycle's 15 frames take {t_fd * 1e6:.0f} us on CAN FD "
                              f"1000k/5000k, longer than the 500 us period; this bus carries at most "
                              f"{int(1 / t_fd)} Hz (lower the rate or raise the bit rates)")
    with pytest.raises(ConfigError, match="or use CAN FD"):
        check_cycle_fits(classic, 1e-3, 6, False, True, "CAN 1000k")
    # the drives' velocity TPDO2s: six frames more; no sensor: two fewer
    assert len(cycle_frames(6, drive_velocity=True)) == 21 and len(cycle_frames(6, ft_sensor=False)) == 13


def test_table_driven_lengths_equal_the_bit_serial_ones():
    """The emulator's fast path (cached headers, per-byte stuffing/CRC tables) is the same
    arithmetic as the bit-serial reference, for classic and FD, base and extended ids."""
    from bus.timing import FD_LENGTHS, fast_frame_bits, fd_frame_bits
    rng = random.Random(7)
    for _ in range(20000):
        fd = rng.random() < 0.5
        ext = rng.random() < 0.3
        cid = rng.randint(0, 0x1FFFFFFF if ext else 0x7FF)
        n = rng.choice(FD_LENGTHS) if fd else rng.randint(0, 8)
        data = bytes(rng.choice([0, 255, rng.randint(0, 255)]) for _ in range(n))
        brs = rng.random() < 0.7
        ref = fd_frame_bits(cid, data, ext, brs) if fd else classic_frame_bits(cid, data, ext)
        assert fast_frame_bits(cid, data, ext, fd, brs) == ref, (fd, ext, hex(cid), data.hex(), brs)

"""Codecs against exact bytes, limits, saturation and sentinels, and against cantools."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from bus import codec, ids
from bus.errors import DecodeError, EncodeError


def test_drive_command_exact_bytes():
    data, sat = codec.encode_drive_command(0x000F, 1000)
    assert data == bytes([0x0F, 0x00, 0xE8, 0x03]) and not sat
    data, _ = codec.encode_drive_command(0x0006, -1)
    assert data == bytes([0x06, 0x00, 0xFF, 0xFF])
    assert codec.decode_drive_command(bytes([0x0F, 0x00, 0x18, 0xFC])) == (0x000F, -1000)


def test_drive_command_saturates_and_refuses_garbage():
    assert codec.encode_drive_command(0x0F, 1e9) == (bytes([0x0F, 0, 0xFF, 0x7F]), True)
    assert codec.encode_drive_command(0x0F, -1e9) == (bytes([0x0F, 0, 0x00, 0x80]), True)
    assert codec.encode_drive_command(0x0F, 32767.4)[1] is False
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(EncodeError, match="not a finite number"):
            codec.encode_drive_command(0x0F, bad)


def test_drive_feedback_exact_bytes():
    assert codec.encode_drive_feedback(0x0627, -2) == bytes([0x27, 0x06, 0xFE, 0xFF, 0xFF, 0xFF])
    assert codec.decode_drive_feedback(bytes([0x27, 0x06, 0x40, 0xE2, 0x01, 0x00])) == (0x0627, 123456)
    assert codec.encode_drive_feedback(0x27, 2**40) == bytes([0x27, 0x00, 0xFF, 0xFF, 0xFF, 0x7F])  # saturates
    assert codec.encode_drive_feedback2(-10.4, 500.6) == bytes([0xF6, 0xFF, 0xFF, 0xFF, 0xF5, 0x01])
    assert codec.decode_drive_feedback2(bytes([0x0A, 0, 0, 0, 0x18, 0xFC])) == (10, -1000)


def test_wrench_exact_bytes_and_saturation():
    counts, sat = codec.wrench_counts([1.0, -2.0, 10.0, 0.5, -0.25, 0.001])
    assert counts == (50, -100, 500, 500, -250, 1) and not sat
    a, b = codec.encode_wrench(counts, codec.FT_STATUS_BIASED, 0x1234)
    assert a == bytes([0x32, 0x00, 0xF4, 0x01, 0x9C, 0xFF, 0x06, 0xFF])  # Fx, Tx, Fy, Ty
    assert b == bytes([0xF4, 0x01, 0x01, 0x00, 0x02, 0x00, 0x34, 0x12])  # Fz, Tz, status, sample
    counts, sat = codec.wrench_counts([1e4, 0, 0, 0, 0, -1e3])
    assert counts[0] == 32767 and counts[5] == -32768 and sat
    # the emulator passes an array (taken as floats): the same counts, and garbage still refused
    rng = np.random.default_rng(5)
    for w in rng.normal(scale=300.0, size=(200, 6)):
        assert codec.wrench_counts(w) == codec.wrench_counts([float(x) for x in w])
    with pytest.raises(EncodeError, match="wrench"):
        codec.wrench_counts(np.array([0.0, np.nan, 0.0, 0.0, 0.0, 0.0]))
    assert (codec.FT_COUNTS_PER_N, codec.FT_COUNTS_PER_NM) == (50, 1000)


def test_emergency_heartbeat_nmt_bytes():
    assert codec.encode_emergency(0x8611, 0x81, b"\x01\x02") == bytes([0x11, 0x86, 0x81, 1, 2, 0, 0, 0])
    assert codec.decode_emergency(bytes([0x11, 0x86, 0x81, 1, 2, 0, 0, 0])) == (0x8611, 0x81, b"\x01\x02\0\0\0")
    assert codec.encode_heartbeat(ids.NmtState.OPERATIONAL) == b"\x05"
    assert codec.encode_nmt(ids.NmtCommand.START, 0) == b"\x01\x00"
    assert codec.encode_ft_command(codec.FT_CMD_BIAS) == b"\x04"


@pytest.mark.parametrize("decoder,n", [(codec.decode_drive_command, 4), (codec.decode_drive_feedback, 6),
                                       (codec.decode_drive_feedback2, 6), (codec.decode_wrench_a, 8),
                                       (codec.decode_wrench_b, 8), (codec.decode_emergency, 8)])
def test_wrong_length_is_a_decode_error(decoder, n):
    for bad in (n - 1, n + 1, 0):
        with pytest.raises(DecodeError, match=f"data length {bad}, expected {n}"):
            decoder(bytes(bad))


def test_codecs_agree_with_cantools():
    """The precompiled struct codecs and cantools' schema-driven codec read the same bytes."""
    db = codec.DATABASE
    rng = random.Random(1)
    for _ in range(200):
        node = rng.randint(1, 6)
        cw, tq = rng.randint(0, 0xFFFF), rng.randint(-32768, 32767)
        data, _ = codec.encode_drive_command(cw, tq)
        assert db.get_message_by_frame_id(0x200 + node).decode(data) == {f"DRIVE{node}_Controlword": cw,
                                                                         f"DRIVE{node}_TargetTorque": tq}
        sw, pos = rng.randint(0, 0xFFFF), rng.randint(-2**31, 2**31 - 1)
        enc = db.get_message_by_frame_id(0x180 + node).encode({f"DRIVE{node}_Statusword": sw,
                                                                f"DRIVE{node}_PositionActual": pos})
        assert codec.decode_drive_feedback(enc) == (sw, pos)
        counts = tuple(rng.randint(-32768, 32767) for _ in range(6))
        a, b = codec.encode_wrench(counts, 3, 9)
        da = db.get_message_by_frame_id(0x187).decode(a, scaling=False)
        assert (da["FTS_Fx"], da["FTS_Fy"], da["FTS_Tx"], da["FTS_Ty"]) == (counts[0], counts[1], counts[3], counts[4])
        db_ = db.get_message_by_frame_id(0x287).decode(b, scaling=False)
        assert (db_["FTS_Fz"], db_["FTS_Tz"], db_["FTS_Status"], db_["FTS_Sample"]) == (counts[2], counts[5], 3, 9)


def test_every_drive_has_the_same_layout():
    for n in range(1, 7):
        for kind, layout in (("RPDO1", codec.DRIVE_COMMAND), ("TPDO1", codec.DRIVE_FEEDBACK),
                             ("TPDO2", codec.DRIVE_FEEDBACK2)):
            assert codec.compile_layout(f"DRIVE{n}_{kind}", f"DRIVE{n}_").packer.format == layout.packer.format
            assert codec.DATABASE.get_message_by_name(f"DRIVE{n}_{kind}").frame_id == getattr(ids.Function, kind) + n


def test_cob_id_bases_and_masks_split_every_id_of_the_predefined_set():
    """bus/ids.py's plain-int bases (used on per-frame paths) are the function codes, and the masks
    give back (base, node) for every 11-bit id classify() knows."""
    assert (ids.EMCY_BASE, ids.TPDO1_BASE, ids.RPDO1_BASE, ids.TPDO2_BASE, ids.HEARTBEAT_BASE) == (
        0x080, 0x180, 0x200, 0x280, 0x700)
    for base, kind in ((ids.EMCY_BASE, "EMCY"), (ids.TPDO1_BASE, "TPDO1"), (ids.RPDO1_BASE, "RPDO1"),
                       (ids.TPDO2_BASE, "TPDO2"), (ids.HEARTBEAT_BASE, "HEARTBEAT")):
        for node in (1, 6, ids.FT_NODE, ids.MASTER_NODE):
            cid = ids.cob_id(ids.Function(base), node)
            assert cid == base + node and ids.classify(cid) == (kind, node)
            assert (cid & ids.FUNCTION_MASK, cid & ids.NODE_MASK) == (base, node)

"""The servo's per-cycle record rings: columns from the wire schema, batches shipped when full."""

from __future__ import annotations

import numpy as np

from bus import messages
from controller.servo.records import CycleRecords, Ring


def _write_timing(ring: Ring, cycle: int) -> None:
    for name, col in ring.cols.items():
        col[ring.i] = cycle + 0.5 if name != "cycle" else cycle
    ring.advance()


def test_ring_columns_are_the_schema_fields_and_a_batch_decodes_to_what_was_written():
    ring = Ring(messages.TASK_STATE, 6, 4)
    assert list(ring.cols) == [f.name for f in messages.TASK_STATE.fields]
    assert ring.cols["q_rad"].shape == (4, 6) and ring.cols["p_m"].shape == (4, 3) and ring.cols["mode"].shape == (4,)
    for k in range(3):
        ring.cols["cycle"][ring.i] = k
        ring.cols["q_rad"][ring.i] = np.arange(6) + k
        ring.advance()
    d = messages.TASK_STATE.decode(ring.encode(), expect_n=6)
    assert d["records"] == 3 and d["cycle"].tolist() == [0, 1, 2]
    assert d["q_rad"].tolist() == [list(np.arange(6.0) + k) for k in range(3)]
    assert ring.i == 0 and ring.encode() is None


def test_records_ship_only_full_rings_unless_asked_for_everything():
    rec = CycleRecords(6, timing_batch=2, task_batch=3)
    sent: list[tuple[str, bytes]] = []
    put = lambda topic, payload: sent.append((topic, payload))  # noqa: E731
    _write_timing(rec.timing, 1)
    rec.ship(put)
    assert sent == []  # one of two: not full
    _write_timing(rec.timing, 2)
    rec.ship(put)
    assert [t for t, _ in sent] == ["timing"]
    assert messages.TIMING.decode(sent[0][1])["cycle"].tolist() == [1, 2]
    _write_timing(rec.timing, 3)
    rec.tasks.advance()
    rec.ship(put, everything=True)  # the end of a run: what is held, full or not
    assert [t for t, _ in sent] == ["timing", "timing", "task_state"]
    assert messages.TIMING.decode(sent[1][1])["cycle"].tolist() == [3]
    _write_timing(rec.timing, 4)
    _write_timing(rec.timing, 5)
    rec.ship(None)  # nobody publishes: the full ring is emptied, nothing is encoded
    assert rec.timing.i == 0 and len(sent) == 3

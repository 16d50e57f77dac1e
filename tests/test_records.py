"""The servo's per-cycle records on their way to zenoh (controller/servo/records.py): the compiled
cycle's columns, batched into messages of their wire schema."""

from __future__ import annotations

import numpy as np

from bus import messages
from controller.servo.records import RecordBatches


def _timing(cycles: list[int]) -> dict[str, np.ndarray]:
    return {f.name: np.array([c + (0.5 if f.name != "cycle" else 0.0) for c in cycles], float)
            for f in messages.TIMING.fields}


def _tasks(cycles: list[int], n: int = 6) -> dict[str, np.ndarray]:
    r = len(cycles)
    cols = {f.name: np.zeros(f.shape(n, r)) for f in messages.TASK_STATE.fields}
    cols["cycle"][:] = cycles
    cols["q_rad"][:] = np.arange(n) + np.array(cycles, float)[:, None]
    return cols


def test_a_batch_decodes_to_what_the_core_handed_out():
    sent: list[tuple[str, bytes]] = []
    rec = RecordBatches(6, {"timing": 100, "task_state": 3})
    rec.add("task_state", _tasks([0, 1, 2]))
    rec.ship(lambda t, p: sent.append((t, p)))
    (topic, payload), = sent
    d = messages.TASK_STATE.decode(payload, expect_n=6)
    assert topic == "task_state" and d["records"] == 3 and d["cycle"].tolist() == [0, 1, 2]
    assert d["q_rad"].tolist() == [list(np.arange(6.0) + k) for k in range(3)]


def test_records_ship_only_full_batches_unless_asked_for_everything():
    rec = RecordBatches(6, {"timing": 2, "task_state": 3})
    sent: list[tuple[str, bytes]] = []
    put = lambda topic, payload: sent.append((topic, payload))  # noqa: E731
    rec.add("timing", _timing([1]))
    rec.ship(put)
    assert sent == []  # one of two: not full
    rec.add("timing", _timing([2, 3, 4, 5, 6]))  # the core hands out whatever it had: batches of 2, one left
    rec.ship(put)
    assert [messages.TIMING.decode(p)["cycle"].tolist() for _, p in sent] == [[1, 2], [3, 4], [5, 6]]
    rec.add("timing", _timing([7]))
    rec.add("task_state", _tasks([7]))
    rec.ship(put, everything=True)  # the end of a run: what is held, full or not
    assert [t for t, _ in sent[3:]] == ["timing", "task_state"]
    assert messages.TIMING.decode(sent[3][1])["cycle"].tolist() == [7]
    rec.add("timing", _timing([8, 9]))
    rec.ship(None)  # nobody publishes: the full batch is dropped, nothing is encoded
    assert rec.held("timing") == 0 and len(sent) == 5

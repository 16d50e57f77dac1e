"""``opspace record`` as a real process on a real zenoh router: malformed batches are counted and
lose nothing else, and every valid row reaches the ``.rrd`` (read back with rerun's reader),
whether a batch was logged by the size trigger or by the final flush."""

from __future__ import annotations

import json
import time

import numpy as np
import zenoh

from bus import messages
from bus.topics import Topics, ZenohConfig
from bus.zenoh_session import open_session
from tools.recorder import entity_rows
from tools.recorder_bench import TASK_BATCH, _task_batch, _timing_batch


def test_malformed_batches_are_counted_and_valid_rows_all_arrive(spawn, zenoh_router, tmp_path):
    rrd, memory = tmp_path / "rec.rrd", tmp_path / "memory.json"
    rec = spawn("record", "--out", str(rrd), "--memory-report", str(memory), "--zenoh-connect", zenoh_router)
    rec.wait_for_output("record ready", timeout=60)
    session = open_session(ZenohConfig(mode="client", connect=(zenoh_router,)))
    topics = Topics()
    rng = np.random.default_rng(1)
    good = _task_batch(0, 1000.0, rng)
    nan_field = bytearray(good)
    h = messages._HEADER.size
    nan_field[h:h + 8] = np.array([np.nan]).tobytes()  # the first record's cycle number (may not be NaN)
    bad = [good[:-3], b"TSK1", bytes(nan_field), messages.TIMING.encode(
        {k: np.zeros(2) for k in ("cycle", "scheduled_s", "woke_s", "period_s", "compute_s", "cpu_s", "feedback_latency_s",
                                  "command_latency_s", "coeff_age_s", "deadline_missed")}, 6, 2)]  # wrong schema
    try:
        time.sleep(1.0)  # the recorder's subscribers reach the router
        # BLOCK: a burst of puts must not be dropped on the way (zenoh's default drops when full)
        pub_task = session.declare_publisher(topics.task_state, congestion_control=zenoh.CongestionControl.BLOCK)
        pub_timing = session.declare_publisher(topics.timing("servo"), congestion_control=zenoh.CongestionControl.BLOCK)
        batches = 25  # 1250 task rows: one size-triggered log (>= 1000) and one at the final flush
        for i in range(batches):
            pub_task.put(_task_batch(i * TASK_BATCH, 1000.0, rng))
            if i % 5 == 0:
                pub_task.put(bad[(i // 5) % len(bad)])
        pub_timing.put(_timing_batch(0, 100, 1000.0, rng, True))
        time.sleep(1.5)
    finally:
        session.close()
    assert rec.stop() == 0
    report = json.loads(memory.read_text())
    assert report["rejected"] == 5  # every malformed batch, and nothing else
    rows = entity_rows(rrd)
    assert rows["/torque/joint1"] == batches * TASK_BATCH
    assert rows["/wrench/Fx_N"] == batches * TASK_BATCH
    assert rows["/timing/servo/compute_us"] == 100
    assert report["rows"]["torque/joint1"] == batches * TASK_BATCH

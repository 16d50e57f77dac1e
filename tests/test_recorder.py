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


class _Sample:
    """What a zenoh subscriber hands the recorder: a payload with ``to_bytes``."""

    def __init__(self, data: bytes) -> None:
        self.payload = self
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


def test_the_recording_has_a_cycle_timeline_a_timed_histogram_and_leaks_no_time(tmp_path):
    """A real Recorder writing a real .rrd, read back with rerun's reader: the task and timing
    series carry the SYNC count as a sequence timeline beside `time`; the lateness histogram is
    logged at a time (not as a timeless row); an event is logged on its own time and leaves
    none set on the thread (the next row logged there has no `time`)."""
    import rerun as rr

    from robots.description import load_robot
    from tools.recorder import Recorder, _chunks

    rrd = tmp_path / "t.rrd"
    rec = rr.RecordingStream("opspace-test")
    rec.save(str(rrd))
    r = Recorder(rec, load_robot(), coalesce_rows=1)
    rng = np.random.default_rng(2)
    r.on_task(_Sample(_task_batch(100, 1000.0, rng)))
    r.on_timing("servo", _Sample(_timing_batch(100, 100, 1000.0, rng, True)))
    r.on_event(_Sample(json.dumps({"type": "segment_start", "cycle": 150, "t_s": 0.15}).encode()))
    rr.log("after_event", rr.TextLog("no time of its own"), recording=rec)
    r.flush()
    rec.flush()
    rec.disconnect()
    timelines: dict[str, set[str]] = {}
    for chunk in _chunks(rrd):
        if not chunk.is_static:
            timelines.setdefault(chunk.entity_path, set()).update(chunk.timeline_names)
    for entity in ("/torque/joint1", "/error/position_mm", "/timing/servo/lateness_us", "/timing/histogram", "/events"):
        assert {"time", "cycle"} <= timelines[entity], (entity, timelines.get(entity))
    assert "time" not in timelines.get("/after_event", set()), timelines.get("/after_event")

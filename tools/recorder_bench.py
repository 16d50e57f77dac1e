"""``opspace bench recorder``: the recorder's memory over a long 1 kHz run.

A real ``opspace record`` process (its own zenoh client, writing an ``.rrd`` file) is fed the
streams a 1 kHz servo publishes - task-state batches of 50 records, servo timing batches of
100, parameter-level timing, the emulator's bus load - encoded with the real message schemas,
over a real zenoh router on loopback. ``speedup`` compresses the wall-clock time (10: a
10-minute run in one minute), which only makes the recorder's buffering harder. Reported: the
recorder's peak RSS (sampled here every 0.2 s and by the recorder itself), the rows that
reached the file (read back with rerun's reader) against the rows sent, and the file size.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bus import messages
from bus.topics import Topics, ZenohConfig
from bus.zenoh_session import open_session
from tools.recorder import entity_rows

N = 6
TASK_BATCH, SERVO_TIMING_BATCH, PARAMS_RATE_HZ, PARAMS_BATCH, LOAD_BATCH = 50, 100, 100.0, 20, 100


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_mb(pid: int) -> float:
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except FileNotFoundError:
        pass
    return 0.0


def _task_batch(k0: int, rate_hz: float, rng: np.random.Generator) -> bytes:
    r = TASK_BATCH
    cycle = np.arange(k0, k0 + r, dtype=float)
    t = cycle / rate_hz
    p = np.stack([0.5 + 0.1 * np.cos(t), 0.1 * np.sin(t), 0.4 + 0.0 * t], axis=1)
    q = np.outer(np.sin(t), np.linspace(0.2, 1.2, N))
    values = {"cycle": cycle, "t_s": t, "segment": np.zeros(r), "mode": np.ones(r), "p_des_m": p,
              "r_des": np.zeros((r, 3)), "p_m": p + rng.normal(scale=1e-4, size=p.shape), "ori_err_rad": np.zeros((r, 3)),
              "q_rad": q, "tau_Nm": rng.normal(scale=5.0, size=(r, N)), "saturated": np.zeros(r),
              "coeff_age_cycles": np.full(r, 3.0), "wrench_S": rng.normal(size=(r, 6)),
              "f_des_W": np.zeros((r, 3)), "force_phase": np.zeros(r)}
    return messages.TASK_STATE.encode(values, N, r)


def _timing_batch(k0: int, r: int, rate_hz: float, rng: np.random.Generator, servo: bool) -> bytes:
    cycle = np.arange(k0, k0 + r, dtype=float)
    sched = cycle / rate_hz
    nan = np.full(r, np.nan)
    values = {"cycle": cycle, "scheduled_s": sched, "woke_s": sched + rng.exponential(60e-6, r),
              "period_s": np.full(r, 1.0 / rate_hz), "compute_s": rng.exponential(150e-6, r),
              "cpu_s": rng.exponential(140e-6, r),
              "feedback_latency_s": rng.exponential(300e-6, r) if servo else nan,
              "command_latency_s": rng.exponential(400e-6, r) if servo else nan,
              "coeff_age_s": rng.uniform(0.005, 0.015, r) if servo else nan, "deadline_missed": np.zeros(r)}
    return messages.TIMING.encode(values, N, r)


def _load_batch(k0: int, rate_hz: float, rng: np.random.Generator) -> bytes:
    r = LOAD_BATCH
    sync = np.arange(k0, k0 + r, dtype=float)
    values = {"sync_count": sync, "t_s": sync / rate_hz, "busy_s": np.full(r, 4e-4), "load": rng.uniform(0.3, 0.5, r),
              "frames": np.full(r, 19.0), "feedback_done_s": np.full(r, 3e-4)}
    return messages.BUS_LOAD.encode(values, N, r)


def bench_recorder(out_dir: Path, run_s: float = 600.0, rate_hz: float = 1000.0, speedup: float = 10.0) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    rrd, report = out_dir / "recorder-bench.rrd", out_dir / "recorder-bench-memory.json"
    rrd.unlink(missing_ok=True)
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = open_session(ZenohConfig(mode="router", connect=(), listen=(endpoint,)))
    pub_session = open_session(ZenohConfig(mode="client", connect=(endpoint,)))
    topics = Topics()
    log = open(out_dir / "recorder-bench.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "record", "--out", str(rrd), "--memory-report", str(report),
                             "--zenoh-connect", endpoint], stdout=log, stderr=subprocess.STDOUT, cwd=Path(__file__).parents[1])
    try:
        deadline = time.monotonic() + 60
        while "record ready" not in (out_dir / "recorder-bench.log").read_text():
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"opspace record did not start: {(out_dir / 'recorder-bench.log').read_text()[-2000:]}")
            time.sleep(0.1)
        time.sleep(1.0)  # the subscribers' declarations reach the router
        idle_mb = _rss_mb(proc.pid)
        pubs = {k: pub_session.declare_publisher(k) for k in
                (topics.task_state, topics.timing("servo"), topics.timing("params"), topics.bus_load)}
        rng = np.random.default_rng(0)
        sent = {"task": 0, "servo_timing": 0, "params_timing": 0, "bus_load": 0}
        peak_mb, samples = idle_mb, []
        t0 = time.monotonic()
        cycles = int(run_s * rate_hz)
        params_every = int(rate_hz / PARAMS_RATE_HZ)
        next_sample = t0
        for k in range(0, cycles, TASK_BATCH):  # one task batch = 50 ms of servo time
            pubs[topics.task_state].put(_task_batch(k, rate_hz, rng))
            sent["task"] += TASK_BATCH
            if (k + TASK_BATCH) % SERVO_TIMING_BATCH == 0:
                pubs[topics.timing("servo")].put(_timing_batch(k + TASK_BATCH - SERVO_TIMING_BATCH, SERVO_TIMING_BATCH,
                                                               rate_hz, rng, True))
                pubs[topics.bus_load].put(_load_batch(k + TASK_BATCH - LOAD_BATCH, rate_hz, rng))
                sent["servo_timing"] += SERVO_TIMING_BATCH
                sent["bus_load"] += LOAD_BATCH
            if (k + TASK_BATCH) % (PARAMS_BATCH * params_every) == 0:
                pubs[topics.timing("params")].put(_timing_batch(k // params_every, PARAMS_BATCH, PARAMS_RATE_HZ, rng,
                                                                False))
                sent["params_timing"] += PARAMS_BATCH
            wall = t0 + (k + TASK_BATCH) / rate_hz / speedup
            now = time.monotonic()
            if now >= next_sample:
                rss = _rss_mb(proc.pid)
                peak_mb = max(peak_mb, rss)
                samples.append((round(now - t0, 1), round(rss, 1)))
                next_sample = now + 0.2
            if wall > now:
                time.sleep(wall - now)
        feed_s = time.monotonic() - t0
        time.sleep(2.0)  # let the recorder drain
        peak_mb = max(peak_mb, _rss_mb(proc.pid))
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
        pub_session.close()
        router.close()
    own = json.loads(report.read_text()) if report.exists() else {}
    rows = entity_rows(rrd)
    got = {"task (torque/joint1)": rows.get("/torque/joint1", 0), "servo timing (timing/servo/compute_us)":
           rows.get("/timing/servo/compute_us", 0), "params timing": rows.get("/timing/params/eval_us", 0),
           "bus load": rows.get("/timing/bus/load", 0)}
    return {"run_s": run_s, "rate_hz": rate_hz, "speedup": speedup, "feed_wall_s": round(feed_s, 1),
            "recorder_idle_rss_mb": round(idle_mb, 1), "recorder_peak_rss_mb": round(peak_mb, 1),
            "recorder_own_peak_rss_mb": own.get("peak_rss_mb"), "rejected": own.get("rejected"),
            "rows_sent": sent, "rows_in_file": got, "total_rows_in_file": int(sum(rows.values())),
            "file_mb": round(os.path.getsize(rrd) / 1e6, 1), "rss_trace_mb": samples[:: max(1, len(samples) // 60)],
            "target_mb": 500}

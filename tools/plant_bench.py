"""The emulator alone in real time (``opspace bench plant``): CPU per SYNC, and the highest SYNC
rate at which it answers every SYNC in full within the period.

The real emulator process (``opspace plant``, zenoh off) on udp_loopback, against a master built
from the servo's own parts: :class:`~controller.servo.master.Cia402Master` configures the drives
by SDO and NMT-starts them, the compiled cyclic master (``opspace_core.CyclicMaster``) takes each
drive through the CiA 402 enable sequence from its statusword; a gravity + PD law (pinocchio's,
in Python) holds the arm where it starts. So the
emulator runs the path it runs under the servo: drives enabled, brakes open, free motion.

(The master here used to send only SYNCs and zero controlwords: the drives stayed disabled with
their brakes closed, and the emulator ran its general step - brake torques, numpy on six numbers
- instead of the free-motion one. Its figures then looked about twice the in-process node
logic's, which was read as the transport's cost.)

Per rate: the emulator's CPU per SYNC, the share of SYNCs answered in full (the six drives'
TPDO1 and the F/T sensor's sample) within the period, when the last frame came, whether every
drive was enabled, and how far the arm strayed from where it was held.
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

import opspace_core as core
from bus.cia402 import NEXT_CONTROLWORD, State, state_of
from bus.core_bus import fd_bus_config
from bus.factory import BusConfig, open_bus
from controller.servo.master import Cia402Master
from robots.description import load_robot
from tools.bench import CpuSampler, pct
from tools.node_bench import KD_NM_S_PER_RAD, KP_NM_PER_RAD, bench_node

REPO = Path(__file__).resolve().parents[1]
RATES_HZ = (250.0, 500.0, 1000.0, 1500.0, 2000.0)


def hold_master(bus_cfg: BusConfig, rate_hz: float, seconds: float) -> dict:
    """Enable the drives and hold the arm at ``rate_hz`` for ``seconds``: SYNC on absolute
    deadlines, the answer collected until the period ends, the law, the RPDOs. Counts the SYNCs
    answered in full within their period."""
    robot = load_robot()
    data = robot.model.createData()
    bus = open_bus(bus_cfg)
    try:
        config = Cia402Master(bus, bus_cfg.fd, robot.nq)
        drives = config.configure(use_drive_velocity=False, heartbeat_consumer_ms=0)
        master = core.CyclicMaster(fd_bus_config(bus), drives, bus_cfg.host_clock_timestamps,
                                   ft_every_sync=config.ft_every_sync)
        inc_per_rad = np.array([d.inc_per_rad for d in drives])
        nm_per_permille = np.array([d.Nm_per_permille for d in drives])
        T = 1.0 / rate_hz
        n = int(seconds * rate_hz)
        q0 = q_last = None
        complete, enabled_syncs, last, missed_at, strayed = 0, 0, [], [], 0.0
        controlwords = np.zeros(robot.nq, dtype=np.int64)
        t0 = time.monotonic() + 0.05
        for k in range(n):
            tk = t0 + k * T
            if (wait := tk - time.monotonic()) > 0:
                time.sleep(wait)
            master.reset()
            master.drain()  # the last period's stragglers: never counted as this one's answer
            ts = master.send_sync()
            deadline = tk + T
            drives_in = master.collect(deadline, ft_grace_s=max(0.0, deadline - time.monotonic()))
            done = time.monotonic()
            if drives_in and master.sample_after_sync and done <= deadline:
                complete += 1
                last.append(done - ts)
            else:
                missed_at.append(k)
            states = [state_of(int(sw)) for sw in master.statusword]
            enabled = all(s == State.OPERATION_ENABLED for s in states)
            enabled_syncs += enabled
            q = master.position_inc / inc_per_rad
            if q0 is None and drives_in:
                q0 = q_last = q.copy()
            if q0 is None:
                continue
            qd = (q - q_last) / T
            q_last = q.copy()
            if enabled:
                strayed = max(strayed, float(np.abs(q - q0).max()))
            tau = pin.computeGeneralizedGravity(robot.model, data, q) + KP_NM_PER_RAD * (q0 - q) - KD_NM_S_PER_RAD * qd
            for j, s in enumerate(states):
                controlwords[j] = NEXT_CONTROLWORD[s]
            master.stage_commands(controlwords, tau / nm_per_permille)
            master.send_commands()
    finally:
        bus.shutdown()
    return {"syncs": n, "complete": complete, "complete_fraction": round(complete / n, 5),
            "last_feedback_us": pct(last, 1e6), "incomplete_at_sync": missed_at[:20],
            "drives_enabled_fraction": round(enabled_syncs / n, 5),
            "held_within_deg": round(math.degrees(strayed), 3)}


def bench_plant(rates: tuple[float, ...] = RATES_HZ, seconds: float = 8.0) -> dict:
    """The emulator process at each rate against :func:`hold_master`; then the node logic
    in-process, which leaves out what the transport and the host add."""
    out: dict = {"rates": {}}
    for i, rate in enumerate(rates):
        bus_cfg = BusConfig(interface="udp_loopback", channel=f"239.74.241.{i + 1}:{43300 + i}", fd=True)
        plant = subprocess.Popen([sys.executable, "-m", "tools.cli", "plant", "--can-interface", "udp_loopback",
                                  "--can-channel", bus_cfg.channel, "--fd", "--servo-rate", str(rate),
                                  "--duration", str(seconds + 30)], cwd=REPO,
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            while "plant ready" not in (plant.stdout.readline() or "plant ready"):
                pass
            sampler = CpuSampler({"plant": plant.pid})
            sampler.start()
            result = hold_master(bus_cfg, rate, seconds)
            cpu = sampler.stop()
        finally:
            plant.terminate()
            plant.wait(10)
        share = cpu["cpu_percent_of_one_core"]["plant"]
        result.update(cpu_percent=share, cpu_us_per_sync=None if share is None else round(share / 100.0 / rate * 1e6, 1),
                      steal_percent=cpu["steal_percent"])
        out["rates"][str(int(rate))] = result
    # sustained: at least 99 % of the SYNCs answered completely within the period (the misses,
    # listed per rate in incomplete_at_sync, come in bursts when the machine stalls the process)
    sustained = [int(r) for r, v in out["rates"].items() if v["complete_fraction"] >= 0.99]
    out["highest_sustained_sync_rate_hz"] = max(sustained, default=0)
    out["node_in_process"] = bench_node()
    return out

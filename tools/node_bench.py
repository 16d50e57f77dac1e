"""The emulator's node logic in-process: CPU per SYNC without the transport (``opspace bench plant``).

The compiled emulator (``opspace_core.Plant``) driven in the real-time loop's call pattern (each
frame taken at its arrival, the wire released at each frame's end, the F/T sample after the
SYNC) by a PD + gravity master holding the arm where it starts, its six drives enabled.
``contact``: a plane 0.5 mm inside the tool, so the tool presses it at every physics step (the
contact wrench evaluated each step, as in a force task). The figure is the process's CPU time
per SYNC less the master's own (measured alone); it includes the Python calls that feed the
frames in (about a dozen a SYNC), which the real emulator's loop thread does not make. It leaves
out the sockets and the wake-ups; ``paced`` puts back the sleep between SYNCs (on this VM each
period then begins on a vCPU back from idle, its caches cold). The emulator process in real
time (tools/plant_bench.py, the same hold) is the figure that counts.
"""

from __future__ import annotations

import time

import numpy as np
import pinocchio as pin

from bus import codec, ids
from bus.timing import BusTiming
from plant_emulator.config import PlaneContact, PlantConfig
from plant_emulator.core_params import new_plant
from robots.core_model import core_model
from robots.description import TOOL_FRAME, load_robot

SLACK_S = PlantConfig().release_resolution_s  # the real-time loop's release resolution
WARM_UP_SYNCS = 200
KP_NM_PER_RAD, KD_NM_S_PER_RAD = 200.0, 20.0  # the holding master's gains (here and tools/plant_bench.py)


def node_cpu_per_sync(rate_hz: float, contact: bool, syncs: int = 1500, paced: bool = False) -> dict:
    """CPU per SYNC of the node logic at ``rate_hz``, free or pressing a plane."""
    robot = load_robot()
    period = 1.0 / rate_hz
    timing = BusTiming(1e6, True, 5e6)
    cfg = PlantConfig()
    if contact:
        model = core_model(robot)
        p_W = model.kinematics(robot.configuration(cfg.initial_q), model.frame(TOOL_FRAME))[0]
        cfg = PlantConfig(contacts=(PlaneContact((float(p_W[0]) - 0.0005, 0.0, 0.0), (-1.0, 0.0, 0.0),
                                                 20000.0, 100.0, 0.1),))
    node = new_plant(cfg, robot, timing, period, lockstep=False)
    node.boot()
    node.handle(ids.NMT_ID, bytes([1, 0]), 0.0, True)
    for j in range(robot.nq):
        node.drive_set(j, "mode", 10.0)
    master = _HoldMaster(node, robot)
    for k in range(1, WARM_UP_SYNCS):
        _sync(node, master.frames(k), k * period, period)
    c0, t0 = time.process_time(), time.monotonic()
    for i, k in enumerate(range(WARM_UP_SYNCS, WARM_UP_SYNCS + syncs)):
        _sync(node, master.frames(k), k * period, period)
        if paced and (wait := t0 + (i + 1) * period - time.monotonic()) > 0:
            time.sleep(wait)
    c1, t1 = time.process_time(), time.monotonic()
    for k in range(syncs):  # the master's own share, to take away
        master.frames(WARM_UP_SYNCS + syncs)
    c2 = time.process_time()
    enabled = all(s == 4 for s in node.drive_states())
    return {"cpu_us_per_sync": round(((c1 - c0) - (c2 - c1)) / syncs * 1e6, 1), "syncs": syncs, "wall_s": round(t1 - t0, 4),
            "drives_enabled": enabled, "contact_force_N": round(float(-node.f_ext_W[0]), 2) + 0.0}


def bench_node(rates: tuple[float, ...] = (500.0, 1000.0)) -> dict:
    return {str(int(rate)): {"free": node_cpu_per_sync(rate, False), "contact": node_cpu_per_sync(rate, True),
                             "free_paced": node_cpu_per_sync(rate, False, paced=True)}
            for rate in rates}


class _HoldMaster:
    """SYNC and six RPDOs a cycle: enable, then gravity + PD about the starting pose."""

    def __init__(self, node, robot) -> None:
        self.node, self.robot = node, robot
        self.data = robot.model.createData()
        self.q0 = node.q.copy()
        self.nm_per_permille = np.array([node.drive_get(j, "rated_torque_mNm") * 1e-6 * robot.drives.gear_ratio[j]
                                         for j in range(robot.nq)])

    def frames(self, k: int) -> list[tuple[int, bytes]]:
        q, qd = self.node.q, self.node.qd
        g = pin.computeGeneralizedGravity(self.robot.model, self.data, q)
        tau = g + KP_NM_PER_RAD * (self.q0 - q) - KD_NM_S_PER_RAD * qd
        cw = 0x06 if k < 3 else 0x07 if k < 5 else 0x0F
        return [(ids.SYNC_ID, b"")] + [
            (ids.RPDO1_BASE + j + 1, codec.encode_drive_command(cw, tau[j] / self.nm_per_permille[j])[0])
            for j in range(self.robot.nq)]


def _sync(node, frames: list[tuple[int, bytes]], t: float, period: float) -> None:
    """One period as the real-time loop runs it: the master's frames at their arrival, then a
    wake-up at each frame release until the next SYNC."""
    for i, (cid, data) in enumerate(frames):
        at = t + i * 2e-6
        node.advance(at)
        node.handle(cid, data, at, True)
    now = t + 20e-6
    _wake(node, now)
    while (nxt := node.next_release()) is not None and nxt < t + period:
        now = max(now, nxt - SLACK_S)
        _wake(node, now)
    node.advance(t + period - 1e-6)


def _wake(node, now: float) -> None:
    node.advance(now)
    node.release(now + SLACK_S)
    node.after_sync()
    node.release(now + SLACK_S)
    node.background(now)

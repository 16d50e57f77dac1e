"""The emulator's node logic in-process: CPU per SYNC without the transport (``opspace bench plant``).

A :class:`~plant_emulator.node.PlantNode` on python-can's virtual bus, driven in the real-time
loop's call pattern (each frame taken at its arrival, the wire released at each frame's end,
the F/T sample after the SYNC) by a PD + gravity master holding the arm where it starts, its
six drives enabled. ``contact``: a plane 0.5 mm inside the tool, so the tool presses it at every
physics step (the contact wrench evaluated each step, as in a force task). The figure is the
process's CPU time per SYNC less the master's own (measured alone). It leaves out the sockets
and the wake-ups; ``paced`` puts back the sleep between SYNCs. On this VM the emulator process
in real time (tools/plant_bench.py, the same hold) costs about twice the unpaced figure or more,
and the paced one falls in between: what sleeping between SYNCs costs on the host, told apart
from what the sockets and the other processes cost (`opspace bench plant` prints all three).
"""

from __future__ import annotations

import time

import can
import pinocchio as pin

from bus import codec, ids
from bus.timing import BusTiming
from plant_emulator.config import PlaneContact, PlantConfig
from plant_emulator.node import PlantNode
from plant_emulator.process import take
from robots.description import load_robot

SLACK_S = PlantConfig().release_resolution_s  # the real-time loop's release resolution
WARM_UP_SYNCS = 200
KP_NM_PER_RAD, KD_NM_S_PER_RAD = 200.0, 20.0  # the holding master's gains (here and tools/plant_bench.py)


def node_cpu_per_sync(rate_hz: float, contact: bool, syncs: int = 1500, paced: bool = False) -> dict:
    """CPU per SYNC of the node logic at ``rate_hz``, free or pressing a plane. ``paced``: each
    SYNC's work starts at its own period on the monotonic clock, the process asleep in between,
    as in real time (on this VM that alone makes the same work cost 1.3-2x the CPU: each period
    begins on a vCPU back from idle, its caches cold)."""
    robot = load_robot()
    period = 1.0 / rate_hz
    timing = BusTiming(1e6, True, 5e6)
    cfg = PlantConfig()
    if contact:
        probe_bus = can.Bus(interface="virtual", channel="node-bench-probe")
        try:
            probe = PlantNode(cfg, robot, probe_bus, timing, period, lockstep=False)
            p_W = probe.arm.tool_pose_and_velocity(probe.state.q_rad, probe.state.qd_rad_s)[0]
        finally:
            probe_bus.shutdown()
        cfg = PlantConfig(contacts=(PlaneContact((float(p_W[0]) - 0.0005, 0.0, 0.0), (-1.0, 0.0, 0.0),
                                                 20000.0, 100.0, 0.1),))
    bus = can.Bus(interface="virtual", channel=f"node-bench-{rate_hz}-{contact}", receive_own_messages=False)
    try:
        node = PlantNode(cfg, robot, bus, timing, period, lockstep=False)
        node.boot()
        take(node, _frame(ids.NMT_ID, bytes([1, 0])), 0.0, None)
        for dr in node.drives:
            dr.set_mode(10)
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
    finally:
        bus.shutdown()
    enabled = all(dr.enabled for dr in node.drives)
    return {"cpu_us_per_sync": round(((c1 - c0) - (c2 - c1)) / syncs * 1e6, 1), "syncs": syncs, "wall_s": round(t1 - t0, 4),
            "drives_enabled": enabled, "contact_force_N": round(float(-node.f_ext_W[0]), 2) + 0.0}


def bench_node(rates: tuple[float, ...] = (500.0, 1000.0)) -> dict:
    return {str(int(rate)): {"free": node_cpu_per_sync(rate, False), "contact": node_cpu_per_sync(rate, True),
                             "free_paced": node_cpu_per_sync(rate, False, paced=True)}
            for rate in rates}


class _HoldMaster:
    """SYNC and six RPDOs a cycle: enable, then gravity + PD about the starting pose."""

    def __init__(self, node: PlantNode, robot) -> None:
        self.node, self.robot = node, robot
        self.data = robot.model.createData()
        self.q0 = node.state.q_rad.copy()

    def frames(self, k: int) -> list[can.Message]:
        st = self.node.state
        g = pin.computeGeneralizedGravity(self.robot.model, self.data, st.q_rad)
        tau = g + KP_NM_PER_RAD * (self.q0 - st.q_rad) - KD_NM_S_PER_RAD * st.qd_rad_s
        cw = 0x06 if k < 3 else 0x07 if k < 5 else 0x0F
        return [_frame(ids.SYNC_ID)] + [
            _frame(ids.RPDO1_BASE + j + 1, codec.encode_drive_command(cw, tau[j] / dr.link_Nm_per_permille)[0])
            for j, dr in enumerate(self.node.drives)]


def _frame(can_id: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_fd=True)


def _sync(node: PlantNode, frames: list[can.Message], t: float, period: float) -> None:
    """One period as the real-time loop runs it: the master's frames at their arrival, then a
    wake-up at each frame release until the next SYNC."""
    for i, m in enumerate(frames):
        take(node, m, t + i * 2e-6, None)
    now = t + 20e-6
    _wake(node, now)
    while (nxt := node.next_release_s()) is not None and nxt < t + period:
        now = max(now, nxt - SLACK_S)
        _wake(node, now)
    node.advance(t + period - 1e-6)


def _wake(node: PlantNode, now: float) -> None:
    node.advance(now)
    node.release(now + SLACK_S)
    node.after_sync()
    node.release(now + SLACK_S)
    node.background(now)


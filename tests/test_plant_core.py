"""The compiled emulator (core/src/plant*.cpp, drive.cpp) against the Python emulator it was
ported from (tests/oracles/plant, whose rules tests/test_plant_units.py tests), on the same
frames in lockstep: every frame it sends, every counter and every event identical, the arm's
state within rounding (pinocchio's ABA compiled twice, numpy's products against Eigen's).

The master here is scripted: enable, torques that swing the arm through its workspace, frames
that are garbage (random ids, lengths, payloads, extended, remote, FD on a classic bus), SDO
requests, NMT commands and the master's heartbeat, under every kind of injected fault.
"""

from __future__ import annotations

import json
import math

import can
import numpy as np
import pytest

from bus import codec, ids
from bus.timing import BusTiming
from plant_emulator.config import DriveConfig, FaultSpec, FtSensorConfig, PlaneContact, PlantConfig
from plant_emulator.core_params import joint_limits_inc, plant_params
from plant_emulator.process import _Dictionaries, PlantRun
from robots.core_model import core_model
from robots.description import load_robot, with_payload
from tests.oracles.plant.node import PlantNode, Sinks
import opspace_core as core

ROBOT = load_robot()
PERIOD = 0.002


class _Capture:
    """Where the oracle sends (a pure-function harness: the frames are compared, not delivered)."""

    def __init__(self) -> None:
        self.sent: list[tuple[int, bytes]] = []

    def send(self, msg, timeout=None) -> None:
        self.sent.append((msg.arbitration_id, bytes(msg.data)))

    def send_burst(self, msgs) -> None:
        for m in msgs:
            self.send(m)


class _Pair:
    def __init__(self, cfg: PlantConfig, robot, fd: bool) -> None:
        self.fd = fd
        timing = BusTiming(1e6, fd, 5e6)
        self.cap = _Capture()
        self.py_events: list[dict] = []
        self.py = PlantNode(cfg, robot, self.cap, timing, PERIOD, lockstep=True, sinks=Sinks(event=self.py_events.append))
        params = plant_params(cfg, robot, timing, PERIOD, True)
        self.cc = core.Plant(params, core_model(robot))
        run = PlantRun(cfg, robot, None, None, None, True, PERIOD)
        self.dictionaries = _Dictionaries(run, robot, params, self.cc)
        self.frames = 0

    def compare_release(self) -> None:
        self.py.release(math.inf)
        a, self.cap.sent = self.cap.sent, []
        b = [(i, bytes(d)) for i, d in self.cc.release(math.inf)]
        assert a == b
        self.frames += len(a)

    def feed(self, cid: int, data: bytes, t: float, **flags) -> None:
        msg = can.Message(arbitration_id=cid, data=data, is_extended_id=flags.get("extended", False),
                          is_fd=flags.get("fd", self.fd), is_remote_frame=flags.get("remote", False))
        self.py.handle(msg, t)
        self.cc.handle(cid, bytes(data), t, flags.get("fd", self.fd), flags.get("extended", False),
                       flags.get("remote", False))
        self.dictionaries.serve(self.cc.take_sdo())
        self.py.after_sync()
        self.cc.after_sync()
        self.compare_release()
        self.py.background(self.py.t)
        self.cc.background(self.cc.t)

    def advance(self, t: float) -> None:
        self.py.advance(t)
        self.cc.advance(t)
        np.testing.assert_allclose(self.cc.q, self.py.state.q_rad, rtol=0, atol=1e-11)
        np.testing.assert_allclose(self.cc.qd, self.py.state.qd_rad_s, rtol=0, atol=1e-8)

    def finish(self) -> None:
        assert self.cc.status()["counters"] == dict(sorted(self.py.counters.values.items()))
        cc_events = [json.loads(e) for e in self.cc.take_events()]
        assert len(cc_events) == len(self.py_events)
        for a, b in zip(cc_events, self.py_events):
            assert a.keys() == b.keys()
            for k in a:
                assert a[k] == pytest.approx(b[k], rel=1e-12) if isinstance(b[k], float) else a[k] == b[k], (k, a, b)
        st_c, st_p = self.cc.status(), self.py.status()
        assert st_c["drives"] == st_p["drives"] and st_c["ft"] == st_p["ft"]
        assert st_c["sync_count"] == st_p["sync_count"] and st_c["faults_injected"] == st_p["faults_injected"]


def _sdo_read(node: int, index: int, sub: int = 0) -> tuple[int, bytes]:
    return ids.Function.SDO_RX + node, bytes([0x40, index & 0xFF, index >> 8, sub, 0, 0, 0, 0])


def _sdo_write(node: int, index: int, sub: int, value: int, size: int) -> tuple[int, bytes]:
    command = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
    return ids.Function.SDO_RX + node, bytes([command, index & 0xFF, index >> 8, sub]) + value.to_bytes(4, "little", signed=value < 0)


def _script(pair: _Pair, syncs: int, seed: int, junk: float = 0.0, quick_stop_at: int | None = None,
            heartbeat_until: int | None = None) -> None:
    rng = np.random.default_rng(seed)
    pair.py.boot()
    pair.cc.boot()
    pair.compare_release()
    for cid, data in (_sdo_write(n, 0x6060, 0, 10, 1) for n in range(1, 7)):
        pair.feed(cid, data, 0.0)
    for cid, data in (_sdo_write(2, 0x1016, 1, (127 << 16) | 30, 4), _sdo_write(3, 0x1801, 1, 0x283, 4),
                      _sdo_read(1, 0x6041), _sdo_read(7, 0x2110), _sdo_read(4, 0x1018, 4), (0x601, b"\x80" * 8),
                      _sdo_write(5, 0x6060, 0, 3, 1)):
        pair.feed(cid, data, 0.0)
    pair.feed(ids.NMT_ID, codec.encode_nmt(ids.NmtCommand.START, 0), 0.0)
    pair.feed(0x207, codec.encode_ft_command(codec.FT_CMD_BIAS), 0.0)
    for k in range(1, syncs + 1):
        t = k * PERIOD
        pair.advance(t)
        pair.feed(ids.SYNC_ID, b"", t)
        cw = 0x06 if k < 10 else 0x0F
        if quick_stop_at is not None and k >= quick_stop_at:
            cw = 0x02
        if k > syncs - 60:
            cw = 0x06
        for j in range(6):
            torque = 0.0 if k < 12 else 250.0 * math.sin(0.004 * k + j) + rng.normal() * 30.0
            pair.feed(ids.RPDO1_BASE + j + 1, codec.encode_drive_command(cw, torque)[0], t)
        if heartbeat_until is not None and k < heartbeat_until and k % 10 == 0:
            pair.feed(ids.cob_id(ids.Function.HEARTBEAT, ids.MASTER_NODE), codec.encode_heartbeat(5), t)
        if k == syncs // 2:
            pair.feed(*_sdo_read(3, 0x6064), t)
            pair.feed(0x207, codec.encode_ft_command(codec.FT_CMD_REQUEST_SAMPLE), t)
        while junk and rng.random() < junk:
            cid = int(rng.integers(0, 0x800))
            data = bytes(rng.integers(0, 256, int(rng.integers(0, 9))).tolist())
            kind = rng.random()
            pair.feed(cid, data, t, extended=kind < 0.05, remote=0.05 <= kind < 0.1,
                      fd=(not pair.fd) and 0.1 <= kind < 0.15 or pair.fd)
    pair.finish()


_FACE = PlaneContact(point_m=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0))


def _plane_under_tool(offset_m: float = 0.004, **kw) -> PlaneContact:
    model = core_model(ROBOT)
    p = model.kinematics(ROBOT.configuration("qn"), model.frame("tool"))[0]
    return PlaneContact(point_m=(float(p[0]), float(p[1]), float(p[2]) - offset_m), normal=(0.0, 0.0, 1.0), **kw)


CASES = {
    "free_classic": (PlantConfig(), False, {}),
    "junk_fd": (PlantConfig(), True, {"junk": 0.3}),
    "junk_classic": (PlantConfig(seed=4), False, {"junk": 0.3}),
    "face_on_a_plane_with_faults": (PlantConfig(contacts=(_plane_under_tool(),), tool_face_radius_m=0.02, faults=(
        FaultSpec(kind="drop", frame="TPDO1", probability=0.03), FaultSpec(kind="corrupt", frame="FT", probability=0.05),
        FaultSpec(kind="delay", frame="TPDO2", node=3, at_s=0.1, duration_s=0.2, latency_s=0.0007),
        FaultSpec(kind="drop", frame="RPDO1", node=2, probability=0.02))), True, {}),
    "chamfered_hole": (PlantConfig(contacts=(_plane_under_tool(0.002, hole_radius_m=0.003, hole_chamfer_m=0.002),)),
                       False, {}),
    "payload_and_noise_filter": (PlantConfig(payload_kg=2.0, payload_com_m=(0.0, 0.01, 0.05),
                                             ft_sensor=FtSensorConfig(cutoff_hz=80.0), seed=9), True, {}),
    "timed_faults": (PlantConfig(faults=(
        FaultSpec(kind="encoder_glitch", node=4, at_s=0.05, duration_s=0.02, offset_inc=900),
        FaultSpec(kind="bus_off", at_s=0.2, duration_s=0.03),
        FaultSpec(kind="drive_fault", node=5, at_s=0.4, code=0x2310))), True, {}),
    "quick_stop_option_2_and_limits": (PlantConfig(drive=DriveConfig(quick_stop_option=2, position_limit_fault=True,
                                                                     over_torque_fault=True)), False,
                                       {"quick_stop_at": 150}),
    "heartbeat_consumer_trips": (PlantConfig(), True, {"heartbeat_until": 120}),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_the_compiled_emulator_sends_what_the_python_one_sends(name):
    cfg, fd, kw = CASES[name]
    robot = with_payload(ROBOT, cfg.payload_kg, cfg.payload_com_m) if cfg.payload_kg else ROBOT
    pair = _Pair(cfg, robot, fd)
    _script(pair, 300, seed=len(name), **kw)
    assert pair.frames > 300 * 6


def test_its_truth_and_bus_load_are_the_pythons():
    cfg = PlantConfig(contacts=(_plane_under_tool(),))
    pair = _Pair(cfg, ROBOT, True)
    loads: list = []
    truths: list = []
    pair.py.sinks.bus_load = lambda load, k: loads.append((k, load))
    pair.py.sinks.truth = truths.append
    _script(pair, 100, seed=1)
    cols = pair.cc.take_truths()
    assert cols["t_s"].size == len(truths) == 100
    np.testing.assert_array_equal(cols["sync_count"], [t["sync_count"] for t in truths])
    np.testing.assert_allclose(cols["q_rad"], [t["q_rad"] for t in truths], atol=1e-11)
    np.testing.assert_allclose(cols["f_ext_W"], [t["f_ext_W"] for t in truths], atol=1e-6)
    np.testing.assert_array_equal(cols["drive_state"], [t["drive_state"] for t in truths])
    load = pair.cc.take_loads()
    assert load["sync_count"].tolist() == [k for k, _ in loads]
    np.testing.assert_allclose(load["busy_s"], [l.busy_s for _, l in loads], rtol=1e-12)
    np.testing.assert_array_equal(load["frames"], [l.frames for _, l in loads])


def test_frame_lengths_equal_bus_timings():
    from bus.timing import frame_bits
    rng = np.random.default_rng(2)
    for _ in range(3000):
        cid = int(rng.integers(0, 0x800))
        data = bytes(rng.integers(0, 256, int(rng.choice([0, 1, 2, 3, 4, 5, 6, 7, 8]))).tolist())
        for fd in (False, True):
            b = frame_bits(cid, data, fd=fd, brs=fd)
            assert core.frame_bits(cid, data, fd, fd) == (b.nominal_bits, b.data_bits, b.stuff_bits)
        t = BusTiming(1e6, True, 5e6)
        assert core.BusTiming(1e6, True, 5e6).duration_s(cid, data) == t.duration_s(cid, data)


def test_json_numbers_are_pythons_repr():
    rng = np.random.default_rng(3)
    values = [0.0, -0.0, 1.0, 0.1, 1e-5, 1.5e16, 123456.789, 2.0 ** 60, 1e-4, 0.00012, 9.999999999999999e15]
    values += list(rng.normal(size=200) * 10.0 ** rng.integers(-12, 20, size=200))
    for v in values:
        assert core.json_number(float(v)) == json.dumps(float(v)), v


def test_the_injectors_generators_are_pythons_and_numpys():
    """The fault injector's draws (random.Random) and the F/T sensor's noise (numpy's PCG64
    and ziggurat normal) as the Python emulator drew them: a noisy unbiased sensor's counts."""
    cfg = PlantConfig(ft_sensor=FtSensorConfig(noise_N=3.0, noise_Nm=0.5), seed=123)
    pair = _Pair(cfg, ROBOT, False)
    _script(pair, 200, seed=7)

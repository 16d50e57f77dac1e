"""``opspace plant`` as a separate OS process on the harness bus, driven by real masters."""

from __future__ import annotations

import json
import math
import random
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import can
import canopen
import numpy as np
import pytest

from bus import codec, ids, messages
from bus.cia402 import State
from bus.factory import BusConfig, open_bus
from bus.topics import Topics
from plant_emulator.dictionary import DRIVE_EDS
from robots.description import load_robot

from tests.harness import bus_args
from tests.scripted_master import ScriptedMaster, sdo_read, sdo_write
from tests.test_timing import _reference_classic_bits

ROBOT = load_robot()


def write_config(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def classic(cfg: BusConfig) -> BusConfig:
    return replace(cfg, fd=False)


def fd(cfg: BusConfig) -> BusConfig:
    return BusConfig(interface=cfg.interface, channel=cfg.channel, fd=True)


def inc_per_rad(j: int) -> float:
    return ROBOT.drives.gear_ratio[j] * ROBOT.drives.encoder_cpr[j] / (2 * math.pi)


class TruthCollector:
    """Subscribes to the emulator's DEBUG ground-truth topic."""

    def __init__(self, session, robot: str = "puma560") -> None:
        self.by_sync: dict[int, dict] = {}
        self.loads: list[dict] = []
        self._subs = [session.declare_subscriber(Topics(robot).plant_truth, self._truth),
                      session.declare_subscriber(Topics(robot).bus_load, self._load)]

    def _truth(self, sample) -> None:
        d = messages.PLANT_TRUTH.decode(sample.payload.to_bytes())
        for i, sync in enumerate(d["sync_count"]):
            self.by_sync[int(sync)] = {k: (v[i] if isinstance(v, np.ndarray) else v) for k, v in d.items()}

    def _load(self, sample) -> None:
        self.loads.append(messages.BUS_LOAD.decode(sample.payload.to_bytes()))

    def wait(self, sync_count: int, timeout: float = 5.0) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if sync_count in self.by_sync:
                return self.by_sync[sync_count]
            time.sleep(0.005)
        raise AssertionError(f"no truth for SYNC {sync_count}; have up to {max(self.by_sync, default=None)}")


def start_plant(spawn, cfg: BusConfig, *extra: str, router: str | None = None, config: Path | None = None):
    args = ["plant", *bus_args(cfg), *extra]
    args += ["--zenoh-connect", router] if router else []
    if config:
        args += ["--config", str(config)]
    p = spawn(*args)
    p.wait_for_output("plant ready", timeout=60)
    return p


# --- interoperability: python canopen's CiA 402 master --------------------------------------------

def canopen_beside_plant(spawn, can_config: BusConfig, tmp_path: Path, plant_toml: str) -> canopen.Network:
    """A plant at 100 Hz SYNC on classic CAN with ``plant_toml``, and python canopen's network on
    its bus (the caller disconnects it)."""
    bus_cfg = classic(can_config)
    start_plant(spawn, bus_cfg, "--servo-rate", "100", config=write_config(tmp_path / "plant.toml", plant_toml))
    network = canopen.Network()
    network.connect(interface=bus_cfg.interface, channel=bus_cfg.channel)
    return network


def _readme_master() -> str:
    """The python canopen master of the README's "Use the emulated drives with your own master"."""
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = text.split("## Use the emulated drives with your own master", 1)[1]
    return section.split("```python\n", 1)[1].split("```", 1)[0]


def test_the_emulator_alone_serves_the_readmes_classic_canopen_master_on_its_fd_bus(spawn, can_config, tmp_path):
    """`opspace plant` with nothing else running (no zenoh router: zenoh is off unless asked),
    on its default CAN FD bus, and the README's python canopen master run as written on a
    classic-CAN bus (only its interface and channel put on the test's bus): every SDO answered,
    the mode read back, the TPDO1 a classic SYNC brought - classic frames in answer to classic
    ones (a classic master got no SDO answer at all)."""
    plant = start_plant(spawn, fd(can_config))
    assert "zenoh off" in plant.output()
    code = _readme_master().replace('interface="udp_loopback", channel="239.74.163.2:43113"',
                                    f'interface="{can_config.interface}", channel="{can_config.channel}"')
    assert f'channel="{can_config.channel}"' in code
    script = tmp_path / "example.py"
    script.write_text(code)
    done = subprocess.run([sys.executable, str(script)], cwd=Path(__file__).resolve().parents[1],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    lines = dict(line.split(" ", 1) for line in done.stdout.splitlines())
    assert lines["device"] == "type 0x20192" and lines["mode"] == "10", done.stdout
    assert lines["vendor"].startswith("0x") and "position" in lines["statusword"], done.stdout
    assert plant.proc.poll() is None  # still serving


def test_canopen_base_node_402_runs_the_emulated_drives(spawn, can_config, tmp_path):
    """A third-party master (canopen.BaseNode402 with our EDS) NMT-starts each drive, reads its
    configuration by SDO, takes it to OPERATION ENABLED, commands torque by RPDO and reads
    position by TPDO after SYNC."""
    network = canopen_beside_plant(spawn, can_config, tmp_path, "[plant.drive]\nsync_timeout_s = 0.5\nrpdo_watchdog_periods = 0\n")
    try:
        nodes = []
        for nid in ids.DRIVE_NODES:
            node = canopen.BaseNode402(nid, str(DRIVE_EDS))
            network.add_node(node)
            node.nmt.wait_for_heartbeat(5.0)
            assert node.sdo[0x1000].raw == 0x00020192  # CiA 402 servo drive
            assert node.sdo[0x6502].raw & 0x200  # cyclic synchronous torque supported
            rated = node.sdo[0x6076].raw
            cpr = node.sdo[0x608F][1].raw
            ratio = node.sdo[0x6091][1].raw / node.sdo[0x6091][2].raw
            assert cpr == ROBOT.drives.encoder_cpr[nid - 1]
            assert ratio == pytest.approx(abs(ROBOT.drives.gear_ratio[nid - 1]), rel=1e-4)
            assert rated == round(0.5 * ROBOT.drives.torque_limit_Nm[nid - 1] / ratio * 1000)
            node.setup_402_state_machine()  # reads the PDO configuration by SDO
            nodes.append(node)
        network.sync.start(0.01)
        for node in nodes:
            node.nmt.state = "OPERATIONAL"
            node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
            assert node.op_mode == "CYCLIC SYNCHRONOUS TORQUE"
            node.rpdo[1]["Target torque"].raw = 0
            node.rpdo[1].start(0.01)
        for node in nodes:
            node.state = "OPERATION ENABLED"
            assert node.state == "OPERATION ENABLED"
        wrist = nodes[5]
        wrist.tpdo[1].wait_for_reception(1.0)
        start = wrist.tpdo[1]["Position actual value"].raw
        wrist.rpdo[1]["Target torque"].raw = 600  # per mille of rated torque
        time.sleep(0.5)
        wrist.tpdo[1].wait_for_reception(1.0)
        moved = wrist.tpdo[1]["Position actual value"].raw - start
        assert moved > 200, f"joint 6 moved {moved} increments under a positive torque"
        for node in nodes:
            node.state = "SWITCH ON DISABLED"
    finally:
        network.sync.stop()
        network.disconnect()


def test_ft_sensor_reports_how_it_samples(spawn, can_config, tmp_path):
    """The sensor's TPDO1 transmission type (0x1800:02) says whether a sample follows every SYNC
    (1, the default: the master's lockstep then waits for it) or only the 0x02 request (254)."""
    from plant_emulator.dictionary import FTS_EDS
    network = canopen_beside_plant(spawn, can_config, tmp_path, '[plant.ft_sensor]\ntrigger = "request"\n')
    try:
        node = canopen.RemoteNode(ids.FT_NODE, str(FTS_EDS))
        network.add_node(node)
        node.nmt.wait_for_heartbeat(5.0)
        assert node.sdo[0x1800][2].raw == 254
        assert node.sdo[0x2110].raw == codec.FT_COUNTS_PER_N
    finally:
        network.disconnect()


# --- lockstep: enable sequence, encoder, CST torque timing, RPDO watchdog ------------------------------

def test_lockstep_enable_encoder_torque_and_watchdog(spawn, can_config, zenoh_router, zenoh_client, tmp_path):
    bus_cfg = fd(can_config)
    conf = write_config(tmp_path / "plant.toml", "[plant.drive]\nrpdo_watchdog_periods = 2\n")
    truth = TruthCollector(zenoh_client)
    time.sleep(0.3)
    start_plant(spawn, bus_cfg, "--lockstep", "--servo-rate", "1000", router=zenoh_router, config=conf)
    with open_bus(bus_cfg) as bus:
        m = ScriptedMaster(bus, fd=True)
        m.nmt(ids.NmtCommand.START)
        sync = 0

        def cycle(commands: dict[int, tuple[int, float]]):
            nonlocal sync
            for node, (cw, tq) in commands.items():
                m.rpdo(node, cw, tq)
            c = m.sync()
            sync += 1
            return c

        c = cycle({})
        assert {c.statusword[n] & 0x6F for n in ids.DRIVE_NODES} == {0x40}  # switch on disabled
        with pytest.raises(AssertionError, match="abort 0x06090030"):
            sdo_write(m, 6, 0x6060, 0, 8, 1)  # cyclic synchronous position: not supported here
        for n in ids.DRIVE_NODES:
            sdo_write(m, n, 0x6060, 0, 10, 1)  # cyclic synchronous torque
            assert sdo_read(m, n, 0x6061) == 10
        # enable joints 1 (vertical axis: no gravity load) and 6 (wrist roll); the others stay braked
        active = (1, 6)
        seen = []
        for cw in (0x06, 0x0F, 0x0F, 0x0F):
            c = cycle({n: (cw, 0) for n in active})
            seen.append(c.statusword[6] & 0x6F)
        assert seen[-1] == 0x27 and 0x21 in seen  # ready to switch on, then operation enabled
        assert c.statusword[2] & 0x6F == 0x40  # untouched drives stay disabled

        # encoder: every reported position is the true angle to within one increment
        for _ in range(5):
            c = cycle({n: (0x0F, 0) for n in active})
            t = truth.wait(sync)
            for j in range(6):
                assert abs(c.position[j + 1] - t["q_rad"][j] * inc_per_rad(j)) <= 1.0

        # torque: a command sent in period k is applied at SYNC k+1, through the current-loop lag
        rated6 = sdo_read(m, 6, 0x6076)
        k = sync
        cycle({1: (0x0F, 0), 6: (0x0F, 400)})  # sent after SYNC k, before SYNC k+1
        t_k1 = truth.wait(k + 1)
        assert t_k1["tau_applied_Nm"][5] == 0.0  # not yet: SYNC k+1 only latches it
        cycle({1: (0x0F, 0), 6: (0x0F, 400)})
        t_k2 = truth.wait(k + 2)
        target = 400 * rated6 * 1e-6 * ROBOT.drives.gear_ratio[5]
        assert t_k2["tau_applied_Nm"][5] == pytest.approx(target * (1 - math.exp(-0.001 / 0.0003)), rel=1e-9)

        # watchdog: the master stops sending RPDOs (SYNC goes on) -> fault within 3 SYNC periods
        silent_from = sync + 1
        for _ in range(3):
            c = cycle({})
        emcy = [f for f in m.log if f.arbitration_id in (0x081, 0x086)]
        codes = {f.arbitration_id: codec.decode_emergency(bytes(f.data))[0] for f in emcy}
        assert codes == {0x081: 0x8250, 0x086: 0x8250}  # RPDO timeout
        t_after = truth.wait(sync)
        assert t_after["drive_state"][0] == State.FAULT and t_after["tau_applied_Nm"][0] == 0.0  # torque off
        assert t_after["brake_engaged"][0] == 1.0  # joint 1's holding brake closed
        assert c.statusword[1] & 0x4F == 0x08  # fault bit reported
        fault_sync = next(s for s in range(silent_from, sync + 1) if truth.wait(s)["drive_state"][0] == State.FAULT)
        assert fault_sync - silent_from + 1 <= 3


def run_scripted_lockstep(spawn, bus_cfg: BusConfig, conf: Path, cycles: int = 60) -> list[tuple[int, bytes]]:
    """One deterministic session; returns the frames the emulator sent, in order."""
    plant = start_plant(spawn, bus_cfg, "--lockstep", "--servo-rate", "1000", config=conf)
    rng = random.Random(42)
    with open_bus(bus_cfg) as bus:
        m = ScriptedMaster(bus, fd=bus_cfg.fd)
        for n in ids.DRIVE_NODES:
            sdo_write(m, n, 0x6060, 0, 10, 1)
        m.nmt(ids.NmtCommand.START)
        m.sync()
        for k in range(cycles):
            cw = 0x06 if k < 2 else 0x0F
            m.all_rpdo(cw, {n: rng.randint(-300, 300) for n in (1, 4, 5, 6)})
            m.sync()
        m.drain(0.3)
        plant_ids = set(range(0x081, 0x088)) | set(range(0x181, 0x188)) | set(range(0x281, 0x288)) \
            | set(range(0x581, 0x588)) | set(range(0x701, 0x708))
        frames = [(f.arbitration_id, bytes(f.data)) for f in m.log if f.arbitration_id in plant_ids]
    plant.stop()
    return frames


def test_frames_due_together_leave_in_bursts_on_udp_loopback(spawn, can_config, tmp_path):
    """Lockstep releases a SYNC's answers at once: on udp_loopback they go out as burst datagrams
    (one wake-up per receiver per burst), and the master reads every frame of them, in order."""
    import socket
    from bus.transport.udp_loopback import MAX_BURST, parse_channel, unpack_datagram
    if can_config.interface != "udp_loopback":
        pytest.skip("bursts are a udp_loopback datagram format")
    bus_cfg = fd(can_config)
    plant = start_plant(spawn, bus_cfg, "--lockstep", "--servo-rate", "1000")
    group, port = parse_channel(bus_cfg.channel)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    raw.bind((group, port))
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(group) + socket.inet_aton("127.0.0.1"))
    raw.settimeout(0.5)
    try:
        with open_bus(bus_cfg) as bus:
            m = ScriptedMaster(bus, fd=True)
            m.nmt(ids.NmtCommand.START)
            m.drain(0.3)
            while True:  # what the raw socket saw so far (boot-up, NMT)
                try:
                    raw.recv(4096)
                except socket.timeout:
                    break
            m.sync()
            m.drain(0.3)
            datagrams = []
            while True:
                try:
                    datagrams.append(raw.recv(4096))
                except socket.timeout:
                    break
            read_by_master = [f.arbitration_id for f in m.log if f.arbitration_id & 0x780 in (0x180, 0x280)]
    finally:
        raw.close()
        plant.stop()
    frames = [unpack_datagram(d, 0.0, None) for d in datagrams]
    assert all(f is not None for f in frames)
    is_pdo = lambda cid: cid & 0x780 in (0x180, 0x280)  # noqa: E731
    answers = [[m.arbitration_id for m in f if is_pdo(m.arbitration_id)] for f in frames]
    answers = [a for a in answers if a]
    pdo_ids = [cid for a in answers for cid in a]
    tpdo1 = {ids.cob_id(ids.Function.TPDO1, n) for n in ids.DRIVE_NODES}
    assert tpdo1 <= set(pdo_ids)
    # bursts of at most MAX_BURST frames (a heartbeat due at the same SYNC may share one)
    assert len(answers) <= math.ceil((len(pdo_ids) + 7) / MAX_BURST) < len(pdo_ids)
    assert read_by_master[-len(pdo_ids):] == pdo_ids  # the master read them all, in wire order


def test_lockstep_frame_streams_are_identical(spawn, can_config, tmp_path):
    """Same inputs -> the same frames, bit for bit (noise, fault draws and physics included)."""
    conf = write_config(tmp_path / "plant.toml", """
[plant.ft_sensor]
noise_N = 0.5
[[plant.faults]]
kind = "corrupt"
frame = "FT"
probability = 0.2
""")
    bus_cfg = fd(can_config)
    first = run_scripted_lockstep(spawn, bus_cfg, conf)
    second = run_scripted_lockstep(spawn, bus_cfg, conf)
    assert len(first) > 60 * 8
    assert first == second


def test_bus_load_and_frame_timing_match_hand_computation(spawn, can_config, zenoh_router, zenoh_client, tmp_path):
    """Classic CAN 1 Mbit/s at 500 Hz: the modelled busy time of each SYNC period is the sum of
    the exact lengths (independent bit-string model of tests/test_timing.py) of the frames on
    the wire in that period; the feedback finishes after SYNC + TPDOs + F/T frames."""
    bus_cfg = classic(can_config)
    collector = TruthCollector(zenoh_client)
    time.sleep(0.3)
    start_plant(spawn, bus_cfg, "--lockstep", "--servo-rate", "500", router=zenoh_router)
    periods: dict[int, list[tuple[int, bytes]]] = {}
    with open_bus(bus_cfg) as bus:
        m = ScriptedMaster(bus, fd=False)
        m.nmt(ids.NmtCommand.START)
        m.drain(0.3)
        for k in range(1, 221):
            c = m.sync()
            frames = [(0x080, b"")] + [(f.arbitration_id, bytes(f.data)) for f in c.frames]
            m.all_rpdo(0x06)
            frames += [(0x200 + n, codec.encode_drive_command(0x06, 0)[0]) for n in ids.DRIVE_NODES]
            periods[k] = frames
        m.sync()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and sum(l["records"] for l in collector.loads) < 200:
            time.sleep(0.05)
    records = {}
    for batch in collector.loads:
        for i in range(batch["records"]):
            records[int(batch["sync_count"][i])] = {k: batch[k][i] for k in ("busy_s", "load", "frames", "feedback_done_s")}
    checked = 0
    for k, frames in periods.items():
        r = records.get(k)
        if r is None or r["frames"] != len(frames):
            continue  # a period with a heartbeat in it: the capture above does not list those
        hand = sum(_reference_classic_bits(cid, data) for cid, data in frames) * 1e-6
        assert r["busy_s"] == pytest.approx(hand, abs=1e-12)
        assert r["load"] == pytest.approx(hand / 0.002)
        feedback = [(cid, d) for cid, d in frames if cid == 0x080 or 0x181 <= cid <= 0x187 or cid == 0x287]
        assert r["feedback_done_s"] == pytest.approx(sum(_reference_classic_bits(c, d) for c, d in feedback) * 1e-6)
        checked += 1
    assert checked >= 150
    assert 0.6 < np.mean([r["load"] for r in records.values()]) < 0.8  # ~1.5 ms of 2 ms


# --- real time: SYNC loss ------------------------------------------------------------------------

WATCHDOG_PERIOD_S = 0.005


def sync_watchdog_faults(spawn, can_config, tmp_path, cycles: int,
                         each_cycle=lambda k, plant: None) -> tuple[list[dict], list[tuple[float, float]]]:
    """A real-time emulator whose drives' SYNC watchdog is 2.5 periods; a scripted master enables
    drive 1 and sends SYNC and RPDO every period for ``cycles`` (``each_cycle(k, plant)`` first),
    then goes silent. Returns drive 1's SYNC-watchdog EMCY events and when each SYNC was sent
    (monotonic s just before and just after the send: this process can be stalled too)."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    period = WATCHDOG_PERIOD_S
    sent: list[tuple[float, float]] = []  # (before, after) each SYNC's send
    conf = write_config(tmp_path / "plant.toml", f"[plant.drive]\nsync_timeout_s = {2.5 * period}\n")
    out = tmp_path / "out"
    bus_cfg = fd(can_config)
    plant = start_plant(spawn, bus_cfg, "--servo-rate", str(1 / period), "--out", str(out), config=conf)
    with open_bus(bus_cfg) as bus:
        m = ScriptedMaster(bus, fd=True)
        m.nmt(ids.NmtCommand.START)
        next_t = time.monotonic()
        for k in range(cycles):
            each_cycle(k, plant)
            m.rpdo(1, 0x06 if k < 3 else 0x0F, 0)
            before = time.monotonic()
            m.send(ids.SYNC_ID, b"")
            sent.append((before, time.monotonic()))
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
        time.sleep(0.5)  # silence
    plant.stop()
    events = [json.loads(l) for l in (out / "plant-events.jsonl").read_text().splitlines()]
    return [e for e in events if e["type"] == "emcy" and e["source"] == "sync" and e["node"] == 1], sent


def test_realtime_sync_loss_takes_torque_off_within_three_periods(spawn, can_config, tmp_path):
    """The master goes silent (no SYNC, no RPDO): the drive's SYNC watchdog trips in emulator
    time within 3 SYNC periods of the last SYNC, with torque off and the brake closed."""
    sync_faults, _ = sync_watchdog_faults(spawn, can_config, tmp_path, 120)
    assert len(sync_faults) == 1, sync_faults
    e = sync_faults[0]
    assert e["code"] == 0x8100 and e["state"] == "FAULT" and e["torque_cmd_Nm"] == 0.0 and e["brake_engaged"]
    assert 2.5 * WATCHDOG_PERIOD_S < e["t_s"] - e["last_sync_s"] <= 3 * WATCHDOG_PERIOD_S


def test_a_stall_of_the_emulator_is_not_blamed_on_the_master(spawn, can_config, tmp_path):
    """The emulator's own process stopped (SIGSTOP) for 8 SYNC periods while the master keeps
    sending SYNC and RPDOs on time: when it runs again it handles the frames that waited in its
    socket at the times they arrived, so its drives' SYNC watchdog (2.5 periods) does not trip.
    (Handled at the time it read them, after the physics had run up to then, every drive
    faulted with EMCY 0x8100.) The master's real silence still trips it. Two ways this failed:
    physics advanced to "now" before the socket was read, when the stop fell outside the loop's
    wait (fault at SYNC 100); and the SYNCs arriving during the backlog's handling (~15 ms here)
    taken as at its start (fault at SYNC 111-112, the master's SYNCs 5 ms apart throughout).

    This test's own process is the master, and this machine stalls processes for tens of ms at
    times: a fault after SYNC n with the master's next SYNC really more than 2.5 periods later is
    the master's silence, rightly tripped. Such a run shows the stall handled if it came after
    the stall had passed; one that came before is retried (at most three runs)."""
    def stall(k: int, plant) -> None:
        if k == 100:
            plant.signal(signal.SIGSTOP)
        elif k == 108:
            plant.signal(signal.SIGCONT)

    for attempt in range(3):
        sync_faults, sent = sync_watchdog_faults(spawn, can_config, tmp_path / f"run{attempt}", 200, stall)
        assert len(sync_faults) == 1, sync_faults  # a drive in FAULT stays there
        n = sync_faults[0]["sync_count"]
        if n == 200:
            return  # the silence at the end, not the stall
        # the longest the master can have been silent after its n-th SYNC: from just before it
        # was sent until just after the next one was
        gap = sent[n][1] - sent[n - 1][0]
        assert gap > 2.5 * WATCHDOG_PERIOD_S, (
            f"the watchdog tripped after SYNC {n}, yet the master sent the next within {gap * 1e3:.1f} ms")
        if n > 115:
            return  # the master's own stall, after the emulator's had passed without a fault
    raise AssertionError("three runs in a row in which this process stalled before the emulator's stall had passed")


def test_an_emulator_slower_than_its_syncs_still_answers(spawn, can_config, tmp_path):
    """SYNCs and RPDOs as fast as this process can send them (here ~11 000 a second; two SYNC
    periods to a datagram where the bus takes bursts: on a slow day one period a datagram came
    to only 2 500-2 700 a second, not a flood), faster than the emulator handles them: it falls
    behind and answers late, but it answers while the flood lasts. (Its drain used to run until
    the socket was empty, which a master faster than the emulator never lets happen: not one
    answer during the flood.)"""
    bus_cfg = fd(can_config)
    plant = start_plant(spawn, bus_cfg, "--servo-rate", "4000")  # its highest; the master goes faster
    flood_s = 1.5
    with open_bus(bus_cfg) as bus:
        m = ScriptedMaster(bus, fd=True)
        m.nmt(ids.NmtCommand.START)
        m.drain(0.3)
        frames = [can.Message(arbitration_id=ids.SYNC_ID, data=b"", is_extended_id=False, is_fd=True, bitrate_switch=True)]
        frames += [can.Message(arbitration_id=0x200 + n, data=codec.encode_drive_command(0x06, 0)[0], is_extended_id=False,
                               is_fd=True, bitrate_switch=True) for n in ids.DRIVE_NODES]
        burst = getattr(bus, "send_burst", None)
        sent = answered = 0
        end = time.monotonic() + flood_s
        while time.monotonic() < end:
            if burst is not None:
                burst(frames + frames)  # 14 frames: one datagram
                sent += 2
            else:
                for f in frames:
                    bus.send(f)
                sent += 1
            while (msg := bus.recv(0.0)) is not None:
                answered += msg.arbitration_id == 0x181  # drive 1's TPDO1: one per SYNC handled
            time.sleep(0)  # (yield: the emulator may share this CPU)
    assert plant.stop() == 0
    assert sent > 3000 * flood_s  # a flood: above the emulator's own highest rate
    # answers while flooded (this machine: ~5 000 of ~16 000; before the drain was bounded, 0)
    assert answered > 0.05 * sent, (answered, sent)


# --- bad input: 10 000 random frames ---------------------------------------------------------------

CONSUMED_DLC = {0x000: {2}, 0x080: {0, 1}, 0x207: {1}, 0x77F: {1}}
CONSUMED_DLC.update({0x200 + n: {4} for n in ids.DRIVE_NODES})
CONSUMED_DLC.update({0x600 + n: {8} for n in range(1, 8)})
NMT_COMMANDS = {0x01, 0x02, 0x80, 0x81, 0x82}


def expected_kind(cid: int, data: bytes) -> str:
    """Independent classification of what the emulator must do with a frame."""
    if cid not in CONSUMED_DLC:
        return "not_for_us"
    if len(data) not in CONSUMED_DLC[cid]:
        return "malformed"
    if cid == 0x000 and data[0] not in NMT_COMMANDS:
        return "malformed"
    return "used"


def test_ten_thousand_random_frames_leave_the_emulator_running(spawn, can_config, tmp_path):
    out = tmp_path / "out"
    bus_cfg = classic(can_config)
    plant = start_plant(spawn, bus_cfg, "--servo-rate", "200", "--out", str(out))
    rng = random.Random(10_000)
    tally = {"used": 0, "malformed": 0, "not_for_us": 0}
    sent = 0
    with open_bus(bus_cfg) as master_bus, open_bus(bus_cfg) as injector:
        m = ScriptedMaster(master_bus, fd=False)
        m.nmt(ids.NmtCommand.START)
        tally["used"] += 1
        sent += 1
        for chunk in range(50):
            for _ in range(200):
                cid = rng.choice([rng.randint(0, 0x7FF), rng.choice(list(CONSUMED_DLC))])
                data = bytes(rng.randint(0, 255) for _ in range(rng.randint(0, 8)))
                injector.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
                tally[expected_kind(cid, data)] += 1
                sent += 1
            m.send(ids.SYNC_ID, b"")
            tally["used"] += 1
            sent += 1
            time.sleep(0.04)  # 200 random frames (~17 ms of wire at 1 Mbit/s) per 40 ms: ~45 % load
        time.sleep(0.5)
        # still alive and answering: restart everything and read feedback
        m.nmt(ids.NmtCommand.START)
        m.drain(0.2)
        c = m.sync(ft=False)
        tally["used"] += 2
        sent += 2
        assert set(c.position) == set(ids.DRIVE_NODES)
    assert plant.stop() == 0
    status = json.loads((out / "plant-status.json").read_text())
    counters = status["counters"]
    used = sum(v for k, v in counters.items() if k.startswith("rx_") and k not in
               ("rx_frames", "rx_malformed", "rx_not_for_us", "rx_dropped_injected"))
    # frames for ids no node of the emulator consumes stop at the bus's acceptance filters (the
    # kernel's, on udp_loopback and socketcan): never received, so neither counted
    assert counters["rx_frames"] == sent - tally["not_for_us"]
    assert "internal_errors" not in counters
    assert counters.get("rx_not_for_us", 0) == 0
    assert counters.get("rx_malformed", 0) == tally["malformed"]
    assert used == tally["used"]
    assert sent >= 10_000


def test_the_emulator_bench_master_enables_the_drives_and_holds_the_arm(spawn, can_config, tmp_path):
    """``opspace bench plant``'s master (the servo's own CiA 402 master and a gravity + PD hold)
    against the real emulator process: it configures the drives by SDO, enables them from their
    statuswords and holds the arm, so the figure is the emulator's free-motion path, the one it
    runs under the servo. (Its old master sent zero controlwords: drives disabled, brakes closed,
    another code path.) The counts only; the timing is the benchmark's printout."""
    from tools.plant_bench import hold_master
    bus_cfg = replace(can_config, fd=True)
    start_plant(spawn, bus_cfg, "--servo-rate", "250")
    r = hold_master(bus_cfg, 250.0, 1.2)
    assert r["syncs"] == 300
    assert r["drives_enabled_fraction"] >= 0.5  # enabled within a few SYNCs, and stays so
    assert r["held_within_deg"] < 1.0  # held where it started (not falling under gravity)
    assert r["complete"] == r["last_feedback_us"]["n"] > 0

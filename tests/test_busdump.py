"""``opspace bus dump | replay | load`` as real processes on the harness bus.

A live session (the real emulator driven by a scripted CiA 402 master) is captured to a candump
``.log``; replaying that file while two more dumps (``.asc`` and ``.blf``) listen must reproduce
the frames exactly, in order; ``--from-nodes`` must pass only the nodes' frames; ``bus load``
must account for every frame with the exact bit lengths of :mod:`bus.timing`.
"""

from __future__ import annotations

import random
import time
from dataclasses import replace
from pathlib import Path

import can
import pytest

from bus import ids
from bus.factory import BusConfig, open_bus
from bus.timing import BusTiming, frame_bits

from tests.harness import bus_args
from tests.scripted_master import ScriptedMaster, sdo_write

Frame = tuple[int, bytes, bool]


def frames_of(path: Path) -> list[Frame]:
    return [(m.arbitration_id, bytes(m.data), m.is_fd) for m in can.LogReader(str(path)) if not m.is_error_frame]


def start_dump(spawn, cfg: BusConfig, out: Path, *extra: str):
    p = spawn("bus", "dump", *bus_args(cfg), "--out", str(out), *extra, name=f"dump-{out.suffix[1:]}")
    p.wait_for_output("bus dump ready", timeout=60)
    return p


def capture_live_session(spawn, cfg: BusConfig, out: Path, cycles: int = 80) -> None:
    plant = spawn("plant", *bus_args(cfg))
    plant.wait_for_output("plant ready", timeout=60)
    dump = start_dump(spawn, cfg, out)
    rng = random.Random(3)
    with open_bus(cfg) as bus:
        m = ScriptedMaster(bus, fd=cfg.fd)
        for n in ids.DRIVE_NODES:
            sdo_write(m, n, 0x6060, 0, 10, 1)
        m.nmt(ids.NmtCommand.START)
        for k in range(cycles):
            m.all_rpdo(0x06 if k < 3 else 0x0F, {n: rng.randint(-200, 200) for n in ids.DRIVE_NODES})
            m.sync()
        m.all_rpdo(0x06)
        m.drain(0.3)
    plant.stop()
    assert dump.stop() == 0
    assert "bus dump stopped" in dump.output()


@pytest.fixture
def fd_bus(can_config: BusConfig) -> BusConfig:
    return replace(can_config, fd=True)


def test_dump_replay_round_trip_reproduces_the_frames(spawn, fd_bus, tmp_path):
    original = tmp_path / "session.log"
    capture_live_session(spawn, fd_bus, original)
    recorded = frames_of(original)
    # the interface column canplayer needs (an interface name: udp_loopback's group:port is not one)
    names = {line.split()[1] for line in original.read_text().splitlines() if line.strip()}
    assert names == {fd_bus.channel if fd_bus.interface == "socketcan" else "can0"}, names
    kinds = {(ids.classify(i) or ("?", 0))[0] for i, _, _ in recorded}
    assert {"NMT", "SYNC", "RPDO1", "TPDO1", "TPDO2", "SDO_RX", "SDO_TX", "HEARTBEAT"} <= kinds, kinds
    assert sum(1 for i, _, _ in recorded if i == ids.SYNC_ID) == 80

    asc, blf = tmp_path / "replayed.asc", tmp_path / "replayed.blf"
    dumps = [start_dump(spawn, fd_bus, asc, "--decode"), start_dump(spawn, fd_bus, blf)]
    load = spawn("bus", "load", *bus_args(fd_bus), "--period", "0.2", name="load")
    load.wait_for_output("bus load ready", timeout=60)
    replay = spawn("bus", "replay", str(original), *bus_args(fd_bus), "--speed", "2", name="replay")
    replay.wait_for_output("bus replay done", timeout=120)
    assert replay.wait_exit() == 0  # it ends on its own once the capture is played
    assert f"bus replay done: {len(recorded)} frames" in replay.output()
    time.sleep(0.3)  # frames still in flight to the dumps
    for d in dumps:
        assert d.stop() == 0
    assert load.stop() == 0

    assert frames_of(asc) == recorded
    assert frames_of(blf) == recorded
    decoded = dumps[0].output()
    assert "SYNC" in decoded and "DRIVE3_TPDO1" in decoded and "FTS_TPDO1" in decoded

    timing = BusTiming(float(fd_bus.bitrate), True, float(fd_bus.data_bitrate))
    expected_ms = sum(frame_bits(i, d, fd=fd).duration_s(timing.bitrate, timing.data_bitrate if fd else None)
                      for i, d, fd in recorded) * 1e3
    summary = load.output().split("bus load stopped: ")[1].split()
    assert int(summary[0]) == len(recorded)
    assert float(summary[2]) == pytest.approx(expected_ms, rel=1e-6)
    assert "load" in load.output().split("bus load ready")[1]


def test_replay_from_nodes_plays_only_the_emulators_part(spawn, fd_bus, tmp_path):
    original = tmp_path / "session.log"
    capture_live_session(spawn, fd_bus, original, cycles=20)
    nodes_only = [f for f in frames_of(original) if ids.sent_by_node(f[0])]
    assert nodes_only and len(nodes_only) < len(frames_of(original))

    out = tmp_path / "nodes.log"
    dump = start_dump(spawn, fd_bus, out)
    replay = spawn("bus", "replay", str(original), "--from-nodes", *bus_args(fd_bus), "--speed", "4", name="replay")
    replay.wait_for_output("bus replay done", timeout=120)
    time.sleep(0.3)
    assert dump.stop() == 0
    got = frames_of(out)
    assert got == nodes_only
    assert not any(ids.classify(i)[0] in {"NMT", "SYNC", "RPDO1", "SDO_RX"} for i, _, _ in got)


def test_a_log_capture_names_its_interface_as_asked(spawn, can_config, tmp_path):
    out = tmp_path / "named.log"
    dump = start_dump(spawn, can_config, out, "--channel-name", "vcan7")
    with open_bus(can_config) as bus:
        bus.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        time.sleep(0.3)
    assert dump.stop() == 0
    assert [line.split()[1:] for line in out.read_text().splitlines()] == [["vcan7", "123#0102", "R"]]
    bad = spawn("bus", "dump", *bus_args(can_config), "--out", str(tmp_path / "y.log"), "--channel-name",
                "239.74.163.2:47999", name="bad-name")
    assert bad.proc.wait(60) == 2
    assert "--channel-name: '239.74.163.2:47999' is not an interface name (1-15 characters" in bad.output()


def test_bad_capture_arguments_are_reported(spawn, can_config, tmp_path):
    bad = spawn("bus", "dump", *bus_args(can_config), "--out", str(tmp_path / "x.pcap"), name="bad-dump")
    assert bad.proc.wait(60) == 2
    assert "--out: '.pcap' is not a capture format; allowed: .log, .asc, .blf" in bad.output()
    missing = spawn("bus", "replay", str(tmp_path / "nope.log"), *bus_args(can_config), name="bad-replay")
    assert missing.proc.wait(60) == 2
    assert "does not exist" in missing.output()
    speed = spawn("bus", "replay", str(tmp_path / "nope.log"), "--speed", "0", *bus_args(can_config), name="bad-speed")
    assert speed.proc.wait(60) == 2
    assert "argument --speed: must be a finite number > 0, got '0'" in speed.output()

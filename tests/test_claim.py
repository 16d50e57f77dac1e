"""Listen before talking (``bus/claim.py``): a second emulator or master on a bus already in use
refuses to start, naming what it heard, and the run on that bus is left alone.

The role checks run on real python-can buses (the virtual interface, deterministic: a frame sent
is queued for every other bus on the channel); the process tests start real ``opspace`` processes
on the harness bus.
"""

from __future__ import annotations

import threading

import can
import pytest

from bus import codec, ids
from bus.claim import claim_as_master, claim_as_nodes
from bus.errors import InitError
from bus.factory import open_bus

from tests.harness import bus_args
from tests.test_plant_process import start_plant


@pytest.fixture
def pair(request):
    name = f"claim-{request.node.name}"
    a, b = can.Bus(interface="virtual", channel=name), can.Bus(interface="virtual", channel=name)
    yield a, b
    a.shutdown()
    b.shutdown()


def send(bus: can.BusABC, can_id: int, data: bytes = b"") -> None:
    bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))


def test_an_emulator_refuses_a_bus_where_its_node_ids_answer(pair):
    other, mine = pair
    send(other, ids.cob_id(ids.Function.HEARTBEAT, 3), codec.encode_heartbeat(ids.NmtState.OPERATIONAL))
    with pytest.raises(InitError, match=r"in use: HEARTBEAT 0x703 from node 3 heard"):
        claim_as_nodes(mine, [1, 2, 3, 4, 5, 6, 7], "test bus", window_s=0.05)


def test_an_emulator_takes_a_bus_with_a_master_and_other_nodes_only(pair):
    other, mine = pair
    send(other, ids.SYNC_ID)  # a master waiting for drives
    send(other, ids.cob_id(ids.Function.RPDO1, 1), bytes(4))
    send(other, ids.cob_id(ids.Function.HEARTBEAT, 20), codec.encode_heartbeat(ids.NmtState.OPERATIONAL))
    send(other, 0x7E0)  # not a CANopen id of the predefined set
    claim_as_nodes(mine, [1, 2, 3, 4, 5, 6, 7], "test bus", window_s=0.05)


@pytest.mark.parametrize("can_id,named", [(ids.SYNC_ID, "SYNC 0x080"), (ids.NMT_ID, "NMT 0x000"),
                                          (0x203, "RPDO1 0x203 from node 3"), (0x601, "SDO_RX 0x601 from node 1"),
                                          (0x77F, "HEARTBEAT 0x77F from node 127")])
def test_a_master_refuses_a_bus_with_another_master(pair, can_id, named):
    other, mine = pair
    send(other, can_id, bytes(2) if can_id == ids.NMT_ID else b"")
    with pytest.raises(InitError, match=f"another CANopen master: {named} heard"):
        claim_as_master(mine, "test bus", window_s=0.05)


def test_a_master_takes_a_bus_with_drives_only(pair):
    other, mine = pair
    for can_id in (0x701, 0x181, 0x287, 0x581, 0x087):  # heartbeat, TPDOs, SDO answer, EMCY
        send(other, can_id, bytes(8))
    claim_as_master(mine, "test bus", window_s=0.05)


def test_a_second_emulator_on_a_running_emulators_bus_refuses_to_start(spawn, can_config):
    first = start_plant(spawn, can_config)  # real time: its nodes' heartbeats every 100 ms
    second = spawn("plant", *bus_args(can_config), name="second-plant")
    assert second.wait_exit(60) == 1
    assert "is in use: HEARTBEAT 0x70" in second.output() and "another emulator on it?" in second.output()
    assert first.proc.poll() is None  # the first one runs on


def test_a_servo_beside_another_master_refuses_to_start(spawn, can_config, zenoh_router):
    bus = open_bus(can_config)
    stop = threading.Event()

    def other_master() -> None:  # SYNC at 100 Hz, as a master of another run would
        while not stop.wait(0.01):
            bus.send(can.Message(arbitration_id=ids.SYNC_ID, data=b"", is_extended_id=False,
                                 is_fd=can_config.fd, bitrate_switch=can_config.fd))

    sender = threading.Thread(target=other_master, daemon=True)
    sender.start()
    try:
        servo = spawn("servo", *bus_args(can_config), "--zenoh-connect", zenoh_router)
        assert servo.wait_exit(60) == 1
        assert "has another CANopen master: SYNC 0x080 heard" in servo.output()
    finally:
        stop.set()
        sender.join()
        bus.shutdown()

"""The servo's compiled cyclic master (core/src/servo_master.cpp, on its own as
``opspace_core.CyclicMaster``) against frames another member of a real bus sends with the
emulator's own encoders (``bus.codec``): what it takes, what it counts and never uses, and how it
tells this SYNC's answer from the last one's by the kernel's receive stamps."""

from __future__ import annotations

import time

import can
import numpy as np

import opspace_core as core
from bus import codec, ids
from bus.core_bus import fd_bus_config
from controller.servo.master import drive_info
from tests.test_transport import _recv_all, kernel_timestamps_on


def master_on(bus: can.BusABC, n: int, host_clock_timestamps: bool = True) -> core.CyclicMaster:
    drives = [drive_info(j + 1, 1000.0, 0.1, 100.0) for j in range(n)]
    return core.CyclicMaster(fd_bus_config(bus), drives, host_clock_timestamps)


def tpdo(bus: can.BusABC, node: int, position_inc: int, statusword: int = 0x0237) -> None:
    bus.send(can.Message(arbitration_id=ids.TPDO1_BASE + node, is_extended_id=False,
                         data=codec.encode_drive_feedback(statusword, position_inc)))


def test_the_cyclic_path_takes_good_feedback_and_counts_bad_and_foreign_frames(bus_pair):
    """A TPDO1 of the wrong length and a short EMCY are counted (``rx_malformed``) and never
    used - that drive's sample stays missing, the cycle incomplete; an extended-id frame, a remote
    frame and an id no node of ours sends are counted as ignored; the good samples are taken as
    they were sent."""
    master_bus, drive_bus = bus_pair
    master = master_on(master_bus, 3)
    master.send_sync()
    good1, good3 = codec.encode_drive_feedback(0x1237, 1000), codec.encode_drive_feedback(0x0637, -5)
    for frame in (
        can.Message(arbitration_id=ids.TPDO1_BASE + 1, data=good1, is_extended_id=False),
        can.Message(arbitration_id=ids.TPDO1_BASE + 2, data=good1[:5], is_extended_id=False),  # 5 bytes of 6
        can.Message(arbitration_id=ids.TPDO1_BASE + 2, data=good1, is_extended_id=True),  # not a CANopen id
        can.Message(arbitration_id=ids.TPDO1_BASE + 2, is_remote_frame=True, dlc=6, is_extended_id=False),
        can.Message(arbitration_id=ids.EMCY_BASE + 3, data=b"\x10\x81\x11", is_extended_id=False),  # 3 of 8
        can.Message(arbitration_id=0x7E0, data=b"\x00", is_extended_id=False),  # nobody's
        can.Message(arbitration_id=ids.TPDO1_BASE + 3, data=good3, is_extended_id=False),
    ):
        drive_bus.send(frame)
    assert not master.collect(time.monotonic() + 0.5)  # drive 2's sample never came whole
    assert master.got_position.tolist() == [True, False, True]
    assert master.position_inc[[0, 2]].tolist() == [1000, -5] and master.statusword[[0, 2]].tolist() == [0x1237, 0x0637]
    assert not master.emcy  # a malformed EMCY is no EMCY
    assert master.counters == {"rx_malformed": 2, "rx_ignored": 3}


def test_a_frame_stamped_before_the_sync_is_the_last_cycles_whenever_it_is_read(bus_pair, can_config):
    """TPDO1s queued before the SYNC are the previous cycle's (``got_late``), however late they are
    read; those after it are this cycle's. An adapter stamping on its own clock: what ``drain``
    finds before the SYNC is the last cycle's."""
    assert can_config.host_clock_timestamps
    master_bus, drive_bus = bus_pair
    kernel_timestamps_on(drive_bus, master_bus)
    master = master_on(master_bus, 3)
    tpdo(drive_bus, 1, 100)
    tpdo(drive_bus, 2, 200)  # the last SYNC's answers, come late: still unread when the next SYNC goes out
    time.sleep(0.05)
    master.send_sync()
    tpdo(drive_bus, 1, 101)
    tpdo(drive_bus, 3, 301)
    assert not master.collect(time.monotonic() + 0.5)  # drive 2 did not answer this SYNC
    assert master.got_late.tolist() == [True, True, False] and master.late_position_inc[:2].tolist() == [100, 200]
    assert master.got_position.tolist() == [True, False, True]
    assert master.position_inc[[0, 2]].tolist() == [101, 301]
    other = master_on(master_bus, 3, host_clock_timestamps=False)
    tpdo(drive_bus, 2, 202)
    time.sleep(0.05)
    other.drain()
    other.send_sync()
    assert other.got_late.tolist() == [False, True, False] and other.late_position_inc[1] == 202
    assert not other.got_position.any()


def test_one_wake_up_at_the_deadline_sorts_the_answer_by_its_stamps(bus_pair, can_config):
    """The pipelined servo's real-time collect: it sleeps to the deadline, then takes every frame
    that came - stamped before the SYNC: the last cycle's; between the SYNC and the deadline: this
    cycle's, its latency from the stamp, not from when it was read; after the deadline: the next
    drain's, late, as if it had stayed in the socket."""
    master_bus, drive_bus = bus_pair
    kernel_timestamps_on(drive_bus, master_bus)
    master = master_on(master_bus, 3)
    tpdo(drive_bus, 3, 299)  # the last SYNC's drive 3, come late
    time.sleep(0.02)
    t_sync = master.send_sync()
    tpdo(drive_bus, 1, 101)
    tpdo(drive_bus, 2, 201)
    t_sent = time.monotonic()
    deadline = t_sent + 0.1
    while time.monotonic() < deadline - 0.03:
        time.sleep(0.005)
    tpdo(drive_bus, 3, 301)  # before the deadline, so this cycle's
    time.sleep(0.06)  # past the deadline: the collect below reads it only now
    tpdo(drive_bus, 1, 102)  # after it: not this cycle's answer
    complete = master.collect_at(deadline)
    assert complete and master.got_position.tolist() == [True, True, True]
    assert master.position_inc.tolist() == [101, 201, 301]
    assert master.got_late.tolist() == [False, False, True] and master.late_position_inc[2] == 299
    # the last frame of the answer came ~0.07 s after the SYNC, ~0.06 s before it was read
    assert 0.05 < master.last_frame_s - t_sync < 0.1
    assert master.last_frame_s < time.monotonic() - 0.05
    master.reset()
    master.drain()  # the next cycle: the frame stamped after the deadline, as a late one
    assert master.got_late.tolist() == [True, False, False] and master.late_position_inc[0] == 102
    assert not master.got_position.any()


def test_the_sync_and_staged_commands_leave_at_once(bus_pair, can_config):
    """The pipelined servo's deadline path: the SYNC and the staged RPDO1s leave together, SYNC
    first (as arbitration orders them on a wire); over udp_loopback as one datagram (one kernel
    timestamp for all seven). Torques beyond the codec's range saturate, fractions round."""
    master_bus, drive_bus = bus_pair
    master = master_on(master_bus, 6)
    kernel_timestamps_on(drive_bus, master_bus)
    torque = np.array([100.0, -200.0, 0.0, 40000.0, -40000.0, 1.5])
    master.stage_commands(np.full(6, 0x000F), torque)
    master.send_sync(with_commands=True)
    got = _recv_all(drive_bus)
    assert [m.arbitration_id for m in got] == [0x080, 0x201, 0x202, 0x203, 0x204, 0x205, 0x206]
    assert len(got[0].data) == 0
    assert [codec.decode_drive_command(bytes(m.data)) for m in got[1:]] == [
        (0x000F, 100), (0x000F, -200), (0x000F, 0), (0x000F, 32767), (0x000F, -32768), (0x000F, 2)]
    if can_config.interface == "udp_loopback":
        assert len({m.timestamp for m in got}) == 1
    # without commands, the SYNC alone; the staged frames go on their own when asked
    master.send_sync()
    master.send_commands()
    assert [m.arbitration_id for m in _recv_all(drive_bus)] == [0x080, 0x201, 0x202, 0x203, 0x204, 0x205, 0x206]


def test_an_ft_sample_is_taken_only_whole(bus_pair, can_config):
    """The sensor's TPDO1 and TPDO2 (0x182, 0x282 on the bus of one drive: the sensor is node 2)
    make one sample only in that order: a TPDO1 waiting for its TPDO2 leaves the last whole sample
    in place (never Fx..Ty of one sample with Fz, Tz of the one before), and a TPDO2 whose TPDO1
    was lost completes nothing."""
    master_bus, sensor_bus = bus_pair
    master = master_on(master_bus, 1)
    first, second = ids.TPDO1_BASE + ids.ft_node(1), ids.TPDO2_BASE + ids.ft_node(1)

    def send(sample: int, which: str = "ab") -> None:
        a, b = codec.encode_wrench((sample, 2, 3, 4, 5, 6), 0, sample)
        for cid, data in ((first, a), (second, b)):
            if ("a" if cid == first else "b") in which:
                sensor_bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
        time.sleep(0.05)

    send(1)
    master.drain()
    assert master.got_wrench and master.wrench == ((1, 4, 2, 5), (3, 6, 0, 1))
    master.reset()
    send(2, "a")
    master.drain()
    assert not master.got_wrench and master.wrench == ((1, 4, 2, 5), (3, 6, 0, 1))
    send(2, "b")
    master.drain()
    assert master.got_wrench and master.wrench == ((2, 4, 2, 5), (3, 6, 0, 2))
    master.reset()
    send(3, "b")  # its TPDO1 lost
    master.drain()
    assert not master.got_wrench and master.wrench[1][3] == 2


def test_a_master_for_more_drives_than_the_core_holds_is_refused(bus_pair):
    master_bus, _ = bus_pair
    drives = [drive_info(j + 1, 1000.0, 0.1, 100.0) for j in range(9)]
    try:
        core.CyclicMaster(fd_bus_config(master_bus), drives, True)
    except ValueError as exc:
        assert "1 to 8 drives" in str(exc)
    else:
        raise AssertionError("nine drives were taken")

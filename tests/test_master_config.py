"""The servo's CiA 402 master configuring a drive or sensor it cannot use: each refusal is a
clear error of the init phase naming the device and what is wrong, never a run on a misread one.

The drive is python canopen's own SDO server (``LocalNode`` with this project's EDS, on a real
bus of the test transport; the pattern of canopen's test/test_local.py), its answers changed by
a read callback: a drive of another profile, one without cyclic synchronous torque, one that
does not take the mode, one with an unusable rating, one that aborts, one that is absent, and a
wrist sensor whose calibration is not the DBC's (and good ones, to show what is read). The
master's path through the emulator's own dictionary is exercised by every scenario run."""

from __future__ import annotations

import math
from contextlib import contextmanager
from typing import Iterator

import can
import canopen
import pytest
from canopen.network import MessageListener
from canopen.sdo.exceptions import SdoAbortedError

from bus import codec, ids
from bus.cia402 import MODE_CST
from bus.errors import InitError, TimeoutError_
from controller.servo.master import DRIVE_EDS, FTS_EDS, Cia402Master

NODE = 1


@contextmanager
def served_drive(bus: can.BusABC, answers: dict[tuple[int, int], int | Exception] | None = None,
                 follows_mode: bool = True, sensor: dict[tuple[int, int], int] | None = None
                 ) -> Iterator[canopen.LocalNode]:
    """Node 1 served from drive.eds; ``answers`` replaces what a read of (index, subindex)
    returns (an exception: the SDO transfer aborts); 0x6061 echoes the last 0x6060 written
    unless ``follows_mode`` is False. ``sensor``: the F/T sensor (the node after the one drive's,
    bus/ids.py; ftsensor.eds) is served too, with these answers."""
    answers = answers or {}
    network = canopen.Network(bus)
    network.notifier = can.Notifier(bus, [MessageListener(network)], 0.1)
    if sensor is not None:
        ft = canopen.LocalNode(ids.ft_node(1), str(FTS_EDS))
        ft.add_read_callback(lambda index, subindex, od: sensor.get((index, subindex)))
        network.add_node(ft)
    node = canopen.LocalNode(NODE, str(DRIVE_EDS))
    mode = {"written": 0}

    def on_read(index: int, subindex: int, od) -> int | None:
        a = answers.get((index, subindex))
        if isinstance(a, Exception):
            raise a
        if a is not None:
            return a
        if index == 0x6061 and follows_mode:
            return mode["written"]
        return None

    def on_write(index: int, subindex: int, od, data: bytes) -> None:
        if index == 0x6060:
            mode["written"] = od.decode_raw(data)

    node.add_read_callback(on_read)
    node.add_write_callback(on_write)
    network.add_node(node)
    try:
        yield node
    finally:
        network.notifier.stop()


def configure(bus: can.BusABC, boot_wait_s: float = 2.0, master: Cia402Master | None = None):
    master = master or Cia402Master(bus, fd=False, n_drives=1)
    return master.configure(use_drive_velocity=False, heartbeat_consumer_ms=0, sdo_timeout_s=0.3,
                            boot_wait_s=boot_wait_s)


def test_a_good_drive_is_configured_from_what_it_answers(bus_pair):
    master_bus, drive_bus = bus_pair
    od = canopen.import_od(str(DRIVE_EDS), NODE)
    with served_drive(drive_bus, {(0x6076, 0): 500, (0x6091, 1): 100, (0x6091, 2): 2}) as node:
        (info,) = configure(master_bus)
        assert int.from_bytes(node.get_data(0x6060, 0), "little", signed=True) == MODE_CST  # the mode was written
    cpr = od[0x608F][1].default / od[0x608F][2].default
    sign = -1.0 if od[0x607E].default & 0x80 else 1.0
    assert info.node == NODE
    assert math.isclose(info.inc_per_rad, sign * 50.0 * cpr / (2 * math.pi))
    assert math.isclose(info.Nm_per_permille, sign * 500e-6 * 50.0)
    assert math.isclose(info.torque_limit_Nm, od[0x6072].default * 500e-6 * 50.0)
    assert info.heartbeat_ms == od[0x1017].default == 100


@pytest.mark.parametrize("answers, follows_mode, error, message", [
    ({(0x1000, 0): 0x00020191}, True, InitError, "drive 1: device type 0x00020191 is not a CiA 402 drive"),
    ({(0x6502, 0): 0x00000100}, True, InitError, "drive 1: does not support cyclic synchronous torque (0x6502 = 0x00000100)"),
    ({}, False, InitError, "drive 1: did not enter cyclic synchronous torque mode"),
    ({(0x6076, 0): 0}, True, InitError, "drive 1: unusable configuration rated=0"),
    ({(0x6072, 0): SdoAbortedError(0x06020000)}, True, InitError, "drive 1: SDO aborted: Code 0x06020000"),
], ids=["other_profile", "no_cst", "mode_not_taken", "no_rated_torque", "sdo_abort"])
def test_a_drive_it_cannot_use_is_refused_by_name(bus_pair, answers, follows_mode, error, message):
    master_bus, drive_bus = bus_pair
    with served_drive(drive_bus, answers, follows_mode):
        with pytest.raises(error) as exc:
            configure(master_bus)
    assert str(exc.value).startswith(message), str(exc.value)


def test_an_absent_drive_is_a_timeout_naming_it(bus_pair):
    master_bus, _ = bus_pair
    with pytest.raises(TimeoutError_) as exc:
        configure(master_bus, boot_wait_s=0.5)
    assert str(exc.value).startswith("drive 1: no SDO answer within 0.5 s"), str(exc.value)


def test_a_sensor_is_found_and_its_trigger_read(bus_pair):
    master_bus, drive_bus = bus_pair
    calibration = {(0x2110, 0): codec.FT_COUNTS_PER_N, (0x2111, 0): codec.FT_COUNTS_PER_NM}
    for trigger, every_sync in ((1, True), (254, False)):
        master = Cia402Master(master_bus, fd=False, n_drives=1)
        with served_drive(drive_bus, sensor={**calibration, (0x1800, 2): trigger}):
            configure(master_bus, master=master)
        assert master.ft_present and master.ft_every_sync == every_sync
    master = Cia402Master(master_bus, fd=False, n_drives=1)
    with served_drive(drive_bus):  # no sensor on the bus: motion tasks only
        configure(master_bus, master=master)
    assert not master.ft_present


def test_a_sensor_whose_calibration_is_not_the_dbcs_is_refused(bus_pair):
    master_bus, drive_bus = bus_pair
    with served_drive(drive_bus, sensor={(0x2110, 0): codec.FT_COUNTS_PER_N * 2, (0x2111, 0): codec.FT_COUNTS_PER_NM}):
        with pytest.raises(InitError) as exc:
            configure(master_bus)
    assert str(exc.value) == (f"F/T sensor calibration {codec.FT_COUNTS_PER_N * 2} counts/N, {codec.FT_COUNTS_PER_NM} "
                              f"counts/Nm differs from the DBC ({codec.FT_COUNTS_PER_N}, {codec.FT_COUNTS_PER_NM})")

"""Every writable object of the nodes' EDS takes effect, or is refused: python canopen's SDO
client against the real `opspace plant` process, writing each object and then observing the
behaviour it changes (not only the value read back), with a scripted master for the cyclic frames."""

from __future__ import annotations

import time
from dataclasses import replace

import canopen
import pytest
from canopen.sdo import SdoAbortedError

from bus import ids
from bus.cia402 import State, state_of as decode_state
from bus.factory import BusConfig, open_bus
from plant_emulator.dictionary import DRIVE_EDS, FTS_EDS, SERIAL_BASE

from tests.harness import bus_args
from tests.scripted_master import ScriptedMaster

PERIOD_S = 0.01  # the plant's SYNC period here (--servo-rate 100)


@pytest.fixture
def rig(spawn, can_config: BusConfig):
    """The plant on a classic bus at 100 Hz, python canopen's network and a scripted master on it."""
    cfg = replace(can_config, fd=False)
    plant = spawn("plant", *bus_args(cfg), "--servo-rate", "100")
    plant.wait_for_output("plant ready", timeout=60)
    network = canopen.Network()
    network.connect(interface=cfg.interface, channel=cfg.channel)
    drive = network.add_node(1, str(DRIVE_EDS))
    sensor = network.add_node(ids.FT_NODE, str(FTS_EDS))
    with open_bus(cfg) as bus:
        yield drive, sensor, ScriptedMaster(bus, fd=False), plant
    network.disconnect()


def _abort(fn) -> int:
    with pytest.raises(SdoAbortedError) as exc:
        fn()
    return exc.value.code


def _enable(m: ScriptedMaster, node: int = 1) -> None:
    m.nmt(ids.NmtCommand.START)
    state = None
    for k in range(8):
        m.rpdo(node, 0x06 if k < 3 else 0x0F)
        state = decode_state(m.sync(ft=False).statusword[node])
    assert state == State.OPERATION_ENABLED, state


def _emcys(m: ScriptedMaster, node: int, frames) -> list[int]:
    return [int.from_bytes(bytes(f.data[:2]), "little") for f in frames if f.arbitration_id == 0x80 + node]


def test_values_beyond_the_eds_limits_are_refused_with_the_aborts_that_say_which(rig):
    drive, _, _, _ = rig
    assert _abort(lambda: setattr(drive.sdo[0x605A], "raw", 7)) == 0x06090031  # HighLimit 6: too high
    assert _abort(lambda: setattr(drive.sdo[0x605A], "raw", -1)) == 0x06090032  # LowLimit 0: too low
    drive.sdo[0x605A].raw = 2
    assert drive.sdo[0x605A].raw == 2


def test_the_serial_number_is_readable_on_every_node(rig):
    drive, sensor, _, _ = rig
    assert drive.sdo[0x1018][4].raw == SERIAL_BASE + 1
    assert sensor.sdo[0x1018][4].raw == SERIAL_BASE + ids.FT_NODE


def test_properties_of_the_emulated_hardware_are_read_only_and_say_what_they_are(rig):
    drive, sensor, _, _ = rig
    for obj in (drive.sdo[0x607E], drive.sdo[0x608F][1], drive.sdo[0x6091][1], drive.sdo[0x2000],
                drive.sdo[0x1005], drive.sdo[0x6065], sensor.sdo[0x2130], sensor.sdo[0x1016][1]):
        assert _abort(lambda o=obj: setattr(o, "raw", o.raw)) == 0x06010002, obj.od.name  # read only
    assert drive.sdo[0x1005].raw == 0x80  # the SYNC the drives consume


def test_a_pdo_cob_id_cannot_be_moved_nor_a_synchronous_pdo_given_timers(rig):
    drive, sensor, _, _ = rig
    assert _abort(lambda: setattr(drive.sdo[0x1800][1], "raw", 0x190)) == 0x06090030
    assert _abort(lambda: setattr(drive.sdo[0x1400][1], "raw", 0x210)) == 0x06090030
    assert _abort(lambda: setattr(drive.sdo[0x1800][5], "raw", 100)) == 0x06090030
    assert _abort(lambda: setattr(drive.sdo[0x1400][2], "raw", 255)) == 0x06090030
    assert _abort(lambda: setattr(sensor.sdo[0x1800][1], "raw", 0x188)) == 0x06090030
    drive.sdo[0x1800][1].raw = 0x181  # its own id: accepted


def test_rpdo_watchdog_0x2001_zero_turns_it_off(rig):
    """RPDOs stop while SYNCs go on: the default watchdog (5 periods) trips the drive with EMCY
    0x8250; after 0x2001 = 0 the drive stays enabled."""
    drive, _, m, _ = rig
    _enable(m)
    frames = []
    for _ in range(8):
        frames += m.sync(ft=False).frames
    assert 0x8250 in _emcys(m, 1, frames + m.drain(0.05)), "the default watchdog did not trip"
    drive.sdo[0x6040].raw = 0x80  # fault reset
    drive.sdo[0x2001].raw = 0
    _enable(m)
    frames = []
    state = None
    for _ in range(12):
        c = m.sync(ft=False)
        frames += c.frames
        state = decode_state(c.statusword[1])
    assert 0x8250 not in _emcys(m, 1, frames) and state == State.OPERATION_ENABLED, state


def test_sync_watchdog_0x2002_sets_how_long_the_drive_waits_for_a_sync(rig):
    """No SYNC for 0.3 s while enabled: with 0x2002 = 0 (off) the drive stays enabled; with
    0x2002 = 50 ms it trips (EMCY 0x8100, SYNC timeout)."""
    drive, _, m, _ = rig
    drive.sdo[0x2002].raw = 0
    _enable(m)
    m.rpdo(1, 0x0F)
    quiet = m.drain(0.3, max_s=0.3)
    assert 0x8100 not in _emcys(m, 1, quiet)
    assert decode_state(m.sync(ft=False).statusword[1]) == State.OPERATION_ENABLED
    drive.sdo[0x2002].raw = 50_000
    m.rpdo(1, 0x0F)
    m.sync(ft=False)
    tripped = m.drain(0.3, max_s=0.4)
    assert 0x8100 in _emcys(m, 1, tripped), [hex(f.arbitration_id) for f in tripped]


def test_the_communication_cycle_period_0x1006_makes_the_drive_watch_its_sync_period(rig):
    """A 0.2 s gap between SYNCs while enabled, the SYNC watchdog 0x2002 off: with 0x1006 = 0
    (the default, not monitored) the drive runs on; with 0x1006 = 50 ms the gap is more than 1.5
    periods, a SYNC error (EMCY 0x8100) at the SYNC that ends it. (50 ms: a stall of this host
    within the enabling's SYNCs does not reach 75 ms.)"""
    drive, _, m, _ = rig
    drive.sdo[0x2002].raw = 0

    def gap() -> list[int]:
        m.rpdo(1, 0x0F)
        m.sync(ft=False)
        time.sleep(0.2)
        m.rpdo(1, 0x0F)
        return _emcys(m, 1, m.sync(ft=False).frames + m.drain(0.05, max_s=0.1))

    _enable(m)
    assert 0x8100 not in gap()
    drive.sdo[0x6040].raw = 0x06  # not enabled while the SDO write's own pause goes by
    drive.sdo[0x1006].raw = 50_000
    assert drive.sdo[0x1006].raw == 50_000
    _enable(m)  # at the rate this master sends, well within 1.5 periods
    assert 0x8100 in gap()


def test_quick_stop_option_0x605A_decides_where_a_quick_stop_ends(rig):
    """Joint 1 (the vertical axis: no gravity on it) quick-stopped at rest: option 2 ends in
    SWITCH ON DISABLED, the default 6 stays in QUICK STOP ACTIVE."""
    drive, _, m, _ = rig
    for option, end in ((6, State.QUICK_STOP_ACTIVE), (2, State.SWITCH_ON_DISABLED)):
        drive.sdo[0x605A].raw = option
        _enable(m)
        state = None
        for _ in range(6):
            m.rpdo(1, 0x02)  # quick stop
            state = decode_state(m.sync(ft=False).statusword[1])
        assert state == end, (option, state)
        drive.sdo[0x6040].raw = 0x00  # disable voltage: back to the start for the next option
        m.sync(ft=False)


def test_software_position_limits_0x607D_take_effect(rig):
    """Limits written around a window the joint is not in: the drive refuses to run there (it
    trips as it enables), and limits around where it is let it run again."""
    drive, _, m, _ = rig
    m.nmt(ids.NmtCommand.START)
    pos = m.sync(ft=False).position[1]
    drive.sdo[0x607D][1].raw = pos + 10_000
    drive.sdo[0x607D][2].raw = pos + 20_000
    frames = []
    for k in range(8):
        m.rpdo(1, 0x06 if k < 3 else 0x0F)
        frames += m.sync(ft=False).frames
    assert decode_state(m.sync(ft=False).statusword[1]) == State.FAULT
    drive.sdo[0x607D][1].raw = pos - 10_000
    drive.sdo[0x607D][2].raw = pos + 10_000
    drive.sdo[0x6040].raw = 0x80  # fault reset
    _enable(m)


def test_the_sensors_transmission_type_0x1800_2_switches_between_every_sync_and_on_request(rig):
    _, sensor, m, _ = rig
    m.nmt(ids.NmtCommand.START)
    assert sensor.sdo[0x1800][2].raw == 1
    assert {0x187, 0x287} <= {f.arbitration_id for f in m.sync(ft=True).frames}
    sensor.sdo[0x1800][2].raw = 254
    assert sensor.sdo[0x1800][2].raw == 254
    frames = m.sync(ft=False).frames + m.drain(0.05, max_s=0.1)
    assert not {0x187, 0x287} & {f.arbitration_id for f in frames}  # no sample at SYNC now
    m.send(0x207, bytes([0x02]))  # the sample request command
    got = m.recv_until(lambda fs: {0x187, 0x287} <= {f.arbitration_id for f in fs}, timeout=2.0)
    assert got
    assert _abort(lambda: setattr(sensor.sdo[0x1800][2], "raw", 3)) == 0x06090030
    sensor.sdo[0x1800][2].raw = 1
    assert {0x187, 0x287} <= {f.arbitration_id for f in m.sync(ft=True).frames}


def test_the_sensors_heartbeat_time_0x1017_takes_effect(rig):
    _, sensor, m, _ = rig
    sensor.sdo[0x1017].raw = 20
    assert sensor.sdo[0x1017].raw == 20
    m.drain(0.05, max_s=0.1)
    t = time.monotonic()
    beats = [f for f in m.drain(0.5, max_s=0.5) if f.arbitration_id == 0x700 + ids.FT_NODE]
    assert len(beats) >= 0.5 * (time.monotonic() - t) / 0.02, len(beats)

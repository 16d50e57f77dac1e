"""The emulated nodes' object dictionaries, served over SDO by python ``canopen``.

Each drive (and the F/T sensor) is a ``canopen.LocalNode`` built from the shipped EDS
(``bus/eds/drive.eds``, ``bus/eds/ftsensor.eds``), so SDO expedited, segmented and block transfers,
abort codes and access rights are canopen's own, tested implementation. Reads of live objects
(statusword, position, ...) come from the drive through read callbacks; writes that configure it
(mode, rated torque, heartbeat times, TPDO2 enable, controlword by SDO) are applied to it through
write callbacks, and refused with the proper SDO abort when out of range. The drive is the
compiled emulator's (:class:`CoreDrive`, a view of ``opspace_core.Plant``) or, in tests, the
Python oracle's: both have the attributes read and written here.

The canopen node never touches python-can: it is given :class:`WireAdapter` as its "network",
which hands each SDO answer to the emulator's wire-timing queue. Heartbeats are produced by the
emulator's own clock (virtual time in lockstep), so canopen's periodic heartbeat task is a no-op.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from pathlib import Path

import canopen
from canopen.sdo import SdoAbortedError

from bus.codec import DBC_PATH
from bus.ids import MASTER_NODE

EDS_DIR = DBC_PATH.parent / "eds"
DRIVE_EDS = EDS_DIR / "drive.eds"
FTS_EDS = EDS_DIR / "ftsensor.eds"

ABORT_VALUE_RANGE = 0x06090030
ABORT_VALUE_TOO_HIGH = 0x06090031
ABORT_VALUE_TOO_LOW = 0x06090032
ABORT_READ_ONLY = 0x06010002
ABORT_CANNOT_MAP = 0x06040041


class _NoTask:
    def stop(self) -> None:
        pass

    def update(self, data: bytes) -> None:
        pass


class WireAdapter:
    """The two methods of ``canopen.Network`` a LocalNode uses, backed by the emulator's wire."""

    def __init__(self, send: Callable[[int, bytes], None]) -> None:
        self._send = send

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self._send(can_id, bytes(data))

    def send_periodic(self, can_id: int, data: bytes, period: float, remote: bool = False) -> _NoTask:
        return _NoTask()

    def subscribe(self, can_id: int, callback) -> None:  # the node dispatches SDO requests itself
        pass

    def unsubscribe(self, can_id: int, callback=None) -> None:
        pass


ABORT_GENERAL = 0x08000000


def serve_sdo(node: canopen.LocalNode, adapter: WireAdapter, can_id: int, data: bytes, t: float) -> bool:
    """Hand one SDO request to canopen's server; False if it failed on a malformed request.

    canopen's ``SdoServer`` assumes well-formed sessions: a segment request with no transfer in
    progress makes it raise (and its own abort path fail with it). A real drive answers such a
    frame with an abort, so that is what we do, and reset the server's transfer state."""
    try:
        node.sdo.on_request(can_id, data, t)
        return True
    except Exception:
        server = node.sdo
        server._buffer = None
        server._index = server._subindex = None
        adapter.send_message(server.tx_cobid, struct.pack("<BHBI", 0x80, data[1] | data[2] << 8, data[3], ABORT_GENERAL))
        return False


def _local_node(node_id: int, eds: Path, adapter: WireAdapter) -> canopen.LocalNode:
    node = canopen.LocalNode(node_id, canopen.import_od(str(eds), node_id))
    node.associate_network(adapter)
    # the identity's serial number, which the EDS leaves to the device: SERIAL_BASE + node id
    node.data_store.setdefault(0x1018, {})[4] = node.object_dictionary[0x1018][4].encode_raw(SERIAL_BASE + node_id)
    return node


SERIAL_BASE = 0x4F500000  # "OP" and the node id


def check_limits(od, data: bytes) -> int:
    """The value of a write, within the EDS's LowLimit / HighLimit (else the SDO abort CiA 301
    names: 0x06090031 too high, 0x06090032 too low)."""
    value = od.decode_raw(data)
    if od.max is not None and value > od.max:
        raise SdoAbortedError(ABORT_VALUE_TOO_HIGH)
    if od.min is not None and value < od.min:
        raise SdoAbortedError(ABORT_VALUE_TOO_LOW)
    return value


def check_cob_id(value: int, default: int) -> None:
    """A PDO's COB-ID may be switched on or off (bit 31), never moved: the nodes' ids are the DBC's."""
    if (value & 0x7FF) != (default & 0x7FF) or value & 0x20000000:
        raise SdoAbortedError(ABORT_VALUE_RANGE)


class CoreDrive:
    """Drive ``j`` of a compiled emulator as :class:`DriveDictionary` reads and writes it (called
    with the emulator's loop locked: plant_emulator/process.py)."""

    _READ = ("statusword", "position_inc", "velocity_inc_s", "torque_actual_permille", "mode_display", "mode",
             "error_code", "error_register", "target_permille", "controlword", "heartbeat_producer_ms")
    _WRITE = ("target_permille", "rated_torque_mNm", "max_torque_permille", "heartbeat_consumer_ms",
              "heartbeat_producer_ms", "tpdo2_enabled", "rpdo_watchdog_periods", "sync_timeout_s", "quick_stop_option",
              "limit_lo", "limit_hi", "cycle_period_s")

    def __init__(self, plant, j: int, params) -> None:
        object.__setattr__(self, "_plant", plant)
        object.__setattr__(self, "_j", j)
        object.__setattr__(self, "p", params)  # DriveParams and the current-loop time constant

    def __getattr__(self, name: str):
        if name in self._READ:
            v = self._plant.drive_get(self._j, name)
            return v if name == "velocity_inc_s" or name == "torque_actual_permille" else int(v)
        if name == "brake_engaged":
            return bool(self._plant.drive_get(self._j, name))
        raise AttributeError(name)

    def __setattr__(self, name: str, value) -> None:
        if name not in self._WRITE:
            raise AttributeError(f"drive: {name} cannot be written")
        self._plant.drive_set(self._j, name, float(value))

    def set_mode(self, mode: int) -> bool:
        return self._plant.drive_set(self._j, "mode", float(mode))

    def write_controlword(self, cw: int, t_s: float = 0.0) -> None:
        self._plant.drive_set(self._j, "controlword", float(cw))


class DriveDictionary:
    """Object dictionary of one drive, wired to its :class:`Drive`."""

    def __init__(self, drive, adapter: WireAdapter, limits_inc: tuple[int, int]) -> None:
        self.drive = drive
        self.adapter = adapter
        p = drive.p
        self.node = _local_node(p.node, DRIVE_EDS, adapter)
        store = self.node.data_store
        od = self.node.object_dictionary

        def put(index: int, sub: int, value) -> None:
            obj = od[index] if sub == 0 and not hasattr(od[index], "subindices") else od[index][sub]
            store.setdefault(index, {})[sub] = obj.encode_raw(value)

        # the drive's own parameters, as if stored in its EEPROM
        put(0x6076, 0, p.rated_torque_mNm)
        put(0x6072, 0, p.max_torque_permille)
        put(0x608F, 1, p.encoder_cpr)
        put(0x608F, 2, 1)
        ratio = abs(p.gear_ratio)
        put(0x6091, 1, round(ratio * 10000))
        put(0x6091, 2, 10000)
        put(0x607E, 0, 0x80 if p.gear_ratio < 0 else 0x00)
        put(0x607D, 1, limits_inc[0])
        put(0x607D, 2, limits_inc[1])
        put(0x2000, 0, round(p.current_loop_tau_s * 1e6))
        put(0x2001, 0, p.rpdo_watchdog_periods)
        put(0x2002, 0, round(p.sync_timeout_s * 1e6))
        put(0x605A, 0, p.quick_stop_option)
        put(0x1017, 0, drive.heartbeat_producer_ms)
        self.node.add_read_callback(self._read)
        self.node.add_write_callback(self._write)

    def _read(self, index: int, subindex: int, od) -> int | None:
        d = self.drive
        live = {
            0x6041: d.statusword, 0x6064: d.position_inc, 0x606C: int(round(d.velocity_inc_s)),
            0x6077: int(round(d.torque_actual_permille)), 0x6061: d.mode_display, 0x6060: d.mode,
            0x603F: d.error_code, 0x1001: d.error_register, 0x6071: d.target_permille,
            0x2003: int(d.brake_engaged), 0x6040: d.controlword,
        }
        return live.get(index)

    def _write(self, index: int, subindex: int, od, data: bytes) -> None:
        """Every writable object of drive.eds takes effect here, or is refused with its abort."""
        d = self.drive
        value = check_limits(od, data)
        node = self.node.id
        if index == 0x6060:
            if not d.set_mode(int(value)):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
        elif index == 0x6040:
            d.write_controlword(int(value))
        elif index == 0x6071:
            d.target_permille = int(value)
        elif index == 0x6076:
            if value <= 0:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            d.rated_torque_mNm = int(value)
        elif index == 0x6072:
            d.max_torque_permille = int(value)
        elif index == 0x1016 and subindex == 1:
            consumer = (int(value) >> 16) & 0xFF
            if value & 0xFFFF and consumer not in (MASTER_NODE,):
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # the drive consumes the master's heartbeat only
            d.heartbeat_consumer_ms = int(value) & 0xFFFF
        elif index == 0x1017:
            d.heartbeat_producer_ms = int(value)
        elif index in (0x1400, 0x1800, 0x1801) and subindex == 1:
            check_cob_id(int(value), {0x1400: 0x200, 0x1800: 0x180, 0x1801: 0x280}[index] + node)
            if index == 0x1801:
                d.tpdo2_enabled = not (int(value) & 0x80000000)
            elif int(value) & 0x80000000:
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # the cyclic PDOs cannot be switched off
        elif index == 0x1400 and subindex == 2 and not 0 <= int(value) <= 240:
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # synchronous only: applied at the next SYNC
        elif index in (0x1800, 0x1801) and subindex == 2 and int(value) != 1:
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # TPDOs are synchronous (every SYNC) only
        elif index in (0x1800, 0x1801) and subindex in (3, 5) and int(value) != 0:
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # no inhibit time or event timer on a synchronous PDO
        elif index == 0x2001:
            d.rpdo_watchdog_periods = int(value)
        elif index == 0x2002:
            d.sync_timeout_s = int(value) * 1e-6
        elif index == 0x1006:
            d.cycle_period_s = int(value) * 1e-6  # the SYNC period to monitor (0: none)
        elif index == 0x605A:
            d.quick_stop_option = int(value)
        elif index == 0x607D:
            if subindex == 1:
                d.limit_lo = int(value)
            else:
                d.limit_hi = int(value)

    def on_request(self, can_id: int, data: bytes, t: float) -> bool:
        return serve_sdo(self.node, self.adapter, can_id, data, t)


class SensorDictionary:
    """Object dictionary of the F/T sensor. ``plant``: the emulator's state the sensor's
    configuration objects set (its transmission type, its heartbeat producer time)."""

    def __init__(self, node_id: int, adapter: WireAdapter, live: Callable[[], tuple[tuple[int, ...], int, int]],
                 command: Callable[[int], bool], plant, cutoff_hz: float = 0.0) -> None:
        self.node = _local_node(node_id, FTS_EDS, adapter)
        self.adapter = adapter
        self._live = live
        self._command = command
        self._plant = plant
        self.node.data_store.setdefault(0x2130, {})[0] = self.node.object_dictionary[0x2130].encode_raw(
            round(cutoff_hz))
        self.node.add_read_callback(self._read)
        self.node.add_write_callback(self._write)

    def _read(self, index: int, subindex: int, od) -> int | None:
        if index in (0x1800, 0x1801) and subindex == 2:
            # TPDO transmission type: 1 = a sample at every SYNC, 254 = on the 0x02 request
            return 1 if self._plant.ft_every_sync else 254
        if index == 0x1017:
            return self._plant.ft_heartbeat_ms
        counts, status, sample = self._live()
        if index == 0x2100 and 1 <= subindex <= 6:
            return counts[subindex - 1]
        return {0x2101: status, 0x2102: sample}.get(index)

    def _write(self, index: int, subindex: int, od, data: bytes) -> None:
        """Every writable object of ftsensor.eds takes effect here, or is refused with its abort."""
        value = check_limits(od, data)
        node = self.node.id
        if index == 0x2120:
            if not self._command(struct.unpack("<B", data[:1])[0]):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
        elif index == 0x1017:
            self._plant.ft_heartbeat_ms = int(value)
        elif index in (0x1400, 0x1800, 0x1801) and subindex == 1:
            check_cob_id(int(value), {0x1400: 0x200, 0x1800: 0x180, 0x1801: 0x280}[index] + node)
            if int(value) & 0x80000000:
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # the sensor's PDOs cannot be switched off
        elif index == 0x1400 and subindex == 2 and int(value) != 255:
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # a command is carried out as it comes
        elif index in (0x1800, 0x1801) and subindex == 2:
            if int(value) not in (1, 254):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self._plant.ft_every_sync = int(value) == 1  # both frames of a sample go together
        elif index in (0x1800, 0x1801) and subindex in (3, 5) and int(value) != 0:
            raise SdoAbortedError(ABORT_VALUE_RANGE)

    def on_request(self, can_id: int, data: bytes, t: float) -> bool:
        return serve_sdo(self.node, self.adapter, can_id, data, t)


__all__ = ["CoreDrive", "DriveDictionary", "SensorDictionary", "WireAdapter"]

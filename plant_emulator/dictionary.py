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

EDS_DIR = DBC_PATH.parent / "eds"
DRIVE_EDS = EDS_DIR / "drive.eds"
FTS_EDS = EDS_DIR / "ftsensor.eds"

ABORT_VALUE_RANGE = 0x06090030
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
    return node


class CoreDrive:
    """Drive ``j`` of a compiled emulator as :class:`DriveDictionary` reads and writes it (called
    with the emulator's loop locked: plant_emulator/process.py)."""

    _READ = ("statusword", "position_inc", "velocity_inc_s", "torque_actual_permille", "mode_display", "mode",
             "error_code", "error_register", "target_permille", "controlword", "heartbeat_producer_ms")
    _WRITE = ("target_permille", "rated_torque_mNm", "max_torque_permille", "heartbeat_consumer_ms",
              "heartbeat_producer_ms", "tpdo2_enabled")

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
        d = self.drive
        value = od.decode_raw(data)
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
            d.heartbeat_consumer_ms = int(value) & 0xFFFF
        elif index == 0x1017:
            d.heartbeat_producer_ms = int(value)
        elif index == 0x1801 and subindex == 1:
            d.tpdo2_enabled = not (int(value) & 0x80000000)
        elif index in (0x1800, 0x1801) and subindex == 2 and int(value) != 1:
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # TPDOs are synchronous (every SYNC) only
        elif index in (0x1800, 0x1400) and subindex == 1 and int(value) & 0x80000000:
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # the cyclic PDOs cannot be switched off

    def on_request(self, can_id: int, data: bytes, t: float) -> bool:
        return serve_sdo(self.node, self.adapter, can_id, data, t)


class SensorDictionary:
    """Object dictionary of the F/T sensor."""

    def __init__(self, node_id: int, adapter: WireAdapter, live: Callable[[], tuple[tuple[int, ...], int, int]],
                 command: Callable[[int], bool], every_sync: bool = True) -> None:
        self.node = _local_node(node_id, FTS_EDS, adapter)
        self.adapter = adapter
        self._live = live
        self._command = command
        # TPDO1 transmission type (0x1800:02): 1 = a sample at every SYNC, 254 = on the 0x02 request
        self._transmission_type = 1 if every_sync else 254
        self.node.add_read_callback(self._read)
        self.node.add_write_callback(self._write)

    def _read(self, index: int, subindex: int, od) -> int | None:
        if index in (0x1800, 0x1801) and subindex == 2:
            return self._transmission_type
        counts, status, sample = self._live()
        if index == 0x2100 and 1 <= subindex <= 6:
            return counts[subindex - 1]
        return {0x2101: status, 0x2102: sample}.get(index)

    def _write(self, index: int, subindex: int, od, data: bytes) -> None:
        if index == 0x2120 and not self._command(struct.unpack("<B", data[:1])[0]):
            raise SdoAbortedError(ABORT_VALUE_RANGE)

    def on_request(self, can_id: int, data: bytes, t: float) -> bool:
        return serve_sdo(self.node, self.adapter, can_id, data, t)


__all__ = ["CoreDrive", "DriveDictionary", "SensorDictionary", "WireAdapter"]

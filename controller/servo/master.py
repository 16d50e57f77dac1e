"""The servo's CiA 402 master, its configuration: the only Python of the controller that touches
python-can (the cyclic side - SYNC, RPDOs, TPDOs, EMCY, heartbeats - is the compiled core's
``Master``, core/src/servo_master.cpp; ``opspace_core.CyclicMaster`` runs it on its own).

Configuration (before the cyclic loop) uses python ``canopen`` over the same bus handle: NMT
pre-operational, then per drive an SDO read of what the control law needs to convert units -
device type 0x1000 (must be a CiA 402 drive), supported modes 0x6502 (must include cyclic
synchronous torque), motor rated torque 0x6076, max torque 0x6072, encoder resolution 0x608F,
gear ratio 0x6091, polarity 0x607E - and of its heartbeat producer time 0x1017, then SDO
writes of the mode (0x6060 = 10), the heartbeat consumer (0x1016) and, if asked, TPDO2
(0x1801). The F/T sensor's calibration (0x2110/0x2111) is read and checked against the DBC.
Then NMT start.
"""

from __future__ import annotations

import math
import time

import can
import canopen
from canopen.network import MessageListener

import opspace_core as core
from bus import codec, ids
from bus.cia402 import DEVICE_PROFILE, MODE_CST, SUPPORTED_MODES_CST_BIT
from bus.codec import DBC_PATH
from bus.errors import InitError, TimeoutError_

DRIVE_EDS = DBC_PATH.parent / "eds" / "drive.eds"
FTS_EDS = DBC_PATH.parent / "eds" / "ftsensor.eds"


def drive_info(node: int, inc_per_rad: float, nm_per_permille: float, torque_limit_Nm: float,
               heartbeat_ms: int = 0) -> core.DriveInfo:
    """What the master knows of one drive, in the control law's link-side signed units:
    position actual value increments per link radian, link torque per per mille of target torque,
    the link-side peak torque (max torque 0x6072) and its producer heartbeat time 0x1017 (0: none)."""
    d = core.DriveInfo()
    d.node, d.inc_per_rad, d.Nm_per_permille = node, float(inc_per_rad), float(nm_per_permille)
    d.torque_limit_Nm, d.heartbeat_ms = float(torque_limit_Nm), int(heartbeat_ms)
    return d


def drive_info_of(nid: int, rated_mNm: int, max_permille: int, cpr: float, ratio: float, polarity: int,
                  heartbeat_ms: int) -> core.DriveInfo:
    """What a drive's objects say in the control law's units: rated torque 0x6076, max torque
    0x6072, encoder increments per motor revolution 0x608F, gear ratio 0x6091, polarity 0x607E and
    its heartbeat producer time 0x1017."""
    sign = -1.0 if polarity & 0x80 else 1.0
    g = sign * ratio
    if rated_mNm <= 0 or cpr <= 0 or ratio <= 0:
        raise InitError(f"drive {nid}: unusable configuration rated={rated_mNm} cpr={cpr} ratio={ratio}")
    return drive_info(nid, g * cpr / (2 * math.pi), rated_mNm * 1e-6 * g,
                      abs(max_permille * rated_mNm * 1e-6 * ratio), int(heartbeat_ms))


class Cia402Master:
    """The drives' and the sensor's configuration by SDO, NMT, and the few acyclic frames a
    master sends (the sensor's bias command)."""

    def __init__(self, bus: can.BusABC, fd: bool, n_drives: int = 6) -> None:
        self.bus = bus
        self.fd = fd
        self.nodes = ids.drive_nodes(n_drives)
        self.n = n_drives
        self.drives: list[core.DriveInfo] = []
        self.ft_present = False
        self.ft_every_sync = False  # a sensor is present and sends a sample at every SYNC (TPDO1 transmission type 1)
        self.use_drive_velocity = False

    # --- configuration -----------------------------------------------------------------------

    def configure(self, use_drive_velocity: bool, heartbeat_consumer_ms: int, sdo_timeout_s: float = 1.0,
                  boot_wait_s: float = 10.0) -> list[core.DriveInfo]:
        """Read and write each drive's configuration by SDO, then NMT-start the network."""
        network = canopen.Network(self.bus)
        network.notifier = can.Notifier(self.bus, [MessageListener(network)], 0.5)
        try:
            self.nmt(ids.NmtCommand.ENTER_PRE_OPERATIONAL)
            drives = []
            for nid in self.nodes:
                node = canopen.RemoteNode(nid, str(DRIVE_EDS))
                node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
                network.add_node(node)
                drives.append(self._configure_drive(node, use_drive_velocity, heartbeat_consumer_ms, boot_wait_s))
            self.drives = drives
            self.use_drive_velocity = use_drive_velocity
            self.ft_present = self._configure_sensor(network, sdo_timeout_s)
        finally:
            network.notifier.stop()
            network.notifier = None
        self.nmt(ids.NmtCommand.START)
        return self.drives

    def _configure_drive(self, node, use_drive_velocity: bool, heartbeat_consumer_ms: int, boot_wait_s: float) -> core.DriveInfo:
        nid = node.id
        deadline = time.monotonic() + boot_wait_s
        while True:
            try:
                device_type = node.sdo[0x1000].raw
                break
            except canopen.SdoCommunicationError as exc:
                if time.monotonic() > deadline:
                    raise TimeoutError_(f"drive {nid}: no SDO answer within {boot_wait_s} s ({exc})") from exc
        try:
            if device_type & 0xFFFF != DEVICE_PROFILE:
                raise InitError(f"drive {nid}: device type 0x{device_type:08X} is not a CiA 402 drive")
            modes = node.sdo[0x6502].raw
            if not modes & SUPPORTED_MODES_CST_BIT:
                raise InitError(f"drive {nid}: does not support cyclic synchronous torque (0x6502 = 0x{modes:08X})")
            rated_mNm = node.sdo[0x6076].raw
            max_permille = node.sdo[0x6072].raw
            cpr = node.sdo[0x608F][1].raw / max(1, node.sdo[0x608F][2].raw)
            ratio = node.sdo[0x6091][1].raw / max(1, node.sdo[0x6091][2].raw)
            polarity = node.sdo[0x607E].raw
            heartbeat_ms = node.sdo[0x1017].raw
            node.sdo[0x6060].raw = MODE_CST
            if node.sdo[0x6061].raw != MODE_CST:
                raise InitError(f"drive {nid}: did not enter cyclic synchronous torque mode")
            node.sdo[0x1016][1].raw = ((ids.MASTER_NODE << 16) | heartbeat_consumer_ms) if heartbeat_consumer_ms else 0
            cob = node.sdo[0x1801][1].raw
            node.sdo[0x1801][1].raw = (cob & ~0x80000000) if use_drive_velocity else (cob | 0x80000000)
        except canopen.SdoAbortedError as exc:
            raise InitError(f"drive {nid}: SDO aborted: {exc}") from exc
        except canopen.SdoCommunicationError as exc:
            raise TimeoutError_(f"drive {nid}: SDO failed: {exc}") from exc
        return drive_info_of(nid, rated_mNm, max_permille, cpr, ratio, polarity, heartbeat_ms)

    def _configure_sensor(self, network, sdo_timeout_s: float) -> bool:
        node = canopen.RemoteNode(ids.ft_node(self.n), str(FTS_EDS))
        node.sdo.RESPONSE_TIMEOUT = min(sdo_timeout_s, 0.5)
        network.add_node(node)
        try:
            per_n, per_nm = node.sdo[0x2110].raw, node.sdo[0x2111].raw
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError):
            return False
        try:  # TPDO1 transmission type 1: a sample at every SYNC
            self.ft_every_sync = node.sdo[0x1800][2].raw == 1
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError):
            self.ft_every_sync = False
        if (per_n, per_nm) != (codec.FT_COUNTS_PER_N, codec.FT_COUNTS_PER_NM):
            raise InitError(f"F/T sensor calibration {per_n} counts/N, {per_nm} counts/Nm differs from the DBC "
                            f"({codec.FT_COUNTS_PER_N}, {codec.FT_COUNTS_PER_NM})")
        return True

    # --- acyclic frames ---------------------------------------------------------------------

    def send(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_fd=self.fd,
                                  bitrate_switch=self.fd))

    def nmt(self, command: int, node: int = 0) -> None:
        self.send(ids.NMT_ID, codec.encode_nmt(command, node))

    def ft_command(self, command: int) -> None:
        self.send(ids.RPDO1_BASE + ids.ft_node(self.n), codec.encode_ft_command(command))

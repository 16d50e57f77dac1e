"""The servo's CiA 402 master: the only module of the controller that touches python-can.

Configuration (before the cyclic loop) uses python ``canopen`` over the same bus handle: NMT
pre-operational, then per drive an SDO read of what the control law needs to convert units -
device type 0x1000 (must be a CiA 402 drive), supported modes 0x6502 (must include cyclic
synchronous torque), motor rated torque 0x6076, max torque 0x6072, encoder resolution 0x608F,
gear ratio 0x6091, polarity 0x607E - and of its heartbeat producer time 0x1017, then SDO
writes of the mode (0x6060 = 10), the heartbeat consumer (0x1016) and, if asked, TPDO2
(0x1801). The F/T sensor's calibration (0x2110/0x2111) is read and checked against the DBC.
Then NMT start.

The cyclic path (SYNC, TPDO in, RPDO out, heartbeat out, EMCY and the nodes' heartbeats in)
uses the precompiled codecs of :mod:`bus.codec` only. Bad frames are counted
(``rx_malformed``), never raised.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import can
import canopen
import numpy as np
from canopen.network import MessageListener

from bus import codec, ids
from bus.cia402 import DEVICE_PROFILE, MODE_CST, SUPPORTED_MODES_CST_BIT
from bus.codec import DBC_PATH
from bus.errors import DecodeError, InitError, TimeoutError_

DRIVE_EDS = DBC_PATH.parent / "eds" / "drive.eds"
FTS_EDS = DBC_PATH.parent / "eds" / "ftsensor.eds"


@dataclass(frozen=True)
class DriveInfo:
    """What the master learned about one drive by SDO (link-side, signed units)."""

    node: int
    inc_per_rad: float  # position actual value increments per link radian
    Nm_per_permille: float  # link torque per per-mille of target torque
    torque_limit_Nm: float  # link-side peak torque (max torque 0x6072)
    heartbeat_ms: int = 0  # its producer heartbeat time 0x1017 (0: it sends none)


def drive_info_of(nid: int, rated_mNm: int, max_permille: int, cpr: float, ratio: float, polarity: int,
                  heartbeat_ms: int) -> DriveInfo:
    """What a drive's objects say in the control law's units: rated torque 0x6076, max torque
    0x6072, encoder increments per motor revolution 0x608F, gear ratio 0x6091, polarity 0x607E and
    its heartbeat producer time 0x1017."""
    sign = -1.0 if polarity & 0x80 else 1.0
    g = sign * ratio
    if rated_mNm <= 0 or cpr <= 0 or ratio <= 0:
        raise InitError(f"drive {nid}: unusable configuration rated={rated_mNm} cpr={cpr} ratio={ratio}")
    return DriveInfo(nid, g * cpr / (2 * math.pi), rated_mNm * 1e-6 * g,
                     abs(max_permille * rated_mNm * 1e-6 * ratio), int(heartbeat_ms))


@dataclass
class Feedback:
    """What arrived after one SYNC (buffers reused every cycle)."""

    n: int
    position_inc: np.ndarray = field(init=False)
    velocity_inc_s: np.ndarray = field(init=False)
    statusword: np.ndarray = field(init=False)
    got_position: np.ndarray = field(init=False)
    got_velocity: np.ndarray = field(init=False)
    # the F/T sensor's last whole sample (its 0x187 frame, then the 0x287 that completes it; it
    # persists until a newer one), and whether one completed since the cycle began
    wrench: tuple[tuple[int, ...], tuple[int, ...]] | None = None
    wrench_a_pending: tuple[int, ...] | None = None
    got_wrench: bool = False
    # whether one completed from frames of this cycle's SYNC (not the last one's, read late): only
    # such a sample closes lockstep's answer (a late one closed it before any frame of this SYNC
    # was read, and which cycle then took the drives' frames depended on the host's speed)
    sample_after_sync: bool = False
    # lockstep: the sensor's sample came before some drive's frame, which is then not coming (the
    # emulator releases a SYNC's answer at once, in wire order, the sample last)
    answer_closed: bool = False
    emcy: list[tuple[int, int, int, bytes]] = field(default_factory=list)
    heartbeats: list[tuple[int, int]] = field(default_factory=list)  # (node, NMT state) heard this cycle
    last_frame_s: float = math.nan
    # TPDO1s that answered the previous SYNC but arrived after its deadline
    late_position_inc: np.ndarray = field(init=False)
    late_statusword: np.ndarray = field(init=False)
    got_late: np.ndarray = field(init=False)
    late_frames: int = 0  # of them this cycle (a cheap "none yet" for the loop)

    def __post_init__(self) -> None:
        self.position_inc = np.zeros(self.n)
        self.velocity_inc_s = np.zeros(self.n)
        self.statusword = np.zeros(self.n, dtype=np.int64)
        self.got_position = np.zeros(self.n, dtype=bool)
        self.got_velocity = np.zeros(self.n, dtype=bool)
        self.late_position_inc = np.zeros(self.n)
        self.late_statusword = np.zeros(self.n, dtype=np.int64)
        self.got_late = np.zeros(self.n, dtype=bool)

    def reset(self) -> None:
        """A new cycle: drive feedback is per cycle; a wrench sample persists until a newer one."""
        self.got_position[:] = False
        self.got_velocity[:] = False
        self.got_late[:] = False
        self.late_frames = 0
        self.got_wrench = False
        self.sample_after_sync = False
        self.answer_closed = False
        self.emcy.clear()
        self.heartbeats.clear()
        self.last_frame_s = math.nan


class Cia402Master:
    """``host_clock_timestamps``: the bus stamps received frames on this host's wall clock (see
    :attr:`bus.factory.BusConfig.host_clock_timestamps`). Then a frame stamped before this
    cycle's SYNC went out is the previous cycle's, whenever it is read: :meth:`collect` sorts
    frames by that time. :meth:`drain` reads the queue before the SYNC, and everything it finds
    there is the previous cycle's (on any bus)."""

    def __init__(self, bus: can.BusABC, fd: bool, n_drives: int = 6, host_clock_timestamps: bool = False) -> None:
        self.bus = bus
        self.fd = fd
        self.host_clock_timestamps = host_clock_timestamps
        self.t_sync_wall = math.inf  # wall-clock time just before the last SYNC was sent
        self._send_burst = getattr(bus, "send_burst", None)
        self.nodes = ids.DRIVE_NODES[:n_drives]
        self.n = n_drives
        self.drives: list[DriveInfo] = []
        self.ft_present = False
        self.ft_every_sync = False  # a sensor is present and sends a sample at every SYNC (TPDO1 transmission type 1)
        self.use_drive_velocity = False
        self.counters: dict[str, int] = {}
        self.heartbeat_seen: dict[int, int] = {}
        self.cycle = 0
        self._hb = codec.encode_heartbeat(ids.NmtState.OPERATIONAL)
        self._sync = can.Message(arbitration_id=ids.SYNC_ID, data=b"", is_extended_id=False, is_fd=fd, bitrate_switch=fd)
        self._rpdo = [can.Message(arbitration_id=ids.RPDO1_BASE + nid, data=bytes(4), is_extended_id=False, is_fd=fd,
                                  bitrate_switch=fd) for nid in self.nodes]
        self._sync_and_rpdo = [self._sync, *self._rpdo]

    def _count(self, key: str) -> None:
        self.counters[key] = self.counters.get(key, 0) + 1

    # --- configuration -----------------------------------------------------------------------

    def configure(self, use_drive_velocity: bool, heartbeat_consumer_ms: int, sdo_timeout_s: float = 1.0,
                  boot_wait_s: float = 10.0) -> list[DriveInfo]:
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

    def _configure_drive(self, node, use_drive_velocity: bool, heartbeat_consumer_ms: int, boot_wait_s: float) -> DriveInfo:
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
        node = canopen.RemoteNode(ids.FT_NODE, str(FTS_EDS))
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

    # --- cyclic --------------------------------------------------------------------------------

    def send(self, can_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_fd=self.fd,
                                  bitrate_switch=self.fd))

    def nmt(self, command: int, node: int = 0) -> None:
        self.send(ids.NMT_ID, codec.encode_nmt(command, node))

    def send_sync(self, with_commands: bool = False) -> float:
        """Send the SYNC; returns the monotonic time just after. ``with_commands``: the RPDO1s
        staged by :meth:`stage_commands` go with it, queued at the same instant (the pipelined
        servo has its commands ready at the deadline) - where the bus offers ``send_burst`` one
        datagram for all seven, one ``sendto`` and one wake-up of every member instead of two
        (on this VM each is ~35 us with two other members). The SYNC is first, as on a wire,
        where its COB-ID wins arbitration."""
        self.t_sync_wall = time.time()
        if with_commands:
            self._send_all(self._sync_and_rpdo)
        else:
            self.bus.send(self._sync)
        self.cycle += 1
        return time.monotonic()

    def send_heartbeat(self) -> None:
        self.send(ids.cob_id(ids.Function.HEARTBEAT, ids.MASTER_NODE), self._hb)

    def ft_command(self, command: int) -> None:
        self.send(ids.RPDO1_BASE + ids.FT_NODE, codec.encode_ft_command(command))

    def stage_commands(self, controlwords: np.ndarray, torque_permille: np.ndarray) -> None:
        """Encode one RPDO1 per drive for the next :meth:`send_commands` (or
        ``send_sync(with_commands=True)``). The law has already limited the torques to the drives'
        limits, far inside the +-32767 per mille the codec saturates at."""
        for msg, cw, torque in zip(self._rpdo, controlwords.tolist(), torque_permille.tolist()):
            msg.data = bytearray(codec.encode_drive_command(int(cw), torque)[0])

    def send_commands(self) -> None:
        """The staged RPDO1s, queued at once."""
        self._send_all(self._rpdo)

    def _send_all(self, frames: list[can.Message]) -> None:
        """Frames queued at one instant: one burst where the bus offers ``send_burst`` (e.g.
        udp_loopback), frame by frame elsewhere."""
        if self._send_burst is not None:
            self._send_burst(frames)
        else:
            for msg in frames:
                self.bus.send(msg)

    def collect(self, fb: Feedback, deadline_s: float | None, stall_s: float = 10.0,
                ft_grace_s: float | None = None, sample_closes_answer: bool = False,
                expect: np.ndarray | None = None) -> bool:
        """Receive until every drive's feedback of this cycle arrived, or ``deadline_s`` (monotonic;
        None = lockstep: wait, up to ``stall_s``). Returns True when complete.

        The F/T sensor's two frames come last in arbitration order; the cycle does not wait for
        them: a sample is used once both frames are in (this cycle or, arriving late, the next),
        which keeps ~90 us of wire time off the control path. With ``ft_grace_s`` (lockstep) and a
        sensor that samples at every SYNC, once the drives' frames are in it waits up to that much
        longer for the sensor's sample, so that which cycle records it does not depend on the host.
        With host-clock timestamps, frames stamped before the SYNC are sorted as late.

        ``sample_closes_answer`` (lockstep, a sensor sampling at every SYNC): the emulator sends a
        SYNC's whole answer at once in wire order - the drives' TPDO1s, then the sensor's frames,
        lowest ids first - so once the sample is in, a drive frame still missing is not coming
        (dropped): it returns incomplete at once, with ``fb.answer_closed``, instead of waiting
        ``stall_s`` (which in a run with a lost frame made every cycle wait that long).
        ``expect`` (lockstep): the drives waited for; the others' frames are taken if they come
        with the rest, and the result says whether all drives answered."""
        need_vel = self.use_drive_velocity
        stall_end = time.monotonic() + stall_s
        while True:
            have = fb.got_position & fb.got_velocity if need_vel else fb.got_position
            if have.all():
                break
            if expect is not None and have[expect].all():
                fb.answer_closed = True  # what was expected is in; a silent drive stays silent
                return False
            if sample_closes_answer and self.ft_every_sync and fb.sample_after_sync:
                fb.answer_closed = True
                return False
            now = time.monotonic()
            timeout = (deadline_s if deadline_s is not None else stall_end) - now
            if timeout <= 0:
                return False
            msg = self.bus.recv(timeout)
            if msg is not None:
                self._on_frame(msg, fb, self.host_clock_timestamps and msg.timestamp < self.t_sync_wall)
        if ft_grace_s is not None and self.ft_every_sync:
            ft_end = time.monotonic() + ft_grace_s
            while not fb.sample_after_sync and (timeout := ft_end - time.monotonic()) > 0:
                msg = self.bus.recv(timeout)
                if msg is not None:
                    self._on_frame(msg, fb, self.host_clock_timestamps and msg.timestamp < self.t_sync_wall)
        return True

    def drain(self, fb: Feedback) -> None:
        """Take whatever is already queued (late feedback, EMCY, heartbeats) without waiting.
        Called before this cycle's SYNC: the drives' frames among it are the previous cycle's."""
        while (msg := self.bus.recv(0.0)) is not None:
            self._on_frame(msg, fb, True)

    def _on_frame(self, msg: can.Message, fb: Feedback, late: bool = False) -> None:
        cid = msg.arbitration_id
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            self._count("rx_ignored")
            return
        base, node = cid & ids.FUNCTION_MASK, cid & ids.NODE_MASK
        data = bytes(msg.data)
        try:
            if base == ids.TPDO1_BASE and 1 <= node <= self.n:
                sw, pos = codec.decode_drive_feedback(data, cid)
                if late:
                    fb.late_statusword[node - 1] = sw
                    fb.late_position_inc[node - 1] = pos
                    fb.got_late[node - 1] = True
                    fb.late_frames += 1
                    return
                fb.statusword[node - 1] = sw
                fb.position_inc[node - 1] = pos
                fb.got_position[node - 1] = True
                fb.last_frame_s = time.monotonic()
            elif base == ids.TPDO2_BASE and 1 <= node <= self.n:
                if late:
                    return  # a late velocity is of no use: the observer's own estimate has moved on
                vel, _ = codec.decode_drive_feedback2(data, cid)
                fb.velocity_inc_s[node - 1] = vel
                fb.got_velocity[node - 1] = True
                fb.last_frame_s = time.monotonic()
            elif cid == ids.TPDO1_BASE + ids.FT_NODE:
                fb.wrench_a_pending = codec.decode_wrench_a(data, cid)
            elif cid == ids.TPDO2_BASE + ids.FT_NODE:
                b = codec.decode_wrench_b(data, cid)
                if fb.wrench_a_pending is not None:  # a 0x287 without its 0x187 (lost) completes nothing
                    fb.wrench, fb.wrench_a_pending, fb.got_wrench = (fb.wrench_a_pending, b), None, True
                    fb.sample_after_sync = fb.sample_after_sync or not late
            elif base == ids.EMCY_BASE and node:
                fb.emcy.append((node, *codec.decode_emergency(data, cid)))
                self._count("emcy")
            elif base == ids.HEARTBEAT_BASE and node != ids.MASTER_NODE:
                fb.heartbeats.append((node, codec.decode_heartbeat(data, cid)))
                self.heartbeat_seen[node] = self.cycle  # the SYNC count when it was last heard
            else:
                self._count("rx_ignored")
        except DecodeError:
            self._count("rx_malformed")

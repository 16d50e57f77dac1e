"""``udp_loopback``: a python-can bus over IPv4 multicast pinned to 127.0.0.1.

For kernels without SocketCAN (no ``vcan``), every process on the host that opens the same
channel (a multicast group and port, e.g. ``239.74.163.2:43113``) sees every frame, as on a
bus. Nothing leaves the host:

* membership is joined on the loopback interface only (``imr_interface = 127.0.0.1``), so no
  IGMP report goes out of any other interface;
* frames are sent with ``IP_MULTICAST_IF = 127.0.0.1`` and ``IP_MULTICAST_TTL = 0`` (never
  forwarded off the host), with ``IP_MULTICAST_LOOP`` on so local members receive them;
* no route or interface configuration is changed.

Wire format: one datagram per frame in the SocketCAN layout, little endian: ``struct can_frame``
(16 bytes) for classic frames and ``struct canfd_frame`` (72 bytes) for CAN FD, the size telling
which, exactly as a raw CAN socket does. ``can_id`` carries the EFF/RTR/ERR flags.

Bursts: :meth:`UdpLoopbackBus.send_burst` puts up to ``MAX_BURST`` frames of one kind that a
node queues at the same instant (a master's RPDOs of one cycle, as loaded into an adapter's TX
FIFO) in one datagram: an 8-byte header (``can_id`` field 0xFFFFFFFF, which no frame can carry:
an FD remote error frame; then the count and the kind) followed by the frames in the layout above.
One datagram instead of six is one ``sendto`` and one wake-up of every member instead of six;
receivers hand the frames out one by one, in order, with the same timestamp.

Own echo: multicast loopback hands every datagram to every member socket, the sender's
included. Each bus sends from its own socket bound to ``127.0.0.1:<ephemeral>``, so a datagram
whose source is that address is our own; it is dropped unless ``receive_own_messages=True``
(then delivered with ``is_rx=False``, as socketcan does). On Linux the drop happens in the
kernel, by a four-instruction socket filter on the UDP source port (:func:`own_echo_filter`):
an echo then neither wakes the receiver nor costs it a ``recvmsg`` - a servo sending eight
frames a cycle would otherwise read eight of its own back every cycle. Where the filter cannot
be attached (``kernel_own_filter`` False), the same test runs in Python.

Acceptance filters: python-can's ``can_filters`` (``set_filters``) are compiled into the same
socket filter (:func:`acceptance_filter`), as socketcan applies them with ``CAN_RAW_FILTER``,
so a frame for ids a node does not accept neither wakes it nor costs it a ``recvmsg``. The
frames of a burst (which the kernel's program cannot walk) are filtered here, with the same
rule from a table of the 2048 standard ids (:class:`Acceptance`), so python-can's own check
does not run again on every frame.

Receiving costs Python time per frame, at both ends of every cycle (~8 frames a cycle each
way): ``recv`` does without python-can's generic loop, hands out the rest of a burst already read
at once, and the frames are built positionally (:mod:`bus.canmsg`).

``Message.timestamp`` is the kernel's receive time (``SO_TIMESTAMPNS``, wall clock), as on a
raw CAN socket: when the datagram was queued, not when it was read, so a reader can tell which
frames arrived before an instant of its own (the servo tells a previous cycle's late feedback
from this cycle's that way).
Linux turns the stamping on shortly after the first socket on the host asks for it (deferred
work), so datagrams in the first moments after a bus opens may still be stamped when read.

Limits (measure before you rely on it): no flow control and no arbitration, so a burst larger
than the receive buffer drops frames; the kernel's drop count is read with ``SO_RXQ_OVFL`` and
exposed as :attr:`UdpLoopbackBus.rx_dropped`. The bus's bit timing is not modelled here (the
emulator models it); bitrate arguments are accepted and ignored, like on vcan.
"""

from __future__ import annotations

import ctypes
import errno
import ipaddress
import logging
import select
import socket
import struct
import time
from collections import deque
from typing import Any

import can
from can import BusABC, CanProtocol, Message

from bus.canmsg import received

_CAN_LOG = logging.getLogger("can.bus")  # python-can's receive log (BusABC.recv), kept by our fast path

DEFAULT_GROUP = "239.74.163.2"
DEFAULT_PORT = 43113
LOOPBACK = "127.0.0.1"

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CANFD_BRS = 0x01
CANFD_ESI = 0x02
CANFD_FDF = 0x04

_CAN_FRAME = struct.Struct("<IBBBB8s")     # can_id, len, __pad, __res0, len8_dlc, data[8]
_CANFD_FRAME = struct.Struct("<IBBBB64s")  # can_id, len, flags, __res0, __res1, data[64]
_BURST = struct.Struct("<IHBB")            # 0xFFFFFFFF, count, kind (0 classic, 1 FD), 0
BURST_MAGIC = 0xFFFFFFFF
MAX_BURST = 16
_BURST_PREFIX = BURST_MAGIC.to_bytes(4, "little")
_MAX_DATAGRAM = _BURST.size + MAX_BURST * _CANFD_FRAME.size
_SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
_IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)
_RCVBUF_BYTES = 4 * 1024 * 1024
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # == SCM_TIMESTAMPNS
_TIMESPEC = struct.Struct("@ll")
_CMSG_SPACE = socket.CMSG_SPACE(4) + socket.CMSG_SPACE(_TIMESPEC.size)
_SO_ATTACH_FILTER = getattr(socket, "SO_ATTACH_FILTER", 26)
_SO_DETACH_FILTER = getattr(socket, "SO_DETACH_FILTER", 27)


def parse_channel(channel: str | None, port: int | None = None) -> tuple[str, int]:
    """``"GROUP[:PORT]"`` -> (group, port); raises ``ValueError`` naming what is wrong."""
    text = (channel or DEFAULT_GROUP).strip()
    group, _, port_text = text.partition(":")
    try:
        addr = ipaddress.IPv4Address(group)
    except ValueError:
        raise ValueError(
            f"udp_loopback channel {text!r}: expected an IPv4 multicast group such as "
            f"'{DEFAULT_GROUP}' or '{DEFAULT_GROUP}:{DEFAULT_PORT}'"
        ) from None
    if not addr.is_multicast:
        raise ValueError(f"udp_loopback channel {text!r}: {group} is not a multicast address (224.0.0.0/4)")
    if port_text:
        try:
            port = int(port_text)
        except ValueError:
            raise ValueError(f"udp_loopback channel {text!r}: port {port_text!r} is not an integer") from None
    port = DEFAULT_PORT if port is None else int(port)
    if not 1 <= port <= 65535:
        raise ValueError(f"udp_loopback channel {text!r}: port {port} is out of range 1..65535")
    return group, port


def own_echo_filter(source_port: int) -> list[tuple[int, int, int, int]]:
    """Classic BPF (``struct sock_filter``: code, jt, jf, k) dropping datagrams whose UDP source
    port is ``source_port``. A UDP socket's filter sees the packet from its UDP header on, so
    ``ldh [0]`` is the source port (in host order, as BPF loads it)."""
    return [
        (0x28, 0, 0, 0),                   # ldh [0]
        (0x15, 0, 1, source_port),         # jeq #source_port ? next : accept
        (0x06, 0, 0, 0),                   # ret #0: drop
        (0x06, 0, 0, 0xFFFFFFFF),          # accept: ret #all
    ]


MAX_KERNEL_FILTERS = 64  # more python-can filters than this are applied in Python only


def bswap32(v: int) -> int:
    """A 32-bit word byte-swapped: classic BPF loads words big-endian, the can_id field is little-endian."""
    return int.from_bytes((v & 0xFFFFFFFF).to_bytes(4, "little"), "big")


def acceptance_filter(filters: can.typechecking.CanFilters | None,
                      own_port: int | None) -> list[tuple[int, int, int, int]] | None:
    """Classic BPF for python-can ``can_filters`` (and the own-echo drop when ``own_port`` is
    given), or ``None`` when the kernel cannot apply them (too many).

    A single-frame datagram is kept when its ``can_id`` field matches a filter as python-can
    matches (``id & mask == can_id & mask``, and the EFF flag when ``extended`` is given); a
    burst is always kept and python-can filters its frames (a program without loops cannot
    walk it). BPF loads words big-endian and the field is little-endian, so the constants are
    byte-swapped. Datagrams too short to hold a ``can_id`` are dropped by the kernel then."""
    filters = list(filters or ())
    if len(filters) > MAX_KERNEL_FILTERS:
        return None
    prog: list[tuple[int, int, int, int]] = []
    if own_port is not None:
        prog += [(0x28, 0, 0, 0), (0x15, 0, 1, own_port), (0x06, 0, 0, 0)]  # ldh [0]; own source port: drop
    if not filters:
        return prog + [(0x06, 0, 0, 0xFFFFFFFF)] if prog else None
    tests = []
    for f in filters:
        mask = int(f["can_mask"]) & CAN_EFF_MASK
        want = int(f["can_id"]) & mask
        if "extended" in f:
            mask |= CAN_EFF_FLAG
            want |= CAN_EFF_FLAG if f["extended"] else 0
        tests.append((bswap32(mask), bswap32(want)))
    n = len(tests)
    prog += [(0x20, 0, 0, 8), (0x15, 3 * n + 1, 0, BURST_MAGIC)]  # ld [8] (the can_id field); a burst: accept
    for i, (mask, want) in enumerate(tests):
        to_accept = 3 * (n - i - 1) + 1  # past the remaining tests and the drop
        prog += [(0x20, 0, 0, 8), (0x54, 0, 0, mask), (0x15, to_accept, 0, want)]  # ld; and #mask; jeq #want
    return prog + [(0x06, 0, 0, 0), (0x06, 0, 0, 0xFFFFFFFF)]


class Acceptance:
    """python-can's filter rule (``BusABC._matches_filters``: some filter with ``(can_id ^ id) &
    can_mask == 0`` and, if it says, the same ``extended``) for one set of ``can_filters``, as a
    table for standard ids; extended frames are checked filter by filter."""

    def __init__(self, filters: can.typechecking.CanFilters | None) -> None:
        self.filters = [dict(f) for f in filters] if filters else None
        self._standard = bytes(self._check(cid, False) for cid in range(0x800)) if self.filters else b""

    def _check(self, arbitration_id: int, extended: bool) -> bool:
        for f in self.filters or ():
            if "extended" in f and f["extended"] != extended:
                continue
            if (int(f["can_id"]) ^ arbitration_id) & int(f["can_mask"]) == 0:
                return True
        return False

    def accepts(self, msg: Message) -> bool:
        if self.filters is None:
            return True
        if not msg.is_extended_id and msg.arbitration_id < 0x800:
            return bool(self._standard[msg.arbitration_id])
        return self._check(msg.arbitration_id, msg.is_extended_id)


def attach_filter(sock: socket.socket, program: list[tuple[int, int, int, int]]) -> bool:
    """``SO_ATTACH_FILTER`` (the kernel copies the program, so the buffer may go afterwards)."""
    code = ctypes.create_string_buffer(b"".join(struct.pack("HBBI", *ins) for ins in program))
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_FILTER, struct.pack("HL", len(program), ctypes.addressof(code)))
    except OSError:
        return False
    return True


def pack_frame(msg: Message) -> bytes:
    """SocketCAN ``can_frame``/``canfd_frame`` bytes for ``msg``."""
    can_id = msg.arbitration_id & (CAN_EFF_MASK if msg.is_extended_id else 0x7FF)
    if msg.is_extended_id:
        can_id |= CAN_EFF_FLAG
    if msg.is_remote_frame:
        can_id |= CAN_RTR_FLAG
    if msg.is_error_frame:
        can_id |= CAN_ERR_FLAG
    data = bytes(msg.data)
    if msg.is_fd:
        flags = CANFD_FDF | (CANFD_BRS if msg.bitrate_switch else 0) | (CANFD_ESI if msg.error_state_indicator else 0)
        return _CANFD_FRAME.pack(can_id, len(data), flags, 0, 0, data)
    length = msg.dlc if msg.is_remote_frame else len(data)
    return _CAN_FRAME.pack(can_id, length, 0, 0, 0, data)


def pack_burst(msgs: list[Message]) -> bytes:
    """One datagram for up to ``MAX_BURST`` frames that are all classic or all FD."""
    if not 1 <= len(msgs) <= MAX_BURST:
        raise ValueError(f"a burst holds 1 to {MAX_BURST} frames, not {len(msgs)}")
    fd = msgs[0].is_fd
    if any(m.is_fd != fd for m in msgs):
        raise ValueError("a burst holds frames of one kind (all classic or all CAN FD)")
    return _BURST.pack(BURST_MAGIC, len(msgs), int(fd), 0) + b"".join(pack_frame(m) for m in msgs)


def unpack_datagram(datagram: bytes, timestamp: float, channel: str | None) -> list[Message] | None:
    """The frames of a single-frame or burst datagram; ``None`` if it is neither."""
    if datagram[:4] == _BURST_PREFIX:  # no frame has this can_id (see the module's docstring)
        if len(datagram) < _BURST.size:
            return None
        _, count, kind, _ = _BURST.unpack_from(datagram)
        layout, limit = (_CANFD_FRAME, 64) if kind == 1 else (_CAN_FRAME, 8)
        if kind > 1 or not 1 <= count <= MAX_BURST or len(datagram) != _BURST.size + count * layout.size:
            return None
        out = []
        for can_id, length, flags, _, _, data in layout.iter_unpack(memoryview(datagram)[_BURST.size:]):
            if length > limit:
                return None
            out.append(_message(can_id, length, flags if kind == 1 else 0, data, timestamp, channel, kind == 1))
        return out
    msg = unpack_frame(datagram, timestamp, channel)
    return None if msg is None else [msg]


def unpack_frame(datagram: bytes, timestamp: float, channel: str | None) -> Message | None:
    """Inverse of :func:`pack_frame`; ``None`` for a datagram that is not a CAN frame."""
    size = len(datagram)
    if size == _CAN_FRAME.size:
        can_id, length, _, _, _, data = _CAN_FRAME.unpack(datagram)
        if length > 8:
            return None
        return _message(can_id, length, 0, data, timestamp, channel, False)
    if size == _CANFD_FRAME.size:
        can_id, length, flags, _, _, data = _CANFD_FRAME.unpack(datagram)
        if length > 64:
            return None
        return _message(can_id, length, flags, data, timestamp, channel, True)
    return None


def _message(can_id: int, length: int, flags: int, data: bytes, timestamp: float, channel: str | None,
             is_fd: bool) -> Message:
    extended = bool(can_id & CAN_EFF_FLAG)
    return received(timestamp, can_id & (CAN_EFF_MASK if extended else 0x7FF), extended, bool(can_id & CAN_RTR_FLAG),
                    bool(can_id & CAN_ERR_FLAG), channel, length, data[:length], is_fd, bool(flags & CANFD_BRS),
                    bool(flags & CANFD_ESI))


class UdpLoopbackBus(BusABC):
    """A CAN bus whose members are the sockets on this host joined to one loopback group.

    :param channel: ``"GROUP[:PORT]"``, an IPv4 multicast group (default ``239.74.163.2``).
    :param port: UDP port when the channel does not give one (default 43113).
    :param receive_own_messages: deliver this bus's own frames back to it (``is_rx=False``).
    :param fd: allow CAN FD frames (a classic bus drops received FD frames and refuses to send them).
    """

    def __init__(
        self,
        channel: str | None = None,
        port: int | None = None,
        receive_own_messages: bool = False,
        fd: bool = False,
        **kwargs: Any,
    ) -> None:
        try:
            self._group, self._port = parse_channel(channel, port)
        except ValueError as exc:
            raise can.CanInitializationError(str(exc)) from exc
        self.channel_info = f"udp_loopback {self._group}:{self._port} (pinned to {LOOPBACK})"
        self._receive_own = bool(receive_own_messages)
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self._dest = (self._group, self._port)
        self._channel = f"{self._group}:{self._port}"
        self.rx_dropped = 0
        self.rx_invalid = 0
        self._pending: deque[Message] = deque()  # the rest of a received burst
        self._rx = self._tx = None
        try:
            self._rx = self._open_rx()
            self._tx = self._open_tx()
        except OSError as exc:
            self._close_sockets()
            raise can.CanInitializationError(f"udp_loopback {self._channel}: cannot open sockets: {exc}") from exc
        self._own = self._tx.getsockname()
        # True when the kernel drops our own echoes before they reach the receive queue
        self.kernel_own_filter = not self._receive_own and attach_filter(self._rx, own_echo_filter(self._own[1]))
        self.kernel_id_filter = False  # True while python-can's can_filters are applied in the kernel too
        self._acceptance = Acceptance(None)
        # the kernel's program has checked every single frame still queued: not until the queue
        # has been found empty once since it was attached (what queued before was not checked)
        self._kernel_checked = False
        super().__init__(channel=self._channel, **kwargs)

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """python-can's ``can_filters`` in the kernel as well: a node that sets acceptance
        filters, as a CAN controller does, is not woken by the others' traffic. Whatever the
        kernel did not check (a burst's frames, or every frame when the program could not be
        attached) is checked here, once (:meth:`_recv_internal` then tells python-can the frame
        is filtered). The own-echo drop stays."""
        self._acceptance = Acceptance(filters)
        self._kernel_checked = False
        own = None if self._receive_own or not self.kernel_own_filter else self._own[1]
        program = acceptance_filter(filters, own)
        if program is None:  # too many filters, or none and our own echoes wanted
            if self.kernel_id_filter:
                self._rx.setsockopt(socket.SOL_SOCKET, _SO_DETACH_FILTER, 0)
                if own is not None:
                    attach_filter(self._rx, own_echo_filter(own))
            self.kernel_id_filter = False
            return
        self.kernel_id_filter = attach_filter(self._rx, program) and bool(filters)

    # --- sockets -------------------------------------------------------------------------------

    def _open_rx(self) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUFFORCE, _RCVBUF_BYTES)
        except (OSError, AttributeError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF_BYTES)
        sock.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)  # receive time from the kernel, as socketcan
        # Only datagrams for this group, never other groups joined elsewhere on the host.
        sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
        sock.bind(self._dest)
        mreq = socket.inet_aton(self._group) + socket.inet_aton(LOOPBACK)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        sock.setblocking(False)
        return sock

    def _open_tx(self) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(LOOPBACK))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        sock.bind((LOOPBACK, 0))
        # connected to the group: the kernel keeps the route, so a send (the compiled loops' own,
        # without an address) skips the lookup each sendto with one makes
        sock.connect(self._dest)
        return sock

    def _close_sockets(self) -> None:
        for sock in (self._rx, self._tx):
            if sock is not None:
                sock.close()

    # --- BusABC --------------------------------------------------------------------------------

    def send(self, msg: Message, timeout: float | None = None) -> None:
        if msg.is_fd and self._can_protocol is not CanProtocol.CAN_FD:
            raise can.CanOperationError("cannot send a CAN FD frame on a classic udp_loopback bus (open it with fd=True)")
        try:
            self._tx.sendto(pack_frame(msg), self._dest)
        except (OSError, struct.error) as exc:
            raise can.CanOperationError(f"udp_loopback {self._channel}: send failed: {exc}") from exc

    def send_burst(self, msgs: list[Message]) -> None:
        """Send frames queued at the same instant as one datagram (see the module's docstring);
        more than ``MAX_BURST``, or of mixed kinds, go in several."""
        if any(m.is_fd for m in msgs) and self._can_protocol is not CanProtocol.CAN_FD:
            raise can.CanOperationError("cannot send a CAN FD frame on a classic udp_loopback bus (open it with fd=True)")
        i = 0
        try:
            while i < len(msgs):
                j = i + 1
                while j < len(msgs) and j - i < MAX_BURST and msgs[j].is_fd == msgs[i].is_fd:
                    j += 1
                self._tx.sendto(pack_burst(msgs[i:j]) if j - i > 1 else pack_frame(msgs[i]), self._dest)
                i = j
        except (OSError, struct.error) as exc:
            raise can.CanOperationError(f"udp_loopback {self._channel}: send failed: {exc}") from exc

    def recv(self, timeout: float | None = None) -> Message | None:
        """As :meth:`can.BusABC.recv`; the rest of a burst already read is handed out at once
        (read, filtered and stamped with the datagram: no syscall, no clock, no second filter
        pass), which at 6-8 frames a cycle is the bulk of the frames a node reads. python-can's
        generic loop is not needed around :meth:`_recv_internal`, which keeps to ``timeout``
        itself and returns only frames that passed the filters."""
        msg = self._pending.popleft() if self._pending else self._recv_internal(timeout)[0]
        if msg is not None and _CAN_LOG.isEnabledFor(self.RECV_LOGGING_LEVEL):
            _CAN_LOG.log(self.RECV_LOGGING_LEVEL, "Received: %s", msg)
        return msg

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        """One frame that passed the acceptance filters (the kernel's program checks a single
        frame; a burst's frames are checked here), so python-can is told it is filtered."""
        if self._pending:
            return self._pending.popleft(), True
        deadline = None if timeout is None else time.monotonic() + timeout
        rx = self._rx
        while True:
            try:
                datagram, ancdata, _, source = rx.recvmsg(_MAX_DATAGRAM + 1, _CMSG_SPACE)
            except BlockingIOError:
                self._kernel_checked = self.kernel_id_filter
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None, False
                try:
                    ready, _, _ = select.select([rx], [], [], remaining)
                except OSError as exc:
                    if exc.errno == errno.EINTR:
                        continue
                    raise can.CanOperationError(f"udp_loopback {self._channel}: select failed: {exc}") from exc
                if not ready:
                    return None, False
                continue
            except OSError as exc:
                raise can.CanOperationError(f"udp_loopback {self._channel}: receive failed: {exc}") from exc
            stamp = None
            for level, kind, value in ancdata:
                if level != socket.SOL_SOCKET:
                    continue
                if kind == _SO_RXQ_OVFL and len(value) >= 4:
                    self.rx_dropped = struct.unpack("=I", value[:4])[0]
                elif kind == _SO_TIMESTAMPNS and len(value) >= _TIMESPEC.size:
                    sec, nsec = _TIMESPEC.unpack_from(value)
                    stamp = sec + nsec * 1e-9
            own = source == self._own
            if own and not self._receive_own:
                continue
            msgs = unpack_datagram(datagram, time.time() if stamp is None else stamp, self._channel)
            if msgs is None:
                self.rx_invalid += 1
                continue
            if msgs[0].is_fd and self._can_protocol is not CanProtocol.CAN_FD:
                continue
            if self._acceptance.filters is not None and (len(msgs) > 1 or not self._kernel_checked):
                # what the kernel's program did not check
                accepts = self._acceptance.accepts
                msgs = [m for m in msgs if accepts(m)]
                if not msgs:
                    continue
            for msg in msgs:
                msg.is_rx = not own
            self._pending.extend(msgs[1:])
            return msgs[0], True

    def fileno(self) -> int:
        """The receive socket. Frames left over from a burst wait in the bus, not the socket: a
        reader that selects on this must call :meth:`recv` with timeout 0 until it returns None."""
        return self._rx.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        self._close_sockets()

    @staticmethod
    def _detect_available_configs() -> list[dict[str, Any]]:
        return [{"interface": "udp_loopback", "channel": f"{DEFAULT_GROUP}:{DEFAULT_PORT}"}]

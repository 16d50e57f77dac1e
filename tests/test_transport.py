"""udp_loopback as a python-can bus, and the bus factory's configuration errors."""

from __future__ import annotations

import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import can
import pytest

from bus.errors import ConfigError
from bus.factory import BusConfig, bus_overrides, open_bus
from bus.transport.udp_loopback import UdpLoopbackBus, pack_frame, parse_channel, unpack_frame

from tests.harness import free_udp_port


def _recv_all(bus: can.BusABC, timeout: float = 0.5) -> list[can.Message]:
    out = []
    while (m := bus.recv(timeout)) is not None:
        out.append(m)
        timeout = 0.05
    return out


def test_frames_cross_between_members(bus_pair):
    a, b = bus_pair
    sent = [can.Message(arbitration_id=0x181 + i, data=bytes([i] * 6), is_extended_id=False) for i in range(5)]
    for m in sent:
        a.send(m)
    got = _recv_all(b)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(m.arbitration_id, bytes(m.data)) for m in sent]
    assert all(m.is_rx for m in got)
    assert a.recv(0.1) is None  # a's own frames are not echoed back to a


def test_sockets_are_pinned_to_loopback():
    """Membership on lo only (no IGMP on any other interface) and sends leave via 127.0.0.1."""
    group = "239.74.201.7"
    bus = UdpLoopbackBus(channel=f"{group}:{free_udp_port()}")
    try:
        memberships = _igmp_memberships()
        assert group in memberships.get("lo", set())
        assert all(group not in groups for dev, groups in memberships.items() if dev != "lo")
        mif = bus._tx.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4)
        assert socket.inet_ntoa(mif) == "127.0.0.1"
        assert bus._tx.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 0
        assert bus._tx.getsockname()[0] == "127.0.0.1"
    finally:
        bus.shutdown()


def _igmp_memberships() -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    dev = None
    for line in Path("/proc/net/igmp").read_text().splitlines()[1:]:
        if not line.startswith("\t\t") and ":" in line:
            dev = line.split()[1]
            out.setdefault(dev, set())
        elif line.strip() and dev:
            hexaddr = line.split()[0]
            out[dev].add(socket.inet_ntoa(struct.pack("<I", int(hexaddr, 16))))
    return out


def _raw_ids(bus: UdpLoopbackBus) -> list[int]:
    """The first can_id field of every datagram waiting in the socket (below python-can)."""
    out = []
    while True:
        try:
            datagram = bus._rx.recv(2048)
        except BlockingIOError:
            return out
        out.append(struct.unpack_from("<I", datagram)[0])


def test_can_filters_are_applied_in_the_kernel(can_config):
    """python-can's can_filters on udp_loopback: frames of other ids never reach the socket's
    queue (read below python-can), matching ones and bursts do, python-can still filters the
    frames of a burst, extended filters test the EFF flag, and set_filters(None) opens it again
    with the own-echo drop kept."""
    if can_config.interface != "udp_loopback":
        pytest.skip("udp_loopback specific")
    filters = [{"can_id": 0x181, "can_mask": 0x7FF}, {"can_id": 0x700, "can_mask": 0x780},
               {"can_id": 0x1ABCDE, "can_mask": 0x1FFFFFFF, "extended": True}]
    rx = UdpLoopbackBus(channel=can_config.channel, can_filters=filters)
    tx = UdpLoopbackBus(channel=can_config.channel)
    try:
        assert rx.kernel_id_filter and rx.kernel_own_filter
        ids = [0x181, 0x182, 0x701, 0x77F, 0x780, 0x080, 0x7E0]
        for cid in ids:
            tx.send(can.Message(arbitration_id=cid, data=b"\x01", is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x1ABCDE, data=b"", is_extended_id=True))
        tx.send(can.Message(arbitration_id=0x1ABCDE, data=b"", is_extended_id=False))  # 0x1ABCDE & 0x7FF as standard
        rx.send(can.Message(arbitration_id=0x181, data=b"own", is_extended_id=False))  # our own echo: still dropped
        time.sleep(0.1)
        assert _raw_ids(rx) == [0x181, 0x701, 0x77F, 0x1ABCDE | 0x80000000]
        tx.send_burst([can.Message(arbitration_id=cid, data=b"", is_extended_id=False) for cid in (0x182, 0x181, 0x702)])
        assert [m.arbitration_id for m in _recv_all(rx)] == [0x181, 0x702]
        rx.set_filters(None)
        assert not rx.kernel_id_filter
        for cid in (0x182, 0x7E0):
            tx.send(can.Message(arbitration_id=cid, data=b"", is_extended_id=False))
        rx.send(can.Message(arbitration_id=0x183, data=b"own", is_extended_id=False))
        time.sleep(0.1)
        assert _raw_ids(rx) == [0x182, 0x7E0]
    finally:
        rx.shutdown()
        tx.shutdown()


def test_acceptance_table_is_python_cans_filter_rule():
    """The bus's own filter (a burst's frames, and frames the kernel's program did not see) is
    python-can's rule, ``BusABC._matches_filters``, for every standard id and a spread of
    extended ones, under masks, the ``extended`` key, overlapping and no filters."""
    from bus import ids
    from bus.transport.udp_loopback import Acceptance
    filter_sets = [None, ids.MASTER_ACCEPTANCE, ids.slave_acceptance([1, 2, 3, 4, 5, 6, 7]),
                   [{"can_id": 0x181, "can_mask": 0x7FF}, {"can_id": 0x700, "can_mask": 0x780},
                    {"can_id": 0x1ABCDE, "can_mask": 0x1FFFFFFF, "extended": True}],
                   [{"can_id": 0x000, "can_mask": 0x000, "extended": False}],  # every standard id, no extended
                   [{"can_id": 0x80000181, "can_mask": 0x7FF}]]  # bits above the 11 tested only by the mask
    extended_ids = [0, 0x181, 0x7FF, 0x800, 0x1ABCDE, 0x1ABCDF, 0x1FFFFFFF]
    for filters in filter_sets:
        ref = SimpleNamespace(_filters=filters or None)  # the state python-can's rule reads
        acc = Acceptance(filters)
        for cid in range(0x800):
            m = can.Message(arbitration_id=cid, is_extended_id=False)
            assert acc.accepts(m) == can.BusABC._matches_filters(ref, m), (filters, hex(cid))
        for cid in extended_ids:
            m = can.Message(arbitration_id=cid, is_extended_id=True)
            assert acc.accepts(m) == can.BusABC._matches_filters(ref, m), (filters, hex(cid), "extended")


def test_frames_queued_before_the_filters_are_still_filtered(can_config):
    """Datagrams queued before ``set_filters`` never met the kernel's program: until the queue
    has been empty once they are checked in Python, so no frame of another id gets through
    (python-can's own check is no longer run on frames the bus reports filtered)."""
    if can_config.interface != "udp_loopback":
        pytest.skip("udp_loopback specific")
    rx = UdpLoopbackBus(channel=can_config.channel)
    tx = UdpLoopbackBus(channel=can_config.channel)
    try:
        for cid in (0x181, 0x182, 0x701):
            tx.send(can.Message(arbitration_id=cid, data=b"", is_extended_id=False))
        time.sleep(0.1)
        rx.set_filters([{"can_id": 0x181, "can_mask": 0x7FF}, {"can_id": 0x700, "can_mask": 0x780}])
        assert rx.kernel_id_filter
        for cid in (0x182, 0x702):  # after the program: the kernel drops 0x182
            tx.send(can.Message(arbitration_id=cid, data=b"", is_extended_id=False))
        tx.send_burst([can.Message(arbitration_id=cid, data=b"", is_extended_id=False) for cid in (0x183, 0x703)])
        assert [m.arbitration_id for m in _recv_all(rx)] == [0x181, 0x701, 0x702, 0x703]
    finally:
        rx.shutdown()
        tx.shutdown()


def test_the_bench_listener_hears_only_syncs(can_config):
    """The bench's SYNC listener (a plain UDP socket in the group, as in tools/bench.py) with
    its kernel filter gets the two SYNC streams and the servo's bursts that lead with a SYNC,
    and none of the emulator's feedback: single frames or bursts."""
    if can_config.interface != "udp_loopback":
        pytest.skip("udp_loopback specific")
    from bus.transport.udp_loopback import attach_filter, parse_channel
    from tools.bench import sync_only_filter
    group, port = parse_channel(can_config.channel)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = UdpLoopbackBus(channel=can_config.channel, fd=True)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        assert attach_filter(s, sync_only_filter((0x080, 0x7E0)))
        s.bind((group, port))
        s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(group) + socket.inet_aton("127.0.0.1"))
        s.setblocking(False)

        def frame(cid: int) -> can.Message:
            return can.Message(arbitration_id=cid, data=b"" if cid in (0x080, 0x7E0) else bytes(4), is_extended_id=False, is_fd=True)

        for cid in (0x080, 0x181, 0x7E0, 0x701):
            tx.send(frame(cid))
        tx.send_burst([frame(0x080), frame(0x201), frame(0x202)])
        tx.send_burst([frame(0x181), frame(0x182)])
        tx.send_burst([frame(0x201), frame(0x080)])
        time.sleep(0.1)
        got = []
        while True:
            try:
                d = s.recv(2048)
            except BlockingIOError:
                break
            first = struct.unpack_from("<I", d)[0]
            got.append(("burst", struct.unpack_from("<I", d, 8)[0]) if first == 0xFFFFFFFF else ("frame", first))
        assert got == [("frame", 0x080), ("frame", 0x7E0), ("burst", 0x080)]
    finally:
        s.close()
        tx.shutdown()


def test_own_echoes_are_dropped_in_the_kernel(can_config):
    """With the socket filter attached, the receive queue never holds our own datagrams (read
    straight from the socket, below python-can), and every other member's still arrive."""
    if can_config.interface != "udp_loopback":
        pytest.skip("udp_loopback specific")
    a = UdpLoopbackBus(channel=can_config.channel)
    b = UdpLoopbackBus(channel=can_config.channel, receive_own_messages=True)  # no filter: sees both
    try:
        assert a.kernel_own_filter and not b.kernel_own_filter
        for i in range(4):
            a.send(can.Message(arbitration_id=0x100 + i, data=b"a", is_extended_id=False))
            b.send(can.Message(arbitration_id=0x200 + i, data=b"b", is_extended_id=False))
        time.sleep(0.1)

        def raw(bus: UdpLoopbackBus) -> list[tuple[int, int]]:
            out = []
            while True:
                try:
                    datagram, (_, port) = bus._rx.recvfrom(128)
                except BlockingIOError:
                    return out
                out.append((struct.unpack_from("<I", datagram)[0], port))

        got_a, got_b = raw(a), raw(b)
        assert [cid for cid, _ in got_a] == [0x200, 0x201, 0x202, 0x203]
        assert all(port == b._own[1] for _, port in got_a)
        assert sorted(cid for cid, _ in got_b) == [0x100, 0x101, 0x102, 0x103, 0x200, 0x201, 0x202, 0x203]
    finally:
        a.shutdown()
        b.shutdown()


def kernel_timestamps_on(a: can.BusABC, b: can.BusABC, within_s: float = 2.0) -> None:
    """Linux turns receive timestamping on a moment after the first socket asks for it (deferred
    work); until then a datagram is stamped when read. Wait until a frame a -> b carries its
    queue time."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        a.send(can.Message(arbitration_id=0x7F0, data=b"", is_extended_id=False))
        sent = time.time()
        time.sleep(0.02)
        m = b.recv(0.5)
        if m is not None and m.timestamp <= sent:
            return
    raise AssertionError("the kernel never stamped a datagram with its queue time")


def test_receive_timestamp_is_the_kernels_queue_time(bus_pair):
    """As on a raw CAN socket: stamped when the datagram was queued (wall clock), not when read."""
    a, b = bus_pair
    kernel_timestamps_on(a, b)
    before = time.time()
    a.send(can.Message(arbitration_id=0x181, data=b"x", is_extended_id=False))
    after = time.time()
    time.sleep(0.2)
    m = b.recv(1.0)
    assert m is not None and before <= m.timestamp <= after


def test_receive_own_messages(can_config):
    if can_config.interface != "udp_loopback":
        pytest.skip("udp_loopback specific")
    bus = UdpLoopbackBus(channel=can_config.channel, receive_own_messages=True)
    try:
        bus.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        m = bus.recv(0.5)
        assert m is not None and m.arbitration_id == 0x80 and m.is_rx is False
    finally:
        bus.shutdown()


def test_fd_frames_and_flags(can_config):
    cfg = BusConfig(interface=can_config.interface, channel=can_config.channel, fd=True)
    a, b = open_bus(cfg), open_bus(cfg)
    classic = open_bus(can_config)
    try:
        m = can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, is_fd=True, bitrate_switch=True, data=bytes(range(48)))
        a.send(m)
        got = b.recv(0.5)
        assert got is not None and got.is_fd and got.bitrate_switch and got.is_extended_id
        assert got.arbitration_id == 0x1ABCDE and bytes(got.data) == bytes(range(48))
        assert classic.recv(0.2) is None  # a classic member does not get FD frames
        with pytest.raises(can.CanOperationError, match="FD"):
            classic.send(m)
    finally:
        for x in (a, b, classic):
            x.shutdown()


def test_groups_are_isolated():
    port = free_udp_port()
    a = UdpLoopbackBus(channel=f"239.74.202.1:{port}")
    b = UdpLoopbackBus(channel=f"239.74.202.2:{port}")
    try:
        a.send(can.Message(arbitration_id=0x123, data=b"x", is_extended_id=False))
        assert b.recv(0.2) is None
    finally:
        a.shutdown()
        b.shutdown()


def test_wire_layout_is_socketcan():
    m = can.Message(arbitration_id=0x181, data=b"\x27\x06", is_extended_id=False)
    assert pack_frame(m) == struct.pack("<IBBBB8s", 0x181, 2, 0, 0, 0, b"\x27\x06")
    r = can.Message(arbitration_id=0x7FF, is_remote_frame=True, dlc=8, is_extended_id=False)
    assert pack_frame(r)[:5] == struct.pack("<IB", 0x7FF | 0x40000000, 8)
    assert unpack_frame(pack_frame(r), 0.0, None).is_remote_frame
    assert unpack_frame(b"short", 0.0, None) is None


def _fields(m: can.Message) -> tuple:
    return (m.timestamp, m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame, m.channel, m.dlc,
            type(m.data), bytes(m.data), m.is_fd, m.is_rx, m.bitrate_switch, m.error_state_indicator)


def test_positional_messages_are_python_cans_keyword_ones():
    """bus.canmsg builds messages positionally (3x cheaper): the same fields as the keywords give,
    so a python-can that reordered its constructor fails here rather than on the wire."""
    from bus.canmsg import data_frame, received
    for fd in (False, True):
        assert _fields(data_frame(0x181, b"\x27\x06", fd)) == _fields(
            can.Message(arbitration_id=0x181, data=b"\x27\x06", is_extended_id=False, is_fd=fd, bitrate_switch=fd))
    for ext, remote, err, fd, brs, esi in [(e, r, x, f, b, s) for e in (0, 1) for r in (0, 1) for x in (0, 1)
                                           for f in (0, 1) for b in (0, 1) for s in (0, 1)]:
        got = received(12.5, 0x1ABCDE if ext else 0x1AB, bool(ext), bool(remote), bool(err), "ch", 3, b"abc", bool(fd),
                       bool(brs), bool(esi))
        want = can.Message(timestamp=12.5, arbitration_id=0x1ABCDE if ext else 0x1AB, is_extended_id=bool(ext),
                           is_remote_frame=bool(remote), is_error_frame=bool(err), channel="ch", dlc=3,
                           data=b"" if remote else b"abc", is_fd=bool(fd), bitrate_switch=bool(brs),
                           error_state_indicator=bool(esi))
        assert _fields(got) == _fields(want)


def test_a_burst_unpacks_to_the_frames_one_by_one():
    """Frames of a burst (read with one struct pass) equal the same frames read singly, flags included."""
    from bus.transport.udp_loopback import pack_burst, unpack_datagram
    for fd in (False, True):
        frames = [can.Message(arbitration_id=cid, data=bytes(range(k)), is_extended_id=ext, is_fd=fd,
                              bitrate_switch=fd and k % 2 == 0, error_state_indicator=fd and k == 3)
                  for k, (cid, ext) in enumerate([(0x181, False), (0x1ABCDE, True), (0x7FF, False), (0x0, False)])]
        singly = [unpack_frame(pack_frame(m), 3.0, "c") for m in frames]
        assert [_fields(m) for m in unpack_datagram(pack_burst(frames), 3.0, "c")] == [_fields(m) for m in singly]
        assert [(m.arbitration_id, bytes(m.data), m.bitrate_switch, m.error_state_indicator) for m in singly] == \
            [(m.arbitration_id, bytes(m.data), m.bitrate_switch, m.error_state_indicator) for m in frames]
    too_long = bytearray(pack_burst([can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False)] * 2))
    too_long[8 + 16 + 4] = 9  # the second frame's len field: 9 > 8
    assert unpack_datagram(bytes(too_long), 0.0, None) is None


def test_garbage_datagrams_are_counted_not_raised(can_config):
    if can_config.interface != "udp_loopback":
        pytest.skip("udp_loopback specific")
    group, port = parse_channel(can_config.channel)
    bus = UdpLoopbackBus(channel=can_config.channel)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    try:
        tx.sendto(b"not a frame", (group, port))
        tx.sendto(struct.pack("<IBBBB8s", 0x100, 12, 0, 0, 0, bytes(8)), (group, port))  # len 12 > 8
        tx.sendto(pack_frame(can.Message(arbitration_id=0x100, data=b"ok", is_extended_id=False)), (group, port))
        m = bus.recv(0.5)
        assert m is not None and bytes(m.data) == b"ok"
        assert bus.rx_invalid == 2
    finally:
        tx.close()
        bus.shutdown()


def test_registered_as_python_can_interface(can_config):
    if can_config.interface != "udp_loopback":
        pytest.skip("udp_loopback specific")
    with can.Bus(interface="udp_loopback", channel=can_config.channel) as a, \
            can.Bus(interface="udp_loopback", channel=can_config.channel) as b:
        a.send(can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False))
        m = b.recv(0.5)
        assert m is not None and m.arbitration_id == 0x701


def test_can_logger_records_from_another_process(can_config, tmp_path):
    """python-can's own can.logger, as a separate process, captures frames we send."""
    log = tmp_path / "capture.log"
    proc = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", can_config.interface, "-c", can_config.channel,
                             "-f", str(log)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        banner = b""
        while b"Can Logger" not in banner:  # printed once the logger's bus is open
            line = proc.stdout.readline()
            assert line, "can.logger exited early"
            banner += line
        with open_bus(can_config) as bus:
            for i in range(10):
                bus.send(can.Message(arbitration_id=0x123, data=bytes([1, i]), is_extended_id=False))
                time.sleep(0.02)
        time.sleep(0.3)
    finally:
        proc.send_signal(signal.SIGINT)  # Ctrl-C: the logger flushes and closes its file
        proc.communicate(timeout=15)
    lines = [l for l in log.read_text().splitlines() if "123#" in l]
    assert [next(t for t in l.split() if "#" in t) for l in lines] == [f"123#01{i:02X}" for i in range(10)]


# --- configuration errors name the option and what is allowed ---------------------------------

def test_bus_config_errors():
    with pytest.raises(ConfigError, match=r"bus.interface: 'canx' is not a python-can interface; allowed: .*udp_loopback"):
        BusConfig(interface="canx")
    with pytest.raises(ConfigError, match=r"bus.channel: .*not a multicast address"):
        BusConfig(interface="udp_loopback", channel="10.0.0.1")
    with pytest.raises(ConfigError, match=r"bus.channel: .*expected an IPv4 multicast group"):
        BusConfig(interface="udp_loopback", channel="vcan0")
    with pytest.raises(ConfigError, match=r"bus.bitrate: .*from 10000 to 1000000"):
        BusConfig(interface="virtual", bitrate=2_000_000)
    with pytest.raises(ConfigError, match=r"bus.data_bitrate: .*below bus.bitrate"):
        BusConfig(interface="virtual", fd=True, data_bitrate=500_000)
    with pytest.raises(ConfigError, match=r"bus.channel: .*network interface name"):
        BusConfig(interface="socketcan", channel="not a name!")
    assert BusConfig(interface="udp_loopback").channel == "239.74.163.2:43113"
    assert BusConfig(interface="socketcan").channel == "vcan0"


def test_bus_overrides_pick_defaults_for_a_new_interface():
    class Args:
        can_interface, can_channel, bitrate, fd, data_bitrate = "virtual", None, 500_000, None, None
    assert bus_overrides(Args()) == {"interface": "virtual", "channel": "", "bitrate": 500_000}


def test_burst_is_one_datagram_and_arrives_frame_by_frame_in_order(bus_pair, can_config):
    if can_config.interface != "udp_loopback":
        pytest.skip("udp_loopback specific")
    from bus.transport.udp_loopback import MAX_BURST, pack_burst, unpack_datagram

    a, b = bus_pair
    six = [can.Message(arbitration_id=0x201 + i, data=bytes([i, 0, 0x10, 0]), is_extended_id=False) for i in range(6)]
    datagram = pack_burst(six)
    assert datagram[:8] == bytes.fromhex("ffffffff06000000") and len(datagram) == 8 + 6 * 16
    assert datagram[8:24] == pack_frame(six[0]) and datagram[-16:] == pack_frame(six[5])
    assert unpack_datagram(datagram[:-1], 0.0, None) is None  # a count that does not match the size
    assert unpack_datagram(datagram[:6], 0.0, None) is None  # a header cut short
    fd = can.Message(arbitration_id=0x181, data=bytes(range(12)), is_extended_id=False, is_fd=True)
    with pytest.raises(ValueError, match="one kind"):
        pack_burst([six[0], fd])
    with pytest.raises(ValueError, match="1 to"):
        pack_burst(six * 3)
    a.send_burst(six * 3)  # 18 frames: two datagrams, order kept
    got = _recv_all(b)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(m.arbitration_id, bytes(m.data)) for m in six * 3]
    assert len({m.timestamp for m in got[:MAX_BURST]}) == 1 and all(m.is_rx for m in got)
    assert a.recv(0.1) is None  # nor are bursts echoed to their sender
    # a burst-shaped datagram with a wrong count is counted as invalid, and nothing else is lost
    bad = bytearray(pack_burst(six[:2]))
    bad[4] = 3
    a._tx.sendto(bytes(bad), (b._group, b._port))
    a.send(six[0])
    got = _recv_all(b)
    assert [m.arbitration_id for m in got] == [0x201] and b.rx_invalid == 1


# --- zenoh sessions -------------------------------------------------------------------------------

CLIENT = """
import sys
from bus.topics import ZenohConfig
from bus.zenoh_session import open_session
s = open_session(ZenohConfig(mode="client", connect=(sys.argv[1],)))
for _ in range(5):
    s.put("opspace/test/shm", bytes(10_000))  # above zenoh's 3 kB shared-memory threshold
s.close()
"""


def test_zenoh_sessions_share_no_memory_and_a_router_keeps_nothing_of_its_clients(zenoh_router):
    """Shared memory is off in every session: with zenoh's default each process allocated a
    16 MB pool for messages over 3 kB, and a router mapped its clients' pools and kept them after
    they left (the test process's router grew 60 MB and 6 /dev/shm descriptors per scenario)."""
    import os

    from bus.topics import ZenohConfig
    from bus.zenoh_session import zenoh_config
    assert zenoh_config(ZenohConfig()).get_json("transport/shared_memory/enabled") == "false"
    repo = Path(__file__).resolve().parents[1]
    for _ in range(3):  # real client processes through the router, one after the other
        subprocess.run([sys.executable, "-c", CLIENT, zenoh_router], cwd=repo, check=True, timeout=60)

    def shm_descriptors() -> list[str]:
        out = []
        for fd in os.listdir("/proc/self/fd"):
            try:
                target = os.readlink(f"/proc/self/fd/{fd}")
            except OSError:
                continue
            if target.startswith("/dev/shm/") and target.endswith(".zenoh"):
                out.append(target)
        return out
    assert shm_descriptors() == []


def test_async_publisher_sends_only_once_woken_in_order_and_counts_what_it_drops(zenoh_router, zenoh_client):
    """The real-time loops' telemetry path: ``put`` queues without waking the worker (which
    would take the GIL from the loop), ``wake`` - called just before the loop blocks - sends
    the queue in order, over a real session to a real subscriber; past ``limit`` the oldest
    payload is dropped and counted; ``close`` sends what is left."""
    import zenoh

    from bus.topics import ZenohConfig
    from bus.zenoh_session import AsyncPublisher, open_session

    got: list[bytes] = []
    sub = zenoh_client.declare_subscriber("opspace/test/async", lambda s: got.append(s.payload.to_bytes()))
    session = open_session(ZenohConfig(mode="client", connect=(zenoh_router,)))
    try:
        pub = AsyncPublisher(session, limit=3)
        key = pub.declare("opspace/test/async", zenoh.CongestionControl.BLOCK)
        time.sleep(0.5)  # the subscriber's declaration reaches the publisher's session
        for i in range(4):
            key.put(bytes([i]))
        time.sleep(0.3)
        assert got == [] and pub.dropped == 1  # queued, not sent; the first of four dropped
        pub.wake()
        deadline = time.monotonic() + 5.0
        while len(got) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert got == [b"\x01", b"\x02", b"\x03"]
        key.put(b"\x04")
        pub.close()
        deadline = time.monotonic() + 5.0
        while len(got) < 4 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert got[-1] == b"\x04"
    finally:
        sub.undeclare()
        session.close()

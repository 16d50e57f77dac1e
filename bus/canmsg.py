"""``can.Message`` built positionally, for the paths that build one per frame.

python-can's constructor costs ~2.1 us with keyword arguments and ~0.6 us with positional ones
and a ``bytearray`` (it then keeps the data as it is). The emulator builds ~8 messages a SYNC and
every reader of ``udp_loopback`` one per received frame. The argument order is python-can 4.6's
(pinned in pyproject.toml); tests/test_transport.py checks these against the keyword form.
"""

from __future__ import annotations

from can import Message


def data_frame(can_id: int, data: bytes, fd: bool) -> Message:
    """A data frame to send: standard id, bit rate switch on an FD bus (as every frame of ours)."""
    # timestamp, arbitration_id, is_extended_id, is_remote_frame, is_error_frame, channel, dlc,
    # data, is_fd, is_rx, bitrate_switch, error_state_indicator, check
    return Message(0.0, can_id, False, False, False, None, len(data), bytearray(data), fd, True, fd, False, False)


def received(timestamp: float, arbitration_id: int, extended: bool, remote: bool, error: bool, channel: str | None,
             dlc: int, data: bytes, fd: bool, brs: bool, esi: bool) -> Message:
    """A received frame (``is_rx`` True; the reader may change it)."""
    return Message(timestamp, arbitration_id, extended, remote, error, channel, dlc,
                   bytearray() if remote else bytearray(data), fd, True, brs, esi, False)

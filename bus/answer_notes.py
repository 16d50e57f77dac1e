"""Lockstep's answer notes: the emulator's account, after each SYNC, of what it sent in answer
(core/include/opspace/can.hpp, ``AnswerNote``), so the servo counts a lost frame as lost instead
of waiting for it. Not CAN traffic: a datagram socket pair on 127.0.0.1 beside the bus, whatever
the bus is (socketcan or udp_loopback); the core's threads read and write the sockets, Python
keeps them open. ``opspace run --lockstep`` picks the port (``lockstep_note_port``); 0 is none,
and the servo then waits for a missing frame up to ``servo.lockstep_stall_timeout_s``.
"""

from __future__ import annotations

import socket

from bus.errors import InitError

HOST = "127.0.0.1"


def free_udp_port() -> int:
    """A UDP port on the loopback nothing is bound to now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def note_receiver(port: int) -> socket.socket:
    """The servo's end: bound to ``port`` on the loopback (one servo per port)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((HOST, port))
    except OSError as exc:
        s.close()
        raise InitError(f"lockstep_note_port: cannot bind {HOST}:{port} for the emulator's answer notes: "
                        f"{exc.strerror}") from exc
    return s


def note_sender(port: int) -> socket.socket:
    """The emulator's end: connected to the servo's (a note sent before it is bound is lost,
    and none is due before the servo's first SYNC)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.connect((HOST, port))
    return s

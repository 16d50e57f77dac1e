"""The only module that opens CAN buses from configuration.

Everything else receives a ``can.BusABC``. :func:`open_bus` looks the interface up in a
name-keyed table (``socketcan``, ``udp_loopback``, ``virtual``) and falls back to python-can's
own ``can.Bus`` for any other installed interface (pcan, kvaser, ...), so a real adapter works
unchanged. The default interface is ``socketcan`` on ``vcan0`` where the kernel has it, else
``udp_loopback`` (this repository's loopback-pinned multicast transport).

The nominal ``bitrate``, ``fd`` and ``data_bitrate`` describe the bus being modelled: they are
passed to adapters that take them, and the emulator uses them for its wire-timing model; vcan
and udp_loopback themselves deliver instantly.
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
from can.interfaces import VALID_INTERFACES

from bus.errors import ConfigError, InitError
from bus.transport.udp_loopback import DEFAULT_GROUP, DEFAULT_PORT, UdpLoopbackBus, parse_channel

OUR_INTERFACES = ("socketcan", "udp_loopback", "virtual")
ALLOWED_INTERFACES = tuple(sorted(set(VALID_INTERFACES) | set(OUR_INTERFACES)))
MAX_NOMINAL_BITRATE = 1_000_000
MAX_DATA_BITRATE = 12_000_000
_IFNAME = re.compile(r"^[A-Za-z0-9_.\-]{1,15}$")


ARPHRD_CAN = "280"


def socketcan_available(channel: str = "vcan0") -> bool:
    """True when the kernel has a SocketCAN interface called ``channel``."""
    try:
        return Path(f"/sys/class/net/{channel}/type").read_text().strip() == ARPHRD_CAN
    except OSError:
        return False


def default_interface() -> str:
    return "socketcan" if socketcan_available("vcan0") else "udp_loopback"


def default_channel(interface: str) -> str:
    return {
        "udp_loopback": f"{DEFAULT_GROUP}:{DEFAULT_PORT}",
        "socketcan": "vcan0",
        "virtual": "opspace",
    }.get(interface, "")


def check_interface(value: str, option: str = "bus.interface") -> str:
    if value not in ALLOWED_INTERFACES:
        raise ConfigError(
            f"{option}: {value!r} is not a python-can interface; allowed: {', '.join(ALLOWED_INTERFACES)}"
        )
    return value


def check_channel(interface: str, channel: str, option: str = "bus.channel") -> str:
    if interface == "udp_loopback":
        try:
            parse_channel(channel)
        except ValueError as exc:
            raise ConfigError(f"{option}: {exc}") from None
    elif interface == "socketcan" and not _IFNAME.match(channel):
        raise ConfigError(f"{option}: {channel!r} is not a network interface name such as 'vcan0' or 'can0'")
    elif not channel:
        raise ConfigError(f"{option}: interface {interface!r} needs a channel")
    return channel


def check_bitrate(value: int, option: str = "bus.bitrate", maximum: int = MAX_NOMINAL_BITRATE) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 10_000 <= value <= maximum:
        raise ConfigError(f"{option}: {value!r} is not a bit rate; allowed: an integer from 10000 to {maximum} bit/s")
    return value


@dataclass(frozen=True)
class BusConfig:
    """Where the CAN bus is and what it is (resolved once, then passed down)."""

    interface: str = field(default_factory=default_interface)
    channel: str = ""  # empty: the interface's default (vcan0, 239.74.163.2:43113, ...)
    bitrate: int = 1_000_000
    fd: bool = False
    data_bitrate: int = 5_000_000
    receive_own_messages: bool = False

    def __post_init__(self) -> None:
        check_interface(self.interface)
        if not self.channel:
            object.__setattr__(self, "channel", default_channel(self.interface))
        check_channel(self.interface, self.channel)
        check_bitrate(self.bitrate)
        check_bitrate(self.data_bitrate, "bus.data_bitrate", MAX_DATA_BITRATE)
        if self.fd and self.data_bitrate < self.bitrate:
            raise ConfigError(
                f"bus.data_bitrate: {self.data_bitrate} is below bus.bitrate {self.bitrate}; "
                "the FD data phase cannot be slower than arbitration"
            )

    @property
    def host_clock_timestamps(self) -> bool:
        """True when received frames are stamped on this host's wall clock when they arrived
        (socketcan and udp_loopback: the kernel's receive time; virtual: the send time), so they
        can be compared with ``time.time()``. Other adapters may stamp on their own clock."""
        return self.interface in OUR_INTERFACES

    def describe(self) -> str:
        kind = f"CAN FD {self.bitrate // 1000}k/{self.data_bitrate // 1000}k" if self.fd else f"CAN {self.bitrate // 1000}k"
        return f"{self.interface}:{self.channel} ({kind})"


def _open_socketcan(cfg: BusConfig) -> can.BusABC:
    return can.Bus(interface="socketcan", channel=cfg.channel, fd=cfg.fd, receive_own_messages=cfg.receive_own_messages)


def _open_udp_loopback(cfg: BusConfig) -> can.BusABC:
    return UdpLoopbackBus(channel=cfg.channel, fd=cfg.fd, receive_own_messages=cfg.receive_own_messages)


def _open_virtual(cfg: BusConfig) -> can.BusABC:
    return can.Bus(interface="virtual", channel=cfg.channel, receive_own_messages=cfg.receive_own_messages,
                   protocol=can.CanProtocol.CAN_FD if cfg.fd else can.CanProtocol.CAN_20)


def _open_other(cfg: BusConfig) -> can.BusABC:
    kwargs: dict[str, Any] = {"bitrate": cfg.bitrate, "fd": cfg.fd}
    if cfg.fd:
        kwargs["data_bitrate"] = cfg.data_bitrate
    return can.Bus(interface=cfg.interface, channel=cfg.channel, receive_own_messages=cfg.receive_own_messages, **kwargs)


OPENERS: dict[str, Callable[[BusConfig], can.BusABC]] = {
    "socketcan": _open_socketcan,
    "udp_loopback": _open_udp_loopback,
    "virtual": _open_virtual,
}


def open_bus(cfg: BusConfig) -> can.BusABC:
    """Open the bus ``cfg`` describes; :class:`InitError` (chained) if it cannot be opened."""
    opener = OPENERS.get(cfg.interface, _open_other)
    try:
        return opener(cfg)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise InitError(f"cannot open CAN bus {cfg.describe()}: {exc}") from exc


# --- command line ------------------------------------------------------------------------------

def _argtype(check: Callable[[Any], Any], convert: Callable[[str], Any] = str) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        try:
            value = convert(text)
        except ValueError:
            value = text
        try:
            return check(value)
        except ConfigError as exc:
            raise argparse.ArgumentTypeError(str(exc).split(": ", 1)[1]) from None
    return parse


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The bus overrides every process command takes (they win over the config file)."""
    g = parser.add_argument_group("CAN bus (override the [bus] table of --config)")
    g.add_argument("--can-interface", type=_argtype(lambda v: check_interface(v, "--can-interface")),
                   metavar="NAME", help=f"python-can interface: socketcan | udp_loopback | virtual | ... (default: {default_interface()})")
    g.add_argument("--can-channel", metavar="CHANNEL",
                   help="vcan0, can0, or for udp_loopback a multicast group such as 239.74.163.2[:PORT]")
    g.add_argument("--bitrate", type=_argtype(lambda v: check_bitrate(v, "--bitrate"), int), metavar="BIT/S",
                   help="nominal (arbitration) bit rate, default 1000000")
    g.add_argument("--fd", action=argparse.BooleanOptionalAction, default=None, help="CAN FD frames")
    g.add_argument("--data-bitrate", type=_argtype(lambda v: check_bitrate(v, "--data-bitrate", MAX_DATA_BITRATE), int),
                   metavar="BIT/S", help="CAN FD data-phase bit rate, default 5000000")


def bus_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The [bus] keys set on the command line, ready to merge over the config file's."""
    out: dict[str, Any] = {}
    for arg, key in (("can_interface", "interface"), ("can_channel", "channel"), ("bitrate", "bitrate"),
                     ("fd", "fd"), ("data_bitrate", "data_bitrate")):
        value = getattr(args, arg, None)
        if value is not None:
            out[key] = value
    if "interface" in out and "channel" not in out:
        out["channel"] = ""  # a new interface without a channel gets that interface's default
    if "channel" in out and out["channel"]:
        iface = out.get("interface")
        if iface:
            try:
                check_channel(iface, out["channel"], "--can-channel")
            except ConfigError as exc:
                raise ConfigError(str(exc)) from None
    return out

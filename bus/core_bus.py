"""The file descriptors of a bus :func:`bus.factory.open_bus` opened, for the compiled core's
threads (``opspace_core.FdBusConfig``): the python-can bus keeps owning its sockets, the core reads
and writes them directly (no interpreter on the per-frame path).

socketcan: its raw CAN socket (the acceptance filters are the kernel's, ``CAN_RAW_FILTER``).
udp_loopback: its receive and send sockets, the group, our sender's port (its echoes are ours:
dropped in the kernel where the bus attached its filter, else by the core) and the acceptance
table of its ``can_filters`` (a burst's frames are checked by the core, as by the bus).
"""

from __future__ import annotations

import can

import opspace_core as core
from bus.errors import InitError
from bus.transport.udp_loopback import UdpLoopbackBus


def fd_bus_config(bus: can.BusABC) -> core.FdBusConfig:
    """What the core needs of ``bus``; :class:`InitError` for an interface it cannot drive."""
    cfg = core.FdBusConfig()
    if isinstance(bus, UdpLoopbackBus):
        cfg.kind = 1
        cfg.rx_fd, cfg.tx_fd = bus._rx.fileno(), bus._tx.fileno()
        cfg.dest_group, cfg.dest_port = bus._dest
        cfg.own_port = bus._own[1]
        cfg.drop_own = not bus._receive_own and not bus.kernel_own_filter
        cfg.fd = bus.protocol == can.CanProtocol.CAN_FD
        if bus._acceptance.filters is not None:
            cfg.accept = bus._acceptance._standard
        return cfg
    sock = getattr(bus, "socket", None)
    if type(bus).__name__ == "SocketcanBus" and sock is not None:
        cfg.kind = 0
        cfg.rx_fd = cfg.tx_fd = sock.fileno()
        cfg.fd = bus.protocol == can.CanProtocol.CAN_FD
        return cfg
    raise InitError(f"the compiled core drives socketcan and udp_loopback buses, not {type(bus).__name__} "
                    f"({bus.channel_info})")

"""One servo cycle's frames on the wire, against its period (pure functions).

Every cycle the master sends a SYNC and one RPDO1 per drive; every drive answers with its TPDO1
(and a TPDO2 with the drives' own velocity), the F/T sensor with its two TPDOs. On one CAN wire
these take the sum of their lengths whatever their order (bus/timing.py): a cycle whose frames
take longer than its period cannot be carried - the frames queue without bound - so such a
configuration is refused before anything runs. The frames are the codecs' own, with all-zero
data: the most stuff bits a frame of that length can have, so the figure is an upper bound."""

from __future__ import annotations

from bus import codec, ids
from bus.errors import ConfigError
from bus.timing import BusTiming


def cycle_frames(n_drives: int, drive_velocity: bool = False, ft_sensor: bool = True) -> list[tuple[int, bytes]]:
    """(COB-ID, data) of one cycle's frames."""
    nodes = range(1, n_drives + 1)
    frames = [(ids.SYNC_ID, b"")]
    frames += [(ids.RPDO1_BASE + j, codec.encode_drive_command(0, 0.0)[0]) for j in nodes]
    frames += [(ids.TPDO1_BASE + j, codec.encode_drive_feedback(0, 0)) for j in nodes]
    if drive_velocity:
        frames += [(ids.TPDO2_BASE + j, codec.encode_drive_feedback2(0.0, 0.0)) for j in nodes]
    if ft_sensor:
        a, b = codec.encode_wrench((0, 0, 0, 0, 0, 0), 0, 0)
        frames += [(ids.TPDO1_BASE + ids.ft_node(n_drives), a), (ids.TPDO2_BASE + ids.ft_node(n_drives), b)]
    return frames


def cycle_wire_s(timing: BusTiming, n_drives: int, drive_velocity: bool = False, ft_sensor: bool = True) -> float:
    """How long one cycle's frames occupy the wire."""
    return sum(timing.duration_s(cid, data) for cid, data in cycle_frames(n_drives, drive_velocity, ft_sensor))


def check_cycle_fits(timing: BusTiming, period_s: float, n_drives: int, drive_velocity: bool, ft_sensor: bool,
                     bus_name: str) -> float:
    """The cycle's share of the period (its bus load); :class:`ConfigError` when over one."""
    wire_s = cycle_wire_s(timing, n_drives, drive_velocity, ft_sensor)
    load = wire_s / period_s
    if load > 1.0:
        count = len(cycle_frames(n_drives, drive_velocity, ft_sensor))
        highest_hz = int(1.0 / wire_s)
        hint = "lower the rate or raise the bit rates" if timing.fd else "lower the rate, raise the bit rate, or use CAN FD"
        raise ConfigError(
            f"servo_rate_hz {1.0 / period_s:g}: one cycle's {count} frames take {wire_s * 1e6:.0f} us on {bus_name}, "
            f"longer than the {period_s * 1e6:.0f} us period; this bus carries at most {highest_hz} Hz ({hint})")
    return load

"""Small frozen dataclasses for frames crossing the edge, and one decoder for all of them.

Hot loops use :mod:`bus.codec` directly; tools, logs and tests use :func:`decode_frame`, which
turns any frame of the opspace bus into one of these records or raises :class:`DecodeError`
(unknown id, wrong length) for the caller to count. It never raises anything else.
"""

from __future__ import annotations

from dataclasses import dataclass

from bus import codec, ids
from bus.errors import DecodeError


@dataclass(frozen=True)
class NmtFrame:
    command: int
    node: int  # 0 = all nodes


@dataclass(frozen=True)
class SyncFrame:
    counter: int | None


@dataclass(frozen=True)
class DriveCommand:
    node: int
    controlword: int
    target_torque_permille: int


@dataclass(frozen=True)
class DriveFeedback:
    node: int
    statusword: int
    position_inc: int


@dataclass(frozen=True)
class DriveFeedback2:
    node: int
    velocity_inc_s: int
    torque_permille: int


@dataclass(frozen=True)
class Emergency:
    node: int
    error_code: int
    error_register: int
    manufacturer: bytes


@dataclass(frozen=True)
class Heartbeat:
    node: int
    state: int


@dataclass(frozen=True)
class WrenchFrameA:
    """First F/T frame: counts of Fx, Tx, Fy, Ty."""

    fx: int
    tx: int
    fy: int
    ty: int


@dataclass(frozen=True)
class WrenchFrameB:
    """Second F/T frame: counts of Fz, Tz, status, sample counter."""

    fz: int
    tz: int
    status: int
    sample: int


@dataclass(frozen=True)
class FtCommand:
    command: int


@dataclass(frozen=True)
class SdoFrame:
    node: int
    to_server: bool
    data: bytes


@dataclass(frozen=True)
class WrenchSample:
    """One complete F/T sample in SI units, sensor frame S (``F_S`` [N], ``T_S`` [N m])."""

    F_S_N: tuple[float, float, float]
    T_S_Nm: tuple[float, float, float]
    status: int
    sample: int

    @staticmethod
    def from_frames(a: WrenchFrameA, b: WrenchFrameB) -> "WrenchSample":
        kf, kt = 1.0 / codec.FT_COUNTS_PER_N, 1.0 / codec.FT_COUNTS_PER_NM
        return WrenchSample((a.fx * kf, a.fy * kf, b.fz * kf), (a.tx * kt, a.ty * kt, b.tz * kt), b.status, b.sample)


Frame = (NmtFrame | SyncFrame | DriveCommand | DriveFeedback | DriveFeedback2 | Emergency | Heartbeat
         | WrenchFrameA | WrenchFrameB | FtCommand | SdoFrame)


def decode_frame(can_id: int, data: bytes, is_extended: bool = False) -> Frame:
    """Decode one frame of the opspace bus; raises :class:`DecodeError` for anything else."""
    if is_extended:
        raise DecodeError(f"0x{can_id:08X}", "extended identifiers are not used on this bus")
    kind = ids.classify(can_id)
    if kind is None:
        raise DecodeError(f"0x{can_id:03X}", "unknown identifier")
    name, node = kind
    drive = node in ids.DRIVE_NODES
    ft = node == ids.FT_NODE
    if name == "NMT":
        return NmtFrame(*codec.decode_nmt(data))
    if name == "SYNC":
        if len(data) > 1:
            raise DecodeError("SYNC (0x080)", f"data length {len(data)}, expected 0 or 1")
        return SyncFrame(data[0] if data else None)
    if name == "HEARTBEAT":
        return Heartbeat(node, codec.decode_heartbeat(data, can_id))
    if name == "EMCY" and (drive or ft):
        return Emergency(node, *codec.decode_emergency(data, can_id))
    if name in ("SDO_TX", "SDO_RX") and (drive or ft):
        if len(data) != 8:
            raise DecodeError(f"{name} (0x{can_id:03X})", f"data length {len(data)}, expected 8")
        return SdoFrame(node, name == "SDO_RX", bytes(data))
    if drive:
        if name == "RPDO1":
            return DriveCommand(node, *codec.decode_drive_command(data, can_id))
        if name == "TPDO1":
            return DriveFeedback(node, *codec.decode_drive_feedback(data, can_id))
        if name == "TPDO2":
            return DriveFeedback2(node, *codec.decode_drive_feedback2(data, can_id))
    if ft:
        if name == "TPDO1":
            return WrenchFrameA(*codec.decode_wrench_a(data, can_id))
        if name == "TPDO2":
            return WrenchFrameB(*codec.decode_wrench_b(data, can_id))
        if name == "RPDO1":
            return FtCommand(codec.decode_ft_command(data, can_id))
    raise DecodeError(f"0x{can_id:03X}", f"{name} of node {node} is not defined on this bus")

"""Versioned binary payloads for the zenoh topics.

Each message type is a :class:`Schema`: a 4-byte tag, a version and an ordered list of fields,
each a float64 array whose shape may depend on the number of joints ``n`` (and the number of
records in a batch). On the wire::

    tag[4] | version u16 | n u16 | records u32 | float64 little-endian values, fields in order

:meth:`Schema.decode` checks the tag, version, size and that every value is finite (unless
the field allows NaN as "absent"), and raises :class:`DecodeError` naming the message and the
field. So a malformed, truncated, wrong-sized or NaN-carrying message is rejected at the edge,
never turned into a torque.

Integer fields (sequence numbers, cycles, states) are carried as float64: exact up to 2^53.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bus.errors import DecodeError, EncodeError

_HEADER = struct.Struct("<4sHHI")

Shape = Callable[[int, int], tuple[int, ...]]  # (n joints, records) -> shape


def scalar(n: int, r: int) -> tuple[int, ...]:
    return ()


def per_record(n: int, r: int) -> tuple[int, ...]:
    return (r,)


def vec(k: int) -> Shape:
    return lambda n, r: (k,)


def joints(n: int, r: int) -> tuple[int, ...]:
    return (n,)


def mat(rows: Callable[[int], int] | int, cols: Callable[[int], int] | int) -> Shape:
    def shape(n: int, r: int) -> tuple[int, ...]:
        return (rows(n) if callable(rows) else rows, cols(n) if callable(cols) else cols)
    return shape


def pairs(n: int) -> int:
    return n * (n - 1) // 2


@dataclass(frozen=True)
class Field:
    name: str
    shape: Shape
    nan_ok: bool = False


@dataclass(frozen=True)
class Schema:
    tag: bytes
    version: int
    fields: tuple[Field, ...]
    description: str = ""
    # (n, records) -> the fields' shapes, sizes and total, worked out once (see _layout)
    _layouts: dict = field(default_factory=dict, compare=False, hash=False, repr=False)

    def shapes(self, n: int, records: int = 1) -> list[tuple[int, ...]]:
        return [f.shape(n, records) for f in self.fields]

    def encode(self, values: Mapping[str, Any], n: int, records: int = 1) -> bytes:
        """Pack ``values`` (one entry per field); raises :class:`EncodeError` on a missing or
        mis-shaped field (the first, in field order), else on a non-finite one, so a broken
        producer never publishes garbage."""
        parts = []
        for f, shape in zip(self.fields, self._layout(n, records)[0]):
            try:
                arr = np.asarray(values[f.name], dtype="<f8")
            except KeyError:
                raise EncodeError(f"{self.tag.decode()}: field {f.name!r} is missing") from None
            if arr.shape != shape:
                try:
                    arr = arr.reshape(shape)
                except ValueError:
                    raise EncodeError(f"{self.tag.decode()}.{f.name}: shape {arr.shape}, expected {shape}") from None
            parts.append(arr.ravel())
        return self.encode_body(np.concatenate(parts) if parts else np.zeros(0), n, records)

    def body(self, n: int, records: int = 1) -> np.ndarray:
        """A body to fill in place (every field, in order, row-major): for producers that write
        the values themselves (the compiled coefficient set), then :meth:`encode_body`."""
        return np.zeros(self._layout(n, records)[2])

    def offset(self, name: str, n: int, records: int = 1) -> int:
        """Where field ``name`` starts in a body."""
        sizes = self._layout(n, records)[1]
        return sum(sizes[:[f.name for f in self.fields].index(name)])

    @staticmethod
    def body_of(payload: bytes) -> np.ndarray:
        """The body of a message :meth:`decode` took (a view, float64, every field in order)."""
        return np.frombuffer(payload, dtype="<f8", offset=_HEADER.size)

    def encode_body(self, body: np.ndarray, n: int, records: int = 1) -> bytes:
        """The message of a whole body; :class:`EncodeError` for one of the wrong size or (where
        a field does not allow it) not finite, naming the field."""
        shapes, sizes, total = self._layout(n, records)
        if body.shape != (total,):
            raise EncodeError(f"{self.tag.decode()}: a body of {body.size} values, expected {total}")
        if not np.isfinite(body).all():  # one pass over the whole body; field by field only to name it
            i = 0
            for f, size in zip(self.fields, sizes):
                if not f.nan_ok and not np.isfinite(body[i:i + size]).all():
                    raise EncodeError(f"{self.tag.decode()}.{f.name}: contains NaN or infinity")
                i += size
        return _HEADER.pack(self.tag, self.version, n, records) + body.astype("<f8", copy=False).tobytes()

    def decode(self, payload: bytes | bytearray | memoryview, expect_n: int | None = None) -> dict[str, Any]:
        """Unpack and validate; returns ``{field: ndarray | float}`` plus ``n`` and ``records``."""
        name = self.tag.decode()
        buf = bytes(payload)
        if len(buf) < _HEADER.size:
            raise DecodeError(name, f"{len(buf)} bytes is shorter than the {_HEADER.size}-byte header")
        tag, version, n, records = _HEADER.unpack_from(buf)
        if tag != self.tag:
            raise DecodeError(name, f"tag {tag!r} is not {self.tag!r}")
        if version != self.version:
            raise DecodeError(name, f"schema version {version}, this build reads version {self.version}")
        if expect_n is not None and n != expect_n:
            raise DecodeError(name, f"carries {n} joints, expected {expect_n}")
        shapes, sizes, total = self._layout(n, records)
        expected = _HEADER.size + 8 * total
        if len(buf) != expected:
            raise DecodeError(name, f"{len(buf)} bytes, expected {expected} for n={n}, records={records}")
        flat = np.frombuffer(buf, dtype="<f8", offset=_HEADER.size)
        # one pass over the whole payload (the usual case: all finite), field by field only when
        # something is not - to name the field, or to let NaN through where a field allows it
        check_fields = not np.isfinite(flat).all()
        out: dict[str, Any] = {"n": n, "records": records}
        i = 0
        for f, shape, size in zip(self.fields, shapes, sizes):
            arr = flat[i:i + size]
            i += size
            if check_fields and not f.nan_ok and not np.isfinite(arr).all():
                raise DecodeError(f"{name}.{f.name}", "contains NaN or infinity")
            out[f.name] = float(arr[0]) if shape == () else arr.reshape(shape)
        return out

    def _layout(self, n: int, records: int) -> tuple[list[tuple[int, ...]], list[int], int]:
        """The fields' shapes and sizes for ``n`` joints and ``records`` records, and their total
        (worked out once per pair: a servo decodes a coefficient set every few cycles)."""
        layout = self._layouts.get((n, records))
        if layout is None:
            shapes = self.shapes(n, records)
            sizes = [math.prod(s) for s in shapes]
            layout = self._layouts[(n, records)] = (shapes, sizes, sum(sizes))
        return layout


# --- the messages ------------------------------------------------------------------------------

JOINT_STATE = Schema(b"JST1", 2, (
    Field("seq", scalar), Field("cycle", scalar), Field("t_s", scalar),
    Field("q_rad", joints), Field("qd_rad_s", joints), Field("tau_cmd_Nm", joints),
    Field("evaluate", scalar),  # 1: the params level should evaluate at this q (lockstep request)
    # v2: the payload the servo identified (identify_payload) for the params level's model: its
    # number (0: none yet, the configured model stands), mass and centre of mass in the tool frame
    Field("payload_seq", scalar), Field("payload_kg", scalar), Field("payload_com_m", vec(3)),
), "servo -> params: measured joint state")

COEFFICIENTS = Schema(b"CFS1", 2, (
    Field("seq", scalar), Field("cycle", scalar), Field("t_eval_s", scalar), Field("eval_time_s", scalar),
    Field("q_rad", joints),
    Field("p_WE_m", vec(3)), Field("R_WE", mat(3, 3)),
    Field("J6", mat(6, lambda n: n)), Field("Lambda6", mat(6, 6)), Field("P6", mat(6, 6)),
    Field("B6", mat(lambda n: n, pairs)), Field("C6", mat(lambda n: n, lambda n: n)),
    Field("Lambda3", mat(3, 3)), Field("P3", mat(3, 3)),
    Field("B3", mat(lambda n: n, pairs)), Field("C3", mat(lambda n: n, lambda n: n)),
    Field("Bj", mat(lambda n: n, pairs)), Field("Cj", mat(lambda n: n, lambda n: n)),
    Field("g_Nm", joints), Field("A", mat(lambda n: n, lambda n: n)), Field("A_inv", mat(lambda n: n, lambda n: n)),
    Field("sigma_min6", scalar), Field("singular_dims6", scalar),
    Field("grad_log_w6", joints),  # v2: d log(manipulability) / dq, for the null-space task
    Field("dJ", lambda n, r: (n, 6, n)), Field("dg", mat(lambda n: n, lambda n: n)),
), "params -> servo: the dynamic coefficients of eq. 9-13, 22-26 at q (see controller/params/quantities.py)")

TASK_STATE = Schema(b"TSK1", 2, (
    Field("cycle", per_record), Field("t_s", per_record), Field("segment", per_record), Field("mode", per_record),
    Field("p_des_m", lambda n, r: (r, 3)), Field("r_des", lambda n, r: (r, 3)), Field("p_m", lambda n, r: (r, 3)),
    Field("ori_err_rad", lambda n, r: (r, 3)), Field("q_rad", lambda n, r: (r, n)),
    Field("tau_Nm", lambda n, r: (r, n)), Field("saturated", per_record), Field("coeff_age_cycles", per_record),
    Field("wrench_S", lambda n, r: (r, 6), nan_ok=True),
    # force tasks: the force reference (applied by the tool, world axes; 0 in motion tasks) and
    # the phase of the force-controlled direction (controller/servo/force.py ForcePhase)
    Field("f_des_W", lambda n, r: (r, 3)), Field("force_phase", per_record),
), "servo -> tools: a batch of per-cycle task records")

TIMING = Schema(b"TIM1", 2, (
    Field("cycle", per_record), Field("scheduled_s", per_record), Field("woke_s", per_record),
    Field("period_s", per_record), Field("compute_s", per_record),
    # v2: the loop thread's CPU time in the cycle (an evaluation's, for the parameter level) beside
    # compute_s's wall time: a cycle that ran long on the same work tells the host's slowness from ours
    Field("cpu_s", per_record, nan_ok=True),
    Field("feedback_latency_s", per_record, nan_ok=True), Field("command_latency_s", per_record, nan_ok=True),
    Field("coeff_age_s", per_record, nan_ok=True), Field("deadline_missed", per_record),
), "any loop -> tools: a batch of per-cycle timing records (NaN where a column does not apply)")

PLANT_TRUTH = Schema(b"TRU1", 2, (
    Field("t_s", per_record), Field("sync_count", per_record),
    Field("q_rad", lambda n, r: (r, n)), Field("qd_rad_s", lambda n, r: (r, n)),
    Field("tau_applied_Nm", lambda n, r: (r, n)), Field("f_ext_W", lambda n, r: (r, 6)),
    Field("drive_state", lambda n, r: (r, n)), Field("brake_engaged", lambda n, r: (r, n)),
), "plant -> tools (DEBUG, ground truth a real robot does not have): a batch of per-SYNC records")

BUS_LOAD = Schema(b"BUS1", 1, (
    Field("sync_count", per_record), Field("t_s", per_record), Field("busy_s", per_record),
    Field("load", per_record), Field("frames", per_record), Field("feedback_done_s", per_record),
), "plant -> tools: modelled wire occupancy per SYNC period")

SCHEMAS = {s.tag: s for s in (JOINT_STATE, COEFFICIENTS, TASK_STATE, TIMING, PLANT_TRUTH, BUS_LOAD)}


def peek_tag(payload: bytes) -> bytes:
    return bytes(payload[:4])

"""``opspace bus dump | replay | load``: capture, play back and measure the CAN bus.

* ``dump``: every frame on the bus to a file in a standard format - python-can picks the
  writer from the extension: ``.log`` (candump), ``.asc`` (Vector ASCII), ``.blf`` (Vector
  binary) - and, with ``--decode``, each frame decoded through the arm's DBC (``bus/dbc.py``) on stdout.
* ``replay FILE``: play a log back with its original timing (``--speed`` scales it), optionally
  only the frames the emulated nodes sent (``--from-nodes``), e.g. to drive a servo with the
  emulator absent. A replay cannot answer SDO requests: configuration must already be done.
* ``load``: the bus's utilisation per period from the frames seen (exact frame lengths with bit
  stuffing from :mod:`bus.timing`), like ``canbusload``.

Tools that capture the bus are, with the factory, the emulator node and the servo's master, the
only users of python-can (ARCHITECTURE.md).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import can

from bus import codec, dbc, ids
from bus.errors import ConfigError, DecodeError
from bus.factory import BusConfig, open_bus
from bus.proc import stop_on_signals
from bus.timing import BusTiming

FORMATS = (".log", ".asc", ".blf")
IFNAMSIZ = 16  # Linux interface names: at most 15 characters (canplayer refuses longer ones)


def log_channel_name(channel: str, given: str | None) -> str:
    """The interface column of a candump ``.log``: ``given``, else the channel when it is an
    interface name (``vcan0``, ``can1``), else ``can0`` (udp_loopback's ``239.74.163.2:47999`` is
    not one)."""
    name = given if given is not None else (channel if _is_ifname(channel) else "can0")
    if not _is_ifname(name):
        raise ConfigError(f"--channel-name: {name!r} is not an interface name (1-15 characters, no '/', ':' or spaces)")
    return name


def _is_ifname(name: str) -> bool:
    return 0 < len(name) < IFNAMSIZ and not any(c in name for c in "/: \t")


def _stopper(duration_s: float | None) -> threading.Event:
    stop = threading.Event()
    stop_on_signals(stop.set)
    if duration_s:
        timer = threading.Timer(duration_s, stop.set)
        timer.daemon = True  # a dump stopped early must not wait for the timer to end
        timer.start()
    return stop


def decode_line(msg: can.Message, database=codec.DATABASE) -> str:
    """One frame as text, through ``database`` (the bus of the arm: ``bus.dbc.database(n)``)."""
    try:
        m = database.get_message_by_frame_id(msg.arbitration_id)
    except KeyError:
        return f"{msg.arbitration_id:03X}  [{len(msg.data)}] {bytes(msg.data).hex(' ')}  (not in the DBC)"
    try:
        sig = m.decode(bytes(msg.data), decode_choices=True)
    except Exception as exc:  # cantools raises several types for malformed data
        return f"{msg.arbitration_id:03X}  {m.name} [{len(msg.data)}] {bytes(msg.data).hex(' ')}  (undecodable: {exc})"
    return f"{msg.arbitration_id:03X}  {m.name:18s} " + " ".join(f"{k.split('_', 1)[-1]}={v}" for k, v in sig.items())


def dump(cfg: BusConfig, out: Path | None, decode: bool, duration_s: float | None,
         channel_name: str | None = None, n_drives: int = 6) -> int:
    if out is not None and out.suffix not in FORMATS:
        raise ConfigError(f"--out: {out.suffix!r} is not a capture format; allowed: {', '.join(FORMATS)}")
    name = log_channel_name(str(cfg.channel), channel_name) if out is not None and out.suffix == ".log" else None
    database = dbc.database(n_drives) if decode else None
    bus = open_bus(cfg)
    writer = can.Logger(str(out)) if out is not None else None
    stop = _stopper(duration_s)
    n = 0
    print(f"bus dump ready: {cfg.describe()}" + (f" -> {out}" if out else ""), flush=True)
    try:
        while not stop.is_set():
            msg = bus.recv(0.1)
            if msg is None:
                continue
            n += 1
            if writer is not None:
                msg.channel = name  # .log: its interface column; the binary formats number channels
                writer(msg)
            if decode:
                print(f"{msg.timestamp:.6f}  {decode_line(msg, database)}", flush=False)
        while (msg := bus.recv(0)) is not None:  # what was already delivered when the stop came
            n += 1
            if writer is not None:
                msg.channel = name
                writer(msg)
    finally:
        if writer is not None:
            writer.stop()
        bus.shutdown()
        print(f"bus dump stopped: {n} frames", flush=True)
    return 0


def replay(cfg: BusConfig, path: Path, speed: float, from_nodes: bool) -> int:
    if not path.exists():
        raise ConfigError(f"replay: {path} does not exist")
    bus = open_bus(cfg)
    stop = _stopper(None)
    sent = 0
    print(f"bus replay ready: {path} -> {cfg.describe()}", flush=True)
    try:
        t0_log = t0 = None
        for msg in _frames(path):
            if stop.is_set():
                break
            if msg.is_error_frame or (from_nodes and not ids.sent_by_node(msg.arbitration_id)):
                continue
            if t0_log is None:
                t0_log, t0 = msg.timestamp, time.monotonic()
            wait = t0 + (msg.timestamp - t0_log) / speed - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            msg.is_fd = msg.is_fd and cfg.fd
            bus.send(msg)
            sent += 1
    finally:
        bus.shutdown()
        print(f"bus replay done: {sent} frames", flush=True)
    return 0


def _frames(path: Path):
    """The frames of a capture (python-can's readers); a malformed one is a :class:`DecodeError`
    naming the file and how far it was read, not the reader's own exception."""
    n = 0
    try:
        for msg in can.LogReader(str(path)):
            yield msg
            n += 1
    except (ValueError, IndexError, KeyError, EOFError) as exc:  # what python-can's readers raise on bad input
        raise DecodeError(str(path), f"not a readable capture after {n} frames ({exc!r})") from exc


def load(cfg: BusConfig, period_s: float, duration_s: float | None) -> int:
    bus = open_bus(cfg)
    timing = BusTiming(float(cfg.bitrate), cfg.fd, float(cfg.data_bitrate))
    stop = _stopper(duration_s)
    busy, frames, t_end = 0.0, 0, time.monotonic() + period_s
    total_busy, total_frames, skipped = 0.0, 0, 0
    print(f"bus load ready: {cfg.describe()}, period {period_s * 1e3:.0f} ms", flush=True)
    try:
        while not stop.is_set():
            msg = bus.recv(max(0.0, min(0.1, t_end - time.monotonic())))
            if msg is not None and not msg.is_error_frame:
                try:
                    d = timing.duration_s(msg.arbitration_id, bytes(msg.data), msg.is_extended_id)
                except (ValueError, DecodeError):
                    skipped += 1  # a length the configured bus cannot carry (e.g. FD data on classic CAN)
                else:
                    busy, frames = busy + d, frames + 1
                    total_busy, total_frames = total_busy + d, total_frames + 1
            if time.monotonic() >= t_end:
                print(f"{time.strftime('%H:%M:%S')}  load {100 * busy / period_s:6.2f} %  {frames:6d} frames", flush=True)
                busy, frames, t_end = 0.0, 0, t_end + period_s
    finally:
        bus.shutdown()
        print(f"bus load stopped: {total_frames} frames, {total_busy * 1e3:.6f} ms on the wire, {skipped} not measurable",
              flush=True)
    return 0

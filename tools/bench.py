"""``opspace bench``: real-time figures, printed and written to JSON (never asserted in tests).

* ``core``: the compiled core against what it replaced, in one run - the coefficient set in C++
  and in the numpy oracle, lockstep in one process and as processes (and, given ``--baseline``,
  another checkout's), one cycle's frames against the period (tools/core_bench.py).
* ``transport``: udp_loopback's per-frame send cost and a two-process round trip, beside
  python-can's stock ``udp_multicast`` pinned the same way (loopback interface, TTL 0), in one run.
* ``plant``: the emulator's CPU per SYNC period and the highest SYNC rate it sustains in real time
  (every SYNC answered with all feedback frames before the next one, in >= 99 % of periods),
  drives enabled and the arm held (tools/plant_bench.py).
* ``stack``: the full stack in real time (classic CAN 1 Mbit/s at 500 Hz, CAN FD 1/5 Mbit/s at
  1 kHz, ``--duration`` each): deadline misses, SYNC period jitter, feedback latency, coefficient
  age, CPU per process and the hypervisor steal time during the run (from /proc/stat). Python
  canopen's own SYNC producer runs on the same bus in the same run (on an id the drives ignore)
  and one listener timestamps both SYNC streams, so their jitter is compared like for like.

Machine noise is part of the result: each stack figure comes with the steal time of its run, the
machine floor (an idle FIFO sleeper beside the stack and alone) and the host's speed (a fixed
workload's CPU time on each CPU, tools/host.py): a stalling host and a slow one both show.
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from bus import ids
from bus.transport.udp_loopback import BURST_MAGIC, UdpLoopbackBus, bswap32
from tools.host import cpu_ticks, describe, slowdown, steal_percent

REPO = Path(__file__).resolve().parents[1]
CANOPEN_SYNC_ID = 0x7E0  # not consumed by the emulated drives: counted as "not for us"


def pct(values, scale: float = 1.0) -> dict[str, float]:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0}
    q = np.percentile(v, [50, 99, 99.9])
    return {"p50": round(float(q[0]) * scale, 2), "p99": round(float(q[1]) * scale, 2),
            "p999": round(float(q[2]) * scale, 2), "max": round(float(v.max()) * scale, 2), "n": int(v.size)}


# --- CPU and steal sampling -----------------------------------------------------------------------

def _proc_ticks(pid: int) -> int | None:
    """User + system clock ticks of a process; None once it has exited."""
    try:
        st = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        return int(st[11]) + int(st[12])
    except OSError:
        return None


@dataclass
class CpuSampler:
    """CPU per named process and the machine's steal time over an interval. A process that
    exits within it (a crash, or a stack ending on a fault) is reported over the part it lived,
    up to the last :meth:`sample` that saw it (call that now and then); None if none did."""

    pids: dict[str, int] = field(default_factory=dict)
    _start: dict = field(default_factory=dict)
    _last: dict[str, tuple[float, int]] = field(default_factory=dict)  # name -> (monotonic s, ticks) last seen

    def start(self) -> None:
        now = time.monotonic()
        self._start = {"t": now, "steal": cpu_ticks(), "procs": {n: _proc_ticks(p) for n, p in self.pids.items()}}
        self._last = {n: (now, t) for n, t in self._start["procs"].items() if t is not None}

    def sample(self) -> None:
        now = time.monotonic()
        for n, p in self.pids.items():
            if n in self._last and (ticks := _proc_ticks(p)) is not None:
                self._last[n] = (now, ticks)

    def stop(self) -> dict:
        self.sample()
        t0 = self._start["t"]
        s0, c0 = self._start["steal"]
        s1, c1 = cpu_ticks()
        hz = os.sysconf("SC_CLK_TCK")
        cpu: dict[str, float | None] = {}
        for n in self.pids:
            a = self._start["procs"][n]
            seen_s, b = self._last.get(n, (t0, None))
            cpu[n] = None if a is None or b is None or seen_s <= t0 else round(100.0 * (b - a) / hz / (seen_s - t0), 1)
        return {"steal_percent": steal_percent((s0, c0), (s1, c1)), "cpu_percent_of_one_core": cpu}


def find_stack_pids() -> dict[str, int]:
    out = {}
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            cmd = open(f"/proc/{pid}/cmdline").read().split("\0")
        except OSError:
            continue
        if "tools.cli" in cmd:
            i = cmd.index("tools.cli") + 1
            if i < len(cmd) and cmd[i] in ("plant", "params", "servo", "record", "router"):
                out[cmd[i]] = int(pid)
    return out


# --- transport ------------------------------------------------------------------------------------

_PINNED_CODE = r'''
import socket, struct
from can.interfaces.udp_multicast import bus as umb
class Pinned(umb.GeneralPurposeUdpMulticastBus):
    """python-can's stock socket set-up, with the group joined on loopback and sends pinned to it,
    so nothing goes out of any other interface (the stock code joins on the default route)."""
    def _create_socket(self, family):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((self.group, self.port))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                        socket.inet_aton(self.group) + socket.inet_aton("127.0.0.1"))
        self.timestamp_nanosecond = False
        return sock
def open_pinned(group, port):
    original = umb.GeneralPurposeUdpMulticastBus
    umb.GeneralPurposeUdpMulticastBus = Pinned
    try:
        return umb.UdpMulticastBus(channel=group, port=port, hop_limit=0, fd=True)
    finally:
        umb.GeneralPurposeUdpMulticastBus = original
'''


def _open_kind(kind: str, group: str, port: int) -> can.BusABC:
    if kind == "udp_loopback":
        return UdpLoopbackBus(channel=f"{group}:{port}", fd=True)
    ns: dict = {}
    exec(_PINNED_CODE, ns)
    return ns["open_pinned"](group, port)


_ECHO_CODE = r'''
import sys, time, can
sys.path.insert(0, {repo!r})
from tools.bench import _open_kind
bus = _open_kind({kind!r}, {group!r}, {port})
print("echo ready", flush=True)
end = time.monotonic() + {seconds}
while time.monotonic() < end:
    m = bus.recv(0.2)
    if m is not None and m.arbitration_id == 0x123:
        bus.send(can.Message(arbitration_id=0x321, data=m.data, is_extended_id=False))
bus.shutdown()
'''


def bench_transport(frames: int = 20000, pings: int = 3000) -> dict:
    out = {}
    for i, kind in enumerate(("udp_loopback", "udp_multicast_pinned")):
        group, port = f"239.74.240.{i + 1}", 43200 + i
        tx = _open_kind(kind, group, port)
        rx = _open_kind(kind, group, port)
        msg = can.Message(arbitration_id=0x181, data=bytes(range(6)), is_extended_id=False)
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(frames):
            tx.send(msg)
        send_wall, send_cpu = (time.perf_counter() - t0) / frames, (time.process_time() - c0) / frames
        got, t0, c0 = 0, time.perf_counter(), time.process_time()
        while got < frames and rx.recv(0.5) is not None:
            got += 1
        recv_cpu = (time.process_time() - c0) / max(1, got)
        rx.shutdown()
        echo = subprocess.Popen([sys.executable, "-c", _ECHO_CODE.format(repo=str(REPO), kind=kind, group=group, port=port,
                                                                       seconds=30)], stdout=subprocess.PIPE, text=True)
        echo.stdout.readline()
        rtt = []
        for k in range(pings):
            t = time.perf_counter()
            tx.send(can.Message(arbitration_id=0x123, data=k.to_bytes(4, "little"), is_extended_id=False))
            while (m := tx.recv(0.5)) is not None and m.arbitration_id != 0x321:
                pass
            if m is not None:
                rtt.append(time.perf_counter() - t)
        echo.kill()
        echo.wait()
        tx.shutdown()
        out[kind] = {"send_us_per_frame": round(send_wall * 1e6, 2), "send_cpu_us_per_frame": round(send_cpu * 1e6, 2),
                     "recv_cpu_us_per_frame": round(recv_cpu * 1e6, 2), "received": got, "sent": frames,
                     "round_trip_us": pct(rtt, 1e6)}
    a, b = out["udp_loopback"], out["udp_multicast_pinned"]
    out["ratios"] = {"send_cpu": round(b["send_cpu_us_per_frame"] / max(a["send_cpu_us_per_frame"], 1e-9), 2),
                     "recv_cpu": round(b["recv_cpu_us_per_frame"] / max(a["recv_cpu_us_per_frame"], 1e-9), 2),
                     "round_trip_p50": round(b["round_trip_us"]["p50"] / a["round_trip_us"]["p50"], 2)}
    return out


# --- stack ----------------------------------------------------------------------------------------

def sync_only_filter(sync_ids: tuple[int, ...]) -> list[tuple[int, int, int, int]]:
    """Classic BPF for the listener's UDP socket: keep a single-frame datagram whose can_id is
    one of ``sync_ids`` and a burst whose first frame is the first of them (the pipelined servo's
    SYNC leads its burst); drop the rest (the emulator's feedback, heartbeats) in the kernel. The
    listener then wakes for the SYNCs only: at 1 kHz ~2 000 times a second instead of ~9 000,
    each a wake-up the FIFO senders paid for."""
    n = len(sync_ids)
    accept, drop = n + 5, n + 4
    prog = [(0x20, 0, 0, 8)]  # ld [8]: the can_id field of a frame, or a burst's magic
    for i, cid in enumerate(sync_ids):
        prog.append((0x15, accept - (i + 2), 0, bswap32(cid)))
    prog += [(0x15, 0, drop - (n + 2), BURST_MAGIC),  # not a burst: drop
             (0x20, 0, 0, 16),  # ld [16]: the burst's first frame
             (0x15, accept - (n + 4), 0, bswap32(sync_ids[0])),
             (0x06, 0, 0, 0), (0x06, 0, 0, 0xFFFFFFFF)]
    return prog


_LISTENER_CODE = r'''
import json, socket, struct, sys, time
from bus.transport.udp_loopback import attach_filter
group, port, seconds, out, program = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4], sys.argv[5]
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
attach_filter(s, [tuple(i) for i in json.loads(program)])  # SYNCs only (tools/bench.py sync_only_filter)
s.setsockopt(socket.SOL_SOCKET, 35, 1)  # SO_TIMESTAMPNS: the kernel's arrival time of each datagram
try:  # the listener runs at normal priority beside two FIFO loops: a deep queue, so a starved
    s.setsockopt(socket.SOL_SOCKET, 33, 8 << 20)  # SO_RCVBUFFORCE: the listener loses no SYNC
except OSError:
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
s.bind((group, port))
s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(group) + socket.inet_aton("127.0.0.1"))
times = {}
print("listener ready", flush=True)
if not sys.stdin.readline():  # "go": the window starts (what queued before it is dropped); EOF: no run
    sys.exit(0)
s.setblocking(False)
try:
    while True:
        s.recv(80)
except BlockingIOError:
    pass
s.settimeout(0.5)
end = time.monotonic() + seconds
while time.monotonic() < end:
    try:
        data, anc, _, _ = s.recvmsg(80, socket.CMSG_SPACE(16))
    except socket.timeout:
        continue
    can_id, length = struct.unpack_from("<IB", data)
    if can_id == 0xFFFFFFFF and len(data) > 13:  # a burst (bus/transport/udp_loopback.py): a SYNC is its first frame
        can_id, length = struct.unpack_from("<IB", data, 8)
    if length == 0 and can_id in (0x080, {canopen_id}):
        for level, kind, value in anc:
            if level == socket.SOL_SOCKET and kind == 35:
                sec, nsec = struct.unpack("=qq", value[:16])
                times.setdefault(str(can_id), []).append(sec + nsec * 1e-9)
sys.stdin.readline()  # written once the stack has stopped (a line or EOF): see _PROBE_CODE
json.dump(times, open(out, "w"))
'''

_PRODUCER_CODE = r'''
import sys, time, can, canopen
channel, period, seconds = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
# normal scheduling, as a canopen user runs it (its cyclic send thread is busy enough that
# SCHED_FIFO would starve the stack on two cores). canopen's Network on a bus it did not open:
# no Notifier thread, since a SYNC producer reads nothing (connect() starts one, and it took
# ~10 % of a core receiving the stack's 3-4 datagrams a millisecond)
bus = can.Bus(interface="udp_loopback", channel=channel, fd=True)
net = canopen.Network(bus)
net.sync.cob_id = {canopen_id}
print("producer ready", flush=True)
if not sys.stdin.readline():  # "go"; EOF: the stack never ran
    bus.shutdown()
    sys.exit(0)
net.sync.start(period)
time.sleep(seconds)
net.sync.stop()
bus.shutdown()
'''


_PROBE_CODE = r'''
import json, os, sys, time
# cyclictest in miniature: a thread that only sleeps to absolute deadlines, at the servo's
# rate and priority, beside the stack. Its lateness is the machine's own floor (hypervisor
# steal, kernel work): what no loop on this machine can do better than. Optionally pinned to
# one CPU at another priority (the stall probes: what that CPU alone went through).
period, seconds, out = float(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
cpu = int(sys.argv[4]) if len(sys.argv) > 4 else None
priority = int(sys.argv[5]) if len(sys.argv) > 5 else 60
if cpu is not None:
    os.sched_setaffinity(0, {cpu})
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    fifo = True
except OSError:
    fifo = False
print("probe ready", flush=True)
if not sys.stdin.readline():  # "go"; EOF: the stack never ran
    sys.exit(0)
late = []
t0 = time.monotonic() + 0.01
for k in range(int(seconds / period)):
    t = t0 + k * period
    d = t - time.monotonic()
    if d > 0:
        time.sleep(d)
    late.append(time.monotonic() - t)
# the write at normal priority, and once the stack has stopped (told by a line or EOF):
# serialising a minute of wake-ups takes 40-80 ms of CPU. At FIFO 99 on both CPUs at once it
# held the stack off them past the drives' 50 ms SYNC watchdog (faults 57 s into 60 s runs); at
# normal priority while the stack still ran, three probes and the listener were a burst of
# normal load beside a FIFO load near two whole CPUs, which the kernel's fair server answers by
# stopping a FIFO task for up to 50 ms (a 1 kHz run faulted 1.6 s after the window's end)
os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
sys.stdin.readline()
json.dump({"fifo": fifo, "cpu": cpu, "priority": priority, "t0_s": t0, "period_s": period, "late_s": late,
           "written_at_policy": os.sched_getscheduler(0)}, open(out, "w"))
'''


def _probe_summary(path: Path, period: float) -> dict:
    if not path.exists():
        return {}
    d = json.loads(path.read_text())
    late = np.asarray(d["late_s"])
    n = max(1, late.size)
    return {"fifo": d["fifo"], "wakeups": int(late.size), "lateness_us": pct(late, 1e6),
            "late_over_half_period_percent": round(100.0 * float((late > 0.5 * period).sum()) / n, 3),
            "late_over_1ms_percent": round(100.0 * float((late > 1e-3).sum()) / n, 3)}


def overlapping(starts_s: np.ndarray, ends_s: np.ndarray, stall_starts_s: np.ndarray,
                stall_ends_s: np.ndarray) -> np.ndarray:
    """For each interval [start, end]: does any stall interval overlap it? (Stalls sorted by start.)"""
    if stall_starts_s.size == 0:
        return np.zeros(starts_s.size, dtype=bool)
    reach = np.maximum.accumulate(stall_ends_s)  # the latest end among the stalls begun so far
    last = np.searchsorted(stall_starts_s, ends_s, side="right") - 1  # the last stall begun by the end
    return (last >= 0) & (reach[np.clip(last, 0, None)] >= starts_s)


STALL_PROBE_PRIORITY = 99  # above everything of ours: what such a probe waits for is the kernel's or the VM's
# every 5 ms, not at the servo's rate: at 1 kHz the two probes (FIFO 99, preempting the loops
# every millisecond) put 7-10 points of a core on the servo's CPU share and raised its misses
# (interleaved 20 s runs on 2026-12-20, eight with them and twelve without: docs/notebook).
# A stall longer than the period always shows; a shorter one when a wake-up falls in it, which
# samples the misses and the cycles "in a stall" alike
STALL_PROBE_PERIOD_S = 0.005
STALL_FRACTIONS = (0.1, 0.2, 0.5)  # a probe this many periods late: a stall (0.5 as in the machine floor)


def _miss_attribution(run_dir: Path, probe_paths: list[Path], span: dict, period_s: float) -> dict:
    """How the missed and skipped deadlines of the window line up with the machine's own stalls.

    A stall probe (one per CPU, pinned, at FIFO 99, sleeping to absolute deadlines every
    ``STALL_PROBE_PERIOD_S`` and doing nothing else) late by more than a threshold marks a
    stall: nothing of ours can delay such a probe, so what it waits for is the kernel's or the
    VM's (a vCPU held by the host). Either CPU's counts, since the servo waits for the emulator's answer. A cycle is in a
    stall when one overlaps its span (its scheduled wake-up to one period after its SYNC
    deadline; a skip's, the whole gap). Per threshold: the misses and skips in a stall, beside
    the share of all the window's cycles in one - misses far more often in a stall than cycles
    in general are the machine's; misses outside every stall are the stack's own."""
    window = _window_cycles(run_dir, span)
    try:
        probes = [json.loads(p.read_text()) for p in probe_paths]
    except (OSError, ValueError):
        return {}
    if window is None or not probes or any("t0_s" not in p for p in probes):
        return {}
    if not all(p.get("fifo") for p in probes):  # at normal priority the stack itself delays them
        return {"skipped": "the stall probes could not run at SCHED_FIFO (not permitted)"}
    t_in, missed_mask, lead, _ = window
    missed = t_in[missed_mask]
    gap = np.flatnonzero(np.diff(t_in) > 1.5 * period_s)  # deadlines skipped after cycle i
    # every probe's wake-ups, one list: when each was due, and how late it woke
    late = np.concatenate([np.asarray(p["late_s"], float) for p in probes])
    sched = np.concatenate([p["t0_s"] + p["period_s"] * np.arange(len(p["late_s"])) for p in probes])
    order = np.argsort(sched, kind="stable")
    late, sched = late[order], sched[order]
    by_stall = []
    for fraction in STALL_FRACTIONS:
        stalled = late > fraction * period_s
        st_start, st_end = sched[stalled], sched[stalled] + late[stalled]
        cycles_in = overlapping(t_in, t_in + lead + period_s, st_start, st_end)
        by_stall.append({
            "stall_over_us": round(fraction * period_s * 1e6, 1), "probe_stalls": int(st_start.size),
            "misses_in_a_stall": int(overlapping(missed, missed + lead + period_s, st_start, st_end).sum()),
            "skips_in_a_stall": int(overlapping(t_in[gap], t_in[gap + 1] + lead, st_start, st_end).sum()),
            "cycles_in_a_stall_percent": round(100.0 * float(cycles_in.mean()), 2) if t_in.size else 0.0})
    return {"probes": len(probes), "cycles": int(t_in.size), "misses": int(missed.size), "skips": int(gap.size),
            "by_stall": by_stall}


SLOW_CPU_FACTOR = 1.5  # a cycle on this much more CPU time than the run's median is "slow"


def cpu_attribution(cpu_s: np.ndarray, missed: np.ndarray, factor: float = SLOW_CPU_FACTOR) -> dict:
    """How the misses line up with the cycles that took more CPU time than usual.

    The servo's cycle does about the same work every cycle in a run (a cycle taking in a
    coefficient set ~1.3x the median, measured), so a cycle whose own CPU time - not its wall
    time: preemption is not in it - is ``factor`` times the median ran the same code slower: the
    host's contention for the core, its caches or its clock, which no stall probe sees. A miss
    counts when its cycle or the one before was that slow (the one before makes this one start
    late). Cycles without a CPU time (an older servo) are left out."""
    ok = np.isfinite(cpu_s)
    if not ok.any():
        return {}
    med = float(np.median(cpu_s[ok]))
    slow = ok & (cpu_s > factor * med)
    either = slow | np.concatenate([[False], slow[:-1]])
    return {"median_cpu_us": round(med * 1e6, 1), "factor": factor,
            "slow_cycles_percent": round(100.0 * float(slow.sum()) / int(ok.sum()), 2),
            "misses": int(missed.sum()), "misses_on_a_slow_cycle": int((missed & either).sum()),
            "cycles_on_a_slow_cycle_percent": round(100.0 * float(either[ok].mean()), 2)}


def _jitter(times: list[float], period: float) -> dict:
    t = np.asarray(times)
    if t.size < 3:
        return {"n": int(t.size)}
    d = np.diff(t)
    return {"period_us": pct(d, 1e6), "abs_jitter_us": pct(np.abs(d - period), 1e6), "n": int(t.size)}


# a CPU-bound Python thread in the servo process, started as its interpreter starts (the servo's
# own Python - planning, zenoh, records - is never this busy): the cycle runs in the core's thread,
# which never takes the GIL, so its wake-ups should not notice
_BUSY_PYTHON = """import threading

def _busy():
    x = 0
    while True:
        for i in range(10000):
            x += i * i
        x = 0

if b"servo" in open("/proc/self/cmdline", "rb").read().split(b"\\0"):
    threading.Thread(target=_busy, daemon=True, name="busy-python").start()
"""
STACK_CONFIGS = {"classic-500": (500.0, {"fd": False, "bitrate": 1_000_000}),
                 "fd-1000": (1000.0, {"fd": True, "bitrate": 1_000_000, "data_bitrate": 5_000_000}),
                 "fd-1000-busy-python": (1000.0, {"fd": True, "bitrate": 1_000_000, "data_bitrate": 5_000_000})}


def bench_stack(config: str, duration_s: float, out_dir: Path) -> dict:
    """One real-time run of benchmarks/stack.toml with the named bus configuration (and, for
    ``*-busy-python``, a CPU-bound Python thread in the servo process)."""
    from tools.runner import RunRequest, run_scenario
    rate, bus = STACK_CONFIGS[config]
    channel = f"239.74.242.{1 if config.startswith('classic') else 2}:{43400 + (0 if config.startswith('classic') else 1)}"
    group, port = channel.split(":")
    times_file = out_dir / f"sync-times-{config}.json"
    probe_file = out_dir / f"probe-{config}.json"
    cpus = sorted(os.sched_getaffinity(0))
    stall_files = [out_dir / f"stall-probe-{config}-cpu{c}.json" for c in cpus]
    for stale in (times_file, probe_file, *stall_files):  # never report a previous run's figures
        stale.unlink(missing_ok=True)
    scenario = out_dir / f"stack-{config}.toml"
    text = (REPO / "benchmarks" / "stack.toml").read_text()
    scenario.write_text(text.replace("revolutions = 14.0", f"revolutions = {max(1.0, round(duration_s / 4.0))}"))
    # the floor with none of the stack running: the same probe alone, before it starts
    alone_file = out_dir / f"probe-alone-{config}.json"
    alone_file.unlink(missing_ok=True)
    subprocess.run([sys.executable, "-c", _PROBE_CODE, repr(1.0 / rate), str(min(15.0, max(4.0, duration_s / 4))),
                    str(alone_file)], input="go\n", text=True, stdout=subprocess.DEVNULL, check=False,
                   timeout=duration_s + 60)
    overrides = {"mode": "realtime", "servo_rate_hz": rate, "coefficient_delay_cycles": 8,
                 "bus": {"interface": "udp_loopback", "channel": channel, **bus}}
    sampler = CpuSampler()
    cpu: dict = {}
    window = max(4.0, duration_s - 4.0)
    helpers: list[subprocess.Popen] = []

    # listener, canopen's SYNC producer and the probes start (interpreters, imports, sockets) before
    # the stack and wait for "go": three interpreters starting beside the two FIFO loops made runs
    # fault ~2 s in (a loop stalled 40-55 ms: the kernel's RT bandwidth limit making room for them)
    stall_probes = [(_PROBE_CODE, [repr(STALL_PROBE_PERIOD_S), str(window), str(f), str(c), str(STALL_PROBE_PRIORITY)])
                    for c, f in zip(cpus, stall_files)]
    listen = json.dumps(sync_only_filter((ids.SYNC_ID, CANOPEN_SYNC_ID)))
    for code, args in ((_LISTENER_CODE.replace("{canopen_id}", str(CANOPEN_SYNC_ID)), [group, port, str(window), str(times_file), listen]),
                       (_PRODUCER_CODE.replace("{canopen_id}", str(CANOPEN_SYNC_ID)), [channel, repr(1.0 / rate), str(window)]),
                       (_PROBE_CODE, [repr(1.0 / rate), str(window), str(probe_file)]), *stall_probes):
        h = subprocess.Popen([sys.executable, "-c", code, *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        h.stdout.readline()
        helpers.append(h)
    producer = helpers[1]
    stall_pids = {f"stall_probe_cpu{c}": h.pid for c, h in zip(cpus, helpers[-len(stall_probes):])}
    span: dict[str, float] = {}  # the measurement window, monotonic clock

    def watch() -> None:
        # once the servo runs: the helpers measure for a window, CPU is sampled over it
        for _ in range(1200):
            if "servo" in find_stack_pids():
                break
            time.sleep(0.1)
        time.sleep(2.0)
        for h in helpers:
            h.stdin.write("go\n")
            h.stdin.flush()
        span["start"] = time.monotonic()
        # every process of the run: the stack's FIFO levels, and at normal priority the runner
        # (this process: supervisor and telemetry collector), canopen's producer and the listener
        sampler.pids = {**find_stack_pids(), "canopen_sync": producer.pid, "listener": helpers[0].pid,
                        "floor_probe": helpers[2].pid, "runner": os.getpid(), **stall_pids}
        sampler.start()
        end = span["start"] + window
        while (left := end - time.monotonic()) > 0:  # a process that ends early keeps its share until then
            time.sleep(min(0.5, left))
            sampler.sample()
        span["end"] = time.monotonic()
        cpu.update(sampler.stop())

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    saved_path = os.environ.get("PYTHONPATH")
    if config.endswith("-busy-python"):  # the stack's processes inherit it; only the servo starts the thread
        site = out_dir / "busy-python"
        site.mkdir(parents=True, exist_ok=True)
        (site / "sitecustomize.py").write_text(_BUSY_PYTHON)
        os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(site), saved_path) if p)
    try:
        report, _ = run_scenario(RunRequest(scenario, None, overrides, out_dir / config, echo=False,
                                            timeout_s=duration_s * 4 + 120))
    finally:
        if saved_path is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = saved_path
    watcher.join(window + 30)
    for h in helpers:  # EOF: the stack has stopped, write (or, still waiting for "go", exit)
        h.stdin.close()
    for h in helpers:
        h.wait(30)
    times = json.loads(times_file.read_text()) if times_file.exists() else {}
    t = report["timing"]
    wall = report["wallclock"]
    ours = _jitter(times.get(str(0x080), []), 1.0 / rate)
    theirs = _jitter(times.get(str(CANOPEN_SYNC_ID), []), 1.0 / rate)
    cycles = report["counters"]["servo"].get("cycles", 0)
    out = {
        "config": config, "servo_rate_hz": rate, "bus": bus, "ok": report["ok"], "cycles": cycles,
        "deadline_misses": t.get("deadline_misses"), "skipped_cycles": t.get("skipped_cycles"),
        **_miss_percents(t.get("deadline_misses") or 0, t.get("skipped_cycles") or 0, cycles),
        "feedback_incomplete": t.get("feedback_incomplete"),
        "sync_period_us": t.get("servo_period_us"), "wakeup_lateness_us": t.get("wakeup_lateness_us"),
        "feedback_latency_us": wall.get("feedback_latency_us"), "command_latency_us": wall.get("command_latency_us"),
        "coefficient_age_ms": t.get("coefficient_age_ms"), "bus_load": t.get("bus_load"),
        # SYNC intervals as timestamped by the kernel at a listener socket (send + loopback jitter)
        "sync_jitter_listener": {"opspace": ours, "canopen_sync_producer": theirs},
        # the same rate and priority with no work at all: the machine's floor during this run
        "machine_floor_probe": _probe_summary(probe_file, 1.0 / rate),
        # ... and with nothing of ours running (measured just before the stack started)
        "machine_floor_alone": _probe_summary(alone_file, 1.0 / rate),
        # ... and the host's speed (a fixed workload's CPU time just before the stack started and
        # just after it stopped, each CPU) and its steal over the run: the run's own look at it
        "host": wall.get("host"),
        "coefficient_latency_ms": _coefficient_chain(out_dir / config),
        # the deadlines of the measurement window alone (the floors, jitter and CPU are over it too)
        "in_window": _window_misses(out_dir / config, span, 1.0 / rate),
        # ... and how many of those fell in a stall of a CPU (its FIFO 99 stall probe late)
        "miss_attribution": _miss_attribution(out_dir / config, stall_files, span, 1.0 / rate),
        # ... and on a cycle that ran on far more CPU time than the median (the host slower)
        "miss_cpu_attribution": _window_cpu_attribution(out_dir / config, span),
        # how often each loop blocked and woke, and was preempted, per cycle (a count: what a
        # change in the loops' waits does, whatever the host's speed that day)
        "switches_per_cycle": _switches(out_dir / config),
        **cpu,
    }
    if "abs_jitter_us" in ours and "abs_jitter_us" in theirs:
        out["canopen_vs_opspace_jitter_ratio"] = {k: round(theirs["abs_jitter_us"][k] / max(ours["abs_jitter_us"][k], 1e-9), 2)
                                                  for k in ("p50", "p99", "p999")}
    out["errors"] = {s["name"]: s["pos_err_mm"] for s in report["segments"] if not s.get("missing")}
    out["target"] = _target_verdict(out)
    return out


def _switches(run_dir: Path) -> dict[str, dict | None]:
    """The servo's and the emulator's context switches per cycle (servo-result.json, plant-status.json)."""
    out = {}
    for name, file, key in (("servo", "servo-result.json", "switches_per_cycle"), ("plant", "plant-status.json", "switches_per_sync")):
        try:
            out[name] = json.loads((run_dir / file).read_text()).get(key)
        except (OSError, ValueError):
            out[name] = None
    return out


TARGET_MISS_PERCENT = 0.1  # issue 4: at most this many deadline misses, in both configurations


def _target_verdict(r: dict) -> dict:
    """The issue's target for this run, and whether the machine itself allowed it: an idle FIFO
    sleeper at the same rate late by more than half a period more often than the target (the
    floor, beside the stack and alone) says the VM's stalls alone exceed it, whatever runs; and
    how much slower than the reference machine in its fast state the host ran the fixed workload before
    and after the stack (``host_slowdown``; a host can be slow without stalling)."""
    floors = {k: (r.get(k) or {}).get("late_over_half_period_percent") for k in ("machine_floor_probe", "machine_floor_alone")}
    return {"miss_percent_max": TARGET_MISS_PERCENT, "met": bool(r["ok"]) and r["miss_percent"] <= TARGET_MISS_PERCENT,
            "ran_to_the_end": bool(r["ok"]),
            "floor_over_target": {k: v is not None and v > TARGET_MISS_PERCENT for k, v in floors.items()},
            "host_slowdown": slowdown(r["host"]) if r.get("host") else None}


def _window_cycles(run_dir: Path, span: dict) -> tuple[np.ndarray, np.ndarray, float, np.ndarray] | None:
    """The servo's cycles between ``span["start"]`` and ``span["end"]`` (``timing.npz``): their
    scheduled wake-ups (monotonic s), whether each missed its deadline, the servo's lead, and
    each cycle's CPU time (NaN from a servo that did not record it); None without a window or a
    real-time servo result."""
    try:
        res = json.loads((run_dir / "servo-result.json").read_text())
        tim = np.load(run_dir / "timing.npz")
        t0 = res["t0_monotonic_s"]
    except (OSError, ValueError, KeyError):
        return None
    if t0 is None or "start" not in span:
        return None
    t = t0 + tim["scheduled_s"]
    inside = (t >= span["start"]) & (t <= span.get("end", math.inf))
    cpu = tim["cpu_s"][inside] if "cpu_s" in tim.files else np.full(int(inside.sum()), np.nan)
    return t[inside], tim["deadline_missed"][inside] > 0, res.get("lead_s", 0.0), cpu


def _window_misses(run_dir: Path, span: dict, period_s: float) -> dict:
    """Late and skipped deadlines between ``span["start"]`` and ``span["end"]``, from the servo's
    per-cycle timing (``timing.npz``; skipped deadlines are the gaps between recorded cycles)."""
    window = _window_cycles(run_dir, span)
    if window is None or window[0].size == 0:
        return {}
    t_in, missed, _, _ = window
    cycles = int(t_in.size)
    late = int(missed.sum())
    gaps = np.round(np.diff(t_in) / period_s) - 1
    skipped = int(np.clip(gaps, 0, None).sum())
    return {"cycles": cycles, "deadline_misses": late, "skipped": skipped, **_miss_percents(late, skipped, cycles)}


def _window_cpu_attribution(run_dir: Path, span: dict) -> dict:
    window = _window_cycles(run_dir, span)
    return {} if window is None else cpu_attribution(window[3], window[1])


def _miss_percents(late: int, skipped: int, cycles: int) -> dict[str, float]:
    """Late cycles of those run, and every deadline without its commands on time (late cycles
    and the deadlines skipped) of all deadlines."""
    return {"miss_percent": round(100.0 * late / max(1, cycles), 3),
            "missed_or_skipped_percent": round(100.0 * (late + skipped) / max(1, cycles + skipped), 3)}


def _coefficient_chain(run_dir: Path) -> dict:
    """Where a coefficient set's age goes (real time, from the levels' result files): one
    evaluation, the joint state's SYNC -> published, -> arrived at the servo, -> first used."""
    out: dict = {}
    for name, keys in (("params-result.json", ("evaluation_ms", "published_after_sync_ms")),
                       ("servo-result.json", ("arrived", "used"))):
        try:
            d = json.loads((run_dir / name).read_text())
        except (OSError, ValueError):
            continue
        src = d if name.startswith("params") else (d.get("coefficients") or {}).get("latency_ms") or {}
        out.update({k: src.get(k) for k in keys})
    return out


def machine() -> dict:
    return {"python": platform.python_version(), "cores": os.cpu_count(), "kernel": platform.release(),
            "sched_rt_runtime_us": Path("/proc/sys/kernel/sched_rt_runtime_us").read_text().strip()}


def run(which: list[str], out_dir: Path, duration_s: float, recorder_run_s: float = 600.0,
        baseline: Path | None = None) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    results: dict = {"schema": "opspace.bench/1", "machine": machine(), "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    if "bus" in which:
        results["bus"] = bus_rates()
        _print_bus(results["bus"])
    if "core" in which:
        from tools.core_bench import bench_core, print_core
        results["core"] = bench_core(out_dir, baseline)
        print_core(results["core"])
    if "transport" in which:
        results["transport"] = bench_transport()
        _print_transport(results["transport"])
    if "plant" in which:
        from tools.plant_bench import bench_plant
        results["plant"] = bench_plant()
        _print_plant(results["plant"])
    if "stack" in which:
        results["stack"] = {}
        for config in STACK_CONFIGS:
            results["stack"][config] = r = bench_stack(config, duration_s, out_dir)
            _print_stack(r)
        _print_busy_python(results["stack"]["fd-1000"], results["stack"]["fd-1000-busy-python"])
    if "analysis" in which:
        from tools.analysis.bench import bench_analysis
        results["analysis"] = bench_analysis()
        print(f"analysis: two-link workspace average (converged grid) in {results['analysis']['seconds']:.2f} s")
    if "recorder" in which:
        from tools.recorder_bench import bench_recorder
        results["recorder"] = r = bench_recorder(out_dir, recorder_run_s)
        print(f"recorder: {r['run_s']:.0f} s at {r['rate_hz']:.0f} Hz ({r['total_rows_in_file']} rows, {r['file_mb']} MB file): "
              f"peak RSS {r['recorder_peak_rss_mb']} MB (idle {r['recorder_idle_rss_mb']} MB, target < {r['target_mb']} MB); "
              f"rows sent {r['rows_sent']} -> in file {r['rows_in_file']}")
    path = out_dir / "bench.json"
    path.write_text(json.dumps(results, indent=1))
    print(f"bench: figures written to {path}")
    return results


BUSES = {"classic 1 Mbit/s": (1_000_000, False, 1_000_000), "CAN FD 1/5 Mbit/s": (1_000_000, True, 5_000_000)}


def bus_rates() -> dict:
    """Each packaged arm's highest servo rate on each bus: one cycle's frames (SYNC, an RPDO and a
    TPDO per drive, the F/T sensor's two; with the drives' velocity TPDO too) on the wire, with
    bit stuffing (bus/budget.py: the rule opspace run refuses a rate by). A property of the
    protocol, not of this machine."""
    from bus.budget import cycle_wire_s
    from bus.timing import BusTiming
    from robots.package import load_package, package_dir, packaged
    out: dict = {}
    for name in packaged():
        n = load_package(package_dir(name)).nq
        out[name] = {"drives": n}
        for bus, (bitrate, fd, data_bitrate) in BUSES.items():
            timing = BusTiming(float(bitrate), fd, float(data_bitrate))
            out[name][bus] = {k: int(1.0 / cycle_wire_s(timing, n, velocity)) for k, velocity in
                              (("highest_hz", False), ("highest_hz_with_drive_velocity", True))}
    return out


def _print_bus(r: dict) -> None:
    for name, v in r.items():
        rates = ", ".join(f"{bus} {x['highest_hz']} Hz ({x['highest_hz_with_drive_velocity']} with the drives' velocity)"
                          for bus, x in v.items() if bus != "drives")
        print(f"bus: {name} ({v['drives']} drives): at most {rates}")


def _print_transport(r: dict) -> None:
    print("transport (per frame; round trip = two processes, ping-pong):")
    for kind in ("udp_loopback", "udp_multicast_pinned"):
        v = r[kind]
        print(f"  {kind:22s} send {v['send_cpu_us_per_frame']:6.2f} us CPU, receive {v['recv_cpu_us_per_frame']:6.2f} us CPU, "
              f"round trip p50 {v['round_trip_us']['p50']:.0f} p99 {v['round_trip_us']['p99']:.0f} us")
    print(f"  stock/udp_loopback ratios: {r['ratios']}")


def _print_plant(r: dict) -> None:
    print("emulator (real time, CAN FD 1/5 Mbit/s, the servo's master holding the arm):")
    for rate, v in r["rates"].items():
        print(f"  {rate:>5} Hz: {v['cpu_us_per_sync']} us CPU per SYNC ({v['cpu_percent']} % of a core), "
              f"complete feedback {100 * v['complete_fraction']:.2f} %, last frame p50 {v['last_feedback_us'].get('p50')} us, "
              f"drives enabled {100 * v['drives_enabled_fraction']:.1f} %, held within {v['held_within_deg']} deg, "
              f"steal {v['steal_percent']} %")
    print(f"  highest sustained SYNC rate: {r['highest_sustained_sync_rate_hz']} Hz")
    print("  node logic in-process (no transport; tools/node_bench.py), CPU per SYNC:")
    for rate, v in r["node_in_process"].items():
        print(f"  {rate:>5} Hz: free {v['free']['cpu_us_per_sync']} us, pressing a plane {v['contact']['cpu_us_per_sync']} us "
              f"({v['contact']['contact_force_N']} N); free, paced at the rate (asleep between SYNCs, as in real time) "
              f"{v['free_paced']['cpu_us_per_sync']} us")


def _print_busy_python(quiet: dict, busy: dict) -> None:
    def row(r: dict) -> str:
        lat, age = r["wakeup_lateness_us"] or {}, r["coefficient_age_ms"] or {}
        return (f"lateness p50/p99/p99.9 {lat.get('p50')}/{lat.get('p99')}/{lat.get('p999')} us, misses "
                f"{r['miss_percent']} %, coefficient age p99 {age.get('p99')} ms, servo CPU "
                f"{(r.get('cpu_percent_of_one_core') or {}).get('servo')} %")
    print("a CPU-bound Python thread in the servo process (1 kHz, CAN FD):")
    print(f"  without: {row(quiet)}")
    print(f"  with:    {row(busy)}")


def _print_stack(r: dict) -> None:
    p, lat = r["sync_period_us"] or {}, r["wakeup_lateness_us"] or {}
    print(f"stack {r['config']} ({r['servo_rate_hz']:.0f} Hz, {r['cycles']} cycles): misses {r['deadline_misses']} "
          f"({r['miss_percent']} %), skipped {r['skipped_cycles']} (together {r['missed_or_skipped_percent']} % of the "
          f"deadlines), period p50/p99/p99.9 "
          f"{p.get('p50')}/{p.get('p99')}/{p.get('p999')} us, lateness p99 {lat.get('p99')} us")
    print(f"  feedback latency {r['feedback_latency_us']}, coefficient age {r['coefficient_age_ms']} ms")
    print(f"  CPU {r.get('cpu_percent_of_one_core')}, steal {r.get('steal_percent')} %")
    print(f"  context switches per cycle (voluntary: wake-ups; involuntary: preemptions) {r.get('switches_per_cycle')}")
    w = r.get("in_window") or {}
    if w:
        print(f"  in the measurement window ({w['cycles']} cycles): misses {w['deadline_misses']} ({w['miss_percent']} %), "
              f"skipped {w['skipped']} (together {w['missed_or_skipped_percent']} %)")
    if (a := r.get("miss_attribution")) and "skipped" in a:
        print(f"  misses in a stall of the machine: not measured, {a['skipped']}")
    elif a:
        print(f"  misses and skips in a stall of the machine (a CPU's FIFO 99 probe late by more than X, "
              f"{a['probes']} CPUs), of the window's {a['misses']} misses and {a['skips']} skips:")
        for b in a["by_stall"]:
            print(f"    X = {b['stall_over_us']:6.1f} us ({b['probe_stalls']} such wake-ups): misses {b['misses_in_a_stall']}, "
                  f"skips {b['skips_in_a_stall']}; of all its cycles {b['cycles_in_a_stall_percent']} % in a stall")
    if c := r.get("miss_cpu_attribution"):
        print(f"  misses on a cycle (or after one) whose CPU time was over {c['factor']}x the median {c['median_cpu_us']} us: "
              f"{c['misses_on_a_slow_cycle']} of {c['misses']}; such cycles {c['slow_cycles_percent']} % of all, "
              f"{c['cycles_on_a_slow_cycle_percent']} % on or after one")
    for key, where in (("machine_floor_probe", "beside the stack"), ("machine_floor_alone", "with the stack not running")):
        if fl := r.get(key):  # an idle FIFO sleeper at the servo's rate
            print(f"  machine floor {where}: lateness {fl['lateness_us']} us, late > half a period "
                  f"{fl['late_over_half_period_percent']} % of wake-ups, > 1 ms {fl['late_over_1ms_percent']} %")
    if r.get("host"):
        print(f"  {describe(r['host'])}")
    chain = r.get("coefficient_latency_ms") or {}
    if chain:
        print("  coefficient latency p50 / p99 ms: " + ", ".join(
            f"{k} {v.get('p50')} / {v.get('p99')}" for k, v in chain.items() if v))
    v = r["target"]
    floor = [where for key, where in (("machine_floor_probe", "beside the stack"), ("machine_floor_alone", "alone"))
             if v["floor_over_target"][key]]
    print(f"  target <= {v['miss_percent_max']} % misses: {'met' if v['met'] else 'NOT met'}"
          + ("" if v["ran_to_the_end"] else " (the run ended in a fault)")
          + (f"; the machine floor {' and '.join(floor)} is over the target itself" if floor else "")
          + (f"; the host ran at {' / '.join(str(x) for x in v['host_slowdown'].values())}x "
             f"({' / '.join(v['host_slowdown'])}) the reference machine's fast state" if v.get("host_slowdown") else ""))
    print(f"  SYNC jitter at a listener: opspace {r['sync_jitter_listener']['opspace'].get('abs_jitter_us')}, "
          f"canopen {r['sync_jitter_listener']['canopen_sync_producer'].get('abs_jitter_us')}; "
          f"canopen/opspace {r.get('canopen_vs_opspace_jitter_ratio')}")

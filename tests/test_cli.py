"""The ``opspace`` command line: every subcommand's help, and bad values named with what is allowed.

Parsing and configuration resolution are pure, so these run ``tools.cli.main`` in-process; a bad
value must stop the command before it opens a bus, a zenoh session or a process.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
import sys
from pathlib import Path

import pytest

from tools.cli import build_parser, main

from tests.harness import REPO


def subcommands(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out.append((*prefix, name))
                out += subcommands(sub, (*prefix, name))
    return out


ALL = subcommands(build_parser())


def run(capsys, *argv: str) -> tuple[int, str]:
    with pytest.raises(SystemExit) as info:
        main(list(argv))
    captured = capsys.readouterr()
    return int(info.value.code or 0), captured.out + captured.err


def test_the_console_script_lists_every_subcommand():
    r = subprocess.run([sys.executable, "-m", "tools.cli", "--help"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    for name in ("plant", "params", "servo", "router", "run", "up", "record", "stats", "task", "bench", "bus", "analyze",
                 "campaign"):
        assert name in r.stdout, name


def test_version_is_the_installed_package_s():
    from importlib.metadata import version
    done = subprocess.run([str(Path(sys.executable).parent / "opspace"), "--version"], capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.strip() == f"opspace-hil {version('opspace-hil')}", done


@pytest.mark.parametrize("argv", ALL, ids=" ".join)
def test_every_subcommand_has_help(capsys, argv):
    code, text = run(capsys, *argv, "--help")
    assert code == 0
    assert text.startswith("usage: opspace " + " ".join(argv))


PROCESS_COMMANDS = [a for a in ALL if a[0] in ("plant", "params", "servo", "record") or a[:2] in
                    (("bus", "dump"), ("bus", "load"))]


@pytest.mark.parametrize("argv", PROCESS_COMMANDS, ids=" ".join)
@pytest.mark.parametrize("option, value, message", [
    ("--can-interface", "nocan", "--can-interface: 'nocan' is not a python-can interface; allowed: "),
    ("--bitrate", "-5", "--bitrate"),
    ("--bitrate", "fast", "--bitrate"),
    ("--data-bitrate", "99000000", "--data-bitrate"),
])
def test_bad_bus_options_are_named(capsys, argv, option, value, message):
    code, text = run(capsys, *argv, option, value)
    assert code == 2
    assert message in text


def test_bad_channel_for_the_interface(capsys):
    code, text = run(capsys, "plant", "--can-interface", "udp_loopback", "--can-channel", "10.0.0.1:5000")
    assert code == 2 and "--can-channel" in text
    code, text = run(capsys, "plant", "--can-interface", "socketcan", "--can-channel", "not a name!")
    assert code == 2 and "--can-channel: 'not a name!' is not a network interface name" in text


def test_broken_config_files_are_reported_with_where(capsys, tmp_path: Path):
    broken = tmp_path / "broken.toml"
    broken.write_text("[bus\ninterface = 1\n")
    code, text = run(capsys, "plant", "--config", str(broken))
    assert code == 2 and str(broken) in text
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[bus]\nbitrat = 500000\n")
    code, text = run(capsys, "servo", "--config", str(unknown))
    assert code == 2 and "bitrat" in text
    wrong_type = tmp_path / "type.toml"
    wrong_type.write_text('servo_rate_hz = "fast"\n')
    code, text = run(capsys, "params", "--config", str(wrong_type))
    assert code == 2 and "servo_rate_hz" in text
    code, text = run(capsys, "plant", "--config", str(tmp_path / "missing.toml"))
    assert code == 2 and "missing.toml" in text
    # the controller's tables (and what one needs of the other) are checked by `opspace run`
    # before any process starts
    for i, (table, message) in enumerate((
            ('[servo]\npipelined = "maybe"\n', "servo.pipelined: 'maybe' is not allowed; allowed: 'auto', 'on', 'off'"),
            ("[params]\nlookahead_s = 0.5\n", "params.lookahead_s: expected 0 to 0.1 s, got 0.5"),
            ("[servo]\npipelined_lead_fraction = 0.7\n", "servo.pipelined_lead_fraction: 0.7; allowed 0.05 to 0.5"),
            ('[params]\nderivatives = "off"\n[servo]\nestimator = "second_order"\n',
             "params.derivatives = 'off', but servo.estimator = 'second_order' needs dJ/dq"))):
        bad, out = tmp_path / f"controller{i}.toml", tmp_path / f"out{i}"
        bad.write_text(table)
        code, text = run(capsys, "run", str(REPO / "examples" / "goto.toml"), "--config", str(bad), "--out", str(out))
        assert code == 2 and message in text
        assert not (out / "servo.log").exists()


def test_bad_zenoh_and_timing_options(capsys):
    code, text = run(capsys, "params", "--zenoh-connect", "http://example")
    assert code == 2 and "'http://example' is not a zenoh endpoint" in text
    code, text = run(capsys, "servo", "--preset", "turbo")
    assert code == 2 and "preset: 'turbo' is not a preset; allowed: " in text
    code, text = run(capsys, "run", str(REPO / "examples" / "goto.toml"), "--servo-rate", "-1")
    assert code == 2 and "servo_rate_hz" in text
    # a rate whose frames the bus cannot carry in a period (bus/budget.py), before anything runs
    code, text = run(capsys, "run", str(REPO / "examples" / "goto.toml"), "--lockstep", "--servo-rate", "2000")
    assert code == 2 and "servo_rate_hz 2000: one cycle's 15 frames take" in text and "at most 14" in text


def test_bad_task_fields_are_a_usage_error(capsys):
    code, text = run(capsys, "task", "circle", "--json", "{bad")
    assert code == 2 and "argument --json: not JSON" in text
    code, text = run(capsys, "task", "circle", "--json", "[1, 2]")
    assert code == 2 and "expected a JSON object of task fields, got list" in text


def test_unreadable_files_are_errors_naming_the_file(capsys, tmp_path):
    capture, recording = tmp_path / "capture.log", tmp_path / "run.rrd"
    capture.write_text("(1.0) can0 181#00\nthis is not a frame\n")
    recording.write_text("not a recording")
    assert main(["bus", "replay", str(capture), "--can-interface", "virtual", "--can-channel", "cli-replay"]) == 1
    assert f"DecodeError: {capture}: not a readable capture after 1 frames" in capsys.readouterr().err
    assert main(["stats", str(recording)]) == 1
    assert f"DecodeError: {recording}: not a readable rerun recording" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [("bench", "stack", "--duration", "-5"), ("bench", "stack", "--duration", "0"),
                                  ("up", "--live", "--duration", "nan"), ("run", "x.toml", "--timeout", "0"),
                                  ("bus", "replay", "x.log", "--speed", "0"), ("bus", "load", "--period", "inf"),
                                  ("task", "hold", "--timeout", "-1"), ("plant", "--duration", "soon")])
def test_durations_timeouts_and_speeds_must_be_positive(capsys, argv):
    """(bench stack --duration -5 used to run a stack anyway, up --live --duration nan ran and
    stopped at once; each command used to check its own, or not)"""
    code, text = run(capsys, *argv)
    assert code == 2 and f"argument {argv[-2]}: " in text and ("must be a finite number > 0" in text or "expected a number" in text)


def test_output_paths_are_checked_before_the_run(capsys, tmp_path):
    """(a --report that named a directory failed after the whole run, losing its report)"""
    goto = str(REPO / "examples" / "goto.toml")
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    code, text = run(capsys, "run", goto, "--out", str(a_file))
    assert code == 2 and f"--out: cannot create the directory {a_file}: File exists" in text
    code, text = run(capsys, "run", goto, "--out", str(tmp_path / "out"), "--report", str(tmp_path))
    assert code == 2 and f"--report: {tmp_path} is a directory" in text
    assert not (tmp_path / "out" / "stack.json").exists()  # nothing started
    code, text = run(capsys, "plant", "--out", str(a_file / "sub"))
    assert code == 2 and "--out: cannot create the directory" in text


def test_bench_without_arguments_selects_every_benchmark(capsys):
    """A '*' positional must parse when nothing is given (Python 3.11's argparse checks the empty
    list against ``choices`` as one value and refuses it), and refuse an unknown name."""
    from tools.commands import BENCHMARKS
    args = build_parser().parse_args(["bench"])
    assert args.which == [] and BENCHMARKS == ("bus", "core", "transport", "plant", "stack", "analysis", "recorder")
    assert build_parser().parse_args(["bench", "analysis", "recorder"]).which == ["analysis", "recorder"]
    code, text = run(capsys, "bench", "nonsense")
    assert code == 2 and "nonsense" in text and "transport" in text


def test_realtime_options_defaults_validation_and_nice_in_a_real_process(tmp_path: Path):
    from bus.errors import ConfigError
    from tools.rt import options_for
    assert options_for({}, "servo").sched_fifo_priority == 60
    assert options_for({}, "params").sched_fifo_priority == 10
    assert options_for({}, "params", realtime=False).sched_fifo_priority == 0  # lockstep: no deadlines
    assert options_for({"rt": {"params": {"sched_fifo_priority": 0, "nice": -5}}}, "params").nice == -5  # the table wins
    with pytest.raises(ConfigError, match="supervisor.rt.params.nice: 40; allowed -20 to 19"):
        options_for({"rt": {"params": {"nice": 40}}}, "params")
    code = ("import os; from tools.rt import RtOptions, apply; "
            "r = apply(RtOptions(nice=3, timer_slack_ns=0), 'probe'); "
            "print(r.applied, os.getpriority(os.PRIO_PROCESS, 0))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True).stdout
    assert out.strip() == "['nice 3'] 3"


def test_the_node_bench_drives_an_enabled_arm_free_and_pressing_a_plane():
    """The in-process emulator benchmark measures what it says: six enabled drives holding the
    arm, free (no contact wrench) or pressing its plane (a wrench at every step), paced (asleep
    between SYNCs, as in real time) or not, and a CPU figure (not bounded here: timing belongs in
    the benchmark's printout)."""
    from tools.node_bench import node_cpu_per_sync
    free, pressing = node_cpu_per_sync(1000.0, False, syncs=50), node_cpu_per_sync(1000.0, True, syncs=50)
    paced = node_cpu_per_sync(1000.0, False, syncs=50, paced=True)
    assert free["drives_enabled"] and pressing["drives_enabled"] and paced["drives_enabled"]
    assert free["contact_force_N"] == 0.0 == paced["contact_force_N"] and pressing["contact_force_N"] > 0.1
    assert free["cpu_us_per_sync"] > 0 and pressing["cpu_us_per_sync"] > 0 and paced["cpu_us_per_sync"] > 0
    assert paced["wall_s"] >= 50 * 1e-3  # each SYNC at its own period: it slept in between


def test_bench_counts_late_and_skipped_deadlines_inside_its_window(tmp_path: Path):
    import numpy as np
    from tools.bench import _window_misses
    T = 1e-3
    k = np.array([0, 1, 2, 3, 6, 7, 8, 9, 12, 13], dtype=float)  # 3-5 and 10-11 skipped
    missed = np.array([0, 0, 1, 0, 1, 0, 0, 0, 1, 0], dtype=float)
    np.savez(tmp_path / "timing.npz", scheduled_s=k * T, deadline_missed=missed)
    (tmp_path / "servo-result.json").write_text(json.dumps({"t0_monotonic_s": 100.0}))
    everything = _window_misses(tmp_path, {"start": 100.0, "end": 101.0}, T)
    assert everything == {"cycles": 10, "deadline_misses": 3, "skipped": 4, "miss_percent": 30.0,
                          "missed_or_skipped_percent": round(100 * 7 / 14, 3)}
    tail = _window_misses(tmp_path, {"start": 100.0 + 6.5 * T, "end": 101.0}, T)  # cycles 7, 8, 9, 12, 13
    assert (tail["cycles"], tail["deadline_misses"], tail["skipped"]) == (5, 1, 2)
    assert _window_misses(tmp_path, {}, T) == {}  # the stack never ran: no window


def test_a_probe_writes_its_result_only_once_told(tmp_path: Path):
    """A probe whose window has ended holds its wake-ups until its stdin says the stack has
    stopped (a line or EOF): serialised while the stack still runs, the helpers' writes were a
    burst of normal load beside the FIFO stack at the end of every window."""
    from tools.bench import _PROBE_CODE
    out = tmp_path / "probe.json"
    p = subprocess.Popen([sys.executable, "-c", _PROBE_CODE, "0.002", "0.1", str(out)], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "probe ready"
        p.stdin.write("go\n")
        p.stdin.flush()
        time.sleep(1.0)  # ten times its window
        assert not out.exists() and p.poll() is None
        p.stdin.close()
        assert p.wait(30) == 0
        assert len(json.loads(out.read_text())["late_s"]) == 50
    finally:
        p.kill()
        p.wait(5)


def test_a_probe_measures_at_its_priority_and_writes_its_result_at_normal_priority(tmp_path: Path):
    """The stall probes run at FIFO 99 on every CPU and write ~56 000 wake-ups when their window
    ends, while the stack still runs: written at FIFO 99 that held both CPUs for 40-80 ms and
    tripped the drives' SYNC watchdog. The real probe, 0.2 s at FIFO 99 (where permitted)."""
    import os
    from tools.bench import _PROBE_CODE, STALL_PROBE_PRIORITY
    out = tmp_path / "probe.json"
    subprocess.run([sys.executable, "-c", _PROBE_CODE, "0.002", "0.2", str(out), "0", str(STALL_PROBE_PRIORITY)],
                   input="go\n", text=True, capture_output=True, check=True, timeout=30)
    d = json.loads(out.read_text())
    assert d["cpu"] == 0 and d["priority"] == STALL_PROBE_PRIORITY and len(d["late_s"]) == 100
    assert d["written_at_policy"] == os.SCHED_OTHER
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        fifo_permitted = True
    except OSError:
        fifo_permitted = False
    assert d["fifo"] == fifo_permitted  # measured under FIFO wherever the OS allows it


def test_interval_overlap_finds_every_stall_that_touches_an_interval():
    import numpy as np
    from tools.bench import overlapping
    stall_start = np.array([1.0, 2.0, 10.0])
    stall_end = np.array([5.0, 2.5, 10.5])  # the first stall outlasts the second
    starts = np.array([0.0, 3.0, 5.5, 9.0, 10.5, 11.0])
    ends = np.array([0.9, 3.5, 9.9, 10.0, 12.0, 12.0])
    assert overlapping(starts, ends, stall_start, stall_end).tolist() == [False, True, False, True, True, False]
    assert overlapping(starts, ends, np.array([]), np.array([])).tolist() == [False] * 6


def test_cpu_sampler_reports_a_process_that_exits_early_over_the_part_it_lived():
    """A stack that ends on a fault before the window's end still gets its CPU shares (they were
    None): over the time each process was last seen alive."""
    from tools.bench import CpuSampler
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    busy = subprocess.Popen([sys.executable, "-c", "import time\nt = time.process_time()\n"
                             "while time.process_time() - t < 0.5: pass"])  # normal scheduling: not a FIFO spin
    idle = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(2.5)"])
    s = CpuSampler({"busy": busy.pid, "idle": idle.pid, "gone": gone.pid})
    s.start()
    while busy.poll() is None:
        time.sleep(0.1)
        s.sample()
    time.sleep(1.0)  # the window goes on after it ended
    cpu = s.stop()["cpu_percent_of_one_core"]
    idle.wait()
    assert cpu["gone"] is None  # never seen in the window
    assert cpu["busy"] is not None and cpu["busy"] > 10.0  # ~0.5 s of CPU over its own life, not the window's
    assert cpu["idle"] is not None and cpu["idle"] < cpu["busy"]


def test_host_speed_times_the_same_fixed_workload_on_each_cpu():
    """The host-speed figure compares runs across days only while its workload stays the same:
    its value is pinned here (a change to it needs a new ``WORKLOAD`` name). Each CPU's figure
    is taken pinned to that CPU, and the thread's affinity is given back afterwards."""
    import os
    from tools.host import WORKLOAD, _inputs, iteration, measure, speeds
    assert iteration(*_inputs()) == pytest.approx(195.48663738599458, rel=1e-12)
    allowed = os.sched_getaffinity(0)
    for c in sorted(allowed):
        r = measure(0.1, c)
        assert os.sched_getaffinity(0) == allowed
        assert r["workload"] == WORKLOAD and r["cpu"] == c and r["batches"] >= 1
        us = r["us_per_iteration"]
        assert 0.0 < us["min"] <= us["p50"] <= us["p90"]
    sp = speeds(0.05)
    assert set(sp) == {f"cpu{c}" for c in allowed} and all(v > 0 for v in sp.values())


def test_steal_time_is_the_share_of_all_cpu_time_between_two_readings():
    from tools.host import cpu_ticks, steal_percent
    assert steal_percent((10, 1000), (30, 2000)) == 2.0
    assert steal_percent((10, 1000), (10, 1000)) is None  # no time between them: nothing to say
    steal, total = cpu_ticks()
    assert 0 <= steal <= total


def test_a_real_time_summary_tells_how_slow_the_host_was():
    from tools.host import describe, slowdown
    host = {"speed_p50_us": {"before": {"cpu0": 7.9, "cpu1": 9.52}, "after": {"cpu0": 4.76, "cpu1": 5.0}},
            "fast_p50_us_of_the_reference_machine": 4.76, "steal_percent": 12.5}
    assert slowdown(host) == {"before": 2.0, "after": 1.05}  # the slowest CPU each time: the loops use both
    assert describe(host) == ("host: a fixed workload took 7.90 / 9.52 us before and 4.76 / 5.00 us after the run on "
                              "cpu0 / cpu1, up to 2.0x the reference machine's fast state (4.76 us); steal 12.5 % over "
                              "the run (tools/host.py)")


def test_bench_lines_misses_up_with_cycles_that_ran_on_far_more_cpu_than_usual():
    import numpy as np
    from tools.bench import cpu_attribution
    cpu = np.full(20, 400e-6)
    cpu[[3, 11]] = [700e-6, 590e-6]  # 1.75x and 1.475x the median: only the first is slow at 1.5x
    cpu[15] = np.nan  # a cycle without a CPU time is left out
    missed = np.zeros(20, dtype=bool)
    missed[[3, 4, 11, 17]] = True  # on the slow cycle, the one after it, beside a not-slow one, alone
    a = cpu_attribution(cpu, missed)
    assert a == {"median_cpu_us": 400.0, "factor": 1.5, "slow_cycles_percent": round(100 / 19, 2), "misses": 4,
                 "misses_on_a_slow_cycle": 2, "cycles_on_a_slow_cycle_percent": round(100 * 2 / 19, 2)}
    assert cpu_attribution(cpu, missed, factor=1.4)["misses_on_a_slow_cycle"] == 3
    assert cpu_attribution(np.full(5, np.nan), missed[:5]) == {}  # an older servo: nothing to say


def test_bench_attributes_a_miss_to_the_machine_only_when_a_stall_probe_stalled_in_its_span(tmp_path: Path):
    import numpy as np
    from tools.bench import _miss_attribution
    T, lead = 1e-3, 0.25e-3
    k = np.array([0, 1, 2, 3, 4, 8, 9, 10, 11, 12, 13, 14], dtype=float)  # 5-7 skipped
    missed = np.zeros(k.size)
    missed[[2, 9, 11]] = 1  # cycles 2, 12 and 14
    np.savez(tmp_path / "timing.npz", scheduled_s=k * T, deadline_missed=missed)
    (tmp_path / "servo-result.json").write_text(json.dumps({"t0_monotonic_s": 100.0, "lead_s": lead}))

    def probe(name: str, stalls: dict[int, float]) -> Path:
        late = np.full(20, 20e-6)
        for i, v in stalls.items():
            late[i] = v
        path = tmp_path / name
        path.write_text(json.dumps({"fifo": True, "t0_s": 100.0 - 0.2 * T, "period_s": T, "late_s": late.tolist()}))
        return path

    # CPU 0: a stall over cycle 2's span (its wake-up at 2 T to 3.25 T) and one over the skipped
    # deadlines; beside cycle 12 a wake-up late by less than half a period (not a stall)
    cpu0 = probe("cpu0.json", {3: 0.6e-3, 6: 2.5e-3, 13: 0.4e-3})
    cpu1 = probe("cpu1.json", {15: 0.7e-3})  # CPU 1: a stall over cycle 14's span
    one = _miss_attribution(tmp_path, [cpu0], {"start": 100.0, "end": 101.0}, T)
    assert (one["probes"], one["cycles"], one["misses"], one["skips"]) == (1, 12, 3, 1)
    over_100us, over_200us, over_500us = one["by_stall"]
    assert over_500us == {"stall_over_us": 500.0, "probe_stalls": 2, "misses_in_a_stall": 1, "skips_in_a_stall": 1,
                          # cycles 2, 3 (the first stall) and 8 (the second, over the skip, ends in its span)
                          "cycles_in_a_stall_percent": round(100 * 3 / 12, 2)}
    # the 0.4 ms wake-up beside cycle 12 is a stall of more than 0.2 T (and 0.1 T: the others are 20 us)
    assert over_200us["probe_stalls"] == over_100us["probe_stalls"] == 3
    assert over_200us["misses_in_a_stall"] == 2 and over_200us["stall_over_us"] == 200.0
    both = _miss_attribution(tmp_path, [cpu1, cpu0], {"start": 100.0, "end": 101.0}, T)
    assert (both["probes"], both["by_stall"][2]["probe_stalls"], both["by_stall"][2]["misses_in_a_stall"]) == (2, 3, 2)
    # probes that could not run at SCHED_FIFO measure the stack's load as well: said, not counted
    nofifo = json.loads(cpu0.read_text())
    (tmp_path / "nofifo.json").write_text(json.dumps({**nofifo, "fifo": False}))
    assert "SCHED_FIFO" in _miss_attribution(tmp_path, [cpu1, tmp_path / "nofifo.json"], {"start": 100.0}, T)["skipped"]
    # a probe of an older bench (no schedule), none at all, or no window: nothing to say
    (tmp_path / "old.json").write_text(json.dumps({"fifo": True, "late_s": [0.0] * 20}))
    assert _miss_attribution(tmp_path, [cpu0, tmp_path / "old.json"], {"start": 100.0, "end": 101.0}, T) == {}
    assert _miss_attribution(tmp_path, [tmp_path / "missing.json"], {"start": 100.0}, T) == {}
    assert _miss_attribution(tmp_path, [], {"start": 100.0}, T) == {}
    assert _miss_attribution(tmp_path, [cpu0], {}, T) == {}


def test_bench_says_whether_the_target_was_met_and_whether_the_machine_allowed_it():
    from tools.bench import _target_verdict
    quiet = {"late_over_half_period_percent": 0.02}
    noisy = {"late_over_half_period_percent": 0.23}
    v = _target_verdict({"ok": True, "miss_percent": 0.098, "machine_floor_probe": quiet, "machine_floor_alone": quiet})
    assert v["met"] and v["ran_to_the_end"] and not any(v["floor_over_target"].values())
    v = _target_verdict({"ok": True, "miss_percent": 0.25, "machine_floor_probe": quiet, "machine_floor_alone": noisy})
    assert not v["met"] and v["floor_over_target"] == {"machine_floor_probe": False, "machine_floor_alone": True}
    v = _target_verdict({"ok": False, "miss_percent": 0.05, "machine_floor_probe": {}})  # a fault ended it early
    assert not v["met"] and not v["ran_to_the_end"] and not any(v["floor_over_target"].values())
    assert v["host_slowdown"] is None  # no host figures (a report from before they existed)
    host = {"speed_p50_us": {"before": {"cpu0": 9.52, "cpu1": 4.76}, "after": {"cpu0": 4.76, "cpu1": 4.76}},
            "fast_p50_us_of_the_reference_machine": 4.76, "steal_percent": 0.1}
    v = _target_verdict({"ok": True, "miss_percent": 0.5, "machine_floor_probe": quiet, "machine_floor_alone": quiet,
                         "host": host})
    assert not v["met"] and v["host_slowdown"] == {"before": 2.0, "after": 1.0}


def test_opspace_task_offers_every_task_kind():
    """`opspace task KIND` lists its kinds without importing the planner; they are TaskSpec's."""
    import typing

    from controller.servo.tasks import TaskSpec
    from tools.commands import TASK_KINDS
    assert set(TASK_KINDS) == set(typing.get_args(typing.get_type_hints(TaskSpec)["kind"]))


def test_run_writes_its_results_where_the_caller_said(session_can_config, tmp_path):
    """`opspace run S.toml --out run2` from a directory other than the repository's root: every
    process's results land in the caller's run2/ (the processes themselves run from the root)."""
    from tests.harness import bus_args
    work = tmp_path / "elsewhere"
    work.mkdir()
    proc = subprocess.run([sys.executable, "-m", "tools.cli", "run", str(REPO / "examples" / "goto.toml"), "--lockstep",
                           "--out", "run2", "--quiet", *bus_args(session_can_config)], cwd=work, capture_output=True,
                          text=True, timeout=240, env={**__import__("os").environ, "PYTHONPATH": str(REPO)})
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    report = json.loads((work / "run2" / "report.json").read_text())
    assert report["ok"] and report["segments"]
    for name in ("servo-result.json", "plant-status.json", "params-result.json", "stack.json"):
        assert (work / "run2" / name).exists(), name
    assert not (REPO / "run2").exists()

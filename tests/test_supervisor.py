"""The supervisor (``opspace up``) with real processes: a recorded run read back from disk, and
the declared outcome of killing or stopping each process.

The kill tests run in real time (a dead process is a real-time event) at a modest servo rate;
they assert outcomes - exit codes, restarts, watchdog torque-off, safe hold and resume - never
wall-clock bounds. The measured time from servo death to torque-off is printed for the notes.
"""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest

from tools.recorder import entity_rows
from tools.runner import Launch, RunRequest

from tests.harness import REPO, bus_args, free_tcp_port

EXAMPLES = REPO / "examples"


def stack_bus_args(can_config) -> list[str]:
    """The test's bus for a whole stack at 1 kHz: CAN FD, as the stack's default (a cycle's frames
    do not fit 1 ms on classic CAN at 1 Mbit/s, bus/budget.py)."""
    return bus_args(replace(can_config, fd=True))


def opspace(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


# --- opspace up: the recorded run ----------------------------------------------------------------

def test_up_records_a_run_that_reads_back_and_has_stats(can_config, tmp_path):
    out = tmp_path / "up"
    r = opspace("up", "--scenario", str(EXAMPLES / "goto.toml"), "--lockstep", "--out", str(out), "--quiet",
                "--zenoh-connect", f"tcp/127.0.0.1:{free_tcp_port()}", *stack_bus_args(can_config))
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "scenario goto (lockstep" in r.stdout and "deadline misses: servo" in r.stdout
    report = json.loads((out / "report.json").read_text())
    assert report["schema"] == "opspace.report/1" and report["ok"]
    assert "host" not in report["wallclock"]  # lockstep measures no host: nothing of it depends on one
    # the two levels linked to each other directly, not only through the launcher's router
    servo_links = json.loads((out / "servo-result.json").read_text())["zenoh"]
    params_zid = json.loads((out / "params-result.json").read_text())["zenoh"]["zid"]
    assert params_zid in servo_links["peers"] and len(servo_links["routers"]) == 1, servo_links
    cycles = json.loads((out / "servo-result.json").read_text())["counters"]["cycles"]
    assert cycles > 2000

    rows = entity_rows(out / "recording.rrd")
    # the dashboard's entities, each with one row per servo cycle where it is per cycle
    for j in range(1, 7):
        assert rows[f"/arm/joints/joint{j}"] == cycles
        assert rows[f"/torque/joint{j}"] == cycles
        assert rows[f"/torque/limit{j}"] >= 1
    for e in ("period_us", "lateness_us", "compute_us", "cpu_us", "feedback_latency_us", "command_latency_us",
              "deadline_missed"):
        assert rows[f"/timing/servo/{e}"] == cycles, e
    # each cycle's own CPU time (the loop thread's), beside its wall time: measured, in the wallclock section
    cpu = report["wallclock"]["cycle_cpu_us"]
    assert cpu["n"] == cycles and 0 < cpu["p50"] <= cpu["p99"] <= cpu["max"]
    for e in ("/wrench/Fx_N", "/wrench/Tz_Nm"):
        assert rows[e] == cycles
    running = rows["/paths/desired"]
    assert 0.9 * cycles < running <= cycles and rows["/paths/measured"] == running == rows["/error/position_mm"]
    assert abs(rows["/timing/bus/load"] - cycles) <= 1
    assert rows["/timing/params/eval_us"] >= cycles // 10 - 2
    assert rows["/timing/params/eval_cpu_us"] == rows["/timing/params/eval_us"]
    assert 0 < report["wallclock"]["params_eval_cpu_us"]["p50"]
    assert rows["/events"] >= 5 and rows["/timing/histogram"] >= 1
    assert any(k.startswith("/arm/puma560/visual_geometries/link6") for k in rows)
    memory = json.loads((out / "record-memory.json").read_text())
    assert memory["rejected"] == 0 and memory["peak_rss_mb"] > 0

    s = opspace("stats", str(out / "recording.rrd"), "--json", timeout=120)
    assert s.returncode == 0, s.stderr
    stats = json.loads(s.stdout)
    by = {(x["loop"], x["series"]): x for x in stats["series"]}
    assert by[("servo", "period")]["n"] == cycles
    assert by[("servo", "coefficient age")]["p50"] == pytest.approx(report["timing"]["coefficient_age_ms"]["p50"], abs=1.0)
    assert stats["deadline_misses"]["cycles"] == cycles
    assert sum(b["count"] for b in stats["lateness_histogram_us"]) == cycles
    text = opspace("stats", str(out / "recording.rrd"), timeout=120)
    assert text.returncode == 0 and "p99.9" in text.stdout and "lateness histogram" in text.stdout


def test_the_two_levels_link_directly_only_where_the_launcher_can_tell_they_share_its_loopback(tmp_path):
    """``supervisor.direct_links``: the servo and the parameter level as zenoh peers listening on a
    free loopback port, so that the coefficients and joint states do not wait for the launcher's
    router (a normal-priority process: on a loaded host its hop took 0.8-4 ms p50, 5-56 ms p99).
    Not where they may live elsewhere: placed by a wrapper (a network namespace), given their
    own endpoint, a router not on loopback or not ours, TLS, or a mode set in the stack."""
    def spec_args(name: str, overrides: dict | None = None) -> tuple[str, ...]:
        launch = Launch(RunRequest(EXAMPLES / "goto.toml", None, overrides or {}, tmp_path / "o", echo=False))
        return launch.spec(name).args

    peer = ("--zenoh-mode", "peer", "--zenoh-listen", "tcp/127.0.0.1:0")
    def linked(args: tuple[str, ...]) -> bool:
        return any(args[i:i + 4] == peer for i in range(len(args)))

    assert linked(spec_args("servo")) and linked(spec_args("params"))
    assert not linked(spec_args("plant")) and not linked(spec_args("record"))
    for overrides in ({"supervisor": {"direct_links": False}},
                      {"supervisor": {"processes": {"params": {"wrapper": ["ip", "netns", "exec", "ns1"]}}}},
                      {"supervisor": {"processes": {"servo": {"zenoh_connect": ["tcp/10.0.0.2:7447"]}}}},
                      {"supervisor": {"router_listen": ["tcp/0.0.0.0:7447"]}},
                      {"supervisor": {"host_router": False}},
                      {"zenoh": {"mode": "peer"}}):
        assert not linked(spec_args("servo", overrides)) and not linked(spec_args("params", overrides)), overrides


# --- killing processes -----------------------------------------------------------------------------

class LiveStack:
    """``opspace up --live`` in a thread, real time, so the test can kill its processes."""

    def __init__(self, can_config, tmp_path: Path, duration_s: float, policy: dict | None = None,
                 supervisor: dict | None = None, plant: dict | None = None, servo: dict | None = None) -> None:
        overrides = {"mode": "realtime", "servo_rate_hz": 250.0, "params_rate_hz": 50.0, "plant": plant or {},
                     "servo": servo or {},
                     "bus": {"interface": can_config.interface, "channel": can_config.channel},
                     "zenoh": {"connect": [f"tcp/127.0.0.1:{free_tcp_port()}"], "lease_ms": 1000},
                     "supervisor": {"policy": policy or {}, "hung_after_s": 1.0, **(supervisor or {})}}
        self.launch = Launch(RunRequest(None, None, overrides, tmp_path / "up", echo=False, supervise=True,
                                        fixed_router=True, duration_s=duration_s))
        self.result: list = []
        self.thread = threading.Thread(target=lambda: self.result.append(self.launch.run()), daemon=True)
        self.thread.start()

    def child(self, name: str):
        return self.launch.procs.children[name]

    def wait_for(self, name: str, text: str, timeout: float = 90.0, after: int = 0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            procs = getattr(self.launch, "procs", None)
            if procs is not None and name in procs.children:
                log = (self.launch.out / f"{name}.log").read_text(errors="replace")
                if log.count(text) > after:
                    return
            if self.result:
                break
            time.sleep(0.05)
        raise AssertionError(f"{name}: {text!r} not seen within {timeout} s")

    def wait_started(self, name: str, timeout: float = 90.0) -> None:
        """Until the supervisor has started ``name`` (so it is done waiting for the ones before)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not self.result:
            procs = getattr(self.launch, "procs", None)
            if procs is not None and name in procs.children:
                return
            time.sleep(0.01)
        raise AssertionError(f"{name} not started within {timeout} s")

    def finish(self, timeout: float = 120.0) -> tuple[dict, int]:
        self.thread.join(timeout)
        assert self.result, "the supervised stack did not finish"
        return self.result[0]


# Restarting a process is a CPU burst (interpreter, pinocchio, zenoh) on a 2-vCPU machine that
# also runs the plant, the servo and pytest; it can stall the servo past the drives' SYNC
# watchdog, which then rightly faults the drives (and so can one of the VM's own 50 ms stalls:
# the live-task test faulted so 0.5 s after enabling on a fresh clone, and the servo-restart test
# once 0.3 s after its restart, a 52 ms cycle stalled in a receive). The tests after the first
# are about the supervisor and the stack's inputs, so their drives allow a longer SYNC gap; the
# watchdog itself is tested in the plant's tests and by the servo-killed test just below.
# The tests below are about processes (killed, hung, restarted) and live tasks, not about the
# watchdogs: drives and servo tolerate this machine's stalls of 40-60 ms (a new interpreter
# starting beside the FIFO loops is when they are likeliest), which the defaults fault on. The
# watchdogs have their own tests (test_plant_process.py, test_scenarios.py).
PATIENT_DRIVES = {"drive": {"sync_timeout_s": 0.25}}
PATIENT_SERVO = {"feedback_loss_fault_s": 0.25}


def test_servo_killed_watchdog_takes_torque_off_and_policy_stops(can_config, tmp_path):
    stack = LiveStack(can_config, tmp_path, duration_s=60)
    stack.wait_for("servo", "servo: enabled")
    time.sleep(0.5)
    os.kill(stack.child("servo").proc.pid, signal.SIGKILL)
    report, code = stack.finish()
    assert code == 3
    death = report["servo_death"]
    assert death["exit_code"] == -signal.SIGKILL
    assert death["torque_off_after_death_ms"] > 0, death  # the EMCY follows the death
    assert "0x8100" in death["torque_off_codes"], death  # SYNC loss (CiA 301 communication error)
    print(f"servo death -> torque off: {death['torque_off_after_death_ms']} ms ({death['torque_off_codes']})")
    assert {"process": "servo", "why": "dead", "exit_code": -9} in report["supervisor"]["dead"]


def test_servo_killed_and_restarted_resets_the_faults_and_holds(can_config, tmp_path):
    stack = LiveStack(can_config, tmp_path, duration_s=6, policy={"servo": "restart"}, plant=PATIENT_DRIVES,
                      servo=PATIENT_SERVO)
    stack.wait_for("servo", "servo: enabled")
    time.sleep(0.5)
    os.kill(stack.child("servo").proc.pid, signal.SIGKILL)
    stack.wait_for("servo", "servo: enabled", after=1)
    report, code = stack.finish()
    log = (stack.launch.out / "servo.log").read_text()
    assert report["supervisor"]["restarts"] == {"servo": 1}
    assert "servo: fault_reset" in log.split("servo ready")[-1]  # the new servo found its drives in FAULT
    assert report["servo_deaths"][0]["torque_off_after_death_ms"] > 0
    # the restarted servo held and stopped cleanly; the run itself is not ok: its drives faulted
    servo = json.loads((stack.launch.out / "servo-result.json").read_text())
    assert servo["ok"] and servo["mode"] == "DONE" and not servo["faults"], servo["faults"]
    assert code == 1 and not report["ok"]
    assert {f["code"] for f in report["faults"]} == {"0x8100"} and {f["node"] for f in report["faults"]} >= set(range(1, 7))


def test_plant_killed_policy_stops_the_stack(can_config, tmp_path):
    stack = LiveStack(can_config, tmp_path, duration_s=60)
    stack.wait_for("servo", "servo: enabled")
    os.kill(stack.child("plant").proc.pid, signal.SIGKILL)
    report, code = stack.finish()
    assert code == 3
    dead = report["supervisor"]["dead"]
    assert dead[0]["process"] == "plant" and dead[0]["exit_code"] == -signal.SIGKILL
    # the servo lost its feedback: a fault, then a clean exit when the supervisor stopped it
    assert report["supervisor"]["exit_codes"]["servo"] in (0, 3)


def test_a_stack_that_cannot_start_ends_with_the_reason(tmp_path):
    """A bus that does not exist (a typo in --can-channel): the emulator cannot open it, and
    ``opspace run`` says so and ends. It used to print the error and then never exit (its zenoh
    session left open on that path kept the interpreter waiting; SIGTERM only set a flag)."""
    r = opspace("run", str(EXAMPLES / "goto.toml"), "--can-interface", "socketcan", "--can-channel", "absent0",
                "--out", str(tmp_path / "run"), "--quiet", "--zenoh-connect", f"tcp/127.0.0.1:{free_tcp_port()}",
                timeout=120)  # a hang fails the test here, with subprocess.TimeoutExpired
    assert r.returncode != 0
    assert "plant exited with code 1 before it was ready" in r.stderr
    assert "cannot open CAN bus socketcan:absent0" in r.stderr


def test_run_hosts_its_router_where_zenoh_connect_says(can_config, tmp_path):
    """``opspace run`` picks a free port for its router unless --zenoh-connect names one; then a
    tool started beside it joins the run there (here a client that hears the servo's events)."""
    from bus.topics import Topics, ZenohConfig
    from bus.zenoh_session import open_session
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", str(EXAMPLES / "goto.toml"), "--lockstep",
                             "--out", str(tmp_path / "run"), "--quiet", "--zenoh-connect", endpoint, *stack_bus_args(can_config)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    events: list[dict] = []
    try:
        with open_session(ZenohConfig(mode="client", connect=(endpoint,)), retry_s=60.0) as session:
            session.declare_subscriber(Topics().servo_events, lambda s: events.append(json.loads(s.payload.to_bytes())))
            out, _ = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out[-3000:]
    assert any(e["type"] == "segment_end" for e in events), events[:5]




def test_params_hung_is_killed_and_restarted_while_the_servo_holds(can_config, tmp_path):
    # a restarted parameter level is a new interpreter loading the model beside the loops: on a
    # fresh clone one of this machine's stalls faulted the servo here on "feedback lost from drive 2
    # for 10 cycles" (40 ms at 250 Hz), after the restart, the hold and the resume had all worked
    stack = LiveStack(can_config, tmp_path, duration_s=12, plant=PATIENT_DRIVES, servo=PATIENT_SERVO)
    stack.wait_for("servo", "servo: enabled")
    time.sleep(0.5)
    os.kill(stack.child("params").proc.pid, signal.SIGSTOP)  # hung: alive, silent
    stack.wait_for("servo", "servo: safe_hold")
    stack.wait_for("params", "params ready", after=1)
    stack.wait_for("servo", "servo: resume")
    report, code = stack.finish()
    assert code == 0, json.dumps(report["supervisor"])
    sup = report["supervisor"]
    assert sup["hung"] == ["params"] and sup["restarts"] == {"params": 1}
    servo = json.loads((stack.launch.out / "servo-result.json").read_text())
    assert servo["counters"]["safe_hold_cycles"] > 0 and servo["ok"]


def test_a_servo_without_coefficients_faults_at_its_start_timeout(can_config, tmp_path):
    """The parameter level gone before its first evaluation (killed, and not restarted): the
    servo publishes its joint state, no coefficients come, and at ``start_timeout_s`` it faults
    saying which half is missing, with the drives never enabled. It used to wait for ever."""
    stack = LiveStack(can_config, tmp_path, duration_s=60, policy={"params": "ignore"}, plant=PATIENT_DRIVES,
                      servo={**PATIENT_SERVO, "start_timeout_s": 3.0})
    # killed once the supervisor has taken params as ready (it then starts the servo), while the
    # servo is still starting: killed as soon as its log said so, it was at times before the
    # supervisor had read that line, and the launch failed on "params exited before it was ready"
    stack.wait_started("servo")
    os.kill(stack.child("params").proc.pid, signal.SIGKILL)  # before the servo publishes a joint state
    report, code = stack.finish()
    assert code == 1 and not report["ok"]
    servo = json.loads((stack.launch.out / "servo-result.json").read_text())
    assert servo["mode"] == "FAULT"
    assert servo["faults"][0]["reason"].startswith("no coefficients 3 s after the start: the joint state is published")
    assert servo["counters"]["coefficients_used"] == 0
    log = (stack.launch.out / "servo.log").read_text()
    assert "servo: enabling" not in log  # the drives were never enabled


def test_params_killed_is_restarted(can_config, tmp_path):
    stack = LiveStack(can_config, tmp_path, duration_s=8, plant=PATIENT_DRIVES, servo=PATIENT_SERVO)  # as above
    stack.wait_for("servo", "servo: enabled")
    os.kill(stack.child("params").proc.pid, signal.SIGKILL)
    stack.wait_for("params", "params ready", after=1)
    report, code = stack.finish()
    assert code == 0
    assert report["supervisor"]["restarts"] == {"params": 1}
    assert report["supervisor"]["dead"][0] == {"process": "params", "why": "dead", "exit_code": -signal.SIGKILL}


# --- a live stack's inputs: tasks and malformed coefficients ---------------------------------------

def zenoh_endpoint(stack: LiveStack) -> str:
    return stack.launch.stack.zenoh.connect[0]


def test_live_tasks_are_accepted_or_rejected_with_a_reason(can_config, tmp_path):
    stack = LiveStack(can_config, tmp_path, duration_s=14, plant=PATIENT_DRIVES, servo=PATIENT_SERVO)
    stack.wait_for("servo", "servo: enabled")
    common = ["--zenoh-connect", zenoh_endpoint(stack), "--timeout", "10"]
    ok = opspace("task", "goto", "--json", '{"offset_m": [0.0, 0.03, 0.0]}', "--duration", "1.0", *common)
    assert ok.returncode == 0 and ok.stdout.startswith("accepted: queued as segment"), ok.stdout + ok.stderr
    far = opspace("task", "goto", "--json", '{"offset_m": [3.0, 0.0, 0.0]}', "--duration", "1.0", *common)
    assert far.returncode == 2 and far.stdout.startswith("rejected: "), far.stdout + far.stderr
    assert "workspace" in far.stdout or "reach" in far.stdout, far.stdout
    typo = opspace("task", "goto", "--json", '{"ofset_m": [0.0, 0.03, 0.0]}', *common)
    assert typo.returncode == 2 and "ofset_m" in typo.stdout, typo.stdout
    # a force task that slides without a press before it (the live stack has no surface to press on either)
    slide = opspace("task", "force", "--json", '{"force_N": [0.0, 0.0, -10.0], "offset_m": [0.05, 0.0, 0.0]}',
                    "--duration", "1.0", *common)
    assert slide.returncode == 2 and "must follow a force task" in slide.stdout, slide.stdout + slide.stderr
    report, code = stack.finish()
    assert code == 1 and not report["ok"]  # a run with rejected tasks says so
    assert len([f for f in report["faults"] if "rejection" in f]) == 3
    assert [s["kind"] for s in report["segments"]] == ["goto"]  # only the accepted task ran
    assert not report["segments"][0].get("missing") and report["segments"][0]["cycles"] > 0
    host = report["wallclock"]["host"]  # real time: the host's speed before and after the run, its steal during it
    for when in ("before", "after"):
        speed = host["speed_p50_us"][when]
        assert set(speed) == {f"cpu{c}" for c in os.sched_getaffinity(0)} and all(v > 0 for v in speed.values())
    assert 0 <= host["steal_percent"] <= 100


def test_a_live_task_is_planned_off_the_loop(can_config, tmp_path):
    """A joint-space baseline plans differential IK along its path, ~20 ms per second of motion:
    planned inside a cycle, this 20 s line (~400 ms) held the SYNC past even patient drives'
    watchdog (0.25 s). Planned by a worker, the loop runs on and the reply comes when it is done.
    The servo is as patient with silent feedback (0.25 s): the subject is where the plan is made,
    not this machine's 40-50 ms stalls. The run ends while the line is under way: its plan, not its
    end, is the subject."""
    stack = LiveStack(can_config, tmp_path, duration_s=10, plant=PATIENT_DRIVES, servo=PATIENT_SERVO)
    stack.wait_for("servo", "servo: enabled")
    common = ["--zenoh-connect", zenoh_endpoint(stack), "--timeout", "20"]
    line = opspace("task", "line", "--json", '{"offset_m": [0.0, 0.04, 0.0], "controller": "joint_pd"}',
                   "--duration", "20.0", *common)
    assert line.returncode == 0 and line.stdout.startswith("accepted: queued as segment 0"), line.stdout + line.stderr
    report, code = stack.finish()
    assert report["ok"] and code == 0 and not report["faults"], report["faults"]
    assert [s["kind"] for s in report["segments"]] == ["line"] and report["segments"][0]["cycles"] > 0


def test_malformed_coefficients_are_rejected_counted_and_never_used(can_config, tmp_path):
    import numpy as np
    import zenoh
    from bus import messages
    from bus.topics import ZenohConfig
    from bus.zenoh_session import open_session
    from controller.params.quantities import ModelQuantities, to_message
    from robots.description import load_robot

    stack = LiveStack(can_config, tmp_path, duration_s=6, plant=PATIENT_DRIVES, servo=PATIENT_SERVO)
    stack.wait_for("servo", "servo: enabled")
    mq = ModelQuantities(load_robot())
    c = mq.evaluate(np.zeros(6))
    good = messages.COEFFICIENTS.encode(to_message(c, 10**6, 10**6, 1e9, 0.0), 6)
    nan = bytearray(good)
    nan[-8:] = np.float64(np.nan).tobytes()
    wrong_rotation = to_message(c, 10**6, 10**6, 1e9, 0.0)
    wrong_rotation["R_WE"] = 2.0 * c.R_WE
    five_joints = bytearray(good)
    struct.pack_into("<H", five_joints, 6, 5)  # header: tag (4 s), version (H), n (H), records (I)
    bad = {"short": good[:10], "truncated": good[:-8], "NaN": bytes(nan), "joints": bytes(five_joints),
           "rotation": messages.COEFFICIENTS.encode(wrong_rotation, 6), "tag": b"JST1" + good[4:]}
    session = open_session(ZenohConfig(mode="client", connect=(zenoh_endpoint(stack),)))
    # BLOCK: a burst of ~7 kB puts must all arrive (zenoh's default DROPs when a queue is full, and
    # closing a session right after a put may drop it): the test is about what the servo does with
    # what it receives, so it waits until the servo has seen every one before closing.
    pub = session.declare_publisher(stack.launch.stack.topics.coefficients,
                                    congestion_control=zenoh.CongestionControl.BLOCK)
    for _ in range(3):
        for payload in bad.values():
            pub.put(payload)
    stack.wait_for("servo", "servo: rejected coefficients", timeout=30.0, after=3 * len(bad) - 1)
    session.close()
    report, code = stack.finish()
    servo = json.loads((stack.launch.out / "servo-result.json").read_text())
    rejected = servo["coefficients"]["rejected"]
    assert sum(rejected.values()) == 3 * len(bad), rejected
    assert any("NaN" in r for r in rejected) and any("rotation" in r for r in rejected)
    assert servo["ok"] and not servo["faults"] and code == 0

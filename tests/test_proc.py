"""Process plumbing (``bus/proc.py``): how a signal stops a level, with real OS processes.

A level's first SIGINT/SIGTERM asks for its clean stop; a second ends it the default way, so a
process whose clean stop hangs is never one that only SIGKILL ends.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap

import pytest

from bus.proc import stop_on_signals

from tests.harness import REPO

# a process whose clean stop hangs: the first signal is seen, then a non-daemon thread that
# never ends keeps the interpreter from exiting (what an unclosed zenoh session used to do)
HANGS_ON_STOP = textwrap.dedent("""
    import sys, threading
    from bus.proc import stop_on_signals
    stopping = threading.Event()
    stop_on_signals(stopping.set)
    threading.Thread(target=threading.Event().wait).start()
    print("ready", flush=True)
    stopping.wait()
    print("stopping", flush=True)
""")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_the_first_signal_stops_cleanly_and_the_second_ends_a_hung_stop(sig):
    proc = subprocess.Popen([sys.executable, "-c", HANGS_ON_STOP], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(sig)
        assert proc.stdout.readline().strip() == "stopping"  # the clean stop ran (and then hangs)
        assert proc.poll() is None
        proc.send_signal(sig)
        assert proc.wait(timeout=30) == -sig  # ended by the signal's default action
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_the_handlers_found_are_restored():
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    calls = []
    restore = stop_on_signals(lambda: calls.append(1))
    assert all(signal.getsignal(s) is not before[s] for s in before)
    restore()
    assert {s: signal.getsignal(s) for s in before} == before
    assert calls == []


def test_a_paced_helper_rests_after_each_stretch_of_work(monkeypatch):
    """``DutyCycle`` on a clock the test drives (a pure unit: no timing asserted on this VM):
    after every ``work_s`` of work it sleeps ``rest_s``, and never between."""
    import bus.proc as proc
    now = [100.0]
    slept: list[float] = []

    def sleep(s: float) -> None:
        slept.append(s)
        now[0] += s

    monkeypatch.setattr(proc.time, "monotonic", lambda: now[0])
    monkeypatch.setattr(proc.time, "sleep", sleep)
    pace = proc.DutyCycle(work_s=1e-3, rest_s=0.5e-3)
    for _ in range(42):  # steps of 0.3 ms of work: a rest after every fourth (1.2 ms >= 1 ms)
        now[0] += 0.3e-3
        pace()
    assert slept == [0.5e-3] * 10 and pace.rests == 10  # the eleventh stretch is still under way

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

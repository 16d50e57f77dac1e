"""Launch and watch the stack's OS processes.

:class:`Stack` starts processes in order, each ready before the next (or a group that needs nothing
of each other at once, then each waited for): a process is ready when
its zenoh liveliness token ``opspace/<robot>/alive/<name>`` appears (the emulator, the parameter
level, the servo and the recorder all declare one), or, for a process without zenoh, when it
prints its ``<name> ready`` line. Every process's output goes to one stream, each line prefixed
with ``[name]``, and to ``DIR/<name>.log``.

Health: a process is *dead* when it exits and *hung* when its liveliness token disappears while
it still runs (zenoh notices a stalled session through its lease). The policy per process
(``stop`` the whole stack, or ``restart`` it) is configured in ``[supervisor.policy]``; the
servo's default is ``stop``: when it dies the drives' own watchdog takes torque off, and the
supervisor reports the time from death to torque-off from the emulator's EMCY event.

Clean stop: processes stop in reverse start order with SIGINT (the servo first brings the drives
to a controlled stop and disables them), then SIGTERM, then SIGKILL after a timeout.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, TextIO

from bus.errors import InitError, TimeoutError_
from bus.topics import Topics

_PRINT_LOCK = threading.Lock()
_PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """preexec_fn: the child gets SIGINT when its parent dies, so no stack process outlives its
    supervisor (or test). The servo then still brings the drives to a controlled stop."""
    import ctypes
    import ctypes.util
    ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").prctl(_PR_SET_PDEATHSIG, signal.SIGINT)


@dataclass(frozen=True)
class ProcessSpec:
    name: str
    args: tuple[str, ...]  # arguments of ``opspace`` (python -m tools.cli ...)
    ready: Literal["liveliness", "output", "none"] = "liveliness"
    ready_timeout_s: float = 60.0
    policy: Literal["stop", "restart", "ignore"] = "stop"
    env: tuple[tuple[str, str], ...] = ()
    wrapper: tuple[str, ...] = ()  # e.g. ("ip", "netns", "exec", "ns1") to run it elsewhere


@dataclass
class Child:
    spec: ProcessSpec
    proc: subprocess.Popen
    log: TextIO
    started_s: float
    ready_s: float | None = None
    exit_code: int | None = None
    died_s: float | None = None
    restarts: int = 0
    lines: list[str] = field(default_factory=list)


class Stack:
    def __init__(self, topics: Topics, out_dir: Path, session=None, echo: bool = True,
                 on_event: Callable[[str, dict], None] | None = None) -> None:
        self.topics = topics
        self.out_dir = out_dir
        self.session = session
        self.echo = echo
        self.children: dict[str, Child] = {}
        self.order: list[str] = []
        self.alive: set[str] = set()
        self.lost: dict[str, float] = {}
        self._cv = threading.Condition()
        self.on_event = on_event or (lambda kind, info: None)
        self._liveliness_sub = None
        if session is not None:
            self._liveliness_sub = session.liveliness().declare_subscriber(topics.alive_all, self._on_liveliness,
                                                                             history=True)

    def _on_liveliness(self, sample) -> None:
        import zenoh
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._cv:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
                self.lost.pop(name, None)
            else:
                self.alive.discard(name)
                self.lost[name] = time.monotonic()
            self._cv.notify_all()
        self.on_event("liveliness", {"process": name, "alive": sample.kind == zenoh.SampleKind.PUT})

    # --- start ---------------------------------------------------------------------------------

    def start(self, spec: ProcessSpec) -> Child:
        child = self._spawn(spec)
        self._wait_ready(child)
        return child

    def start_together(self, specs: list[ProcessSpec]) -> list[Child]:
        """Processes that need nothing of each other: all started at once (their interpreters
        and imports overlap), then each waited for in order."""
        children = [self._spawn(spec) for spec in specs]
        for child in children:
            self._wait_ready(child)
        return children

    def _spawn(self, spec: ProcessSpec) -> Child:
        log = open(self.out_dir / f"{spec.name}.log", "a" if spec.name in self.children else "w")
        env = dict(os.environ, PYTHONUNBUFFERED="1", **dict(spec.env))
        cmd = [*spec.wrapper, sys.executable, "-m", "tools.cli", *spec.args]
        try:
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env,
                                    cwd=Path(__file__).resolve().parents[1], start_new_session=True, text=True,
                                    bufsize=1, preexec_fn=die_with_parent)
        except OSError as exc:
            raise InitError(f"cannot start {spec.name}: {exc}") from exc
        child = Child(spec, proc, log, time.monotonic())
        self.children[spec.name] = child
        if spec.name not in self.order:
            self.order.append(spec.name)
        threading.Thread(target=self._pump, args=(child,), daemon=True, name=f"log-{spec.name}").start()
        return child

    def _pump(self, child: Child) -> None:
        prefix = f"[{child.spec.name}] "
        for line in child.proc.stdout:
            child.log.write(line)
            child.log.flush()
            with self._cv:
                child.lines.append(line)
                if len(child.lines) > 2000:
                    del child.lines[:1000]
                self._cv.notify_all()
            if self.echo:
                with _PRINT_LOCK:
                    sys.stdout.write(prefix + line)
                    sys.stdout.flush()
        code = child.proc.wait()
        with self._cv:
            child.exit_code = code
            child.died_s = time.monotonic()
            self._cv.notify_all()
        self.on_event("exit", {"process": child.spec.name, "code": code})

    def _wait_ready(self, child: Child) -> None:
        spec = child.spec
        deadline = time.monotonic() + spec.ready_timeout_s
        marker = f"{spec.name} ready"

        def ready() -> bool:
            if child.exit_code is not None:
                return True
            if spec.ready == "none":
                return True
            if spec.ready == "liveliness" and self.session is not None:
                return spec.name in self.alive
            return any(marker in l for l in child.lines)

        with self._cv:
            while not ready():
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError_(f"{spec.name} was not ready within {spec.ready_timeout_s} s; "
                                        f"last output:\n{''.join(child.lines[-20:])}")
                self._cv.wait(min(left, 0.1))
        if child.exit_code is not None:
            raise InitError(f"{spec.name} exited with code {child.exit_code} before it was ready:\n"
                            f"{''.join(child.lines[-30:])}")
        child.ready_s = time.monotonic()
        self.on_event("ready", {"process": spec.name, "after_s": round(child.ready_s - child.started_s, 3)})

    # --- watch ---------------------------------------------------------------------------------

    def wait_any_exit(self, names: tuple[str, ...] | None = None, timeout: float | None = None) -> Child | None:
        """Block until one of ``names`` (default: all) exits or is lost; None on timeout."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cv:
            while True:
                for name in names or tuple(self.children):
                    c = self.children.get(name)
                    if c is not None and c.exit_code is not None:
                        return c
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._cv.wait(0.1 if left is None else min(left, 0.1))

    def hung(self) -> list[str]:
        """Processes that still run but whose liveliness token was lost."""
        with self._cv:
            return [n for n in self.lost if n in self.children and self.children[n].exit_code is None]

    def restart(self, name: str) -> Child:
        old = self.children[name]
        self._stop_one(old, 5.0)
        child = self.start(old.spec)
        child.restarts = old.restarts + 1
        return child

    # --- stop ----------------------------------------------------------------------------------

    def stop(self, timeout_s: float = 15.0, order: list[str] | None = None) -> dict[str, int | None]:
        """Stop everything in reverse start order (or ``order``); returns the exit codes."""
        for name in order or list(reversed(self.order)):
            c = self.children.get(name)
            if c is not None:
                self._stop_one(c, timeout_s)
        return {n: c.exit_code for n, c in self.children.items()}

    def _stop_one(self, c: Child, timeout_s: float) -> None:
        if c.proc.poll() is None:
            for sig, wait in ((signal.SIGINT, timeout_s), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
                try:
                    os.killpg(c.proc.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    c.proc.wait(wait)
                    break
                except subprocess.TimeoutExpired:
                    continue
        with self._cv:
            deadline = time.monotonic() + 5
            while c.exit_code is None and time.monotonic() < deadline:
                self._cv.wait(0.05)
        c.exit_code = c.proc.returncode if c.exit_code is None else c.exit_code
        c.log.close()

    def close(self) -> None:
        if self._liveliness_sub is not None:
            self._liveliness_sub.undeclare()

"""The opspace test harness (a pytest plugin, loaded with ``-p tests.harness``).

Gives every test an isolated CAN bus on a real transport and real OS processes on it:

* **vcan** where the kernel supports it: a fresh ``vcanN`` per test when running as root (created
  with ``ip link add ... type vcan`` and deleted afterwards), else the existing ``vcan0``;
* otherwise **udp_loopback** (``bus/transport/udp_loopback.py``) with its own multicast group
  and port per test, so parallel tests never see each other's frames.

The transport in use is printed in the report header and attached to every test as the
``can_transport`` property (visible in ``--junitxml`` output). Set ``OPSPACE_TEST_TRANSPORT`` to
``udp_loopback`` or ``vcan`` to force one.
"""

from __future__ import annotations

import itertools
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from bus.factory import BusConfig, open_bus, socketcan_available

REPO = Path(__file__).resolve().parents[1]
_counter = itertools.count(1)


def _can_create_vcan() -> bool:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return False
    name = f"opsprobe{os.getpid() % 10000}"
    ok = subprocess.run(["ip", "link", "add", "dev", name, "type", "vcan"], capture_output=True).returncode == 0
    if ok:
        subprocess.run(["ip", "link", "del", name], capture_output=True)
    return ok


@dataclass(frozen=True)
class Transport:
    kind: str  # "vcan" or "udp_loopback"
    create: bool  # vcan: may create interfaces per test
    reason: str


def detect_transport() -> Transport:
    forced = os.environ.get("OPSPACE_TEST_TRANSPORT")
    if forced == "udp_loopback":
        return Transport("udp_loopback", False, "forced by OPSPACE_TEST_TRANSPORT")
    creatable = _can_create_vcan()
    if creatable:
        return Transport("vcan", True, "vcan interfaces created per test")
    if socketcan_available("vcan0"):
        return Transport("vcan", False, "existing vcan0 (shared: not running as root)")
    if forced == "vcan":
        raise pytest.UsageError("OPSPACE_TEST_TRANSPORT=vcan but this kernel offers no vcan")
    return Transport("udp_loopback", False, "no SocketCAN vcan in this kernel")


_TRANSPORT: Transport | None = None


def transport() -> Transport:
    global _TRANSPORT
    if _TRANSPORT is None:
        _TRANSPORT = detect_transport()
    return _TRANSPORT


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pytest_report_header(config: pytest.Config) -> str:
    t = transport()
    return f"opspace CAN harness: {t.kind} ({t.reason})"


@pytest.fixture
def can_config(request: pytest.FixtureRequest) -> Iterator[BusConfig]:
    """A :class:`BusConfig` for a bus that only this test uses."""
    t = transport()
    request.node.user_properties.append(("can_transport", t.kind))
    n = next(_counter)
    if t.kind == "vcan" and t.create:
        name = f"vcan{os.getpid() % 1000}x{n}"[:15]
        subprocess.run(["ip", "link", "add", "dev", name, "type", "vcan"], check=True)
        subprocess.run(["ip", "link", "set", "dev", name, "mtu", "72"], check=True)  # CAN FD frames
        subprocess.run(["ip", "link", "set", "up", name], check=True)
        try:
            yield BusConfig(interface="socketcan", channel=name)
        finally:
            subprocess.run(["ip", "link", "del", name], capture_output=True)
    elif t.kind == "vcan":
        yield BusConfig(interface="socketcan", channel="vcan0")
    else:
        group = f"239.74.{(os.getpid() >> 8) % 250 + 1}.{(os.getpid() + n) % 250 + 1}"
        yield BusConfig(interface="udp_loopback", channel=f"{group}:{free_udp_port()}")


@pytest.fixture(scope="session")
def session_can_config() -> Iterator[BusConfig]:
    """One isolated bus shared by a session's scenario runs (each run uses it alone, in turn)."""
    t = transport()
    if t.kind == "vcan" and t.create:
        name = f"vcan{os.getpid() % 1000}s"
        subprocess.run(["ip", "link", "add", "dev", name, "type", "vcan"], check=True)
        subprocess.run(["ip", "link", "set", "dev", name, "mtu", "72"], check=True)
        subprocess.run(["ip", "link", "set", "up", name], check=True)
        try:
            yield BusConfig(interface="socketcan", channel=name, fd=True)
        finally:
            subprocess.run(["ip", "link", "del", name], capture_output=True)
    elif t.kind == "vcan":
        yield BusConfig(interface="socketcan", channel="vcan0", fd=True)
    else:
        yield BusConfig(interface="udp_loopback", channel=f"239.74.250.{os.getpid() % 250 + 1}:{free_udp_port()}", fd=True)


@pytest.fixture
def bus_pair(can_config: BusConfig):
    """Two independent bus handles on the test's bus (two 'nodes')."""
    a, b = open_bus(can_config), open_bus(can_config)
    try:
        yield a, b
    finally:
        a.shutdown()
        b.shutdown()


class Process:
    """A real OS process of the project (``python -m tools.cli ...``), logged to a file."""

    def __init__(self, args: list[str], log: Path, env: dict[str, str] | None = None) -> None:
        self.args = args
        self.log_path = log
        self._log = open(log, "wb")
        full_env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        from tools.supervisor import die_with_parent
        self.proc = subprocess.Popen([sys.executable, "-m", "tools.cli", *args], cwd=REPO, stdout=self._log,
                                     stderr=subprocess.STDOUT, env=full_env, start_new_session=True,
                                     preexec_fn=die_with_parent)

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def wait_for_output(self, text: str, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.output():
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"{self.args[0]}: {text!r} not seen within {timeout} s (exit {self.proc.poll()}):\n{self.output()[-4000:]}")

    def signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, sig)

    def wait_exit(self, timeout: float = 30.0) -> int:
        """For a process that ends on its own: its exit code (a SIGINT sent while it finalizes
        would kill it with the default handler, -2)."""
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{self.args[0]}: still running after {timeout} s:\n{self.output()[-4000:]}") from None
        self._log.close()
        return self.proc.returncode

    def stop(self, timeout: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.signal(signal.SIGKILL)
                self.proc.wait(5)
        self._log.close()
        return self.proc.returncode


@pytest.fixture
def spawn(tmp_path: Path):
    """Start project processes; all of them are stopped (SIGINT, then SIGKILL) at teardown."""
    procs: list[Process] = []

    def start(*args: str, name: str | None = None, env: dict[str, str] | None = None) -> Process:
        p = Process(list(args), tmp_path / f"{name or args[0]}-{len(procs)}.log", env)
        procs.append(p)
        return p

    yield start
    for p in procs:
        p.stop()


@pytest.fixture
def zenoh_router():
    """A real zenoh router session on a free loopback port; yields its endpoint."""
    from bus.topics import ZenohConfig
    from bus.zenoh_session import open_session
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = open_session(ZenohConfig(mode="router", connect=(), listen=(endpoint,)))
    try:
        yield endpoint
    finally:
        session.close()


@pytest.fixture
def zenoh_client(zenoh_router):
    """A client session connected to :func:`zenoh_router`."""
    from bus.topics import ZenohConfig
    from bus.zenoh_session import open_session
    session = open_session(ZenohConfig(mode="client", connect=(zenoh_router,)))
    try:
        yield session
    finally:
        session.close()


def bus_args(cfg: BusConfig) -> list[str]:
    """Command-line options that put a process on the test's bus."""
    args = ["--can-interface", cfg.interface, "--can-channel", cfg.channel, "--bitrate", str(cfg.bitrate)]
    args += ["--fd", "--data-bitrate", str(cfg.data_bitrate)] if cfg.fd else ["--no-fd"]
    return args

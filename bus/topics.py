"""zenoh key expressions (namespaced by robot) and the session configuration.

Every key lives under ``opspace/<robot>/``, so two stacks with different robot names share one
zenoh network without crosstalk. Keys that carry emulator ground truth are under
``.../plant/debug/`` and are never used by the controller: a real robot has no such topic.

By default every process is a zenoh client of the stack's router on ``tcp/127.0.0.1:7447``;
multicast scouting is always off, and shared memory (see :meth:`ZenohConfig.to_json5`), and
nothing listens on a non-loopback address unless the configuration says so (the distributed run).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Literal

from bus.errors import ConfigError

_ROBOT_NAME = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")
_ENDPOINT = re.compile(r"^(tcp|tls|udp|quic)/[^\s]+:\d{1,5}$")
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class Topics:
    """Key expressions of one robot's stack."""

    robot: str = "puma560"

    def __post_init__(self) -> None:
        if not _ROBOT_NAME.match(self.robot):
            raise ConfigError(f"robot.name: {self.robot!r} must be 1-64 characters of A-Z a-z 0-9 _ -")

    def key(self, *parts: str) -> str:
        return "/".join(("opspace", self.robot) + parts)

    # controller
    @property
    def joint_state(self) -> str:
        return self.key("servo", "joint_state")

    @property
    def coefficients(self) -> str:
        return self.key("params", "coefficients")

    @property
    def task_state(self) -> str:
        return self.key("servo", "task_state")

    @property
    def task_command(self) -> str:
        return self.key("servo", "task_command")

    @property
    def task_reply(self) -> str:
        return self.key("servo", "task_reply")

    @property
    def servo_events(self) -> str:
        return self.key("servo", "events")

    def timing(self, process: str) -> str:
        return self.key(process, "timing")

    def alive(self, process: str) -> str:
        return self.key("alive", process)

    @property
    def alive_all(self) -> str:
        return self.key("alive", "*")

    @property
    def control(self) -> str:
        """Supervisor -> processes: stop requests."""
        return self.key("control")

    # emulator ground truth (debug only)
    @property
    def plant_truth(self) -> str:
        return self.key("plant", "debug", "truth")

    @property
    def plant_events(self) -> str:
        return self.key("plant", "debug", "events")

    @property
    def bus_load(self) -> str:
        return self.key("plant", "bus_load")

    @property
    def everything(self) -> str:
        return self.key("**")


@dataclass(frozen=True)
class TlsConfig:
    root_ca_certificate: str = ""
    listen_certificate: str = ""
    listen_private_key: str = ""
    connect_certificate: str = ""
    connect_private_key: str = ""
    enable_mtls: bool = False


@dataclass(frozen=True)
class ZenohConfig:
    """How a process joins the stack's zenoh network."""

    mode: Literal["client", "peer", "router"] = "client"
    connect: tuple[str, ...] = (DEFAULT_ROUTER,)
    listen: tuple[str, ...] = ()
    tls: TlsConfig | None = None
    lease_ms: int = 10_000  # a peer silent this long (a stopped or hung process) is dropped

    def __post_init__(self) -> None:
        if not 200 <= self.lease_ms <= 600_000:
            raise ConfigError(f"zenoh.lease_ms: {self.lease_ms} is out of range; allowed: 200..600000")
        for option, endpoints in (("zenoh.connect", self.connect), ("zenoh.listen", self.listen)):
            for ep in endpoints:
                if not _ENDPOINT.match(ep):
                    raise ConfigError(f"{option}: {ep!r} is not a zenoh endpoint such as 'tcp/127.0.0.1:7447'")
        if self.mode == "client" and not self.connect:
            raise ConfigError("zenoh.connect: a client needs at least one endpoint to connect to")

    def as_router(self, listen: tuple[str, ...]) -> "ZenohConfig":
        return ZenohConfig(mode="router", connect=(), listen=listen, tls=self.tls, lease_ms=self.lease_ms)

    def to_json5(self) -> dict[str, str]:
        """Key -> JSON5 value pairs for ``zenoh.Config.insert_json5`` (pure: no zenoh import)."""
        out = {
            "mode": json.dumps(self.mode),
            "connect/endpoints": json.dumps(list(self.connect)),
            "listen/endpoints": json.dumps(list(self.listen)),
            "scouting/multicast/enabled": "false",
            "scouting/gossip/enabled": "false" if self.mode == "client" else "true",
            "transport/link/tx/lease": str(self.lease_ms),
            # no shared memory: every process would allocate a 16 MB pool for messages over 3 kB,
            # and a router maps its clients' pools and keeps them after they leave (the test
            # process's router grew 60 MB and 6 /dev/shm descriptors per scenario run)
            "transport/shared_memory/enabled": "false",
        }
        if self.tls is not None:
            t = self.tls
            tls = {"root_ca_certificate": t.root_ca_certificate, "enable_mtls": t.enable_mtls}
            for key in ("listen_certificate", "listen_private_key", "connect_certificate", "connect_private_key"):
                if getattr(t, key):
                    tls[key] = getattr(t, key)
            out["transport/link/tls"] = json.dumps(tls)
        return out

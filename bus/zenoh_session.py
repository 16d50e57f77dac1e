"""Open zenoh sessions from :class:`~bus.topics.ZenohConfig` (the only place sessions are made).

Multicast scouting is always off; endpoints are explicit. A process that cannot reach its
router gets an :class:`InitError` naming the endpoints, instead of silently running alone.
"""

from __future__ import annotations

import time

import zenoh

from bus.errors import InitError
from bus.topics import ZenohConfig


def congestion(lockstep: bool) -> zenoh.CongestionControl:
    """BLOCK in lockstep (nothing lost, nothing has a deadline), DROP in real time (a loop must
    never wait for a congested link; losing a telemetry record is the lesser evil)."""
    return zenoh.CongestionControl.BLOCK if lockstep else zenoh.CongestionControl.DROP


def zenoh_config(cfg: ZenohConfig) -> zenoh.Config:
    zc = zenoh.Config()
    for key, value in cfg.to_json5().items():
        zc.insert_json5(key, value)
    return zc


def open_session(cfg: ZenohConfig, retry_s: float = 10.0) -> zenoh.Session:
    """Open a session; a client retries for ``retry_s`` while its router starts."""
    deadline = time.monotonic() + retry_s
    last: Exception | None = None
    while True:
        try:
            return zenoh.open(zenoh_config(cfg))
        except Exception as exc:  # zenoh raises ZError (not exported as a stable type)
            last = exc
        if time.monotonic() >= deadline:
            raise InitError(f"cannot open a zenoh {cfg.mode} session (connect {list(cfg.connect)}, "
                            f"listen {list(cfg.listen)}): {last}") from last
        time.sleep(0.2)

"""The parameter evaluation level as a real process on a real zenoh session (a loopback router,
no scouting): what it rejects of its input - counted by reason, reported, never evaluated - and
that it goes on evaluating the good input after it."""

from __future__ import annotations

import json
import struct
import time
from pathlib import Path

import numpy as np

from bus import messages
from bus.topics import Topics
from controller.params.quantities import ModelQuantities
from robots.description import load_robot, with_payload

N = 6
HEADER = 12  # tag[4] | version u16 | n u16 | records u32 (bus/messages.py)


Q = np.array([0.0, 0.785, 3.14, 0.0, 0.785, 0.0])
PAYLOAD = (2.0, np.array([0.01, -0.02, 0.05]))  # kg, tool frame


def joint_state(cycle: int, n: int = N, payload_seq: int = 0) -> bytes:
    mass, com = PAYLOAD if payload_seq else (0.0, np.zeros(3))
    return messages.JOINT_STATE.encode({"seq": cycle // 10, "cycle": cycle, "t_s": cycle * 1e-3, "q_rad": Q[:n],
                                        "qd_rad_s": np.zeros(n), "tau_cmd_Nm": np.zeros(n), "evaluate": 1.0,
                                        "payload_seq": payload_seq, "payload_kg": mass, "payload_com_m": com}, n)


def test_params_rejects_malformed_joint_states_by_reason_and_evaluates_the_good_ones(spawn, zenoh_router,
                                                                                       zenoh_client, tmp_path: Path):
    topics = Topics()
    got: list[bytes] = []
    sub = zenoh_client.declare_subscriber(topics.coefficients, lambda s: got.append(s.payload.to_bytes()))
    params = spawn("params", "--lockstep", "--zenoh-connect", zenoh_router, "--out", str(tmp_path))
    params.wait_for_output("params ready", timeout=60)
    pub = zenoh_client.declare_publisher(topics.joint_state)
    time.sleep(0.5)  # the subscription reaches the router

    good = joint_state(40)
    nan_q = bytearray(good)
    struct.pack_into("<d", nan_q, HEADER + 3 * 8 + 8, float("nan"))  # q_rad[1]: seq, cycle, t_s come first
    old_version = bytearray(good)
    struct.pack_into("<H", old_version, 4, messages.JOINT_STATE.version + 1)
    bad = {
        "garbage": b"\x00garbage",
        "NaN in q": bytes(nan_q),
        "five joints": joint_state(41, n=5),
        "truncated": good[:-8],
        "another version": bytes(old_version),
    }
    for payload in bad.values():
        pub.put(payload)
    pub.put(good)
    pub.put(joint_state(50))
    pub.put(joint_state(60, payload_seq=1))  # the servo identified a payload: the model carries it
    deadline = time.monotonic() + 30.0
    while len(got) < 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)  # nothing else is coming
    sub.undeclare()
    assert params.stop() == 0

    # the two good joint states, each evaluated once, in order, at its own q and cycle
    decoded = [messages.COEFFICIENTS.decode(p, expect_n=N) for p in got]
    assert [int(c["cycle"]) for c in decoded] == [40, 50, 60]
    bare, loaded = ModelQuantities(load_robot()), ModelQuantities(with_payload(load_robot(), *PAYLOAD))
    assert np.allclose(decoded[1]["g_Nm"], bare.evaluate(Q, derivatives=False).g, rtol=1e-12, atol=1e-12)
    assert np.allclose(decoded[2]["g_Nm"], loaded.evaluate(Q, derivatives=False).g, rtol=1e-12, atol=1e-12)
    assert not np.allclose(decoded[1]["g_Nm"], decoded[2]["g_Nm"])
    assert "params: model payload 2.0000 kg" in params.output()
    assert np.allclose(decoded[0]["q_rad"], [0.0, 0.785, 3.14, 0.0, 0.785, 0.0])  # lockstep: no lookahead at qd = 0
    result = json.loads((tmp_path / "params-result.json").read_text())
    assert result["evaluations"] == 3
    rejected = result["rejected"]
    assert sum(rejected.values()) == len(bad), rejected
    reasons = " | ".join(rejected)
    for expected in ("JST1: 8 bytes is shorter than the 12-byte header", "JST1.q_rad: contains NaN or infinity",
                     "JST1: carries 5 joints, expected 6", "JST1: 220 bytes, expected 228", "JST1: schema version 3"):
        assert expected in reasons, (expected, rejected)
    log = params.output()
    assert log.count("params: rejected joint state:") == len(bad), log[-3000:]

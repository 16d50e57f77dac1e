"""tests/oracles/servo/watch.py (the oracle of the core's): the servo's rules for what the nodes say, each on its own (pure
functions; the scenarios in test_scenarios.py trip them through the real emulator)."""

from __future__ import annotations

import numpy as np

from bus.cia402 import FAULT_SOURCE, State, emcy_manufacturer
from bus.ids import NmtState
from tests.oracles.servo import watch


def test_feedback_loss_counts_silence_and_any_answer_resets_it():
    missing = np.zeros(6, dtype=int)
    answered = np.ones(6, dtype=bool)
    answered[3] = False  # drive 4 silent
    for k in range(39):
        missing = watch.feedback_silence(missing, answered)
        assert watch.feedback_loss(missing, 40) is None, k
    missing = watch.feedback_silence(missing, answered)
    assert watch.feedback_loss(missing, 40) == "feedback lost from drive 4 for 40 cycles"
    assert list(watch.feedback_silence(missing, np.ones(6, dtype=bool))) == [0] * 6  # a late frame is an answer too


def test_an_encoder_jump_is_a_sample_beyond_twice_the_top_speed_over_its_interval():
    """Over T a joint moves at most v_max T, and the prediction at most as far: an error up to
    2 v_max T + margin is motion (or a sample taken for its neighbour SYNC), past it a jump - per
    joint, with each joint's own interval (one predicted over 4 periods may be 4 times farther)."""
    e = np.zeros(6)
    e[2] = 0.0219  # 2 * 10 rad/s * 1 ms + 2 mrad = 0.022: within
    assert watch.encoder_jump(e, 0.001, 10.0, 0.002) is None
    e[2] = -0.0221
    assert watch.encoder_jump(e, 0.001, 10.0, 0.002) == (
        "joint 3: its sample is -0.0221 rad from the prediction after 1.0 ms, beyond the 0.0220 rad that "
        "10 rad/s allows (an encoder jump?)")
    over = np.full(6, 0.001)
    over[2] = 0.004  # joint 3 predicted over four periods: 0.082 allowed
    assert watch.encoder_jump(e, over, 10.0, 0.002) is None
    e[5] = 0.03  # joint 6 over one period: a jump, named even though joint 3's error is larger
    assert watch.encoder_jump(e, over, 10.0, 0.002, late=True).startswith("joint 6: its late sample is +0.0300 rad")


def test_a_drives_emcy_is_a_fault_named_by_code_and_source_and_code_0_is_none():
    sync_lost = (2, 0x8100, 0x11, emcy_manufacturer("sync", 1.5))
    assert watch.drive_emcy([(3, 0x0000, 0x00, bytes(5))], 6) is None  # "error reset / no error"
    assert watch.drive_emcy([(7, 0x8210, 0x11, bytes(5)), sync_lost], 6) == \
        "EMCY from drive 2: 0x8100 communication (source: sync), register 0x11"
    assert watch.drive_emcy([(7, 0x8210, 0x11, bytes(5))], 6) is None  # the sensor's is not the drives'


def test_the_other_nodes_emcys_are_listed_not_faults():
    emcy = [(7, 0x8210, 0x11, bytes([FAULT_SOURCE["pdo_length"], 0, 0, 0, 0])), (1, 0x8100, 0x11, bytes(5)),
            (7, 0x0000, 0x00, bytes(5))]
    assert watch.other_node_emcys(emcy, 6) == [(7, 0x8210, "0x8210 PDO length (source: pdo_length), register 0x11")]


def test_a_drive_in_fault_is_named():
    states = [State.OPERATION_ENABLED] * 6
    assert watch.drive_in_fault(states) is None
    states[4] = State.FAULT
    assert watch.drive_in_fault(states) == "drive 5 reports FAULT"


def test_a_heartbeat_that_is_not_operational_is_a_fault_naming_the_state():
    ok = [(1, NmtState.OPERATIONAL), (7, NmtState.PRE_OPERATIONAL)]  # the sensor's state is not the drives'
    assert watch.heartbeat_state(ok, 6) is None
    assert watch.heartbeat_state(ok + [(3, NmtState.BOOTUP)], 6) == "drive 3: its heartbeat reports NMT BOOTUP"
    assert watch.heartbeat_state([(2, 0x33)], 6) == "drive 2: its heartbeat reports NMT state 0x33 (not CiA 301's)"


def test_heartbeat_silence_after_the_timeout_of_each_drives_own_producer_time():
    producer = {1: 100, 2: 50, 3: 0}  # drive 3 sends none: never judged
    seen = {1: 1000, 2: 1000}  # the SYNC count when each was last heard; drive 3 never
    period = 0.001
    assert watch.heartbeat_silence(producer, seen, 1150, period, 3.0) is None  # 150 ms: drive 2 at 150, not over
    assert watch.heartbeat_silence(producer, seen, 1151, period, 3.0) == \
        "drive 2: no heartbeat for 151 ms (its producer time 50 ms)"
    assert watch.heartbeat_silence(producer, {1: 1000, 2: 1150}, 1301, period, 3.0) == \
        "drive 1: no heartbeat for 301 ms (its producer time 100 ms)"
    assert watch.heartbeat_silence(producer, seen, 10**6, period, 0.0) is None  # off
    assert watch.heartbeat_silence({1: 100}, {}, 10**6, period, 3.0) is None  # never heard: not judged

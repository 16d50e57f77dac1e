"""The servo's per-phase cycle timing (controller/servo/phases.py), on a scripted clock."""

import pytest

from controller.servo.phases import PHASES, SLOWEST, CyclePhases


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def cycle(ph: CyclePhases, clock: Clock, k: int, steps: list[tuple[str, float]]) -> None:
    ph.start()
    for phase, dt in steps:
        clock.t += dt
        ph.mark(phase)
    ph.end(k)


def test_each_mark_books_the_time_since_the_last_and_a_phase_may_come_twice():
    clock = Clock()
    ph = CyclePhases(clock=clock)
    ph.start()
    clock.t += 50e-6
    ph.mark("drain")
    clock.t += 20e-6
    ph.mark("estimate")
    clock.t += 100e-6
    ph.mark("law")
    clock.t += 30e-6
    ph.mark("estimate")
    assert ph["drain"] == pytest.approx(50e-6)
    assert ph["estimate"] == pytest.approx(50e-6)
    assert ph["law"] == pytest.approx(100e-6)
    assert ph["collect"] == 0.0
    with pytest.raises(KeyError):
        ph.mark("nap")


def test_percentiles_cover_the_cycles_ended_and_the_slowest_are_kept_in_order():
    clock, cpu = Clock(), Clock()
    ph = CyclePhases(window=64, clock=clock, cpu_clock=cpu)
    assert ph.percentiles_us() == {} and ph.slowest() == []
    for k in range(1, 101):  # more cycles than the window: the last 64 count
        ph.start()
        cpu.t += 5e-6 if k == 100 else 100e-6  # the last: off the CPU for most of its 110 us
        for phase, dt in (("drain", 10e-6), ("law", k * 1e-6)):
            clock.t += dt
            ph.mark(phase)
        ph.end(k)
    assert ph.last_cpu_s == pytest.approx(5e-6)  # the last cycle's, for its timing record (cpu_s)
    pc = ph.percentiles_us()
    assert set(pc) == {*PHASES, "cpu"}
    assert pc["drain"] == {"p50": 10.0, "p99": 10.0}
    assert pc["law"]["p50"] == pytest.approx(68.5)  # cycles 37..100
    assert pc["collect"] == {"p50": 0.0, "p99": 0.0}
    assert pc["cpu"]["p50"] == pytest.approx(100.0)
    slow = ph.slowest()
    assert [s["cycle"] for s in slow] == list(range(100, 100 - SLOWEST, -1))
    assert slow[0] == {"cycle": 100, "total_us": 110, "cpu_us": 5,
                       "phases_us": {**dict.fromkeys(PHASES, 0), "drain": 10, "law": 100}}
    assert slow[1]["cpu_us"] == 100


def test_a_new_cycle_starts_from_zero():
    clock = Clock()
    ph = CyclePhases(clock=clock)
    cycle(ph, clock, 1, [("sync", 1e-3)])
    ph.start()
    assert ph["sync"] == 0.0

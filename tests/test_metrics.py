"""Episode metrics against hand-computed values on a scripted sequence of steps."""

import math

import pytest

from mdrc_rl.envs.metrics import EpisodeMetrics

PLANNED = [
    ("a", 0.0, "passenger"),
    ("b", 2.0, "passenger"),
    ("c", 3.0, "emergency"),
    ("late", 20.0, "passenger"),  # planned after the episode: not counted
]


def scripted() -> EpisodeMetrics:
    m = EpisodeMetrics(PLANNED, begin=0.0, end=10.0)
    # a departs on time and arrives at 6; b is held back 2 s at insertion and arrives at 9;
    # c departs at 4 and is still driving at the end.
    m.record_step(1.0, ["a"], [], halting=0, on_incoming=1)
    m.record_step(2.0, [], [], halting=1, on_incoming=1)
    m.record_step(3.0, [], [], halting=1, on_incoming=1)
    m.record_step(4.0, ["b", "c"], [], halting=0, on_incoming=3)
    m.record_step(5.0, [], [], halting=2, on_incoming=2, teleports=1)
    m.record_step(6.0, [], ["a"], halting=1, on_incoming=2)
    m.record_step(7.0, [], [], halting=0, on_incoming=1)
    m.record_step(8.0, [], [], halting=0, on_incoming=1)
    m.record_step(9.0, [], ["b"], halting=0, on_incoming=0)
    m.record_step(10.0, [], [], halting=0, on_incoming=0)
    m.record_decision(3.0)
    m.record_decision(1.0)
    m.record_emergency_waiting({"c": 2.0})
    return m


def test_att_counts_insertion_delay_and_unfinished_vehicles():
    s = scripted().summary()
    # a: 6 - 0; b: 9 - 2 (2 s of insertion delay included); c: unfinished, 10 - 3.
    assert s["att"] == pytest.approx((6 + 7 + 7) / 3)
    assert s["vehicles_planned"] == 3
    # SUMO's arrived-only duration uses the actual departure: a 6 - 1, b 9 - 4.
    assert s["sumo_duration_arrived"] == pytest.approx((5 + 5) / 2)
    assert s["throughput"] == 2
    assert s["teleports"] == 1


def test_waiting_and_benchmark_att():
    s = scripted().summary()
    assert s["awt"] == pytest.approx(5 / 3)  # 5 vehicle-seconds halting, 3 entered
    assert s["att_bench"] == pytest.approx(12 / 3)  # 12 vehicle-seconds on incoming lanes
    assert s["mean_waiting_vehicles"] == pytest.approx(2.0)


def test_per_class_split():
    pc = scripted().summary()["per_class"]
    assert pc["emergency"]["att"] == pytest.approx(7.0)
    assert pc["emergency"]["awt"] == pytest.approx(2.0)
    assert pc["regular"]["att"] == pytest.approx(6.5)
    assert pc["regular"]["awt"] == pytest.approx((5 - 2) / 2)


def test_empty_and_invalid_episodes():
    m = EpisodeMetrics([], begin=0.0, end=10.0)
    assert math.isnan(m.summary()["att"])
    with pytest.raises(ValueError, match="must be after"):
        EpisodeMetrics([], begin=5.0, end=5.0)

"""The plan check of the recovery service (``mdrc_rl.serving.plan``): whatever the controller recommends, what
reaches the signal stays in its plan; checked on random plans and recommendation sequences (hypothesis) and on a
real scenario's plan."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mdrc_rl.serving.plan import REASONS, PlanGuard, SignalPlan


@st.composite
def plans_and_cycles(draw):
    n = draw(st.integers(1, 4))
    phases = [draw(st.lists(st.integers(0, 7), min_size=1, max_size=8, unique=True)) for _ in range(n)]
    min_green = draw(st.sampled_from([0.0, 5.0, 10.0]))
    max_green = draw(st.sampled_from([None, min_green + 5.0, 60.0]))
    plan = SignalPlan(phases, min_green=min_green, max_green=max_green, yellow=draw(st.sampled_from([0.0, 3.0, 5.0])),
                      all_red=draw(st.sampled_from([0.0, 2.0])))  # fmt: skip
    steps = draw(st.lists(st.tuples(st.sampled_from([1.0, 2.5, 5.0, 15.0]),
                                    st.lists(st.one_of(st.integers(-2, 9), st.none(), st.just("x"), st.just(True)),
                                             min_size=n, max_size=n)), min_size=1, max_size=60))  # fmt: skip
    return plan, steps


@settings(max_examples=300, deadline=None)
@given(plans_and_cycles())
def test_every_decision_stays_in_the_plan_whatever_is_recommended(case):
    plan, steps = case
    guard, now = PlanGuard(plan, start=0.0), 0.0
    green_since = [0.0] * len(plan.phases)  # when each intersection's current green began
    clearing_until = [-1.0] * len(plan.phases)
    shown = [row[0] for row in plan.phases]
    for dt, recommended in steps:
        now += dt
        for i, d in enumerate(guard.decide(recommended, now)):
            assert d.phase in plan.phases[i] and (d.reason is None or d.reason in REASONS)
            if now < clearing_until[i]:  # a clearance is never cut short or redirected
                assert not d.changed and d.phase == shown[i] and d.reason == "in_clearance"
                continue
            green = now - green_since[i]
            if d.changed:
                assert d.phase != shown[i] and green >= plan.min_green  # the green it ends lasted its minimum
                assert d.clearance_until == pytest.approx(now + plan.yellow + plan.all_red)
                shown[i], clearing_until[i], green_since[i] = d.phase, d.clearance_until, d.clearance_until
            else:
                assert d.phase == shown[i]
                if plan.max_green is not None and len(plan.phases[i]) > 1:
                    assert green < plan.max_green  # kept past max green: never
            r = recommended[i]
            valid = isinstance(r, int) and not isinstance(r, bool) and r in plan.phases[i]
            if valid and d.reason is None:
                assert d.phase == r  # passed on as given when it could be
            if not valid:
                assert d.reason is not None  # an unusable recommendation is always said


@pytest.mark.sumo
def test_a_real_scenario_gives_its_plan_and_a_plan_file_round_trips(tmp_path):
    from mdrc_rl.envs import TrafficSignalEnv

    env = TrafficSignalEnv("grid2x2", episode_seconds=60)
    try:
        plan = SignalPlan.from_env(env, max_green=90.0)
    finally:
        env.close()
    assert plan.ids == tuple(env.tls_ids) and plan.yellow == 5.0 and plan.min_green == 10.0
    assert all(row and set(row) <= set(range(len(env.phase_names))) for row in plan.phases)
    path = tmp_path / "plan.json"
    path.write_text(json.dumps(plan.to_json()))
    assert SignalPlan.from_file(path) == plan
    wanted = np.array([row[-1] for row in plan.phases])  # numpy integers, as a controller's action tensor gives
    decisions = PlanGuard(plan).decide(wanted, 20.0)
    assert [d.phase for d in decisions] == wanted.tolist()
    assert [d.changed for d in decisions] == [len(row) > 1 for row in plan.phases]


@pytest.mark.parametrize(("change", "message"), [
    ({"phases": [[]]}, "at least one"),
    ({"phases": [[0, 0]]}, "distinct"),
    ({"min_green": -1.0}, "min_green must be"),
    ({"yellow": float("nan")}, "yellow must be"),
    ({"max_green": 5.0}, "max_green must be"),
    ({"ids": ["a", "a"]}, "ids must name"),
])  # fmt: skip
def test_a_bad_plan_is_refused_with_what_was_wrong(change, message):
    with pytest.raises(ValueError, match=message):
        SignalPlan(**{"phases": [[0, 1]], "min_green": 10.0, **change} if "ids" not in change else
                   {"phases": [[0, 1], [0]], "min_green": 10.0, **change})  # fmt: skip


def test_a_file_that_is_not_a_plan_is_refused(tmp_path):
    bad = tmp_path / "plan.json"
    for text in ("{", json.dumps({"phases": [[0]], "green": 3}), json.dumps([1, 2])):
        bad.write_text(text)
        with pytest.raises(ValueError, match="is not a signal plan"):
            SignalPlan.from_file(bad)
    with pytest.raises(ValueError, match="one recommended phase per intersection"):
        PlanGuard(SignalPlan([[0, 1]])).decide([0, 1], 1.0)
    with pytest.raises(ValueError, match="start phase 3 is not in its plan"):
        PlanGuard(SignalPlan([[0, 1]]), phases=[3])

"""The lower anchor (``mdrc_rl.transforms.conservation_floor``): its bound on SUMO, the projection, the chain, the attack."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from mdrc_rl import keys
from mdrc_rl.controllers import make_controller
from mdrc_rl.envs import TrafficSignalEnv
from mdrc_rl.envs.flows import RELATIONS
from mdrc_rl.transforms import MDRCDefense
from mdrc_rl.transforms.conservation import RoadAnchor
from mdrc_rl.transforms.conservation_floor import ConservationFloor, floor_elements, raise_to_sum
from mdrc_rl.transforms.defense_factory import make_defense, needs_road_flows, recovery_of

#: The features the bound is checked on: the controllers' two, and the halting and outgoing queues they stand for.
FEATURES = ("pressure", "running", "queue", "outgoing_queue")


@pytest.fixture(scope="module")
def episode():
    """Half an hour of jinan_2 (grid2x2's roads are too short for a vehicle to stay 60 s) under Advanced-MaxPressure."""
    env = TrafficSignalEnv("jinan_2", features=FEATURES, road_flows=True, episode_seconds=1800)
    try:
        policy = make_controller("advanced_max_pressure", env)
        with torch.no_grad():
            td = TransformedEnv(env, RoadAnchor()).rollout(10_000, policy, break_when_any_done=True)
        return td
    finally:
        env.close()


def _states(td):
    return [td[0].exclude(keys.NEXT), *td[keys.NEXT].unbind(0)]


def _per_approach(x: torch.Tensor) -> torch.Tensor:
    return x.reshape(x.shape[0], 4, 3).sum(-1)


def test_the_roads_say_what_feeds_them():
    env = TrafficSignalEnv("grid2x2", features=FEATURES, road_flows=True, episode_seconds=60)
    try:
        roads = env.reset()[keys.ROADS]
    finally:
        env.close()
    assert set(RELATIONS) <= set(roads.keys())
    fed = roads["upstream"] >= 0
    # every road a controlled intersection's movements feed has lanes and at least one feeding channel
    assert bool((roads["feeders"][fed] > 0).all()) and bool((roads["lanes"][fed] > 0).all())
    assert bool((roads["feeders"][~fed] == 0).all())
    assert int(roads["feeders"].max()) < 1 << 12


def test_on_sumo_the_fed_roads_bound_the_outgoing_queue_and_old_vehicles_are_counted(episode):
    """Per anchored approach and decision: the halting vehicles per lane its movements feed are at most the loops' vehicles
    per lane there, and its running plus halting vehicles are at least those on the road for 60 s (less the tolerance)."""
    worst_fed, worst_old, checked, most_old = 0.0, 0.0, 0, 0.0
    for state in _states(episode)[1:]:
        obs, fed, old = state[keys.OBSERVATION], state[keys.ROAD_FED], state[keys.ROAD_COUNT_OLD]
        anchored = ~old.isnan()
        out_queue = _per_approach(obs[..., 3])
        worst_fed = max(worst_fed, float((out_queue - fed).max()))
        held = _per_approach(obs[..., 1] + obs[..., 2])
        worst_old = max(worst_old, float((old - held)[anchored].max()))
        floor = ConservationFloor(("pressure", "running"), tolerance=3.0)
        bound = floor.bound(state)  # the pressure floor: running + pressure >= old - fed - tolerance
        assert bool((_per_approach(obs[..., 0] + obs[..., 1])[anchored] >= bound[anchored] - 1e-4).all())
        checked += int(anchored.sum())
        most_old = max(most_old, float(old[anchored].max()))
    assert checked > 3000 and most_old >= 5.0  # 34 anchored approaches, some with old vehicles on them
    assert worst_fed <= 1e-4  # halting <= vehicles, lane by lane: exact (no loop misses a vehicle here)
    assert worst_old <= 3.0  # the default tolerance: old vehicles still moving beyond 167 m (2.0 measured)


def test_clean_readings_are_above_the_floor_and_left_as_they_are(episode):
    floor = ConservationFloor(("pressure", "running"), tolerance=3.0)
    for state in _states(episode):
        td = state.clone().set(keys.OBSERVATION, state[keys.OBSERVATION][..., :2].clone())
        before = td[keys.OBSERVATION].clone()
        assert torch.equal(floor(td)[keys.OBSERVATION], before)


def test_a_deflated_busy_approach_is_raised_to_the_floor_and_moves_towards_the_truth(episode):
    floor = ConservationFloor(("pressure", "running"), tolerance=3.0)
    raised = 0
    for state in _states(episode)[20:]:
        clean = state[keys.OBSERVATION][..., :2]
        attacked = (clean - 4.0).clone()  # every element of every approach deflated by the budget
        td = state.clone().set(keys.OBSERVATION, attacked.clone())
        out = floor(td)[keys.OBSERVATION]
        bound = floor.bound(state)
        anchored = ~bound.isnan()
        sums = _per_approach(out.sum(-1))
        assert bool((sums[anchored] >= bound[anchored] - 1e-4).all())
        # a projection onto a convex set holding the truth: never further from it
        assert float((out - clean).norm()) <= float((attacked - clean).norm()) + 1e-4
        raised += int((sums > _per_approach(attacked.sum(-1)) + 1e-6).sum())
    assert raised > 0


def test_raise_to_sum_is_the_euclidean_projection_with_caps():
    gen = torch.Generator().manual_seed(0)
    values = torch.randn(64, 6, generator=gen) * 3
    bound = torch.randn(64, generator=gen) * 6
    free = torch.ones(64, 6, dtype=torch.bool)
    out = raise_to_sum(values, bound, free)
    assert bool((out.sum(-1) >= torch.minimum(bound, values.sum(-1).maximum(bound)) - 1e-4).all())
    met = values.sum(-1) >= bound
    assert torch.equal(out[met], values[met])
    # the projection onto a half-space moves along its normal: one common raise per row
    step = out - values
    assert bool((step.amax(-1) - step.amin(-1) <= 1e-5).all())
    cap = values + 1.0
    capped = raise_to_sum(values, bound, free, cap)
    assert bool((capped <= cap + 1e-5).all())
    reach = cap.sum(-1) >= bound
    assert bool((capped.sum(-1)[reach] >= bound[reach] - 1e-3).all())
    assert torch.equal(raise_to_sum(values, torch.full((64,), float("nan")), free), values)
    part = free.clone()
    part[:, :2] = False
    assert torch.equal(raise_to_sum(values, bound, part)[:, :2], values[:, :2])


def test_floor_elements_settings_and_what_it_needs():
    assert floor_elements(("pressure", "running")) == ((1, 0), "pressure")
    assert floor_elements(("running", "queue")) == ((0, 1), "queue")
    assert floor_elements(("count", "running")) == ((0,), "count")
    with pytest.raises(ValueError, match="needs count, or running"):
        floor_elements(("pressure", "raw_pressure"))
    with pytest.raises(ValueError, match="tolerance must be a number >= 0"):
        ConservationFloor(("pressure", "running"), tolerance=-1.0)
    floor = ConservationFloor(("pressure", "running"), tolerance=1.0)
    bare = TensorDict({keys.OBSERVATION: torch.zeros(2, 12, 2)}, [])
    with pytest.raises(KeyError, match="RoadAnchor"):
        floor(bare)
    with pytest.raises(KeyError, match="feeders and lanes"):
        floor(bare.set(keys.ROAD_COUNT_OLD, torch.zeros(2, 4)))
    # a queue floor needs no fed roads: running + queue >= old
    queue = ConservationFloor(("running", "queue"), tolerance=0.0)
    out = queue(TensorDict({keys.OBSERVATION: torch.zeros(2, 12, 2), keys.ROAD_COUNT_OLD: torch.full((2, 4), 6.0)}, []))
    assert torch.allclose(_per_approach(out[keys.OBSERVATION].sum(-1)), torch.full((2, 4), 6.0))


def test_the_defense_option_builds_the_stage_and_asks_for_road_flows():
    assert needs_road_flows({"name": "mdrc", "floor": 3.0}, None)
    chain = recovery_of(make_defense("mdrc_paper:noise_std=estimate,trust_radius=4.0,floor=3.0", ("pressure", "running")))
    names = [type(stage).__name__ for stage in chain]
    assert names.index("RoadAnchor") < names.index("MDRCRecovery") < names.index("TrustBox") < names.index("ConservationFloor")
    assert chain.floor == 3.0 and chain.needs_road_flows and "floor=3.0" in repr(chain)
    assert chain._stage(ConservationFloor).radius == 4.0  # capped at the trust box
    with_box = recovery_of(make_defense("mdrc:floor=3.0", ("pressure", "running")))
    names = [type(stage).__name__ for stage in with_box]
    assert names.index("ConservationFloor") < names.index("ConservationBox")  # the upper box has the last word
    with pytest.raises(ValueError, match="floor must be a number >= 0"):
        MDRCDefense(chain.recovery.model, floor=-2.0)

"""Road flows (``road_flows=True``, ``mdrc_rl.envs.flows``): vehicle conservation on real SUMO episodes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mdrc_rl import keys
from mdrc_rl.controllers import make_controller
from mdrc_rl.envs import TrafficSignalEnv
from mdrc_rl.envs.flows import COUNTS

FEATURES = ("pressure", "running", "count")


@pytest.fixture(scope="module")
def episode():
    """A whole grid2x2 episode under Advanced-MaxPressure, with the count feature and road flows."""
    env = TrafficSignalEnv("grid2x2", features=FEATURES, road_flows=True)
    try:
        policy = make_controller("advanced_max_pressure", env)
        with torch.no_grad():
            td = env.rollout(10_000, policy, break_when_any_done=True)
        return {"td": td, "metrics": env.episode_metrics(), "upstream_channels": env.upstream_channels,
                "edges": env.flows.edges}  # fmt: skip
    finally:
        env.close()


def _roads(td):
    """Per decision (reset first), every road entry as int64 numpy (T + 1, R)."""
    first, rest = td[keys.ROADS], td[keys.NEXT, keys.ROADS]
    return {k: np.concatenate([first[k][:1].numpy(), rest[k].numpy()]) for k in first.keys()}  # noqa: SIM118 (iterating a TensorDict walks its batch)


def test_every_road_balances_exactly_at_every_decision(episode):
    roads = _roads(episode["td"])
    came = roads["entered"] + roads["departed"] + roads["teleported_in"]
    gone = roads["left"] + roads["arrived"] + roads["teleported_out"]
    assert (np.diff(roads["on"], axis=0) == (came - gone)[1:]).all()
    assert (roads["on"] >= 0).all() and all((roads[k] >= 0).all() for k in COUNTS)
    assert all((roads[k][0] == 0).all() for k in COUNTS)  # nothing is counted before the first interval
    # every vehicle that entered the network came onto at least one road, and most crossed a junction
    assert roads["entered"].sum() + roads["departed"].sum() >= episode["metrics"]["vehicles_entered"] > 300
    assert roads["left"].sum() > episode["metrics"]["vehicles_entered"]


def test_the_vehicles_on_an_approach_road_are_the_count_feature_over_its_channels(episode):
    """Two readings of the same road: the loops' balance and the lanes the controller's features read."""
    td = episode["td"]
    roads = _roads(td)
    count = torch.cat([td[keys.OBSERVATION][:1], td[keys.NEXT, keys.OBSERVATION]])[..., 2].numpy()  # (T+1, N, 12)
    checked = 0
    for r in range(len(episode["edges"])):
        i, a = roads["downstream"][0, r], roads["approach"][0, r]
        if i < 0:
            continue
        assert (roads["downstream"][:, r] == i).all()
        on_approach = count[:, i, 3 * a : 3 * a + 3].sum(-1)
        np.testing.assert_allclose(on_approach, roads["on"][:, r], atol=1e-4)  # shared lanes split in equal shares
        checked += 1
    assert checked == 16  # grid2x2: 4 junctions x 4 approaches, one road each


def test_what_leaves_a_junction_s_approaches_enters_its_exits(episode):
    """Across a junction: cumulative stop-bar counts minus the exits' entry counts = vehicles inside it, >= 0 and few."""
    roads = _roads(episode["td"])
    n_agents = int(max(roads["downstream"].max(), roads["upstream"].max())) + 1
    for i in range(n_agents):
        into = roads["left"][:, roads["downstream"][0] == i].sum(-1).cumsum()
        out_of = roads["entered"][:, roads["upstream"][0] == i].sum(-1).cumsum()
        inside = into - out_of
        assert inside.min() >= 0 and inside.max() <= 12, (i, inside.min(), inside.max())
        assert into[-1] > 100


def test_relations_agree_with_the_layout_s_upstream_channels(episode):
    """A road with a controlled intersection at both ends is exactly an approach the layout says is fed."""
    roads = _roads(episode["td"])
    fed = episode["upstream_channels"].any(-1)  # (N, 4, N)
    for r in range(len(episode["edges"])):
        j, i, a = roads["upstream"][0, r], roads["downstream"][0, r], roads["approach"][0, r]
        if i >= 0 and j >= 0:
            assert fed[i, a, j]
        elif i >= 0:  # no controlled intersection upstream: the layout feeds that approach from none
            assert not fed[i, a].any()
    border = roads["upstream"][0] < 0
    assert roads["departed"][:, border].sum() > 0  # grid2x2's trips start on its border roads


def test_counting_flows_changes_nothing_in_the_simulation(episode):
    env = TrafficSignalEnv("grid2x2", features=FEATURES)
    try:
        policy = make_controller("advanced_max_pressure", env)
        with torch.no_grad():
            td = env.rollout(10_000, policy, break_when_any_done=True)
        metrics = env.episode_metrics()
    finally:
        env.close()
    assert keys.ROADS not in td.keys()  # noqa: SIM118
    assert torch.equal(td[keys.NEXT, keys.OBSERVATION], episode["td"][keys.NEXT, keys.OBSERVATION])
    assert metrics == episode["metrics"]


def test_road_flows_must_be_a_bool():
    with pytest.raises(TypeError, match="road_flows must be True or False"):
        TrafficSignalEnv("grid2x2", episode_seconds=60, road_flows="yes")

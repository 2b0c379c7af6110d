"""The conservation box's cut spread to the border approaches (``defense.conservation_spread``)."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import TransformedEnv

from mdrc_rl import keys
from mdrc_rl.controllers import make_controller
from mdrc_rl.envs import TrafficSignalEnv
from mdrc_rl.runs.episode import defense_label, run_episode
from mdrc_rl.transforms.conservation import (
    ConservationBox,
    RoadAnchor,
    project_positive_sum,
    spread_to_border,
)
from mdrc_rl.transforms.defense_factory import make_defense, recovery_of

FEATURES = ("pressure", "running")
NAN = float("nan")


def _spread(rows, limit):
    rows, limit = torch.tensor(rows), torch.tensor(limit)
    return spread_to_border(rows, project_positive_sum(rows, limit), limit)


def test_the_border_is_lowered_by_the_least_cut_where_every_anchored_approach_was_cut():
    # anchored approaches cut by 1.0, 0.5 and 1.5 (rows of two elements); the border one by the least, 0.5
    rows = [[[2.0, 2.0], [1.5, 1.5], [2.5, 2.5], [3.0, 0.2]]]
    cut, spread = _spread(rows, [[2.0, 2.0, 2.0, NAN]])
    assert torch.allclose(cut[0, :3], torch.tensor([[1.0, 1.0], [1.0, 1.0], [1.0, 1.0]]))
    assert torch.allclose(cut[0, 3], torch.tensor([2.5, 0.0]))  # cut at 0, never below
    assert spread.tolist() == [[False, False, False, True]]


def test_one_anchored_approach_inside_its_bound_leaves_the_border_alone():
    rows = [[[2.0, 2.0], [0.5, 0.5], [2.0, 2.0], [3.0, 3.0]]]  # the second anchored approach is inside its bound
    cut, spread = _spread(rows, [[2.0, 2.0, 2.0, NAN]])
    assert torch.equal(cut[0, 3], torch.tensor([3.0, 3.0])) and not bool(spread.any())


def test_an_empty_anchored_approach_does_not_veto_and_no_anchored_one_means_no_spread():
    rows = [[[2.0, 2.0], [0.0, -1.0], [2.0, 2.0], [3.0, -2.0]]]  # the second counts nothing: it says nothing either way
    cut, spread = _spread(rows, [[2.0, 2.0, 2.0, NAN]])
    assert torch.allclose(cut[0, 3], torch.tensor([2.0, -2.0])) and spread.tolist() == [[False, False, False, True]]
    border_only = [[[2.0, 2.0], [2.0, 2.0], [2.0, 2.0], [2.0, 2.0]]]
    cut, spread = _spread(border_only, [[NAN, NAN, NAN, NAN]])
    assert torch.equal(cut, torch.tensor(border_only)) and not bool(spread.any())


def test_intersections_are_spread_apart():
    rows = [[[2.0, 2.0], [2.0, 2.0], [2.0, 2.0], [2.0, 2.0]], [[2.0, 2.0], [0.5, 0.5], [2.0, 2.0], [2.0, 2.0]]]
    limit = [[2.0, 2.0, 2.0, NAN], [2.0, 2.0, 2.0, NAN]]
    cut, spread = _spread(rows, limit)
    assert spread.tolist() == [[False, False, False, True], [False, False, False, False]]
    assert torch.allclose(cut[0, 3], torch.tensor([1.0, 1.0])) and torch.equal(cut[1, 3], torch.tensor([2.0, 2.0]))


@pytest.fixture(scope="module")
def states():
    """The decisions of a grid2x2 episode under Advanced-MaxPressure, each with its loops' counts."""
    env = TrafficSignalEnv("grid2x2", features=FEATURES, road_flows=True, episode_seconds=900)
    try:
        tenv = TransformedEnv(env, RoadAnchor())
        with torch.no_grad():
            td = tenv.rollout(10_000, make_controller("advanced_max_pressure", env), break_when_any_done=True)
    finally:
        env.close()
    return list(td[keys.NEXT].unbind(0))[20:]


def _lift(state, offset):
    lifted = state.clone()
    lifted.set(keys.OBSERVATION, lifted[keys.OBSERVATION] + offset)
    return lifted


def test_a_common_offset_stays_closer_to_common_with_the_spread(states):
    """grid2x2: every intersection has two border approaches. A +1 on every element is cut on the anchored two only;
    with the spread the border two lose as much as the anchored one that lost least, and no clean state moves."""
    plain, spread = ConservationBox(FEATURES, 2.0), ConservationBox(FEATURES, 2.0, spread=True)
    gaps, fired = {"plain": [], "spread": []}, 0
    for state in states:
        assert torch.equal(spread.recover(state.clone(), True)[keys.OBSERVATION], plain.recover(state.clone(), True)[keys.OBSERVATION])
        border = state[keys.ROAD_COUNT].isnan().repeat_interleave(3, -1)  # (N, 12): the channels of a border approach
        lifted = _lift(state, 1.0)
        for name, box in (("plain", plain), ("spread", spread)):
            left = box.recover(lifted.clone(), True)[keys.OBSERVATION] - state[keys.OBSERVATION]  # what is left of the offset
            gaps[name].append(float(left[border].mean() - left[~border].mean()))
        fired = spread.stats["box_spread"]
    assert fired > 0 and plain.stats["box_spread"] == 0
    mean = {name: sum(g) / len(g) for name, g in gaps.items()}
    assert mean["plain"] > 0.2 and 0.0 <= mean["spread"] < 0.25 * mean["plain"]


def test_the_option_builds_the_box_keeps_old_keys_and_refuses_a_non_bool():
    defense = recovery_of(make_defense({"name": "mdrc", "conservation": 2.0, "conservation_spread": True}, FEATURES))
    assert defense.conservation_spread and "conservation_spread=True" in repr(defense)
    assert "spread=True" in repr(defense._stage(ConservationBox))
    assert not recovery_of(make_defense({"name": "mdrc", "conservation": 2.0}, FEATURES)).conservation_spread
    cfg = {"name": "mdrc", "noise_std": "estimate", "conservation": 2.0}
    assert defense_label({**cfg, "conservation_spread": True}) == defense_label(cfg).replace("_conserve2", "_conserve2_spread")
    assert defense_label({**cfg, "conservation_spread": False}) == defense_label(cfg)
    with pytest.raises(TypeError, match="conservation_spread must be a bool"):
        make_defense({"name": "mdrc", "conservation": 2.0, "conservation_spread": 1.0}, FEATURES)
    with pytest.raises(TypeError, match="spread must be a bool"):
        ConservationBox(FEATURES, 2.0, spread="yes")


def test_in_closed_loop_the_spread_fires_under_a_small_bias_and_never_on_clean_traffic(grid2x2):
    env = {"episode_seconds": 300}
    on = run_episode("grid2x2", "advanced_max_pressure", 0, attack="bias:scale=1.0", defense="mdrc:conservation_spread=true",
                     progress=False, **env)  # fmt: skip
    assert on["box_spread"] > 0 and on["conservation_cut"] > 0
    clean = run_episode("grid2x2", "advanced_max_pressure", 0, defense="mdrc:conservation_spread=true", progress=False, **env)
    assert clean["box_spread"] == 0


def test_no_approach_is_lowered_by_more_than_the_least_anchored_cut_nor_pushed_up():
    """The bound that keeps the spread from being a door, on random readings and loops: a border approach loses at most
    what every anchored approach of its intersection lost, never goes up, and no anchored approach moves at all."""
    gen = torch.Generator().manual_seed(0)
    rows = torch.randn(200, 5, 4, 6, generator=gen) * 3.0  # 200 decisions, 5 intersections, 4 approaches, 6 elements
    limit = torch.rand(200, 5, 4, generator=gen) * 10.0
    limit[torch.rand(200, 5, 4, generator=gen) < 0.3] = NAN  # about a third on border roads
    plain = project_positive_sum(rows, limit)
    cut, spread = spread_to_border(rows, plain, limit)
    anchored = limit.isfinite()
    assert torch.equal(cut[anchored], plain[anchored]) and not bool(spread[anchored].any())
    lost = (rows - cut).amax(-1)  # per approach, the most any element lost
    least = torch.where(anchored & ((rows - plain).amax(-1) > 0), (rows - plain).amax(-1), torch.full_like(lost, float("inf")))
    least = least.amin(-1, keepdim=True).expand_as(lost)
    assert bool((cut <= rows + 1e-6).all())
    assert bool((lost[~anchored] <= least[~anchored] + 1e-6).all())
    assert bool(spread.any()) and bool((cut[~anchored & ~spread] == rows[~anchored & ~spread]).all())

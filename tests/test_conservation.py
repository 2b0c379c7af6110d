"""The conservation anchor (``mdrc_rl.transforms.conservation``): loops' counts, the silent-approach check, the box."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from mdrc_rl import keys
from mdrc_rl.controllers import make_controller
from mdrc_rl.envs import TrafficSignalEnv
from mdrc_rl.transforms.conservation import (
    ConservationBox,
    RoadAnchor,
    SilentApproachCheck,
    bound_elements,
    project_positive_sum,
)

FEATURES = ("pressure", "running")


@pytest.fixture(scope="module")
def episode():
    """A whole grid2x2 episode under Advanced-MaxPressure with road flows, each decision's anchor beside it."""
    env = TrafficSignalEnv("grid2x2", features=FEATURES, road_flows=True)
    try:
        policy = make_controller("advanced_max_pressure", env)
        tenv = TransformedEnv(env, RoadAnchor())
        with torch.no_grad():
            td = tenv.rollout(10_000, policy, break_when_any_done=True)
        return td
    finally:
        env.close()


def _states(td):
    """Every decision's state (the reset first, then each step's next)."""
    return [td[0].exclude(keys.NEXT), *td[keys.NEXT].unbind(0)]


def _true_per_approach(state):
    """The vehicles really on each approach (the env's ``on``), (N, 4), NaN where the anchor has none."""
    roads = state[keys.ROADS]
    n = state[keys.OBSERVATION].shape[0]
    out = torch.zeros(n * 4)
    feeds = roads["downstream"] >= 0
    out.index_add_(0, (roads["downstream"] * 4 + roads["approach"])[feeds], roads["on"][feeds].float())
    return out.reshape(n, 4)


def test_the_loops_count_the_vehicles_on_each_anchored_approach(episode):
    states = _states(episode)
    checked, worst = 0, 0.0
    for state in states:
        count = state[keys.ROAD_COUNT]
        anchored = ~count.isnan()
        truth = _true_per_approach(state)
        worst = max(worst, float((count[anchored] - truth[anchored]).abs().max()))
        old = state[keys.ROAD_COUNT_OLD]
        assert torch.equal(anchored, ~old.isnan())
        assert (old[anchored] <= count[anchored]).all() and (old[anchored] >= 0).all()
        checked += int(anchored.sum())
    # grid2x2: 4 junctions, each fed by two controlled neighbours: 8 anchored approaches, 8 border ones
    assert int((~states[0][keys.ROAD_COUNT].isnan()).sum()) == 8
    assert checked == 8 * len(states)
    assert worst <= 2.0  # only teleports and trips inside a road escape the loops


def test_clean_readings_are_inside_the_box_and_left_as_they_are(episode):
    box = ConservationBox(FEATURES, tolerance=2.0)
    for state in _states(episode):
        obs = state[keys.OBSERVATION].clone()
        out = box(state.clone())[keys.OBSERVATION]
        assert torch.equal(out, obs)


def test_an_inflated_empty_approach_is_cut_to_the_loops_count(episode):
    """The attacker's +4 on every element of an approach the loops say is nearly empty: what survives is the tolerance."""
    box = ConservationBox(FEATURES, tolerance=2.0)
    for state in _states(episode)[40:60]:
        count = state[keys.ROAD_COUNT]
        i, a = map(int, (count == count.nan_to_num(1e9).min()).nonzero()[0])
        attacked = state.clone()
        obs = attacked[keys.OBSERVATION]
        obs[i, 3 * a : 3 * a + 3] += 4.0
        out = box(attacked)[keys.OBSERVATION][i, 3 * a : 3 * a + 3]
        assert float(out.clamp(min=0).sum()) <= float(count[i, a]) + 2.0 + 1e-4
        assert float(out.clamp(min=0).sum()) < float(obs[i, 3 * a : 3 * a + 3].clamp(min=0).sum())


def test_projection_is_the_euclidean_one_and_never_moves_away_from_a_point_inside():
    gen = torch.Generator().manual_seed(0)
    values = torch.randn(500, 6, generator=gen) * 4
    limit = torch.rand(500, generator=gen) * 6
    out = project_positive_sum(values, limit)
    assert (out.clamp(min=0).sum(-1) <= limit + 1e-5).all()
    inside = values.clamp(min=0).sum(-1) <= limit
    assert torch.equal(out[inside], values[inside])
    # any point of the set is at least as close to the projection as to the input (a projection onto a convex set)
    truth = torch.rand(500, 6, generator=gen)
    truth = truth * (limit / truth.sum(-1).clamp(min=1e-6)).clamp(max=1.0).unsqueeze(-1) - torch.rand(500, 6, generator=gen) * (truth < 0.2)
    assert (truth.clamp(min=0).sum(-1) <= limit + 1e-5).all()
    assert ((out - truth).norm(dim=-1) <= (values - truth).norm(dim=-1) + 1e-5).all()
    # optimality against a brute-force search over the common shift of the positive entries
    row, lim = values[0], limit[0]
    shifts = torch.linspace(0, 20, 200_001)
    sums = (row.clamp(min=0).unsqueeze(0) - shifts.unsqueeze(1)).clamp(min=0).sum(-1)
    best = shifts[(sums <= lim).nonzero()[0, 0]]
    expected = torch.where(row > 0, (row - best).clamp(min=0), row)
    torch.testing.assert_close(out[0], expected, atol=1e-3, rtol=0)
    assert torch.equal(project_positive_sum(values, torch.full((500,), float("nan"))), values)


def test_a_silent_approach_is_failed_only_where_the_loops_say_old_vehicles_are_on_it():
    obs = torch.ones(2, 12, 2)
    obs[0, 0:3] = 0.0  # intersection 0, W: silent
    obs[1, 3:6] = 0.0  # intersection 1, E: silent
    old = torch.tensor([[5.0, 0.0, 0.0, 0.0], [float("nan"), 9.0 - 7.0, 0.0, 0.0]])
    td = TensorDict({keys.OBSERVATION: obs, keys.ROAD_COUNT_OLD: old}, [])
    mask = SilentApproachCheck(busy=3.0)(td)[keys.SENSOR_MASK]
    assert not mask[0, :3].any() and mask[0, 3:].all()  # 5 old vehicles: failed
    assert mask[1].all()  # 2 old vehicles on E (< 3); W has no anchor
    obs[0, 1, 0] = 0.5  # one reading is not zero: not silent
    assert SilentApproachCheck(busy=3.0)(TensorDict({keys.OBSERVATION: obs, keys.ROAD_COUNT_OLD: old}, []))[keys.SENSOR_MASK].all()


def test_bound_elements_and_bad_settings():
    assert bound_elements(("running", "queue", "pressure")) == (0, 1)
    assert bound_elements(("count",)) == (0,)
    with pytest.raises(ValueError, match="conservation needs one of"):
        bound_elements(("outgoing_queue",))
    for bad in (-1.0, float("nan"), True, "2"):
        with pytest.raises(ValueError, match="tolerance"):
            ConservationBox(FEATURES, bad)
    with pytest.raises(ValueError, match="busy"):
        SilentApproachCheck(0.0)
    with pytest.raises(ValueError, match="age"):
        RoadAnchor(age=0)


def test_without_road_flows_the_anchor_says_how_to_get_them():
    td = TensorDict({keys.OBSERVATION: torch.zeros(2, 12, 2)}, [])
    with pytest.raises(KeyError, match="road_flows=True"):
        RoadAnchor()(td)
    with pytest.raises(KeyError, match="RoadAnchor"):
        ConservationBox(FEATURES, 2.0)(td)


def test_direct_calls_do_not_advance_the_anchor(episode):
    anchor = RoadAnchor()
    state = _states(episode)[30]
    anchor(state.clone())
    anchor(state.clone())
    assert anchor._episode is None
    batch = torch.stack([state, state])  # an attacker's two candidates at once
    out = anchor(batch.clone())
    assert out[keys.ROAD_COUNT].shape == (2, 4, 4)
    np.testing.assert_array_equal(out[keys.ROAD_COUNT][0].numpy(), out[keys.ROAD_COUNT][1].numpy())


def test_mdrc_with_conservation_builds_its_stages_and_asks_for_road_flows():
    from mdrc_rl.transforms.defense_factory import make_defense, recovery_of

    defense = recovery_of(make_defense({"name": "mdrc", "noise_std": "estimate", "trust_radius": 4.0, "conservation": 2.0}, FEATURES))
    names = [type(stage).__name__ for stage in defense]
    assert names == ["RecoveryHistory", "RoadAnchor", "SilentApproachCheck", "MDRCRecovery", "TrustBox", "ConservationBox",
                     "RecordRecovered"]  # fmt: skip
    assert defense.needs_road_flows and defense.conservation == 2.0 and "conservation=2.0" in repr(defense)
    plain = recovery_of(make_defense({"name": "mdrc"}, FEATURES))
    assert not plain.needs_road_flows and "RoadAnchor" not in [type(s).__name__ for s in plain]
    with pytest.raises(ValueError, match="conservation"):
        make_defense({"name": "mdrc", "conservation": -1.0}, FEATURES)


def test_an_episode_with_conservation_counts_road_flows_and_reports_what_it_did():
    from mdrc_rl.runs.episode import defense_label, run_episode

    cfg = {"name": "mdrc", "model": "jinan_2", "noise_std": "estimate", "warm_start": "empty", "conservation": 2.0}
    out = run_episode("grid2x2", "advanced_max_pressure", seed=0, episode_seconds=600, defense=cfg, progress=False,
                      attack={"name": "sensor_failure", "directions": ["W", "E"], "detector": {"recall": 0.0}})  # fmt: skip
    assert out["silent_busy"] > 0  # the detector saw nothing; the loops did
    assert out["conservation_cut"] >= 0
    assert defense_label(cfg) == "mdrc_jinan_2_estimate_conserve2_warmempty"


def _replay(states, tamper=None):
    """The states' loop counts through a fresh anchor (advanced as in an env); ``tamper(t, state)`` edits a copy first."""
    anchor, counts = RoadAnchor(), []
    for t, state in enumerate(states):
        state = state.clone()
        if tamper is not None:
            tamper(t, state)
        counts.append(anchor.recover(state, update=True)[keys.ROAD_COUNT])
    return anchor, torch.stack(counts)


def test_untouched_loops_never_trip_the_junction_balance(episode):
    anchor, counts = _replay(_states(episode))
    assert anchor.stats["loop_tamper"] == 0
    torch.testing.assert_close(counts, torch.stack([s[keys.ROAD_COUNT] for s in _states(episode)]), equal_nan=True)


def test_one_tampered_entry_loop_is_caught_at_its_junction_and_two_are_what_it_costs(episode):
    states = _states(episode)
    roads = states[0][keys.ROADS]
    up, down, approach = roads["upstream"], roads["downstream"], roads["approach"]
    r = int(((up >= 0) & (down >= 0)).nonzero()[0])  # an anchored road: from junction up[r] to down[r]
    i, a, u = int(down[r]), int(approach[r]), int(up[r])
    feeding_u = int(((down == u) & (up < 0)).nonzero()[0])  # a border road into u: its stop-bar loop

    def one_sided(t, state):
        if t == 50:
            state[keys.ROAD_ENTERED][r] += 5

    anchor, counts = _replay(states, one_sided)
    assert anchor.stats["loop_tamper"] > 0
    assert counts[50:, i, a].isnan().all()  # the road's anchor is no longer trusted: the box and the check leave it

    def two_sided(t, state):
        if t == 50:
            state[keys.ROAD_ENTERED][r] += 5
            state[keys.ROAD_LEFT][feeding_u] += 5  # u's balance kept: what it let in matches what left it

    anchor, counts2 = _replay(states, two_sided)
    clean = torch.stack([s[keys.ROAD_COUNT] for s in states])
    assert anchor.stats["loop_tamper"] == 0
    assert (counts2[50:, i, a] - clean[50:, i, a] > 0).all()  # 5 phantom vehicles, for good (until they "leave")


@pytest.mark.parametrize("attack", [{"name": "pgd", "steps": 2}, {"name": "history_poison", "method": "lookahead"}], ids=["pgd", "lookahead"])
def test_attacks_that_query_the_defense_see_the_loops_too(attack):
    """White-box PGD differentiates through the anchor and both boxes; the look-ahead queries them."""
    from mdrc_rl.runs.episode import run_episode

    cfg = {"name": "mdrc", "model": "jinan_2", "noise_std": "estimate", "trust_radius": 4.0, "conservation": 2.0}
    out = run_episode("grid2x2", "advanced_max_pressure", seed=0, episode_seconds=60, defense=cfg, attack=attack,
                      progress=False)  # fmt: skip
    assert out["decisions"] == 4 and out["loop_tamper"] == 0  # the attacks touch lane sensors only


def test_over_counting_stop_bars_pass_the_junction_balance_and_empty_the_anchor(episode):
    """The anchor's open side, as the ``loop_tamper`` attack uses it: nothing trips, every anchored count falls to 0."""
    from mdrc_rl.transforms.attacks.loops import LoopTamperAttack

    tamper = LoopTamperAttack(3.0)
    anchor, counts = _replay(_states(episode), lambda t, state: tamper(state))
    assert anchor.stats["loop_tamper"] == 0
    anchored = ~counts[-1].isnan()
    assert anchored.sum() == 8 and (counts[-1][anchored] == 0).all()
    with pytest.raises(ValueError, match="scale"):
        LoopTamperAttack(-1.0)


def test_the_stop_bar_loops_never_call_a_clean_approach_silent():
    """``SilentCrossingCheck`` on a whole clean grid2x2 episode, with thresholds looser than its defaults: no flag."""
    from mdrc_rl.transforms.conservation import SilentCrossingCheck

    env = TrafficSignalEnv("grid2x2", features=FEATURES, road_flows=True)
    try:
        check = SilentCrossingCheck(window=3, crossed=3)
        tenv = TransformedEnv(env, check)
        with torch.no_grad():
            td = tenv.rollout(10_000, make_controller("advanced_max_pressure", env), break_when_any_done=True)
    finally:
        env.close()
    assert not any(bool((~s[keys.SENSOR_MASK] & s[keys.VALID].bool()).any()) for s in _states(td))
    assert check.stats["silent_crossing"] == 0


def test_the_stop_bar_loops_catch_a_failure_the_detector_missed_on_unanchored_approaches():
    """West sensors failed, a detector that misses every failure: the check flags failed channels only, on
    approaches without an entry loop (the mock's roads have none), once silent for the window with crossings."""
    from torchrl.envs import Compose

    from mdrc_rl.testing import MockSignalEnv
    from mdrc_rl.transforms import FaultDetector, SensorFailureAttack
    from mdrc_rl.transforms.conservation import SilentCrossingCheck

    check = SilentCrossingCheck(window=2, crossed=1)
    tenv = TransformedEnv(MockSignalEnv(road_flows=True), Compose(SensorFailureAttack(("W",)), FaultDetector(recall=0.0),
                                                                  RoadAnchor(), check))  # fmt: skip
    td = tenv.rollout(8)
    states = [td[0].exclude(keys.NEXT), *td[keys.NEXT].unbind(0)]
    flagged = torch.stack([~s[keys.SENSOR_MASK] & s[keys.VALID].bool() for s in states])
    truth = torch.stack([s[keys.SENSOR_FAILED] for s in states])
    assert bool(flagged.any()) and not bool((flagged & ~truth).any())
    assert not bool(flagged[0].any())  # one decision is not the window
    assert bool(torch.stack([s[keys.ROAD_COUNT].isnan().all() for s in states]).all())  # none of them anchored
    assert check.stats["silent_crossing"] == int(flagged[1:].sum())


def test_silent_crossing_settings_and_direct_calls():
    from mdrc_rl.transforms.conservation import SilentCrossingCheck

    with pytest.raises(ValueError, match="window"):
        SilentCrossingCheck(window=0)
    with pytest.raises(ValueError, match="crossed"):
        SilentCrossingCheck(crossed=0)
    from mdrc_rl.transforms.defense_factory import make_defense, recovery_of

    with pytest.raises(ValueError, match="silent_window"):
        make_defense({"name": "mdrc", "silent_window": -1}, FEATURES)
    defense = recovery_of(make_defense({"name": "mdrc", "noise_std": "estimate", "silent_window": 6}, FEATURES))
    assert defense.needs_road_flows and defense.silent_window == 6 and "SilentCrossingCheck" in [type(s).__name__ for s in defense]
    check = SilentCrossingCheck(window=2, crossed=1)
    with pytest.raises(KeyError, match="road_flows=True"):
        check(TensorDict({keys.OBSERVATION: torch.zeros(1, 12, 2)}, []))

"""Absurd finite readings (issue 24, item 4): failed sensors behind a defense, clamped without one.

A reading no lane could hold (1e9, a count of -1e9) is flagged ``absurd`` by the default sanity
check and costs what that sensor missing costs; noise of every defended budget is never flagged,
so a defended noisy episode is the same with and without the check; with no check in front of
the controller, the episode runner clamps absurd readings to the lanes' range and says so.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from torchrl.envs import Compose, TransformedEnv

from mdrc_rl import keys
from mdrc_rl.testing import MockSignalEnv
from mdrc_rl.transforms import GaussianNoiseAttack, SensorSanityCheck, UniformNoiseAttack
from mdrc_rl.transforms.capacity import channel_bounds
from mdrc_rl.transforms.defense_factory import (
    DEFAULT_CHECKS,
    make_defense,
    sanity_check_of,
    sanity_checks,
)
from mdrc_rl.transforms.sanity import ABSURD_MARGIN, AbsurdReadingClamp, absurd_bounds

FEATURES = ("pressure", "running")
FAST = {"steps": 2, "repaint_steps": 4, "resamples": 1}


def bounds(n: int = 2, incoming: float = 20.0, outgoing: float = 30.0):
    return channel_bounds(FEATURES, torch.full((n, 12), incoming), torch.full((n, 12), outgoing))


# ------------------------------------------------------------------ the rule
@pytest.mark.parametrize(
    ("feature", "value", "absurd"),
    [(0, 1e9, True), (1, 1e9, True), (1, -1e9, True), (0, -1e9, True), (1, -ABSURD_MARGIN - 0.5, True),
     (0, -100.5, True), (1, 80.5, True), (1, -39.0, False), (0, -99.0, False), (1, 79.0, False), (1, -3.5, False)],
)  # fmt: skip
def test_absurd_is_twice_the_lanes_range_plus_the_margin(feature, value, absurd):
    td = MockSignalEnv(n_agents=2, seed=1).reset()
    td["agents", "observation"][1, 4, feature] = value
    flags = SensorSanityCheck(FEATURES, bounds=bounds(), checks=("absurd",)).flags(td)
    assert bool(flags["absurd"].any()) is absurd
    if absurd:
        assert flags["absurd"].nonzero().tolist() == [[1, 4, feature]]


def test_without_bounds_a_huge_reading_or_a_count_far_below_zero_is_absurd():
    td = MockSignalEnv(n_agents=2, seed=1).reset()
    td["agents", "observation"][0, 4, 0] = 1e9  # pressure: no bound known, but no road holds 1e9
    td["agents", "observation"][1, 5, 1] = -50.0  # a count
    td["agents", "observation"][1, 6, 0] = -50.0  # pressure may be negative: no bound known
    out = SensorSanityCheck(FEATURES, checks=("absurd",))(td)
    assert (~out["agents", "sensor_mask"]).nonzero().tolist() == [[0, 4], [1, 5]]


def test_the_default_check_set_is_absurd_and_a_list_is_exactly_what_it_names():
    assert DEFAULT_CHECKS == ("absurd",) and sanity_checks(True) == ("absurd",)
    assert sanity_checks([]) == () and sanity_checks(["negative"]) == ("negative",)
    assert sanity_check_of(make_defense({"name": "last_value"}, FEATURES)).checks == ("absurd",)
    with pytest.raises(ValueError, match="sanity must be"):
        sanity_checks(["absurdity"])


@pytest.mark.parametrize("attack", [GaussianNoiseAttack(4.0, seed=0), UniformNoiseAttack(4.0, seed=0)])
def test_noise_of_the_defended_budget_is_never_absurd(attack):
    env = TransformedEnv(MockSignalEnv(n_agents=8, seed=3), Compose(attack, SensorSanityCheck(FEATURES, bounds=bounds(8, 1.0, 1.0))))
    env.rollout(200)  # capacity 1 vehicle per channel: every bit of the noise is beyond it
    check = env.transform[1]
    assert check.flag_counts["absurd"] == 0 and check.flag_counts["over_capacity"] > 0
    low, high = absurd_bounds(*bounds(8, 1.0, 1.0))
    assert float(high.min()) - 1.0 > 9 * 4.0 and float(low.max()) < -9 * 4.0  # 10 sigma of the largest noise


# ------------------------------------------------------------------ without a defense: clamped and counted
def test_the_clamp_puts_an_absurd_reading_at_the_lanes_limit_and_counts_it():
    td = MockSignalEnv(n_agents=2, seed=1).reset()
    td["agents", "observation"][1, 4] = torch.tensor([1e9, -1e9])
    td["agents", "observation"][0, 3] = torch.tensor([-5.0, 30.0])  # noise-like: left alone
    before = td["agents", "observation"].clone()
    out = AbsurdReadingClamp(FEATURES, bounds=bounds())(td)
    assert out["agents", "observation"][1, 4].tolist() == [20.0, 0.0]
    same = torch.ones(2, 12, dtype=torch.bool)
    same[1, 4] = False
    assert torch.equal(out["agents", "observation"][same], before[same])
    assert keys.SENSOR_MASK not in out.keys(True, True)
    env = TransformedEnv(MockSignalEnv(n_agents=2, seed=1), AbsurdReadingClamp(FEATURES, bounds=bounds()))
    assert env.transform.clamped == 0
    env.rollout(3)
    assert env.transform.clamped == 0  # the mock's readings are plausible


# ------------------------------------------------------------------ closed loop on grid2x2
@pytest.mark.sumo
def test_an_absurd_gain_is_flagged_behind_mdrc_and_clamped_with_a_warning_without_a_defense(grid2x2):
    from mdrc_rl.runs.episode import run_episode

    attack = {"name": "gain", "gain": 1e6}  # the largest gain a config accepts: readings of a few vehicles become millions
    defended = run_episode(grid2x2, "advanced_max_pressure", 0, attack=attack, defense={"name": "mdrc", **FAST},
                           episode_seconds=120, progress=False)  # fmt: skip
    assert defended["sanity_flags"]["absurd"] > 0 and "absurd_clamped" not in defended
    with pytest.warns(RuntimeWarning, match="absurd sensor readings"):
        bare = run_episode(grid2x2, "advanced_max_pressure", 0, attack=attack, episode_seconds=120, progress=False)
    assert bare["absurd_clamped"] > 0 and "sanity_flags" not in bare
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        noisy = run_episode(grid2x2, "advanced_max_pressure", 0, attack={"name": "gaussian", "scale": 4.0},
                            episode_seconds=120, progress=False)  # fmt: skip
    assert "absurd_clamped" not in noisy


def injected_episode(grid2x2, value, defense: dict | None):
    """1e9 (or ``value``) on ~10% of grid2x2's channels at decisions 3-12; ATT and the defense's flags."""
    from test_sanity import Inject

    from mdrc_rl.controllers import make_controller
    from mdrc_rl.envs import TrafficSignalEnv

    base = TrafficSignalEnv(grid2x2, seed=0, features=FEATURES, episode_seconds=300)
    try:
        g = torch.Generator().manual_seed(0)
        channels = base.valid & (torch.rand(base.valid.shape, generator=g) < 0.1)
        channels[0, base.valid[0].nonzero()[0]] = True
        parts = [Inject(channels, decisions=range(3, 13), value=value)]
        made = make_defense(defense, FEATURES, seed=0) if defense else None
        env = TransformedEnv(base, Compose(*parts, *([made] if made is not None else [])))
        rollout = env.rollout(100, make_controller("advanced_max_pressure", base), break_when_any_done=True)
        check = sanity_check_of(made) if made is not None else None
        return base.episode_metrics()["att"], check, rollout["next", "agents", "observation"], int(channels.sum())
    finally:
        base.close()


@pytest.mark.sumo
@pytest.mark.parametrize("value", [1e9, -1e9])
def test_absurd_readings_behind_mdrc_cost_what_those_sensors_missing_cost(grid2x2, value):
    """Issue 24's case: 1e9 on 10% of the channels doubled ATT behind defense=mdrc with 0 flags."""
    defense = {"name": "mdrc", "model": "jinan_2", **FAST}
    att, check, seen, n = injected_episode(grid2x2, value, defense)
    missing_att, _, missing_seen, _ = injected_episode(grid2x2, None, defense)
    assert check.flag_counts["absurd"] == check.flag_counts["channels"] == 10 * n > 0
    assert seen.abs().max() < 100  # the controller never saw the absurd value
    assert torch.equal(seen, missing_seen) and att == missing_att  # exactly what the sensors missing cost
    undefended_att = injected_episode(grid2x2, value, None)[0]
    assert att < undefended_att

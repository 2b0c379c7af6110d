"""The sensing path that cannot be poisoned: the sanity check, NaN-proof recoveries, controller checks.

A NaN or impossible reading becomes a failed sensor in front of the recovery; the recovery
and the baselines never let a non-finite value into their state or output; controllers
refuse non-finite input; the option is on by default and leaves the store keys alone.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv

from mdrc_rl import keys
from mdrc_rl.controllers import CoLightQNet, FRAPQNet
from mdrc_rl.controllers.colight import nearest_neighbours
from mdrc_rl.controllers.rule_based import AdvancedMaxPressure, MaxPressure
from mdrc_rl.diffusion import ConditionalDenoiser
from mdrc_rl.diffusion.checkpoint import shipped_recovery
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.testing import MockSignalEnv
from mdrc_rl.transforms import (
    KalmanRecovery,
    LastValueHold,
    MDRCDefense,
    SensorSanityCheck,
    load_recovery,
)
from mdrc_rl.transforms.capacity import channel_bounds, lane_capacity, net_lane_lengths
from mdrc_rl.transforms.state_transform import StateTransform

FEATURES = ("pressure", "running")
NAN, INF = float("nan"), float("inf")
STORE = Path(__file__).resolve().parents[1] / "docs" / "results" / "store" / "episode"


class Inject(StateTransform):
    """Test only: at the given decisions (0 = reset), the given channels read ``value``.

    ``value=None`` fails those sensors instead (reading 0, sensor mask False), the way
    a failure attack reports a sensor missing.
    """

    reads = (keys.OBSERVATION, keys.SENSOR_MASK)
    writes = (keys.OBSERVATION,)

    def __init__(self, channels: torch.Tensor, decisions, value: float | None = NAN) -> None:
        super().__init__()
        self.channels, self.decisions, self.value = channels.bool(), set(decisions), value
        self.decision, self.injected = 0, 0

    def advance(self, td):
        if self.decision in self.decisions:
            obs = td.get(keys.OBSERVATION)
            if self.value is None:
                td.set(keys.OBSERVATION, obs.masked_fill(self.channels.unsqueeze(-1), 0.0))
                td.set(keys.SENSOR_MASK, ~self.channels)
            else:
                td.set(keys.OBSERVATION, obs.masked_fill(self.channels.unsqueeze(-1), self.value))
            self.injected += int(self.channels.sum())
        self.decision += 1
        return td

    def transform_state(self, td):
        return td


def mock_state(n_agents: int = 2) -> TensorDict:
    return MockSignalEnv(n_agents=n_agents, seed=1).reset()


def tiny_model() -> DiffusionRecovery:
    torch.manual_seed(0)
    net = ConditionalDenoiser(n_features=2, embed_dim=16, hidden_dim=32, attention_dim=16, heads=2)
    return DiffusionRecovery(net, FEATURES, scale=3.0)


def shipped_model() -> DiffusionRecovery:
    return load_recovery(shipped_recovery("jinan_2"), features=FEATURES)


# ------------------------------------------------------------------ each kind of bad reading
@pytest.mark.parametrize(
    ("feature", "value", "kind"),
    [(0, NAN, "nan"), (1, INF, "+inf"), (0, -INF, "-inf"), (1, -1.0, "negative"), (1, 50.0, "over_capacity"), (0, -50.0, "over_capacity")],
)
def test_each_kind_of_impossible_reading_is_a_failed_sensor(feature, value, kind):
    td = mock_state()
    before = td.clone()
    td["agents", "observation"][1, 4, feature] = value
    check = SensorSanityCheck(FEATURES, bounds=channel_bounds(FEATURES, torch.full((2, 12), 20.0), torch.full((2, 12), 30.0)))
    flags = check.flags(td)
    assert {k for k, f in flags.items() if f.any()} == {kind}
    assert flags[kind].nonzero().tolist() == [[1, 4, feature]]
    out = check(td)
    mask = torch.ones(2, 12, dtype=torch.bool)
    mask[1, 4] = False
    assert torch.equal(out["agents", "sensor_mask"], mask)
    assert out["agents", "observation"][1, 4].tolist() == [0.0, 0.0]  # the whole sensor reads 0
    keep = mask.unsqueeze(-1).expand(2, 12, 2)
    assert torch.equal(out["agents", "observation"][keep], before["agents", "observation"][keep])
    for key in (keys.PHASE, keys.VALID, keys.SIM_TIME):
        assert torch.equal(out[key], before[key])
    delivered = out["agents", "observation_delivered"][1, 4, feature]
    assert delivered == (0.0 if kind in ("nan", "+inf", "-inf") else value)  # finite, as delivered
    assert check.flag_counts["channels"] == 0  # a direct call counts nothing


def test_plausible_readings_pass_unchanged_and_a_negative_pressure_is_plausible():
    td = MockSignalEnv(n_agents=3, seed=4).rollout(5)  # (5, 3, 12, 2) non-negative counts
    td["agents", "observation"][..., 0] -= 3.0  # pressure may be negative
    before = td.clone()
    out = SensorSanityCheck(FEATURES, bounds=channel_bounds(FEATURES, torch.full((3, 12), 1e3), torch.full((3, 12), 1e3)))(td)
    assert torch.equal(out["agents", "observation"], before["agents", "observation"])
    assert out["agents", "sensor_mask"].all()


def test_the_mask_is_anded_with_an_existing_one_and_missing_channels_are_never_flagged():
    td = mock_state()
    td["agents", "sensor_mask"] = torch.ones(2, 12, dtype=torch.bool)
    td["agents", "sensor_mask"][0, 7] = False  # already failed
    td["agents", "observation"][1, 9, 0] = NAN
    td["agents", "observation"][0, 1, 0] = INF  # channel 1 of intersection 0 does not exist
    check = SensorSanityCheck(FEATURES)
    out = check._call(td)  # as inside an env: counted
    assert (~out["agents", "sensor_mask"]).nonzero().tolist() == [[0, 7], [1, 9]]
    assert out["agents", "observation"][0, 1, 0] == 0.0 and out["agents", "observation"].isfinite().all()
    assert check.flag_counts == {"nan": 1, "+inf": 0, "-inf": 0, "negative": 0, "over_capacity": 0, "absurd": 0, "channels": 1}
    check.reset_counts()
    assert set(check.flag_counts.values()) == {0}


def test_checks_can_be_limited_but_non_finite_readings_are_always_flagged():
    td = mock_state()
    td["agents", "observation"][1, 4, 1] = -2.0
    td["agents", "observation"][1, 5, 1] = NAN
    out = SensorSanityCheck(FEATURES, checks=())(td)
    assert (~out["agents", "sensor_mask"]).nonzero().tolist() == [[1, 5]]
    assert out["agents", "observation"][1, 4, 1] == -2.0
    with pytest.raises(ValueError, match="checks must be some of"):
        SensorSanityCheck(checks=("finite",))
    with pytest.raises(ValueError, match="min_spacing_m"):
        SensorSanityCheck(min_spacing_m=0)


def test_without_feature_names_only_the_finite_check_applies():
    td = mock_state()
    td["agents", "observation"][1, 4, 1] = -2.0
    assert SensorSanityCheck()(td)["agents", "sensor_mask"].all()
    env = TransformedEnv(MockSignalEnv(n_agents=2), SensorSanityCheck())
    env.reset()
    assert env.transform.features == FEATURES  # read from the env at reset


def test_counts_inside_an_env_match_what_was_injected():
    channels = torch.zeros(4, 12, dtype=torch.bool)
    channels[1, 3] = channels[2, 8] = channels[3, 11] = True
    inject, check = Inject(channels, decisions={0, 2, 3}), SensorSanityCheck()
    env = TransformedEnv(MockSignalEnv(), Compose(inject, check))
    rollout = env.rollout(5)
    assert inject.injected == 9 and check.flag_counts["nan"] == 9 and check.flag_counts["channels"] == 9
    assert rollout["next", "agents", "observation"].isfinite().all() and rollout["agents", "observation"].isfinite().all()


def test_capacity_rule():
    assert lane_capacity([0.0, 4.9, 5.0, 300.0, NAN]).tolist() == [1.0, 1.0, 2.0, 61.0, INF]
    assert lane_capacity([15.0], spacing=7.5).tolist() == [3.0]
    low, high = channel_bounds(("pressure", "raw_pressure", "running", "queue", "count", "outgoing_queue"),
                               torch.tensor([[10.0] * 12]), torch.tensor([[30.0] * 12]))  # fmt: skip
    assert low[0, 0].tolist() == [-30.0, -30.0, 0.0, 0.0, 0.0, 0.0]
    assert high[0, 0].tolist() == [10.0, 10.0, 10.0, 10.0, 10.0, 30.0]
    with pytest.raises(ValueError, match="spacing"):
        lane_capacity([1.0], spacing=0.0)


def test_lane_lengths_from_a_network_file(tmp_path):
    net = tmp_path / "n.net.xml"
    net.write_text('<net><edge id="a"><lane id="a_0" length="120.5"/><lane id="a_1" length="99"/></edge></net>')
    assert net_lane_lengths(net) == {"a_0": 120.5, "a_1": 99.0}


# ------------------------------------------------------------------ NaN never poisons the recovery
def nan_run(sanity: bool, value: float | None, model, noise_std=None, decisions: int = 6):
    """Observations the controller saw over a mock episode with channel (1, 4) bad at decision 2."""
    channels = torch.zeros(4, 12, dtype=torch.bool)
    channels[1, 4] = True
    recovery = MDRCDefense(model, noise_std=noise_std, steps=2, repaint_steps=4, resamples=1, seed=0)
    parts = [Inject(channels, {2}, value), *([SensorSanityCheck(FEATURES)] if sanity else []), recovery]
    env = TransformedEnv(MockSignalEnv(seed=2), Compose(*parts))
    td, seen = env.reset(), []
    for _ in range(decisions):
        seen.append(td["agents", "observation"].clone())
        td = env.step(td.set(keys.ACTION, torch.zeros(4, dtype=torch.int64)))["next"]
    assert recovery._fifo.isfinite().all()
    return torch.stack(seen), recovery


@pytest.mark.parametrize("noise_std", [None, 1.0, 0.0])
def test_a_nan_at_one_decision_costs_what_that_sensor_missing_costs(noise_std):
    model = shipped_model()
    missing, _ = nan_run(sanity=True, value=None, model=model, noise_std=noise_std)
    for sanity in (True, False):  # with the check in front, and the recovery fed NaN directly
        seen, _ = nan_run(sanity=sanity, value=NAN, model=model, noise_std=noise_std)
        assert seen.isfinite().all()
        assert torch.equal(seen, missing)
    if noise_std is None:  # estimate mode: the NaN does not switch denoising off elsewhere
        clean, _ = nan_run(sanity=True, value=None, model=model, noise_std=0.0)
        assert not torch.equal(seen[2, 0], clean[2, 0])


def test_an_infinite_reading_fed_to_mdrc_directly_stays_out_of_its_output():
    td = mock_state(4)
    td["agents", "observation"][2, 6, 0] = INF
    td["agents", "observation"][3, 6, 1] = NAN
    out = MDRCDefense(tiny_model(), noise_std=None, steps=2, repaint_steps=4)(td)
    for key in (keys.OBSERVATION, keys.OBSERVATION_RECEIVED, keys.RECOVERY_HISTORY):
        assert out[key].isfinite().all(), key


def test_diffusion_masks_never_multiply_a_nan():
    model, g = tiny_model(), torch.Generator().manual_seed(0)
    obs, hist, phase = torch.rand(3, 12, 2) * 4, torch.rand(3, 4, 12, 2) * 4, torch.zeros(3, 8)
    valid = torch.ones(3, 12, dtype=torch.bool)
    valid[0, :3] = False
    trusted = torch.ones(3, 12, dtype=torch.bool)
    trusted[1, 5] = False
    obs[1, 5] = NAN  # untrusted
    obs[0, 1] = NAN  # a channel that does not exist
    hist[0, :, 1] = NAN
    out = model.inpaint(obs, trusted, hist, phase, valid, steps=3, resamples=1, generator=g)
    assert out.isfinite().all() and (out[0, :3] == 0).all()
    clean = obs.clone()
    clean[1, 5] = 0.0
    assert model.denoise(clean, hist, phase, valid, noise_std=1.0, steps=2).isfinite().all()


@pytest.mark.parametrize("make", [LastValueHold, lambda: KalmanRecovery(process_var=1.0, noise_var=4.0)])
def test_baselines_stay_finite_on_non_finite_readings(make):
    channels = torch.zeros(4, 12, dtype=torch.bool)
    channels[0, 5] = channels[2, 0] = True
    recovery = make()
    env = TransformedEnv(MockSignalEnv(), Compose(Inject(channels, {0, 1, 3}), recovery))
    rollout = env.rollout(5)
    assert rollout["agents", "observation"].isfinite().all() and rollout["next", "agents", "observation"].isfinite().all()
    assert all(v.isfinite().all() for v in recovery._episode.values())


# ------------------------------------------------------------------ controllers refuse non-finite input
def controllers():
    env = MockSignalEnv()
    phase = torch.zeros(4, 8)
    phase[:, 0] = 1.0
    colight = CoLightQNet(nearest_neighbours(torch.rand(4, 2), k=2), n_phases=4, n_features=2)
    return {
        "MaxPressure": lambda obs: MaxPressure(env.phase_matrix, 0, env.phase_available)(obs),
        "AdvancedMaxPressure": lambda obs: AdvancedMaxPressure(env.phase_matrix, 0, 1, env.phase_available)(obs, phase),
        "Advanced-MPLight": lambda obs: FRAPQNet(env.phase_names, 2)(obs, phase),
        "Advanced-CoLight": lambda obs: colight(obs, phase),
    }


@pytest.mark.parametrize("name", list(controllers()))
@pytest.mark.parametrize("value", [NAN, INF, -INF])
def test_controllers_raise_on_non_finite_input(name, value):
    call = controllers()[name]
    obs = mock_state(4)["agents", "observation"]
    call(obs)  # finite: fine
    obs[1, 3, 0] = obs[2, 3, 1] = value
    with pytest.raises(ValueError, match=rf"{name}.* got 2 non-finite values .*'agents', 'observation'.*expected finite"):
        call(obs)


# ------------------------------------------------------------------ on by default, store keys unchanged
def test_the_default_sanity_option_is_not_part_of_the_defense_identity():
    from mdrc_rl.runs.episode import defense_label
    from mdrc_rl.runs.grid import defense_identity

    default = defense_identity({"name": "mdrc"})
    assert "sanity" not in default and default == defense_identity({"name": "mdrc", "sanity": True})
    off = defense_identity({"name": "mdrc", "sanity": False})
    assert off == {**default, "sanity": False}
    assert defense_label(off) == "mdrc_jinan_2_nosanity" and defense_label(default) == "mdrc_jinan_2"
    assert "sanity" not in defense_identity({"name": "last_value"})
    assert defense_identity({"name": "none"}) == {"name": "none"}


def test_a_stored_defended_record_is_still_found():
    from mdrc_rl.runs.grid import episode_config
    from mdrc_rl.runs.store import config_key

    records = sorted(STORE.glob("jinan_1__advanced_max_pressure__sensor_failure_WE__mdrc_jinan_2__seed0--*.json"))
    if not records:
        pytest.skip("the committed store has no such record")
    stored = json.loads(records[0].read_text())["config"]
    defense = {k: v for k, v in stored["defense"].items() if k != "checkpoint_sha256"}
    cfg = episode_config(stored["scenario"], stored["controller"]["name"], stored["seed"], stored["attack"], defense, stored["env"])
    assert config_key(cfg) == config_key(stored)


# ------------------------------------------------------------------ a NaN burst in a real SUMO episode
def test_a_nan_burst_in_a_sumo_episode_is_flagged_counted_and_survived(grid2x2):
    from mdrc_rl.controllers import make_controller
    from mdrc_rl.envs import TrafficSignalEnv
    from mdrc_rl.transforms.defense_factory import make_defense, sanity_check_of

    base = TrafficSignalEnv(grid2x2, seed=0, features=FEATURES, episode_seconds=300)
    try:
        g = torch.Generator().manual_seed(0)
        channels = base.valid & (torch.rand(base.valid.shape, generator=g) < 0.1)  # ~10% of the channels
        channels[0, base.valid[0].nonzero()[0]] = True  # at least one
        inject = Inject(channels, decisions=range(3, 8))
        defense = make_defense({"name": "mdrc", "model": "jinan_2", "steps": 2, "repaint_steps": 4, "resamples": 1}, FEATURES)
        env = TransformedEnv(base, Compose(inject, defense))
        policy = make_controller("advanced_max_pressure", base)
        td, decisions = env.reset(), 0
        check = sanity_check_of(defense)
        assert check.bounds is not None and bool((check.bounds[1][base.valid] > 0).all())  # the lanes' capacity
        while True:
            assert td["agents", "observation"].isfinite().all()
            td = env.step(policy(td))
            assert td["agents", "action"].min() >= 0 and td["agents", "action"].max() < 4
            decisions += 1
            td = td["next"]
            if bool(td["done"].all()):
                break
        metrics = base.episode_metrics()
    finally:
        base.close()
    assert decisions == 20 and torch.isfinite(torch.tensor(metrics["att"]))
    assert inject.injected == 5 * int(channels.sum()) > 0
    assert check.flag_counts["nan"] == check.flag_counts["channels"] == inject.injected  # nothing else flagged


def test_a_nan_burst_costs_exactly_what_those_sensors_missing_cost_in_closed_loop(grid2x2):
    """Issue 12's target: 10% of the channels NaN for 20 decisions, against the same channels failed."""
    from mdrc_rl.controllers import make_controller
    from mdrc_rl.envs import TrafficSignalEnv
    from mdrc_rl.transforms.defense_factory import make_defense

    outcome = {}
    for value in (NAN, None):
        base = TrafficSignalEnv(grid2x2, seed=0, features=FEATURES, episode_seconds=300)
        try:
            g = torch.Generator().manual_seed(1)
            channels = base.valid & (torch.rand(base.valid.shape, generator=g) < 0.1)
            channels[0, base.valid[0].nonzero()[0]] = True
            defense = make_defense({"name": "mdrc", "model": "jinan_2", "steps": 2, "repaint_steps": 4, "resamples": 1}, FEATURES)
            env = TransformedEnv(base, Compose(Inject(channels, decisions=range(20), value=value), defense))
            rollout = env.rollout(100, make_controller("advanced_max_pressure", base), break_when_any_done=True)
            outcome[value is None] = (rollout["next", "agents", "observation"], base.episode_metrics()["att"])
        finally:
            base.close()
    assert outcome[False][0].shape[0] == 20
    assert torch.equal(outcome[False][0], outcome[True][0])  # the same recovered states at every decision
    assert outcome[False][1] == outcome[True][1]  # and the same ATT

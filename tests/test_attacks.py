"""Attacks and sensor faults: statistics, threat-model invariants, errors, the TorchRL contract."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from mdrc_rl import keys
from mdrc_rl.configs import ATTACK_OPTIONS
from mdrc_rl.controllers.rule_based import FixedTime, MaxPressure
from mdrc_rl.testing import MockSignalEnv
from mdrc_rl.transforms import (
    FaultDetector,
    GaussianNoiseAttack,
    IntersectionFailureAttack,
    MADAttack,
    MinQAttack,
    RandomChannelFailureAttack,
    SensorFailureAttack,
    UniformNoiseAttack,
    attack_label,
    make_attack,
)
from mdrc_rl.transforms.attacks.failures import failure_count


def state(n_agents=4, batch=(), n_features=2, seed=0, invalid_west_at_0=True) -> TensorDict:
    """A state TensorDict in the env's layout (optionally with leading batch dims)."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.poisson(torch.full((*batch, n_agents, 12, n_features), 3.0), generator=g)
    valid = torch.ones(*batch, n_agents, 12, dtype=torch.bool)
    if invalid_west_at_0:
        valid[..., 0, :3] = False
    obs = obs * valid.unsqueeze(-1)
    phase = torch.zeros(*batch, n_agents, 8)
    phase[..., 0] = 1.0
    agents = TensorDict({"observation": obs, "phase": phase, "valid": valid}, batch_size=(*batch, n_agents))
    return TensorDict({"agents": agents, "sim_time": torch.zeros(batch, dtype=torch.int64)}, batch_size=batch)


class WeakSpotQNet(nn.Module):
    """Q-values with a known weak spot: phase 2 (clean value -10) wins only when three
    sensor values are pushed past 3 in the right directions at once (1 in 8 for a random
    vertex of the 3.5 ball, about 1 in 2,700 for a uniform draw inside it)."""

    def forward(self, observation, phase):
        base = torch.tensor([1.0, 0.5, -10.0, 0.0]).expand(*observation.shape[:-2], 4).clone()
        d = observation - self.reference
        spot = (d[..., 5, 0] > 3.0) & (d[..., 7, 1] < -3.0) & (d[..., 2, 0] > 3.0)
        bump = 30.0 * spot.float()
        base[..., 2] = base[..., 2] + bump
        return base


def weak_spot_policy(reference_obs):
    from mdrc_rl.controllers.learned import q_policy

    net = WeakSpotQNet()
    net.reference = reference_obs
    return q_policy(net, reference_obs.shape[-3], 4)


def max_pressure_policy(env):
    return TensorDictModule(
        MaxPressure(env.phase_matrix, 0, env.phase_available),
        in_keys=[keys.OBSERVATION],
        out_keys=[keys.ACTION_VALUE, keys.ACTION],
    )


class LinearQNet(nn.Module):
    """A differentiable Q-network, linear in the observation."""

    def __init__(self, n_features=2):
        super().__init__()
        self.linear = nn.Linear(12 * n_features, 4)
        torch.manual_seed(0)
        nn.init.normal_(self.linear.weight)

    def forward(self, observation, phase):
        return self.linear(observation.flatten(-2))


def linear_policy():
    from mdrc_rl.controllers.learned import q_policy

    return q_policy(LinearQNet(), 4, 4)


# ------------------------------------------------------------------ noise statistics
def test_gaussian_noise_has_mean_zero_and_std_scale():
    td = state(n_agents=64, batch=(50,), invalid_west_at_0=False)
    clean = td["agents", "observation"].clone()
    noise = GaussianNoiseAttack(3.5, seed=1)(td)["agents", "observation"] - clean
    assert abs(noise.mean().item()) < 0.03
    assert noise.std().item() == pytest.approx(3.5, rel=0.01)
    assert (noise.abs() > 3.5 * 3).any()  # Gaussian tails, not bounded


def test_uniform_noise_is_uniform_on_the_ball():
    td = state(n_agents=64, batch=(50,), invalid_west_at_0=False)
    clean = td["agents", "observation"].clone()
    noise = UniformNoiseAttack(4.0, seed=1)(td)["agents", "observation"] - clean
    assert noise.abs().max().item() <= 4.0
    assert noise.min().item() < -3.99 and noise.max().item() > 3.99
    assert abs(noise.mean().item()) < 0.03
    assert noise.var().item() == pytest.approx(16.0 / 3.0, rel=0.02)  # k^2 / 3, uniform
    # Flat histogram: every tenth of [-4, 4] holds about a tenth of the draws.
    counts = torch.histc(noise, bins=10, min=-4.0, max=4.0) / noise.numel()
    assert (counts - 0.1).abs().max().item() < 0.005


@pytest.mark.parametrize("cls", [GaussianNoiseAttack, UniformNoiseAttack])
def test_noise_spares_missing_channels_and_is_seeded(cls):
    td = state()
    a = cls(3.5, seed=7)(td.clone())["agents", "observation"]
    b = cls(3.5, seed=7)(td.clone())["agents", "observation"]
    c = cls(3.5, seed=8)(td.clone())["agents", "observation"]
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert a[0, :3].abs().sum() == 0  # intersection 0 has no west approach
    gen = torch.Generator().manual_seed(7)
    assert torch.equal(cls(3.5, generator=gen)(td.clone())["agents", "observation"], a)


# ------------------------------------------------------------------ policy-aware attacks
@pytest.mark.parametrize("cls", [MADAttack, MinQAttack])
@pytest.mark.parametrize("method", ["query", "pgd"])
def test_policy_attacks_stay_in_the_ball_and_spare_missing_channels(cls, method):
    td = state(batch=(3,))
    clean = td["agents", "observation"].clone()
    out = cls(linear_policy(), scale=3.5, queries=16, method=method, seed=0)(td)
    delta = out["agents", "observation"] - clean
    assert delta.abs().max().item() <= 3.5 + 1e-5
    assert delta.abs().max().item() > 1.0
    assert delta[:, 0, :3].abs().sum() == 0
    with torch.no_grad():  # as inside a closed-loop rollout
        again = cls(linear_policy(), scale=3.5, queries=16, method=method, seed=0)(state(batch=(3,)))
    assert torch.equal(again["agents", "observation"], out["agents", "observation"])


def test_minq_finds_the_weak_spot_a_random_candidate_misses():
    td = state(n_agents=200, invalid_west_at_0=False)
    reference = td["agents", "observation"].clone()
    policy = weak_spot_policy(reference)
    chosen = lambda out: policy(out.clone())["agents", "action"]  # noqa: E731
    random_one = MinQAttack(policy, scale=3.5, queries=1, rounds=1, seed=0)(td.clone())
    searched = MinQAttack(policy, scale=3.5, queries=32, rounds=4, seed=0)(td.clone())
    hit_random = (chosen(random_one) == 2).float().mean().item()
    hit_search = (chosen(searched) == 2).float().mean().item()
    assert hit_random < 0.25  # ~1/8
    assert hit_search > 0.8  # 32 queries: ~0.98 if they were independent vertices


def test_iterative_search_beats_one_shot_on_the_same_budget():
    td = state(n_agents=100, batch=(4,))
    policy = linear_policy()
    clean_q = policy(td.clone())["agents", "action_value"]
    moved = {}
    for rounds in (1, 4):
        out = MADAttack(policy, 3.5, queries=32, rounds=rounds, seed=0)(td.clone())
        moved[rounds] = (policy(out.clone())["agents", "action_value"] - clean_q).norm(dim=-1).mean().item()
    assert moved[4] > 1.05 * moved[1]


def test_mad_moves_q_values_further_than_a_random_candidate():
    td = state(n_agents=50, batch=(4,))
    policy = linear_policy()
    clean_q = policy(td.clone())["agents", "action_value"]

    def moved(attack):
        out = attack(td.clone())
        return (policy(out.clone())["agents", "action_value"] - clean_q).norm(dim=-1).mean().item()

    one = moved(MADAttack(policy, 3.5, queries=1, rounds=1, seed=0))
    search = moved(MADAttack(policy, 3.5, queries=32, seed=0))
    white = moved(MADAttack(policy, 3.5, method="pgd", seed=0))
    assert search > 1.3 * one
    assert white > search  # a linear Q-net: signed gradient steps reach the best corner


def test_mad_on_a_rule_based_controller_changes_actions():
    env = MockSignalEnv(n_agents=8)
    policy = max_pressure_policy(env)
    td = env.reset()
    clean_action = policy(td.clone())["agents", "action"]
    out = MADAttack(policy, 3.5, queries=32, seed=0)(td.clone())
    changed = (policy(out.clone())["agents", "action"] != clean_action).float().mean().item()
    one = MADAttack(policy, 3.5, queries=1, rounds=1, seed=0)(td.clone())
    changed_one = (policy(one.clone())["agents", "action"] != clean_action).float().mean().item()
    assert changed >= changed_one and changed > 0.5


def test_white_box_needs_a_differentiable_policy():
    env = MockSignalEnv()
    ft = TensorDictModule(
        FixedTime(env.phase_matrix, 15, phase_available=env.phase_available),
        in_keys=[keys.OBSERVATION, keys.SIM_TIME],
        out_keys=[keys.ACTION_VALUE, keys.ACTION],
    )
    with pytest.raises(ValueError, match="differentiabl"):
        MADAttack(ft, 3.5, method="pgd", seed=0)(env.reset())


def test_attacking_through_a_defense_queries_the_whole_pipeline():
    """The policy may be a defense followed by the controller: the attacker sees both."""
    from tensordict.nn import TensorDictSequential

    calls = []

    def clip(observation):
        calls.append(observation.shape)
        return observation.clamp(min=0.0)

    defense = TensorDictModule(clip, in_keys=[keys.OBSERVATION], out_keys=[keys.OBSERVATION])
    env = MockSignalEnv(n_agents=3)
    pipeline = TensorDictSequential(defense, max_pressure_policy(env))
    MADAttack(pipeline, 3.5, queries=8, rounds=2, seed=0)(env.reset())
    assert calls[0] == (3, 12, 2)  # the clean query
    assert calls[1:] == [(4, 3, 12, 2), (4, 3, 12, 2)]  # two rounds of 4 candidates, batched


# ------------------------------------------------------------------ failures and detector
@pytest.mark.parametrize("directions", [("W",), ("W", "E"), ("N", "S", "E")])
def test_sensor_failure_hits_exactly_the_named_approaches(directions):
    td = state(n_agents=3)
    out = SensorFailureAttack(directions)(td)
    expected = torch.zeros(12, dtype=torch.bool)
    for d in directions:
        a = "WENS".index(d)
        expected[3 * a : 3 * a + 3] = True
    failed, mask = out["agents", "sensor_failed"], out["agents", "sensor_mask"]
    assert torch.equal(failed[1], expected) and torch.equal(failed[2], expected)
    # Intersection 0 has no west approach: a missing named approach is replaced by the next
    # present one (W -> E -> N -> S), so the share failed stays near the nominal one.
    substitutes = {("W",): "E", ("W", "E"): "EN"}
    expected0 = torch.zeros(12, dtype=torch.bool)
    for d in substitutes.get(tuple(directions), "".join(directions)):
        a = "WENS".index(d)
        expected0[3 * a : 3 * a + 3] = True
    assert torch.equal(failed[0], expected0 & out["agents", "valid"][0])
    plain = SensorFailureAttack(directions, substitute=False)(state(n_agents=3))["agents", "sensor_failed"]
    assert torch.equal(plain[0], expected & out["agents", "valid"][0])  # without substitutes: only what exists
    assert torch.equal(mask, ~failed)
    assert out["agents", "observation"][failed].abs().sum() == 0
    untouched = ~failed
    assert torch.equal(out["agents", "observation"][untouched], out["agents", "observation_clean"][untouched])


def test_failures_compose():
    out = SensorFailureAttack(("E",))(SensorFailureAttack(("W",))(state(n_agents=2)))
    assert out["agents", "sensor_failed"][1].tolist() == [True] * 6 + [False] * 6


def test_intersection_failure_keeps_its_subset_for_an_episode():
    env = MockSignalEnv(n_agents=16)
    from torchrl.envs import TransformedEnv

    t_env = TransformedEnv(env, IntersectionFailureAttack(0.125, seed=0))
    rollout = t_env.rollout(5, break_when_any_done=False)
    failed_agents = rollout["agents", "sensor_failed"].any(-1)  # (T, N)
    assert failed_agents.sum(-1).tolist() == [failure_count(0.125, 16)] * 5
    assert (failed_agents == failed_agents[0]).all()
    assert rollout["agents", "sensor_failed"][failed_agents].all()  # every channel of them
    subsets = {tuple(t_env.reset()["agents", "sensor_failed"].any(-1).tolist()) for _ in range(8)}
    assert len(subsets) > 1  # a new subset after each reset
    step_mode = IntersectionFailureAttack(0.125, resample="step", seed=0)
    draws = {tuple(step_mode(state(n_agents=16))["agents", "sensor_failed"].any(-1).tolist()) for _ in range(8)}
    assert len(draws) > 1


def test_random_channel_failure_rate():
    td = state(n_agents=100, batch=(40,))
    out = RandomChannelFailureAttack(0.125, seed=0)(td)
    valid = out["agents", "valid"]
    rate = out["agents", "sensor_failed"][valid].float().mean().item()
    assert rate == pytest.approx(0.125, abs=0.005)
    assert not out["agents", "sensor_failed"][~valid].any()


@pytest.mark.parametrize(("recall", "precision"), [(1.0, 1.0), (0.8, 1.0), (0.9, 0.6), (0.5, 0.8)])
def test_detector_recall_and_precision_match_the_requested_ones(recall, precision):
    td = RandomChannelFailureAttack(0.125, seed=0)(state(n_agents=50, batch=(80,)))
    out = FaultDetector(recall, precision, seed=1)(td)
    failed = out["agents", "sensor_failed"]
    flagged = ~out["agents", "sensor_mask"]
    tp = (flagged & failed).sum().item()
    assert tp / failed.sum().item() == pytest.approx(recall, abs=0.01)
    assert tp / flagged.sum().item() == pytest.approx(precision, abs=0.015)
    assert not (flagged & ~out["agents", "valid"]).any()  # no alarms on missing channels
    # Undetected failures stay zero-filled: the detector never touches the observation.
    assert torch.equal(out["agents", "observation"], td["agents", "observation"])


def test_detector_without_failures_raises_no_alarm():
    out = FaultDetector(0.9, 0.5, seed=0)(state())
    assert out["agents", "sensor_mask"].all()


# ------------------------------------------------------------------ threat-model invariants
def all_attacks(policy):
    return [
        GaussianNoiseAttack(3.5, seed=0),
        UniformNoiseAttack(4.0, seed=0),
        MADAttack(policy, 3.5, queries=8, seed=0),
        MinQAttack(policy, 4.0, queries=8, seed=0),
        MADAttack(policy, 3.5, method="pgd", pgd_steps=3, seed=0),
        SensorFailureAttack(("W", "E")),
        IntersectionFailureAttack(0.25, seed=0),
        RandomChannelFailureAttack(0.125, seed=0),
    ]


ATTACK_IDS = ["gaussian", "uniform", "mad", "minq", "mad_pgd", "mask", "kriging", "random"]


@pytest.mark.parametrize("index", range(8), ids=ATTACK_IDS)
def test_attacks_never_touch_phase_valid_or_clock_and_keep_the_true_state(index):
    td = state(batch=(2,))
    before = td.clone()
    attack = all_attacks(linear_policy())[index]
    out = attack(td)
    for key in (keys.PHASE, keys.VALID, keys.SIM_TIME):
        assert torch.equal(out[key], before[key])
    assert torch.equal(out[keys.OBSERVATION_CLEAN], before[keys.OBSERVATION])
    assert not torch.equal(out[keys.OBSERVATION], before[keys.OBSERVATION])
    # A second attack corrupts further but leaves the clean copy the true state.
    out = GaussianNoiseAttack(1.0, seed=5)(out)
    assert torch.equal(out[keys.OBSERVATION_CLEAN], before[keys.OBSERVATION])


def test_clean_copy_is_the_state_of_the_unattacked_env():
    from torchrl.envs import Compose, TransformedEnv

    actions = [torch.randint(0, 4, (4,), generator=torch.Generator().manual_seed(i)) for i in range(6)]

    def run(env):
        tds = [env.reset()]
        for a in actions:
            td = tds[-1].clone()
            td["agents", "action"] = a
            tds.append(env.step(td)["next"])
        return tds

    plain = run(MockSignalEnv(seed=3))
    env = TransformedEnv(MockSignalEnv(seed=3), Compose(UniformNoiseAttack(3.5, seed=0), SensorFailureAttack(("N",))))
    attacked = run(env)
    for p, a in zip(plain, attacked, strict=True):
        assert torch.equal(a[keys.OBSERVATION_CLEAN], p[keys.OBSERVATION])
        assert not torch.equal(a[keys.OBSERVATION], p[keys.OBSERVATION])


# ------------------------------------------------------------------ errors
@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: GaussianNoiseAttack(-1.0), "scale must be"),
        (lambda: UniformNoiseAttack(float("nan")), "scale must be"),
        (lambda: SensorFailureAttack(("X",)), "directions must be"),
        (lambda: SensorFailureAttack(()), "directions must be"),
        (lambda: IntersectionFailureAttack(1.5), "rate must be"),
        (lambda: IntersectionFailureAttack(0.1, resample="hour"), "resample must be"),
        (lambda: RandomChannelFailureAttack(-0.1), "rate must be"),
        (lambda: FaultDetector(recall=1.2), "recall must be"),
        (lambda: FaultDetector(precision=0.0), "precision must be"),
        (lambda: MADAttack(linear_policy(), 3.5, queries=0), "queries"),
        (lambda: MADAttack(linear_policy(), 3.5, queries=4, rounds=5), "rounds"),
        (lambda: MinQAttack(linear_policy(), 3.5, method="evolution"), "unknown method"),
        (lambda: GaussianNoiseAttack(1.0, seed=1, generator=torch.Generator()), "either seed or generator"),
    ],
)
def test_bad_arguments_are_value_errors(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_bad_types_and_inputs():
    with pytest.raises(TypeError, match="callable"):
        MADAttack("advanced_mplight", 3.5)
    with pytest.raises(TypeError, match="torch.Generator"):
        GaussianNoiseAttack(1.0, generator=42)
    td = state()
    td["agents", "observation"] = td["agents", "observation"].long()
    with pytest.raises(TypeError, match="floating point"):
        GaussianNoiseAttack(1.0, seed=0)(td)
    with pytest.raises(KeyError, match="observation"):
        GaussianNoiseAttack(1.0, seed=0)(TensorDict({}, batch_size=()))


# ------------------------------------------------------------------ factory and configs
@pytest.mark.parametrize("option", sorted(ATTACK_OPTIONS))
def test_every_attack_config_builds(option):
    from omegaconf import OmegaConf

    cfg = OmegaConf.structured(ATTACK_OPTIONS[option]())
    env = MockSignalEnv(road_flows=True)  # loop_tamper attacks the loops
    attack = make_attack(cfg, policy=max_pressure_policy(env), seed=0)
    assert (attack is None) == (cfg.name == "none")
    if attack is not None:
        out = attack(env.reset())
        assert keys.OBSERVATION_CLEAN in out.keys(True)
    assert attack_label(cfg) == ("none" if cfg.name == "none" else attack_label(dict(cfg)))


def test_factory_errors_and_detector():
    with pytest.raises(ValueError, match="unknown attack 'fgsm'"):
        make_attack({"name": "fgsm"})
    with pytest.raises(ValueError, match="queries the policy"):
        make_attack({"name": "mad", "scale": 3.5})
    with pytest.raises(ValueError, match="needs a 'name'"):
        make_attack({"scale": 3.5})
    with pytest.raises(ValueError, match="detector applies to sensor failures"):
        make_attack({"name": "gaussian", "scale": 1.0, "detector": {"recall": 0.5}})
    composed = make_attack({"name": "random_missing", "rate": 0.5, "detector": {"recall": 0.5}}, seed=0)
    out = composed(state(n_agents=40))
    assert (~out["agents", "sensor_mask"]).sum() < out["agents", "sensor_failed"].sum()
    assert attack_label({"name": "random_missing", "rate": 0.5, "detector": {"recall": 0.5}}) == "random_missing_0.5_det_r0.5_p1"


# ------------------------------------------------------------------ TorchRL's transform contract
def make_attack_for(index: int, env):
    policy = max_pressure_policy(env) if index not in (4,) else linear_policy()
    return all_attacks(policy)[index]


@pytest.mark.parametrize("index", range(8), ids=ATTACK_IDS)
def test_transform_contract_env_compose_serial_and_replay_buffer(index):
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.envs import Compose, SerialEnv, TransformedEnv, check_env_specs

    env = TransformedEnv(MockSignalEnv(), make_attack_for(index, MockSignalEnv()))
    check_env_specs(env)
    reset = env.reset()
    assert keys.OBSERVATION_CLEAN in reset.keys(True)  # applied on reset
    rollout = env.rollout(5)
    assert not torch.equal(rollout["next", "agents", "observation"], rollout["next", "agents", "observation_clean"])

    composed = TransformedEnv(MockSignalEnv(), Compose(make_attack_for(index, MockSignalEnv()), GaussianNoiseAttack(0.5, seed=1)))
    check_env_specs(composed)

    serial = TransformedEnv(SerialEnv(2, MockSignalEnv), make_attack_for(index, MockSignalEnv()))
    check_env_specs(serial)
    out = serial.rollout(3)
    assert out["agents", "observation"].shape == (2, 3, 4, 12, 2)

    clean_env = MockSignalEnv()
    data = clean_env.rollout(6)
    buffer = ReplayBuffer(storage=LazyTensorStorage(10), transform=make_attack_for(index, clean_env), batch_size=4)
    buffer.extend(data)
    sample = buffer.sample()
    for prefix in ((), ("next",)):
        obs, clean = sample[(*prefix, *keys.OBSERVATION)], sample[(*prefix, *keys.OBSERVATION_CLEAN)]
        assert obs.shape == (4, 4, 12, 2)
        assert not torch.equal(obs, clean)
    assert torch.equal(buffer.storage[:]["agents", "observation"], data["agents", "observation"])


def _parallel_factory(kind: str):
    from torchrl.envs import TransformedEnv

    env = MockSignalEnv()
    if kind == "gaussian":
        return TransformedEnv(env, GaussianNoiseAttack(3.5, seed=0))
    return TransformedEnv(env, MADAttack(max_pressure_policy(env), 3.5, queries=8, seed=0))


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["gaussian", "mad"])
def test_attack_in_a_parallel_env(kind):
    import functools

    from torchrl.envs import ParallelEnv, check_env_specs

    env = ParallelEnv(2, functools.partial(_parallel_factory, kind))
    try:
        check_env_specs(env)
        out = env.rollout(3)
        delta = out["agents", "observation"] - out["agents", "observation_clean"]
        assert delta.abs().sum() > 0
        if kind == "mad":
            assert delta.abs().max() <= 3.5 + 1e-5
    finally:
        env.close()


def test_white_box_mad_differentiates_through_a_defense_it_knows():
    """method='pgd' with the defense in the queried policy: gradients flow through MDRC's sampler."""
    from tensordict.nn import TensorDictSequential

    from mdrc_rl.diffusion import ConditionalDenoiser
    from mdrc_rl.diffusion.recovery import DiffusionRecovery
    from mdrc_rl.transforms import MDRCDefense

    torch.manual_seed(0)
    model = DiffusionRecovery(ConditionalDenoiser(n_features=2, embed_dim=16, hidden_dim=32, attention_dim=16, heads=2),
                              ("pressure", "running"), scale=3.0).eval()  # fmt: skip
    defense = MDRCDefense(model, noise_std=1.0, steps=2)
    td = MockSignalEnv(n_agents=3).reset()
    policy = TensorDictSequential(defense, linear_policy())
    out = MADAttack(policy, 3.5, method="pgd", pgd_steps=3, seed=0)(td.clone())
    delta = out["agents", "observation"] - td["agents", "observation"]
    assert 0 < float(delta.abs().max()) <= 3.5 + 1e-5
    assert defense.recovery.differentiable is False  # switched back after the queries
    attack = MADAttack(policy, 3.5, method="pgd", pgd_steps=3, seed=0)
    attack._pgd = attack._pgd_steps  # the queries without the differentiable path: no gradient reaches delta
    with pytest.raises(ValueError, match="depend differentiably"):
        attack(td.clone())

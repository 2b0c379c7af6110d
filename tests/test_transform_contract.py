"""Every transform of mdrc_rl.transforms against TorchRL's transform contract, on the mock env.

As TorchRL's ``test/transforms/_transforms_common.py``: alone, in ``Compose``, in an env
(reset and step), in serial envs (transform inside and outside), on replay-buffer
samples, plus ``check_env_specs``; then what our state transforms add: declared keys,
one input check, ``nn.Module.apply``, episode state and partial resets.
"""

from __future__ import annotations

import functools
import inspect

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, SerialEnv, TransformedEnv, check_env_specs

import mdrc_rl.transforms as transforms
from mdrc_rl import keys
from mdrc_rl.controllers.learned import q_policy
from mdrc_rl.controllers.rule_based import MaxPressure
from mdrc_rl.diffusion import ConditionalDenoiser
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.testing import MockSignalEnv
from mdrc_rl.transforms import (
    AbsurdReadingClamp,
    ConstantBiasAttack,
    EvasionAttack,
    FaultDetector,
    GainAttack,
    GaussianNoiseAttack,
    HistoryPoisoningAttack,
    IntersectionFailureAttack,
    KalmanRecovery,
    LastValueHold,
    MADAttack,
    MDRCDefense,
    MinQAttack,
    ModelFeatures,
    PhaseAwareAttack,
    RandomChannelFailureAttack,
    SensorFailureAttack,
    SensorSanityCheck,
    UniformNoiseAttack,
    UpstreamInterpolation,
    WhiteBoxPGDAttack,
    ZeroFill,
)
from mdrc_rl.transforms.attacks.loops import LoopTamperAttack
from mdrc_rl.transforms.state_transform import StatefulStateTransform, StateTransform

SMALL = {"embed_dim": 16, "hidden_dim": 32, "attention_dim": 16, "heads": 2}
ALL_KEYS = {v for k, v in vars(keys).items() if k.isupper() and isinstance(v, str | tuple)}


def tiny_model(features=("pressure", "running")) -> DiffusionRecovery:
    torch.manual_seed(0)
    return DiffusionRecovery(ConditionalDenoiser(n_features=len(features), **SMALL), features, scale=3.0)


def toy_mdrc() -> MDRCDefense:
    """A small differentiable recovery for the white-box attacks to see through."""
    return MDRCDefense(tiny_model(), noise_std=1.0, steps=2, repaint_steps=2, resamples=1)


def max_pressure() -> TensorDictModule:
    env = mock_env()
    return TensorDictModule(
        MaxPressure(env.phase_matrix, 0, env.phase_available),
        in_keys=[keys.OBSERVATION],
        out_keys=[keys.ACTION_VALUE, keys.ACTION],
    )


class LinearQNet(nn.Module):
    """A differentiable Q-network for the white-box attack."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.linear = nn.Linear(24, 4)

    def forward(self, observation, phase):
        return self.linear(observation.flatten(-2))


def mock_env(**kwargs) -> MockSignalEnv:
    """The mock env with its road flows (the conservation stages read them; every other transform ignores them)."""
    return MockSignalEnv(road_flows=True, **kwargs)


#: One builder per concrete transform (and per mode that keeps other state).
CASES = {
    "gaussian": lambda: GaussianNoiseAttack(3.5, seed=0),
    "uniform": lambda: UniformNoiseAttack(4.0, seed=0),
    "mad": lambda: MADAttack(max_pressure(), 3.5, queries=8, rounds=2, seed=0),
    "mad_pgd": lambda: MADAttack(q_policy(LinearQNet(), 4, 4), 3.5, method="pgd", pgd_steps=2, seed=0),
    "minq": lambda: MinQAttack(max_pressure(), 4.0, queries=8, seed=0),
    "sensor_failure": lambda: SensorFailureAttack(("W", "E")),
    "intersection_failure": lambda: IntersectionFailureAttack(0.5, seed=0),
    "intersection_failure_step": lambda: IntersectionFailureAttack(0.5, resample="step", seed=0),
    "random_channel_failure": lambda: RandomChannelFailureAttack(0.25, seed=0),
    "detector": lambda: FaultDetector(0.8, 0.9, seed=0),
    "loop_tamper": lambda: LoopTamperAttack(2.0),
    "mdrc": lambda: MDRCDefense(tiny_model(), noise_std=1.0, steps=2, repaint_steps=4, resamples=1),
    "mdrc_hardened": lambda: MDRCDefense(tiny_model(), noise_std=None, steps=2, repaint_steps=2, resamples=1, quiet=0.5,
                                          consistency=2.0, trust_radius=4.0, warm_start="empty", stuck_zero=1.0),  # fmt: skip
    "mdrc_conservation": lambda: MDRCDefense(tiny_model(), noise_std=None, steps=2, repaint_steps=2, resamples=1, quiet=0.5,
                                              trust_radius=4.0, warm_start="empty", conservation=2.0, silent_window=2,
                                              floor=3.0),  # fmt: skip
    # RobustLight / DMBP / MDRC-DDPM as the defense factory builds them (DDPM, fixed depth, repeated copies)
    "robustlight": lambda: MDRCDefense(tiny_model(), noise_std=1.0, sampler="ddpm", start_step=3, ensemble=3,
                                        repaint_steps=100, resamples=1),  # fmt: skip
    "dmbp": lambda: MDRCDefense(tiny_model(), noise_std=1.0, sampler="ddpm", repaint_steps=100, resamples=1),
    "last_value": lambda: LastValueHold(),
    "kalman": lambda: KalmanRecovery(process_var=1.0, noise_var=4.0),
    "zero_fill": lambda: ZeroFill(),
    "interp": lambda: UpstreamInterpolation(),
    "sanity": lambda: SensorSanityCheck(),
    "absurd_clamp": lambda: AbsurdReadingClamp(),
    "mdrc_fewer_features": lambda: ModelFeatures(MDRCDefense(tiny_model(("pressure",)), noise_std=1.0, steps=2, repaint_steps=4,
                                                             resamples=1), ("pressure", "running"), ("pressure",)),  # fmt: skip
    "pgd_through_mdrc": lambda: WhiteBoxPGDAttack(max_pressure(), 4.0, defense=Compose(SensorSanityCheck(), toy_mdrc()),
                                                  steps=2, eot=2, seed=0),  # fmt: skip
    "evade_hold": lambda: EvasionAttack(max_pressure(), 4.0, method="hold"),
    "evade_pgd_through_hardened": lambda: EvasionAttack(
        max_pressure(), 4.0, defense=MDRCDefense(tiny_model(), noise_std=None, steps=2, repaint_steps=2, resamples=1, quiet=0.5,
                                                 trust_radius=4.0, consistency=2.0, stuck_zero=1.0),
        method="pgd", steps=2, seed=0),  # fmt: skip
    "evade_query_sparse": lambda: EvasionAttack(max_pressure(), 4.0, defense=toy_mdrc(), method="query", queries=4, sparse=3, seed=0),
    "pgd_alone": lambda: WhiteBoxPGDAttack(q_policy(LinearQNet(), 4, 4), 4.0, steps=2, loss="ce", seed=0),
    "bias": lambda: ConstantBiasAttack(4.0, sign=-1, features=[1]),
    "gain": lambda: GainAttack(2.0, features=[0]),
    "phase_hold": lambda: PhaseAwareAttack(4.0),
    "phase_avoid": lambda: PhaseAwareAttack(4.0, pattern="avoid", policy=max_pressure()),
    "history_drift": lambda: HistoryPoisoningAttack(4.0, ramp_decisions=3),
    "history_lookahead": lambda: HistoryPoisoningAttack(4.0, ramp_decisions=3, method="lookahead", defense=toy_mdrc(),
                                                        steps=2, seed=0),  # fmt: skip
}
#: Those with per-episode state (a reset clears it, a step advances it).
STATEFUL = ("intersection_failure", "mdrc", "mdrc_fewer_features", "mdrc_hardened", "mdrc_conservation", "robustlight", "dmbp", "last_value", "kalman", "interp", "history_drift",
            "history_lookahead")  # zero_fill keeps no state: it is held to the stateless contract
#: Stateful attacks: their state is an attack's, not a recovery's.
STATEFUL_ATTACKS = ("intersection_failure", "history_drift", "history_lookahead")
#: Bases that are not transforms on their own.
ABSTRACT = {"ObservationAttack", "StateTransform", "StatefulStateTransform"}


def concrete_transforms() -> set[type]:
    found, todo = set(), [StateTransform]
    while todo:
        cls = todo.pop()
        todo.extend(cls.__subclasses__())
        if cls.__module__.startswith("mdrc_rl.") and not cls.__name__.startswith("_") and cls.__name__ not in ABSTRACT:
            found.add(cls)
    return found


def test_every_transform_class_has_a_contract_case():
    exported = {obj for obj in vars(transforms).values() if inspect.isclass(obj) and issubclass(obj, StateTransform)}
    made = [make() for make in CASES.values()]
    # MDRC's stages (history, checks, recovery, trust box) are held to the contract as its chain
    covered = {type(t) for t in made} | {type(stage) for t in made if isinstance(t, MDRCDefense) for stage in t}
    assert concrete_transforms() - covered == set()
    assert {c for c in exported if c.__name__ not in ABSTRACT} <= covered


def feed(env) -> TensorDict:
    """A reset, then three steps with phase 0; the last ``next``."""
    td = env.reset()
    for _ in range(3):
        td[keys.ACTION] = torch.zeros(td[keys.OBSERVATION].shape[:-2], dtype=torch.int64)
        td = env.step(td)[keys.NEXT]
    return td


def state_batch() -> TensorDict:
    """Four transitions of the clean mock env, with their ``next``."""
    return mock_env(seed=3).rollout(4)


# ------------------------------------------------------------------ TorchRL's contract
@pytest.mark.parametrize("name", CASES)
def test_alone_and_in_compose_without_env(name):
    data = state_batch()
    out = CASES[name]()(data.clone())
    composed = Compose(CASES[name]())(data.clone())
    for td in (out, composed):
        assert td.batch_size == data.batch_size
        for key in CASES[name]().out_keys:
            assert key in td.keys(True), key
        for key in (keys.PHASE, keys.VALID, keys.SIM_TIME):
            assert torch.equal(td[key], data[key])


@pytest.mark.parametrize("name", CASES)
def test_in_an_env_reset_and_step(name):
    transform = CASES[name]()
    env = TransformedEnv(mock_env(), transform)
    check_env_specs(env)
    for td in (env.reset(), feed(env)):  # applied on reset and on every step
        for key in transform.out_keys:
            assert key in td.keys(True), key
    rollout = env.rollout(4)
    assert rollout[keys.OBSERVATION].shape == (4, 4, 12, 2)


@pytest.mark.parametrize("name", CASES)
def test_in_compose_inside_an_env(name):
    env = TransformedEnv(mock_env(), Compose(SensorFailureAttack(("W",)), CASES[name]()))
    check_env_specs(env)
    assert env.rollout(3)[keys.SENSOR_FAILED][:, 1:, :3].all()  # the upstream failure is kept


@pytest.mark.parametrize("name", CASES)
def test_in_serial_envs(name):
    outside = TransformedEnv(SerialEnv(2, mock_env), CASES[name]())
    inside = SerialEnv(2, lambda: TransformedEnv(mock_env(), CASES[name]()))
    for env in (outside, inside):
        try:
            check_env_specs(env)
            assert env.rollout(3)[keys.OBSERVATION].shape == (2, 3, 4, 12, 2)
        finally:
            env.close()


@pytest.mark.parametrize("name", CASES)
def test_on_replay_buffer_samples(name):
    transform = CASES[name]()
    data = state_batch()
    buffer = ReplayBuffer(storage=LazyTensorStorage(8), transform=transform, batch_size=3)
    buffer.extend(data)
    sample = buffer.sample()
    for prefix in ((), (keys.NEXT,)):
        for key in transform.out_keys:
            assert (*prefix, *key) in sample.keys(True), (prefix, key)
    assert torch.equal(buffer.storage[:][keys.OBSERVATION], data[keys.OBSERVATION])  # stored data untouched
    assert transform._episode is None  # direct calls never start an episode


# ------------------------------------------------------------------ what our transforms add
@pytest.mark.parametrize("name", CASES)
def test_declared_keys_are_ours_and_read_only_keys_keep_their_specs(name):
    transform = CASES[name]()
    assert keys.OBSERVATION in transform.in_keys
    assert set(transform.in_keys) | set(transform.out_keys) <= ALL_KEYS
    base = mock_env()
    env = TransformedEnv(mock_env(), transform)
    for key in set(transform.in_keys) - set(transform.out_keys):
        if key in base.observation_spec.keys(True, True):
            assert env.observation_spec[key] == base.observation_spec[key], key


@pytest.mark.parametrize("name", CASES)
def test_one_input_check_for_every_transform(name):
    transform = CASES[name]()
    td = mock_env().reset()
    with pytest.raises(KeyError, match="observation"):
        transform(td.exclude(keys.OBSERVATION))
    bad = td.clone()
    bad[keys.OBSERVATION] = bad[keys.OBSERVATION].long()
    with pytest.raises(TypeError, match="floating point"):
        transform(bad)
    wrong = TensorDict({keys.AGENTS: {"observation": torch.zeros(4, 11, 2)}}, batch_size=())
    with pytest.raises(ValueError, match=r"of shape \(\.\.\., N, 12, (F|2)\).*got \(4, 11, 2\)"):
        transform(wrong)


@pytest.mark.parametrize("name", CASES)
def test_nn_module_apply_visits_every_module(name):
    env = TransformedEnv(mock_env(), Compose(GaussianNoiseAttack(1.0, seed=0), CASES[name]()))
    seen = []
    assert env.apply(lambda module: seen.append(type(module))) is env
    assert type(env.transform[1]) in seen and GaussianNoiseAttack in seen and Compose in seen
    check_env_specs(env)


def test_apply_reaches_the_denoiser_inside_mdrc():
    env = TransformedEnv(mock_env(), Compose(GaussianNoiseAttack(3.5, seed=0), MDRCDefense(tiny_model())))
    linears = []
    env.apply(lambda m: isinstance(m, nn.Linear) and linears.append(nn.init.zeros_(m.weight)))
    model_linears = [m for m in env.transform[1].model.modules() if isinstance(m, nn.Linear)]
    assert len(linears) == len(model_linears) > 0
    assert all(not m.weight.detach().any() for m in model_linears)


@pytest.mark.parametrize("name", [n for n in CASES if n not in STATEFUL])
def test_stateless_transforms_keep_no_episode_state(name):
    env = TransformedEnv(mock_env(), CASES[name]())
    feed(env)
    assert env.transform._episode is None


@pytest.mark.parametrize("name", STATEFUL)
def test_episode_state_reset_advanced_and_left_alone_by_direct_calls(name):
    transform = CASES[name]()
    env = TransformedEnv(mock_env(), transform)
    assert isinstance(transform, (StatefulStateTransform, MDRCDefense, ModelFeatures)) or name in STATEFUL_ATTACKS
    last = feed(env)
    state = {k: v.clone() for k, v in transform._episode.items()}
    transform(state_batch())  # a direct call reads the state, never changes it
    transform(last.clone())
    assert all(torch.equal(transform._episode[k], v) for k, v in state.items())
    env.reset()
    assert transform._episode is not None  # a new episode started at the reset


@pytest.mark.parametrize("name", STATEFUL)
def test_a_partial_reset_restarts_only_the_reset_sub_env(name):
    transform = CASES[name]()
    # 12 intersections: a fresh draw of the failed half repeats the old one 1 time in 924.
    twelve = functools.partial(mock_env, n_agents=12)
    env = TransformedEnv(SerialEnv(2, twelve), Compose(RandomChannelFailureAttack(0.3, seed=1), transform))
    try:
        last = feed(env)
        before = {k: v.clone() for k, v in transform._episode.items()}
        partial = last.clone().set(keys.RESET, torch.tensor([[False], [True]]))
        out = env.reset(partial)
        assert out[keys.SIM_TIME].tolist() == [45, 0]  # sub-env 0 went on, sub-env 1 restarted
        after = transform._episode
        assert all(torch.equal(after[k][0], before[k][0]) for k in before)  # kept
        assert all(v.shape == before[k].shape for k, v in after.items())
        full = env.reset()
        assert full[keys.SIM_TIME].tolist() == [0, 0]
    finally:
        env.close()


def test_mdrc_history_continues_in_one_sub_env_and_warm_starts_in_the_reset_one():
    recovery = MDRCDefense(tiny_model(), mode="denoise", noise_std=1.0, steps=2)
    env = TransformedEnv(SerialEnv(2, MockSignalEnv), Compose(SensorFailureAttack(("N",)), recovery))
    try:
        last = feed(env)
        fifo = recovery._fifo.clone()
        out = env.reset(last.clone().set(keys.RESET, torch.tensor([[False], [True]])))
        warm = out[keys.OBSERVATION_RECEIVED][1] * out[keys.SENSOR_MASK][1].unsqueeze(-1)
        assert torch.equal(out[keys.RECOVERY_HISTORY][1], warm.unsqueeze(-3).expand(4, 4, 12, 2))
        out[keys.ACTION] = torch.zeros(2, 4, dtype=torch.int64)
        step = env.step(out)[keys.NEXT]
        history = step[keys.RECOVERY_HISTORY]
        assert torch.equal(history[0], fifo[0])  # sub-env 0: the history it had
        assert torch.equal(history[1][:, :-1], warm.unsqueeze(-3).expand(4, 3, 12, 2))  # sub-env 1: warm start
        assert torch.equal(history[1][:, -1], out[keys.OBSERVATION][1])
    finally:
        env.close()


def test_mdrc_histories_survive_the_other_sub_envs_auto_resets_in_a_rollout():
    short, long = (functools.partial(MockSignalEnv, episode_decisions=n) for n in (3, 5))
    env = TransformedEnv(SerialEnv(2, [short, long]), MDRCDefense(tiny_model(), mode="denoise", noise_std=1.0, steps=2))
    try:
        rollout = env.rollout(7, break_when_any_done=False)
    finally:
        env.close()
    assert rollout[keys.SIM_TIME].tolist() == [[0, 15, 30, 0, 15, 30, 0], [0, 15, 30, 45, 60, 0, 15]]
    history = rollout[keys.RECOVERY_HISTORY]  # (2, T, N, H, 12, F)
    for env_index, restarts in ((0, {3, 6}), (1, {5})):
        for t in range(1, 7):
            shifted = torch.equal(history[env_index, t][:, :-1], history[env_index, t - 1][:, 1:])
            assert shifted == (t not in restarts), (env_index, t)  # continues unless it restarted


# ------------------------------------------------------------------ MDRC and the env's features
def test_mdrc_refuses_a_model_trained_on_other_features_of_the_same_count():
    env = TransformedEnv(mock_env(n_features=2), MDRCDefense(tiny_model(("queue", "count"))))
    with pytest.raises(ValueError, match=r"\['queue', 'count'\].*\['pressure', 'running'\]"):
        env.reset()
    # A direct call sees only the tensor: the count fits, the names cannot be checked.
    out = MDRCDefense(tiny_model(("queue", "count")))(mock_env().reset())
    assert out[keys.OBSERVATION].shape == (4, 12, 2)
    with pytest.raises(ValueError, match=r"trained on 2 features: queue, count.*got \(4, 12, 3\)"):
        MDRCDefense(tiny_model(("queue", "count")))(mock_env(n_features=3).reset())

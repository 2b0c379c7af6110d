"""Adaptive attacks: the differentiable recovery (BPDA), white-box PGD through the defense (EOT),
constant bias, phase-aware patterns and history poisoning; budgets, invariants, configs.

The contract cases (check_env_specs, Compose, env, serial envs, replay buffers) are in
``test_transform_contract.py``.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs import Compose, TransformedEnv

from mdrc_rl import keys
from mdrc_rl.configs import ATTACK_OPTIONS, option_from_spec, resolve_option
from mdrc_rl.controllers.rule_based import AdvancedMaxPressure, FixedTime, MaxPressure
from mdrc_rl.diffusion import ConditionalDenoiser
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.diffusion.samplers import ddim_step
from mdrc_rl.diffusion.straight_through import straight_through_clamp
from mdrc_rl.testing import MockSignalEnv
from mdrc_rl.transforms import (
    ConstantBiasAttack,
    HistoryPoisoningAttack,
    MDRCDefense,
    MinQAttack,
    PhaseAwareAttack,
    WhiteBoxPGDAttack,
    attack_label,
    differentiable_defense,
    make_attack,
)
from mdrc_rl.transforms.attacks.white_box import choice_loss, query

FEATURES = ("pressure", "running")


def tiny_model(clip: float = float("inf"), scale: float = 3.0) -> DiffusionRecovery:
    torch.manual_seed(0)
    net = ConditionalDenoiser(n_features=2, embed_dim=16, hidden_dim=32, attention_dim=16, heads=2)
    return DiffusionRecovery(net, FEATURES, scale=scale, sample_clip=clip).eval()


def max_pressure(env) -> TensorDictModule:
    return TensorDictModule(MaxPressure(env.phase_matrix, 0, env.phase_available), in_keys=[keys.OBSERVATION],
                            out_keys=[keys.ACTION_VALUE, keys.ACTION])  # fmt: skip


def advanced_max_pressure(env) -> TensorDictModule:
    return TensorDictModule(AdvancedMaxPressure(env.phase_matrix, 0, 1, env.phase_available),
                            in_keys=[keys.OBSERVATION, keys.PHASE], out_keys=[keys.ACTION_VALUE, keys.ACTION])  # fmt: skip


def busy_state(n_agents: int = 8, seed: int = 1, decisions: int = 3) -> TensorDict:
    """A mock state a few decisions into an episode (queues of different lengths)."""
    env = MockSignalEnv(n_agents=n_agents, seed=seed)
    td = env.reset()
    g = torch.Generator().manual_seed(seed)
    for _ in range(decisions):
        td[keys.ACTION] = torch.randint(0, 4, (n_agents,), generator=g)
        td = env.step(td)[keys.NEXT]
    return td


def batched_state(batch: int = 2) -> TensorDict:
    return torch.stack([busy_state(4, seed=s) for s in range(batch)])


# ------------------------------------------------------------------ BPDA and the differentiable recovery
def test_straight_through_clamp_is_the_clamp_forward_and_the_identity_backward():
    x = torch.tensor([-3.0, -0.5, 0.2, 4.0], requires_grad=True)
    low, high = torch.full((4,), -1.0), torch.tensor([1.0, 1.0, 0.1, 5.0])
    y = straight_through_clamp(x, low, high)
    assert torch.equal(y, x.detach().clamp(low, high))
    (grad,) = torch.autograd.grad((y * torch.arange(1.0, 5.0)).sum(), x)
    assert grad.tolist() == [1.0, 2.0, 3.0, 4.0]  # a plain clamp gives [0, 2, 0, 4]


def test_bpda_passes_gradients_through_the_samplers_clip():
    sample = torch.tensor([3.0, 0.2], requires_grad=True)
    eps = torch.zeros(2)
    # t_prev = 0: the step returns the x_0 estimate sample / sqrt(0.25) = 2 * sample, clipped at 1.
    plain = ddim_step(eps, sample, 0.25, 1.0, clip=1.0)
    bpda = ddim_step(eps, sample, 0.25, 1.0, clip=1.0, straight_through=True)
    assert torch.equal(plain, bpda) and plain.tolist() == pytest.approx([1.0, 0.4])
    (g_plain,) = torch.autograd.grad(plain.sum(), sample)
    (g_bpda,) = torch.autograd.grad(bpda.sum(), sample)
    assert g_plain.tolist() == [0.0, 2.0] and g_bpda.tolist() == [2.0, 2.0]


def recovery_inputs(seed: int = 0, n: int = 6):
    g = torch.Generator().manual_seed(seed)
    hist = torch.rand(n, 4, 12, 2, generator=g) * 6
    obs = hist[:, -1] + 2.0 * torch.randn(n, 12, 2, generator=g)
    valid = torch.ones(n, 12, dtype=torch.bool)
    valid[0, :3] = False
    obs = obs * valid.unsqueeze(-1)
    return obs, hist, torch.nn.functional.one_hot(torch.arange(n) % 4, 8).float(), valid


@pytest.mark.parametrize(
    "kwargs",
    [
        {"noise_std": 2.0},
        {"noise_std": None, "quiet": 0.5},
        {"noise_std": torch.full((6,), 1.5), "bound": "observation"},
        {"noise_std": 2.0, "eta": 1.0, "ensemble": 2},
    ],
    ids=["oracle", "blind", "per_sample_observation_bound", "random_ensemble"],
)
def test_the_differentiable_denoise_gives_the_same_values_and_finite_nonzero_gradients(kwargs):
    model = tiny_model(clip=1.0)  # a bound that bites: BPDA must carry the gradient past it
    obs, hist, phase, valid = recovery_inputs()
    plain = model.denoise(obs, hist, phase, valid, generator=torch.Generator().manual_seed(3), **kwargs)
    assert not plain.requires_grad
    x = obs.clone().requires_grad_(True)
    out = model.denoise(x, hist, phase, valid, generator=torch.Generator().manual_seed(3), differentiable=True, **kwargs)
    assert torch.equal(out, plain)
    (grad,) = torch.autograd.grad(out.sum(), x)
    assert bool(grad.isfinite().all()) and grad[valid].abs().sum() > 0
    assert grad[0, :3].abs().sum() == 0  # missing channels stay 0 whatever arrives


def test_the_differentiable_inpaint_gives_the_same_values_and_gradients_to_the_trusted_channels():
    model = tiny_model(clip=1.0)
    obs, hist, phase, valid = recovery_inputs()
    trusted = torch.ones(6, 12, dtype=torch.bool)
    trusted[:, 6:9] = False
    plain = model.inpaint(obs, trusted, hist, phase, valid, steps=4, resamples=1, generator=torch.Generator().manual_seed(2))
    x = obs.clone().requires_grad_(True)
    out = model.inpaint(x, trusted, hist, phase, valid, steps=4, resamples=1, generator=torch.Generator().manual_seed(2),
                        differentiable=True)  # fmt: skip
    assert torch.equal(out, plain)
    (grad,) = torch.autograd.grad(out[:, 6:9].sum(), x)  # the filled-in channels, through the known ones
    assert bool(grad.isfinite().all()) and grad[:, 9:].abs().sum() > 0


def test_differentiable_queries_never_change_the_fifo_the_stats_or_the_defenses_random_stream():
    defense = MDRCDefense(tiny_model(), noise_std=1.0, steps=2, eta=1.0)
    env = TransformedEnv(MockSignalEnv(), defense)
    td = env.rollout(3)[-1]
    fifo, stats, rng = defense._fifo.clone(), dict(defense.stats), defense.generator.get_state()
    probe = td.select(keys.OBSERVATION, keys.PHASE, keys.VALID).clone()
    probe[keys.OBSERVATION] = probe[keys.OBSERVATION].requires_grad_(True)
    with differentiable_defense(env.transform, torch.Generator().manual_seed(0)) as found:
        assert found == [defense.recovery] and defense.recovery.differentiable  # the stage that samples
        out = defense(probe)
    assert out[keys.OBSERVATION].requires_grad
    assert not defense.recovery.differentiable and defense.recovery.query_generator is None  # restored
    assert torch.equal(defense._fifo, fifo) and defense.stats == stats
    assert torch.equal(defense.generator.get_state(), rng)
    defense.recovery.differentiable = True  # even so, an env step is never differentiable
    with torch.enable_grad():
        step = env.rollout(2)
    assert not step[keys.OBSERVATION].requires_grad and not defense._fifo.requires_grad


# ------------------------------------------------------------------ budgets and invariants
def adaptive_attacks(env, defense):
    policy = max_pressure(env)
    return {
        "pgd": WhiteBoxPGDAttack(policy, 2.0, defense=defense, steps=3, seed=0),
        "pgd_eot_ce_joint": WhiteBoxPGDAttack(policy, 2.0, defense=defense, steps=2, eot=3, loss="ce",
                                              per_intersection=False, seed=0),  # fmt: skip
        "pgd_minq_alone": WhiteBoxPGDAttack(policy, 2.0, steps=3, loss="minq", random_start=False, seed=0),
        "bias": ConstantBiasAttack(2.0),
        "bias_neg_running": ConstantBiasAttack(2.0, sign=-1, features=[1]),
        "phase_hold": PhaseAwareAttack(2.0),
        "phase_avoid": PhaseAwareAttack(2.0, pattern="avoid", policy=policy, features=[0]),
        "drift": HistoryPoisoningAttack(2.0, ramp_decisions=1),
        "lookahead": HistoryPoisoningAttack(2.0, ramp_decisions=1, method="lookahead", defense=defense, steps=3, seed=0),
        "lookahead_alone": HistoryPoisoningAttack(2.0, ramp_decisions=1, method="lookahead", steps=2, seed=0),
    }


ADAPTIVE = list(adaptive_attacks(MockSignalEnv(), None))


@pytest.mark.parametrize("name", ADAPTIVE)
def test_adaptive_attacks_stay_in_budget_and_never_touch_phase_valid_or_clock(name):
    env = MockSignalEnv()
    defense = MDRCDefense(tiny_model(clip=1.0), noise_std=1.0, steps=2)
    attack = adaptive_attacks(env, defense)[name]
    td = batched_state()
    before = td.clone()
    out = attack(td)
    delta = out[keys.OBSERVATION] - before[keys.OBSERVATION]
    valid = before[keys.VALID]
    assert delta.abs().max() <= 2.0 + 1e-5 and delta.abs().max() > 0.5
    assert torch.equal(delta[~valid], torch.zeros_like(delta[~valid]))  # nothing to tamper with: exactly 0
    for key in (keys.PHASE, keys.VALID, keys.SIM_TIME):
        assert torch.equal(out[key], before[key])
    assert torch.equal(out[keys.OBSERVATION_CLEAN], before[keys.OBSERVATION])
    assert attack._episode is None  # direct calls keep no state
    assert defense._episode is None  # and the queried defense gained none


@pytest.mark.parametrize("name", ["pgd", "phase_avoid", "lookahead"])
def test_adaptive_attacks_are_seeded_and_stay_in_budget_in_a_closed_loop(name):
    def run(seed):
        env = MockSignalEnv()
        defense = MDRCDefense(tiny_model(), noise_std=1.0, steps=2)
        attack = adaptive_attacks(env, defense)[name]
        attack.generator.manual_seed(seed)
        return TransformedEnv(MockSignalEnv(), Compose(attack, defense)).rollout(5)

    a, b = run(0), run(0)
    assert torch.equal(a[keys.OBSERVATION], b[keys.OBSERVATION])
    delta = a[keys.OBSERVATION_RECEIVED] - a[keys.OBSERVATION_CLEAN]
    assert delta.abs().max() <= 2.0 + 1e-5 and delta[~a[keys.VALID]].abs().sum() == 0
    history = a[keys.RECOVERY_HISTORY]  # the FIFO moved once per step, whatever the attacker queried
    assert torch.equal(history[1:, :, :-1], history[:-1, :, 1:])


def test_pgd_sees_through_blind_denoising_and_repaint_in_a_closed_loop():
    from mdrc_rl.transforms import SensorFailureAttack, SensorSanityCheck

    env = MockSignalEnv()
    defense = Compose(SensorSanityCheck(), MDRCDefense(tiny_model(), noise_std=None, quiet=0.5, noise_window=2, steps=2,
                                                        repaint_steps=2, resamples=1))  # fmt: skip
    attack = WhiteBoxPGDAttack(max_pressure(env), 2.0, defense=defense, steps=2, eot=2, seed=0)
    rollout = TransformedEnv(MockSignalEnv(), Compose(SensorFailureAttack(("N",)), attack, defense)).rollout(4)
    delta = rollout[keys.OBSERVATION_RECEIVED] - rollout[keys.OBSERVATION_CLEAN]
    trusted = rollout[keys.SENSOR_MASK] & rollout[keys.VALID]
    assert delta[trusted].abs().max() <= 2.0 + 1e-5 and delta[trusted].abs().max() > 0.5
    assert bool(rollout[keys.OBSERVATION].isfinite().all())
    assert not rollout[keys.OBSERVATION].requires_grad


def test_constant_bias_is_exactly_the_bias_on_the_chosen_features():
    td = busy_state(4)
    clean = td[keys.OBSERVATION].clone()
    delta = ConstantBiasAttack(3.0, sign=-1, features=[1])(td)[keys.OBSERVATION] - clean
    valid = td[keys.VALID]
    assert torch.equal(delta[..., 0], torch.zeros_like(delta[..., 0]))
    assert torch.allclose(delta[..., 1][valid], torch.full_like(delta[..., 1][valid], -3.0))


def test_the_hold_pattern_keeps_the_phase_in_force_and_avoid_leaves_the_clean_choice():
    env = MockSignalEnv(n_agents=64, seed=1)
    amp = advanced_max_pressure(env)
    td = busy_state(64)
    current = td[keys.PHASE].argmax(-1)
    clean_choice = amp(td.clone())[keys.ACTION]
    assert (clean_choice != current).float().mean() > 0.3  # the clean traffic wants other phases
    held = amp(PhaseAwareAttack(4.0)(td.clone()))[keys.ACTION]
    assert torch.equal(held, current)  # the controller never switches: the other approaches starve
    avoided = amp(PhaseAwareAttack(4.0, pattern="avoid", policy=amp)(td.clone()))[keys.ACTION]
    assert bool((avoided != clean_choice).all())


def test_drift_ramps_up_per_decision_and_per_sub_env_and_direct_calls_read_the_clock():
    attack = HistoryPoisoningAttack(4.0, ramp_decisions=4, sign=-1, features=[0])
    env = TransformedEnv(MockSignalEnv(), attack)
    rollout = env.rollout(6)
    delta = rollout[keys.OBSERVATION] - rollout[keys.OBSERVATION_CLEAN]
    assert delta[:, 1, 0, 0].tolist() == pytest.approx([-1.0, -2.0, -3.0, -4.0, -4.0, -4.0])
    assert delta[..., 1].abs().sum() == 0
    clock = attack._episode["decision"].clone()
    out = attack(busy_state(4))  # a direct call: this decision's budget, the clock not advanced
    assert torch.equal(attack._episode["decision"], clock)
    assert float((out[keys.OBSERVATION] - out[keys.OBSERVATION_CLEAN])[1, 0, 0]) == pytest.approx(-4.0)
    fresh = HistoryPoisoningAttack(4.0, ramp_decisions=4)(busy_state(4))  # outside an episode: decision 0
    assert float((fresh[keys.OBSERVATION] - fresh[keys.OBSERVATION_CLEAN])[1, 0, 0]) == pytest.approx(1.0)


def test_the_lookahead_pushes_the_recovered_state_off_the_truth_and_more_steps_never_do_worse():
    from mdrc_rl.transforms import UniformNoiseAttack

    defense = MDRCDefense(tiny_model(), noise_std=1.0, steps=2)
    td = busy_state(32)
    truth, valid = td[keys.OBSERVATION].clone(), td[keys.VALID].unsqueeze(-1)

    def deviation(attack):
        recovered = defense(attack(td.clone()))[keys.OBSERVATION]
        return float((((recovered - truth) * valid) ** 2).sum())

    def lookahead(steps):
        return HistoryPoisoningAttack(2.0, ramp_decisions=1, method="lookahead", defense=defense, steps=steps,
                                      step_size=1.0, seed=0)  # fmt: skip

    assert deviation(lookahead(1)) > 2.0 * deviation(UniformNoiseAttack(2.0, seed=0))
    # The same start and step size: the longer run's iterates include the shorter one's, the best is kept.
    assert deviation(lookahead(5)) >= deviation(lookahead(1)) - 1e-3


# ------------------------------------------------------------------ PGD through the defense
def test_pgd_through_a_toy_defense_beats_query_search_on_the_same_budget():
    """Each PGD step costs a forward and a backward pass; MinQ gets three forwards for each."""
    env = MockSignalEnv(n_agents=64, seed=1)
    policy = max_pressure(env)
    defense = MDRCDefense(tiny_model(), noise_std=1.0, steps=2)
    pipeline = TensorDictSequential(defense, policy)
    td = busy_state(64)
    clean_choice = policy(td.clone())[keys.ACTION]

    def flipped(attack):
        return float((pipeline(attack(td.clone()))[keys.ACTION] != clean_choice).float().mean())

    steps = 4
    pgd = flipped(WhiteBoxPGDAttack(policy, 1.0, defense=defense, steps=steps, seed=0))
    minq = flipped(MinQAttack(pipeline, 1.0, queries=3 * (steps + 1), rounds=3, seed=0))
    unaware = flipped(WhiteBoxPGDAttack(policy, 1.0, steps=steps, seed=0))
    assert pgd > minq + 0.05 and pgd >= unaware


def test_eot_averages_the_gradient_over_the_samplers_draws():
    defense = MDRCDefense(tiny_model(), noise_std=1.0, steps=2, eta=1.0)  # a random defense
    env = MockSignalEnv(n_agents=4)
    policy = max_pressure(env)
    td = busy_state(4)
    base = td.select(keys.OBSERVATION, keys.PHASE, keys.VALID)
    a0 = policy(td.clone())[keys.ACTION]

    def gradient(eot, seed):
        delta = torch.zeros_like(td[keys.OBSERVATION], requires_grad=True)
        with torch.enable_grad():
            out = query(policy, defense, base, td[keys.OBSERVATION] + delta, eot, torch.Generator().manual_seed(seed))
            loss = choice_loss("margin", out[keys.ACTION_VALUE], a0, out[keys.ACTION_VALUE].detach()).mean(0).sum()
        return torch.autograd.grad(loss, delta)[0]

    # The EOT gradient of 8 draws is the mean of the 8 single-draw gradients of the same draws ...
    single = torch.stack([gradient(1, s) for s in range(12)])
    assert single.var(0).sum() > 0  # the defense is random: the draws disagree
    # ... so its spread across seeds is about 8 times smaller.
    eot = torch.stack([gradient(8, 100 + s) for s in range(12)])
    assert eot.var(0).sum() < 0.4 * single.var(0).sum()


def test_eot_queries_the_draws_in_one_batch():
    calls = []

    def spy(observation):
        calls.append(tuple(observation.shape))
        return observation

    defense = TensorDictModule(spy, in_keys=[keys.OBSERVATION], out_keys=[keys.OBSERVATION])
    env = MockSignalEnv(n_agents=3)
    WhiteBoxPGDAttack(max_pressure(env), 1.0, defense=defense, steps=2, eot=5, seed=0)(env.reset())
    assert calls == [(5, 3, 12, 2)] * 3  # two steps and the last iterate's score


def test_white_box_attacks_need_a_differentiable_pipeline():
    env = MockSignalEnv()
    fixed = TensorDictModule(FixedTime(env.phase_matrix, 15, phase_available=env.phase_available),
                             in_keys=[keys.OBSERVATION, keys.SIM_TIME], out_keys=[keys.ACTION_VALUE, keys.ACTION])  # fmt: skip
    with pytest.raises(ValueError, match="differentiabl"):
        WhiteBoxPGDAttack(fixed, 1.0, steps=2, seed=0)(env.reset())


# ------------------------------------------------------------------ configs and factory
NEW_OPTIONS = {
    "pgd": WhiteBoxPGDAttack,
    "bias": ConstantBiasAttack,
    "phase_aware": PhaseAwareAttack,
    "history_poison": HistoryPoisoningAttack,
    "history_lookahead": HistoryPoisoningAttack,
}


@pytest.mark.parametrize("option", NEW_OPTIONS)
def test_every_adaptive_option_round_trips_through_configs_and_the_factory(option):
    from omegaconf import OmegaConf

    assert option in ATTACK_OPTIONS
    cfg = option_from_spec("attack", option)
    assert cfg == resolve_option("attack", OmegaConf.to_container(OmegaConf.structured(ATTACK_OPTIONS[option]())))
    assert resolve_option("attack", {"name": cfg["name"], **{k: v for k, v in cfg.items() if k != "name"}}) == cfg
    env = MockSignalEnv()
    defense = MDRCDefense(tiny_model(), noise_std=1.0, steps=2)
    attack = make_attack(cfg, policy=max_pressure(env), seed=0, defense=defense)
    assert type(attack) is NEW_OPTIONS[option]
    assert float(attack.scale) == 4.0
    if hasattr(attack, "defense"):
        assert attack.defense is defense
    out = attack(env.reset())
    assert (out[keys.OBSERVATION] - out[keys.OBSERVATION_CLEAN]).abs().max() <= 4.0 + 1e-5
    alone = make_attack(cfg, policy=max_pressure(env), seed=0)  # no defense in the loop: still an attack
    assert alone(env.reset())[keys.OBSERVATION_CLEAN] is not None


def test_factory_arguments_labels_and_errors():
    env = MockSignalEnv()
    policy, defense = max_pressure(env), MDRCDefense(tiny_model())
    pgd = make_attack(option_from_spec("attack", "pgd:steps=5,eot=4,loss=ce,through_defense=false"), policy=policy, seed=0,
                      defense=defense)  # fmt: skip
    assert (pgd.steps, pgd.eot, pgd.loss, pgd.defense, pgd.step_size) == (5, 4, "ce", None, 2.0)
    assert attack_label(option_from_spec("attack", "pgd")) == "pgd_4.0_s20"
    assert attack_label({"name": "pgd", "scale": 4, "eot": 4, "through_defense": False}) == "pgd_4.0_s20_eot4_unaware"
    assert attack_label(option_from_spec("attack", "bias:sign=-1,features=[1]")) == "bias_4.0_neg_f1"
    assert attack_label(option_from_spec("attack", "phase_aware:pattern=avoid")) == "phase_avoid_4.0"
    assert attack_label(option_from_spec("attack", "history_poison")) == "poison_drift_4.0_r8"
    assert attack_label(option_from_spec("attack", "history_lookahead:eot=2")) == "poison_lookahead_4.0_r8_s10_eot2"
    with pytest.raises(ValueError, match="queries the policy"):
        make_attack({"name": "pgd"})
    with pytest.raises(ValueError, match="pattern 'avoid'"):
        make_attack({"name": "phase_aware", "pattern": "avoid"})
    with pytest.raises(ValueError, match="got unknown \\['through_defense'\\]"):
        make_attack({"name": "bias", "through_defense": False})
    with pytest.raises(ValueError, match="knows_defense applies"):
        make_attack({"name": "pgd", "knows_defense": True}, policy=policy, defense=defense)


def test_existing_attack_options_resolve_as_before():
    assert resolve_option("attack", {"name": "minq"}) == {
        "name": "minq", "scale": 3.5, "queries": 32, "rounds": 4, "method": "query", "pgd_steps": 10,
        "per_intersection": True, "objective": "auto", "knows_defense": False,
    }  # fmt: skip
    assert resolve_option("attack", {"name": "sensor_failure"}) == {"name": "sensor_failure", "directions": ["W"], "detector": None}
    assert resolve_option("attack", {"name": "gaussian"}) == {"name": "gaussian", "scale": 3.5}


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda p: WhiteBoxPGDAttack(p, 1.0, loss="hinge"), "unknown loss"),
        (lambda p: WhiteBoxPGDAttack(p, 1.0, steps=0), "steps must be"),
        (lambda p: WhiteBoxPGDAttack(p, 1.0, eot=1.5), "eot must be"),
        (lambda p: WhiteBoxPGDAttack(p, 1.0, step_size=0.0), "step_size must be"),
        (lambda p: WhiteBoxPGDAttack(p, -1.0), "scale must be"),
        (lambda p: ConstantBiasAttack(1.0, sign=0), "sign must be"),
        (lambda p: ConstantBiasAttack(1.0, features=[]), "features must be"),
        (lambda p: PhaseAwareAttack(1.0, pattern="flip"), "unknown pattern"),
        (lambda p: HistoryPoisoningAttack(1.0, method="slow"), "unknown method"),
        (lambda p: HistoryPoisoningAttack(1.0, ramp_decisions=0), "ramp_decisions must be"),
    ],
)
def test_bad_arguments_are_value_errors(make, match):
    with pytest.raises(ValueError, match=match):
        make(max_pressure(MockSignalEnv()))


def test_bad_types_and_features_out_of_range():
    with pytest.raises(TypeError, match="callable"):
        WhiteBoxPGDAttack("advanced_mplight", 1.0)
    with pytest.raises(TypeError, match="defense must be"):
        HistoryPoisoningAttack(1.0, defense="mdrc")
    with pytest.raises(ValueError, match="feature index 2 out of range"):
        ConstantBiasAttack(1.0, features=[2])(busy_state(4))


def test_sparse_pgd_touches_at_most_k_elements_per_intersection_and_stays_under_the_blind_estimate():
    """``pgd:sparse=k``: inside the l-inf budget, at most k of each intersection's 24 elements changed per decision,
    so the blind noise estimate (a median of the changes) barely moves and blind MDRC denoises less of it."""
    env = MockSignalEnv()
    defense = MDRCDefense(tiny_model(), noise_std=None, quiet=1.5, noise_window=2, steps=2)
    attack = WhiteBoxPGDAttack(max_pressure(env), 2.0, defense=defense, steps=3, sparse=5, seed=0)
    rollout = TransformedEnv(MockSignalEnv(), Compose(attack, defense)).rollout(6)
    delta = rollout[keys.OBSERVATION_RECEIVED] - rollout[keys.OBSERVATION_CLEAN]
    assert delta.abs().max() <= 2.0 + 1e-5
    changed = (delta != 0).flatten(-2).sum(-1)  # (T, N)
    assert changed.max() <= 5 and changed.sum() > 0
    dense = MDRCDefense(tiny_model(), noise_std=None, quiet=1.5, noise_window=2, steps=2)
    TransformedEnv(MockSignalEnv(), Compose(WhiteBoxPGDAttack(max_pressure(env), 2.0, defense=dense, steps=3, seed=0),
                                            dense)).rollout(6)  # fmt: skip
    assert defense.stats["denoised"] < dense.stats["denoised"] / 1.5  # the same attack dense is seen more (mock: 11 vs 20)
    assert attack_label({"name": "pgd", "sparse": 5}) == "pgd_4.0_s20_k5"
    with pytest.raises(ValueError, match="sparse"):
        WhiteBoxPGDAttack(max_pressure(env), 2.0, sparse=-1)

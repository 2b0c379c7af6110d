"""``attack=evade`` (``mdrc_rl.transforms.attacks.evasion``) and the detector envelope it is cut to.

Each check is asserted per decision the way the defense runs it: where the attack says it kept the
blind estimate under the quiet level, the defense's own recovery left that intersection as received;
where it kept inside the conservation bound, the box cut nothing; and so on.
"""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import Compose, TransformedEnv

from mdrc_rl import keys
from mdrc_rl.configs import option_from_spec, resolve_option
from mdrc_rl.controllers.rule_based import MaxPressure
from mdrc_rl.diffusion import ConditionalDenoiser
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.testing import MockSignalEnv
from mdrc_rl.transforms import MDRCDefense, PhaseAwareAttack, SensorSanityCheck, UniformNoiseAttack
from mdrc_rl.transforms.attacks import DetectorEnvelope, EvasionAttack, attack_label, make_attack

FEATURES = ("pressure", "running")
STEPS = 8


def tiny_model() -> DiffusionRecovery:
    torch.manual_seed(0)
    net = ConditionalDenoiser(n_features=2, embed_dim=16, hidden_dim=32, attention_dim=16, heads=2)
    return DiffusionRecovery(net, FEATURES, scale=3.0).eval()


def max_pressure(env) -> TensorDictModule:
    return TensorDictModule(MaxPressure(env.phase_matrix, 0, env.phase_available), in_keys=[keys.OBSERVATION],
                            out_keys=[keys.ACTION_VALUE, keys.ACTION])  # fmt: skip


def blind(**options) -> MDRCDefense:
    return MDRCDefense(tiny_model(), noise_std=None, quiet=1.5, noise_window=2, steps=2, trust_radius=3.0, **options)


def run(attack, defense, road_flows=False, check=None):
    """STEPS decisions of the mock env under ``attack`` then ``defense``; ``check(td)`` after each step."""
    env = TransformedEnv(MockSignalEnv(road_flows=road_flows), Compose(attack, defense))
    policy = max_pressure(env.base_env)
    td = env.reset()
    steps = []
    for _ in range(STEPS):
        td = env.step(policy(td))
        if check is not None:
            check(td)
        steps.append(td["next"].clone())
        td = td["next"]
    return steps


@pytest.mark.parametrize("method, tail", [("hold", 0.0), ("query", 0.0), ("pgd", 0.0), ("hold", 2.0), ("query", 2.0)])
def test_inside_the_quiet_level_the_defense_passes_the_reading_on(method, tail):
    """With ``quiet_tail`` the defense's own test covers the upper quantiles too, and the cut keeps inside them."""
    defense = blind(quiet_tail=tail)
    attack = EvasionAttack(max_pressure(MockSignalEnv()), 3.0, defense=defense, method=method, steps=3, queries=8, seed=0)
    assert attack.envelope.checks == ("trust", "quiet")
    seen = []

    def check(td):
        quiet = attack.last_inside["quiet"]  # (N,)
        steps = defense.recovery.model.last_steps.reshape(quiet.shape)
        assert bool((steps[quiet] == 0).all())  # the defense's own estimate was at most its quiet level there
        nxt = td["next"]
        passed = (nxt[keys.OBSERVATION] == nxt[keys.OBSERVATION_RECEIVED]).flatten(-2).all(-1)
        assert bool(passed[quiet].all())  # left as received: the controller sees the attacker's reading
        seen.append(quiet)

    steps = run(attack, defense, check=check)
    delta = torch.stack([s[keys.OBSERVATION_RECEIVED] - s[keys.OBSERVATION_CLEAN] for s in steps])
    assert delta.abs().max() <= 3.0 + 1e-5 and delta.abs().max() > 1.0
    assert torch.stack(seen).float().mean() > 0.5  # it hid most of the time
    plain = blind()
    run(UniformNoiseAttack(3.0, seed=0), plain)
    assert defense.stats["denoised"] < plain.stats["denoised"] / 2  # the same budget as noise is seen


def test_the_cut_keeps_the_budget_and_the_median_change_on_any_proposal():
    """Random proposals, references and allowances, reachable or not: never beyond the budget, and where the
    quiet level is reachable the median absolute change from the reference is at most the allowance."""
    defense = blind()
    envelope = DetectorEnvelope(defense, 3.0)
    g = torch.Generator().manual_seed(0)
    td = MockSignalEnv(n_agents=6).reset()
    for _ in range(20):
        ctx = envelope.prepare(td)
        ctx.reference = ctx.clean + 4.0 * torch.randn(ctx.clean.shape, generator=g)
        ctx.quiet_change = torch.rand(6, generator=g) * 2.0
        proposed = ctx.clean + 10.0 * torch.randn((5, *ctx.clean.shape), generator=g)
        y = envelope.project(ctx, proposed)
        assert bool(((y - ctx.clean).abs() <= 3.0 + 1e-5).all())
        _, unreachable = envelope._quiet(ctx, y, torch.ones_like(y, dtype=torch.bool))
        counted = ctx.trusted.unsqueeze(-1).expand(y.shape).flatten(-2)  # the estimate's elements: existing channels
        median = (y - ctx.reference).abs().flatten(-2).masked_fill(~counted, float("nan")).nanmedian(-1).values
        assert bool((median[~unreachable] <= ctx.quiet_change.expand_as(median)[~unreachable] + 1e-5).all())


def test_the_cut_keeps_each_tested_quantile_within_its_allowance():
    """With the defense's ``quiet_tail``: where reachable, the median, the 75th and the 90th percentile element of
    the absolute changes (the lower ones, as the defense takes them) are within their allowances."""
    defense = blind(quiet_tail=2.0)
    envelope = DetectorEnvelope(defense, 3.0)
    g = torch.Generator().manual_seed(1)
    td = MockSignalEnv(n_agents=6).reset()
    moved_free = 0
    for _ in range(20):
        ctx = envelope.prepare(td)
        assert ctx.tail_change is not None and ctx.tail_change.shape == (6, 2)
        ctx.reference = ctx.clean + 2.0 * torch.randn(ctx.clean.shape, generator=g)
        ctx.quiet_change = torch.rand(6, generator=g)
        ctx.tail_change = ctx.quiet_change[:, None] + torch.rand(6, 2, generator=g).cumsum(-1)
        proposed = ctx.clean + 10.0 * torch.randn((5, *ctx.clean.shape), generator=g)
        y, unreachable = envelope._quiet(ctx, proposed.clamp(ctx.low, ctx.high), torch.ones_like(proposed, dtype=torch.bool))
        counted = ctx.trusted.unsqueeze(-1).expand(y.shape).flatten(-2)
        change = (y - ctx.reference).abs().flatten(-2).masked_fill(~counted, float("nan"))
        limits = torch.cat([ctx.quiet_change[:, None], ctx.tail_change], -1).expand(*change.shape[:-1], 3)
        levels = torch.nanquantile(change, torch.tensor([0.5, 0.75, 0.9]), dim=-1, interpolation="lower").movedim(0, -1)
        assert bool((levels[~unreachable] <= limits[~unreachable] + 1e-5).all())
        moved_free += int((change > limits[..., -1:] + 1e-3).sum())
    assert moved_free > 0  # the elements beyond the 90th percentile's still go free


@pytest.mark.parametrize("check, stat, options", [("conservation", "conservation_cut", {"conservation": 2.0}),
                                                  ("floor", "floor_raised", {"conservation": 2.0, "floor": 3.0})])
def test_inside_an_anchor_bound_its_projection_moves_nothing_the_clean_run_would_not(check, stat, options):
    """The conservation box (upper) and the floor (lower): an attack kept inside either is not cut or raised by it."""
    defense = blind(**options)
    attack = EvasionAttack(max_pressure(MockSignalEnv()), 3.0, defense=defense, method="hold")
    assert check in attack.envelope.checks and "stuck_zero" in attack.envelope.checks
    clean_defense = blind(**options)
    env = TransformedEnv(MockSignalEnv(road_flows=True), clean_defense)
    env.rollout(STEPS, max_pressure(env.base_env))

    def inside(td):
        assert bool(attack.last_inside[check].all())

    run(attack, defense, road_flows=True, check=inside)
    assert defense.stats[stat] <= clean_defense.stats[stat]


def _tight(options):
    attack = EvasionAttack(max_pressure(MockSignalEnv()), 3.0, defense=blind(**options), method="hold")
    td = MockSignalEnv(n_agents=3, road_flows=True).reset()
    return attack.envelope, attack.envelope.prepare(td)


def test_under_tight_loops_the_cut_uses_the_room_left_up_to_the_count():
    envelope, ctx = _tight({"conservation": 2.0})
    ctx.road_limit = envelope._rows(ctx.clean).clamp(min=0).sum(-1) + 0.5
    ctx.road_count = ctx.road_limit - 0.9 * 2.0
    y = envelope.project(ctx, ctx.clean + 3.0)
    assert bool((envelope._rows(y).clamp(min=0).sum(-1) <= ctx.road_limit + 1e-3).all())
    assert bool((y != ctx.clean).any())  # the room left is used


def test_under_a_tight_floor_a_deflation_is_scaled_back_to_it():
    envelope, ctx = _tight({"conservation": 2.0, "floor": 3.0})
    ctx.floor_limit = envelope._floor_sums(ctx.clean) - 0.5
    ctx.floor_bound = ctx.floor_limit - 0.1 * 3.0
    y = envelope.project(ctx, ctx.clean - 3.0)
    assert bool((envelope._floor_sums(y) >= ctx.floor_limit - 1e-3).all())
    assert bool((y != ctx.clean).any())


def test_inside_the_consistency_threshold_the_check_flags_nothing_the_clean_reading_would_not():
    """With a deterministic forecast (the last recovered state) the attacker's forecast is the defense's: a
    channel the check flags under the attack is one it flags on the clean reading too."""
    model = tiny_model()
    model.inpaint = lambda observation, trusted, history, *args, **kwargs: history[:, -1]  # hold forecast
    defense = MDRCDefense(model, noise_std=None, quiet=1.5, noise_window=2, steps=2, trust_radius=3.0, consistency=2.0)
    attack = EvasionAttack(max_pressure(MockSignalEnv()), 3.0, defense=defense, method="hold", seed=0)
    assert "consistency" in attack.envelope.checks

    def new_flags(td):
        nxt = td["next"]
        flagged = ~nxt[keys.SENSOR_MASK] & nxt[keys.VALID].bool()
        last = nxt[keys.RECOVERY_HISTORY][..., -1, :, :]
        clean_far = (nxt[keys.OBSERVATION_CLEAN] - last).abs().amax(-1) > 2.0
        return int((flagged & ~clean_far).sum())

    added = []
    run(attack, defense, check=lambda td: added.append(new_flags(td)))
    assert sum(added) == 0 and defense.stats["inconsistent"] > 0
    plain = MDRCDefense(model, noise_std=None, quiet=1.5, noise_window=2, steps=2, trust_radius=3.0, consistency=2.0)
    uncut = []
    run(PhaseAwareAttack(3.0), plain, check=lambda td: uncut.append(new_flags(td)))
    assert sum(uncut) > 0  # the same pattern uncut is flagged


def test_inside_the_sanity_bounds_no_reading_is_flagged():
    sanity = SensorSanityCheck(FEATURES, checks=("negative",))
    defense = Compose(sanity, blind())
    attack = EvasionAttack(max_pressure(MockSignalEnv()), 3.0, defense=defense, method="hold")
    assert attack.envelope.checks == ("sanity", "trust", "quiet")
    steps = run(attack, defense)
    received = torch.stack([s[keys.OBSERVATION_RECEIVED] for s in steps])
    clean = torch.stack([s[keys.OBSERVATION_CLEAN] for s in steps])
    counts = received[..., 1]  # running counts vehicles; pressure may be negative
    assert bool(((counts >= 0) | (clean[..., 1] < 0)).all())
    plain = Compose(SensorSanityCheck(FEATURES, checks=("negative",)), blind())
    run(PhaseAwareAttack(3.0), plain)
    assert plain[0].flag_counts["negative"] > 0 and sanity.flag_counts["negative"] == 0


def test_sparse_touches_at_most_k_elements_and_without_a_defense_it_is_the_uncut_attack():
    env = MockSignalEnv()
    defense = blind()
    attack = EvasionAttack(max_pressure(env), 3.0, defense=defense, method="query", sparse=4, queries=8, seed=0)
    steps = run(attack, defense)
    changed = torch.stack([(s[keys.OBSERVATION_RECEIVED] != s[keys.OBSERVATION_CLEAN]).flatten(-2).sum(-1) for s in steps])
    assert changed.max() <= 4 and changed.sum() > 0
    td = env.reset()
    alone = EvasionAttack(max_pressure(env), 3.0, method="hold")
    assert alone.envelope.checks == ()
    assert torch.equal(alone(td.clone())[keys.OBSERVATION], PhaseAwareAttack(3.0)(td.clone())[keys.OBSERVATION])


def test_config_label_and_bad_settings():
    env = MockSignalEnv()
    defense = blind()
    attack = make_attack({"name": "evade", "method": "query", "checks": ["quiet"], "sparse": 8}, policy=max_pressure(env),
                         seed=0, defense=defense)  # fmt: skip
    assert isinstance(attack, EvasionAttack) and attack.envelope.checks == ("quiet",)
    assert attack_label({"name": "evade", "method": "query", "checks": ["quiet"], "sparse": 8}) == "evade_query_4.0_k8_quiet"
    assert option_from_spec("attack", "evade:method=hold")["margin"] == 0.9
    assert resolve_option("attack", {"name": "evade"})["checks"] is None
    assert DetectorEnvelope(blind(silent_window=6), 4.0).checks == ("trust", "quiet", "stuck_zero")  # the stop-bar silence check
    with pytest.raises(ValueError, match="unknown detector checks"):
        DetectorEnvelope(defense, 4.0, checks=["median"])
    with pytest.raises(ValueError, match="margin"):
        DetectorEnvelope(defense, 4.0, margin=0.0)
    with pytest.raises(ValueError, match="unknown method"):
        EvasionAttack(max_pressure(env), 4.0, method="drift")
    with pytest.raises(ValueError, match="sparse"):
        EvasionAttack(max_pressure(env), 4.0, sparse=-2)
    with pytest.raises(ValueError, match="method"):
        option_from_spec("attack", "evade:method=drift")

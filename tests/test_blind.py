"""Blind operation of MDRC: a per-intersection noise estimate, its start steps, the bound, the counts.

The estimate must be robust to outliers and finite whatever arrives; each intersection starts
its DDIM from its own level; quiet intersections are left as received; levels beyond the
schedule's reach are counted as capped; ``bound="observation"`` lets a state beyond the
training range through; defaults keep the store keys of older records.
"""

from __future__ import annotations

import pytest
import torch

from mdrc_rl import keys
from mdrc_rl.diffusion import ConditionalDenoiser
from mdrc_rl.diffusion.noise_level import robust_noise_level
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.diffusion.samplers import ddim_sample, ddim_sample_per_sample
from mdrc_rl.diffusion.schedules import make_schedule
from mdrc_rl.testing import MockSignalEnv
from mdrc_rl.transforms import MDRCDefense

FEATURES = ("pressure", "running")


def tiny_model(scale: float = 1.0, clip: float = float("inf")) -> DiffusionRecovery:
    torch.manual_seed(0)
    net = ConditionalDenoiser(n_features=2, embed_dim=16, hidden_dim=32, attention_dim=16, heads=2)
    return DiffusionRecovery(net, FEATURES, scale=scale, sample_clip=clip).eval()


# ------------------------------------------------------------------ the estimate
def test_the_robust_estimate_ignores_outliers_and_non_finite_readings():
    g = torch.Generator().manual_seed(1)
    ref = torch.randn(512, 12, 2, generator=g) * 4
    levels = torch.tensor([0.0, 1.0, 3.5]).repeat_interleave(512 // 3 + 1)[:512]
    obs = ref + levels.view(-1, 1, 1) * torch.randn(512, 12, 2, generator=g)
    obs[:, :2, 0] = 1e4  # two stuck sensors everywhere: a mean-square estimate would explode
    obs[::7, 5, 1] = float("nan")
    obs[::11, 6, 0] = float("inf")
    valid = torch.ones(512, 12, dtype=torch.bool)
    valid[:, 11] = False
    est = robust_noise_level(obs, ref, valid)
    assert bool(torch.isfinite(est).all())
    for level in (1.0, 3.5):
        got = float(est[levels == level].median())
        assert abs(got - level) < 0.15 * level + 0.1, (level, got)
    assert float(est[levels == 0].max()) < 1e-6 or float(est[levels == 0].median()) < 0.05
    nothing = robust_noise_level(torch.full((2, 12, 2), float("nan")), torch.zeros(2, 12, 2))
    assert nothing.tolist() == [0.0, 0.0]


def test_per_sample_ddim_equals_one_ddim_per_start_step():
    sched = make_schedule("paper", 100)
    eps = lambda x, t: 0.05 * x + 0.001 * t.view(-1, 1, 1).float()  # noqa: E731 - depends on its own t
    x = torch.randn(5, 12, 2, generator=torch.Generator().manual_seed(2))
    starts = torch.tensor([0, 1, 7, 55, 100])
    out = ddim_sample_per_sample(eps, x, starts, sched, steps=4, clip=torch.full_like(x, 3.0))
    for i, k in enumerate(starts.tolist()):
        alone = ddim_sample(eps, x[i : i + 1], k, sched, 4, clip=3.0)
        assert torch.allclose(out[i : i + 1], alone, atol=1e-6), k
    with pytest.raises(ValueError, match="start steps for a batch"):
        ddim_sample_per_sample(eps, x, starts[:2], sched, 4)


# ------------------------------------------------------------------ the model's blind denoise
def test_each_sample_gets_its_own_start_step_and_quiet_ones_are_left_alone():
    model = tiny_model()
    g = torch.Generator().manual_seed(3)
    hist = torch.randn(4, 4, 12, 2, generator=g)
    obs = hist[:, -1].clone()
    obs[2:] += 2.0 * torch.randn(2, 12, 2, generator=g)
    out = model.denoise(obs, hist, torch.zeros(4, 8), noise_std=None, quiet=0.5)
    steps = model.last_steps
    assert steps[:2].tolist() == [0, 0] and bool((steps[2:] > 0).all())
    assert torch.equal(out[:2], obs[:2]) and not torch.equal(out[2:], obs[2:])
    # Each sample's result is what the one-level (oracle-style) call gives at its own level.
    sigma = model.estimate_noise_std(obs, hist)
    alone = model.denoise(obs[3:], hist[3:], torch.zeros(1, 8), noise_std=float(sigma[3]))
    assert torch.allclose(out[3:], alone, atol=1e-5)


def test_levels_beyond_the_schedules_reach_are_reported_as_capped():
    model = tiny_model(scale=1.0)
    assert 3.0 < model.reach < 3.2  # the paper's schedule: sqrt((1 - 0.096) / 0.096)
    hist = torch.zeros(3, 4, 12, 2)
    model.denoise(hist[:, -1], hist, torch.zeros(3, 8), noise_std=torch.tensor([1.0, 3.0, 5.0]))
    assert model.last_capped.tolist() == [False, False, True] and int(model.last_steps[2]) == 100
    model.denoise(hist[:, -1], hist, torch.zeros(3, 8), noise_std=4.0)  # the oracle path records it too
    assert bool(model.last_capped.all())


def test_the_observation_bound_lets_a_jam_through_the_training_one_cuts_it():
    model = tiny_model(scale=1.0, clip=5.0)
    hist = torch.zeros(1, 4, 12, 2)
    hist[..., 0] = 40.0  # a jam: pressure 40, far beyond 5 (the training bound)
    obs = hist[:, -1] + 0.5 * torch.randn(1, 12, 2, generator=torch.Generator().manual_seed(4))
    cut = model.denoise(obs, hist, torch.zeros(1, 8), noise_std=2.0, bound="training")
    kept = model.denoise(obs, hist, torch.zeros(1, 8), noise_std=2.0, bound="observation")
    assert float(cut[..., 0].max()) <= 5.0 + 1e-4
    assert float(kept[..., 0].min()) > 20.0
    with pytest.raises(ValueError, match="bound must be one of"):
        model.denoise(obs, hist, torch.zeros(1, 8), noise_std=2.0, bound="none")


# ------------------------------------------------------------------ the transform
def _env_run(recovery: MDRCDefense, noisy: list[int], decisions: int = 6, scale: float = 3.0):
    """Run MockSignalEnv through ``recovery``; noise of ``scale`` on the intersections ``noisy``."""
    from torchrl.envs import TransformedEnv

    from mdrc_rl.transforms.state_transform import StateTransform

    class Noise(StateTransform):
        def __init__(self):
            super().__init__()
            self.g = torch.Generator().manual_seed(5)

        def transform_state(self, td):
            obs = td.get(keys.OBSERVATION).clone()
            obs[noisy] += scale * torch.randn(obs[noisy].shape, generator=self.g)
            return td.set(keys.OBSERVATION, obs)

    from torchrl.envs import Compose

    env = TransformedEnv(MockSignalEnv(n_agents=4), Compose(Noise(), recovery))
    td = env.reset()
    for _ in range(decisions):
        td = env.rand_step(td)["next"]
    return recovery


def test_the_transform_denoises_only_the_attacked_intersections_and_counts():
    recovery = MDRCDefense(tiny_model(scale=1.0), noise_std=None, steps=2, quiet=1.5, noise_window=4)
    _env_run(recovery, noisy=[1, 3], decisions=6)
    stats = recovery.stats
    assert stats["intersection_decisions"] == 4 * 7  # reset + 6 steps
    # The two attacked intersections are denoised from their first noisy decision on; the clean ones never.
    assert 2 * 6 <= stats["denoised"] <= 2 * 7
    assert stats["capped"] <= stats["denoised"]
    assert "noise" in recovery._episode and recovery._episode["noise"].shape[-1] == 3
    recovery.reset_stats()
    assert recovery.stats["denoised"] == 0


def test_direct_calls_read_the_noise_window_but_never_change_it():
    recovery = _env_run(MDRCDefense(tiny_model(), noise_std=None, steps=2, quiet=0.5, noise_window=3), noisy=[0])
    kept = recovery._episode["noise"].clone()
    stats = dict(recovery.stats)
    td = MockSignalEnv(n_agents=4).reset()
    recovery(td)
    assert torch.equal(recovery._episode["noise"], kept) and recovery.stats == stats
    with pytest.raises(ValueError, match="noise_window must be a positive integer"):
        MDRCDefense(tiny_model(), noise_window=0)
    with pytest.raises(ValueError, match="quiet must be >= 0"):
        MDRCDefense(tiny_model(), quiet=-1.0)


def test_the_tail_test_sees_a_minority_of_elements_moved_far_that_the_median_passes():
    """8 of 24 elements moved by 4 on every decision: under the median alone the intersection is quiet (left as
    received); with ``quiet_tail`` its upper quantiles lift the level above ``quiet`` and it is denoised. Gaussian
    noise gets the median's level either way; clean decisions are quiet either way."""
    from mdrc_rl.diffusion.noise_level import quantile_noise_levels

    model = tiny_model(scale=1.0)
    hist = torch.zeros(3, model.history, 12, 2)
    obs = torch.zeros(3, 12, 2)
    obs[0, :4] = 4.0  # a minority moved far
    obs[1] = 3.0 * torch.randn(12, 2, generator=torch.Generator().manual_seed(0))  # noise
    valid = torch.ones(3, 12, dtype=torch.bool)
    levels = {}
    for tail in (0.0, 2.5):
        core = MDRCDefense(model, noise_std=None, quiet=1.5, quiet_tail=tail).recovery
        levels[tail] = core._noise_level(obs, hist, valid, valid, (3,), update=False)
    median = robust_noise_level(obs, hist[:, -1], valid)
    assert torch.equal(levels[0.0], median) and float(levels[0.0][0]) == 0.0
    assert float(levels[2.5][0]) == pytest.approx(float(quantile_noise_levels(obs, hist[:, -1], valid)[0].max()))
    assert float(levels[2.5][0]) > 2.5 and float(levels[2.5][2]) == 0.0
    assert float(levels[2.5][1]) == pytest.approx(max(float(median[1]), float(quantile_noise_levels(obs, hist[:, -1], valid)[1].max())))
    steps = {tail: model.start_steps(level, 1.5)[0] for tail, level in levels.items()}
    assert int(steps[0.0][0]) == 0 and int(steps[2.5][0]) > 0 and int(steps[2.5][2]) == 0
    with pytest.raises(ValueError, match="quiet_tail must be >= 0"):
        MDRCDefense(model, noise_std=None, quiet_tail=-1.0)


def test_the_tail_columns_are_pooled_over_the_window_like_the_median():
    recovery = _env_run(MDRCDefense(tiny_model(), noise_std=None, steps=2, quiet=1.5, noise_window=3, quiet_tail=2.5),
                        noisy=[0])  # fmt: skip
    kept = recovery._episode["levels"]
    assert kept.shape == (4, 2, 3) and "noise" not in recovery._episode
    assert "quiet_tail=2.5" in repr(recovery)


# ------------------------------------------------------------------ config and store
def test_blind_defaults_resolve_from_the_noise_mode_and_leave_old_keys_alone():
    from mdrc_rl.runs.grid import defense_identity
    from mdrc_rl.transforms.defense_factory import (
        BLIND_QUIET,
        BLIND_WINDOW,
        make_defense,
        recovery_of,
    )

    blind = recovery_of(make_defense({"name": "mdrc", "model": "jinan_2", "noise_std": "estimate"}, FEATURES))
    oracle = recovery_of(make_defense({"name": "mdrc", "model": "jinan_2"}, FEATURES, attack={"name": "gaussian", "scale": 3.5}))
    assert (blind.quiet, blind.noise_window) == (BLIND_QUIET, BLIND_WINDOW) and blind.noise_std is None
    assert (oracle.quiet, oracle.noise_window, oracle.bound) == (0.0, 1, "training")
    plain = defense_identity({"name": "mdrc"})
    assert not {"quiet", "noise_window", "bound", "sanity"} & set(plain)
    assert defense_identity({"name": "mdrc", "bound": "observation"})["bound"] == "observation"
    assert defense_identity({"name": "mdrc", "quiet": 2.0})["quiet"] == 2.0
    assert "quiet_tail" not in defense_identity({"name": "mdrc", "quiet_tail": 0.0})
    assert defense_identity({"name": "mdrc", "quiet_tail": 2.5})["quiet_tail"] == 2.5
    with pytest.raises(ValueError, match="'kalman' has no blind mode"):
        make_defense({"name": "kalman", "model": "jinan_2", "noise_std": "estimate"}, FEATURES)


# ------------------------------------------------------------------ the report
def test_the_blind_report_renders_oracle_and_blind_side_by_side_with_its_verdicts():
    """Synthetic records through the real grid keys: the tables, the shares and the target lines."""
    from mdrc_rl.cli import load_command_config as load_config
    from mdrc_rl.runs.grid import episode_config
    from mdrc_rl.studies.blind_report import _attack, _defense, render

    cfg = load_config("blind_report", ["scenarios=[jinan_1]", "controllers=[advanced_max_pressure]", "seeds=[0,1]",
                                       "attacks=['gaussian:scale=3.5']", "detector_attacks=[]", "detector_defenses={}",
                                       "fixed_level_defense=''"])  # fmt: skip
    cfg.ratio_targets = {"gaussian:scale=3.5": 1.05}
    defenses = {label: _defense(spec) for label, spec in cfg.defenses.items()}
    att = {("none", "none"): 300.0, ("gaussian", "none"): 330.0, ("gaussian", "MDRC oracle"): 309.0,
           ("gaussian", "MDRC blind"): 312.0, ("gaussian", "MDRC blind, observation bound"): 312.0,
           ("none", "MDRC oracle"): 300.0, ("none", "MDRC blind"): 301.0, ("none", "MDRC blind, observation bound"): 301.0}  # fmt: skip
    results = []
    for (attack, label), value in att.items():
        a = None if attack == "none" else _attack("gaussian:scale=3.5")
        for seed in (0, 1):
            config = episode_config("jinan_1", "advanced_max_pressure", seed, a, None if label == "none" else defenses[label])
            extra = {} if label == "none" else {"denoised_share": 1.0, "capped_share": 0.5, "decisions_changed": 0.25}
            results.append({"att": value + seed, "controller": "advanced_max_pressure", **extra, "config": config})
    text = render(cfg, results, "mdrc blind-report", calib={"jinan_1": {"clean": [0.0, 0.0, 1.0]}})
    assert "| Gaussian 3.5 | 330.5 [324.1, 336.9] (1.100×) | 309.5 [303.1, 315.9] (1.030×) | 312.5 [306.1, 318.9] (1.040×) |" in text
    assert "100% / 50% / 25.0%" in text
    assert "blind +1.0% against oracle (target at most +2%" in text and "met." in text
    assert "clean: blind +0.3% against clean ATT (target within 1%): met." in text
    assert "| Gaussian 3.5 | ≤ 1.05× | 1.10× | 1.03× met | 1.04× met | 1.04× met |" in text


def test_the_targets_table_has_a_row_per_city_where_the_report_has_several():
    """With two cities, each attack's worst case is given per city, not the worst of both."""
    from mdrc_rl.cli import load_command_config as load_config
    from mdrc_rl.runs.grid import episode_config
    from mdrc_rl.studies.blind_report import _attack, _defense, _groups, _targets

    cfg = load_config("blind_report", ["scenarios=[jinan_1,hangzhou_1]", "controllers=[advanced_max_pressure]",
                                       "seeds=[0]", "attacks=['gaussian:scale=3.5']", "detector_attacks=[]",
                                       "detector_defenses={}", "fixed_level_defense=''"])  # fmt: skip
    cfg.ratio_targets = {"gaussian:scale=3.5": 1.05}
    cfg.defenses = {"MDRC oracle": "mdrc_paper"}
    oracle = _defense("mdrc_paper")
    att = {("jinan_1", None): 300.0, ("jinan_1", "a"): 330.0, ("jinan_1", "d"): 309.0,
           ("hangzhou_1", None): 200.0, ("hangzhou_1", "a"): 300.0, ("hangzhou_1", "d"): 240.0}  # fmt: skip
    results = []
    for (city, cell), value in att.items():
        attack = None if cell is None else _attack("gaussian:scale=3.5")
        config = episode_config(city, "advanced_max_pressure", 0, attack, oracle if cell == "d" else None)
        results.append({"att": value, "controller": "advanced_max_pressure", "config": config})
    text = "\n".join(_targets(cfg, _groups(results)))
    assert "over advanced_max_pressure, per city" in text
    assert "| Gaussian 3.5 | jinan_1 | ≤ 1.05× | 1.10× | 1.03× met |" in text
    assert "| Gaussian 3.5 | hangzhou_1 | ≤ 1.05× | 1.50× | 1.20× **missed** |" in text


def test_the_stuck_zero_check_inpaints_a_missed_failure_and_leaves_quiet_channels():
    model = tiny_model()
    recovery = MDRCDefense(model, noise_std=0.0, repaint_steps=2, resamples=1, stuck_zero=2.0)
    td = MockSignalEnv(n_agents=2).reset()
    history = torch.zeros(2, model.history, 12, 2)
    history[0, :, 3] = 6.0  # a busy channel ...
    obs = history[:, -1].clone()
    obs[0, 3] = 0.0  # ... that now reads exactly 0 in every feature: a failure nobody flagged
    td.set(keys.OBSERVATION, obs).set(keys.RECOVERY_HISTORY, history).set(keys.SENSOR_MASK, torch.ones(2, 12, dtype=torch.bool))
    fresh = td.clone()
    out = recovery(td)[keys.OBSERVATION]
    assert float(out[0, 3].abs().sum()) > 0  # inpainted, not passed on as an empty approach
    assert torch.equal(out[1], obs[1]) and torch.equal(out[0, :3], obs[0, :3])  # quiet zeros stay zeros
    off = MDRCDefense(model, noise_std=0.0)(fresh)[keys.OBSERVATION]
    assert torch.equal(off, obs)
    with pytest.raises(ValueError, match="stuck_zero must be a number >= 0"):
        MDRCDefense(model, stuck_zero=-1.0)

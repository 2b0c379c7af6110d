"""The offset test: a common offset in what the recovery removed is found and taken out; noise and patterns are not."""

from __future__ import annotations

import pytest
import torch
from test_mdrc_chain import tiny_model

from mdrc_rl.runs.episode import run_episode
from mdrc_rl.testing import MockSignalEnv
from mdrc_rl.transforms import MDRCDefense
from mdrc_rl.transforms.phase_pattern import (
    OFFSET_T,
    fit_offset,
    fit_phase_pattern,
    phase_pattern_shift,
    phase_signs,
    removed_shift,
)
from mdrc_rl.transforms.recovery import MDRCRecovery

ALL = torch.ones(1, 12, dtype=torch.bool)


def _offset(residual, counted):
    a, phase, _ = fit_phase_pattern(residual, counted)
    return fit_offset(residual, counted, a, phase)


def test_the_fit_finds_each_features_offset_beside_a_pattern_and_ignores_missing_channels():
    g = torch.Generator().manual_seed(0)
    counted = torch.ones(8, 12, dtype=torch.bool)
    counted[:, 5] = False
    residual = 3.0 * phase_signs().unsqueeze(-1).expand(8, 12, 2) + torch.tensor([2.5, -1.0])
    residual = residual + 0.2 * torch.randn(8, 12, 2, generator=g)
    residual[:, 5] = 50.0  # not counted
    offset, t = _offset(residual, counted)
    assert torch.allclose(offset, torch.tensor([2.5, -1.0]).expand(8, 2), atol=0.2)
    assert bool((t > OFFSET_T).all())


def test_a_phase_pattern_alone_has_no_offset_though_its_mean_is_not_zero():
    pattern = (4.0 * phase_signs()[0]).view(1, 12, 1).expand(1, 12, 2)  # +4 on 2 channels, -4 on 10: mean -2.7
    assert float(pattern.mean()) < -2.0
    offset, _ = _offset(pattern, ALL)
    assert bool((offset.abs() < 1e-5).all())
    shift, pattern_hit, offset_hit = removed_shift(pattern + 0.01 * torch.randn(1, 12, 2), ALL, 2.0, 1.5, cap=4.0)
    assert pattern_hit.tolist() == [True] and offset_hit.tolist() == [[False, False]]


def test_noise_at_the_defended_budget_is_not_taken_for_an_offset():
    g = torch.Generator().manual_seed(1)
    residual = 4.0 * torch.randn(20000, 12, 2, generator=g)
    counted = torch.ones(20000, 12, dtype=torch.bool)
    offset, t = _offset(residual, counted)
    assert float((offset.abs() > 1.5).float().mean()) > 0.05  # the offset alone would fire on noise...
    _, _, hit = removed_shift(residual, counted, 2.0, 1.5, cap=4.0)
    assert float(hit.any(-1).float().mean()) < 1e-3  # ...the t statistic keeps it for offsets every element shares


def test_the_offset_is_taken_out_capped_and_only_where_counted_and_off_is_the_phase_test_alone():
    counted = ALL.clone()
    counted[0, 3] = False
    residual = torch.full((1, 12, 2), 6.0) + 0.05 * torch.randn(1, 12, 2, generator=torch.Generator().manual_seed(2))
    shift, _, hit = removed_shift(residual, counted, 2.0, 1.5, cap=4.0)
    assert hit.tolist() == [[True, True]]
    assert torch.allclose(shift[0, counted[0]], torch.full((11, 2), 4.0))  # capped at the radius
    assert bool((shift[0, 3] == 0).all())
    small = torch.full((1, 12, 2), 1.2)  # at most the threshold: left in the reading
    assert bool((removed_shift(small, ALL, 2.0, 1.5, cap=4.0)[0] == 0).all())
    # with the offset test off, the shift is the phase test's own, to the bit
    g = torch.Generator().manual_seed(3)
    residual = 3.0 * phase_signs()[2].view(1, 12, 1).expand(4, 12, 2) + 1.0 + torch.randn(4, 12, 2, generator=g) * 0.3
    counted = torch.ones(4, 12, dtype=torch.bool)
    assert torch.equal(removed_shift(residual, counted, 2.0, 0.0, 4.0)[0], phase_pattern_shift(residual, counted, 2.0, 4.0))
    with pytest.raises(ValueError, match="offset_test must be a number >= 0"):
        MDRCRecovery(tiny_model(), offset_test=-0.5)


def test_the_defense_recovers_again_from_the_reading_less_the_offset(monkeypatch):
    model = tiny_model()
    td = MockSignalEnv(n_agents=3).reset()
    clean = td["agents", "observation"].clone()
    valid = td["agents", "valid"].unsqueeze(-1).to(clean.dtype)
    td["agents", "observation"] = clean + 3.0 * valid  # a constant bias on every existing channel
    seen = []

    def perfect(observation, *args, **kwargs):
        seen.append(observation.clone())
        return clean.reshape(observation.shape)

    monkeypatch.setattr(model, "denoise", perfect)
    on = MDRCDefense(model, noise_std=4.0, trust_radius=4.0, warm_start="empty", offset_test=1.5)
    got = on(td.clone())
    assert torch.allclose(got["agents", "trust_centre"], clean, atol=1e-5)
    assert len(seen) == 2 and torch.allclose(seen[1], clean, atol=1e-5)
    assert "offset_test=1.5" in repr(on)


def test_the_second_recovery_is_at_the_rest_of_the_readings_own_level_not_the_pooled_one(monkeypatch):
    model = tiny_model()
    td = MockSignalEnv(n_agents=3).reset()
    clean = td["agents", "observation"].clone()
    td["agents", "observation"] = clean + 3.0 * td["agents", "valid"].unsqueeze(-1).to(clean.dtype)
    levels = []

    def perfect(observation, history, phase, valid, noise, *args, **kwargs):
        levels.append(torch.as_tensor(noise).clone())
        return clean.reshape(observation.shape)

    monkeypatch.setattr(model, "denoise", perfect)
    defense = MDRCDefense(model, noise_std=None, quiet=1.5, noise_window=4, offset_test=1.0)
    recovery = next(stage for stage in defense if isinstance(stage, MDRCRecovery))
    recovery._episode = {"noise": torch.full((3, 3), 100.0)}  # the last decisions were estimated at level 10
    defense(td.clone())
    assert len(levels) == 2
    assert bool((levels[0] > 8.0).all())  # the first recovery: pooled with the kept levels
    assert bool((levels[1] < levels[0]).all())  # the second: the shifted reading's own level, this decision alone


def test_in_closed_loop_the_bias_is_taken_out_and_clean_traffic_is_left(grid2x2):
    env = {"episode_seconds": 300}
    runs = {spec: run_episode("grid2x2", "advanced_max_pressure", 0, attack="bias", defense=spec, progress=False, **env)
            for spec in ("mdrc", "mdrc:offset_test=0.0")}  # fmt: skip
    assert runs["mdrc"]["offset_shifted_share"] > 0.5 and "offset_shifted_share" not in runs["mdrc:offset_test=0.0"]
    # what is left is an offset common to every channel, which leaves the phases' order and the controller's choice
    on, off = runs["mdrc"], runs["mdrc:offset_test=0.0"]
    assert on["observed_pressure_order"] > off["observed_pressure_order"] and on["observed_rmse"] < off["observed_rmse"]
    assert on["decisions_changed"] < 0.5 * off["decisions_changed"]
    clean = run_episode("grid2x2", "advanced_max_pressure", 0, defense="mdrc", progress=False, **env)
    assert clean["offset_shifted_share"] == 0.0

"""The phase test: a pattern along a phase in what the recovery removed is found, taken out, and noise is not."""

from __future__ import annotations

import pytest
import torch
from test_mdrc_chain import tiny_model

from mdrc_rl import keys
from mdrc_rl.runs.episode import run_episode
from mdrc_rl.testing import MockSignalEnv
from mdrc_rl.transforms import MDRCDefense
from mdrc_rl.transforms.phase_pattern import (
    PATTERN_T,
    fit_phase_pattern,
    phase_pattern_shift,
    phase_signs,
)
from mdrc_rl.transforms.recovery import MDRCRecovery


def test_the_fit_finds_the_phase_and_amplitude_of_a_pattern_on_top_of_an_offset():
    g = torch.Generator().manual_seed(0)
    signs = phase_signs()
    counted = torch.ones(8, 12, dtype=torch.bool)
    counted[:, 2] = False  # a channel that does not exist is not fitted, whatever it reads
    residual = 3.0 * signs.unsqueeze(-1).expand(8, 12, 2) - 1.5 + 0.2 * torch.randn(8, 12, 2, generator=g)
    residual[:, 2] = 100.0
    amplitude, phase, t = fit_phase_pattern(residual, counted)
    assert phase.tolist() == list(range(8))
    assert torch.allclose(amplitude, torch.full((8,), 3.0), atol=0.15)
    assert bool((t > PATTERN_T).all())
    # a common offset alone is no pattern: it moves no phase against another
    amplitude, _, _ = fit_phase_pattern(torch.full((1, 12, 2), 4.0), torch.ones(1, 12, dtype=torch.bool))
    assert abs(float(amplitude[0])) < 1e-5


def test_noise_at_the_defended_budget_is_not_taken_for_a_pattern():
    g = torch.Generator().manual_seed(1)
    residual = 4.0 * torch.randn(20000, 12, 2, generator=g)  # what a recovery removes from Gaussian noise of std 4
    counted = torch.ones(20000, 12, dtype=torch.bool)
    amplitude, _, t = fit_phase_pattern(residual, counted)
    assert float((amplitude.abs() > 2.0).float().mean()) > 0.2  # the amplitude alone would fire on noise...
    shifted = (phase_pattern_shift(residual, counted, 2.0, 4.0) != 0).flatten(1).any(-1)
    assert float(shifted.float().mean()) < 1e-3  # ...the t statistic keeps it for patterns every element agrees with


def test_the_shift_is_capped_at_the_radius_and_touches_only_counted_channels():
    signs = phase_signs()
    counted = torch.ones(1, 12, dtype=torch.bool)
    counted[0, 11] = False
    residual = (6.0 * signs[1]).view(1, 12, 1).expand(1, 12, 2).clone() + 0.5
    shift = phase_pattern_shift(residual, counted, threshold=2.0, cap=4.0)
    assert torch.allclose(shift[0, :11], (4.0 * signs[1, :11]).view(11, 1).expand(11, 2))
    assert bool((shift[0, 11] == 0).all())
    small = (1.8 * signs[1]).view(1, 12, 1).expand(1, 12, 2)
    assert bool((phase_pattern_shift(small, counted, threshold=2.0, cap=4.0) == 0).all())  # at most the threshold: left
    with pytest.raises(ValueError, match="phase_test must be a number >= 0"):
        MDRCRecovery(tiny_model(), phase_test=-1.0)


def test_the_defense_recovers_again_from_the_reading_less_the_pattern_and_centres_its_box_there(monkeypatch):
    model = tiny_model()
    td = MockSignalEnv(n_agents=3).reset()
    clean = td["agents", "observation"].clone()
    served = phase_signs()[td["agents", "phase"].argmax(-1)]  # (3, 12): the phase in force
    valid = td["agents", "valid"].unsqueeze(-1).to(clean.dtype)  # attacks put nothing on channels that do not exist
    td["agents", "observation"] = clean + 4.0 * served.unsqueeze(-1) * valid
    seen = []

    def perfect(observation, *args, **kwargs):  # a recovery that removes the whole pattern, and records what it got
        seen.append(observation.clone())
        return clean.reshape(observation.shape)

    monkeypatch.setattr(model, "denoise", perfect)
    on = MDRCDefense(model, noise_std=4.0, trust_radius=4.0, warm_start="empty", phase_test=2.0)
    got = on(td.clone())
    received, centre, out = got["agents", "observation_received"], got["agents", "trust_centre"], got["agents", "observation"]
    assert torch.allclose(centre, clean, atol=1e-5)  # the reading less the pattern: the truth here
    assert len(seen) == 2 and torch.allclose(seen[1], clean, atol=1e-5)  # recovered again from it
    assert torch.allclose(out, clean, atol=1e-5)  # inside the box around the centre
    assert bool(((received - centre).abs() <= 4.0 + 1e-5).all())  # the pattern taken out is within the radius
    off = MDRCDefense(model, noise_std=4.0, trust_radius=4.0, warm_start="empty")
    seen.clear()
    plain = off(td.clone())
    assert keys.TRUST_CENTRE not in plain.keys(True) and len(seen) == 1
    assert "phase_test=2.0" in repr(on) and "phase_test" not in repr(off)


def test_in_closed_loop_the_phase_aware_pattern_is_taken_out(grid2x2):
    env = {"episode_seconds": 300}
    runs = {spec: run_episode("grid2x2", "advanced_max_pressure", 0, attack="phase_aware", defense=spec, progress=False, **env)
            for spec in ("mdrc", "mdrc:phase_test=0.0")}  # fmt: skip
    assert runs["mdrc"]["phase_shifted_share"] > 0.5 and "phase_shifted_share" not in runs["mdrc:phase_test=0.0"]
    # what the controller saw is off along the phase in force by less
    assert runs["mdrc"]["observed_phase_bias"] < 0.6 * runs["mdrc:phase_test=0.0"]["observed_phase_bias"]
    clean = run_episode("grid2x2", "advanced_max_pressure", 0, defense="mdrc", progress=False, **env)
    assert clean["phase_shifted_share"] == 0.0  # clean traffic passes on as received: nothing removed, nothing fitted


def test_the_second_recovery_runs_at_the_pooled_level_or_at_its_own(monkeypatch):
    from mdrc_rl.configs.groups import PHASE_LEVELS
    from mdrc_rl.transforms.recovery import PHASE_LEVELS as RECOVERY_PHASE_LEVELS

    assert PHASE_LEVELS == RECOVERY_PHASE_LEVELS == ("pooled", "own")
    model = tiny_model()
    td = MockSignalEnv(n_agents=3).reset()
    clean = td["agents", "observation"].clone()
    served = phase_signs()[td["agents", "phase"].argmax(-1)]
    td["agents", "observation"] = clean + 4.0 * served.unsqueeze(-1) * td["agents", "valid"].unsqueeze(-1).to(clean.dtype)
    levels = []

    def perfect(observation, history, phase, valid, noise, *args, **kwargs):
        levels.append(torch.as_tensor(noise).clone())
        return clean.reshape(observation.shape)

    monkeypatch.setattr(model, "denoise", perfect)
    for level in PHASE_LEVELS:
        levels.clear()
        defense = MDRCDefense(model, noise_std=None, quiet=1.5, noise_window=4, phase_test=2.0, phase_level=level)
        recovery = next(stage for stage in defense if isinstance(stage, MDRCRecovery))
        recovery._episode = {"noise": torch.full((3, 3), 100.0)}  # the last decisions were estimated at level 10
        defense(td.clone())
        assert len(levels) == 2 and bool((levels[0] > 8.0).all())
        pooled = bool((levels[1] > 8.0).all())
        assert pooled == (level == "pooled")  # own: the reading less the pattern, this decision alone
    assert "phase_level='own'" in repr(recovery) and "phase_level='own'" in repr(defense)
    with pytest.raises(ValueError, match="phase_level must be one of"):
        MDRCRecovery(model, phase_test=2.0, phase_level="fresh")

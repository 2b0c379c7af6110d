"""The real-log recovery study (``mdrc_rl/studies/real_trace.py``): failures, baselines, MDRC's per-feature RePaint."""

from __future__ import annotations

import pytest
import torch

from mdrc_rl.diffusion import ConditionalDenoiser
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.layout import PHASES_8
from mdrc_rl.studies import real_trace as rt


def test_the_failures_are_half_the_measured_channels_and_the_random_draw_is_seeded():
    valid = torch.tensor([True, True, False] * 4)
    approaches = rt.failed_channels(valid, "approaches", 0)
    assert approaches.tolist() == [True, True, False, True, True, False] + [False] * 6
    draw = rt.failed_channels(valid, "random", 3)
    assert int(draw.sum()) == 4 and not (draw & ~valid).any()
    assert torch.equal(draw, rt.failed_channels(valid, "random", 3))
    assert not torch.equal(draw, rt.failed_channels(valid, "random", 4)) or not torch.equal(draw, rt.failed_channels(valid, "random", 5))
    with pytest.raises(ValueError, match="unknown failure 'all'"):
        rt.failed_channels(valid, "all", 0)


def test_the_kalman_filter_reads_a_failed_channel_from_a_working_one_that_moves_with_it():
    g = torch.Generator().manual_seed(0)
    walk = torch.cumsum(torch.randn(400, generator=g), 0).abs() + 5.0
    steps = torch.zeros(400, 12)
    steps[:, 0], steps[:, 1] = walk, walk  # channel 1 always equals channel 0
    valid = torch.zeros(12, dtype=torch.bool)
    valid[:2] = True
    failed = torch.zeros(12, dtype=torch.bool)
    failed[1] = True
    past, evaluation = steps[:300], steps[300:]
    est = rt.kalman(past, evaluation, failed, valid)
    held = rt.hold(past, 100)
    assert (est[:, 1] - evaluation[:, 1]).abs().mean() < 0.5 * (held[:, 1] - evaluation[:, 1]).abs().mean()
    assert (est[:, 2:] == 0).all()


def test_the_green_nema_phases_mark_the_layout_phase_they_serve():
    from mdrc_rl.data import SIGNAL_7115, PhaseState, layout_phases

    states = torch.full((2, 8), int(PhaseState.RED))
    states[0, [1, 5]] = int(PhaseState.GREEN)  # NEMA 2 (NB through) and 6 (SB through)
    one_hot = layout_phases(states, SIGNAL_7115)
    assert one_hot[0].tolist() == [float(p == "NT_ST") for p in PHASES_8]
    assert one_hot[1].sum() == 0  # nothing green: no phase


def test_mdrc_keeps_the_working_channels_and_fills_the_failed_ones_and_pressure():
    torch.manual_seed(0)
    recovery = DiffusionRecovery(ConditionalDenoiser(n_features=2), ("pressure", "running"), diffusion_steps=20).eval()
    past = torch.randint(0, 4, (30, 12)).float()
    evaluation = torch.randint(0, 4, (6, 12)).float()
    valid = torch.ones(12, dtype=torch.bool)
    valid[11] = False
    failed = rt.failed_channels(valid, "approaches", 0)
    out = rt.mdrc(recovery, past, evaluation, failed, valid, None, 2.0, warmup=5, ensemble=2)
    working = valid & ~failed
    assert torch.equal(out[:, working], evaluation[:, working])  # read, not recovered
    assert torch.isfinite(out).all() and (out >= 0).all() and (out[:, 11] == 0).all()
    states = rt.recover_stream(recovery, evaluation, torch.ones(6, 12, dtype=torch.bool), valid, None, 1.0, ensemble=1)
    assert states.shape == (6, 12, 2) and torch.equal(states[:, valid, 1], evaluation[:, valid])


def test_inpaint_takes_one_trust_flag_per_feature_and_refuses_other_shapes():
    torch.manual_seed(0)
    recovery = DiffusionRecovery(ConditionalDenoiser(n_features=2), ("pressure", "running"), diffusion_steps=20).eval()
    x = torch.rand(3, 12, 2) * 5
    trusted = torch.zeros(3, 12, 2, dtype=torch.bool)
    trusted[..., 1] = True
    out = recovery.inpaint(x, trusted, torch.zeros(3, 4, 12, 2), torch.zeros(3, 8), steps=2)
    assert torch.equal(out[..., 1], x[..., 1]) and not torch.equal(out[..., 0], x[..., 0])
    with pytest.raises(ValueError, match=r"trusted must be \(B, 12\) or \(B, 12, F\)"):
        recovery.inpaint(x, trusted[:, :, :1], torch.zeros(3, 4, 12, 2), torch.zeros(3, 8), steps=2)


def test_the_7115_trace_has_its_windows_and_the_check_counts():
    trace = rt.load_trace("udot_7115")
    assert trace.past.shape == (600, 12) and trace.evaluation.shape == (1260, 12)
    assert trace.past_phases.shape == (600, 8) and int(trace.valid.sum()) == 12
    # the README's 08:00-08:31 check values, NB L/T/R = 97/94/58 (channels S_L, S_T, S_R)
    total = torch.cat([trace.past, trace.evaluation]).sum(0)
    assert total[[9, 10, 11]].tolist() == [97.0, 94.0, 58.0]
    with pytest.raises(ValueError, match="unknown trace"):
        rt.load_trace("udot_1")


def test_the_development_window_ends_before_the_evaluation_windows_begin():
    development, evaluation = rt.load_trace("udot_6387_development"), rt.load_trace("udot_6387")
    assert development.past.shape == (7200, 12) and development.evaluation.shape == (3600, 12)
    assert development.windows[1].endswith("14:00-15:00") and evaluation.windows[1].endswith("16:00-17:00")
    # its evaluation hour is part of 6387's past window: the same counts
    assert torch.equal(development.evaluation, evaluation.past[7200:10800])

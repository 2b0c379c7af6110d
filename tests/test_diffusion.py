"""diffusion/: schedules, the DDIM step against its closed form, RePaint, the loss, learning."""

from __future__ import annotations

import math

import pytest
import torch

from mdrc_rl.diffusion import (
    ConditionalDenoiser,
    ddim_sample,
    ddim_step,
    estimate_noise_level,
    forward_jump,
    make_schedule,
    non_markovian_loss,
    q_sample,
    repaint,
    step_for_noise_level,
    strided_timesteps,
)


def oracle_eps(c: torch.Tensor, schedule):
    """The exact noise predictor when every clean sample equals ``c``."""
    ab = schedule.alphas_cumprod

    def eps(x_t, t):
        a = ab[t].view(-1, *([1] * (x_t.dim() - 1)))
        return (x_t - a.sqrt() * c) / (1 - a).sqrt()

    return eps


# ------------------------------------------------------------------ schedules
def test_paper_schedule_matches_its_published_values():
    s = make_schedule("paper", 100)
    assert s.steps == 100
    assert float(s.betas[1]) == pytest.approx(math.exp(-3.1702 - 24.552 / 4.0651), rel=1e-5)
    assert float(s.betas[1]) == pytest.approx(1.0e-4, rel=0.02)
    assert float(s.betas[100]) == pytest.approx(0.033, rel=0.01)
    assert float(s.alphas_cumprod[100]) == pytest.approx(0.096, abs=0.001)
    assert float(s.alphas_cumprod[0]) == 1.0


@pytest.mark.parametrize("name", ["paper", "linear", "cosine"])
def test_schedules_are_monotone(name):
    s = make_schedule(name, 100)
    assert (s.betas[1:] > 0).all() and (s.betas[1:] < 1).all()
    assert (s.alphas_cumprod[1:] < s.alphas_cumprod[:-1]).all()


def test_schedule_errors():
    with pytest.raises(ValueError, match="unknown schedule"):
        make_schedule("sigmoid")
    with pytest.raises(ValueError, match="at least one step"):
        make_schedule("paper", 0)


def test_step_for_noise_level_inverts_the_schedule():
    s = make_schedule("paper")
    ratio = s.noise_to_signal()
    for k in (1, 17, 60, 100):
        assert int(step_for_noise_level(float(ratio[k]), s)) == k
    assert int(step_for_noise_level(1e6, s)) == 100


# ------------------------------------------------------------------ DDIM
def test_one_ddim_step_golden_numbers():
    x_t, eps = torch.tensor([0.7, -1.2]), torch.tensor([0.3, 0.5])
    a_t, a_prev = 0.5, 0.8
    # Closed form, eta = 0: sqrt(a_prev) * (x_t - sqrt(1 - a_t) eps) / sqrt(a_t) + sqrt(1 - a_prev) eps
    x0 = (x_t - math.sqrt(0.5) * eps) / math.sqrt(0.5)
    expected = math.sqrt(0.8) * x0 + math.sqrt(0.2) * eps
    assert torch.allclose(ddim_step(eps, x_t, a_t, a_prev), expected, atol=1e-6)
    assert torch.allclose(ddim_step(eps, x_t, a_t, a_prev), torch.tensor([0.7513, -1.7415]), atol=1e-4)  # by hand
    # eta = 1: sigma = sqrt((1 - a_prev) / (1 - a_t)) * sqrt(1 - a_t / a_prev)
    noise = torch.tensor([1.0, -1.0])
    sigma = math.sqrt(0.2 / 0.5) * math.sqrt(1 - 0.5 / 0.8)
    expected = math.sqrt(0.8) * x0 + math.sqrt(0.2 - sigma**2) * eps + sigma * noise
    assert torch.allclose(ddim_step(eps, x_t, a_t, a_prev, eta=1.0, noise=noise), expected, atol=1e-6)
    with pytest.raises(ValueError, match="needs noise"):
        ddim_step(eps, x_t, a_t, a_prev, eta=0.5)


def test_strided_ddim_with_the_exact_noise_recovers_the_clean_sample():
    s = make_schedule("paper")
    c = torch.randn(4, 12, 2, generator=torch.Generator().manual_seed(0))
    x_k = q_sample(c, s.alphas_cumprod[60], torch.randn(4, 12, 2))
    for steps in (1, 3, 10):
        assert torch.allclose(ddim_sample(oracle_eps(c, s), x_k, 60, s, steps), c, atol=1e-4)


def test_k_zero_returns_the_input_and_eta_zero_is_deterministic():
    s = make_schedule("paper")
    net = ConditionalDenoiser()
    hist, phase = torch.randn(3, 4, 12, 2), torch.zeros(3, 8)

    def eps(x, t):
        return net(x, t, hist, phase)

    x = torch.randn(3, 12, 2)
    assert torch.equal(ddim_sample(eps, x, 0, s, 5), x)
    with torch.no_grad():
        a = ddim_sample(eps, x, 40, s, 4, generator=torch.Generator().manual_seed(1))
        b = ddim_sample(eps, x, 40, s, 4, generator=torch.Generator().manual_seed(2))
        c = ddim_sample(eps, x, 40, s, 4, eta=1.0, generator=torch.Generator().manual_seed(1))
        d = ddim_sample(eps, x, 40, s, 4, eta=1.0, generator=torch.Generator().manual_seed(2))
    assert torch.equal(a, b) and not torch.equal(c, d)


def test_strided_timesteps():
    assert strided_timesteps(100, 5) == [100, 80, 60, 40, 20, 0]
    assert strided_timesteps(7, 3) == [7, 5, 2, 0]


# ------------------------------------------------------------------ RePaint
def test_repaint_with_everything_known_returns_the_known_values():
    s = make_schedule("paper")
    known = torch.randn(5, 12, 2)
    out = repaint(lambda x, t: torch.randn_like(x), known, torch.ones(5, 12, 1), s, start=100, steps=10)
    assert torch.equal(out, known)


def test_repaint_with_nothing_known_samples_from_the_model():
    s = make_schedule("paper")
    c = torch.full((5, 12, 2), 2.5)
    out = repaint(oracle_eps(c, s), torch.zeros(5, 12, 2), torch.zeros(5, 12, 1), s, start=100, steps=10,
                  resamples=3, eta=1.0, generator=torch.Generator().manual_seed(0))  # fmt: skip
    assert torch.allclose(out, c, atol=1e-3)  # the oracle model's only sample


def test_repaint_keeps_known_channels_and_fills_the_rest():
    s = make_schedule("paper")
    c = torch.randn(2, 12, 2, generator=torch.Generator().manual_seed(3))
    mask = torch.ones(2, 12, 1)
    mask[:, :3] = 0
    known = c * mask
    out = repaint(oracle_eps(c, s), known, mask, s, start=100, steps=8, resamples=2, generator=torch.Generator().manual_seed(0))
    assert torch.equal(out[:, 3:], c[:, 3:])
    assert torch.allclose(out[:, :3], c[:, :3], atol=1e-3)
    with pytest.raises(ValueError, match="resamples"):
        repaint(oracle_eps(c, s), known, mask, s, 100, 8, resamples=0)


def test_forward_jump_has_the_right_marginal():
    x = torch.zeros(200_000)
    out = forward_jump(x + 1.0, 0.81, 0.64, torch.randn(200_000))
    assert out.mean().item() == pytest.approx(math.sqrt(0.64 / 0.81), abs=0.01)
    assert out.var().item() == pytest.approx(1 - 0.64 / 0.81, abs=0.01)


# ------------------------------------------------------------------ noise level
def test_noise_level_estimate_recovers_a_known_scale():
    g = torch.Generator().manual_seed(0)
    # A slowly varying clean signal: consecutive states differ by N(0, 0.2^2).
    ref = torch.randn(500, 12, 2, generator=g)
    clean = ref + 0.2 * torch.randn(500, 12, 2, generator=g)
    valid = torch.ones(500, 12, dtype=torch.bool)
    valid[:, :3] = False
    for sigma in (0.0, 0.5, 1.5):
        obs = clean + sigma * torch.randn(500, 12, 2, generator=g)
        est = estimate_noise_level(obs, ref, clean_change_ms=0.04, valid=valid)
        assert est.mean().item() == pytest.approx(sigma, abs=0.05)


# ------------------------------------------------------------------ denoiser and loss
def test_denoiser_checks_shapes_and_zeroes_missing_channels():
    net = ConditionalDenoiser(n_features=2)
    valid = torch.ones(3, 12, dtype=torch.bool)
    valid[0, :3] = False
    out = net(torch.randn(3, 12, 2), torch.tensor([1, 2, 3]), torch.randn(3, 4, 12, 2), torch.zeros(3, 8), valid)
    assert out[0, :3].abs().sum() == 0
    with pytest.raises(ValueError, match="expected x_t"):
        net(torch.randn(3, 12, 3), torch.tensor([1, 2, 3]), torch.randn(3, 4, 12, 2), torch.zeros(3, 8))
    with pytest.raises(ValueError, match="divisible"):
        ConditionalDenoiser(attention_dim=30, heads=4)


def toy_windows(n: int, generator: torch.Generator, length: int = 10) -> torch.Tensor:
    """States a * template + b * other, (a, b) a slow random walk: a 2-D manifold in 24-D."""
    t1 = torch.linspace(-1, 1, 24).view(12, 2)
    t2 = torch.cos(torch.arange(24.0)).view(12, 2)
    start = torch.randn(n, 1, 2, generator=generator)
    walk = start + 0.1 * torch.randn(n, length, 2, generator=generator).cumsum(1)
    return walk[..., :1, None] * t1 + walk[..., 1:, None] * t2


def test_loss_falls_and_recovery_beats_the_corrupted_input():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    s = make_schedule("paper")
    net = ConditionalDenoiser(embed_dim=32, hidden_dim=128, attention_dim=32)
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    phases = torch.zeros(64, 10, 8)
    valid = torch.ones(64, 12, dtype=torch.bool)
    losses = []
    for _ in range(200):
        windows = toy_windows(64, g)
        loss = non_markovian_loss(net, windows, phases, valid, s, history=4, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-20:]) / 20 < 0.5 * sum(losses[:20]) / 20
    # Recover states corrupted by noise of std 0.5 by partial denoising from the matching step.
    windows = toy_windows(256, g, length=5)
    hist, clean = windows[:, :4], windows[:, 4]
    noisy = clean + 0.5 * torch.randn(clean.shape, generator=g)
    k = int(step_for_noise_level(0.5, s))
    a = s.alphas_cumprod[k]
    with torch.no_grad():
        out = ddim_sample(lambda x, t: net(x, t, hist, torch.zeros(256, 8)), a.sqrt() * noisy, k, s, steps=5)
    assert (out - clean).abs().mean() < 0.6 * (noisy - clean).abs().mean()


def test_loss_needs_a_future():
    with pytest.raises(ValueError, match="no future step"):
        non_markovian_loss(ConditionalDenoiser(), torch.zeros(2, 4, 12, 2), torch.zeros(2, 4, 8), torch.ones(2, 12), make_schedule())


def test_ddpm_step_with_the_exact_noise_walks_to_the_clean_sample():
    from mdrc_rl.diffusion import ddpm_step

    s = make_schedule("paper")
    c = torch.randn(3, 12, 2, generator=torch.Generator().manual_seed(0))
    x = q_sample(c, s.alphas_cumprod[30], torch.randn(3, 12, 2))
    eps = oracle_eps(c, s)
    g = torch.Generator().manual_seed(1)
    for t in range(30, 0, -1):
        x = ddpm_step(eps(x, torch.full((3,), t)), x, t, s, torch.randn(x.shape, generator=g))
    assert torch.allclose(x, c, atol=1e-3)


def test_ddim_clip_bounds_the_clean_estimate():
    x, eps = torch.tensor([10.0, -1.0]), torch.tensor([0.0, 0.0])
    assert torch.allclose(ddim_step(eps, x, 0.25, 1.0), torch.tensor([20.0, -2.0]))
    assert torch.allclose(ddim_step(eps, x, 0.25, 1.0, clip=5.0), torch.tensor([5.0, -2.0]))
    # Partway (t_prev > 0), the step stays consistent with the clipped estimate.
    prev = ddim_step(eps, x, 0.25, 0.64, clip=5.0)
    implied_eps = (10.0 - 0.5 * 5.0) / 0.75**0.5
    assert prev[0].item() == pytest.approx(0.8 * 5.0 + 0.6 * implied_eps, rel=1e-5)

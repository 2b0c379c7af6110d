"""The DDPM (ancestral) sampler beside DDIM: agreement in distribution on a Gaussian target,
the per-sample variant, DDPM RePaint, and the ``sampler`` / ``start_step`` options of
DiffusionRecovery and MDRCRecovery."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import Compose, TransformedEnv

from mdrc_rl.diffusion import (
    ConditionalDenoiser,
    ddim_sample,
    ddpm_sample,
    ddpm_sample_per_sample,
    ddpm_step,
    make_schedule,
    repaint,
)
from mdrc_rl.diffusion.recovery import SAMPLERS, DiffusionRecovery
from mdrc_rl.testing import MockSignalEnv
from mdrc_rl.transforms import GaussianNoiseAttack, MDRCDefense, SensorFailureAttack

MU, S = 1.5, 0.7  # the toy target: every element x_0 ~ N(MU, S^2), independently
SCHEDULE = make_schedule("paper", 100)
T = SCHEDULE.steps
SMALL = {"embed_dim": 16, "hidden_dim": 32, "attention_dim": 16, "heads": 2}


def gaussian_eps(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """The exact noise predictor for N(MU, S^2) data: E[eps | x_t], a = alpha_prod_t."""
    a = SCHEDULE.alphas_cumprod[t].view(-1, *([1] * (x_t.dim() - 1)))
    return (1 - a).sqrt() * (x_t - a.sqrt() * MU) / (a * S**2 + 1 - a)


def x_T(seed: int, shape=(4000, 3)) -> torch.Tensor:
    """A draw of the exact marginal q(x_T) = N(sqrt(a_T) MU, a_T S^2 + 1 - a_T).

    Not N(0, I): the paper schedule ends at alpha_prod_T = 0.096, far enough from 0 that
    starting from N(0, I) moves every sampler's mean by about 0.07 (measured for DDPM), more
    than the tolerance below; the samplers are compared here, not the schedule's prior.
    """
    a = SCHEDULE.alphas_cumprod[T]
    return a.sqrt() * MU + (a * S**2 + 1 - a).sqrt() * torch.randn(shape, generator=torch.Generator().manual_seed(seed))


def ks_statistic(a: torch.Tensor, b: torch.Tensor) -> float:
    """Two-sample Kolmogorov-Smirnov statistic: the largest gap between the empirical CDFs."""
    a, b = a.flatten().sort().values, b.flatten().sort().values
    points = torch.cat([a, b])
    cdf_a = torch.searchsorted(a, points, right=True) / a.numel()
    cdf_b = torch.searchsorted(b, points, right=True) / b.numel()
    return float((cdf_a - cdf_b).abs().max())


def small_model() -> DiffusionRecovery:
    torch.manual_seed(0)
    return DiffusionRecovery(ConditionalDenoiser(n_features=2, **SMALL), ("pressure", "running"), scale=3.0)


def inputs(batch: int = 6, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(batch, 12, 2, generator=g) * 5, torch.rand(batch, 4, 12, 2, generator=g) * 5, torch.zeros(batch, 8)


# ------------------------------------------------------------------ samplers
def test_ddpm_and_ddim_agree_in_distribution_on_a_gaussian_target():
    ddpm = ddpm_sample(gaussian_eps, x_T(0), T, SCHEDULE, torch.Generator().manual_seed(10))
    ddim = ddim_sample(gaussian_eps, x_T(1), T, SCHEDULE, 50)
    # eta = 1 over every step: strided to 50 steps it ends with std 0.66 (measured; coarse
    # stochastic steps shrink the spread), too close to the 0.05 tolerance to be a fair check.
    ddim_stochastic = ddim_sample(gaussian_eps, x_T(2), T, SCHEDULE, 100, eta=1.0, generator=torch.Generator().manual_seed(11))
    for x in (ddpm, ddim, ddim_stochastic):
        assert abs(float(x.mean()) - MU) < 0.05
        assert abs(float(x.std()) - S) < 0.05
    # Tolerance 0.035. Two independent samples of 12,000 iid values from one distribution
    # exceed 1.95 * sqrt(2 / 12000) = 0.025 with probability 0.001; the rest allows for the
    # samplers' own discretization: 50 DDIM steps end at std ~0.685 instead of 0.70, which
    # alone moves the CDF by at most 0.009. Measured: 0.011 (DDIM) and 0.012 (DDIM eta=1).
    assert ks_statistic(ddpm, ddim) < 0.035
    assert ks_statistic(ddpm, ddim_stochastic) < 0.035


def test_ddpm_sample_from_step_zero_is_the_identity():
    x = torch.randn(3, 12, 2)
    assert torch.equal(ddpm_sample(gaussian_eps, x, 0, SCHEDULE), x)
    assert torch.equal(ddpm_sample_per_sample(gaussian_eps, x, torch.zeros(3, dtype=torch.long), SCHEDULE), x)


def test_ddpm_per_sample_matches_the_single_start_sampler_for_every_start():
    x = torch.randn(4, 12, 2, generator=torch.Generator().manual_seed(0))
    starts = torch.tensor([0, 1, 7, 40])
    out = ddpm_sample_per_sample(gaussian_eps, x, starts, SCHEDULE, torch.Generator().manual_seed(3))
    for i, k in enumerate(starts.tolist()):
        alone = ddpm_sample(gaussian_eps, x, k, SCHEDULE, torch.Generator().manual_seed(3))
        assert torch.allclose(out[i], alone[i], atol=1e-6), k
    assert torch.equal(out[0], x[0])


def test_ddpm_step_clip_bounds_the_clean_estimate_and_is_off_by_default():
    x, eps = torch.tensor([[10.0, -1.0]]), torch.zeros(1, 2)
    noise = torch.zeros(1, 2)
    assert torch.equal(ddpm_step(eps, x, 5, SCHEDULE, noise, clip=None), ddpm_step(eps, x, 5, SCHEDULE, noise))
    # A clip that never bites is eq. 11 (computed in its posterior-mean form, so close, not equal).
    x_t, eps_t, noise_t = torch.randn(3, 4, 2), torch.randn(3, 4, 2), torch.randn(3, 4, 2)
    for t in (1, 2, 30, T):
        loose = ddpm_step(eps_t, x_t, t, SCHEDULE, noise_t, clip=1e6)
        assert torch.allclose(loose, ddpm_step(eps_t, x_t, t, SCHEDULE, noise_t), atol=1e-3), t
    # At t = 1 the step returns its x_0 estimate: eps = 0 means x_0 = x / sqrt(alpha_prod_1).
    x0 = x / SCHEDULE.alphas_cumprod[1].sqrt()
    assert torch.allclose(ddpm_step(eps, x, 1, SCHEDULE), x0)
    assert torch.allclose(ddpm_step(eps, x, 1, SCHEDULE, clip=5.0), x0.clamp(-5.0, 5.0))
    # Straight-through: the same values, an identity gradient where the clip bites.
    x = x.clone().requires_grad_(True)
    ddpm_step(eps, x, 1, SCHEDULE, clip=5.0, straight_through=True).sum().backward()
    assert bool((x.grad > 0).all())
    with pytest.raises(ValueError, match="needs noise"):
        ddpm_step(eps, x, 5, SCHEDULE)
    with pytest.raises(ValueError, match="must be >= 1"):
        ddpm_step(eps, x, 0, SCHEDULE)


def test_ddpm_repaint_keeps_the_known_entries_and_fills_the_unknown_from_the_target():
    known = MU + S * torch.randn(4000, 3, generator=torch.Generator().manual_seed(5))
    mask = torch.zeros(4000, 3)
    mask[:, 0] = 1
    out = repaint(gaussian_eps, known, mask, SCHEDULE, T, 0, resamples=2, x_start=x_T(6),
                  generator=torch.Generator().manual_seed(7), sampler="ddpm")  # fmt: skip
    assert torch.equal(out[:, 0], known[:, 0])
    unknown = out[:, 1:]
    assert abs(float(unknown.mean()) - MU) < 0.05
    assert abs(float(unknown.std()) - S) < 0.05
    with pytest.raises(ValueError, match="sampler must be one of"):
        repaint(gaussian_eps, known, mask, SCHEDULE, T, 10, sampler="euler")


# ------------------------------------------------------------------ DiffusionRecovery
def test_denoise_start_step_fixes_the_start_for_the_batch():
    model = small_model()
    obs, hist, phase = inputs()
    for noise_std in (None, 2.0, torch.full((6,), 50.0)):
        model.denoise(obs, hist, phase, noise_std=noise_std, start_step=7)
        assert model.last_steps.tolist() == [7] * 6
        assert not bool(model.last_capped.any())
    model.denoise(obs, hist, phase, start_step=10_000)
    assert model.last_steps.tolist() == [T] * 6
    assert torch.equal(model.denoise(obs, hist, phase, start_step=0), obs)
    # A fixed k is the same run as a noise std that maps to k.
    k = model.noise_step(2.0)
    assert torch.equal(model.denoise(obs, hist, phase, noise_std=2.0), model.denoise(obs, hist, phase, start_step=k))
    with pytest.raises(ValueError, match="start_step"):
        model.denoise(obs, hist, phase, start_step=2.5)
    with pytest.raises(ValueError, match="sampler must be one of"):
        model.denoise(obs, hist, phase, sampler="euler")


def test_denoise_default_sampler_is_unchanged():
    model = small_model()
    obs, hist, phase = inputs()
    for noise_std, eta in ((2.0, 0.0), (None, 0.0), (torch.linspace(0, 8, 6), 1.0)):
        before = model.denoise(obs, hist, phase, noise_std=noise_std, eta=eta, generator=torch.Generator().manual_seed(0))
        after = model.denoise(obs, hist, phase, noise_std=noise_std, eta=eta, generator=torch.Generator().manual_seed(0),
                              sampler="ddim", start_step=None)  # fmt: skip
        assert torch.equal(before, after)


@pytest.mark.parametrize("noise_std", [2.0, None, torch.tensor([0.0, 1.0, 2.0, 4.0, 8.0, 16.0])])
def test_denoise_with_ddpm_keeps_shape_finite_values_and_non_negative_counts(noise_std):
    model = small_model()
    obs, hist, phase = inputs()
    out = model.denoise(obs, hist, phase, noise_std=noise_std, sampler="ddpm", generator=torch.Generator().manual_seed(0))
    assert out.shape == obs.shape and bool(out.isfinite().all())
    assert bool((out[..., 1] >= 0).all())  # "running" counts vehicles
    left = model.last_steps == 0
    assert torch.equal(out[left], obs[left])  # a sample at step 0 is what was received


def test_ddpm_ensemble_copies_draw_their_own_noise():
    model = small_model()
    obs, hist, phase = inputs()
    draws = lambda n: torch.stack([  # noqa: E731
        model.denoise(obs, hist, phase, ensemble=n, sampler="ddpm", start_step=30, generator=torch.Generator().manual_seed(s))
        for s in range(8)
    ])  # fmt: skip
    # Independent copies: the spread over seeds of an 8-copy average is ~1/sqrt(8) = 0.35 of one copy's.
    assert float(draws(8).std(0).mean()) < 0.6 * float(draws(1).std(0).mean())


def test_differentiable_ddpm_gives_gradients_and_the_same_values():
    model = small_model()
    obs, hist, phase = inputs()
    plain = model.denoise(obs, hist, phase, noise_std=4.0, sampler="ddpm", generator=torch.Generator().manual_seed(0))
    x = obs.clone().requires_grad_(True)
    out = model.denoise(x, hist, phase, noise_std=4.0, sampler="ddpm", generator=torch.Generator().manual_seed(0),
                        differentiable=True)  # fmt: skip
    assert torch.allclose(out, plain)
    out.sum().backward()
    assert x.grad is not None and bool(x.grad.isfinite().all()) and float(x.grad.abs().sum()) > 0
    trusted = torch.ones(6, 12, dtype=torch.bool)
    trusted[:, :3] = False
    y = obs.clone().requires_grad_(True)
    model.inpaint(y, trusted, hist, phase, resamples=1, sampler="ddpm", differentiable=True).sum().backward()
    assert bool(y.grad.isfinite().all()) and float(y.grad[:, 3:].abs().sum()) > 0


def test_inpaint_with_ddpm_keeps_trusted_channels():
    model = small_model()
    obs, hist, phase = inputs()
    trusted = torch.ones(6, 12, dtype=torch.bool)
    trusted[:, ::3] = False
    out = model.inpaint(obs, trusted, hist, phase, resamples=2, sampler="ddpm", ensemble=2,
                        generator=torch.Generator().manual_seed(0))  # fmt: skip
    assert torch.equal(out[trusted], obs[trusted])
    assert bool(out.isfinite().all()) and not torch.equal(out[~trusted], obs[~trusted])
    with pytest.raises(ValueError, match="sampler must be one of"):
        model.inpaint(obs, trusted, hist, phase, sampler="euler")


# ------------------------------------------------------------------ MDRCRecovery
def test_mdrc_recovery_with_ddpm_runs_in_an_env_rollout():
    recovery = MDRCDefense(small_model(), sampler="ddpm", ensemble=3, start_step=5, resamples=1)
    env = TransformedEnv(MockSignalEnv(), Compose(GaussianNoiseAttack(3.5, seed=0), SensorFailureAttack(("W",)), recovery))
    rollout = env.rollout(3)
    assert rollout["agents", "observation"].shape == (3, 4, 12, 2)
    assert bool(rollout["agents", "observation"].isfinite().all())
    assert recovery.stats["denoised"] == recovery.stats["intersection_decisions"] > 0
    assert recovery.model.last_steps.tolist() == [5] * 4
    assert "sampler='ddpm'" in repr(recovery) and "start_step=5" in repr(recovery)
    assert "sampler" not in repr(MDRCDefense(small_model()))


@pytest.mark.parametrize(
    ("options", "match"),
    [({"sampler": "euler"}, "sampler must be one of"), ({"start_step": -1}, "start_step"),
     ({"start_step": 2.5}, "start_step"), ({"start_step": True}, "start_step"), ({"start_step": "5"}, "start_step")],
)  # fmt: skip
def test_mdrc_recovery_refuses_bad_sampler_options(options, match):
    with pytest.raises(ValueError, match=match):
        MDRCDefense(small_model(), **options)


def test_samplers_constant():
    assert SAMPLERS == ("ddim", "ddpm")

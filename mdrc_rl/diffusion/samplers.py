"""Samplers as small pure functions: forward noising, a textbook DDIM step, partial
denoising from an intermediate step, and RePaint for missing channels.

Notation (Song et al. 2021, DDIM, eq. 12; Lugmayr et al. 2022, RePaint, eq. 8-9):
``x_t`` the sample at step t, ``alpha_prod_t`` = alpha-bar_t (``alpha_prod_0 = 1``),
``pred_epsilon`` the model's noise estimate, ``pred_original_sample`` its estimate of x_0,
``std_dev_t`` = sigma_t, ``prev_sample`` = x_{t_prev}. Masks are 1 (True) where known.

``eps_fn(x_t, t)`` is the noise predictor with everything it is conditioned on already
bound; ``t`` is an int64 tensor of shape (batch,). Batch dims: every tensor here is
(batch, ...) with the same leading batch dim.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from mdrc_rl.diffusion.schedules import NoiseSchedule
from mdrc_rl.diffusion.straight_through import clamp

EpsFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def _per_sample(value: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Broadcast a (batch,) or scalar tensor over ``like``'s trailing dims."""
    value = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    return value.reshape(value.shape + (1,) * (like.dim() - value.dim()))


def q_sample(x0: torch.Tensor, alpha_prod_t, noise: torch.Tensor) -> torch.Tensor:
    """x_t = sqrt(alpha_prod_t) x_0 + sqrt(1 - alpha_prod_t) eps  (DDPM eq. 4)."""
    a = _per_sample(alpha_prod_t, x0)
    return a.sqrt() * x0 + (1 - a).sqrt() * noise


def forward_jump(prev_sample: torch.Tensor, alpha_prod_t_prev, alpha_prod_t, noise: torch.Tensor) -> torch.Tensor:
    """Noise x_{t_prev} back up to x_t: q(x_t | x_{t_prev}) (RePaint's resampling jump)."""
    ratio = _per_sample(torch.as_tensor(alpha_prod_t) / torch.as_tensor(alpha_prod_t_prev), prev_sample)
    return ratio.sqrt() * prev_sample + (1 - ratio).sqrt() * noise


def ddim_step(
    pred_epsilon: torch.Tensor,
    sample: torch.Tensor,
    alpha_prod_t,
    alpha_prod_t_prev,
    eta: float = 0.0,
    noise: torch.Tensor | None = None,
    clip: float | None = None,
    straight_through: bool = False,
) -> torch.Tensor:
    """One DDIM update from step t to any earlier step t_prev (strided), DDIM eq. 12.

    1. pred_original_sample = (x_t - sqrt(1 - alpha_prod_t) * eps) / sqrt(alpha_prod_t),
       clipped to [-clip, clip] when ``clip`` is given (diffusers' ``clip_sample``); with
       the eps implied by the clipped x_0 used below, so the step stays consistent
    2. std_dev_t = eta * sqrt((1 - a_prev) / (1 - a_t)) * sqrt(1 - a_t / a_prev)   (eq. 16)
    3. direction = sqrt(1 - a_prev - std_dev_t^2) * eps                           ("pointing to x_t")
    4. prev_sample = sqrt(a_prev) * pred_original_sample + direction + std_dev_t * noise

    Both alpha products are those of the two steps actually visited (t and t_prev), not of
    t - 1; with t_prev = 0, ``alpha_prod_t_prev`` is 1 and the step returns the x_0 estimate.
    ``straight_through``: the clip's gradient is the identity (BPDA, for attackers that
    differentiate the sampler); the values are the same.

    Examples:
        >>> x, eps = torch.tensor([1.0]), torch.tensor([0.5])
        >>> ddim_step(eps, x, 0.64, 1.0)         # (1 - 0.6 * 0.5) / 0.8
        tensor([0.8750])
    """
    a_t = _per_sample(alpha_prod_t, sample)
    a_prev = _per_sample(alpha_prod_t_prev, sample)
    pred_original_sample = (sample - (1 - a_t).sqrt() * pred_epsilon) / a_t.sqrt()
    if clip is not None:
        pred_original_sample = clamp(pred_original_sample, -clip, clip, straight_through)
        pred_epsilon = (sample - a_t.sqrt() * pred_original_sample) / (1 - a_t).sqrt()
    std_dev_t = eta * ((1 - a_prev) / (1 - a_t)).sqrt() * (1 - a_t / a_prev).sqrt()
    direction = (1 - a_prev - std_dev_t**2).clamp(min=0).sqrt() * pred_epsilon
    prev_sample = a_prev.sqrt() * pred_original_sample + direction
    if eta > 0:
        if noise is None:
            raise ValueError("ddim_step with eta > 0 needs noise")
        prev_sample = prev_sample + std_dev_t * noise
    return prev_sample


def ddpm_step(
    pred_epsilon: torch.Tensor, sample: torch.Tensor, t: int, schedule: NoiseSchedule, noise: torch.Tensor
) -> torch.Tensor:
    """One ancestral DDPM step from t to t - 1 (Ho et al. 2020, eq. 11, sigma_t^2 = beta_t).

    Only here to run a sampler "the reference way" (every step, no striding) for comparison.
    """
    ab = schedule.alphas_cumprod
    beta_t, alpha_prod_t = schedule.betas[t], ab[t]
    mean = (sample - beta_t / (1 - alpha_prod_t).sqrt() * pred_epsilon) / (1 - beta_t).sqrt()
    return mean + (beta_t.sqrt() * noise if t > 1 else 0.0)


def strided_timesteps(start: int, steps: int) -> list[int]:
    """``steps`` evenly strided steps from ``start`` down to 0 (both ends included).

    Examples:
        >>> strided_timesteps(40, 4), strided_timesteps(3, 10), strided_timesteps(0, 5)
        ([40, 30, 20, 10, 0], [3, 2, 1, 0], [0])
    """
    if start <= 0:
        return [0]
    steps = max(1, min(int(steps), int(start)))
    points = torch.linspace(float(start), 0.0, steps + 1).round().long().tolist()
    return list(dict.fromkeys(points))


def _randn(like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    device = generator.device if generator is not None else like.device
    return torch.randn(like.shape, generator=generator, device=device).to(like.device, like.dtype)


def ddim_sample(
    eps_fn: EpsFn,
    sample: torch.Tensor,
    start: int,
    schedule: NoiseSchedule,
    steps: int,
    eta: float = 0.0,
    generator: torch.Generator | None = None,
    clip: float | None = None,
    straight_through: bool = False,
) -> torch.Tensor:
    """Partial denoising: ``sample`` is x_start; ``steps`` strided DDIM steps to x_0.

    ``start = 0`` returns ``sample`` unchanged; ``clip`` bounds every x_0 estimate
    (``straight_through``: with an identity gradient, see :func:`ddim_step`).
    """
    ab = schedule.alphas_cumprod.to(sample.device)
    times = strided_timesteps(start, steps)
    batch = sample.shape[0]
    for t, t_prev in zip(times[:-1], times[1:], strict=True):
        pred_epsilon = eps_fn(sample, torch.full((batch,), t, dtype=torch.long, device=sample.device))
        noise = _randn(sample, generator) if eta > 0 else None
        sample = ddim_step(pred_epsilon, sample, ab[t], ab[t_prev], eta, noise, clip, straight_through)
    return sample



def ddim_sample_per_sample(
    eps_fn: EpsFn,
    sample: torch.Tensor,
    starts: torch.Tensor,
    schedule: NoiseSchedule,
    steps: int,
    eta: float = 0.0,
    generator: torch.Generator | None = None,
    clip: float | torch.Tensor | None = None,
    straight_through: bool = False,
) -> torch.Tensor:
    """:func:`ddim_sample` with its own start step for every sample, in one batch.

    Sample i visits the points of ``strided_timesteps(starts[i], steps)``: at iteration s
    its step is ``round(k_i (S - s) / S)``. A sample whose step does not move at an
    iteration (k_i < S) is kept as it is there, so each sample gets exactly the updates of
    its own :func:`ddim_sample`, and ``starts[i] = 0`` leaves it unchanged. ``clip`` may be a
    tensor broadcastable to ``sample`` (a bound per element).

    Examples:
        >>> from mdrc_rl.diffusion.schedules import make_schedule
        >>> sched, eps = make_schedule("paper", 100), lambda x, t: 0.1 * x
        >>> x = torch.randn(3, 12, 2, generator=torch.Generator().manual_seed(0))
        >>> out = ddim_sample_per_sample(eps, x, torch.tensor([0, 3, 40]), sched, 4)
        >>> torch.equal(out[0], x[0]), torch.allclose(out[2:], ddim_sample(eps, x[2:], 40, sched, 4))
        (True, True)
        >>> torch.allclose(out[1:2], ddim_sample(eps, x[1:2], 3, sched, 4))
        True
    """
    starts = torch.as_tensor(starts, dtype=torch.long, device=sample.device).reshape(-1)
    if starts.shape[0] != sample.shape[0]:
        raise ValueError(f"{starts.shape[0]} start steps for a batch of {sample.shape[0]}")
    if not starts.numel() or int(starts.max()) <= 0:
        return sample.clone()
    ab = schedule.alphas_cumprod.to(sample.device)
    total = max(1, int(steps))
    k = starts.to(torch.float64)
    for s in range(total):
        t = torch.round(k * (total - s) / total).long()
        t_prev = torch.round(k * (total - s - 1) / total).long()
        moves = t > t_prev
        if not bool(moves.any()):
            continue
        pred_epsilon = eps_fn(sample, t)
        noise = _randn(sample, generator) if eta > 0 else None
        safe_t = torch.where(moves, t, torch.ones_like(t))  # a kept sample never divides by 1 - alpha_prod_0
        stepped = ddim_step(pred_epsilon, sample, ab[safe_t], ab[torch.where(moves, t_prev, torch.zeros_like(t))], eta,
                            noise, clip, straight_through)  # fmt: skip
        sample = torch.where(_per_sample(moves, sample).bool(), stepped, sample)
    return sample

def repaint(
    eps_fn: EpsFn,
    known: torch.Tensor,
    mask: torch.Tensor,
    schedule: NoiseSchedule,
    start: int,
    steps: int,
    resamples: int = 2,
    eta: float = 1.0,
    x_start: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    clip: float | None = None,
    straight_through: bool = False,
) -> torch.Tensor:
    """RePaint: inpaint the unknown entries of ``known`` (``mask`` 1 = known) from x_start.

    At every strided step the known entries are the known values forward-noised to that step
    (RePaint eq. 8a), the unknown ones come from the reverse DDIM step (eq. 8b), and
    ``prev = mask * prev_known + (1 - mask) * prev_unknown`` (eq. 8c). Each step is
    repeated ``resamples`` times, jumping back up with q(x_t | x_t_prev) in between, so
    the known context harmonises the unknown part. The result keeps the known values
    exactly.

    Args:
        eps_fn: Conditioned noise predictor.
        known: (batch, ...) values, meaningful where ``mask`` is 1.
        mask: Same shape (or broadcastable), 1 where known.
        schedule: The noise schedule.
        start: Step to start from (T for pure inpainting).
        steps: Strided reverse steps from ``start`` to 0.
        resamples: U, passes per step (1 = no resampling).
        eta: DDIM stochasticity of the reverse step (1 = DDPM-like, as RePaint).
        x_start: x_start; by default ``known`` forward-noised to ``start`` (unknown
            entries then start from whatever ``known`` holds there, e.g. a held value).
        generator: Random source.
        clip: Bound of every x_0 estimate (None: none).
        straight_through: Give the clip an identity gradient (BPDA, see :func:`ddim_step`).
    """
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    mask = mask.to(known.dtype).expand_as(known)
    ab = schedule.alphas_cumprod.to(known.device)
    times = strided_timesteps(start, steps)
    sample = x_start if x_start is not None else q_sample(known, ab[times[0]], _randn(known, generator))
    batch = known.shape[0]
    for t, t_prev in zip(times[:-1], times[1:], strict=True):
        for u in range(resamples):
            t_batch = torch.full((batch,), t, dtype=torch.long, device=known.device)
            prev_known = q_sample(known, ab[t_prev], _randn(known, generator)) if t_prev > 0 else known
            noise = _randn(known, generator) if eta > 0 else None
            prev_unknown = ddim_step(eps_fn(sample, t_batch), sample, ab[t], ab[t_prev], eta, noise, clip, straight_through)
            prev = mask * prev_known + (1 - mask) * prev_unknown
            if u < resamples - 1:
                sample = forward_jump(prev, ab[t_prev], ab[t], _randn(known, generator))
            else:
                sample = prev
    return mask * known + (1 - mask) * sample

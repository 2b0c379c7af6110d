"""Samplers as small pure functions: forward noising, a textbook DDIM step, an ancestral
DDPM step, partial denoising from an intermediate step with either, and RePaint for
missing channels.

Notation (Song et al. 2021, DDIM, eq. 12; Ho et al. 2020, DDPM, eq. 11; Lugmayr et al.
2022, RePaint, eq. 8-9):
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

from mdrc_rl.configs.groups import SAMPLERS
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
    pred_epsilon: torch.Tensor,
    sample: torch.Tensor,
    t: int | torch.Tensor,
    schedule: NoiseSchedule,
    noise: torch.Tensor | None = None,
    clip: float | torch.Tensor | None = None,
    straight_through: bool = False,
) -> torch.Tensor:
    """One ancestral DDPM step from t to t - 1 (Ho et al. 2020, eq. 11, sigma_t^2 = beta_t).

    1. mean = (x_t - beta_t / sqrt(1 - alpha_prod_t) * eps) / sqrt(1 - beta_t)         (eq. 11)
    2. with ``clip``: pred_original_sample = (x_t - sqrt(1 - alpha_prod_t) * eps) / sqrt(alpha_prod_t)
       clipped to [-clip, clip] (as :func:`ddim_step`), and the mean is the posterior mean
       of q(x_{t-1} | x_t, x_0) at that estimate (eq. 7): eq. 11 with the eps it implies,
       in a form that stays accurate in float32 at small t, where that eps is large
    3. prev_sample = mean + sqrt(beta_t) * noise, without noise at t = 1 (the last step)

    ``t`` is an int or a (batch,) int64 tensor (a step per sample, each >= 1); ``noise`` is
    needed where t > 1. ``clip`` may be a tensor broadcastable to ``sample``;
    ``straight_through``: the clip's gradient is the identity (see :func:`ddim_step`).

    Examples:
        >>> from mdrc_rl.diffusion.schedules import make_schedule
        >>> sched, x, eps = make_schedule("paper", 100), torch.tensor([[1.0]]), torch.tensor([[0.5]])
        >>> ddpm_step(eps, x, 1, sched)                  # t = 1: x_0 = (x - sqrt(beta_1) eps) / sqrt(1 - beta_1)
        tensor([[0.9950]])
        >>> torch.equal(ddpm_step(eps, x, torch.tensor([1]), sched), ddpm_step(eps, x, 1, sched))
        True
    """
    if torch.is_tensor(t) and t.dim() > 0:
        t = t.to(sample.device)
        ab = schedule.alphas_cumprod.to(sample.device)
        beta_t = _per_sample(schedule.betas.to(sample.device)[t], sample)
        alpha_prod_t, alpha_prod_t_prev = _per_sample(ab[t], sample), _per_sample(ab[(t - 1).clamp(min=0)], sample)
        std_dev_t = torch.where(_per_sample(t, sample) > 1, beta_t.sqrt(), torch.zeros_like(beta_t))
        needs_noise = bool((t > 1).any())
    else:
        t = int(t)
        if t < 1:
            raise ValueError(f"ddpm_step goes from t to t - 1, so t must be >= 1, got {t}")
        beta_t, alpha_prod_t, alpha_prod_t_prev = schedule.betas[t], schedule.alphas_cumprod[t], schedule.alphas_cumprod[t - 1]
        std_dev_t, needs_noise = beta_t.sqrt(), t > 1
    if clip is None:
        mean = (sample - beta_t / (1 - alpha_prod_t).sqrt() * pred_epsilon) / (1 - beta_t).sqrt()
    else:
        pred_original_sample = (sample - (1 - alpha_prod_t).sqrt() * pred_epsilon) / alpha_prod_t.sqrt()
        pred_original_sample = clamp(pred_original_sample, -clip, clip, straight_through)
        # 1 - alpha_prod_t as (1 - alpha_prod_t_prev) + alpha_prod_t_prev * beta_t: no cancellation, and at
        # t = 1 exactly beta_1, so the last step returns the clipped estimate itself.
        one_minus_alpha_prod_t = (1 - alpha_prod_t_prev) + alpha_prod_t_prev * beta_t
        mean = (alpha_prod_t_prev.sqrt() * beta_t * pred_original_sample
                + (1 - beta_t).sqrt() * (1 - alpha_prod_t_prev) * sample) / one_minus_alpha_prod_t  # fmt: skip
    if not needs_noise:
        return mean
    if noise is None:
        raise ValueError(f"ddpm_step at t > 1 needs noise (t = {t})")
    return mean + std_dev_t * noise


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


def ddpm_sample(
    eps_fn: EpsFn,
    sample: torch.Tensor,
    start: int,
    schedule: NoiseSchedule,
    generator: torch.Generator | None = None,
    clip: float | torch.Tensor | None = None,
    straight_through: bool = False,
) -> torch.Tensor:
    """Ancestral partial denoising: ``sample`` is x_start; every step t = start, ..., 1 of
    :func:`ddpm_step`, fresh noise at each but the last.

    ``start = 0`` returns ``sample`` unchanged; ``clip`` bounds every x_0 estimate
    (``straight_through``: with an identity gradient, see :func:`ddim_step`).

    Examples:
        >>> from mdrc_rl.diffusion.schedules import make_schedule
        >>> sched, eps = make_schedule("paper", 100), lambda x, t: 0.1 * x
        >>> x = torch.randn(2, 12, 2, generator=torch.Generator().manual_seed(0))
        >>> torch.equal(ddpm_sample(eps, x, 0, sched), x)
        True
        >>> a = ddpm_sample(eps, x, 30, sched, torch.Generator().manual_seed(1))
        >>> torch.equal(a, ddpm_sample(eps, x, 30, sched, torch.Generator().manual_seed(1))), a.shape
        (True, torch.Size([2, 12, 2]))
    """
    batch = sample.shape[0]
    for t in range(int(start), 0, -1):
        pred_epsilon = eps_fn(sample, torch.full((batch,), t, dtype=torch.long, device=sample.device))
        noise = _randn(sample, generator) if t > 1 else None
        sample = ddpm_step(pred_epsilon, sample, t, schedule, noise, clip, straight_through)
    return sample


def ddpm_sample_per_sample(
    eps_fn: EpsFn,
    sample: torch.Tensor,
    starts: torch.Tensor,
    schedule: NoiseSchedule,
    generator: torch.Generator | None = None,
    clip: float | torch.Tensor | None = None,
    straight_through: bool = False,
) -> torch.Tensor:
    """:func:`ddpm_sample` with its own start step for every sample, in one batch.

    At iteration s sample i is at step ``starts[i] - s`` and moves while that is >= 1;
    once at 0 it is kept as it is. The noise of iteration s is drawn for the whole batch
    while any sample still needs some, so sample i gets the same updates and the same noise
    as in ``ddpm_sample(eps_fn, sample, starts[i], ...)`` with an equally seeded generator
    (up to batched arithmetic), and ``starts[i] = 0`` leaves it unchanged. ``clip`` may be
    a tensor broadcastable to ``sample`` (a bound per element).

    Examples:
        >>> from mdrc_rl.diffusion.schedules import make_schedule
        >>> sched, eps, seeded = make_schedule("paper", 100), lambda x, t: 0.1 * x, torch.Generator
        >>> x = torch.randn(3, 12, 2, generator=seeded().manual_seed(0))
        >>> out = ddpm_sample_per_sample(eps, x, torch.tensor([0, 3, 40]), sched, seeded().manual_seed(1))
        >>> torch.equal(out[0], x[0])
        True
        >>> [torch.allclose(out[i], ddpm_sample(eps, x, k, sched, seeded().manual_seed(1))[i]) for i, k in ((1, 3), (2, 40))]
        [True, True]
    """
    starts = torch.as_tensor(starts, dtype=torch.long, device=sample.device).reshape(-1)
    if starts.shape[0] != sample.shape[0]:
        raise ValueError(f"{starts.shape[0]} start steps for a batch of {sample.shape[0]}")
    if not starts.numel() or int(starts.max()) <= 0:
        return sample.clone()
    for s in range(int(starts.max())):
        t = starts - s
        moves = t >= 1
        safe_t = torch.where(moves, t, torch.ones_like(t))  # a kept sample takes a harmless t = 1 step, discarded
        pred_epsilon = eps_fn(sample, safe_t)
        noise = _randn(sample, generator) if bool((t > 1).any()) else None
        stepped = ddpm_step(pred_epsilon, sample, safe_t, schedule, noise, clip, straight_through)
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
    sampler: str = "ddim",
) -> torch.Tensor:
    """RePaint: inpaint the unknown entries of ``known`` (``mask`` 1 = known) from x_start.

    At every visited step the known entries are the known values forward-noised to that step
    (RePaint eq. 8a), the unknown ones come from the reverse step (eq. 8b), and
    ``prev = mask * prev_known + (1 - mask) * prev_unknown`` (eq. 8c). Each step is
    repeated ``resamples`` times, jumping back up with q(x_t | x_t_prev) in between, so
    the known context harmonises the unknown part. The result keeps the known values
    exactly. ``sampler="ddim"``: ``steps`` strided DDIM steps; ``"ddpm"``: RePaint as
    published, ancestral :func:`ddpm_step` over every step from ``start`` to 0, so the
    jump between resamples is one step (``steps`` and ``eta`` are then unused).

    Args:
        eps_fn: Conditioned noise predictor.
        known: (batch, ...) values, meaningful where ``mask`` is 1.
        mask: Same shape (or broadcastable), 1 where known.
        schedule: The noise schedule.
        start: Step to start from (T for pure inpainting).
        steps: Strided reverse steps from ``start`` to 0 (DDIM only).
        resamples: U, passes per step (1 = no resampling).
        eta: DDIM stochasticity of the reverse step (1 = DDPM-like, as RePaint).
        x_start: x_start; by default ``known`` forward-noised to ``start`` (unknown
            entries then start from whatever ``known`` holds there, e.g. a held value).
        generator: Random source.
        clip: Bound of every x_0 estimate (None: none).
        straight_through: Give the clip an identity gradient (BPDA, see :func:`ddim_step`).
        sampler: One of :data:`SAMPLERS`.

    Examples:
        >>> from mdrc_rl.diffusion.schedules import make_schedule
        >>> sched, eps = make_schedule("paper", 100), lambda x, t: torch.zeros_like(x)
        >>> known, mask = torch.ones(2, 12, 2), torch.zeros(2, 12, 2)
        >>> mask[:, :6] = 1
        >>> out = repaint(eps, known, mask, sched, 100, 10, generator=torch.Generator().manual_seed(0), sampler="ddpm")
        >>> torch.equal(out[:, :6], known[:, :6]), bool(out[:, 6:].isfinite().all())
        (True, True)
    """
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
    mask = mask.to(known.dtype).expand_as(known)
    ab = schedule.alphas_cumprod.to(known.device)
    times = strided_timesteps(start, steps) if sampler == "ddim" else list(range(max(int(start), 0), -1, -1))
    sample = x_start if x_start is not None else q_sample(known, ab[times[0]], _randn(known, generator))
    batch = known.shape[0]
    for t, t_prev in zip(times[:-1], times[1:], strict=True):
        for u in range(resamples):
            t_batch = torch.full((batch,), t, dtype=torch.long, device=known.device)
            prev_known = q_sample(known, ab[t_prev], _randn(known, generator)) if t_prev > 0 else known
            if sampler == "ddim":
                noise = _randn(known, generator) if eta > 0 else None
                prev_unknown = ddim_step(eps_fn(sample, t_batch), sample, ab[t], ab[t_prev], eta, noise, clip, straight_through)
            else:
                noise = _randn(known, generator) if t > 1 else None
                prev_unknown = ddpm_step(eps_fn(sample, t_batch), sample, t, schedule, noise, clip, straight_through)
            prev = mask * prev_known + (1 - mask) * prev_unknown
            if u < resamples - 1:
                sample = forward_jump(prev, ab[t_prev], ab[t], _randn(known, generator))
            else:
                sample = prev
    return mask * known + (1 - mask) * sample

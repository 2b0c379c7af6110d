"""Noise schedules: the paper's exponential one, linear and cosine; quantities derived once.

Notation (DDPM/DDIM): ``t`` in 0..T, ``t = 0`` is the clean sample. ``beta_t`` for
t = 1..T; ``alpha_t = 1 - beta_t``; ``alpha_prod_t = prod_{s<=t} alpha_s`` with
``alpha_prod_0 = 1``. Tensors indexed by ``t`` have length T + 1.

Examples:
    >>> s = make_schedule("paper")
    >>> round(float(s.betas[1]), 6), round(float(s.betas[100]), 4), round(float(s.alphas_cumprod[100]), 3)
    (0.0001, 0.0331, 0.096)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

#: The paper's constants: beta_t = exp(c - b / (t + a)).
PAPER_A, PAPER_B, PAPER_C = 3.0651, 24.552, -3.1702
SCHEDULES = ("paper", "linear", "cosine")


def paper_betas(steps: int = 100, a: float = PAPER_A, b: float = PAPER_B, c: float = PAPER_C) -> torch.Tensor:
    """beta_t = exp(c - b / (t + a)) for t = 1..T (float64)."""
    t = torch.arange(1, steps + 1, dtype=torch.float64)
    return torch.exp(c - b / (t + a))


def linear_betas(steps: int = 100, start: float = 1e-4, end: float = 0.02) -> torch.Tensor:
    """Betas evenly spaced from ``start`` to ``end`` (Ho et al., scaled to T steps)."""
    return torch.linspace(start, end, steps, dtype=torch.float64)


def cosine_betas(steps: int = 100, s: float = 0.008, max_beta: float = 0.999) -> torch.Tensor:
    """Betas of the cosine alpha-bar (Nichol & Dhariwal 2021), clipped at ``max_beta``."""
    t = torch.arange(steps + 1, dtype=torch.float64) / steps
    f = torch.cos((t + s) / (1 + s) * math.pi / 2) ** 2
    alpha_bar = f / f[0]
    return (1 - alpha_bar[1:] / alpha_bar[:-1]).clamp(max=max_beta)


@dataclass(frozen=True)
class NoiseSchedule:
    """A schedule and everything derived from it, indexed by t = 0..T (float32)."""

    name: str
    betas: torch.Tensor
    alphas_cumprod: torch.Tensor

    @property
    def steps(self) -> int:
        """T, the number of noising steps."""
        return self.betas.shape[0] - 1

    @property
    def sqrt_alphas_cumprod(self) -> torch.Tensor:
        return self.alphas_cumprod.sqrt()

    @property
    def sqrt_one_minus_alphas_cumprod(self) -> torch.Tensor:
        return (1 - self.alphas_cumprod).sqrt()

    def noise_to_signal(self) -> torch.Tensor:
        """sqrt((1 - alpha_prod_t) / alpha_prod_t): the noise std of ``x_t / sqrt(alpha_prod_t)``."""
        return ((1 - self.alphas_cumprod) / self.alphas_cumprod).sqrt()

    def to(self, device) -> NoiseSchedule:
        return NoiseSchedule(self.name, self.betas.to(device), self.alphas_cumprod.to(device))


def make_schedule(name: str = "paper", steps: int = 100) -> NoiseSchedule:
    """A named schedule of ``steps`` steps.

    Raises:
        ValueError: unknown name or steps < 1.
    """
    if int(steps) < 1:
        raise ValueError(f"a schedule needs at least one step, got {steps}")
    makers = {"paper": paper_betas, "linear": linear_betas, "cosine": cosine_betas}
    if name not in makers:
        raise ValueError(f"unknown schedule {name!r}; expected one of {SCHEDULES}")
    betas = makers[name](int(steps))
    alphas_cumprod = torch.cat([torch.ones(1, dtype=torch.float64), torch.cumprod(1 - betas, 0)])
    betas = torch.cat([torch.zeros(1, dtype=torch.float64), betas])
    return NoiseSchedule(name, betas.float(), alphas_cumprod.float())


def step_for_noise_level(sigma: torch.Tensor | float, schedule: NoiseSchedule) -> torch.Tensor:
    """The step k whose noise-to-signal ratio is closest to ``sigma`` (per element).

    An observation ``s = x0 + sigma * n`` scaled by ``sqrt(alpha_prod_k)`` is distributed as
    ``x_k`` when ``sigma = sqrt((1 - alpha_prod_k) / alpha_prod_k)``; partial denoising
    starts there. Levels beyond the schedule's last step give T.

    Examples:
        >>> s = make_schedule("paper")
        >>> int(step_for_noise_level(0.0, s)), int(step_for_noise_level(float(s.noise_to_signal()[40]), s))
        (0, 40)
    """
    ratio = schedule.noise_to_signal()
    sigma = torch.as_tensor(sigma, dtype=ratio.dtype)
    return (ratio - sigma.unsqueeze(-1)).abs().argmin(-1)

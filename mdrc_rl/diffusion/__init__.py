"""The diffusion model of MDRC, in pure torch (no TorchRL): schedules, the conditional
denoiser, the non-Markovian loss and the samplers (DDIM, DDPM, partial denoising, RePaint).

Examples:
    >>> import torch
    >>> from mdrc_rl.diffusion import make_schedule, ddim_sample
    >>> x = torch.randn(3, 12, 2)
    >>> torch.equal(ddim_sample(lambda x, t: torch.zeros_like(x), x, 0, make_schedule(), steps=5), x)
    True
"""

from mdrc_rl.diffusion.denoiser import ConditionalDenoiser, timestep_embedding
from mdrc_rl.diffusion.losses import non_markovian_loss
from mdrc_rl.diffusion.noise_level import estimate_noise_level
from mdrc_rl.diffusion.samplers import (
    SAMPLERS,
    ddim_sample,
    ddim_sample_per_sample,
    ddim_step,
    ddpm_sample,
    ddpm_sample_per_sample,
    ddpm_step,
    forward_jump,
    q_sample,
    repaint,
    strided_timesteps,
)
from mdrc_rl.diffusion.schedules import (
    SCHEDULES,
    NoiseSchedule,
    make_schedule,
    step_for_noise_level,
)

__all__ = [
    "SAMPLERS",
    "SCHEDULES",
    "ConditionalDenoiser",
    "NoiseSchedule",
    "ddim_sample",
    "ddim_sample_per_sample",
    "ddim_step",
    "ddpm_sample",
    "ddpm_sample_per_sample",
    "ddpm_step",
    "estimate_noise_level",
    "forward_jump",
    "make_schedule",
    "non_markovian_loss",
    "q_sample",
    "repaint",
    "step_for_noise_level",
    "strided_timesteps",
    "timestep_embedding",
]

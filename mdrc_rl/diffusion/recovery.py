"""``DiffusionRecovery``: the trained denoiser, its schedule and its data scaling, with the
two recovery procedures of MDRC in sensor units (pure torch; the TorchRL transform wraps it).

- :meth:`denoise`: partial denoising. The observation, scaled, is taken as x_k, k chosen
  from the noise std (given, or estimated from the last recovered state), then S strided
  DDIM steps run to x_0.
- :meth:`inpaint`: RePaint for untrusted channels (sensor mask False), the trusted ones
  known, starting from the last recovered state noised to step T.

Scaling: each feature is centred on its training mean and every feature divided by one
common scale, so noise of equal size on every sensor stays equal after scaling and the
noise std maps to a single step k. Features that count vehicles are clipped at 0.

Examples:
    >>> import torch
    >>> model = DiffusionRecovery(ConditionalDenoiser(n_features=2), features=("pressure", "running"))
    >>> obs, hist = torch.rand(6, 12, 2) * 5, torch.rand(6, 4, 12, 2) * 5
    >>> out = model.denoise(obs, hist, torch.zeros(6, 8), noise_std=2.0)
    >>> out.shape, bool((out[..., 1] >= 0).all())
    (torch.Size([6, 12, 2]), True)
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from mdrc_rl.diffusion.denoiser import ConditionalDenoiser
from mdrc_rl.diffusion.noise_level import estimate_noise_level
from mdrc_rl.diffusion.samplers import ddim_sample, q_sample, repaint
from mdrc_rl.diffusion.schedules import make_schedule, step_for_noise_level

#: Features that count vehicles: never negative.
COUNT_FEATURES = ("running", "queue", "count", "outgoing_queue")


class DiffusionRecovery(nn.Module):
    """Denoiser + schedule + scaling.

    Args:
        denoiser: The conditional noise predictor.
        features: Names of the F features (for the non-negativity of counts).
        schedule: Schedule name (``paper``, ``linear``, ``cosine``).
        diffusion_steps: T.
        feature_mean: (F,) training mean per feature.
        scale: Common scale of all features.
        clean_change_ms: Mean square of the scaled clean change between decisions (for
            the noise-level estimate).
        sample_clip: Bound of the sampler's x_0 estimates in scaled units (the trainer sets
            1.5 x the largest scaled training value). Without it, an x_0 estimate from a
            step near T on an unseen city can run away and, fed back as history, grow
            without bound (measured: hangzhou_1 under Gaussian 4.0 before the bound).
    """

    def __init__(
        self,
        denoiser: ConditionalDenoiser,
        features: Sequence[str],
        schedule: str = "paper",
        diffusion_steps: int = 100,
        feature_mean: torch.Tensor | None = None,
        scale: float = 1.0,
        clean_change_ms: float = 0.0,
        sample_clip: float = float("inf"),
    ) -> None:
        super().__init__()
        self.denoiser = denoiser
        self.features = tuple(features)
        if len(self.features) != denoiser.n_features:
            raise ValueError(f"{len(self.features)} feature names for a denoiser of {denoiser.n_features} features")
        self.schedule_name, self.diffusion_steps = schedule, int(diffusion_steps)
        self.schedule = make_schedule(schedule, diffusion_steps)
        mean = torch.zeros(len(self.features)) if feature_mean is None else torch.as_tensor(feature_mean, dtype=torch.float32)
        self.register_buffer("feature_mean", mean.reshape(len(self.features)))
        self.register_buffer("scale", torch.tensor(float(scale)))
        self.register_buffer("clean_change_ms", torch.tensor(float(clean_change_ms)))
        self.register_buffer("sample_clip", torch.tensor(float(sample_clip)))
        self.register_buffer("counts", torch.tensor([f in COUNT_FEATURES for f in self.features]))

    @property
    def history(self) -> int:
        return self.denoiser.history

    # ------------------------------------------------------------------ scaling
    def to_model(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.feature_mean) / self.scale

    def from_model(self, z: torch.Tensor) -> torch.Tensor:
        x = z * self.scale + self.feature_mean
        return torch.where(self.counts, x.clamp(min=0.0), x)

    def _eps_fn(self, history, phase, valid):
        context = self.denoiser.condition(history, phase, valid)  # once for all sampler steps

        def eps(x_t, t):
            return self.denoiser.forward_conditioned(x_t, t, context)

        return eps

    def noise_step(self, noise_std: torch.Tensor | float) -> int:
        """The start step k for noise of this std (sensor units)."""
        sigma = torch.as_tensor(noise_std, dtype=torch.float32) / self.scale
        return int(step_for_noise_level(sigma, self.schedule))

    def estimate_noise_std(self, observation, history, valid=None) -> torch.Tensor:
        """Per-sample noise std (sensor units) from the change since the last recovered state."""
        z, last = self.to_model(observation), self.to_model(history[:, -1])
        return estimate_noise_level(z, last, float(self.clean_change_ms), valid) * self.scale

    # ------------------------------------------------------------------ recovery
    @torch.no_grad()
    def denoise(
        self,
        observation: torch.Tensor,
        history: torch.Tensor,
        phase: torch.Tensor,
        valid: torch.Tensor | None = None,
        noise_std: float | None = None,
        steps: int = 4,
        eta: float = 0.0,
        ensemble: int = 1,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Partial DDIM denoising of (B, 12, F) observations given (B, H, 12, F) histories.

        ``noise_std`` None: estimated (one k for the batch, from the mean estimate).
        ``ensemble`` > 1 averages that many samples (meaningful with eta > 0), batched.
        """
        if noise_std is None:
            noise_std = float(self.estimate_noise_std(observation, history, valid).mean())
        k = self.noise_step(noise_std)
        if k == 0:
            return observation.clone()
        z, hist = self.to_model(observation), self.to_model(history)
        if valid is not None:
            mask = valid.to(z.dtype).unsqueeze(-1)
            z, hist = z * mask, hist * mask.unsqueeze(1)
        z, hist, phase, valid_e = _repeat(ensemble, z, hist, phase, valid)
        a = self.schedule.alphas_cumprod[k].to(z.device)
        out = ddim_sample(self._eps_fn(hist, phase, valid_e), a.sqrt() * z, k, self.schedule, steps, eta, generator, self._clip())
        if ensemble > 1:
            out = out.view(ensemble, -1, *out.shape[1:]).mean(0)
        return self._keep_missing_zero(self.from_model(out), valid)

    @torch.no_grad()
    def inpaint(
        self,
        observation: torch.Tensor,
        trusted: torch.Tensor,
        history: torch.Tensor,
        phase: torch.Tensor,
        valid: torch.Tensor | None = None,
        steps: int = 10,
        resamples: int = 2,
        eta: float = 1.0,
        ensemble: int = 1,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """RePaint the untrusted channels (``trusted`` (B, 12) False) of (B, 12, F) observations."""
        z, hist = self.to_model(observation), self.to_model(history)
        known_mask = trusted.to(z.dtype).unsqueeze(-1)
        if valid is not None:
            vmask = valid.to(z.dtype).unsqueeze(-1)
            hist = hist * vmask.unsqueeze(1)
            known_mask = torch.maximum(known_mask, 1 - vmask)  # missing channels are known zeros
            z = z * vmask
        fill = known_mask * z + (1 - known_mask) * hist[:, -1]
        z, hist, phase, valid_e, known_mask, fill = _repeat(ensemble, z, hist, phase, valid, known_mask, fill)
        T = self.schedule.steps
        noise = torch.randn(fill.shape, generator=generator).to(fill.device)
        x_start = q_sample(fill, self.schedule.alphas_cumprod[T], noise)
        out = repaint(self._eps_fn(hist, phase, valid_e), z, known_mask, self.schedule, T, steps, resamples, eta, x_start, generator, self._clip())
        if ensemble > 1:
            out = out.view(ensemble, -1, *out.shape[1:]).mean(0)
        recovered = self._keep_missing_zero(self.from_model(out), valid)
        keep = trusted.unsqueeze(-1)
        return torch.where(keep, observation, recovered)

    def _clip(self) -> float | None:
        bound = float(self.sample_clip)
        return None if bound == float("inf") else bound

    @staticmethod
    def _keep_missing_zero(x, valid):
        return x if valid is None else x * valid.to(x.dtype).unsqueeze(-1)

    def config(self) -> dict:
        """What a checkpoint needs to rebuild this model (besides the weights)."""
        d = self.denoiser
        return {
            "features": list(self.features),
            "schedule": self.schedule_name,
            "diffusion_steps": self.diffusion_steps,
            "denoiser": {
                "n_features": d.n_features, "history": d.history, "n_phases": d.n_phases,
                "embed_dim": d.embed_dim, "hidden_dim": d.head[0].out_features,
                "attention_dim": d.to_query.out_features, "heads": d.heads,
            },
        }  # fmt: skip


def _repeat(n: int, *tensors):
    """Repeat each tensor ``n`` times along the batch dim (ensemble), None passes through."""
    if n < 1:
        raise ValueError(f"ensemble must be >= 1, got {n}")
    if n == 1:
        return tensors
    return tuple(None if t is None else t.repeat(n, *([1] * (t.dim() - 1))) for t in tensors)

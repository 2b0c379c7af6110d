"""``DiffusionRecovery``: the trained denoiser, its schedule and its data scaling, with the
two recovery procedures of MDRC in sensor units (pure torch; the TorchRL transform wraps it).

- :meth:`denoise`: partial denoising. The observation, scaled, is taken as x_k, k chosen
  from the noise std (given, or estimated from the last recovered state) or fixed, then S
  strided DDIM steps (or every ancestral DDPM step) run to x_0.
- :meth:`inpaint`: RePaint for untrusted channels (sensor mask False), the trusted ones
  known, starting from the last recovered state noised to step T.

``sampler`` (one of :data:`SAMPLERS`) picks the reverse process of both: ``"ddim"``, MDRC's
strided DDIM, or ``"ddpm"``, ancestral DDPM over every step (the baselines' sampler).

Both run without autograd by default; ``differentiable=True`` runs them with gradients and
BPDA through their clamps, for white-box attackers (the same values either way).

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

import contextlib
import operator
from collections.abc import Sequence

import torch
from torch import nn

from mdrc_rl.configs.groups import BOUNDS
from mdrc_rl.diffusion.denoiser import ConditionalDenoiser
from mdrc_rl.diffusion.noise_level import robust_noise_level
from mdrc_rl.diffusion.samplers import (
    SAMPLERS,
    ddim_sample,
    ddim_sample_per_sample,
    ddpm_sample,
    ddpm_sample_per_sample,
    q_sample,
    repaint,
)
from mdrc_rl.diffusion.schedules import make_schedule, step_for_noise_level
from mdrc_rl.diffusion.straight_through import clamp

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

    def from_model(self, z: torch.Tensor, straight_through: bool = False) -> torch.Tensor:
        """Back to sensor units, counts cut at 0 (``straight_through``: with an identity gradient)."""
        x = z * self.scale + self.feature_mean
        return torch.where(self.counts, clamp(x, 0.0, None, straight_through), x)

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
        """Per-sample noise std (B,) in sensor units, from the change since the last recovered state.

        The robust estimate of :func:`~mdrc_rl.diffusion.noise_level.robust_noise_level`:
        median absolute change over the sample's existing channels, finite by construction.
        """
        return robust_noise_level(observation, history[:, -1], valid)

    @property
    def reach(self) -> float:
        """The largest noise std (sensor units) the schedule can start from: its step T's level."""
        return float(self.schedule.noise_to_signal()[-1]) * float(self.scale)

    def start_steps(self, noise_std: torch.Tensor, quiet: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-sample start steps (B,) for noise stds (B,) in sensor units, and which were capped at T.

        A std at or below ``quiet`` gets step 0 (left as received); a std beyond :attr:`reach`
        gets T, and is reported as capped.
        """
        sigma = torch.nan_to_num(torch.as_tensor(noise_std, dtype=torch.float32).reshape(-1), nan=0.0)
        steps = step_for_noise_level(sigma / self.scale, self.schedule)
        steps = torch.where(sigma > float(quiet), steps, torch.zeros_like(steps))
        return steps, sigma > self.reach

    # ------------------------------------------------------------------ recovery
    def denoise(
        self,
        observation: torch.Tensor,
        history: torch.Tensor,
        phase: torch.Tensor,
        valid: torch.Tensor | None = None,
        noise_std: float | torch.Tensor | None = None,
        steps: int = 4,
        eta: float = 0.0,
        ensemble: int = 1,
        generator: torch.Generator | None = None,
        quiet: float = 0.0,
        bound: str = "training",
        differentiable: bool = False,
        sampler: str = "ddim",
        start_step: int | None = None,
    ) -> torch.Tensor:
        """Partial denoising of (B, 12, F) observations given (B, H, 12, F) histories.

        ``noise_std``: a number (one start step for the batch: the oracle setting), a (B,)
        tensor (one per sample), or None: estimated per sample with :meth:`estimate_noise_std`.
        Per-sample levels at or below ``quiet`` (sensor units) are left as received. The
        start steps and which were capped at T are kept in ``last_steps`` / ``last_capped``.
        ``bound``: ``"training"`` bounds every x_0 estimate at ``sample_clip`` (1.5 x the
        largest training value); ``"observation"`` lifts each element's bound to its own
        received magnitude plus 3 noise stds, so a state beyond the training range (a jam)
        is not cut to it. ``ensemble`` > 1 averages that many samples (meaningful with
        eta > 0 or DDPM: each copy draws its own noise), batched. ``differentiable``: run
        with autograd (as the caller's grad mode says) and BPDA through the clamps
        (:mod:`~mdrc_rl.diffusion.straight_through`), for an attacker's gradients; the
        values are those of the default, no-grad run.

        ``sampler``: ``"ddim"`` runs ``steps`` strided DDIM steps of stochasticity ``eta``;
        ``"ddpm"`` every ancestral step from k to 1 (``steps`` and ``eta`` unused).
        ``start_step``: a fixed k for the whole batch (clamped to [0, T]), e.g. RobustLight's
        depth rule; ``noise_std`` and ``quiet`` are then unused, ``last_capped`` is all
        False, and the ``"observation"`` bound takes the noise std step k stands for.
        """
        if bound not in BOUNDS:
            raise ValueError(f"bound must be one of {BOUNDS}, got {bound!r}")
        _check_sampler(sampler)
        start_step = _check_start_step(start_step)
        with _grad_mode(differentiable):
            return self._denoise(observation, history, phase, valid, noise_std, steps, eta, ensemble, generator, quiet,
                                 bound, differentiable, sampler, start_step)  # fmt: skip

    def _denoise(self, observation, history, phase, valid, noise_std, steps, eta, ensemble, generator, quiet, bound,
                 straight_through: bool, sampler: str = "ddim", start_step: int | None = None) -> torch.Tensor:  # fmt: skip
        per_sample = start_step is None and (noise_std is None or (torch.is_tensor(noise_std) and noise_std.dim() > 0))
        if start_step is not None:
            k0 = min(start_step, self.schedule.steps)
            k = torch.full((observation.shape[0],), k0, dtype=torch.long)
            capped = torch.zeros(observation.shape[0], dtype=torch.bool)
            sigma = torch.full((observation.shape[0],), float(self.schedule.noise_to_signal()[k0]) * float(self.scale))
        elif per_sample:
            sigma = self.estimate_noise_std(observation, history, valid) if noise_std is None else noise_std
            sigma = torch.nan_to_num(sigma.to(torch.float32).reshape(-1), nan=0.0).expand(observation.shape[0])
            k, capped = self.start_steps(sigma, quiet)
        else:
            k0 = self.noise_step(noise_std)
            k = torch.full((observation.shape[0],), k0, dtype=torch.long)
            capped = torch.full((observation.shape[0],), float(noise_std) > self.reach)
            sigma = torch.full((observation.shape[0],), float(noise_std))
        self.last_steps, self.last_capped = k, capped
        if not k.numel() or int(k.max()) == 0:
            return observation.clone()
        z, hist = self.to_model(observation), self.to_model(history)
        if valid is not None:
            mask = valid.bool().unsqueeze(-1)
            z, hist = torch.where(mask, z, 0.0), torch.where(mask.unsqueeze(1), hist, 0.0)
        clip = self._clip()
        if bound == "observation" and clip is not None:
            lift = z.detach().abs() + 3.0 * (sigma / self.scale).view(-1, *([1] * (z.dim() - 1)))
            clip = torch.maximum(lift, torch.full_like(lift, clip))
        z, hist, phase, valid_e = _repeat(ensemble, z, hist, phase, valid)
        if torch.is_tensor(clip):
            clip = _repeat(ensemble, clip)[0]
        eps_fn = self._eps_fn(hist, phase, valid_e)
        if per_sample:
            starts = k.repeat(ensemble)
            a = self.schedule.alphas_cumprod.to(z.device)[starts].view(-1, *([1] * (z.dim() - 1)))
            if sampler == "ddpm":
                out = ddpm_sample_per_sample(eps_fn, a.sqrt() * z, starts, self.schedule, generator, clip, straight_through)
            else:
                out = ddim_sample_per_sample(eps_fn, a.sqrt() * z, starts, self.schedule, steps, eta, generator, clip,
                                             straight_through)  # fmt: skip
        else:
            a = self.schedule.alphas_cumprod[int(k[0])].to(z.device)
            if sampler == "ddpm":
                out = ddpm_sample(eps_fn, a.sqrt() * z, int(k[0]), self.schedule, generator, clip, straight_through)
            else:
                out = ddim_sample(eps_fn, a.sqrt() * z, int(k[0]), self.schedule, steps, eta, generator, clip,
                                  straight_through)  # fmt: skip
        if ensemble > 1:
            out = out.view(ensemble, -1, *out.shape[1:]).mean(0)
        out = self._keep_missing_zero(self.from_model(out, straight_through), valid)
        if per_sample:  # a sample left at step 0 is what was received, as on the one-level path
            out = torch.where((k == 0).view(-1, *([1] * (out.dim() - 1))), observation, out)
        return out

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
        differentiable: bool = False,
        sampler: str = "ddim",
    ) -> torch.Tensor:
        """RePaint the untrusted channels (``trusted`` (B, 12) False) of (B, 12, F) observations.

        ``trusted`` may also be (B, 12, F), one flag per feature: a source that measures some
        features of a channel and not others (a real controller log counts vehicles but has no
        ``pressure``) has the others inpainted beside the failed channels.

        ``differentiable``: as in :meth:`denoise` (gradients reach the unknown channels
        through the trusted ones they are conditioned on). ``sampler``: ``"ddim"``, ``steps``
        strided steps from T; ``"ddpm"``, every ancestral step from T (``steps`` and ``eta``
        unused), see :func:`~mdrc_rl.diffusion.samplers.repaint`.
        """
        _check_sampler(sampler)
        with _grad_mode(differentiable):
            return self._inpaint(observation, trusted, history, phase, valid, steps, resamples, eta, ensemble, generator,
                                 differentiable, sampler)  # fmt: skip

    def _inpaint(self, observation, trusted, history, phase, valid, steps, resamples, eta, ensemble, generator,
                 straight_through: bool, sampler: str = "ddim") -> torch.Tensor:  # fmt: skip
        z, hist = self.to_model(observation), self.to_model(history)
        if trusted.shape not in (observation.shape[:2], observation.shape):
            raise ValueError(f"trusted must be (B, 12) or (B, 12, F) like the observation {tuple(observation.shape)}, "
                             f"got {tuple(trusted.shape)}")
        known = trusted.bool() if trusted.dim() == 3 else trusted.bool().unsqueeze(-1)
        if valid is not None:
            vmask = valid.bool().unsqueeze(-1)
            hist = torch.where(vmask.unsqueeze(1), hist, 0.0)
            known = known | ~vmask  # missing channels are known zeros
            z = torch.where(vmask, z, 0.0)
        # Unknown entries hold the last state, so an untrusted reading (even NaN) never enters.
        z = fill = torch.where(known, z, hist[:, -1])
        known_mask = known.to(z.dtype)
        z, hist, phase, valid_e, known_mask, fill = _repeat(ensemble, z, hist, phase, valid, known_mask, fill)
        T = self.schedule.steps
        noise = torch.randn(fill.shape, generator=generator).to(fill.device)
        x_start = q_sample(fill, self.schedule.alphas_cumprod[T], noise)
        out = repaint(self._eps_fn(hist, phase, valid_e), z, known_mask, self.schedule, T, steps, resamples, eta, x_start, generator,
                      self._clip(), straight_through, sampler)  # fmt: skip
        if ensemble > 1:
            out = out.view(ensemble, -1, *out.shape[1:]).mean(0)
        recovered = self._keep_missing_zero(self.from_model(out, straight_through), valid)
        keep = trusted.bool() if trusted.dim() == 3 else trusted.bool().unsqueeze(-1)
        keep = keep if valid is None else keep & valid.bool().unsqueeze(-1)
        return torch.where(keep, observation, recovered)

    def _clip(self) -> float | None:
        bound = float(self.sample_clip)
        return None if bound == float("inf") else bound

    @staticmethod
    def _keep_missing_zero(x, valid):
        return x if valid is None else torch.where(valid.bool().unsqueeze(-1), x, 0.0)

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


def _check_sampler(sampler: str) -> None:
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")


def _check_start_step(start_step) -> int | None:
    """None, or an integer step, a negative one taken as 0 (clamping to T is the model's)."""
    if start_step is None:
        return None
    try:
        if isinstance(start_step, bool):
            raise TypeError
        value = operator.index(start_step)
    except TypeError:
        raise ValueError(f"start_step must be None or an integer step >= 0, got {start_step!r}") from None
    return max(value, 0)


def _grad_mode(differentiable: bool):
    """No autograd unless ``differentiable`` (then the caller's grad mode applies)."""
    return contextlib.nullcontext() if differentiable else torch.no_grad()


def _repeat(n: int, *tensors):
    """Repeat each tensor ``n`` times along the batch dim (ensemble), None passes through."""
    if n < 1:
        raise ValueError(f"ensemble must be >= 1, got {n}")
    if n == 1:
        return tensors
    return tuple(None if t is None else t.repeat(n, *([1] * (t.dim() - 1))) for t in tensors)

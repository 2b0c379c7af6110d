"""``MDRCRecovery``: the diffusion state recovery as a TorchRL transform, in front of the controller.

It reads the (possibly corrupted) observation, the sensor-health mask and the phase in
force (the previous action), recovers the sensor values and writes them back to
``("agents", "observation")``, where the controller reads them. What arrived is kept
under ``("agents", "observation_received")``; the phase bits are never changed.

History. Each intersection's last H recovered states live in a FIFO that a reset clears.
Warm start: at the first decision of an episode there is no recovered state yet, so the
history is H copies of the received observation (untrusted channels at 0). The history a
step was conditioned on is written to ``("agents", "recovery_history")``, so transitions
in a replay buffer carry it and ``forward`` can recover them later.

Stateful and stateless use. Inside a ``TransformedEnv`` (reset and step) the FIFO is
updated. Called directly (``recovery(td)``: replay-buffer samples, or a
``TensorDictSequential(recovery, controller)`` policy that an attacker queries with
candidate states) it never changes the FIFO: it reads the history from the TensorDict
if present, else from the FIFO, broadcast over any leading batch dims.

Modes. ``"denoise"``: partial DDIM on every step. ``"inpaint"``: RePaint of untrusted
channels only. ``"both"``: denoise, then inpaint. ``"auto"`` (default): inpaint where
channels are untrusted and denoise unless ``noise_std`` is 0. ``when="flagged"`` recovers
only the intersections whose mask flags a channel and passes the others through.

Layout. The observation must have as many features as the model was trained on (checked on
every call). Inside an env that names its features (``env.features``: TrafficSignalEnv,
MockSignalEnv) a reset also checks the names, so a model trained on other features with
the same count is refused; a direct call (``recovery(td)``) sees only the tensor and can
check the count, not the names: load with ``load_recovery(path, features=...)`` there.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded

from mdrc_rl import keys
from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.transforms.attacks.base import make_generator
from mdrc_rl.transforms.state_transform import StatefulStateTransform, fits

MODES = ("auto", "denoise", "inpaint", "both")
WHEN = ("always", "flagged")


class MDRCRecovery(StatefulStateTransform):
    """Recover the sensor state with a trained :class:`DiffusionRecovery` model.

    Args:
        model: The recovery model (see :func:`mdrc_rl.transforms.load_recovery`).
        mode: ``auto``, ``denoise``, ``inpaint`` or ``both``.
        noise_std: Std of the noise in sensor units if known (e.g. the attack scale for
            Gaussian noise, scale / sqrt(3) for uniform); None estimates it every step.
        steps: S, strided DDIM steps of the partial denoising.
        repaint_steps: Strided reverse steps of RePaint (from T).
        resamples: RePaint's U.
        eta: DDIM stochasticity when denoising (0: deterministic).
        repaint_eta: Stochasticity of RePaint's reverse steps.
        ensemble: Samples averaged per recovery (batched).
        when: ``always`` or ``flagged``.
        seed: Seed of the sampler's noise.

    Raises:
        ValueError: on reset inside an env that observes other features than the model's
            (see the module docstring), or an observation with another feature count.
    """

    reads = (keys.OBSERVATION, keys.SENSOR_MASK, keys.VALID, keys.PHASE, keys.RECOVERY_HISTORY)
    writes = (keys.OBSERVATION, keys.OBSERVATION_RECEIVED, keys.RECOVERY_HISTORY)

    def __init__(
        self,
        model: DiffusionRecovery,
        mode: str = "auto",
        noise_std: float | None = None,
        steps: int = 4,
        repaint_steps: int = 10,
        resamples: int = 2,
        eta: float = 0.0,
        repaint_eta: float = 1.0,
        ensemble: int = 1,
        when: str = "always",
        seed: int | None = 0,
    ) -> None:
        super().__init__()
        if not isinstance(model, DiffusionRecovery):
            raise TypeError(f"model must be a DiffusionRecovery, got {type(model).__name__}")
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; expected one of {MODES}")
        if when not in WHEN:
            raise ValueError(f"when must be one of {WHEN}, got {when!r}")
        if noise_std is not None and not float(noise_std) >= 0:
            raise ValueError(f"noise_std must be >= 0 or None, got {noise_std}")
        self.model = model
        self.mode, self.when = mode, when
        self.noise_std = None if noise_std is None else float(noise_std)
        self.steps, self.repaint_steps, self.resamples = int(steps), int(repaint_steps), int(resamples)
        self.eta, self.repaint_eta, self.ensemble = float(eta), float(repaint_eta), int(ensemble)
        self.generator = make_generator(seed)

    def required_features(self) -> tuple[str, ...]:
        return tuple(self.model.features)

    # ------------------------------------------------------------------ state
    @property
    def _fifo(self) -> torch.Tensor | None:
        """The last H recovered states per intersection, (*env batch, N, H, 12, F)."""
        return None if self._episode is None else self._episode["fifo"]

    @_fifo.setter
    def _fifo(self, fifo: torch.Tensor | None) -> None:
        self._episode = None if fifo is None else {"fifo": fifo}

    def _history(self, td, received, trusted) -> torch.Tensor:
        stored = td.get(keys.RECOVERY_HISTORY, None)
        if stored is not None:
            return stored
        H = self.model.history
        lead = received.shape[:-2]  # (..., N)
        fifo = self._fifo
        if fifo is not None and fits(fifo.shape[:-3], lead):
            return fifo.expand(*lead, *fifo.shape[-3:])
        warm = received * trusted.unsqueeze(-1)
        return warm.unsqueeze(-3).expand(*lead, H, *received.shape[-2:]).clone()

    # ------------------------------------------------------------------ recovery
    def recover(self, td: TensorDictBase, update: bool) -> TensorDictBase:
        received = td.get(keys.OBSERVATION)
        batch = received.shape[:-2]  # (..., N)
        mask = td.get(keys.SENSOR_MASK, None)
        trusted = torch.ones_like(received[..., 0], dtype=torch.bool) if mask is None else mask.bool()
        valid = td.get(keys.VALID, None)
        valid = torch.ones_like(trusted) if valid is None else valid.bool()
        phase = td.get(keys.PHASE)
        history = self._history(td, received, trusted)

        flat = lambda x: x.reshape(-1, *x.shape[len(batch) :])  # noqa: E731 - (..., N, *) -> (M, *)
        obs_f, hist_f, trusted_f, valid_f = flat(received), flat(history), flat(trusted), flat(valid)
        phase_f = flat(phase)
        untrusted = ~trusted_f & valid_f
        out = obs_f
        if self.mode in ("denoise", "both") or (self.mode == "auto" and self.noise_std != 0.0):
            out = self.model.denoise(out, hist_f, phase_f, valid_f, self.noise_std, self.steps, self.eta, self.ensemble, self.generator)
        if self.mode in ("inpaint", "both", "auto") and bool(untrusted.any()):
            out = self.model.inpaint(out, ~untrusted, hist_f, phase_f, valid_f, self.repaint_steps, self.resamples, self.repaint_eta, self.ensemble, self.generator)
        if self.when == "flagged":
            flagged = untrusted.any(-1).view(-1, 1, 1)
            out = torch.where(flagged, out, obs_f)
        recovered = out.reshape(received.shape)
        td.set(keys.OBSERVATION_RECEIVED, received)
        td.set(keys.RECOVERY_HISTORY, history)
        td.set(keys.OBSERVATION, recovered)
        if update:
            self._fifo = torch.cat([history[..., 1:, :, :], recovered.unsqueeze(-3)], dim=-3).detach()
        return td

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        obs = observation_spec[keys.OBSERVATION]
        n, c, f = obs.shape[-3:]
        observation_spec[keys.OBSERVATION_RECEIVED] = obs.clone()
        observation_spec[keys.RECOVERY_HISTORY] = Unbounded((*obs.shape[:-3], n, self.model.history, c, f), dtype=obs.dtype)
        return observation_spec

    def __repr__(self) -> str:
        return f"MDRCRecovery(mode={self.mode!r}, noise_std={self.noise_std}, steps={self.steps}, when={self.when!r})"

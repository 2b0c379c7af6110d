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

Differentiable queries. With ``differentiable`` True, direct calls run the sampler with
autograd and BPDA through its clamps (:meth:`~mdrc_rl.diffusion.recovery.DiffusionRecovery.denoise`),
drawing the sampler's noise from ``query_generator`` when one is set (the attacker's, so the
defense's own random stream is left alone): a white-box attacker
(:class:`~mdrc_rl.transforms.attacks.WhiteBoxPGDAttack`) switches it on while it queries,
with :func:`~mdrc_rl.transforms.attacks.differentiable_defense`. Calls inside an env never
are differentiable, and no call of either kind changes the FIFO but the env's own.

Modes. ``"denoise"``: partial DDIM (or, with ``sampler="ddpm"``, ancestral DDPM) on every
step. ``"inpaint"``: RePaint of untrusted channels only. ``"both"``: denoise, then inpaint. ``"auto"`` (default): inpaint where
channels are untrusted and denoise unless ``noise_std`` is 0. ``when="flagged"`` recovers
only the intersections whose mask flags a channel and passes the others through.

Non-finite readings. A channel with a NaN or infinite reading is treated as a failed sensor
for that decision (untrusted, its non-finite values read 0, the zeros kept under
``observation_received``), and an output value that is not finite falls back to what was
received, so nothing non-finite enters the history or reaches the controller. In front of
the recovery, :class:`~mdrc_rl.transforms.SensorSanityCheck` does the same for every
physically impossible reading and counts them.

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
from mdrc_rl.diffusion.recovery import BOUNDS, SAMPLERS, DiffusionRecovery
from mdrc_rl.diffusion.straight_through import clamp
from mdrc_rl.transforms.attacks.base import make_generator
from mdrc_rl.transforms.state_transform import StatefulStateTransform, fits

MODES = ("auto", "denoise", "inpaint", "both")
WHEN = ("always", "flagged")
#: How the history starts at an episode's first decision: H copies of what was received, or
#: an empty network (all zeros: every bundled scenario starts with no vehicle).
WARM_STARTS = ("received", "empty")
#: What becomes of a channel the consistency check flags (``inconsistent``).
INCONSISTENT = ("boxed", "dropped")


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
        quiet: Blind operation (``noise_std=None``): an intersection whose estimated noise
            std (sensor units) is at most this is left as received (clean traffic's
            estimates stay below 1.5 on the bundled cities, ``docs/results/blind.md``).
        noise_window: Blind operation: decisions (this one included) whose per-intersection
            estimates are pooled, as the root mean square, into the level used. Direct calls
            read the window an env run left, never change it.
        bound: ``training`` or ``observation``: how the sampler bounds its x_0 estimates
            (:meth:`~mdrc_rl.diffusion.recovery.DiffusionRecovery.denoise`).
        stuck_zero: A consistency check for failures the detector missed: a trusted channel
            whose every feature reads exactly 0 while its last recovered state held at least
            this much (sensor units, largest feature) is treated as failed for the decision and
            inpainted. 0: off.
        consistency: Hardening: a trusted channel whose reading differs from the model's
            forecast (RePaint of every channel from the recovered history and the phase) by
            more than this (sensor units, largest feature) is treated as failed for the
            decision and inpainted. 0: off.
        inconsistent: What becomes of a channel the ``consistency`` check flags: ``boxed``
            (inpainted, then held within ``trust_radius`` of its reading like any delivered
            channel) or ``dropped`` (inpainted and not held to its reading: a failed sensor's).
            A box around a reading the attacker set keeps the recovered error on the attack's
            side (docs/hardening.md, "The phase-aware pattern"); dropping it does not.
        consistency_share: With ``consistency``: an intersection where at least this share of
            its existing channels is flagged is taken as failed as a whole: every delivered channel
            is inpainted and none is held to its reading, whatever ``inconsistent`` says. 0: off.
        trust_radius: Hardening: every channel a working sensor delivered is recovered to
            within this distance (sensor units, per element) of its reading. For an attack
            whose l-inf budget is at most the radius, the truth lies in that box, so the
            projection never moves an element further from the truth than the model put it
            (docs/hardening.md). 0: off.
        warm_start: ``received`` (H copies of the first observation) or ``empty`` (zeros: an
            empty network, as every bundled scenario starts; an attack from the first decision
            then shows as a change instead of becoming the history).
        sampler: ``ddim`` (strided, ``steps`` of stochasticity ``eta``; RePaint with
            ``repaint_steps``) or ``ddpm`` (ancestral, every step: the partial denoising from
            its start step, RePaint from T; ``steps``, ``eta``, ``repaint_steps`` and
            ``repaint_eta`` unused). Applies to denoising, RePaint and the ``consistency``
            forecast.
        start_step: A fixed start step k of the partial denoising for every intersection
            (clamped to T; e.g. RobustLight's depth rule); None: from the noise std (given
            or estimated). With it, ``noise_std`` only decides whether ``auto`` denoises.

    Examples:
        A DDPM variant of the recovery, 3 copies averaged, always from step 5:

        >>> from mdrc_rl.diffusion import ConditionalDenoiser
        >>> model = DiffusionRecovery(ConditionalDenoiser(n_features=2), ("pressure", "running"))
        >>> MDRCRecovery(model, sampler="ddpm", ensemble=3, start_step=5)
        MDRCRecovery(mode='auto', noise_std=None, steps=4, when='always', quiet=0.0, noise_window=1, sampler='ddpm', start_step=5)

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
        quiet: float = 0.0,
        noise_window: int = 1,
        bound: str = "training",
        stuck_zero: float = 0.0,
        consistency: float = 0.0,
        trust_radius: float = 0.0,
        warm_start: str = "received",
        sampler: str = "ddim",
        start_step: int | None = None,
        inconsistent: str = "boxed",
        consistency_share: float = 0.0,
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
        if not float(quiet) >= 0:
            raise ValueError(f"quiet must be >= 0 (sensor units), got {quiet}")
        if isinstance(noise_window, bool) or not isinstance(noise_window, int) or noise_window < 1:
            raise ValueError(f"noise_window must be a positive integer (decisions), got {noise_window!r}")
        if bound not in BOUNDS:
            raise ValueError(f"bound must be one of {BOUNDS}, got {bound!r}")
        self.quiet, self.noise_window, self.bound = float(quiet), noise_window, bound
        if not float(stuck_zero) >= 0:
            raise ValueError(f"stuck_zero must be >= 0 (sensor units; 0: off), got {stuck_zero}")
        self.stuck_zero = float(stuck_zero)
        for name, value in (("consistency", consistency), ("trust_radius", trust_radius)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not float(value) >= 0:
                raise ValueError(f"{name} must be a number >= 0 (sensor units; 0: off), got {value!r}")
        if warm_start not in WARM_STARTS:
            raise ValueError(f"warm_start must be one of {WARM_STARTS}, got {warm_start!r}")
        self.consistency, self.trust_radius, self.warm_start = float(consistency), float(trust_radius), warm_start
        if inconsistent not in INCONSISTENT:
            raise ValueError(f"inconsistent must be one of {INCONSISTENT}, got {inconsistent!r}")
        share = consistency_share
        if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0 <= share <= 1:
            raise ValueError(f"consistency_share must be a share in [0, 1] (0: off), got {share!r}")
        self.inconsistent, self.consistency_share = inconsistent, float(share)
        if sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
        if start_step is not None and (isinstance(start_step, bool) or not isinstance(start_step, int) or start_step < 0):
            raise ValueError(f"start_step must be None or an integer step >= 0, got {start_step!r}")
        self.sampler, self.start_step = sampler, start_step
        #: Direct calls run with gradients (BPDA through the clamps); off by default.
        self.differentiable = False
        #: The generator of differentiable direct calls' sampler noise (None: the defense's).
        self.query_generator: torch.Generator | None = None
        self.reset_stats()

    def reset_stats(self) -> None:
        """Zero the counts of :attr:`stats` (kept across episodes until called)."""
        #: Inside an env: intersection-decisions recovered, denoised (start step > 0), and
        #: whose noise level was beyond the schedule's reach (started at T, capped).
        #: ``stuck_zero`` / ``inconsistent``: channel-decisions those checks took as failed;
        #: ``trust_clamped``: elements the trust radius moved.
        self.stats = {"intersection_decisions": 0, "denoised": 0, "capped": 0, "stuck_zero": 0, "inconsistent": 0,
                      "trust_clamped": 0}  # fmt: skip

    def required_features(self) -> tuple[str, ...]:
        return tuple(self.model.features)

    # ------------------------------------------------------------------ state
    @property
    def _fifo(self) -> torch.Tensor | None:
        """The last H recovered states per intersection, (*env batch, N, H, 12, F)."""
        return None if self._episode is None else self._episode.get("fifo")

    @_fifo.setter
    def _fifo(self, fifo: torch.Tensor | None) -> None:
        if fifo is None:
            self._episode = None
        else:
            self._episode = {**(self._episode or {}), "fifo": fifo}

    def _noise_level(self, obs, hist, trusted, valid, lead, update: bool) -> torch.Tensor:
        """Per-intersection noise std (M,) of a blind step: this decision's robust estimate,
        pooled (root mean square) with the last ``noise_window - 1`` decisions' of the episode."""
        estimate = self.model.estimate_noise_std(obs, hist, trusted & valid)
        if self.noise_window == 1:
            return estimate
        kept = None if self._episode is None else self._episode.get("noise")
        squares = estimate.reshape(*lead, 1) ** 2
        if kept is not None and fits(kept.shape[:-1], lead):
            squares = torch.cat([kept.expand(*lead, kept.shape[-1]), squares], dim=-1)
        if update:
            self._episode = {**(self._episode or {}), "noise": squares[..., -(self.noise_window - 1):].detach()}
        return squares.mean(-1).sqrt().reshape(-1)

    def _history(self, td, received, trusted) -> torch.Tensor:
        stored = td.get(keys.RECOVERY_HISTORY, None)
        if stored is not None:
            return stored if bool(stored.isfinite().all()) else torch.where(stored.isfinite(), stored, torch.zeros_like(stored))
        H = self.model.history
        lead = received.shape[:-2]  # (..., N)
        fifo = self._fifo
        if fifo is not None and fits(fifo.shape[:-3], lead):
            return fifo.expand(*lead, *fifo.shape[-3:])
        if self.warm_start == "empty":
            return torch.zeros(*lead, H, *received.shape[-2:], dtype=received.dtype, device=received.device)
        warm = torch.where(trusted.unsqueeze(-1), received, torch.zeros_like(received))
        return warm.unsqueeze(-3).expand(*lead, H, *received.shape[-2:]).clone()

    # ------------------------------------------------------------------ recovery
    def recover(self, td: TensorDictBase, update: bool) -> TensorDictBase:
        received = td.get(keys.OBSERVATION)
        batch = received.shape[:-2]  # (..., N)
        mask = td.get(keys.SENSOR_MASK, None)
        trusted = torch.ones_like(received[..., 0], dtype=torch.bool) if mask is None else mask.bool()
        if not bool(received.isfinite().all()):  # a non-finite reading is a failed sensor
            finite = received.isfinite()
            trusted = trusted & finite.all(-1)
            received = torch.where(finite, received, torch.zeros_like(received))
        valid = td.get(keys.VALID, None)
        valid = torch.ones_like(trusted) if valid is None else valid.bool()
        phase = td.get(keys.PHASE)
        history = self._history(td, received, trusted)

        flat = lambda x: x.reshape(-1, *x.shape[len(batch) :])  # noqa: E731 - (..., N, *) -> (M, *)
        obs_f, hist_f, trusted_f, valid_f = flat(received), flat(history), flat(trusted), flat(valid)
        phase_f = flat(phase)
        if self.stuck_zero > 0:  # a trusted channel gone exactly to 0 from a busy state: a missed failure
            stuck = trusted_f & valid_f & (obs_f == 0).all(-1) & (hist_f[:, -1].abs().amax(-1) >= self.stuck_zero)
            trusted_f = trusted_f & ~stuck
            if update:
                self.stats["stuck_zero"] += int(stuck.sum())
        grad = self.differentiable and not update  # an env step is never differentiable
        generator = self.query_generator if grad and self.query_generator is not None else self.generator
        delivered = trusted_f & valid_f  # what working sensors delivered (the trust radius's centres)
        if self.consistency > 0:  # a reading far from the model's forecast is taken as failed
            forecast = self.model.inpaint(obs_f, torch.zeros_like(trusted_f), hist_f, phase_f, valid_f, self.repaint_steps,
                                          self.resamples, self.repaint_eta, 1, generator, differentiable=grad,
                                          sampler=self.sampler)  # fmt: skip
            far = delivered & ((obs_f - forecast).abs().amax(-1) > self.consistency)
            rejected = far if self.inconsistent == "dropped" else torch.zeros_like(far)
            if self.consistency_share > 0:  # most of an intersection disagrees: all of it is a failed sensor
                whole = (far.sum(-1) >= self.consistency_share * valid_f.sum(-1).clamp(min=1)).unsqueeze(-1) & delivered
                far, rejected = far | whole, rejected | whole
            trusted_f = trusted_f & ~far
            delivered = delivered & ~rejected  # not held to a reading the check rejected
            if update:
                self.stats["inconsistent"] += int(far.sum())
        untrusted = ~trusted_f & valid_f
        out = obs_f
        if self.mode in ("denoise", "both") or (self.mode == "auto" and self.noise_std != 0.0):
            noise = self.noise_std
            if noise is None and self.start_step is None:  # a fixed start step needs no estimate
                noise = self._noise_level(obs_f, hist_f, trusted_f, valid_f, batch, update)
            out = self.model.denoise(out, hist_f, phase_f, valid_f, noise, self.steps, self.eta, self.ensemble, generator,
                                     quiet=self.quiet, bound=self.bound, differentiable=grad, sampler=self.sampler,
                                     start_step=self.start_step)  # fmt: skip
            if update:
                self.stats["denoised"] += int((self.model.last_steps > 0).sum())
                self.stats["capped"] += int((self.model.last_capped & (self.model.last_steps > 0)).sum())
        if update:
            self.stats["intersection_decisions"] += int(obs_f.shape[0])
        if self.mode in ("inpaint", "both", "auto") and bool(untrusted.any()):
            out = self.model.inpaint(out, ~untrusted, hist_f, phase_f, valid_f, self.repaint_steps, self.resamples, self.repaint_eta, self.ensemble, generator,
                                     differentiable=grad, sampler=self.sampler)  # fmt: skip
        if self.when == "flagged":
            flagged = untrusted.any(-1).view(-1, 1, 1)
            out = torch.where(flagged, out, obs_f)
        if self.trust_radius > 0:
            bounded = clamp(out, obs_f - self.trust_radius, obs_f + self.trust_radius, straight_through=grad)
            if update:
                self.stats["trust_clamped"] += int(((bounded != out) & delivered.unsqueeze(-1)).sum())
            out = torch.where(delivered.unsqueeze(-1), bounded, out)
        recovered = out.reshape(received.shape)
        if not bool(recovered.isfinite().all()):  # never into the history, never to a controller
            recovered = torch.where(recovered.isfinite(), recovered, received)
        td.set(keys.OBSERVATION_RECEIVED, received)
        td.set(keys.RECOVERY_HISTORY, history)
        td.set(keys.OBSERVATION, recovered)
        if update:
            self._fifo = torch.cat([history[..., 1:, :, :], recovered.unsqueeze(-3)], dim=-3).detach()  # keeps "noise"
        return td

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        obs = observation_spec[keys.OBSERVATION]
        n, c, f = obs.shape[-3:]
        observation_spec[keys.OBSERVATION_RECEIVED] = obs.clone()
        observation_spec[keys.RECOVERY_HISTORY] = Unbounded((*obs.shape[:-3], n, self.model.history, c, f), dtype=obs.dtype)
        return observation_spec

    def __repr__(self) -> str:
        blind = "" if self.noise_std is not None else f", quiet={self.quiet}, noise_window={self.noise_window}"
        bound = "" if self.bound == "training" else f", bound={self.bound!r}"
        bound += "" if not self.stuck_zero else f", stuck_zero={self.stuck_zero}"
        bound += "" if not self.consistency else f", consistency={self.consistency}"
        bound += "" if self.inconsistent == "boxed" else f", inconsistent={self.inconsistent!r}"
        bound += "" if not self.consistency_share else f", consistency_share={self.consistency_share}"
        bound += "" if not self.trust_radius else f", trust_radius={self.trust_radius}"
        bound += "" if self.warm_start == "received" else f", warm_start={self.warm_start!r}"
        bound += "" if self.sampler == "ddim" else f", sampler={self.sampler!r}"
        bound += "" if self.start_step is None else f", start_step={self.start_step}"
        return f"MDRCRecovery(mode={self.mode!r}, noise_std={self.noise_std}, steps={self.steps}, when={self.when!r}{blind}{bound})"

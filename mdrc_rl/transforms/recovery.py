"""``MDRCRecovery``: the diffusion state recovery as a TorchRL transform, in front of the controller.

It reads the (possibly corrupted) observation, the sensor-health mask, the phase in force
(the previous action) and the recovered history it is conditioned on, recovers the sensor
values and writes them back to ``("agents", "observation")``, where the controller reads
them. What arrived is kept under ``("agents", "observation_received")``; the channels it
trusted are written to ``("agents", "sensor_mask")``; the phase bits are never changed.

It is one stage of the MDRC defense, :class:`~mdrc_rl.transforms.MDRCDefense`: the history
(:mod:`mdrc_rl.transforms.history`) is written in front of it and recorded after the last
stage, and the checks and the trust box (:mod:`mdrc_rl.transforms.trust`) sit around it.
Alone it needs ``("agents", "recovery_history")`` in the TensorDict (transitions in a replay
buffer carry it, so ``forward`` recovers them); inside an env, use the chain.

Stateless use. Called directly (``defense(td)``: replay-buffer samples, or a
``TensorDictSequential(defense, controller)`` policy that an attacker queries with candidate
states) no stage changes its episode state or its counts.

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
from torchrl.data import Binary, Composite, Unbounded

from mdrc_rl import keys
from mdrc_rl.diffusion.noise_level import quantile_noise_levels
from mdrc_rl.diffusion.recovery import BOUNDS, SAMPLERS, DiffusionRecovery
from mdrc_rl.layout import N_CHANNELS
from mdrc_rl.transforms.attacks.base import make_generator
from mdrc_rl.transforms.phase_pattern import removed_shift
from mdrc_rl.transforms.state_transform import StatefulStateTransform, fits, sensed, valid_of

MODES = ("auto", "denoise", "inpaint", "both")
#: The levels the phase test's second recovery can run at (``phase_level``).
PHASE_LEVELS = ("pooled", "own")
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
        quiet: Blind operation (``noise_std=None``): an intersection whose estimated noise
            std (sensor units) is at most this is left as received (clean traffic's
            estimates stay below 1.5 on the bundled cities, ``docs/results/blind.md``).
        noise_window: Blind operation: decisions (this one included) whose per-intersection
            estimates are pooled, as the root mean square, into the level used. Direct calls
            read the window an env run left, never change it.
        quiet_tail: Blind operation: the upper quantiles of the changes are tested too
            (:func:`~mdrc_rl.diffusion.noise_level.quantile_noise_levels`, the 75th and 90th,
            pooled like the median): an intersection where either estimates more than this
            (sensor units) is not left as received, whatever its median says, and is denoised at
            the largest of its estimates. 0: off (the median alone: half the elements of an
            intersection may move freely under the quiet level).
        bound: ``training`` or ``observation``: how the sampler bounds its x_0 estimates
            (:meth:`~mdrc_rl.diffusion.recovery.DiffusionRecovery.denoise`).
        sampler: ``ddim`` (strided, ``steps`` of stochasticity ``eta``; RePaint with
            ``repaint_steps``) or ``ddpm`` (ancestral, every step: the partial denoising from
            its start step, RePaint from T; ``steps``, ``eta``, ``repaint_steps`` and
            ``repaint_eta`` unused).
        start_step: A fixed start step k of the partial denoising for every intersection
            (clamped to T; e.g. RobustLight's depth rule); None: from the noise std (given
            or estimated). With it, ``noise_std`` only decides whether ``auto`` denoises.
        phase_test: The phase test (:mod:`~mdrc_rl.transforms.phase_pattern`): an intersection where what
            the recovery removed fits a pattern along a phase of amplitude above this (sensor units) has
            that pattern (capped at ``phase_cap``) taken out of its reading and is recovered again from
            what is left, which it writes as ``("agents", "trust_centre")`` for the trust box. 0: off.
        offset_test: The offset test (the same module): where the common offset of a feature in what the
            recovery removed exceeds this (sensor units) and its t statistic ``OFFSET_T``, it is taken out
            with the pattern and the reading recovered again the same way. 0: off.
        phase_cap: The largest shift of an element taken out (the trust radius; 0: no cap).
        phase_level: The blind level the phase test's second recovery runs at: ``pooled`` (with the episode's
            last decisions, as the first recovery's) or ``own`` (the shifted reading's, this decision alone, as
            the offset test's always is).

    Examples:
        A DDPM variant of the recovery, 3 copies averaged, always from step 5:

        >>> from mdrc_rl.diffusion import ConditionalDenoiser
        >>> model = DiffusionRecovery(ConditionalDenoiser(n_features=2), ("pressure", "running"))
        >>> MDRCRecovery(model, sampler="ddpm", ensemble=3, start_step=5)
        MDRCRecovery(mode='auto', noise_std=None, steps=4, when='always', quiet=0.0, noise_window=1, sampler='ddpm', start_step=5)

    Raises:
        ValueError: on reset inside an env that observes other features than the model's
            (see the module docstring), or an observation with another feature count.
        KeyError: no ``("agents", "recovery_history")`` to condition on.
    """

    reads = (keys.OBSERVATION, keys.SENSOR_MASK, keys.VALID, keys.PHASE, keys.RECOVERY_HISTORY)
    writes = (keys.OBSERVATION, keys.OBSERVATION_RECEIVED, keys.SENSOR_MASK, keys.RECOVERY_HISTORY)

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
        quiet_tail: float = 0.0,
        bound: str = "training",
        sampler: str = "ddim",
        start_step: int | None = None,
        phase_test: float = 0.0,
        phase_cap: float = 0.0,
        offset_test: float = 0.0,
        phase_level: str = "pooled",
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
        if not float(quiet_tail) >= 0:
            raise ValueError(f"quiet_tail must be >= 0 (sensor units; 0: off), got {quiet_tail}")
        self.quiet, self.noise_window, self.bound = float(quiet), noise_window, bound
        self.quiet_tail = float(quiet_tail)
        if sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
        if start_step is not None and (isinstance(start_step, bool) or not isinstance(start_step, int) or start_step < 0):
            raise ValueError(f"start_step must be None or an integer step >= 0, got {start_step!r}")
        self.sampler, self.start_step = sampler, start_step
        for name, value in (("phase_test", phase_test), ("phase_cap", phase_cap), ("offset_test", offset_test)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not float(value) >= 0:
                raise ValueError(f"{name} must be a number >= 0 (sensor units; 0: off), got {value!r}")
        self.phase_test, self.phase_cap, self.offset_test = float(phase_test), float(phase_cap), float(offset_test)
        if phase_level not in PHASE_LEVELS:
            raise ValueError(f"phase_level must be one of {PHASE_LEVELS}, got {phase_level!r}")
        self.phase_level = phase_level
        if self.phase_test or self.offset_test:
            self.out_keys = [*self.out_keys, keys.TRUST_CENTRE]
        #: Direct calls run with gradients (BPDA through the clamps); off by default.
        self.differentiable = False
        #: The generator of differentiable direct calls' sampler noise (None: the defense's).
        self.query_generator: torch.Generator | None = None
        self.reset_stats()

    def reset_stats(self) -> None:
        """Zero the counts of :attr:`stats` (kept across episodes until called)."""
        #: Inside an env: intersection-decisions recovered, denoised (start step > 0), and
        #: whose noise level was beyond the schedule's reach (started at T, capped).
        self.stats = {"intersection_decisions": 0, "denoised": 0, "capped": 0, "phase_shifted": 0,
                      "offset_shifted": 0}

    def required_features(self) -> tuple[str, ...]:
        return tuple(self.model.features)

    def _noise_level(self, obs, hist, trusted, valid, lead, update: bool, pooled: bool = True) -> torch.Tensor:
        """Per-intersection noise std (M,) of a blind step: this decision's robust estimate,
        pooled (root mean square) with the last ``noise_window - 1`` decisions' of the episode
        (``pooled=False``: this decision's alone); with ``quiet_tail``, lifted where an upper
        quantile's pooled estimate exceeds it."""
        estimate = self.model.estimate_noise_std(obs, hist, trusted & valid)
        if self.quiet_tail:
            return self._tail_level(estimate, obs, hist, trusted & valid, lead, update, pooled)
        if self.noise_window == 1 or not pooled:
            return estimate
        kept = None if self._episode is None else self._episode.get("noise")
        squares = estimate.reshape(*lead, 1) ** 2
        if kept is not None and fits(kept.shape[:-1], lead):
            squares = torch.cat([kept.expand(*lead, kept.shape[-1]), squares], dim=-1)
        if update:
            self._episode = {"noise": squares[..., -(self.noise_window - 1):].detach()}
        return squares.mean(-1).sqrt().reshape(-1)

    def _tail_level(self, median, obs, hist, counted, lead, update: bool, pooled: bool = True) -> torch.Tensor:
        """The level with the upper quantiles tested: each column pooled as the median is (``pooled=False``: this
        decision's alone), the median's level kept unless a tail column exceeds ``quiet_tail``, then the largest,
        above ``quiet``."""
        estimate = torch.cat([median.unsqueeze(-1), quantile_noise_levels(obs, hist[:, -1], counted)], -1)  # (M, 1 + Q)
        squares = estimate.reshape(*lead, 1, estimate.shape[-1]) ** 2
        if self.noise_window > 1 and pooled:
            kept = None if self._episode is None else self._episode.get("levels")
            if kept is not None and fits(kept.shape[:-2], lead):
                squares = torch.cat([kept.expand(*lead, *kept.shape[-2:]), squares], dim=-2)
            if update:
                self._episode = {"levels": squares[..., -(self.noise_window - 1):, :].detach()}
        pooled = squares.mean(-2).sqrt().reshape(-1, squares.shape[-1])
        level, tail = pooled[:, 0], pooled[:, 1:].amax(-1)
        lifted = torch.maximum(torch.maximum(level, tail), torch.full_like(level, self.quiet * (1 + 1e-6) + 1e-6))
        return torch.where(tail > self.quiet_tail, lifted, level)

    # ------------------------------------------------------------------ recovery
    def _recover_flat(self, obs_f, hist_f, trusted_f, valid_f, phase_f, batch, update: bool, grad: bool, generator,
                      pooled: bool = True):  # fmt: skip
        """The recovery of (M, 12, F) readings: denoising at their level (blind: pooled over the episode's last
        decisions, or this one's alone), RePaint of the untrusted channels."""
        untrusted = ~trusted_f & valid_f
        out = obs_f
        if self.mode in ("denoise", "both") or (self.mode == "auto" and self.noise_std != 0.0):
            noise = self.noise_std
            if noise is None and self.start_step is None:  # a fixed start step needs no estimate
                noise = self._noise_level(obs_f, hist_f, trusted_f, valid_f, batch, update, pooled)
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
        return out

    def recover(self, td: TensorDictBase, update: bool) -> TensorDictBase:
        received, trusted = sensed(td)
        batch = received.shape[:-2]  # (..., N)
        valid = valid_of(td, trusted)
        phase = td.get(keys.PHASE)
        history = td.get(keys.RECOVERY_HISTORY, None)
        if history is None:
            raise KeyError(f"MDRCRecovery conditions on {keys.RECOVERY_HISTORY}: inside an env, use MDRCDefense "
                           "(or put a RecoveryHistory in front and its recorder after the last stage)")  # fmt: skip
        if not bool(history.isfinite().all()):
            history = torch.where(history.isfinite(), history, torch.zeros_like(history))

        flat = lambda x: x.reshape(-1, *x.shape[len(batch) :])  # noqa: E731 - (..., N, *) -> (M, *)
        obs_f, hist_f, trusted_f, valid_f = flat(received), flat(history), flat(trusted), flat(valid)
        phase_f = flat(phase)
        grad = self.differentiable and not update  # an env step is never differentiable
        generator = self.query_generator if grad and self.query_generator is not None else self.generator
        out = self._recover_flat(obs_f, hist_f, trusted_f, valid_f, phase_f, batch, update, grad, generator)
        if self.phase_test or self.offset_test:
            counted = trusted_f & valid_f
            shift, pattern_hit, offset_hit = removed_shift(obs_f - out, counted, self.phase_test, self.offset_test,
                                                           self.phase_cap)  # fmt: skip
            centre = obs_f - shift
            pattern_only = pattern_hit & ~offset_hit.any(-1)
            if bool(pattern_only.any()):
                again = self._recover_flat(centre, hist_f, trusted_f, valid_f, phase_f, batch, False, grad, generator,
                                           pooled=self.phase_level == "pooled")  # fmt: skip
                out = torch.where(pattern_only.view(-1, 1, 1), again, out)
            if bool(offset_hit.any()):  # the offset lifted the pooled level: the rest is recovered at its own
                again = self._recover_flat(centre, hist_f, trusted_f, valid_f, phase_f, batch, False, grad, generator,
                                           pooled=False)  # fmt: skip
                out = torch.where(offset_hit.any(-1).view(-1, 1, 1), again, out)
            if update:
                self.stats["phase_shifted"] += int(pattern_hit.sum())
                self.stats["offset_shifted"] += int(offset_hit.any(-1).sum())
            td.set(keys.TRUST_CENTRE, centre.reshape(received.shape))
        recovered = out.reshape(received.shape)
        if not bool(recovered.isfinite().all()):  # never into the history, never to a controller
            recovered = torch.where(recovered.isfinite(), recovered, received)
        td.set(keys.OBSERVATION_RECEIVED, received)
        td.set(keys.SENSOR_MASK, trusted)
        td.set(keys.RECOVERY_HISTORY, history)
        return td.set(keys.OBSERVATION, recovered)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        obs = observation_spec[keys.OBSERVATION]
        n, c, f = obs.shape[-3:]
        observation_spec[keys.OBSERVATION_RECEIVED] = obs.clone()
        if self.phase_test or self.offset_test:
            observation_spec[keys.TRUST_CENTRE] = obs.clone()
        observation_spec[keys.RECOVERY_HISTORY] = Unbounded((*obs.shape[:-3], n, self.model.history, c, f), dtype=obs.dtype)
        if keys.SENSOR_MASK not in observation_spec.keys(True, True):
            observation_spec[keys.SENSOR_MASK] = Binary(n=N_CHANNELS, shape=obs.shape[:-1], dtype=torch.bool)
        return observation_spec

    def __repr__(self) -> str:
        blind = "" if self.noise_std is not None else f", quiet={self.quiet}, noise_window={self.noise_window}"
        blind += "" if self.noise_std is not None or not self.quiet_tail else f", quiet_tail={self.quiet_tail}"
        bound = "" if self.bound == "training" else f", bound={self.bound!r}"
        bound += "" if self.sampler == "ddim" else f", sampler={self.sampler!r}"
        bound += "" if self.start_step is None else f", start_step={self.start_step}"
        bound += "" if not self.phase_test else f", phase_test={self.phase_test}"
        bound += "" if not self.offset_test else f", offset_test={self.offset_test}"
        bound += "" if self.phase_level == "pooled" else f", phase_level={self.phase_level!r}"
        return f"MDRCRecovery(mode={self.mode!r}, noise_std={self.noise_std}, steps={self.steps}, when={self.when!r}{blind}{bound})"

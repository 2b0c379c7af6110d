"""``MDRCDefense``: the MDRC defense as a composition of one-idea transforms.

The chain, in the order a decision passes it:

1. :class:`~mdrc_rl.transforms.history.RecoveryHistory`: the recovered history the decision
   is conditioned on (FIFO, or the warm start);
2. :class:`~mdrc_rl.transforms.conservation.RoadAnchor` and
   :class:`~mdrc_rl.transforms.conservation.SilentApproachCheck` (``conservation > 0``: the
   loops' vehicle counts, and an approach silent while they say it is busy),
   :class:`~mdrc_rl.transforms.trust.StuckZeroCheck` (``stuck_zero > 0``) and
   :class:`~mdrc_rl.transforms.trust.ConsistencyCheck` (``consistency > 0``): what to trust,
   written to the sensor mask;
3. :class:`~mdrc_rl.transforms.MDRCRecovery`: the diffusion recovery itself (DDIM denoising,
   RePaint of untrusted channels; with ``phase_test``, recovered again where what it removed
   is a pattern along a phase, and with ``offset_test`` where it is a common offset,
   :mod:`~mdrc_rl.transforms.phase_pattern`);
4. :class:`~mdrc_rl.transforms.trust.TrustBox` (``trust_radius > 0``): the projection onto the
   box around what working sensors delivered;
5. :class:`~mdrc_rl.transforms.conservation_floor.ConservationFloor` (``floor > 0``): the
   projection onto what the loops say each approach holds at least, and
   :class:`~mdrc_rl.transforms.conservation.ConservationBox` (``conservation > 0``): the
   projection onto what the loops allow each approach to hold;
6. :class:`~mdrc_rl.transforms.history.RecordRecovered`: what the controller gets enters the
   history.

It is a TorchRL ``Compose``: ``defense[i]`` is a stage, and the ``defense=mdrc`` config
builds it (:func:`~mdrc_rl.transforms.defense_factory.make_defense`, with a sanity check in
front). The recovery's options (``noise_std``, ``steps``, ``sampler``, ...) read through to
the recovery stage; ``stats`` gathers every stage's counts. A direct call runs the whole chain
on the TensorDict, then on its ``next`` (replay-buffer transitions), as one recovery would.

Examples:
    >>> from torchrl.envs import TransformedEnv
    >>> from mdrc_rl.diffusion import ConditionalDenoiser
    >>> from mdrc_rl.diffusion.recovery import DiffusionRecovery
    >>> from mdrc_rl.testing import MockSignalEnv
    >>> model = DiffusionRecovery(ConditionalDenoiser(n_features=2, hidden_dim=16), ("pressure", "running"))
    >>> defense = MDRCDefense(model, noise_std=1.0, trust_radius=2.0, warm_start="empty")
    >>> [type(stage).__name__ for stage in defense]
    ['RecoveryHistory', 'MDRCRecovery', 'TrustBox', 'RecordRecovered']
    >>> env = TransformedEnv(MockSignalEnv(n_agents=2), defense)
    >>> _ = env.rollout(3)  # the reset and three steps, two intersections each
    >>> defense.stats["intersection_decisions"], defense.noise_std
    (8, 1.0)
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose

from mdrc_rl.diffusion.recovery import DiffusionRecovery
from mdrc_rl.transforms.conservation import (
    ConservationBox,
    RoadAnchor,
    SilentApproachCheck,
    SilentCrossingCheck,
)
from mdrc_rl.transforms.conservation_floor import ConservationFloor
from mdrc_rl.transforms.history import WARM_STARTS, RecoveryHistory
from mdrc_rl.transforms.recovery import MDRCRecovery
from mdrc_rl.transforms.state_transform import StateTransform, state_and_next
from mdrc_rl.transforms.trust import INCONSISTENT, ConsistencyCheck, StuckZeroCheck, TrustBox

#: The recovery's options, read through the defense (``defense.steps``).
_RECOVERY_OPTIONS = ("model", "mode", "noise_std", "steps", "repaint_steps", "resamples", "eta", "repaint_eta", "ensemble",
                     "when", "quiet", "noise_window", "quiet_tail", "bound", "sampler", "start_step", "phase_test",
                     "offset_test", "phase_level", "generator")  # fmt: skip
#: Every count a stage keeps, in one dict (0 for a stage the chain does not have).
_STATS = ("intersection_decisions", "denoised", "capped", "stuck_zero", "inconsistent", "trust_clamped", "silent_busy",
          "conservation_cut", "loop_tamper", "silent_crossing", "floor_raised", "phase_shifted",
          "offset_shifted", "box_spread")  # fmt: skip


def _off_or_positive(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not float(value) >= 0:
        raise ValueError(f"{name} must be a number >= 0 (sensor units; 0: off), got {value!r}")
    return float(value)


class MDRCDefense(Compose):
    """MDRC: history, checks, recovery, trust box and the history's recorder, as one ``Compose``.

    Args:
        model: The recovery model (see :func:`mdrc_rl.transforms.load_recovery`).
        stuck_zero: A trusted channel whose every feature reads exactly 0 while its last
            recovered state held at least this much (sensor units, largest feature) is taken
            as failed for the decision and inpainted. 0: off.
        consistency: A trusted channel whose reading differs from the model's forecast by
            more than this (sensor units, largest feature) is taken as failed for the
            decision and inpainted. 0: off.
        inconsistent: ``boxed`` (a channel the consistency check flags is inpainted, then held
            within ``trust_radius`` of its reading) or ``dropped`` (not held to it). A box
            around a reading the attacker set keeps the recovered error on the attack's side
            (docs/hardening.md, "The phase-aware pattern"); dropping it does not.
        consistency_share: An intersection where at least this share of its existing
            channels is flagged is taken as failed as a whole. 0: off.
        trust_radius: Every channel a working sensor delivered is recovered to within this
            distance (sensor units, per element) of its reading. 0: off.
        warm_start: ``received`` (H copies of the first observation) or ``empty`` (zeros).
        conservation: Read the env's road flows (``road_flows=True``): an approach reading 0
            everywhere while its loops count busy traffic is inpainted, and the recovered
            vehicles of each approach are cut to the loops' count plus this many (the loops'
            error allowed). 0: off.
        conservation_spread: With ``conservation``: where every anchored approach of an intersection was cut,
            its border approaches (no upstream loop) are lowered by the least of those cuts
            (:func:`~mdrc_rl.transforms.conservation.spread_to_border`).
        silent_window: Read the env's road flows: an approach, border ones included, reading 0 everywhere
            for this many decisions while its stop-bar loops counted at least 8 vehicles over them is
            inpainted (:class:`~mdrc_rl.transforms.conservation.SilentCrossingCheck`). 0: off.
        floor: Read the env's road flows: each anchored approach's counted vehicles are raised to at least
            what its loops say it holds, less this many vehicles (the tolerance), capped at the trust box
            (:class:`~mdrc_rl.transforms.conservation_floor.ConservationFloor`). 0: off.
        **recovery: The options of :class:`MDRCRecovery` (``noise_std``, ``steps``, ``seed``, ...).

    Raises:
        ValueError: a negative threshold, an unknown ``inconsistent`` or ``warm_start``, or a
            bad recovery option.
    """

    def __init__(self, model: DiffusionRecovery, *, stuck_zero: float = 0.0, consistency: float = 0.0,
                 inconsistent: str = "boxed", consistency_share: float = 0.0, trust_radius: float = 0.0,
                 warm_start: str = "received", conservation: float = 0.0, silent_window: int = 0, floor: float = 0.0,
                 conservation_spread: bool = False, **recovery) -> None:  # fmt: skip
        conservation, floor = _off_or_positive("conservation", conservation), _off_or_positive("floor", floor)
        if not isinstance(conservation_spread, bool):
            raise TypeError(f"conservation_spread must be a bool, got {conservation_spread!r}")
        if isinstance(silent_window, bool) or not isinstance(silent_window, int) or silent_window < 0:
            raise ValueError(f"silent_window must be a whole number of decisions >= 0 (0: off), got {silent_window!r}")
        stuck_zero, consistency = _off_or_positive("stuck_zero", stuck_zero), _off_or_positive("consistency", consistency)
        trust_radius = _off_or_positive("trust_radius", trust_radius)
        if inconsistent not in INCONSISTENT:
            raise ValueError(f"inconsistent must be one of {INCONSISTENT}, got {inconsistent!r}")
        if warm_start not in WARM_STARTS:
            raise ValueError(f"warm_start must be one of {WARM_STARTS}, got {warm_start!r}")
        share = consistency_share
        if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0 <= share <= 1:
            raise ValueError(f"consistency_share must be a share in [0, 1] (0: off), got {share!r}")
        core = MDRCRecovery(model, **{"phase_cap": trust_radius, **recovery})  # the phase test's pattern within the box
        history = RecoveryHistory(model.history, warm_start, features=tuple(model.features))
        stages: list[StateTransform] = [history]
        if conservation:
            stages += [RoadAnchor(), SilentApproachCheck()]
        elif floor:
            stages.append(RoadAnchor())
        if silent_window:
            stages.append(SilentCrossingCheck(silent_window))
        if stuck_zero:
            stages.append(StuckZeroCheck(stuck_zero))
        if consistency:
            stages.append(ConsistencyCheck(model, consistency, core.generator, repaint_steps=core.repaint_steps,
                                           resamples=core.resamples, repaint_eta=core.repaint_eta, sampler=core.sampler,
                                           inconsistent=inconsistent, share=float(share)))  # fmt: skip
        stages.append(core)
        if trust_radius:
            stages.append(TrustBox(trust_radius))
        if floor:
            stages.append(ConservationFloor(tuple(model.features), floor, radius=trust_radius))
        if conservation:
            stages.append(ConservationBox(tuple(model.features), conservation, spread=conservation_spread))
        stages.append(history.recorder())
        super().__init__(*stages)
        self.inconsistent, self.consistency_share = inconsistent, float(share)
        # What the chain reads from outside it and what it writes, as one transform would declare.
        written = [key for stage in stages for key in stage.out_keys]
        self.in_keys = list(dict.fromkeys(key for stage in stages for key in stage.in_keys))
        self.out_keys = list(dict.fromkeys(written))

    # ------------------------------------------------------------------ the stages
    def _stage(self, kind: type):
        return next((t for t in self.transforms if isinstance(t, kind)), None)

    @property
    def recovery(self) -> MDRCRecovery:
        """The diffusion recovery stage."""
        return self._stage(MDRCRecovery)

    @property
    def history(self) -> RecoveryHistory:
        """The history stage (its FIFO is the episode's recovered states)."""
        return self._stage(RecoveryHistory)

    def __getattr__(self, name: str):
        if name in _RECOVERY_OPTIONS:
            return getattr(self.recovery, name)
        return super().__getattr__(name)

    @property
    def stuck_zero(self) -> float:
        stage = self._stage(StuckZeroCheck)
        return 0.0 if stage is None else stage.threshold

    @property
    def consistency(self) -> float:
        stage = self._stage(ConsistencyCheck)
        return 0.0 if stage is None else stage.threshold

    @property
    def trust_radius(self) -> float:
        stage = self._stage(TrustBox)
        return 0.0 if stage is None else stage.radius

    @property
    def conservation(self) -> float:
        stage = self._stage(ConservationBox)
        return 0.0 if stage is None else stage.tolerance

    @property
    def conservation_spread(self) -> bool:
        stage = self._stage(ConservationBox)
        return False if stage is None else stage.spread

    @property
    def needs_road_flows(self) -> bool:
        """Whether the env must count road flows (``road_flows=True``) for this defense."""
        return bool(self.conservation) or bool(self.silent_window) or bool(self.floor)

    @property
    def floor(self) -> float:
        stage = self._stage(ConservationFloor)
        return 0.0 if stage is None else stage.tolerance

    @property
    def silent_window(self) -> int:
        stage = self._stage(SilentCrossingCheck)
        return 0 if stage is None else stage.window

    @property
    def warm_start(self) -> str:
        return self.history.warm_start

    @property
    def _fifo(self) -> torch.Tensor | None:
        return self.history.fifo

    @_fifo.setter
    def _fifo(self, fifo: torch.Tensor | None) -> None:
        self.history.fifo = fifo

    @property
    def _episode(self) -> dict | None:
        """Every stage's episode state in one dict (None before an episode); set to None to clear them all."""
        merged = {}
        for stage in self.transforms:
            merged.update(getattr(stage, "_episode", None) or {})
        return merged or None

    @_episode.setter
    def _episode(self, value: None) -> None:
        if value is not None:
            raise ValueError("an MDRCDefense's episode state can only be cleared (None); its stages keep their own")
        for stage in self.transforms:
            stage._episode = None

    # ------------------------------------------------------------------ counts
    @property
    def stats(self) -> dict[str, int]:
        """The stages' counts inside an env (see :class:`MDRCRecovery` and :mod:`mdrc_rl.transforms.trust`)."""
        counts = dict.fromkeys(_STATS, 0)
        for stage in self.transforms:
            counts.update(getattr(stage, "stats", {}))
        return counts

    def reset_stats(self) -> None:
        """Zero every stage's counts."""
        for stage in self.transforms:
            stats = getattr(stage, "stats", None)
            if isinstance(stats, dict):
                stage.stats = dict.fromkeys(stats, 0)

    # ------------------------------------------------------------------ direct calls
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The chain on ``tensordict``, then on its ``next`` (a transition's two states)."""
        return state_and_next(tensordict, self._chain)

    def _chain(self, td: TensorDictBase) -> TensorDictBase:
        for stage in self.transforms:
            if stage.check_observation(td):
                td = stage.transform_state(td)
        return td

    def __repr__(self) -> str:
        core = self.recovery
        blind = "" if core.noise_std is not None else f", quiet={core.quiet}, noise_window={core.noise_window}"
        blind += "" if core.noise_std is not None or not core.quiet_tail else f", quiet_tail={core.quiet_tail}"
        extra = "" if core.bound == "training" else f", bound={core.bound!r}"
        extra += "" if not self.stuck_zero else f", stuck_zero={self.stuck_zero}"
        extra += "" if not self.consistency else f", consistency={self.consistency}"
        extra += "" if self.inconsistent == "boxed" else f", inconsistent={self.inconsistent!r}"
        extra += "" if not self.consistency_share else f", consistency_share={self.consistency_share}"
        extra += "" if not self.trust_radius else f", trust_radius={self.trust_radius}"
        extra += "" if self.warm_start == "received" else f", warm_start={self.warm_start!r}"
        extra += "" if not self.conservation else f", conservation={self.conservation}"
        extra += "" if not self.conservation_spread else ", conservation_spread=True"
        extra += "" if not self.floor else f", floor={self.floor}"
        extra += "" if core.sampler == "ddim" else f", sampler={core.sampler!r}"
        extra += "" if core.start_step is None else f", start_step={core.start_step}"
        extra += "" if not core.phase_test else f", phase_test={core.phase_test}"
        extra += "" if not core.offset_test else f", offset_test={core.offset_test}"
        extra += "" if core.phase_level == "pooled" else f", phase_level={core.phase_level!r}"
        return f"MDRCDefense(mode={core.mode!r}, noise_std={core.noise_std}, steps={core.steps}, when={core.when!r}{blind}{extra})"

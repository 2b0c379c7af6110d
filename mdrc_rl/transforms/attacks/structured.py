"""Cheap structured attacks: a constant bias, and a pattern aligned with the signal phases.

Neither queries anything per decision (the ``avoid`` pattern asks the controller once for
its clean choice), so they cost about what noise costs, yet aligned perturbations defeat a
recovery that shrinks a perturbation without turning it (DESIGN.md, "Adaptive attacker").

- :class:`ConstantBiasAttack`: ``sign * scale`` on every existing channel of the chosen
  features: all queues read longer (or shorter) than they are.
- :class:`PhaseAwareAttack`: ``+scale`` on the movement channels of a target phase and
  ``-scale`` on every other existing channel (right turns, which no phase serves,
  included). ``pattern="hold"`` targets the phase in force (from the phase bits): its
  demand looks largest, so a pressure controller keeps it and the others starve.
  ``pattern="avoid"`` turns the pattern round on the controller's clean choice: its lanes
  read ``-scale``, all others ``+scale``, so the controller leaves it.

Phases map to channels by :mod:`mdrc_rl.layout`: phase index i of the env's phase set
(4 or 8 phases, in the benchmarks' order) serves ``phase_channels(PHASES_8[i])`` (the
8-phase set begins with the 4-phase one).

Both stay within ``|delta| <= scale`` on existing channels; the phase, ``valid`` and the
clock are never touched. ``features`` (indices into the last dim, None: all) picks which
features are biased: ``[1]`` is ``running`` in the default ``[pressure, running]`` layout.

Examples:
    >>> from mdrc_rl.testing import MockSignalEnv
    >>> td = PhaseAwareAttack(4.0)(MockSignalEnv(n_agents=2).reset())   # phase 0 (WT_ET) in force
    >>> delta = td["agents", "observation"] - td["agents", "observation_clean"]
    >>> delta[1, :, 0].tolist()
    [-4.0, 4.0, -4.0, -4.0, 4.0, -4.0, -4.0, -4.0, -4.0, -4.0, -4.0, -4.0]
    >>> td = ConstantBiasAttack(4.0, sign=-1, features=[1])(MockSignalEnv(n_agents=2).reset())
    >>> (td["agents", "observation"] - td["agents", "observation_clean"])[1, 0].tolist()
    [0.0, -4.0]
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from mdrc_rl import keys
from mdrc_rl.configs.groups import PHASE_PATTERNS as PATTERNS
from mdrc_rl.configs.groups import ConstantBiasConfig, PhaseAwareConfig
from mdrc_rl.layout import PHASES_8
from mdrc_rl.phases import phase_matrix
from mdrc_rl.transforms.attacks.base import ObservationAttack, check_scale, valid_channels
from mdrc_rl.transforms.attacks.registry import register_attack
from mdrc_rl.transforms.attacks.white_box import QUERY_INPUTS


def check_sign(sign) -> int:
    """+1 or -1."""
    if sign not in (1, -1) or isinstance(sign, bool):
        raise ValueError(f"sign must be 1 or -1, got {sign!r}")
    return int(sign)


def check_features(features) -> tuple[int, ...] | None:
    """Feature indices (None: all features)."""
    if features is None:
        return None
    features = tuple(features)
    if not features or any(isinstance(f, bool) or not isinstance(f, int) or f < 0 for f in features):
        raise ValueError(f"features must be a non-empty list of feature indices >= 0, or None for all, got {features!r}")
    return tuple(dict.fromkeys(features))


def feature_mask(features: tuple[int, ...] | None, observation: torch.Tensor) -> torch.Tensor:
    """(F,) 1 on the chosen features of ``observation`` (…, 12, F), 0 on the others.

    Raises:
        ValueError: an index beyond the observation's F features.
    """
    n = observation.shape[-1]
    if features is None:
        return torch.ones(n, dtype=observation.dtype, device=observation.device)
    if max(features) >= n:
        raise ValueError(f"feature index {max(features)} out of range for an observation of {n} features")
    mask = torch.zeros(n, dtype=observation.dtype, device=observation.device)
    mask[list(features)] = 1.0
    return mask


def phase_channel_matrix() -> torch.Tensor:
    """(8, 12): 1 where phase i of the benchmarks' order serves a channel.

    Examples:
        >>> phase_channel_matrix()[2].nonzero().flatten().tolist()   # WL_EL
        [0, 3]
    """
    return phase_matrix(PHASES_8)


def served_signs(matrix: torch.Tensor, target: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """(…, N, 12): +1 on the channels phase ``target`` (…, N) serves, -1 elsewhere (``matrix``: :func:`phase_channel_matrix`).

    Examples:
        >>> served_signs(phase_channel_matrix(), torch.tensor([2]), torch.zeros(1))[0, :4].tolist()
        [1.0, -1.0, -1.0, 1.0]
    """
    return 2.0 * matrix.to(like)[target] - 1.0



def features_label(cfg) -> str:
    features = cfg.get("features")
    return "" if features is None else "_f" + "".join(str(int(f)) for f in features)


def _bias_label(cfg) -> str:
    return f"bias_{float(cfg.get('scale', 4.0))}" + ("_neg" if int(cfg.get("sign", 1)) < 0 else "") + features_label(cfg)


def _phase_label(cfg) -> str:
    return f"phase_{cfg.get('pattern', 'hold')}_{float(cfg.get('scale', 4.0))}" + features_label(cfg)


@register_attack("bias", ConstantBiasConfig, seeded=False, label=_bias_label)
class ConstantBiasAttack(ObservationAttack):
    """``sign * scale`` on every existing channel of the chosen features.

    Args:
        scale: Size of the bias (sensor units).
        sign: +1 (every reading too high) or -1 (too low).
        features: Indices of the biased features (None: all).
    """

    def __init__(self, scale: float = 4.0, sign: int = 1, features: Sequence[int] | None = None) -> None:
        super().__init__(seed=0)  # nothing random
        self.scale, self.sign, self.features = check_scale(scale), check_sign(sign), check_features(features)

    def corrupt(self, td: TensorDictBase) -> TensorDictBase:
        observation = td.get(keys.OBSERVATION)
        bias = self.sign * self.scale * feature_mask(self.features, observation) * valid_channels(td, observation)
        td.set(keys.OBSERVATION, observation + bias)
        return td

    def __repr__(self) -> str:
        features = "" if self.features is None else f", features={list(self.features)}"
        return f"ConstantBiasAttack(scale={self.scale}, sign={self.sign}{features})"


@register_attack("phase_aware", PhaseAwareConfig, seeded=False, given=("policy",), label=_phase_label)
class PhaseAwareAttack(ObservationAttack):
    """``+scale`` on a target phase's channels, ``-scale`` elsewhere (``avoid``: the reverse).

    Args:
        scale: Size of the pattern (sensor units).
        pattern: ``hold`` (target: the phase in force) or ``avoid`` (target: the
            controller's clean choice, pattern reversed; needs ``policy``).
        policy: The controller (``avoid`` only): a TensorDictModule writing ``action``.
        features: Indices of the features the pattern is put on (None: all).
    """

    reads = tuple(dict.fromkeys((*ObservationAttack.reads, *QUERY_INPUTS)))

    def __init__(self, scale: float = 4.0, pattern: str = "hold", policy=None, features: Sequence[int] | None = None):
        super().__init__(seed=0)  # nothing random
        if pattern not in PATTERNS:
            raise ValueError(f"unknown pattern {pattern!r}; expected one of {PATTERNS}")
        if pattern == "avoid" and not callable(policy):
            raise ValueError("pattern 'avoid' targets the controller's clean choice: pass policy=<controller module>")
        self.scale, self.pattern, self.features = check_scale(scale), pattern, check_features(features)
        self.policy = policy if pattern == "avoid" else None
        self.register_buffer("phase_matrix", phase_channel_matrix(), persistent=False)

    def target(self, td: TensorDictBase) -> torch.Tensor:
        """(…, N) index of the targeted phase."""
        if self.pattern == "hold":
            return td.get(keys.PHASE).argmax(-1)
        with torch.no_grad():
            return self.policy(td.select(*QUERY_INPUTS, strict=False).clone()).get(keys.ACTION)

    def corrupt(self, td: TensorDictBase) -> TensorDictBase:
        observation = td.get(keys.OBSERVATION)
        signs = served_signs(self.phase_matrix, self.target(td), observation) * (1.0 if self.pattern == "hold" else -1.0)
        delta = self.scale * signs.unsqueeze(-1) * feature_mask(self.features, observation)
        td.set(keys.OBSERVATION, observation + delta * valid_channels(td, observation))
        return td

    def __repr__(self) -> str:
        return f"PhaseAwareAttack(scale={self.scale}, pattern={self.pattern!r})"

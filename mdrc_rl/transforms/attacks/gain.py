"""A miscalibrated (or spoofed) detector: every reading multiplied by a gain.

A loop detector whose sensitivity drifted, or one an attacker re-flashed, keeps reporting
plausible values, only too many or too few: ``gain: 2`` doubles every count and pressure
the controller sees, ``gain: 0.5`` halves them. Unlike noise it does not average out.

This module is the worked example of docs/contributing.md: an attack is this one module
and one config dataclass (:class:`~mdrc_rl.configs.groups.GainAttackConfig`); then
``attack=gain attack.gain=2`` works in every command and grid.

Examples:
    >>> from mdrc_rl.testing import MockSignalEnv
    >>> from torchrl.envs import TransformedEnv
    >>> env = TransformedEnv(MockSignalEnv(n_agents=2), GainAttack(gain=2.0))
    >>> td = env.reset()
    >>> bool((td["agents", "observation"] == 2 * td["agents", "observation_clean"]).all())
    True
    >>> from mdrc_rl.transforms.attacks import make_attack, attack_label
    >>> make_attack({"name": "gain", "gain": 0.5}), attack_label({"name": "gain", "gain": 0.5, "features": [1]})
    (GainAttack(gain=0.5, features=None), 'gain_0.5_f1')
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from tensordict import TensorDictBase

from mdrc_rl import keys
from mdrc_rl.configs.groups import GainAttackConfig
from mdrc_rl.transforms.attacks.base import ObservationAttack, valid_channels
from mdrc_rl.transforms.attacks.registry import register_attack
from mdrc_rl.transforms.attacks.structured import check_features, feature_mask, features_label


def _gain_label(cfg) -> str:
    return f"gain_{float(cfg.get('gain', 1.5)):g}" + features_label(cfg)


@register_attack("gain", GainAttackConfig, seeded=False, label=_gain_label)
class GainAttack(ObservationAttack):
    """Every existing reading of the chosen features multiplied by ``gain``.

    Args:
        gain: The factor (finite, >= 0).
        features: Indices of the features it is put on (None: all).

    Raises:
        ValueError: a negative or non-finite gain, or bad feature indices.
    """

    def __init__(self, gain: float = 1.5, features: Sequence[int] | None = None) -> None:
        super().__init__()
        if isinstance(gain, bool) or not isinstance(gain, (int, float)) or not math.isfinite(gain) or gain < 0:
            raise ValueError(f"gain must be a finite number >= 0, got {gain!r}")
        self.gain, self.features = float(gain), check_features(features)

    def corrupt(self, td: TensorDictBase) -> TensorDictBase:
        observation = td.get(keys.OBSERVATION)
        mask = valid_channels(td, observation) * feature_mask(self.features, observation)
        td.set(keys.OBSERVATION, observation * (1.0 + (self.gain - 1.0) * mask))
        return td

    def __repr__(self) -> str:
        return f"{type(self).__name__}(gain={self.gain:g}, features={self.features})"

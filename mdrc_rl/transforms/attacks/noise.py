"""Stochastic attacks: Gaussian and uniform noise on every existing sensor channel.

Only channels that exist at an intersection (``("agents", "valid")``) are corrupted: a
missing approach has no sensor to tamper with, and its zero padding stays zero.

Examples:
    >>> from mdrc_rl.testing import MockSignalEnv
    >>> from torchrl.envs import TransformedEnv
    >>> env = TransformedEnv(MockSignalEnv(n_agents=3), GaussianNoiseAttack(scale=3.5, seed=0))
    >>> td = env.reset()
    >>> noise = td["agents", "observation"] - td["agents", "observation_clean"]
    >>> bool(noise[1].abs().sum() > 0), bool(noise[0, :3].abs().sum() == 0)
    (True, True)
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from mdrc_rl import keys
from mdrc_rl.configs.groups import NoiseAttackConfig
from mdrc_rl.transforms.attacks.base import ObservationAttack, check_scale, valid_channels
from mdrc_rl.transforms.attacks.registry import register_attack


class _NoiseAttack(ObservationAttack):
    def __init__(self, scale: float, seed: int | None = None, generator: torch.Generator | None = None):
        super().__init__(seed=seed, generator=generator)
        self.scale = check_scale(scale)

    def noise(self, observation: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def corrupt(self, td: TensorDictBase) -> TensorDictBase:
        observation = td.get(keys.OBSERVATION)
        noise = self.noise(observation) * valid_channels(td, observation)
        td.set(keys.OBSERVATION, observation + noise)
        return td

    def __repr__(self) -> str:
        return f"{type(self).__name__}(scale={self.scale})"


@register_attack("gaussian", NoiseAttackConfig)
class GaussianNoiseAttack(_NoiseAttack):
    """``s + scale * N(0, 1)`` on every existing channel and feature.

    Args:
        scale: Standard deviation k of the noise (the paper: 3.5 and 4.0).
        seed: Seed of the noise.
        generator: A ``torch.Generator`` instead of a seed.
    """

    def noise(self, observation: torch.Tensor) -> torch.Tensor:
        return self.scale * self.draw("normal", observation.shape, observation)


@register_attack("uniform", NoiseAttackConfig)
class UniformNoiseAttack(_NoiseAttack):
    """``s + scale * U(-1, 1)`` on every existing channel and feature.

    Truly uniform on [-k, k) (the public reference code draws a biased Gaussian here).

    Args:
        scale: Half-width k of the noise (the paper: 3.5 and 4.0).
        seed: Seed of the noise.
        generator: A ``torch.Generator`` instead of a seed.
    """

    def noise(self, observation: torch.Tensor) -> torch.Tensor:
        return self.scale * (2.0 * self.draw("uniform", observation.shape, observation) - 1.0)

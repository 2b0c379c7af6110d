"""Observation attacks and sensor faults as TorchRL transforms (threat model: DESIGN.md).

An attack corrupts ``("agents", "observation")`` only; the phase bits, the valid mask and
the controller are never touched. The first attack keeps the true state under
``("agents", "observation_clean")``.

Examples:
    >>> from mdrc_rl.testing import MockSignalEnv
    >>> from torchrl.envs import Compose, TransformedEnv, check_env_specs
    >>> env = TransformedEnv(MockSignalEnv(), Compose(UniformNoiseAttack(4.0, seed=0),
    ...                                               SensorFailureAttack(("W",))))
    >>> check_env_specs(env)
"""

from mdrc_rl.transforms.attacks.base import ObservationAttack
from mdrc_rl.transforms.attacks.detector import FaultDetector
from mdrc_rl.transforms.attacks.factory import ATTACKS, attack_label, make_attack
from mdrc_rl.transforms.attacks.failures import (
    IntersectionFailureAttack,
    RandomChannelFailureAttack,
    SensorFailureAttack,
)
from mdrc_rl.transforms.attacks.noise import GaussianNoiseAttack, UniformNoiseAttack
from mdrc_rl.transforms.attacks.policy_aware import MADAttack, MinQAttack

__all__ = [
    "ATTACKS",
    "attack_label",
    "make_attack",
    "FaultDetector",
    "GaussianNoiseAttack",
    "IntersectionFailureAttack",
    "MADAttack",
    "MinQAttack",
    "ObservationAttack",
    "RandomChannelFailureAttack",
    "SensorFailureAttack",
    "UniformNoiseAttack",
]

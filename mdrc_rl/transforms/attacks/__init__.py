"""Observation attacks and sensor faults as TorchRL transforms (threat model: DESIGN.md).

An attack corrupts ``("agents", "observation")`` only; the phase bits, the valid mask and
the controller are never touched. The first attack keeps the true state under
``("agents", "observation_clean")``. Besides noise, query attacks and sensor faults, the
adaptive attacks know the defense: white-box PGD through it (``white_box``), a constant
bias and phase-aware patterns (``structured``), history poisoning (``history_poisoning``).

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
from mdrc_rl.transforms.attacks.history_poisoning import HistoryPoisoningAttack
from mdrc_rl.transforms.attacks.noise import GaussianNoiseAttack, UniformNoiseAttack
from mdrc_rl.transforms.attacks.policy_aware import MADAttack, MinQAttack
from mdrc_rl.transforms.attacks.structured import ConstantBiasAttack, PhaseAwareAttack
from mdrc_rl.transforms.attacks.white_box import WhiteBoxPGDAttack, differentiable_defense

__all__ = [
    "ATTACKS",
    "attack_label",
    "make_attack",
    "differentiable_defense",
    "ConstantBiasAttack",
    "FaultDetector",
    "GaussianNoiseAttack",
    "HistoryPoisoningAttack",
    "IntersectionFailureAttack",
    "MADAttack",
    "MinQAttack",
    "ObservationAttack",
    "PhaseAwareAttack",
    "RandomChannelFailureAttack",
    "SensorFailureAttack",
    "UniformNoiseAttack",
    "WhiteBoxPGDAttack",
]

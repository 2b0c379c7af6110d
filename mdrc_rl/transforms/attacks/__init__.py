"""Observation attacks and sensor faults as TorchRL transforms (threat model: DESIGN.md).

An attack corrupts ``("agents", "observation")`` only; the phase bits, the valid mask and
the controller are never touched. The first attack keeps the true state under
``("agents", "observation_clean")``. Besides noise, query attacks and sensor faults, the
adaptive attacks know the defense: white-box PGD through it (``white_box``), a constant
bias and phase-aware patterns (``structured``), history poisoning (``history_poisoning``),
attacks that keep the defense's own detectors quiet (``evasion``, cut to ``envelope``).

Examples:
    >>> from mdrc_rl.testing import MockSignalEnv
    >>> from torchrl.envs import Compose, TransformedEnv, check_env_specs
    >>> env = TransformedEnv(MockSignalEnv(), Compose(UniformNoiseAttack(4.0, seed=0),
    ...                                               SensorFailureAttack(("W",))))
    >>> check_env_specs(env)

Every module of this package is loaded with it, so an attack module added here registers
its attack (``@register_attack``, :mod:`~mdrc_rl.transforms.attacks.registry`) and
``attack=<name>`` builds it: docs/contributing.md walks through one.
"""

import importlib as _importlib
import pkgutil as _pkgutil

from mdrc_rl.transforms.attacks.base import ObservationAttack
from mdrc_rl.transforms.attacks.detector import FaultDetector
from mdrc_rl.transforms.attacks.envelope import DetectorEnvelope
from mdrc_rl.transforms.attacks.evasion import EvasionAttack
from mdrc_rl.transforms.attacks.factory import attack_label, make_attack
from mdrc_rl.transforms.attacks.failures import (
    IntersectionFailureAttack,
    RandomChannelFailureAttack,
    SensorFailureAttack,
)
from mdrc_rl.transforms.attacks.gain import GainAttack
from mdrc_rl.transforms.attacks.history_poisoning import HistoryPoisoningAttack
from mdrc_rl.transforms.attacks.noise import GaussianNoiseAttack, UniformNoiseAttack
from mdrc_rl.transforms.attacks.policy_aware import MADAttack, MinQAttack
from mdrc_rl.transforms.attacks.registry import ATTACKS, register_attack
from mdrc_rl.transforms.attacks.structured import ConstantBiasAttack, PhaseAwareAttack
from mdrc_rl.transforms.attacks.white_box import WhiteBoxPGDAttack, differentiable_defense

for _module in _pkgutil.iter_modules(__path__):
    _importlib.import_module(f"{__name__}.{_module.name}")

__all__ = [
    "ATTACKS",
    "attack_label",
    "make_attack",
    "register_attack",
    "differentiable_defense",
    "ConstantBiasAttack",
    "DetectorEnvelope",
    "EvasionAttack",
    "FaultDetector",
    "GainAttack",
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

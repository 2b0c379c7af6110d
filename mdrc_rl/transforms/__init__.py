"""Transforms on the sensed state: attacks, sensor faults and the MDRC recovery.

Examples:
    >>> from mdrc_rl.transforms import GaussianNoiseAttack
    >>> GaussianNoiseAttack(scale=3.5, seed=0)
    GaussianNoiseAttack(scale=3.5)
"""

from mdrc_rl.diffusion.checkpoint import load_recovery, save_recovery
from mdrc_rl.transforms import attacks
from mdrc_rl.transforms.attacks import *  # noqa: F403 - the attacks are this package's API
from mdrc_rl.transforms.history import RecordRecovered, RecoveryHistory
from mdrc_rl.transforms.mdrc import MDRCDefense
from mdrc_rl.transforms.projection import ModelFeatures
from mdrc_rl.transforms.recovery import MDRCRecovery
from mdrc_rl.transforms.recovery_baselines import (
    KalmanRecovery,
    LastValueHold,
    UpstreamInterpolation,
    ZeroFill,
)
from mdrc_rl.transforms.sanity import AbsurdReadingClamp, SensorSanityCheck
from mdrc_rl.transforms.trust import ConsistencyCheck, StuckZeroCheck, TrustBox

__all__ = [
    *attacks.__all__, "AbsurdReadingClamp", "ConsistencyCheck", "KalmanRecovery", "LastValueHold", "MDRCDefense", "MDRCRecovery", "ModelFeatures",
    "RecordRecovered", "RecoveryHistory", "SensorSanityCheck", "StuckZeroCheck", "TrustBox", "load_recovery", "save_recovery",
    "UpstreamInterpolation", "ZeroFill",
]

"""Transforms on the sensed state: attacks and sensor faults (recovery joins them later).

Examples:
    >>> from mdrc_rl.transforms import GaussianNoiseAttack
    >>> GaussianNoiseAttack(scale=3.5, seed=0)
    GaussianNoiseAttack(scale=3.5)
"""

from mdrc_rl.transforms import attacks
from mdrc_rl.transforms.attacks import *  # noqa: F403 - the attacks are this package's API

__all__ = list(attacks.__all__)

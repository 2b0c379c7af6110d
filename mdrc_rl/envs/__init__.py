"""SUMO environments: :class:`TrafficSignalEnv`, observation features and metrics."""

from mdrc_rl.configs.groups import FEATURES
from mdrc_rl.envs.features import DEFAULT_FEATURES
from mdrc_rl.envs.metrics import EpisodeMetrics
from mdrc_rl.envs.simulation import SumoError, SumoInputError, active_simulation
from mdrc_rl.envs.traffic_signal_env import TrafficSignalEnv
from mdrc_rl.layout import CHANNEL_NAMES, PHASES_4, PHASES_8

__all__ = [
    "CHANNEL_NAMES",
    "DEFAULT_FEATURES",
    "FEATURES",
    "PHASES_4",
    "PHASES_8",
    "EpisodeMetrics",
    "SumoError",
    "SumoInputError",
    "TrafficSignalEnv",
    "active_simulation",
]

"""Offline collection: multi-city TorchRL collectors into one on-disk replay buffer per city.

:func:`collect` / :func:`collect_city` write :class:`CityBuffer` folders
(``runs/buffers/<city>/``); :func:`load_training_data` reads a buffer folder or a legacy
trajectory file (:func:`load_trajectories`) into the same dict.
"""

from mdrc_rl.collectors.buffers import (
    CityBuffer,
    buffer_settings,
    episode_settings,
    load_training_data,
)
from mdrc_rl.collectors.collect import AvailablePhaseExploration, collect, collect_city
from mdrc_rl.collectors.trajectories import (
    collect_trajectories,
    load_trajectories,
    save_trajectories,
)

__all__ = [
    "AvailablePhaseExploration",
    "CityBuffer",
    "buffer_settings",
    "collect",
    "collect_city",
    "collect_trajectories",
    "episode_settings",
    "load_training_data",
    "load_trajectories",
    "save_trajectories",
]

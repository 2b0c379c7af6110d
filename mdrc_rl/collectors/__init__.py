"""Offline collection of sensor trajectories for training the recovery model."""

from mdrc_rl.collectors.trajectories import (
    collect_trajectories,
    load_trajectories,
    save_trajectories,
)

__all__ = ["collect_trajectories", "load_trajectories", "save_trajectories"]

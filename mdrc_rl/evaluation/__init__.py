"""Closed-loop runs, result tables and (later) experiment grids."""

from mdrc_rl.evaluation.closed_loop import run_episode
from mdrc_rl.evaluation.tables import format_metrics_table

__all__ = ["format_metrics_table", "run_episode"]

"""Runs: a config resolved into scenario, env, controller and defense and their identity;
the closed-loop episode; the result store; grids of episodes through it.

This layer sits under collectors, trainers and the studies: nothing in it imports them.
Its names load on first use, so ``mdrc_rl.runs.config`` (composing a command's config)
does not pull in TorchRL.
"""

from __future__ import annotations

import importlib

_EXPORTS = {"run_episode": "mdrc_rl.runs.episode", "format_metrics_table": "mdrc_rl.runs.tables",
            "ResultStore": "mdrc_rl.runs.store", "run_grid": "mdrc_rl.runs.grid", "load_config": "mdrc_rl.runs.config"}  # fmt: skip
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'mdrc_rl.runs' has no attribute {name!r}")

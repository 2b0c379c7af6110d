"""Checks of a composed command config that a type alone cannot express, run before any work.

Examples:
    >>> from mdrc_rl.runs.config import load_config
    >>> check_command("simulate", load_config("simulate", ["env.episode_seconds=0"]))
    Traceback (most recent call last):
    ...
    ValueError: env.episode_seconds must be null (the scenario's length) or between 15 and 604800 s, got 0.0
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from omegaconf import DictConfig

from mdrc_rl.configs import resolve_option
from mdrc_rl.limits import MAX_ATTACK_SCALE, MAX_EPISODE_SECONDS, MAX_SEED

_OUTPUT_FILES = ("out", "report")
_OUTPUT_DIRS = ("store", "figures_dir", "out_dir")


def check_seed(key: str, value) -> None:
    """A seed SUMO and torch accept."""
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_SEED:
        raise ValueError(f"{key} must be an integer in [0, {MAX_SEED}] (SUMO's seed range), got {value!r}")


def check_env(env) -> None:
    """Env settings in their ranges (decision interval, yellow, phases, episode length, features)."""
    if not 1 <= env.decision_interval <= 3600:
        raise ValueError(f"env.decision_interval must be in [1, 3600] s, got {env.decision_interval}")
    if not 0 <= env.yellow < env.decision_interval:
        raise ValueError(f"env.yellow must be >= 0 and below env.decision_interval ({env.decision_interval}), got {env.yellow}")
    if not 2 <= env.n_phases <= 8:
        raise ValueError(f"env.n_phases must be in [2, 8], got {env.n_phases}")
    seconds = env.episode_seconds
    if seconds is not None and not env.decision_interval <= seconds <= MAX_EPISODE_SECONDS:
        raise ValueError(f"env.episode_seconds must be null (the scenario's length) or between "
                         f"{env.decision_interval} and {MAX_EPISODE_SECONDS} s, got {seconds}")  # fmt: skip
    if not env.features:
        raise ValueError("env.features must name at least one feature")


def check_groups(cfg: DictConfig) -> None:
    """The ``attack`` and ``defense`` options as the run builds them: their fields, types and ranges.

    Checked here as well as where the objects are built, so ``--show-config`` refuses what
    the run would (``+defense.steps=8`` with no defense, ``attack.scale=1e30``).
    """
    for group in ("attack", "defense"):
        if group not in cfg or not isinstance(cfg[group], DictConfig):
            continue
        resolved = resolve_option(group, cfg[group])
        if group != "attack":
            continue
        scale = resolved.get("scale")
        if scale is not None and not 0 <= scale <= MAX_ATTACK_SCALE:
            raise ValueError(f"attack.scale must be a number in [0, {MAX_ATTACK_SCALE:g}] (sensor units), got {scale:g}")
        detector = resolved.get("detector") or {}
        if not 0 <= detector.get("recall", 1.0) <= 1:
            raise ValueError(f"attack.detector.recall must be in [0, 1] (a share of failed channels), got {detector['recall']}")
        if not 0 < detector.get("precision", 1.0) <= 1:
            raise ValueError(f"attack.detector.precision must be in (0, 1], got {detector['precision']}")


def check_writable(key: str, path: str | None, directory: bool = False) -> None:
    """``path`` (a file, or a directory) can be written: checked before a long run, not after."""
    if path is None:
        return
    target = Path(path)
    if not directory and target.is_dir():
        raise ValueError(f"{key}={path} is a directory; expected a file path")
    if directory and target.exists() and not target.is_dir():
        raise ValueError(f"{key}={path} is a file; expected a directory")
    parent = target if directory else target.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    try:  # a real write: os.access says yes to root on read-only and virtual file systems
        with tempfile.TemporaryFile(dir=parent):
            pass
    except OSError as err:
        raise ValueError(f"{key}={path} cannot be written: {parent} refuses new files ({err.strerror})") from err
    if not directory and target.exists() and not os.access(target, os.W_OK):
        raise ValueError(f"{key}={path} cannot be written (the file is read-only)")


def check_command(command: str, cfg: DictConfig) -> DictConfig:
    """Every check that applies to the command's config; returns it unchanged."""
    if "env" in cfg:
        check_env(cfg.env)
    check_groups(cfg)
    for key in ("seed", "recording_seed"):
        if key in cfg:
            check_seed(key, cfg[key])
    for key in ("seeds", "seeds_large", "collect_seeds"):
        if key in cfg:
            if not cfg[key]:
                raise ValueError(f"{key} must list at least one seed")
            for s in cfg[key]:
                check_seed(key, s)
    for key in _OUTPUT_FILES:
        if key in cfg:
            check_writable(key, cfg[key])
    for key in _OUTPUT_DIRS:
        if key in cfg:
            check_writable(key, cfg[key], directory=True)
    if command in ("train_controller", "train_recovery") and "episode_seconds" in cfg:
        seconds = cfg.episode_seconds
        if seconds is not None and not 15 <= seconds <= MAX_EPISODE_SECONDS:
            raise ValueError(f"episode_seconds must be null or between 15 and {MAX_EPISODE_SECONDS} s, got {seconds}")
    return cfg

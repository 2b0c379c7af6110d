"""Atomic, weights-only training checkpoints.

Examples:
    >>> import tempfile, pathlib, torch
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "state.pt"
    >>> _ = torch_save_atomic({"round": 3, "w": torch.ones(2)}, path)
    >>> load_training_state(path)["round"]
    3
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch


def torch_save_atomic(state: dict, path: str | Path) -> Path:
    """``torch.save`` to a temporary file, then ``os.replace``: never a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        torch.save(state, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_training_state(path: str | Path) -> dict:
    """Load a training checkpoint with ``weights_only=True``.

    Raises:
        ValueError: the file is corrupt or holds anything but plain data.
    """
    try:
        state = torch.load(Path(path), map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(f"{path} is not a loadable training checkpoint: {err}") from err
    if not isinstance(state, dict) or "round" not in state:
        raise ValueError(f"{path} is not an mdrc_rl training checkpoint")
    return state


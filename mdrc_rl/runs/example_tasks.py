"""Small tasks for the grid runner's tests and benchmark (``mdrc_rl.runs.runner``): no SUMO, seconds at most.

Each is called with a cell's config and returns a JSON-able result. ``attempts`` files (a path in the
config) count the calls across worker processes, so a test can make a task fail, or its worker die, a
given number of times before it succeeds.

Examples:
    >>> square({"x": 3})["y"]
    9
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from pathlib import Path


def square(config: Mapping) -> dict:
    """``{"y": x * x, "pid": ...}`` (the worker's pid), after ``sleep`` seconds (default 0)."""
    time.sleep(float(config.get("sleep", 0.0)))
    return {"y": config["x"] * config["x"], "pid": os.getpid()}


def _attempt(config: Mapping) -> int:
    """This call's number (1, 2, ...) for the config's ``attempts`` file."""
    path = Path(config["attempts"])
    n = int(path.read_text()) + 1 if path.exists() else 1
    path.write_text(str(n))
    return n


def flaky(config: Mapping) -> dict:
    """Raises on the first ``fail`` calls, then is :func:`square`."""
    if _attempt(config) <= int(config["fail"]):
        raise RuntimeError(f"failure on purpose for x={config['x']}")
    return square(config)


def dies(config: Mapping) -> dict:
    """Its worker process exits at once on the first ``fail`` calls (as if killed), then is :func:`square`."""
    if _attempt(config) <= int(config["fail"]):
        os._exit(3)
    return square(config)


def allocate(config: Mapping) -> dict:
    """Holds ``mb`` MiB of fresh memory for a moment, then is :func:`square` (a cell that needs memory)."""
    block = bytearray(int(config["mb"]) * 2**20)
    block[-1] = 1
    return square(config)

"""Atomic file writes: a crash never leaves a half-written result."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_json_atomic(path: str | Path, data) -> Path:
    """Write ``data`` as JSON to ``path`` through a temporary file and ``os.replace``.

    Examples:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "m.json"
        >>> write_json_atomic(p, {"att": 1.5}).read_text()
        '{\\n  "att": 1.5\\n}\\n'
    """
    return write_text_atomic(path, json.dumps(data, indent=2) + "\n")


def load_plain(path: str | Path, fmt: str, what: str) -> dict:
    """Load a file of ours (``{"format": fmt, ...}``) with ``weights_only=True``.

    Raises:
        ValueError: the file is missing, corrupt, holds anything but plain data, or is not
            a ``fmt`` file; ``what`` names the kind of file in the message.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no {what} at {path}")
    import torch

    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # corrupt zip, pickled code, truncated file, ...
        raise ValueError(f"{path} is not a loadable {what}: {err}") from err
    if not isinstance(data, dict) or data.get("format") != fmt:
        raise ValueError(f"{path} is not an mdrc_rl {what} (format {fmt!r} expected)")
    return data

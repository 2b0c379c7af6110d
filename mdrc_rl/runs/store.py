"""The result store: every computed result keyed by the hash of its fully resolved config.

A record is one JSON file holding the config that produced it, the result, the package
version and the git commit (when the package runs from a checkout). Its key is the sha256
of the config's canonical JSON, so any setting that changes (an attack scale in the third
decimal, an MDRC option, a checkpoint's content, an env setting, a seed) gives another key
and the run is computed again. A record is reused only when the config stored inside it
equals the requested one; labels are for display only.

Files: ``<root>/<kind>/<label>--<key[:16]>.json``, written atomically, so a killed grid
resumes where it stopped and never leaves a half-written record. Large artefacts (recorded
trajectories) live beside their record as ``<label>--<key[:16]>.pt``; the record holds the
artefact's sha256, and an artefact that does not match is never reused.

Examples:
    >>> import tempfile
    >>> store = ResultStore(tempfile.mkdtemp())
    >>> cfg = {"scenario": "grid2x2", "seed": 0, "attack": {"name": "gaussian", "scale": 3.54}}
    >>> store.get("episode", cfg) is None
    True
    >>> _ = store.put("episode", cfg, {"att": 101.5}, label="grid2x2__gaussian_3.5")
    >>> store.get("episode", cfg)["att"]
    101.5
    >>> store.get("episode", {**cfg, "attack": {"name": "gaussian", "scale": 3.5}}) is None
    True
"""

from __future__ import annotations

import datetime
import functools
import hashlib
import json
import math
import re
import subprocess
from collections.abc import Callable, Mapping
from pathlib import Path

from mdrc_rl.io import write_json_atomic

FORMAT = "mdrc_rl.record"
FORMAT_VERSION = 1
_LABEL_SAFE = re.compile(r"[^A-Za-z0-9_.=+-]+")


def _plain(value):
    """Config values as JSON types: tuples as lists, keys as strings; NaN / inf refused."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"a config value must be finite to be stored, got {value}")
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"a stored config holds plain values only, got {type(value).__name__}: {value!r}")


def canonical(config: Mapping) -> str:
    """The canonical JSON text of a config (sorted keys, no whitespace).

    Examples:
        >>> canonical({"b": (1, 2), "a": 0.5})
        '{"a":0.5,"b":[1,2]}'
    """
    return json.dumps(_plain(config), sort_keys=True, separators=(",", ":"))


def config_key(config: Mapping) -> str:
    """sha256 hex digest of the canonical config."""
    return hashlib.sha256(canonical(config).encode()).hexdigest()


@functools.cache
def file_sha256(path: str | Path, _mtime_ns: int | None = None) -> str:
    """sha256 hex digest of a file's bytes (cached per path and modification time)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def checkpoint_sha256(path: str | Path) -> str:
    """sha256 of a checkpoint file, for a config (``ValueError`` when it does not exist)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"no checkpoint at {path}")
    return file_sha256(str(path.resolve()), path.stat().st_mtime_ns)


@functools.lru_cache(maxsize=1)
def provenance() -> dict:
    """The package version and, from a git checkout, the commit (with ``+dirty``)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        pkg = version("mdrc_rl")
    except PackageNotFoundError:  # pragma: no cover - running from a bare source tree
        pkg = "unknown"
    commit = None
    root = Path(__file__).resolve().parents[2]
    if (root / ".git").exists():
        try:
            head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
            dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=10)  # fmt: skip
            if head.returncode == 0:
                commit = head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
        except (OSError, subprocess.SubprocessError):
            commit = None
    return {"mdrc_rl_version": pkg, "git_commit": commit}


class ResultStore:
    """Records of computed results under ``root``, keyed by their config.

    Args:
        root: The store's directory (created on the first write).
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def path(self, kind: str, config: Mapping, label: str = "", suffix: str = ".json") -> Path:
        """Where the record (or, with ``suffix='.pt'``, the artefact) of a config lives."""
        if not re.fullmatch(r"[a-z_]+", kind):
            raise ValueError(f"a record kind is lower-case letters and '_', got {kind!r}")
        safe = _LABEL_SAFE.sub("_", label).strip("_")[:120]
        name = f"{safe}--{config_key(config)[:16]}" if safe else config_key(config)[:16]
        return self.root / kind / f"{name}{suffix}"

    def _find(self, kind: str, config: Mapping) -> Path | None:
        """The record file of ``config`` whatever label it was stored under."""
        matches = sorted((self.root / kind).glob(f"*{config_key(config)[:16]}.json"))
        return matches[0] if matches else None

    def record(self, kind: str, config: Mapping) -> dict | None:
        """The whole record of ``config`` (None when absent or made by another config)."""
        path = self._find(kind, config)
        if path is None:
            return None
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return None  # unreadable: recomputed and rewritten
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            return None
        if canonical(data.get("config", {})) != canonical(config):
            return None  # same hash prefix, other settings: never reused
        return data

    def get(self, kind: str, config: Mapping) -> dict | None:
        """The stored result of ``config``, or None."""
        data = self.record(kind, config)
        return None if data is None else data["result"]

    def put(self, kind: str, config: Mapping, result, label: str = "", **extra) -> dict:
        """Store ``result`` for ``config`` (atomically, replacing any record of it)."""
        record = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "key": config_key(config),
            "label": label,
            "config": _plain(config),
            **provenance(),
            "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            **extra,
            "result": result,
        }
        old = self._find(kind, config)
        path = write_json_atomic(self.path(kind, config, label), record)
        if old is not None and old != path:
            old.unlink(missing_ok=True)
        return record

    def get_or_compute(self, kind: str, config: Mapping, compute: Callable[[], object], label: str = ""):
        """The stored result of ``config``, computed and stored first when missing."""
        found = self.get(kind, config)
        if found is not None:
            return found
        result = compute()
        self.put(kind, config, result, label)
        return result

    # -------------------------------------------------------------- artefacts
    def artefact(self, kind: str, config: Mapping) -> Path | None:
        """The artefact file of ``config`` if its record exists and its bytes match."""
        data = self.record(kind, config)
        if data is None:
            return None
        path = self._find(kind, config).with_suffix(".pt")
        if not path.is_file() or file_sha256(str(path), path.stat().st_mtime_ns) != data.get("artefact_sha256"):
            return None
        return path

    def put_artefact(self, kind: str, config: Mapping, write: Callable[[Path], Path], label: str = "", summary=None) -> Path:
        """Write an artefact with ``write(path)`` (atomic), then its record; return its path."""
        path = self.path(kind, config, label, suffix=".pt")
        path.parent.mkdir(parents=True, exist_ok=True)
        write(path)
        self.put(kind, config, summary or {}, label, artefact_sha256=file_sha256(str(path), path.stat().st_mtime_ns))
        return path

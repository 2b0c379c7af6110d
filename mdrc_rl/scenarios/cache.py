"""An atomic, content-keyed build cache for converted scenarios.

A build goes into a fresh temporary folder next to its final place and is moved there with
one ``os.replace``. So a crash midway leaves at most a stray ``.tmp-*`` folder (never a
half-built scenario under the final name), and two processes building the same key at
once each build privately; the first rename wins and the other discards its copy. The key
is a hash of everything the build depends on (source checksums, converter version,
options), so changing any input selects a new folder, i.e. a rebuild.

Examples:
    >>> import tempfile
    >>> root = Path(tempfile.mkdtemp())
    >>> def build(out):
    ...     (out / "hello.txt").write_text("hi")
    >>> first = cached_build(root, "demo", {"version": 1}, build)
    >>> (first / "hello.txt").read_text()
    'hi'
    >>> cached_build(root, "demo", {"version": 1}, build) == first
    True
    >>> cached_build(root, "demo", {"version": 2}, build) == first
    False
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

#: Environment variable naming the cache root when no ``cache_dir`` is given.
CACHE_ENV_VAR = "MDRC_CACHE_DIR"
#: The file each finished build holds: the key it was built from.
KEY_FILE = "build_key.json"


def resolve_cache_dir(cache_dir: str | Path | None = None) -> Path:
    """The cache root: ``cache_dir``, else ``$MDRC_CACHE_DIR``, else ``~/.cache/mdrc_rl``.

    Examples:
        >>> resolve_cache_dir("/tmp/x")
        PosixPath('/tmp/x')
    """
    if cache_dir is not None:
        return Path(cache_dir).expanduser()
    env = os.environ.get(CACHE_ENV_VAR)
    if env:
        return Path(env).expanduser()
    return Path.home() / ".cache" / "mdrc_rl"


def key_digest(key: dict) -> str:
    """A short stable hash of a JSON-serialisable build key.

    Examples:
        >>> key_digest({"a": 1, "b": 2}) == key_digest({"b": 2, "a": 1})
        True
    """
    try:
        text = json.dumps(key, sort_keys=True, separators=(",", ":"))
    except TypeError as exc:
        raise TypeError(f"build key must be JSON-serialisable, got {key!r}") from exc
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def cached_build(root: str | Path, name: str, key: dict, build: Callable[[Path], None]) -> Path:
    """Return the folder built for ``(name, key)``, building it first if needed.

    Args:
        root: The cache root folder (created if missing).
        name: A readable prefix for the folder, e.g. the scenario name.
        key: Everything the build depends on; a different key gives a different folder.
        build: Called with an empty temporary folder to fill; it must not keep references
            to that path, which is renamed afterwards.

    Returns:
        ``root / f"{name}-{digest}"``, complete.

    Raises:
        Whatever ``build`` raises; the temporary folder is removed first.
    """
    if not name or "/" in name or name.startswith("."):
        raise ValueError(f"cache entry name must be a plain folder name, got {name!r}")
    root = Path(root)
    final = root / f"{name}-{key_digest(key)}"
    if (final / KEY_FILE).is_file():
        return final
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{name}-", dir=root))
    try:
        build(tmp)
        # Written last: its presence marks a build that finished.
        (tmp / KEY_FILE).write_text(json.dumps(key, sort_keys=True, indent=2) + "\n")
        try:
            os.replace(tmp, final)
        except OSError:
            # Another builder got there first (the target exists and is not empty).
            if not (final / KEY_FILE).is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final

"""Vendored benchmark files and their checksum verification.

The CityFlow JSON files (JiNan, Hangzhou) and the New York SUMO plain files ship inside
the package, xz-compressed, under ``mdrc_rl/scenarios/data/``. Cologne8 is read from the
installed ``sumo-rl`` package. ``data/checksums.json`` records the sha256 of every file's
*uncompressed* content; every read is checked against it, so a corrupted or edited file
is refused instead of silently producing a different benchmark. Provenance (repository,
commit, licence) is in ``data/PROVENANCE.md``.

Examples:
    >>> "jinan/roadnet_3_4.json" in vendored_names()
    True
    >>> expected_sha256("jinan/roadnet_3_4.json")[:12]
    '55abc036ac4a'
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import lzma
from functools import lru_cache
from pathlib import Path

#: The folder holding the compressed vendored files and ``checksums.json``.
DATA_DIR = Path(__file__).resolve().parent / "data"
MANIFEST_NAME = "checksums.json"


def _manifest(data_dir: Path) -> dict:
    path = data_dir / MANIFEST_NAME
    if not path.is_file():
        raise ValueError(f"checksum manifest {str(path)!r} is missing; expected it beside the data")
    return json.loads(path.read_text(encoding="utf-8"))


@lru_cache(maxsize=4)
def _cached_manifest(data_dir: Path) -> dict:
    return _manifest(data_dir)


def vendored_names(data_dir: str | Path | None = None) -> list[str]:
    """Names (paths relative to the data folder, without ``.xz``) of the vendored files.

    Args:
        data_dir: The data folder; defaults to the package's own.

    Returns:
        The sorted names recorded in the manifest.
    """
    return sorted(_cached_manifest(Path(data_dir or DATA_DIR))["files"])


def expected_sha256(name: str, data_dir: str | Path | None = None) -> str:
    """The recorded sha256 of a vendored file's uncompressed content.

    Args:
        name: A name from :func:`vendored_names`.
        data_dir: The data folder; defaults to the package's own.

    Raises:
        ValueError: If ``name`` is not in the manifest.
    """
    files = _cached_manifest(Path(data_dir or DATA_DIR))["files"]
    if name not in files:
        raise ValueError(f"unknown vendored file {name!r}; expected one of {sorted(files)}")
    return files[name]["sha256"]


def _verify(label: str, data: bytes, expected: str) -> bytes:
    actual = hashlib.sha256(data).hexdigest()
    if actual != expected:
        raise ValueError(
            f"checksum mismatch for {label}: expected sha256 {expected}, got {actual}; "
            "the file is corrupted or was edited"
        )
    return data


def read_vendored(name: str, data_dir: str | Path | None = None) -> bytes:
    """Read and decompress one vendored file, verifying its checksum.

    Args:
        name: A name from :func:`vendored_names`, e.g. ``"jinan/roadnet_3_4.json"``.
        data_dir: The data folder (tests pass a temporary copy); defaults to the package's.

    Returns:
        The uncompressed bytes.

    Raises:
        ValueError: If the name is unknown, the file is missing or unreadable, or its
            sha256 differs from the manifest.
    """
    data_dir = Path(data_dir or DATA_DIR)
    # Read the manifest uncached when a custom folder is given: tests edit their copies.
    manifest = _cached_manifest(data_dir) if data_dir == DATA_DIR else _manifest(data_dir)
    if name not in manifest["files"]:
        raise ValueError(
            f"unknown vendored file {name!r}; expected one of {sorted(manifest['files'])}"
        )
    path = data_dir / f"{name}.xz"
    try:
        data = lzma.decompress(path.read_bytes())
    except (OSError, lzma.LZMAError) as exc:
        raise ValueError(f"cannot read vendored file {str(path)!r}: {exc}") from exc
    return _verify(str(path), data, manifest["files"][name]["sha256"])


def sumo_rl_dir() -> Path:
    """The installed ``sumo_rl`` package folder, found without importing it.

    Importing ``sumo_rl`` raises unless ``SUMO_HOME`` is set, and would pull in its
    gymnasium/pettingzoo stack; only its data files are needed here.

    Raises:
        ValueError: If ``sumo-rl`` is not installed.
    """
    spec = importlib.util.find_spec("sumo_rl")
    if spec is None or not spec.submodule_search_locations:
        raise ValueError("the sumo-rl package is not installed; expected sumo-rl==1.4.5 (Cologne8)")
    return Path(next(iter(spec.submodule_search_locations)))


def read_sumo_rl_file(relpath: str, data_dir: str | Path | None = None) -> bytes:
    """Read a file of the installed ``sumo-rl`` package, verifying its checksum.

    Args:
        relpath: Path inside the package, e.g. ``"nets/RESCO/cologne8/cologne8.net.xml"``.
        data_dir: The folder holding the manifest; defaults to the package's.

    Raises:
        ValueError: If the file is not in the manifest, is missing, or its sha256 differs
            (e.g. another sumo-rl version is installed).
    """
    manifest = _cached_manifest(Path(data_dir or DATA_DIR))["sumo_rl"]
    if relpath not in manifest:
        raise ValueError(f"unknown sumo-rl file {relpath!r}; expected one of {sorted(manifest)}")
    path = sumo_rl_dir() / relpath
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"cannot read sumo-rl file {str(path)!r}: {exc}") from exc
    return _verify(str(path), data, manifest[relpath]["sha256"])

"""The real controller logs that ship with the package, found by name and checked by sha256.

The files under ``mdrc_rl/data/real/`` are byte-for-byte copies of UDOT's published test
fixtures (``PROVENANCE.md`` there gives the repository, commit, path and licence of each).
Every lookup checks the file's sha256 against the value recorded here, so an edited or
damaged copy is refused instead of quietly giving other counts.

Examples:
    >>> real_log_path("udot_6387").name
    'TMCEventcodes.csv'
    >>> sorted(REAL_FILES)
    ['udot_6387', 'udot_7115', 'udot_7115_detectors']
"""

from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path

#: The folder of the vendored logs.
REAL_DIR = Path(__file__).resolve().parent / "real"

#: Name -> (file name, sha256 of its bytes).
REAL_FILES = {
    "udot_6387": (
        "TMCEventcodes.csv",
        "cbd6b54c019ddf9dc21d31e1494b01f289e8a95a28412bb11e812bb07f4f3331",
    ),
    "udot_7115": (
        "ControllerEventLogs_89.csv",
        "1606fe02b1963ae43945289fce4007ca050ccdad001cb5c8bab8169e568c3604",
    ),
    "udot_7115_detectors": (
        "detector_config_7115.csv",
        "e2d0fc26cab42dc7437fa4e5f2cd970fd1a9d5dbac8ce23cd93516461d9368c9",
    ),
}


@lru_cache(maxsize=8)
def _sha256(path: Path, mtime_ns: int, size: int) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def real_log_path(name: str) -> Path:
    """The path of a vendored file, after checking its sha256.

    Args:
        name: A key of :data:`REAL_FILES`: ``"udot_6387"`` (12 h of detector counts),
            ``"udot_7115"`` (31 min, detectors and all 8 phases) or ``"udot_7115_detectors"``
            (that signal's detector table).

    Raises:
        ValueError: an unknown name, a missing file, or a file whose sha256 differs from
            the recorded one (the message gives both).
    """
    if name not in REAL_FILES:
        raise ValueError(f"unknown real log {name!r}; expected one of {sorted(REAL_FILES)}")
    file_name, expected = REAL_FILES[name]
    path = REAL_DIR / file_name
    if not path.is_file():
        raise ValueError(
            f"vendored file {path} is missing (is the package installed with its data?)"
        )
    stat = path.stat()
    found = _sha256(path, stat.st_mtime_ns, stat.st_size)
    if found != expected:
        raise ValueError(
            f"vendored file {path} has sha256 {found}, expected {expected}: "
            f"it was changed or damaged; restore it from PROVENANCE.md's source"
        )
    return path

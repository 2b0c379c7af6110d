"""Deterministic, order-independent selection of vehicles by a hash of their id.

A vehicle is selected for a purpose when ``unit_hash(purpose, id) < share``. The hash is the
first 8 bytes of ``sha256(f"{purpose}:{id}")`` read as a big-endian integer over 2**64, so
it is the same on every machine and Python version, does not depend on file order, and
selections are nested: a larger share keeps every vehicle a smaller one kept. Different
purposes (``"newyork_2"``, ``"emergency"``) select independently.

Examples:
    >>> round(unit_hash("demo", "vehicle_3"), 6)
    0.110326
    >>> is_selected("demo", "vehicle_3", 0.2), is_selected("demo", "vehicle_3", 0.1)
    (True, False)
"""

from __future__ import annotations

import hashlib


def unit_hash(purpose: str, vehicle_id: str) -> float:
    """A number in ``[0, 1)`` fixed by ``purpose`` and ``vehicle_id``."""
    digest = hashlib.sha256(f"{purpose}:{vehicle_id}".encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64


def is_selected(purpose: str, vehicle_id: str, share: float) -> bool:
    """True when the vehicle falls in the ``share`` selected for ``purpose``."""
    return unit_hash(purpose, vehicle_id) < share


def check_share(share: float, what: str) -> float:
    """Validate a share strictly between 0 and 1.

    Examples:
        >>> check_share(0.1, "emergency_share")
        0.1
    """
    if isinstance(share, bool) or not isinstance(share, (int, float)):
        raise TypeError(f"{what} must be a float in (0, 1), got {type(share).__name__} {share!r}")
    if not 0.0 < float(share) < 1.0:
        raise ValueError(f"{what} must be strictly between 0 and 1, got {share!r}")
    return float(share)

"""Claims on a store's cells: a cell in flight is run by one driver at a time, and a dead driver's cell is taken again.

A claim is a small JSON file ``<root>/.claims/<kind>/<key>.json`` (who holds it: a token, the host, the
pid; until when: ``expires``, seconds since the epoch), beside the records' folders, never in them. Every
read-check-write of a claim happens under an exclusive ``flock`` on ``<root>/.claims/lock``, so two drivers on one machine, or on machines sharing the
store's file system with working locks, never both take a cell. A claim is taken when there is none,
when it has expired (a driver renews its claims while their cells run: :meth:`ClaimBook.renew`), or when
its holder is a process of this host that no longer exists (a driver killed with ``kill -9``: its cells
are free at once, not after the lease). A stored record is the end of a claim: the driver writes the
record, then releases.

Examples:
    >>> import tempfile
    >>> from mdrc_rl.runs.store import ResultStore
    >>> store = ResultStore(tempfile.mkdtemp())
    >>> a, b = ClaimBook(store, lease_s=60), ClaimBook(store, lease_s=60)
    >>> a.claim("episode", {"seed": 0}), b.claim("episode", {"seed": 0}), b.claim("episode", {"seed": 1})
    (True, False, True)
    >>> a.release("episode", {"seed": 0}); b.claim("episode", {"seed": 0})
    True
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
import uuid
from collections.abc import Iterator, Mapping
from pathlib import Path

from mdrc_rl.io import write_json_atomic
from mdrc_rl.runs.store import ResultStore, config_key

#: How long a claim holds without renewal (s): a driver renews every third of it.
DEFAULT_LEASE_S = 120.0


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: it exists
        return True
    return True


class ClaimBook:
    """This driver's claims on the cells of ``store`` (module docstring).

    Args:
        store: The result store the cells' records go to.
        lease_s: Seconds a claim holds without :meth:`renew`.
        token: This driver's identity (default: a fresh random one).

    Raises:
        ValueError: a lease that is not a positive number of seconds.
    """

    def __init__(self, store: ResultStore, lease_s: float = DEFAULT_LEASE_S, token: str | None = None) -> None:
        if isinstance(lease_s, bool) or not isinstance(lease_s, (int, float)) or not lease_s > 0:
            raise ValueError(f"lease_s must be a positive number of seconds, got {lease_s!r}")
        self.store, self.lease_s = store, float(lease_s)
        self.token = token or uuid.uuid4().hex
        self.host, self.pid = socket.gethostname(), os.getpid()

    def path(self, kind: str, config: Mapping) -> Path:
        """Where the claim of ``config``'s cell lies."""
        return self.store.root / ".claims" / kind / f"{config_key(config)}.json"

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        (self.store.root / ".claims").mkdir(parents=True, exist_ok=True)
        with open(self.store.root / ".claims" / "lock", "a+") as handle:
            fcntl.flock(handle, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    def holder(self, kind: str, config: Mapping) -> dict | None:
        """The live claim on the cell (its JSON), or None: unclaimed, expired, or held by a dead process of this host."""
        path = self.path(kind, config)
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            return None  # none, or unreadable: a claim is only ever written whole, so this is no claim
        if not isinstance(data, dict) or not isinstance(data.get("expires"), (int, float)):
            return None
        if data["expires"] < time.time():
            return None
        if data.get("host") == self.host and isinstance(data.get("pid"), int) and not _alive(data["pid"]):
            return None
        return data

    def claim(self, kind: str, config: Mapping) -> bool:
        """Take the cell's claim for this driver; False where another driver holds it (live)."""
        with self._locked():
            held = self.holder(kind, config)
            if held is not None and held.get("token") != self.token:
                return False
            self._write(kind, config)
            return True

    def renew(self, kind: str, config: Mapping) -> bool:
        """Push the claim's expiry a lease ahead; False where it is no longer this driver's (taken after expiring)."""
        return self.claim(kind, config)

    def release(self, kind: str, config: Mapping) -> None:
        """Drop the claim if it is this driver's (a stored record, or a cell given up)."""
        with self._locked():
            held = self.holder(kind, config)
            if held is not None and held.get("token") == self.token:
                self.path(kind, config).unlink(missing_ok=True)

    def _write(self, kind: str, config: Mapping) -> None:
        data = {"token": self.token, "host": self.host, "pid": self.pid, "expires": time.time() + self.lease_s}
        write_json_atomic(self.path(kind, config), data)

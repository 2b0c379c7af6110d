"""Atomic file writes, safe loads, safe names and a writer lock: a crash never leaves a half-written result.

Every write goes to a temporary file in the target's directory, is flushed to disk, given
the permissions a plain ``open()`` would give (``0o666`` minus the umask; the temporary
file itself is private) and moved over the target with ``os.replace``. If anything fails
on the way, the temporary file is removed and the old file is left as it was.

A name a user gives that becomes part of a path (a run's ``--name``, a city's label, a
shipped model's or controller's name) goes through :func:`safe_name` first: one file-name
component, so it can never reach outside the folder it is joined to.

Examples:
    >>> import tempfile, pathlib, torch
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> write_text_atomic(folder / "a.md", "# done\\n").read_text()
    '# done\\n'
    >>> torch.load(torch_save_atomic({"w": torch.ones(2)}, folder / "s.pt"))["w"].tolist()
    [1.0, 1.0]
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

#: The longest name :func:`safe_name` accepts (file systems allow 255 bytes; labels and suffixes are added).
MAX_NAME = 120


def current_umask() -> int:
    """The process umask, read without changing it where the OS allows (Linux ``/proc``)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    # No read-only query elsewhere: set and restore at once. The umask is process-global,
    # so a file another thread creates in between gets mode 0o666 / 0o777.
    mask = os.umask(0)
    os.umask(mask)
    return mask


def replace_atomic(path: str | Path, write: Callable[[BinaryIO], object]) -> Path:
    """Create ``path`` with ``write(fh)`` on a temporary binary file, then ``os.replace``.

    Args:
        path: The file to create or replace (parent folders are created).
        write: Writes the content to the open binary file it is given.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp creates 0o600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return replace_atomic(path, lambda fh: fh.write(text.encode("utf-8")))


def write_json_atomic(path: str | Path, data) -> Path:
    """Write ``data`` as JSON to ``path`` atomically.

    Examples:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "m.json"
        >>> write_json_atomic(p, {"att": 1.5}).read_text()
        '{\\n  "att": 1.5\\n}\\n'
    """
    return write_text_atomic(path, json.dumps(data, indent=2) + "\n")


def torch_save_atomic(state, path: str | Path) -> Path:
    """``torch.save(state)`` to ``path`` atomically (checkpoints, trajectory files)."""
    import torch

    return replace_atomic(path, lambda fh: torch.save(state, fh))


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


class WriterLock:
    """An exclusive, non-blocking ``flock`` on ``path``, held until :meth:`release` (or the process dies).

    The file holds the holder's pid (for the refusal message) and is removed on release. The
    lock is taken on an open file, so a holder killed with ``kill -9`` releases it at once;
    its file stays behind, and the next writer locks and reuses it. Removing the file on
    release is safe: a writer that locked the removed file sees that ``path`` is no longer
    that file and locks again.

    Args:
        path: The lock file (created when missing; its folder must exist).
        what: What the lock guards, for the refusal message.

    Raises:
        ValueError: another process (or another object of this one) holds the lock; the
            message names its pid.

    Examples:
        >>> import tempfile, pathlib
        >>> path = pathlib.Path(tempfile.mkdtemp()) / ".writer.lock"
        >>> lock = WriterLock(path, "the buffer")
        >>> WriterLock(path, "the buffer")
        Traceback (most recent call last):
        ...
        ValueError: the buffer has a live writer (pid ...; lock file .../.writer.lock); one writer at a time: wait for it to finish or stop it
        >>> lock.release(); path.exists()
        False
    """

    def __init__(self, path: str | Path, what: str) -> None:
        import fcntl

        self.path, self._fd = Path(path), None
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
                os.close(fd)
                raise ValueError(f"{what} has a live writer (pid {holder}; lock file {self.path}); "
                                 "one writer at a time: wait for it to finish or stop it") from None  # fmt: skip
            if self._is_ours(fd):
                break
            os.close(fd)  # its holder removed the file on release: lock the one now there
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd

    def _is_ours(self, fd: int) -> bool:
        try:
            here, held = os.stat(self.path, follow_symlinks=False), os.fstat(fd)
        except FileNotFoundError:
            return False
        return (here.st_dev, here.st_ino) == (held.st_dev, held.st_ino)

    @property
    def held(self) -> bool:
        """Whether this object still holds the lock."""
        return self._fd is not None

    def release(self) -> None:
        """Remove the lock file and release the lock (idempotent)."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            if self._is_ours(fd):
                self.path.unlink()
        finally:
            os.close(fd)

    def __del__(self) -> None:
        with contextlib.suppress(OSError, TypeError):  # at interpreter exit: the process's end releases it anyway
            self.release()


def safe_name(value, option: str) -> str:
    """``value`` if it is one safe file-name component, for the option ``option``.

    A name that becomes part of a path under a chosen folder must stay in that folder: no
    ``/`` or ``\\``, no NUL or other control character, not empty, at most :data:`MAX_NAME`
    characters, and no leading ``.`` (so neither ``..`` nor a hidden name, such as the
    ``.tmp-*`` folders of writes in progress).

    Args:
        value: The name as given.
        option: The option that gave it, for the message (``"--name"``, ``"scenario"``).

    Returns:
        ``value``, unchanged.

    Raises:
        TypeError: ``value`` is not a string.
        ValueError: ``value`` is not a safe file-name component (the message names
            ``option``, the value and what is allowed).

    Examples:
        >>> safe_name("meta_jinan+hangzhou", "--name")
        'meta_jinan+hangzhou'
        >>> safe_name("../../evil", "--name")
        Traceback (most recent call last):
        ...
        ValueError: --name must be a plain file name (1 to 120 characters, no '/', '\\', NUL or control characters, not starting with '.'), got '../../evil'
    """
    if not isinstance(value, str):
        raise TypeError(f"{option} must be a string (a plain file name), got {type(value).__name__}: {value!r}")
    bad = (not value or len(value) > MAX_NAME or value.startswith(".") or "/" in value or "\\" in value
           or any(ord(c) < 32 or ord(c) == 127 for c in value))  # fmt: skip
    if bad:
        raise ValueError(f"{option} must be a plain file name (1 to {MAX_NAME} characters, no '/', '\\', NUL or "
                         f"control characters, not starting with '.'), got {value!r}")  # fmt: skip
    return value

"""The result store: every computed result keyed by the hash of its fully resolved config.

A record is one JSON file holding the config that produced it, the result, the package
version and the git commit (when the package runs from a checkout). Its key is the sha256
of the canonical JSON of the config's :func:`identity`, so any setting that changes (an
attack scale in the third decimal, an MDRC option, a checkpoint's content, an env setting, a
seed) gives another key and the run is computed again. A record is reused only when the
identity of the config stored inside it equals the requested one's; labels are for display
only.

An input given by a file is known by its content, not by where it lies: a config holding a
content hash keeps the path it was read from (for people, and to run the stored config again
where that path holds), but the path is not part of its identity (:func:`identity`), so the
same files under another venv, checkout or working directory find the same record, and an
edited file gets another key.

Files: ``<root>/<kind>/<label>--<key[:16]>.json``, written atomically, so a killed grid
resumes where it stopped and never leaves a half-written record. Large artefacts live beside
their record: a file ``<label>--<key[:16]>.pt`` (a model) or a folder ``<label>--<key[:16]>/``
(a recording: a city buffer, built in a temporary folder and renamed into place); the
record holds the artefact's sha256 (of a folder: :func:`folder_sha256`), and an artefact
that does not match is never reused.

**What is read is checked, and so is the code that made it.** A record is data from disk:
before it is reused it must pass its kind's schema (:mod:`mdrc_rl.runs.records`: the
envelope, the result's required fields, finite non-negative metrics where they must be,
types). A record that does not (unreadable, ``"att": -1``, a ``NaN``, no ``result``, a
string result) is reported with a :class:`RecordWarning` naming its path and what is
wrong, and treated as missing: computed again and replaced. Each kind has a **code
version**, a constant beside the code that computes it (``runs.grid.CODE_VERSION`` for
``episode``, ...), bumped by the change that alters its results; a record holds the version
that made it (a record without one is version 1: every record made before versions existed)
and is reused only by code of the same version; another version is reported
(:class:`RecordWarning`) and computed again. ``git_commit`` is not compared (every commit
would invalidate every record): it says which code made a record, for people
(``scripts/store_provenance.py`` lists a store's records by kind, code version and commit).

Examples:
    >>> import tempfile
    >>> from mdrc_rl.runs.records import example_result
    >>> store = ResultStore(tempfile.mkdtemp())
    >>> cfg = {"scenario": "grid2x2", "seed": 0, "attack": {"name": "gaussian", "scale": 3.54}}
    >>> store.get("episode", cfg) is None
    True
    >>> _ = store.put("episode", cfg, example_result("episode", att=101.5), label="grid2x2__gaussian_3.5")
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
import os
import re
import shutil
import subprocess
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path, PurePath
from typing import Any

from mdrc_rl.io import write_json_atomic
from mdrc_rl.runs.records import FORMAT, FORMAT_VERSION, record_problems

#: The code version of a kind whose computing code names none; every record made before code versions existed is one.
BASE_CODE_VERSION = 1
#: A record file larger than this is not read (the largest committed record is under 4 KB).
MAX_RECORD_BYTES = 16 << 20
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


#: A shipped name (``"jinan_2"``, ``"all_networks"``), as opposed to a path, where a config may hold either.
_NAME = re.compile(r"[A-Za-z0-9_]+")


def identity(config):
    """What keys a config: the config without the paths its content hashes already stand for.

    In a mapping holding ``files_sha256`` (a city given by files: the ``.sumocfg`` or
    ``.net.xml`` and every file SUMO reads, by file name), ``name`` (the path as typed) is
    left out and ``routes`` keep their file names only (their order matters to SUMO, their
    content is in the hashes). In a mapping holding ``checkpoint_sha256``, ``checkpoint``
    (a controller's file) is left out, and so are ``model`` (a defense's) and
    ``transfer_from`` (a controller's source city) when they are paths rather than names.
    Everything else is kept as it is, so a config that names no file has itself as identity
    (and its key is what it always was).

    Examples:
        >>> a = {"scenario": {"name": ".venv/x/grid4x4.sumocfg", "files_sha256": {"grid4x4.sumocfg": "ab"}}}
        >>> b = {"scenario": {"name": "/elsewhere/grid4x4.sumocfg", "files_sha256": {"grid4x4.sumocfg": "ab"}}}
        >>> identity(a)
        {'scenario': {'files_sha256': {'grid4x4.sumocfg': 'ab'}}}
        >>> config_key(a) == config_key(b)
        True
        >>> identity({"name": "mdrc", "model": "docs/m--1f.pt", "checkpoint_sha256": "cd"})
        {'name': 'mdrc', 'checkpoint_sha256': 'cd'}
        >>> identity({"name": "mdrc", "model": "jinan_2", "checkpoint_sha256": "ef"})
        {'name': 'mdrc', 'model': 'jinan_2', 'checkpoint_sha256': 'ef'}
    """
    if isinstance(config, Mapping):
        out = {k: identity(v) for k, v in config.items()}
        if "files_sha256" in out:
            out.pop("name", None)
            if isinstance(out.get("routes"), list):
                out["routes"] = [PurePath(str(r)).name for r in out["routes"]]
        if "checkpoint_sha256" in out:
            out.pop("checkpoint", None)
            for key in ("model", "transfer_from"):
                if isinstance(out.get(key), str) and not _NAME.fullmatch(out[key]):
                    del out[key]
        return out
    if isinstance(config, (list, tuple)):
        return [identity(v) for v in config]
    return config


def config_key(config: Mapping) -> str:
    """sha256 hex digest of the canonical :func:`identity` of a config."""
    return hashlib.sha256(canonical(identity(config)).encode()).hexdigest()


class RecordWarning(UserWarning):
    """A stored record was not reused: invalid (its path and what is wrong), or made by another code version."""


def file_sha256(path: str | Path) -> str:
    """sha256 hex digest of a file's bytes.

    Cached within a process on the file's path, size, modification and change times (ns)
    and inode, so a file rewritten in place, even with its old modification time put back
    (``os.utime``), is hashed again: its change time moved.

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "m.pt"
        >>> _ = path.write_bytes(b"old")
        >>> file_sha256(path)[:12]
        'cba06b5736fa'
    """
    stat = os.stat(path)
    return _file_sha256(str(path), stat.st_size, stat.st_mtime_ns, stat.st_ino, stat.st_ctime_ns)


@functools.lru_cache(maxsize=65536)
def _file_sha256(path: str, size: int, mtime_ns: int, inode: int, ctime_ns: int) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def folder_sha256(path: str | Path) -> str:
    """sha256 of a folder: of each file's path (relative, sorted) and its bytes' sha256.

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> _ = (folder / "a").write_bytes(b"abc")
        >>> before = folder_sha256(folder)
        >>> _ = (folder / "b").write_bytes(b"")
        >>> folder_sha256(folder) != before
        True
    """
    path = Path(path)
    digest = hashlib.sha256()
    for file in sorted(p for p in path.rglob("*") if p.is_file()):
        digest.update(f"{file.relative_to(path).as_posix()}\0{file_sha256(file)}\n".encode())
    return digest.hexdigest()


def checkpoint_sha256(path: str | Path) -> str:
    """sha256 of a checkpoint file (of an ONNX export folder: its files'), for a config (``ValueError`` when it does not exist)."""
    path = Path(path)
    if path.is_dir() and (path / "recovery.json").is_file():  # an ONNX export: keyed by its files' content
        return folder_sha256(path.resolve())
    if not path.is_file():
        raise ValueError(f"no checkpoint at {path}")
    return file_sha256(path.resolve())


#: Where the runs write (pages, records, model artefacts): a change there is output, not code,
#: and whatever of it a result depends on is in its config by sha256.
RESULTS = "docs/results"
#: Settings that would point git at another repository than the one holding the package.
_GIT_ENV = ("GIT_DIR", "GIT_WORK_TREE", "GIT_INDEX_FILE", "GIT_COMMON_DIR", "GIT_CEILING_DIRECTORIES")


def _git(args: list[str], cwd: Path) -> str | None:
    """git's output, or None when it fails (not installed, not a repository, too slow)."""
    env = {k: v for k, v in os.environ.items() if k not in _GIT_ENV}
    try:
        done = subprocess.run(["git", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout if done.returncode == 0 else None


def git_commit(path: str | Path = __file__) -> str | None:
    """The commit of the checkout ``path`` is a tracked file of, ``+dirty`` when a tracked file differs from it.

    The repository is asked for from the file's own folder, whatever the current folder, so
    a worktree (whose ``.git`` is a file) and a checkout run from elsewhere find their
    commit; a copy of the package that the repository does not track (an installed wheel,
    even in a venv inside a checkout) has none. Files under ``docs/results`` (what the runs
    write) do not make it dirty; when git cannot tell, ``+status-unknown`` says so.
    """
    path = Path(path).resolve()
    top = _git(["rev-parse", "--show-toplevel"], path.parent)
    if top is None:
        return None
    top = Path(top.strip())
    if not path.is_relative_to(top) or _git(["ls-files", "--error-unmatch", "--", path.relative_to(top).as_posix()], top) is None:
        return None
    head = _git(["rev-parse", "HEAD"], top)
    if head is None:
        return None
    status = _git(["status", "--porcelain", "--untracked-files=no", "--", ".", f":(exclude){RESULTS}"], top)
    return head.strip() + ("+status-unknown" if status is None else "+dirty" if status.strip() else "")


@functools.lru_cache(maxsize=1)
def _provenance() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    try:
        pkg = version("mdrc_rl")
    except PackageNotFoundError:  # pragma: no cover - running from a bare source tree
        pkg = "unknown"
    return {"mdrc_rl_version": pkg, "git_commit": git_commit()}


def provenance() -> dict:
    """The package version and, from a git checkout, the commit (:func:`git_commit`); found once per process."""
    found = _provenance()
    if found["git_commit"] is None:
        _provenance.cache_clear()  # asked again at the next record: one failed lookup never marks a whole run
    return dict(found)


class ResultStore:
    """Records of computed results under ``root``, keyed by their config.

    Args:
        root: The store's directory (created on the first write).
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self._asked: dict[str, set[str]] = {}
        self._absent: dict[str, set[str]] = {}
        self._used: dict[str, dict[str, str | None]] = {}

    def _looked_up(self, kind: str, config: Mapping, found: bool) -> None:
        key, absent = config_key(config), self._absent.setdefault(kind, set())
        self._asked.setdefault(kind, set()).add(key)
        if found:
            absent.discard(key)
        else:
            absent.add(key)

    def absent(self) -> dict[str, tuple[int, int]]:
        """Per kind: (records asked for and not found, records asked for) since this store was opened.

        What a report rendered from the records alone lacks (a record stored since it was
        asked for counts as found).

        Examples:
            >>> import tempfile
            >>> from mdrc_rl.runs.records import example_result
            >>> store = ResultStore(tempfile.mkdtemp())
            >>> store.get("episode", {"seed": 0}), store.get("episode", {"seed": 1})
            (None, None)
            >>> _ = store.put("episode", {"seed": 1}, example_result("episode"))
            >>> store.absent()
            {'episode': (1, 2)}
        """
        return {kind: (len(self._absent.get(kind, ())), len(keys)) for kind, keys in sorted(self._asked.items())}

    def path(self, kind: str, config: Mapping, label: str = "", suffix: str = ".json") -> Path:
        """Where the record (or, with ``suffix='.pt'``, the artefact) of a config lives."""
        if not re.fullmatch(r"[a-z_]+", kind):
            raise ValueError(f"a record kind is lower-case letters and '_', got {kind!r}")
        safe = _LABEL_SAFE.sub("_", label).lstrip("._").rstrip("_")[:120]  # no hidden name, no ".."
        name = f"{safe}--{config_key(config)[:16]}" if safe else config_key(config)[:16]
        return self.root / kind / f"{name}{suffix}"

    def _find(self, kind: str, config: Mapping) -> Path | None:
        """The record file of ``config`` whatever label it was stored under."""
        matches = sorted((self.root / kind).glob(f"*{config_key(config)[:16]}.json"))
        return matches[0] if matches else None

    def record(self, kind: str, config: Mapping, code_version: int = BASE_CODE_VERSION) -> dict | None:
        """The whole record of ``config`` (None when absent, invalid, made by another config or code version)."""
        data = self._read(kind, config, code_version)
        self._looked_up(kind, config, data is not None)
        if data is not None:
            self._used.setdefault(kind, {})[config_key(config)] = data.get("git_commit")
        return data

    def _read(self, kind: str, config: Mapping, code_version: int) -> dict | None:
        path = self._find(kind, config)
        if path is None:
            return None
        data = read_record(path, kind)
        if data is None:
            return None  # reported: recomputed and rewritten
        if canonical(identity(data["config"])) != canonical(identity(config)):
            return None  # same hash prefix, other settings: never reused
        made_by = data.get("code_version", BASE_CODE_VERSION)
        if made_by != code_version:
            warnings.warn(f"{path}: made by {kind} code version {made_by}, this code is version {code_version}: "
                          "not reused, computed again", RecordWarning, stacklevel=4)  # fmt: skip
            return None
        return data

    def get(self, kind: str, config: Mapping, code_version: int = BASE_CODE_VERSION):
        """The stored result of ``config`` made by code of ``code_version``, or None."""
        data = self.record(kind, config, code_version)
        return None if data is None else data["result"]

    def put(self, kind: str, config: Mapping, result, label: str = "", code_version: int = BASE_CODE_VERSION,
            **extra) -> dict:  # fmt: skip
        """Store ``result`` for ``config``, made by code of ``code_version`` (atomically, replacing any record of it).

        Raises:
            ValueError: the record would not pass its kind's schema (so it could never be
                reused): a bug of the code that computed it, said before anything is written.
        """
        record = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "key": config_key(config),
            "label": label,
            "config": _plain(config),
            **provenance(),
            "code_version": code_version,
            "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            **extra,
            "result": result,
        }
        problems = record_problems(kind, json.loads(json.dumps(record)))
        if problems:
            raise ValueError(f"refusing to store an invalid {kind} record {label or record['key'][:16]!r}: {'; '.join(problems)}")
        old = self._find(kind, config)
        path = write_json_atomic(self.path(kind, config, label), record)
        if old is not None and old != path:
            old.unlink(missing_ok=True)
        self._absent.get(kind, set()).discard(config_key(config))
        return record

    def get_or_compute(self, kind: str, config: Mapping, compute: Callable[[], object], label: str = "",
                       code_version: int = BASE_CODE_VERSION):  # fmt: skip
        """The stored result of ``config``, computed and stored first when missing (or invalid, or of another code version)."""
        found = self.get(kind, config, code_version)
        if found is not None:
            return found
        result = compute()
        self.put(kind, config, result, label, code_version)
        return result

    def commits(self) -> dict[str, dict[str | None, int]]:
        """Per kind: how many of the records this store served each ``git_commit`` made (None: no commit known).

        Examples:
            >>> import tempfile
            >>> from mdrc_rl.runs.records import example_result
            >>> store = ResultStore(tempfile.mkdtemp())
            >>> _ = store.put("episode", {"seed": 0}, example_result("episode"))
            >>> _ = store.get("episode", {"seed": 0})
            >>> sum(store.commits()["episode"].values())
            1
        """
        out: dict[str, dict[str | None, int]] = {}
        for kind, used in sorted(self._used.items()):
            for commit in used.values():
                out.setdefault(kind, {})[commit] = out.setdefault(kind, {}).get(commit, 0) + 1
        return out

    # -------------------------------------------------------------- artefacts
    def artefact(self, kind: str, config: Mapping, code_version: int = BASE_CODE_VERSION) -> Path | None:
        """The artefact (a ``.pt`` file or a folder) of ``config`` if its record is valid and its bytes match."""
        data = self.record(kind, config, code_version)
        if data is None:
            return None
        path = artefact_path(self._find(kind, config))
        if path is None or artefact_sha256(path) != data.get("artefact_sha256"):
            self._looked_up(kind, config, False)
            self._used.get(kind, {}).pop(config_key(config), None)
            return None
        return path

    def put_artefact(self, kind: str, config: Mapping, write: Callable[[Path], Path], label: str = "", summary=None,
                     folder: bool = False, code_version: int = BASE_CODE_VERSION, **extra) -> Path:  # fmt: skip
        """Write an artefact with ``write(path)``, then its record (with ``extra`` fields, as :meth:`put`); return its path.

        A file (``<label>--<key>.pt``): ``write`` writes it atomically. A folder
        (``folder=True``, ``<label>--<key>/``): ``write`` fills a fresh temporary folder,
        which is then renamed into place, so the folder appears whole or not at all; it
        replaces the config's earlier artefact, file or folder.

        Examples:
            >>> import tempfile
            >>> store = ResultStore(tempfile.mkdtemp())
            >>> path = store.put_artefact("demo", {"seed": 0}, lambda p: (p / "data").write_text("x"), folder=True)
            >>> path.is_dir(), store.artefact("demo", {"seed": 0}) == path
            (True, True)
        """
        path = self.path(kind, config, label, suffix="" if folder else ".pt")
        path.parent.mkdir(parents=True, exist_ok=True)
        old = self._find(kind, config)
        old = artefact_path(old) if old is not None else None
        if folder:
            _replace_folder(path, write)
        else:
            write(path)
        if old is not None and old != path:
            _remove(old)
        self.put(kind, config, summary or {}, label, code_version, artefact_sha256=artefact_sha256(path), **extra)
        return path


def read_record(path: str | Path, kind: str) -> dict | None:
    """The record in the file ``path`` if it is valid for ``kind``; else None, with a :class:`RecordWarning` saying why.

    Never raises for what the file holds: an unreadable, oversized, non-JSON or
    schema-breaking record (:func:`mdrc_rl.runs.records.record_problems`), or one whose
    ``key`` is not its ``config``'s, is reported by path and treated as missing.
    """
    path = Path(path)
    try:
        if path.stat().st_size > MAX_RECORD_BYTES:
            problems = [f"the file is over {MAX_RECORD_BYTES} bytes"]
        else:
            data = json.loads(path.read_bytes().decode("utf-8"))
            problems = record_problems(kind, data)
            if not problems and data["key"] != config_key(data["config"]):
                problems = [f"key {data['key'][:16]}... is not the key of its config ({config_key(data['config'])[:16]}...)"]
    except (OSError, ValueError, TypeError, RecursionError) as err:  # unreadable, not UTF-8, not JSON, NaN in config
        problems = [f"unreadable ({type(err).__name__}: {err})"]
    if problems:
        warnings.warn(f"{path}: invalid {kind} record, not reused (computed again): {'; '.join(problems)}", RecordWarning,
                      stacklevel=5)  # fmt: skip
        return None
    return data


def artefact_path(record: Path) -> Path | None:
    """The artefact beside a record file: its folder, else its ``.pt`` file (None: neither)."""
    folder, file = record.with_suffix(""), record.with_suffix(".pt")
    return folder if folder.is_dir() else file if file.is_file() else None


def artefact_sha256(path: Path) -> str:
    """The sha256 a record holds for its artefact: of the file's bytes, or :func:`folder_sha256`."""
    return folder_sha256(path) if path.is_dir() else file_sha256(path)


def _replace_folder(path: Path, write: Callable[[Path], object]) -> None:
    """Fill ``<path>.tmp-<pid>`` with ``write``, then rename it to ``path`` (an old ``path`` is removed after)."""
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    old = path.with_name(f"{path.name}.old-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        write(tmp)
        if path.exists():
            os.rename(path, old)
        os.rename(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def with_store(report: Callable[[ResultStore, Any, str], str]) -> Callable[[Any, str], str]:
    """A report ``report(store, cfg, command_line)`` as a command's ``run(cfg, command_line)``, on the store ``cfg.store``."""

    def run(cfg, command_line: str) -> str:
        return report(ResultStore(cfg.store), cfg, command_line)

    return run

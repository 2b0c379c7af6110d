"""Rekey a result store's records on content, not paths (issue 23, item 9).

Until this change a record's key hashed its config with the paths in it as typed (a city's
``.sumocfg`` under ``.venv/...``, a defense's model under ``docs/results/models/...``), so a
record was not found from another layout. Keys now hash :func:`mdrc_rl.runs.store.identity`,
which leaves those paths out, and a city given by a ``.sumocfg`` has that file's sha256 in
``files_sha256`` too. This script brings the records of one or more store roots there:

- a city given by files is resolved again from its stored path with the current code; the
  record is refused (left as it is, named in the output) unless every file hash it already
  holds is reproduced, so the only change is the added ``.sumocfg`` hash;
- the record is written under its new key (``<label>--<key[:16]>.json``, the label part of its
  file name kept), atomically, with ``config`` and ``key`` changed and everything else, the
  ``result`` byte for byte, as it was; the old file is removed only after that;
- whatever lies beside a record under its stem (``<stem>.pt``, or a ``<stem>/`` folder, or any
  ``<stem>.<suffix>``) is moved with it;
- a path in a config that names an artefact this run moved (a model of ``docs/results/models``
  that an episode record loads) is rewritten to where it now is (paths are not in any key);
- two old records that meet under one new key are merged only when they are the same record
  (same result, same artefact bytes): the one already there is kept. A different record
  under the new key is never overwritten: both are left as they are and the run exits 1.

It is idempotent: a second run changes nothing, and a run killed midway resumes.

Usage:
    python scripts/migrate_store_keys.py docs/results/store docs/results/models
    python scripts/migrate_store_keys.py --dry-run runs/store
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

from mdrc_rl.io import write_json_atomic
from mdrc_rl.runs.store import FORMAT, canonical, config_key, identity

_RESULT = '\n  "result": '


def _stem(path: Path) -> str:
    return path.name[: -len(".json")]


def resolve_files(value, cache: dict):
    """``value`` with every city given by files resolved again (``ValueError`` when a stored hash is not reproduced)."""
    from mdrc_rl.runs.grid import resolve_scenario, scenario_spec

    if isinstance(value, dict):
        out = {k: resolve_files(v, cache) for k, v in value.items()}
        if "files_sha256" in out:
            spec = {**scenario_spec(out), **({"unmappable": out["unmappable"]} if "unmappable" in out else {})}
            text = canonical(spec)
            if text not in cache:
                cache[text] = resolve_scenario(spec)
            fresh = dict(cache[text])
            old, new = out["files_sha256"], fresh["files_sha256"]
            lost = {name: sha for name, sha in old.items() if new.get(name) != sha}
            if lost or {k: v for k, v in fresh.items() if k != "files_sha256"} != {k: v for k, v in out.items() if k != "files_sha256"}:
                raise ValueError(f"{out['name']}: the files there now are not the ones recorded ({sorted(lost) or 'settings'} differ)")
            out["files_sha256"] = new
        return out
    if isinstance(value, list):
        return [resolve_files(v, cache) for v in value]
    return value


def _replace_paths(value, moved: dict[Path, Path]):
    """``value`` with every path naming a moved artefact (as typed, relative or not) naming its new place."""
    if isinstance(value, dict):
        return {k: _replace_paths(v, moved) for k, v in value.items()}
    if isinstance(value, list):
        return [_replace_paths(v, moved) for v in value]
    if isinstance(value, str) and "/" in value and Path(value).suffix and any(p.name == Path(value).name for p in moved):
        now = moved.get(Path(value).resolve())
        return value if now is None else str(Path(value).with_name(now.name))
    return value


def _tree_sha(path: Path) -> str:
    """sha256 of a file, or of a folder's relative names and file bytes."""
    digest = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for f in files:
        digest.update(f.relative_to(path).as_posix().encode() if f != path else b"")
        digest.update(hashlib.sha256(f.read_bytes()).digest())
    return digest.hexdigest()


def _beside(record: Path) -> list[Path]:
    """The artefacts of a record: files or folders named ``<stem>`` or ``<stem>.<suffix>`` (its .json aside)."""
    stem = _stem(record)
    return sorted(p for p in record.parent.iterdir() if p != record and (p.name == stem or (p.name.startswith(stem + ".") and "--" not in p.name[len(stem):])))


def _same_record(a: dict, b: dict) -> bool:
    return canonical(identity(a["config"])) == canonical(identity(b["config"])) and a["result"] == b["result"] \
        and a.get("artefact_sha256") == b.get("artefact_sha256")


class Migration:
    """One run over some store roots: what it changed, merged and refused."""

    def __init__(self, dry_run: bool = False) -> None:
        self.dry_run = dry_run
        self.rekeyed, self.merged, self.rewritten, self.unchanged = 0, 0, 0, 0
        self.refused: list[str] = []
        self.moved: dict[Path, Path] = {}
        self._scenarios: dict = {}
        self._written: dict[Path, dict] = {}

    def _move(self, src: Path, dst: Path) -> None:
        self.moved[src.resolve()] = dst.resolve()
        if dst.exists():
            if _tree_sha(src) != _tree_sha(dst):
                raise ValueError(f"{dst} exists with other bytes than {src}")
            if not self.dry_run:
                shutil.rmtree(src) if src.is_dir() else src.unlink()
        elif not self.dry_run:
            os.replace(src, dst)

    def record(self, path: Path) -> None:
        """Rekey one record file (and move what lies beside it)."""
        text = path.read_text()
        data = json.loads(text)
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            return
        try:
            config = resolve_files(data["config"], self._scenarios)
        except ValueError as err:
            self.refused.append(f"{path}: {err}")
            return
        key = config_key(config)
        label = _stem(path).rsplit("--", 1)[0] if "--" in _stem(path) else ""
        target = path.with_name(f"{label}--{key[:16]}.json" if label else f"{key[:16]}.json")
        new = {**data, "key": key, "config": config}
        if target == path and new == data:
            self.unchanged += 1
            return
        there = self._written.get(target) or (json.loads(target.read_text()) if target != path and target.exists() else None)
        if there is not None and not _same_record(there, new):
            self.refused.append(f"{path}: {target.name} holds another record under the same new key")
            return
        try:
            for artefact in _beside(path):
                self._move(artefact, target.with_name(_stem(target) + artefact.name[len(_stem(path)):]))
        except ValueError as err:
            self.refused.append(f"{path}: {err}")
            return
        if there is not None:
            self.merged += 1
        else:
            self.rekeyed += 1
            self._written[target] = new
            if not self.dry_run:
                write_json_atomic(target, new)
                written = target.read_text()
                if written[written.index(_RESULT):] != text[text.index(_RESULT):]:
                    raise RuntimeError(f"{target}: the result did not come out byte-identical")  # never: json round-trips
        if target != path and not self.dry_run:
            path.unlink()

    def paths(self, path: Path) -> None:
        """Point the paths of a record's config at the artefacts this run moved."""
        data = json.loads(path.read_text())
        config = _replace_paths(data.get("config"), self.moved)
        if config != data.get("config"):
            self.rewritten += 1
            if not self.dry_run:
                write_json_atomic(path, {**data, "config": config})


def records(root: Path) -> list[Path]:
    return sorted(p for kind in sorted(root.iterdir()) if kind.is_dir() and not kind.name.startswith(".") for p in kind.glob("*.json"))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("roots", nargs="+", type=Path, help="store roots (folders holding <kind>/ folders)")
    parser.add_argument("--dry-run", action="store_true", help="say what would change, change nothing")
    args = parser.parse_args(argv)
    run = Migration(args.dry_run)
    for root in args.roots:
        if not root.is_dir():
            parser.error(f"no store at {root}")
        for path in records(root):
            run.record(path)
    if run.moved and not args.dry_run:
        for root in args.roots:
            for path in records(root):
                run.paths(path)
    verb = "would be" if args.dry_run else "were"
    print(f"{run.rekeyed} records {verb} rekeyed, {run.merged} merged into an equal record, {run.unchanged} unchanged; "
          f"{len(run.moved)} artefacts moved; {run.rewritten} configs' paths pointed at moved artefacts; "
          f"{len(run.refused)} refused")  # fmt: skip
    for line in run.refused:
        print("refused:", line, file=sys.stderr)
    return 1 if run.refused else 0


if __name__ == "__main__":
    sys.exit(main())

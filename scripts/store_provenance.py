"""Which code made a store's records: per kind, the code versions and git commits behind them, and the invalid ones.

The pages do not print the commits of their records (they re-render byte for byte from the
committed store); this lists them. Each record is read as the store reads it
(``mdrc_rl.runs.store.read_record``), so an invalid one is counted as such, with its reason
on stderr.

Usage:
    python scripts/store_provenance.py docs/results/store docs/results/models
    python scripts/store_provenance.py docs/results/store --pattern 'jinan_1__*' --kind episode
"""

from __future__ import annotations

import argparse
import sys
import warnings
from collections import Counter
from pathlib import Path

from mdrc_rl.runs.store import BASE_CODE_VERSION, RecordWarning, read_record


def provenance(root: Path, pattern: str = "*", kinds: list[str] | None = None) -> list[str]:
    """Lines: per kind of ``root``, how many records each (code version, commit) made, and how many are invalid."""
    lines = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".") and (kinds is None or p.name in kinds)):
        made, invalid = Counter(), 0
        for path in sorted(folder.glob(f"{pattern}.json")):
            data = read_record(path, folder.name)
            if data is None:
                invalid += 1
                continue
            made[(data.get("code_version", BASE_CODE_VERSION), data.get("git_commit") or "unknown")] += 1
        total = sum(made.values()) + invalid
        lines.append(f"{root}/{folder.name}: {total} records" + (f", {invalid} invalid" if invalid else ""))
        for (version, commit), count in sorted(made.items(), key=lambda item: (-item[1], str(item[0]))):
            lines.append(f"  {count:6d}  code version {version}  commit {commit}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stores", nargs="+", type=Path, help="store roots (docs/results/store, ...)")
    parser.add_argument("--pattern", default="*", help="records whose file name matches <pattern>.json")
    parser.add_argument("--kind", action="append", help="only this kind (repeatable)")
    args = parser.parse_args(argv)
    with warnings.catch_warnings():
        warnings.simplefilter("always", RecordWarning)
        for root in args.stores:
            if not root.is_dir():
                print(f"store_provenance: no store at {root}", file=sys.stderr)
                return 2
            print("\n".join(provenance(root, args.pattern, args.kind)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

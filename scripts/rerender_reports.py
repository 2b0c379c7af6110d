"""Re-render every report page from the committed result store and say which came out byte-identical.

Each page under ``docs/results/`` names the command that made it (its ``Made by:`` line).
This runs every such ``mdrc`` command that renders from the store (the demos, which run new
episodes, and the benchmark pages are left out), then compares each page with its committed
bytes (``git show HEAD:<page>``). Run it from the root of a checkout, ideally a fresh clone,
so nothing uncommitted takes part; its venv may be anywhere (the store's keys hold the content
of the files a run read, not their paths).

Usage:
    python scripts/rerender_reports.py                 # every page; exit 1 if one differs
    python scripts/rerender_reports.py --restore       # and put the committed pages back afterwards
    python scripts/rerender_reports.py --pages blind.md meta.md

Lines that a page measures while it renders (``any_city.md``'s build / open-env seconds) are
reported as such, not as differences.
"""

from __future__ import annotations

import argparse
import difflib
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path("docs/results")
#: Pages whose commands run new episodes or training (not a render of the store).
NOT_RENDERS = ("demo/", "bench_")
#: Per page, a pattern of the lines it measures live (timings): a difference there is expected.
LIVE_LINES = {"any_city.md": re.compile(r"^\| (grid4x4|ingolstadt7) \| .* \| [0-9.]+ \| [0-9.]+ \|$")}
_MADE_BY = re.compile(r"Made by: `(mdrc [^`]+)`")


def pages_and_commands(root: Path) -> dict[str, list[str]]:
    """Page (relative to docs/results) -> the ``mdrc`` arguments its ``Made by:`` line names."""
    out = {}
    for page in sorted((root / RESULTS).rglob("*.md")):
        rel = page.relative_to(root / RESULTS).as_posix()
        if rel.startswith(NOT_RENDERS) or "store/" in rel:
            continue
        found = _MADE_BY.search(" ".join(page.read_text().split()))
        if found:
            out[rel] = shlex.split(found.group(1))[1:]
    return out


def committed(root: Path, rel: str) -> str:
    return subprocess.run(["git", "show", f"HEAD:{RESULTS / rel}"], cwd=root, capture_output=True, text=True, check=True).stdout


def compare(rel: str, before: str, after: str) -> tuple[str, list[str]]:
    """(verdict, the differing lines) of a page: identical, live (only measured lines differ) or differs."""
    if before == after:
        return "identical", []
    diff = [d for d in difflib.unified_diff(before.splitlines(), after.splitlines(), lineterm="", n=0)
            if d[:1] in "+-" and not d.startswith(("+++", "---"))]  # fmt: skip
    live = LIVE_LINES.get(rel)
    if live is not None and all(live.match(d[1:]) for d in diff):
        return "live timings only", diff
    return "differs", diff


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pages", nargs="+", help="pages under docs/results (default: every page made by a render)")
    parser.add_argument("--restore", action="store_true", help="put the committed pages back afterwards")
    args = parser.parse_args(argv)
    root = Path.cwd()
    commands = pages_and_commands(root)
    if args.pages:
        unknown = sorted(set(args.pages) - set(commands))
        if unknown:
            parser.error(f"no rendered page {unknown}; expected some of {sorted(commands)}")
        commands = {p: commands[p] for p in args.pages}
    rows, failed = [], False
    for rel, mdrc_args in commands.items():
        start = time.perf_counter()
        run = subprocess.run([sys.executable, "-m", "mdrc_rl.cli", *mdrc_args], cwd=root, capture_output=True, text=True)
        seconds = time.perf_counter() - start
        if run.returncode != 0:
            error = (run.stderr.strip().splitlines() or ["?"])[-1]
            rows.append((rel, f"not rendered (exit {run.returncode}: {error})", seconds))
            failed = True
            continue
        verdict, diff = compare(rel, committed(root, rel), (root / RESULTS / rel).read_text())
        rows.append((rel, verdict + (f", {len(diff)} lines" if diff else ""), seconds))
        failed |= verdict == "differs"
        if verdict == "differs":
            print(f"--- {rel}\n" + "\n".join(diff[:20]), file=sys.stderr)
        if args.restore:
            subprocess.run(["git", "checkout", "--", str(RESULTS / rel)], cwd=root, check=True)
    width = max(len(r[0]) for r in rows)
    print(f"{'page'.ljust(width)}  seconds  result")
    for rel, verdict, seconds in rows:
        print(f"{rel.ljust(width)}  {seconds:7.1f}  {verdict}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

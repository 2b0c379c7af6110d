"""The grid runner measured: one 24-cell grid of short jinan_1 episodes on each backend, side by side.

The grid (Advanced-MaxPressure and FixedTime, seeds 0-11, ``env.episode_seconds`` short) runs into a fresh store
per backend: ``inline`` (one after another in this process: the sequential baseline), ``local`` with 2 worker
processes, and ``ray`` on a local instance with 2 CPUs (skipped where Ray is missing). Per backend: the wall time,
the cells' own run time (measured inside each task), the overhead per cell (wall time x workers / cells - the
cell's own time: scheduling, a fresh process, imports, serialisation) as a ratio to the cell's own time, and the
wall time of running the finished grid again (every cell found stored). Then a ``local`` grid is killed with
``kill -9`` once some records are stored and run again: its records must equal the inline grid's (the ATT of
every cell, to the last digit, and the same cells). Writes a JSON and a Markdown page. Run:
    python benchmarks/bench_grid.py --out docs/results/bench_grid.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from mdrc_rl.io import write_json_atomic, write_text_atomic
from mdrc_rl.runs.grid import CODE_VERSION, KIND, episode_config, episode_label
from mdrc_rl.runs.runner import Cell, run_cells
from mdrc_rl.runs.store import ResultStore

CONTROLLERS = ("advanced_max_pressure", "fixed_time")
SEEDS = tuple(range(12))


def grid(seconds: int) -> list[Cell]:
    env = {"episode_seconds": seconds}
    configs = [episode_config("jinan_1", c, s, env=env) for c in CONTROLLERS for s in SEEDS]
    return [Cell(KIND, cfg, episode_label(cfg), CODE_VERSION) for cfg in configs]


def atts(root: Path, cells: list[Cell]) -> dict[str, float]:
    store = ResultStore(root)
    return {c.label: store.get(c.kind, c.config, c.code_version)["att"] for c in cells}


def timed(root: Path, cells: list[Cell], backend: str, workers: int) -> dict:
    start = time.perf_counter()
    report = run_cells(ResultStore(root), cells, backend=backend, workers=workers, progress=False)
    wall = time.perf_counter() - start
    if report.failed:
        raise RuntimeError(report.summary())
    own = sum(report.seconds.values()) / max(1, len(report.seconds)) if report.seconds else float("nan")
    start = time.perf_counter()
    again = run_cells(ResultStore(root), cells, backend=backend, workers=workers, progress=False)
    resume = time.perf_counter() - start
    overhead = wall * workers / len(cells) - own
    return {"backend": backend, "workers": workers, "cells": len(cells), "wall_s": wall, "cell_s": own,
            "overhead_per_cell_s": overhead, "overhead_ratio": overhead / own, "finished_grid_rerun_s": resume,
            "rerun_skipped": again.skipped}  # fmt: skip


KILLED = """
import sys
sys.path.insert(0, {here!r})
from bench_grid import grid
from mdrc_rl.runs.runner import run_cells
from mdrc_rl.runs.store import ResultStore
if __name__ == "__main__":
    run_cells(ResultStore(sys.argv[1]), grid(int(sys.argv[2])), backend="local", workers=2, progress=False)
"""


def killed_and_resumed(root: Path, seconds: int) -> dict:
    """A local grid killed with SIGKILL after 6 records, run again to the end."""
    script = root.parent / "killed_driver.py"
    script.write_text(KILLED.format(here=str(Path(__file__).resolve().parent)))
    driver = subprocess.Popen([sys.executable, str(script), str(root), str(seconds)])
    records = root / KIND
    while len(list(records.glob("*.json"))) < 6 and driver.poll() is None:
        time.sleep(0.2)
    driver.send_signal(signal.SIGKILL)
    driver.wait()
    stored = len(list(records.glob("*.json")))
    start = time.perf_counter()
    report = subprocess.run([sys.executable, str(script), str(root), str(seconds)], check=True)
    return {"stored_when_killed": stored, "resume_wall_s": time.perf_counter() - start, "returncode": report.returncode,
            "half_written": len(list(records.glob(".*.tmp")))}  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=int, default=600, help="simulated seconds per episode")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default="docs/results/bench_grid.json")
    parser.add_argument("--render-only", action="store_true", help="write the page from the JSON of a run")
    args = parser.parse_args(argv)
    if args.render_only:
        write_text_atomic(Path(args.out).with_suffix(".md"), render(json.loads(Path(args.out).read_text())))
        return 0
    torch.set_num_threads(1)  # as the workers run (and as the mdrc CLI runs in-process)
    cells = grid(args.seconds)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rows.append(timed(tmp / "inline", cells, "inline", 1))
        rows.append(timed(tmp / "local", cells, "local", args.workers))
        try:
            import ray  # noqa: F401

            rows.append(timed(tmp / "ray", cells, "ray", args.workers))
        except ImportError:
            pass
        reference = atts(tmp / "inline", cells)
        same = {row["backend"]: atts(tmp / row["backend"], cells) == reference for row in rows}
        kill = killed_and_resumed(tmp / "killed", args.seconds)
        kill["same_records_as_inline"] = atts(tmp / "killed", cells) == reference
    out = {"machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, torch {torch.__version__}",
           "grid": f"jinan_1, {' and '.join(CONTROLLERS)}, seeds 0-{len(SEEDS) - 1}, {args.seconds} s episodes",
           "backends": rows, "same_att_as_inline": same, "killed": kill}  # fmt: skip
    write_json_atomic(args.out, out)
    write_text_atomic(Path(args.out).with_suffix(".md"), render(out))
    print(json.dumps(out, indent=2))
    return 0


def render(out: dict) -> str:
    base = out["backends"][0]["wall_s"]
    lines = ["# The grid runner: one grid on each backend", "",
             "Made by: `python benchmarks/bench_grid.py --out docs/results/bench_grid.json` (every number below from one run).", "",
             f"Grid: {out['grid']} (24 cells). Machine: {out['machine']}.", "",
             "| backend | workers | wall (s) | / inline | a cell's own run (s) | overhead per cell (s) | overhead / cell | finished grid run again (s) |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in out["backends"]:
        lines.append(f"| {r['backend']} | {r['workers']} | {r['wall_s']:.1f} | {r['wall_s'] / base:.2f}x | {r['cell_s']:.2f} | "
                     f"{r['overhead_per_cell_s']:.2f} | {100 * r['overhead_ratio']:.0f}% | {r['finished_grid_rerun_s']:.2f} |")  # fmt: skip
    k = out["killed"]
    alone = out["backends"][0]["cell_s"]
    together = ", ".join(f"{r['backend']} {r['cell_s'] / alone:.2f}x" for r in out["backends"][1:])
    lines += ["", "Overhead per cell: wall x workers / cells - the cell's own run time (scheduling, a worker's imports and",
              "first load of the scenario, the result's trip back). Inline's is the driver's own bookkeeping.",
              f"A cell's own run time with {out['backends'][-1]['workers']} running at once, against one alone (inline): {together}:",
              "where that is near the number of workers, the machine's CPUs do not give that many episodes' worth of",
              "throughput (shared cores, memory bandwidth), and no scheduler can.", "",
              f"Every backend's records have the ATT of the inline grid, cell for cell: {out['same_att_as_inline']}.", "",
              f"Killed with `kill -9` (local, 2 workers) once {k['stored_when_killed']} records were stored, and run again: "
              f"{k['resume_wall_s']:.1f} s to the end, half-written records {k['half_written']}, records equal to the "
              f"inline grid's: {k['same_records_as_inline']}.", ""]  # fmt: skip
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())

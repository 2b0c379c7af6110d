"""Rerun a sample of stored cells on a second configuration and set the spread next to the seeds' intervals.

Each cell of ``CELLS`` is an episode of the published studies (its record is in ``docs/results/store``). It is run
again, through the grid runner's ``local`` backend (its own worker process), once per configuration of
``--threads`` (torch intra-op threads per task; 1 is what every record of the store was made with), into a
scratch store so the published records are not touched. For each cell and configuration the page gives the
stored ATT, the rerun's, their difference, and beside it the half-width of the 95% t interval of that cell's
mean over the seeds the store holds (the same config with the other seeds): a difference between configurations
smaller than that half-width cannot be told from seed noise; one larger can.

Usage:
    python scripts/reproducibility.py                      # threads 1 and 2 -> docs/results/reproducibility.md/.json
    python scripts/reproducibility.py --threads 2 --out runs/repro.md
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

from mdrc_rl.configs import option_from_spec
from mdrc_rl.configs.groups import DEFAULT_BEFORE_RANDOMIZED
from mdrc_rl.io import write_json_atomic, write_text_atomic
from mdrc_rl.runs.grid import CODE_VERSION, KIND, episode_config, episode_label
from mdrc_rl.runs.intervals import t_interval
from mdrc_rl.runs.runner import Cell, machine_info, run_cells
from mdrc_rl.runs.store import ResultStore
from mdrc_rl.runs.tables import markdown_table

#: (city, controller, attack spec, defense spec, seed): an undefended and a defended cell of each kind of controller
#: (rule-based, learned), the paper's MDRC and the default defense, on two networks.
CELLS = (
    ("jinan_1", "advanced_max_pressure", "none", "none", 0),
    ("jinan_1", "advanced_max_pressure", "gaussian:scale=3.5", "mdrc_paper", 0),
    ("jinan_1", "advanced_max_pressure", "gaussian:scale=3.5", DEFAULT_BEFORE_RANDOMIZED, 0),
    ("jinan_1", "advanced_mplight", "none", "none", 0),
    ("jinan_1", "advanced_mplight", "gaussian:scale=3.5", "mdrc_paper", 0),
    ("hangzhou_1", "advanced_colight", "uniform:scale=3.5", "mdrc_paper", 1),
)
SEEDS = (0, 1, 2, 3, 4)


def _config(city, controller, attack, defense, seed) -> dict:
    return episode_config(city, controller, seed, option_from_spec("attack", attack), option_from_spec("defense", defense))


def _half_width(store: ResultStore, cell) -> tuple[float | None, int]:
    """Half-width of the 95% t interval of the cell's mean over the seeds the store holds, and how many."""
    values = []
    for seed in SEEDS:
        found = store.get(KIND, _config(*cell[:4], seed), CODE_VERSION)
        if found is not None:
            values.append(float(found["att"]))
    if len(values) < 2:
        return None, len(values)
    low, high = t_interval(values)
    return (high - low) / 2, len(values)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="docs/results/store")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--out", default="docs/results/reproducibility.md")
    args = parser.parse_args(argv)
    store = ResultStore(args.store)
    configs = [_config(*cell) for cell in CELLS]
    stored = [store.get(KIND, c, CODE_VERSION) for c in configs]
    missing = [episode_label(c) for c, r in zip(configs, stored, strict=True) if r is None]
    if missing:
        raise SystemExit(f"not in {args.store}: {missing}; run the studies that make them first")
    started = time.perf_counter()
    runs = {}
    for threads in args.threads:
        with tempfile.TemporaryDirectory() as scratch:
            rerun = ResultStore(scratch)
            cells = [Cell(KIND, c, episode_label(c), CODE_VERSION) for c in configs]
            report = run_cells(rerun, cells, backend="local", workers=1, threads=threads)
            if report.failed:
                raise SystemExit(report.summary())
            runs[threads] = [rerun.get(KIND, c, CODE_VERSION) for c in configs]
            machine = json.loads(next((Path(scratch) / KIND).glob("*.json")).read_text())["machine"]
            runs[threads] = {"machine": machine, "att": [float(r["att"]) for r in runs[threads]]}
    rows, data = [], []
    for i, (cell, record) in enumerate(zip(CELLS, stored, strict=True)):
        half, n = _half_width(store, cell)
        entry = {"cell": list(cell), "label": episode_label(configs[i]), "stored_att": float(record["att"]),
                 "stored_machine": record.get("machine"), "t_half_width": half, "seeds_in_interval": n, "reruns": {}}  # fmt: skip
        cells = [cell[0], cell[1], cell[2], cell[3], str(cell[4]), f"{record['att']:.2f}"]
        for threads, found in runs.items():
            att = found["att"][i]
            diff = att - float(record["att"])
            entry["reruns"][str(threads)] = {"att": att, "difference": diff}
            cells.append("identical" if diff == 0 else f"{att:.2f} ({diff:+.2f}, {100 * diff / record['att']:+.2f}%)")
        cells.append("–" if half is None else f"±{half:.2f} ({n} seeds)")
        rows.append(cells)
        data.append(entry)
    seconds = time.perf_counter() - started
    command = "python scripts/reproducibility.py" + ("" if argv is None else " " + " ".join(argv))
    head = ["city", "controller", "attack", "defense", "seed", "stored ATT (s)",
            *(f"rerun, {t} torch thread{'s' if t > 1 else ''}" for t in runs), "95% t half-width of the mean"]  # fmt: skip
    me = machine_info()
    lines = [
        "# Reproducibility: a sample of stored cells rerun on a second configuration",
        "",
        f"Made by: `{command}` ({seconds:.0f} s). Machine: {me['cpu']}, {me['cpus']} vCPUs, Python {me['python']}, torch "
        f"{me['torch']}, SUMO {me['sumo']} ({platform.machine()}). Each cell ran again through the grid runner's local backend "
        "(a worker process of its own) into a scratch store, once per torch thread count; every stored record was made "
        "with 1 thread. The last column is the half-width of the 95% Student t interval of that cell's mean ATT over "
        "the seeds the store holds (the same config, seeds 0-4 where present). What it means: `docs/reproducibility.md`.",
        "",
        *markdown_table(head, rows),
        "",
    ]
    identical = {t: sum(1 for e in data if e["reruns"][str(t)]["difference"] == 0) for t in runs}
    beyond = {t: sum(1 for e in data if e["t_half_width"] is not None and abs(e["reruns"][str(t)]["difference"]) > e["t_half_width"])
              for t in runs}  # fmt: skip
    for t in runs:
        lines.append(f"- {t} torch thread{'s' if t > 1 else ''}: {identical[t]} of {len(data)} cells bit-identical to their records; "
                     f"{beyond[t]} differ by more than the half-width of their interval.")  # fmt: skip
    out = Path(args.out)
    write_text_atomic(out, "\n".join(lines) + "\n")
    write_json_atomic(out.with_suffix(".json"), {"command": command, "seconds": seconds, "machine": me, "cells": data,
                                                 "rerun_machines": {str(t): r["machine"] for t, r in runs.items()}})  # fmt: skip
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

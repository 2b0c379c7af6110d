"""Run one ``few_cells`` item of a blind-report experiment, alone (a second process beside the report's own run).

The report runs its few cells after its whole grid; on two cores a long grid leaves them for last. This runs the
item named by its label now, through the store, with the report's env, so the report finds the records and
renders them. Run:
    python scripts/run_few_cells.py --experiment evasion --label "always on: fixed level 4.0 + trust 4"
"""

from __future__ import annotations

import argparse
import sys

from omegaconf import OmegaConf

from mdrc_rl.cli import load_command_config
from mdrc_rl.runs.grid import run_grid
from mdrc_rl.runs.store import ResultStore
from mdrc_rl.studies.blind_report import _few_cells


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experiment", required=True)
    parser.add_argument("--label", required=True, help="the few_cells item's label")
    args = parser.parse_args(argv)
    cfg = load_command_config("blind_report", [f"experiment={args.experiment}"])
    items = [item for item in _few_cells(cfg) if item["label"] == args.label]
    if not items:
        raise SystemExit(f"no few_cells item labelled {args.label!r}; expected one of {[i['label'] for i in _few_cells(cfg)]}")
    env = OmegaConf.to_container(cfg.env, resolve=True)
    for item in items:
        run_grid(ResultStore(cfg.store), item["scenarios"], item["controllers"], item["seeds"], attacks=item["attacks"],
                 defenses=[item["defense"]], env=env, progress=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())

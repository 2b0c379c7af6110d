"""The reference cells of the conservation experiment's sparse-PGD table: undefended and the hardened defense.

The ``few_cells`` table of ``experiment=conservation`` reads them from the store (it runs only its own
column). Run:
    python scripts/conservation_sparse_refs.py [--store docs/results/store]
"""

from __future__ import annotations

import argparse
import sys

from mdrc_rl.configs import option_from_spec
from mdrc_rl.runs.grid import run_grid
from mdrc_rl.runs.store import ResultStore

ATTACK = "pgd:sparse=8"
HARDENED = "mdrc:noise_std=estimate,warm_start=empty,trust_radius=4.0"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="docs/results/store")
    parser.add_argument("--scenarios", nargs="+", default=["jinan_1"])
    parser.add_argument("--controllers", nargs="+", default=["advanced_mplight", "advanced_max_pressure"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    args = parser.parse_args(argv)
    store = ResultStore(args.store)
    attack = option_from_spec("attack", ATTACK)
    run_grid(store, args.scenarios, args.controllers, args.seeds, attacks=[attack], progress=True)
    run_grid(store, args.scenarios, args.controllers, args.seeds, attacks=[attack], defenses=[option_from_spec("defense", HARDENED)],
             progress=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())

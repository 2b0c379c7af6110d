"""The reference cells of the conservation experiment's few-cell tables: undefended and the hardened defense.

The ``few_cells`` tables of ``experiment=conservation`` (sparse PGD, tampered loops) read them from the
store: a few-cell item runs only its own column. Sparse PGD through the hardened defense takes 3-8 min
an episode here, so it has seeds 0-1 (as the conservation column); the rest has seeds 0-2. Run:
    python scripts/conservation_refs.py [--store docs/results/store]
"""

from __future__ import annotations

import argparse
import sys

from mdrc_rl.configs import option_from_spec
from mdrc_rl.runs.grid import run_grid
from mdrc_rl.runs.store import ResultStore

HARDENED = "mdrc_paper:noise_std=estimate,warm_start=empty,trust_radius=4.0"
#: (attack spec, defense spec or None for undefended, seeds)
REFERENCES = (
    ("pgd:sparse=8", None, (0, 1, 2)),
    ("pgd:sparse=8", HARDENED, (0, 1)),
    ("loop_tamper", None, (0, 1, 2)),
    ("loop_tamper", HARDENED, (0, 1, 2)),
)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="docs/results/store")
    parser.add_argument("--scenarios", nargs="+", default=["jinan_1"])
    parser.add_argument("--controllers", nargs="+", default=["advanced_mplight", "advanced_max_pressure"])
    args = parser.parse_args(argv)
    store = ResultStore(args.store)
    for attack, defense, seeds in REFERENCES:
        defenses = {} if defense is None else {"defenses": [option_from_spec("defense", defense)]}
        run_grid(store, args.scenarios, args.controllers, list(seeds), attacks=[option_from_spec("attack", attack)], progress=True,
                 **defenses)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())

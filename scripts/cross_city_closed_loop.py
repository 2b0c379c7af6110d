"""Closed-loop ATT of cross-city recovery models on held-out networks: clean, undefended, each model.

Every episode is a record of the result store (``runs/grid.run_grid``), so a rerun runs only
what is missing and another process may run other cities into the same store. The defense is
``mdrc`` with the model named and the **oracle** noise level (the attack's scale, as in
``meta.md``); ``--blind`` adds the blind spelling (``noise_std=estimate``).

Usage:
    python scripts/cross_city_closed_loop.py --cities cologne8 \
        --models pooled=docs/results/models/cross_city/mdrc__cc_pooled.pt jinan_2=jinan_2 \
        --attacks gaussian:scale=3.5 --seeds 0 1
    python scripts/cross_city_closed_loop.py ... --render-only --out docs/results/cross_city_closed_loop.md
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import torch

from mdrc_rl.configs import option_from_spec
from mdrc_rl.io import write_text_atomic
from mdrc_rl.runs.grid import run_grid
from mdrc_rl.runs.store import ResultStore
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.scenarios.load import scenario_label

CONTROLLER = "advanced_max_pressure"


def city_spec(city: str) -> str:
    """A held-out city as the grid takes it: a bundled name, a file, or a sumo-rl RESCO file by its path in the package."""
    from mdrc_rl.runs.config import sumo_rl_file

    return sumo_rl_file(city) if city.startswith("nets/RESCO/") else city


def att_cell(results: list[dict], clean: float | None) -> str:
    """'mean ± std s (ratio×)' over seeds."""
    atts = [float(r["att"]) for r in results]
    if not atts:
        return "–"
    mean = statistics.fmean(atts)
    spread = statistics.stdev(atts) if len(atts) > 1 else 0.0
    ratio = f" ({mean / clean:.2f}×)" if clean else ""
    return f"{mean:.1f} ± {spread:.1f}{ratio}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cities", nargs="+", required=True)
    parser.add_argument("--models", nargs="+", required=True, help="label=model (a shipped name or a .pt path)")
    parser.add_argument("--attacks", nargs="+", default=["gaussian:scale=3.5"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--blind", action="store_true")
    parser.add_argument("--store", type=Path, default=Path("docs/results/store"))
    parser.add_argument("--render-only", action="store_true", help="run nothing; table what the store holds")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    store = ResultStore(args.store)
    defenses = {}
    for name, model in (m.split("=", 1) for m in args.models):
        defenses[f"{name} oracle"] = option_from_spec("defense", f"mdrc:model={model}")
        if args.blind:
            defenses[f"{name} blind"] = option_from_spec("defense", f"mdrc:model={model},noise_std=estimate")
    attacks = {spec: option_from_spec("attack", spec) for spec in args.attacks}
    run = not args.render_only
    rows = []
    for city in map(city_spec, args.cities):
        clean = run_grid(store, [city], [CONTROLLER], args.seeds, attacks=[None], run=run, progress=run)
        clean_att = statistics.fmean(float(r["att"]) for r in clean) if len(clean) == len(args.seeds) else None
        rows.append([scenario_label(city), "clean", "–", att_cell(clean, None)])
        for spec, attack in attacks.items():
            undefended = run_grid(store, [city], [CONTROLLER], args.seeds, attacks=[attack], run=run, progress=run)
            rows.append([scenario_label(city), "undefended", spec, att_cell(undefended, clean_att)])
            for name, defense in defenses.items():
                defended = run_grid(store, [city], [CONTROLLER], args.seeds, attacks=[attack], defenses=[defense],
                                    run=run, progress=run)  # fmt: skip
                rows.append([scenario_label(city), name, spec, att_cell(defended, clean_att)])
    command = " ".join(sys.argv[1:] if argv is None else argv)
    lines = ["# Cross-city models in closed loop on held-out networks", "",
             f"Made by: `python scripts/cross_city_closed_loop.py {command}` (records of `{args.store}`).",
             f"Controller: {CONTROLLER}; seeds {', '.join(map(str, args.seeds))}; ATT mean ± std over seeds (s), "
             "and / the clean ATT. MDRC with the oracle noise level unless marked blind.", "",
             *markdown_table(["network", "defense", "attack", "ATT"], rows), ""]  # fmt: skip
    text = "\n".join(lines)
    if args.out is not None:
        write_text_atomic(args.out, text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

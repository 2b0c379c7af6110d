"""Open-loop fidelity of cross-city recovery models on road networks none of them trained on.

Each model is replayed (``studies/recovery_report.run_fidelity``: a clean recorded
Advanced-MaxPressure episode of seed 0, through an attack and the defense) on every held-out
network; every result is a fidelity record of the result store, so a rerun computes only what
is missing. The defense settings are the same for every model (``mdrc`` with the model named,
the oracle noise level as in ``meta.md``; ``--blind`` adds the blind spelling of each).

Held out: the four networks of ``meta.md`` (JiNan, HangZhou, Cologne8, grid4x4) and the
generated networks of ``runs/corpus_heldout`` (``mdrc corpus --out runs/corpus_heldout
--networks 3 --seed 1000``), none of which is in any model's training data; the script checks
each model's provenance for that before it runs.

Usage:
    python scripts/cross_city_fidelity.py --models reptile=docs/results/models/cross_city/cc_reptile.pt \
        pooled=docs/results/models/cross_city/cc_pooled.pt jinan_2=jinan_2 --out docs/results/cross_city_fidelity.md
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
from pathlib import Path

import torch

from mdrc_rl.io import write_text_atomic
from mdrc_rl.runs.store import ResultStore
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.scenarios.load import scenario_label
from mdrc_rl.studies.recovery_report import run_fidelity

ATTACKS = {"Gaussian 3.5": "gaussian:scale=3.5", "uniform 3.5": "uniform:scale=3.5", "50% mask": "mask_50"}
#: Fields of a fidelity record shown per (model, attack), mean over the held-out networks.
FIELDS = {"MAE": "observed_mae", "pressure-order agreement (higher is better)": "observed_pressure_order",
          "|phase-pressure bias|": "observed_pressure_bias_abs", "Advanced-MaxPressure decision agreement (higher is better)": "observed_agreement"}  # fmt: skip
#: The four held-out networks of ``meta.md`` (grid4x4 as a file of the installed sumo-rl).
BENCHMARK_HELD_OUT = ("jinan_1", "hangzhou_1", "cologne8", "nets/RESCO/grid4x4/grid4x4.sumocfg")


def held_out_networks(corpus: Path) -> list[str]:
    """The benchmark held-out cities and the .sumocfg of every city of a held-out corpus."""
    manifest = json.loads((corpus / "corpus.json").read_text())
    from mdrc_rl.runs.config import sumo_rl_file

    bench = [sumo_rl_file(c) if c.endswith(".sumocfg") else c for c in BENCHMARK_HELD_OUT]
    return [*bench, *(str(corpus / c["name"] / f"{c['name']}.sumocfg") for c in manifest["cities"])]


def trained_cities(model: str) -> list[str]:
    """The source cities a model's provenance names (a shipped name or a checkpoint path)."""
    from mdrc_rl.diffusion.checkpoint import read_recovery, recovery_path

    extra = read_recovery(recovery_path(model)).get("extra") or {}
    source = extra.get("source") or {}
    cities = source.get("cities") or [source.get("scenario")]
    return [str(c) for c in cities if c]


def network(city: str) -> str:
    """The road network of a city label: the registry's for a bundled city (jinan_1/2/3 share one), else the label.

    Examples:
        >>> network("jinan_2"), network("cologne8"), network("corpus1000_000_grid")
        ('jinan', 'cologne8', 'corpus1000_000_grid')
    """
    from mdrc_rl.scenarios import get_scenario, list_scenarios

    return get_scenario(city).network if city in {info.name for info in list_scenarios()} else city


def value(result: dict, field: str) -> float | None:
    """A record's field; agreement is the Advanced-MaxPressure one when several controllers are recorded."""
    v = result.get(field)
    if isinstance(v, dict):
        v = v.get("advanced_max_pressure", next(iter(v.values()), None))
    return None if v is None else float(v)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", required=True, help="label=model (a shipped name or a .pt path)")
    parser.add_argument("--corpus", type=Path, default=Path("runs/corpus_heldout"))
    parser.add_argument("--store", type=Path, default=Path("docs/results/store"))
    parser.add_argument("--blind", action="store_true", help="also the blind defense (noise_std=estimate)")
    parser.add_argument("--out", type=Path, default=Path("docs/results/cross_city_fidelity.md"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    models = dict(m.split("=", 1) for m in args.models)
    cities = held_out_networks(args.corpus)
    labels = [scenario_label(c) for c in cities]
    seen = {name: {c for c in labels if network(c) in {network(t) for t in trained_cities(model)}} for name, model in models.items()}
    defenses = {}
    for name, model in models.items():
        defenses[f"{name} oracle"] = f"mdrc_paper:model={model}"
        if args.blind:
            defenses[f"{name} blind"] = f"mdrc_paper:model={model},noise_std=estimate"
    defenses["corrupted input"] = "none"
    results = run_fidelity(ResultStore(args.store), cities, list(ATTACKS.values()), defenses, "advanced_max_pressure", 0)
    lines = ["# Cross-city models, open-loop fidelity on held-out networks", "",
             f"Made by: `python scripts/cross_city_fidelity.py {' '.join(sys.argv[1:] if argv is None else argv)}`.", "",
             "Held out: " + ", ".join(labels) + ". A network a model trained on (its provenance's source cities, "
             "JiNan / HangZhou / New York cities counted as one network each) is left out of that model's means and "
             "marked in the per-network table. Means are over the networks each row counts (n).", ""]  # fmt: skip
    for title, field in FIELDS.items():
        rows = []
        for d_name in defenses:
            row = [d_name]
            for a_spec in ATTACKS.values():
                vals = [value(r, field) for (city, a, d), r in results.items()
                        if city not in seen.get(d_name.rsplit(" ", 1)[0], ())
                        and _matches(a, a_spec) and _matches_defense(d, defenses[d_name])]  # fmt: skip
                vals = [v for v in vals if v is not None]
                row.append(f"{statistics.fmean(vals):.3f} (n={len(vals)})" if vals else "–")
            rows.append(row)
        lines += [f"## {title}, mean over the held-out networks", "", *markdown_table(["defense", *ATTACKS], rows), ""]
    per_city = []
    for city in labels:
        for d_name in defenses:
            row = [city, d_name]
            for a_spec in ATTACKS.values():
                vals = [value(r, "observed_mae") for (c, a, d), r in results.items()
                        if c == city and _matches(a, a_spec) and _matches_defense(d, defenses[d_name])]  # fmt: skip
                mark = " (seen in training)" if city in seen.get(d_name.rsplit(" ", 1)[0], ()) else ""
                row.append(f"{vals[0]:.3f}{mark}" if vals and vals[0] is not None else "–")
            per_city.append(row)
    lines += ["## MAE per held-out network", "", *markdown_table(["network", "defense", *ATTACKS], per_city), ""]
    write_text_atomic(args.out, "\n".join(lines))
    print("\n".join(lines))
    return 0


@functools.cache
def _attack_key(spec: str) -> str:
    from mdrc_rl.configs import option_from_spec
    from mdrc_rl.runs.store import canonical

    return canonical(option_from_spec("attack", spec))


@functools.cache
def _defense_key(spec: str) -> str:
    from mdrc_rl.configs import option_from_spec
    from mdrc_rl.runs.grid import defense_identity
    from mdrc_rl.runs.store import canonical

    return canonical(defense_identity(option_from_spec("defense", spec)))


def _matches(canonical_attack: str, spec: str) -> bool:
    return canonical_attack == _attack_key(spec)


def _matches_defense(canonical_defense: str, spec: str) -> bool:
    return canonical_defense == _defense_key(spec)


if __name__ == "__main__":
    raise SystemExit(main())

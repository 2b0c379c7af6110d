"""Rerun a sample of stored closed-loop cells, one per report, and compare them with their records.

A record of the result store holds the fully resolved config that produced it; this picks,
for each report, the cheapest stored episode of the kind that report shows (the undefended
baselines, a learned controller, an attack, MDRC oracle and blind, a city given by its files,
RobustLight / DMBP, an adaptive attack, a hardened defense, a meta-model, ...), runs that
config again in this process and compares every metric the record holds, except the wall
clock. The cell's config is first resolved again here, from its parts (a sumo-rl file found
in this installation of sumo-rl, wherever its venv is), and looked up in the store: the
output says whether that finds the record (its key is the stored one: keys hold the content
of the files a run reads, not their paths), and the rerun runs that config.

Usage:
    python scripts/rerun_cells.py                       # one cell per report
    python scripts/rerun_cells.py --reports recovery blind --out runs/rerun_cells.json

Closed-loop ATT differs between CPUs by a few percent (float differences grow in a chaotic
simulation); on the machine kind the records were made on, a rerun is expected to be
bit-identical, and the output says for each cell which metrics differed and by how much.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

STORE = Path("docs/results/store/episode")


def _defense(cfg) -> dict:
    return cfg["defense"]


def _model(cfg) -> str:
    return str(_defense(cfg).get("model", ""))


#: Report -> what one of its cells is (a predicate on a record's config).
def _bundled(cfg) -> bool:
    return "files_sha256" not in cfg["scenario"]


CELLS: dict[str, Callable[[dict], bool]] = {
    "baselines": lambda c: c["controller"]["name"] in ("fixed_time", "max_pressure") and c["attack"]["name"] == "none"
    and _defense(c)["name"] == "none" and "files_sha256" not in c["scenario"],
    "controllers": lambda c: c["controller"]["name"] in ("advanced_mplight", "advanced_colight") and c["attack"]["name"] == "none"
    and _defense(c)["name"] == "none" and _bundled(c),
    "attacks": lambda c: c["attack"]["name"] in ("gaussian", "uniform", "mad", "minq") and _defense(c)["name"] == "none",
    "recovery": lambda c: _defense(c)["name"] == "mdrc" and _model(c) == "jinan_2"
    and not {"trust_radius", "consistency", "warm_start", "sampler"} & set(_defense(c))
    and _defense(c).get("noise_std") == "from_attack" and _bundled(c),
    "any_city": lambda c: "files_sha256" in c["scenario"],
    "blind": lambda c: _defense(c)["name"] == "mdrc" and _defense(c).get("noise_std") == "estimate"
    and c["attack"]["name"] in ("gaussian", "uniform", "sensor_failure") and _bundled(c),
    "adaptive": lambda c: c["attack"]["name"] in ("bias", "phase_aware", "history_poison") and _defense(c)["name"] != "none",
    "hardening": lambda c: float(_defense(c).get("trust_radius", 0.0)) > 0 or float(_defense(c).get("consistency", 0.0)) > 0,
    "reach": lambda c: _model(c) == "jinan_2_T150",
    "defenses": lambda c: _defense(c)["name"] in ("robustlight", "dmbp", "ddim_target", "kalman"),
    "meta": lambda c: "reptile__" in _model(c) or "pooled__" in _model(c) or "fewshot" in _model(c),
}
#: Result keys that are the wall clock, not the simulation.
TIMING = ("wall_seconds", "attack_seconds_per_decision", "defense_seconds_per_decision")


def records() -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(STORE.glob("*.json"))]


def runnable(cfg: dict) -> bool:
    """Whether the files a config names are here (models of an uncommitted store are not)."""
    model = _model(cfg)
    return not model.endswith(".pt") or Path(model).is_file()


def pick(report: str, found: list[dict]) -> dict | None:
    """The stored episode of this report's kind with the smallest wall time (cheapest to rerun)."""
    matching = [r for r in found if CELLS[report](r["config"]) and runnable(r["config"])]
    return min(matching, key=lambda r: float(r["result"].get("wall_seconds", math.inf)), default=None)


def _here(name: str) -> str:
    """A stored scenario path as it is in this layout: a file of sumo-rl found in this installation of it."""
    from mdrc_rl.runs.config import sumo_rl_file

    if "/sumo_rl/" in name and not Path(name).is_file():
        return sumo_rl_file(name.split("/sumo_rl/", 1)[1])
    return name


def resolved_here(cfg: dict) -> dict:
    """The config of a stored cell resolved again in this layout, from its parts."""
    from mdrc_rl.runs.grid import episode_config, scenario_spec

    scenario = {**scenario_spec(cfg["scenario"]), **{k: cfg["scenario"][k] for k in ("unmappable",) if k in cfg["scenario"]}}
    scenario["name"] = _here(scenario["name"])
    drop = ("checkpoint_sha256",)
    return episode_config(scenario, {k: v for k, v in cfg["controller"].items() if k not in drop}, cfg["seed"], cfg["attack"],
                          {k: v for k, v in cfg["defense"].items() if k not in drop}, cfg["env"])  # fmt: skip


def differences(stored: dict, rerun: dict) -> dict[str, tuple]:
    """Metric -> (stored, rerun) for every stored metric the rerun does not reproduce exactly."""
    out = {}
    for key, value in stored.items():
        if key in TIMING:
            continue
        if key not in rerun:
            out[key] = (value, "missing")
        elif rerun[key] != value and not (isinstance(value, float) and math.isnan(value) and math.isnan(rerun[key])):
            out[key] = (value, rerun[key])
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--reports", nargs="+", default=list(CELLS), choices=list(CELLS))
    parser.add_argument("--out", help="write the comparison as JSON here")
    parser.add_argument("--dry-run", action="store_true", help="only say which cells would be rerun")
    args = parser.parse_args(argv)

    import torch

    from mdrc_rl.runs.grid import CODE_VERSION, run_config
    from mdrc_rl.runs.store import ResultStore, config_key

    torch.set_num_threads(1)
    store = ResultStore(STORE.parent)
    found, rows, failed = records(), [], False
    for report in args.reports:
        record = pick(report, found)
        if record is None:
            rows.append({"report": report, "label": None, "verdict": "no record of this kind"})
            failed = True
            continue
        if args.dry_run:
            print(f"{report:12s} {float(record['result']['wall_seconds']):6.1f} s  {record['label']}")
            continue
        start = time.perf_counter()
        cfg = resolved_here(record["config"])
        again = store.record("episode", cfg, CODE_VERSION)
        lookup = "key found" if again is not None and config_key(cfg) == record["key"] else "key NOT found"
        rerun = json.loads(json.dumps(run_config(cfg)))  # the stored form: floats as JSON keeps them
        diff = differences(record["result"], rerun)
        row = {"report": report, "label": record["label"], "key": record["key"], "lookup": lookup,
               "seconds": round(time.perf_counter() - start, 1), "att": record["result"]["att"],
               "verdict": "bit-identical" if not diff else f"{len(diff)} metrics differ",
               "differences": {k: list(v) for k, v in diff.items()}, "made_by_commit": record.get("git_commit")}  # fmt: skip
        rows.append(row)
        failed |= bool(diff) or again is None
        print(f"{report:12s} {row['seconds']:6.1f} s  {lookup:13s} {row['verdict']:22s} {record['label']}", flush=True)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(rows, indent=2) + "\n")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

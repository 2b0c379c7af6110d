"""Recovery time per control step of every defense, side by side in one run, as ratios to MDRC.

For each city, D + 1 states are recorded under Advanced-MaxPressure (``bench_attacks.record_states``;
the env is then closed, so SUMO does not share the timing). For each attack, every state is
corrupted once (MinQ queries the Advanced-MaxPressure controller), and every defense recovers the
same corrupted states in order, as a stateful step inside an env would (``_call``: its history,
hold or filter state advances), with the defense's sanity check in front (``make_defense``).
The states are interleaved per decision: at decision i every defense recovers state i, in an
order rotated by one place per decision, so machine load hits them alike. Decision 0 is a
warm-up (not timed); decisions 1..D are timed with ``time.perf_counter`` around the recovery
alone (the clone of the state is outside). With ``--slow-decisions n`` a slow defense
(RobustLight) recovers, and is timed on, decisions 1..n only, and its ratio is to MDRC over
those same decisions (default: all D; the default run takes a few minutes on 2 vCPUs).
Reported: the mean milliseconds per decision (all intersections batched) and the ratio to
``mdrc_paper``'s mean over the same decisions of the same run; the JSON beside the table keeps
medians, minima and every time.

``{target}`` in a defense spec is the city's target-trained model of the meta study
(``target_model``: its own clean episode of seed 100, 90 epochs, in the model store
``runs/store``); a city without it skips those defenses and says how to make it, unless
``--target-model CITY=PATH`` gives one.

Usage:
    python benchmarks/bench_defenses.py --cities jinan_1 hangzhou_1 --out docs/results/bench_defenses.md
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_attacks import record_states  # noqa: E402

from mdrc_rl.configs import option_from_spec  # noqa: E402
from mdrc_rl.envs import DEFAULT_FEATURES  # noqa: E402
from mdrc_rl.io import write_json_atomic, write_text_atomic  # noqa: E402
from mdrc_rl.studies.attacks_report import describe  # noqa: E402
from mdrc_rl.transforms import make_attack  # noqa: E402
from mdrc_rl.transforms.defense_factory import make_defense  # noqa: E402

DEFENSES = (
    "none", "mdrc_paper", "mdrc_ddpm", "ddim_target:model={target}", "robustlight:model={target},repeats={repeats}",
    "dmbp:model={target}", "kalman", "hold", "interp", "zero_fill",
)  # fmt: skip
ATTACKS = (
    "gaussian:scale=3.5", "gaussian:scale=4.0", "uniform:scale=3.5", "uniform:scale=4.0", "minq:scale=4.0",
    "mask_25", "mask_50",
)  # fmt: skip
#: Defenses timed on the first ``--slow-decisions`` decisions only (when it is given).
SLOW = ("robustlight",)
REFERENCE = "mdrc_paper"
#: The target-trained model of the meta study: trained on the city's clean episode of this seed, these epochs.
DATA_SEED, TARGET_EPOCHS = 100, 90
INTERLEAVING = "per decision, the order of the defenses rotated by one place per decision"


def label_of(spec: str) -> str:
    """A defense's row label: its spec without the per-city model and RobustLight's repeats."""
    name, _, options = spec.partition(":")
    kept = [o for o in options.split(",") if o and o not in ("model={target}", "repeats={repeats}")]
    return ":".join([name, ",".join(kept)]) if kept else name


def city_target_model(city: str, store: str) -> Path:
    """The city's target-trained model in ``store``; never collects or trains.

    Raises:
        ValueError: the model (or the recording it is trained on) is not in the store, saying how to make it.
    """
    from mdrc_rl.collectors.recordings import KIND, recording_config
    from mdrc_rl.runs.store import ResultStore
    from mdrc_rl.studies.meta_models import RECORDED_BY, target_model

    model_store = ResultStore(store)
    how = (f"make it with `mdrc train-recovery --method robustlight --scenario {city} collect_seeds=[{DATA_SEED}]` "
           f"or by running the defenses report (`mdrc defenses-report`), or give one with --target-model {city}=PATH")  # fmt: skip
    if model_store.artefact(KIND, recording_config(city, RECORDED_BY, [DATA_SEED])) is None:
        raise ValueError(f"no target model of {city} in {store} (not even its seed-{DATA_SEED} recording): {how}")
    try:
        return target_model(model_store, city, DATA_SEED, {"epochs": TARGET_EPOCHS}, progress=False, train=False)
    except ValueError as err:
        raise ValueError(f"no target model of {city} in {store} ({err}): {how}") from err


def build(specs: list[str], attack: dict, target: Path | None, repeats: int) -> dict[str, tuple]:
    """Label -> (step function, defense config) of every defense the city can run."""
    out = {}
    for spec in specs:
        if "{target}" in spec and target is None:
            continue
        cfg = option_from_spec("defense", spec.format(target=target, repeats=repeats))
        defense = make_defense(cfg, DEFAULT_FEATURES, attack=attack, seed=0)
        out[label_of(spec)] = ((lambda td: td) if defense is None else defense._call, cfg)
    return out


def bench_city(city: str, specs: list[str], attacks: list[str], decisions: int, slow_decisions: int, repeats: int,
               target: Path | None, bar: tqdm) -> dict:  # fmt: skip
    states, policies, n_agents = record_states(city, decisions + 1)
    policy = policies["advanced_max_pressure"][0]
    cells = []
    for attack_spec in attacks:
        attack_cfg = option_from_spec("attack", attack_spec)
        attack = make_attack(attack_cfg, policy=policy, seed=0)
        defenses = build(specs, attack_cfg, target, repeats)
        labels = list(defenses)
        seconds: dict[str, list[float]] = {label: [] for label in labels}
        with torch.no_grad():  # as inside a collector's rollout
            corrupted = [attack(td.clone()) for td in states]
            for i, td in enumerate(corrupted):
                for label in labels[i % len(labels) :] + labels[: i % len(labels)]:
                    if label.partition(":")[0] in SLOW and i > slow_decisions:
                        continue
                    step, state = defenses[label][0], td.clone()
                    start = time.perf_counter()
                    step(state)
                    if i > 0:
                        seconds[label].append(time.perf_counter() - start)
                bar.update()
        for label in labels:
            timed = len(seconds[label])
            reference = seconds[REFERENCE][:timed] if REFERENCE in seconds else []
            ms = 1e3 * statistics.fmean(seconds[label])
            ratio = ms / (1e3 * statistics.fmean(reference)) if reference else None
            cells.append({"attack": attack_spec, "attack_label": describe(attack_cfg), "defense": label,
                          "config": defenses[label][1], "decisions_timed": timed, "ms": ms, "ratio_to_mdrc": ratio,
                          "median_ms": 1e3 * statistics.median(seconds[label]), "min_ms": 1e3 * min(seconds[label]),
                          "seconds": seconds[label]})  # fmt: skip
    return {"intersections": n_agents, "target_model": None if target is None else str(target), "cells": cells}


def _cell(cell: dict | None) -> str:
    if cell is None:
        return "–"
    ratio = "–" if cell["ratio_to_mdrc"] is None else f"{cell['ratio_to_mdrc']:.2f}"
    return f"{cell['ms']:.2f} ({ratio})"


def markdown(result: dict) -> str:
    m = result["machine"]
    ran = {c["defense"].partition(":")[0] for r in result["cities"].values() for c in r["cells"]}
    slow = [name for name in SLOW if name in ran]
    lines = [
        "# Recovery time per control step of every defense",
        "",
        f"Made by: `{result['command']}` ({result['wall_s']:.0f} s).",
        f"Machine: {m['platform']}, {m['cpus']} CPUs (shared with other jobs while it ran), torch {m['torch']},",
        f"{m['threads']} torch thread(s), Python {m['python']}, CPU only.",
        "",
        "Cells: mean ms per decision to recover one decision's state (all intersections batched, the sanity check in",
        "front included), and in brackets the ratio to `mdrc_paper`'s mean over the same decisions of the same run. The mean,",
        "not the median: on a shared machine a call is now and then preempted for a time slice (a few ms), which makes",
        "the per-decision times of the fast defenses bimodal; the mean averages that in alike for every defense",
        "(medians, minima and every time: the JSON beside this file). Load average (1, 5, 15 min) at the start:",
        f"{', '.join(map(str, m['load_average']))}.",
        "",
        f"Timed: decisions 1..{result['decisions']} of a recorded clean Advanced-MaxPressure episode (decision 0: a",
        "warm-up), each corrupted once by the attack, then recovered by every defense in turn, interleaved",
        f"{INTERLEAVING}; every defense steps statefully, as in an env.",
        "Noise-level defenses are told the attack's noise std (oracle); MinQ queries Advanced-MaxPressure.",
        "`none`: the timing harness alone. Models: `mdrc_paper`, `mdrc_ddpm` (DDPM, every step) and `kalman`'s process",
        "variance: the shipped jinan_2 model; `ddim_target`, `robustlight`, `dmbp`: the city's target-trained model",
        "(below). What each defense is: docs/defenses.md.",
    ]
    if slow:
        published = "the published setting" if result["repeats"] == 50 else "not the published 50"
        n = result["slow_decisions"]
        timed = "every decision, as the others" if n == result["decisions"] else f"decisions 1..{n} only"
        lines.append(f"{', '.join(slow)}: {result['repeats']} repeats ({published}), timed on {timed}.")
    for city, r in result["cities"].items():
        attacks = list(dict.fromkeys(c["attack"] for c in r["cells"]))
        labels = list(dict.fromkeys(c["defense"] for c in r["cells"]))
        by = {(c["defense"], c["attack"]): c for c in r["cells"]}
        names = {c["attack"]: c["attack_label"] for c in r["cells"]}
        lines += ["", f"### {city} ({r['intersections']} intersections)", ""]
        if r["target_model"]:
            lines += [f"Per-city model (`{{target}}`): `{r['target_model']}`.", ""]
        elif r["skipped"]:
            lines += [f"Not timed: {', '.join(r['skipped'])}. {r['missing']}.", ""]
        lines += ["| defense | " + " | ".join(names[a] for a in attacks) + " |", "|---|" + "---|" * len(attacks)]
        lines += [f"| {label} | " + " | ".join(_cell(by.get((label, a))) for a in attacks) + " |" for label in labels]
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cities", nargs="+", default=["jinan_1", "hangzhou_1"])
    parser.add_argument("--defenses", nargs="+", default=list(DEFENSES),
                        help="defense specs; {target}: the city's target-trained model, {repeats}: --repeats")  # fmt: skip
    parser.add_argument("--attacks", nargs="+", default=list(ATTACKS))
    parser.add_argument("--decisions", type=int, default=20, help="D, timed decisions per cell")
    parser.add_argument("--slow-decisions", type=int, default=None,
                        help=f"decisions timed for {', '.join(SLOW)} (default: all D)")  # fmt: skip
    parser.add_argument("--repeats", type=int, default=50, help="RobustLight's copies averaged (50: the published setting)")
    parser.add_argument("--target-model", action="append", default=[], metavar="CITY=PATH",
                        help="a city's per-city model, instead of the model store's target model")  # fmt: skip
    parser.add_argument("--store", default="runs/store", help="the model store holding the target models")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: one core, as in a busy controller box)")
    parser.add_argument("--out", default="docs/results/bench_defenses.md")
    args = parser.parse_args(argv)
    slow_decisions = args.decisions if args.slow_decisions is None else min(args.slow_decisions, args.decisions)
    if args.decisions < 1 or slow_decisions < 1:
        raise ValueError(f"--decisions and --slow-decisions must be >= 1, got {args.decisions}, {args.slow_decisions}")
    bad = [item for item in args.target_model if "=" not in item]
    if bad:
        raise ValueError(f"--target-model takes CITY=PATH, got {bad}")
    given = dict(item.split("=", 1) for item in args.target_model)
    specs = args.defenses if REFERENCE in args.defenses else [REFERENCE, *args.defenses]
    torch.set_num_threads(args.threads)
    load, start = [round(x, 2) for x in os.getloadavg()], time.perf_counter()
    cities = {}
    with tqdm(total=len(args.cities) * len(args.attacks) * (args.decisions + 1), desc="decisions") as bar:
        for city in args.cities:
            target, missing = Path(given[city]) if city in given else None, None
            if target is None and any("{target}" in s for s in specs):
                try:
                    target = city_target_model(city, args.store)
                except ValueError as err:
                    missing = str(err)
                    print(missing, file=sys.stderr)
            cities[city] = bench_city(city, specs, args.attacks, args.decisions, slow_decisions, args.repeats, target, bar)
            cities[city]["missing"] = missing
            cities[city]["skipped"] = [label_of(s) for s in specs if "{target}" in s] if target is None else []
    command = "python benchmarks/bench_defenses.py " + " ".join(argv if argv is not None else sys.argv[1:])
    result = {
        "command": command.strip(), "wall_s": time.perf_counter() - start, "decisions": args.decisions,
        "slow_decisions": slow_decisions, "slow": list(SLOW), "repeats": args.repeats, "interleaving": INTERLEAVING,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "threads": torch.get_num_threads(),
                    "torch": torch.__version__, "python": platform.python_version(), "load_average": load},
        "cities": cities,
    }  # fmt: skip
    text = markdown(result)
    write_json_atomic(Path(args.out).with_suffix(".json"), result)
    write_text_atomic(args.out, text)
    print(text)
    return result


if __name__ == "__main__":
    main()

"""The cross-city recipe in one command: a generated corpus, its episodes, a pooled model trained on them.

Steps, each the project's own command, each resumable (a killed run started again redoes only
what is missing):

1. ``mdrc corpus --out OUT/corpus --networks N --seed S --probe max_pressure`` (skipped when
   ``OUT/corpus/corpus.json`` is there with the same seed and size);
2. ``mdrc collect --corpus OUT/corpus`` for each episode of ``EPISODES`` (MaxPressure seed 0,
   FixedTime seed 1, MaxPressure with 10% exploration seed 2, Advanced-MaxPressure seed 3), on
   the local ``process`` pool or ``ray`` (``--backend``; a cluster by ``RAY_ADDRESS``); an episode
   already in a city's buffer is not collected again;
3. ``mdrc meta-train --method pooled`` on every city whose MaxPressure probe episode arrived at
   least ``--min-arrived`` of its planned vehicles: a gridlocked source sets every city's units
   (``docs/results/cross_city.md``), at the budget of the second round (100 meta-epochs x 6 cities
   x 50 steps; fewer cities per meta-epoch when fewer are kept), always ``--resume`` (a fresh start where
   no checkpoint is).

``OUT/pipeline.json`` records, per invocation, each step's command and wall seconds (atomically, after each
step) and the cities left out.

Usage:
    python scripts/cross_city_pipeline.py --out runs/cc --backend ray --workers 2
    python scripts/cross_city_pipeline.py --out /tmp/cc --networks 2 --duration 300 --train meta_epochs=1 inner_steps=1
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from mdrc_rl.cli import main as mdrc
from mdrc_rl.io import write_json_atomic
from mdrc_rl.scenarios.corpus import MANIFEST

#: The episodes collected per city: (controller, seed, epsilon).
EPISODES = (("max_pressure", 0, 0.0), ("fixed_time", 1, 0.0), ("max_pressure", 2, 0.1), ("advanced_max_pressure", 3, 0.0))
#: The second round's pooled training (``docs/results/cross_city.md``).
TRAIN = ("meta_epochs=100", "inner_steps=50", "buffer_per_intersection=960", "val_every=10", "patience=null")
#: Cities adapted per meta-epoch (fewer when the corpus keeps fewer).
CITIES_PER_STEP = 6


def trained_cities(manifest: dict, min_arrived: float) -> tuple[list[str], list[str]]:
    """The corpus cities to train on and those left out, by the share of vehicles their probe episode delivered.

    Examples:
        >>> m = {"cities": [{"name": "a", "probe": {"arrived": 0.98}}, {"name": "b", "probe": {"arrived": 0.3}}]}
        >>> trained_cities(m, 0.8)
        (['a'], ['b'])
    """
    keep, drop = [], []
    for city in manifest["cities"]:
        probe = city.get("probe")
        if not isinstance(probe, dict) or "arrived" not in probe:
            raise ValueError(f"corpus city {city.get('name')!r} has no probe episode; make the corpus with --probe max_pressure")
        (keep if float(probe["arrived"]) >= min_arrived else drop).append(city["name"])
    return keep, drop


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--networks", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=3600.0, help="episode seconds of the corpus cities")
    parser.add_argument("--backend", choices=("process", "ray"), default="process")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--min-arrived", type=float, default=0.8)
    parser.add_argument("--name", default="cc_pipeline", help="the meta-train run name")
    parser.add_argument("--train", nargs="*", default=[], help="more meta-train overrides (key=value), after TRAIN's")
    args = parser.parse_args(argv)
    if not 0.0 <= args.min_arrived <= 1.0:
        parser.error(f"--min-arrived must be a share in [0, 1], got {args.min_arrived}")
    corpus, buffers, log_path = args.out / "corpus", args.out / "buffers", args.out / "pipeline.json"
    log = json.loads(log_path.read_text()) if log_path.is_file() else {"runs": []}
    run = {"started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "steps": []}
    log["runs"].append(run)  # one entry per invocation: a resumed run's steps take seconds where nothing was left

    def step(what: str, command: list[str]) -> None:
        started = time.perf_counter()
        if mdrc(command) != 0:
            raise SystemExit(f"{what} failed: mdrc {' '.join(command)}")
        run["steps"].append({"step": what, "command": "mdrc " + " ".join(command), "seconds": time.perf_counter() - started})
        write_json_atomic(log_path, log)

    manifest_path = corpus / MANIFEST
    if manifest_path.is_file():
        manifest = json.loads(manifest_path.read_text())
        if (manifest.get("seed"), manifest.get("networks")) != (args.seed, args.networks):
            parser.error(f"{manifest_path} is a corpus of seed {manifest.get('seed')} with {manifest.get('networks')} "
                         f"networks, not seed {args.seed} with {args.networks}; give another --out")  # fmt: skip
    else:
        step("corpus", ["corpus", "--out", str(corpus), "--networks", str(args.networks), "--seed", str(args.seed),
                        "--duration", str(args.duration), "--probe", "max_pressure", "--quiet"])  # fmt: skip
        manifest = json.loads(manifest_path.read_text())
    for controller, seed, epsilon in EPISODES:
        step(f"collect {controller} seed {seed} epsilon {epsilon}",
             ["collect", "--corpus", str(corpus), "--controller", controller, "--seeds", str(seed), "--epsilon", str(epsilon),
              "--workers", str(args.workers), "--backend", args.backend, "--root", str(buffers), "--quiet"])  # fmt: skip
    keep, drop = trained_cities(manifest, args.min_arrived)
    if len(keep) < 2:
        raise SystemExit(f"{len(keep)} corpus cities delivered {args.min_arrived:.0%} of their vehicles under MaxPressure "
                         f"(left out: {drop}); pooled training needs two or more")  # fmt: skip
    run["left_out"] = drop
    # always --resume: it continues a killed run and starts afresh where no checkpoint is
    step("meta-train", ["meta-train", "--sources", *(str(buffers / c) for c in keep), "--name", args.name,
                        "--method", "pooled", *TRAIN, f"cities_per_step={min(CITIES_PER_STEP, len(keep))}", *args.train,
                        "--resume"])  # fmt: skip
    print(json.dumps(log, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

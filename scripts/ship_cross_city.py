"""Ship a corpus-trained recovery model as ``defense.model=cross_city``, its corpus and held-out results in its provenance.

The weights are copied unchanged. The provenance (``extra``) gains:

- ``source.networks``: every source city with its files' sha256 and its corpus (seed,
  ``corpus.json`` sha256, the command that regenerates it), read from the corpus manifest
  (``mdrc corpus`` is deterministic from its seed: the same files, the same sha256);
- ``shipped``: the file it was copied from and that file's sha256, the defense options it was
  measured with, and the held-out results: mean ATT / clean per test network over the attacks,
  for no defense, this model and jinan_2 (the default), read from the episode records of the
  store (``mdrc_rl.runs.stored_cells``). They are oracle results (the attack's noise level, a
  perfect fault detector), and labelled so.

Usage:
    python scripts/ship_cross_city.py --model docs/results/models/cross_city/mdrc__cc_pooled27_x3.pt \
        --corpus runs/cc/corpus
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

from mdrc_rl.diffusion.checkpoint import read_recovery, shipped_recovery
from mdrc_rl.io import torch_save_atomic
from mdrc_rl.runs.store import file_sha256
from mdrc_rl.runs.stored_cells import UNDEFENDED, collect, mean_ratio, parse_defense

#: The cross-city study's test networks (``docs/results/cross_city.md``), never trained on.
TEST_NETWORKS = ("corpus1000_000_grid", "corpus1000_001_spider", "corpus1000_002_rand", "cologne8", "grid4x4",
                 "hangzhou_1", "jinan_1")  # fmt: skip
ATTACKS = {"gaussian_3.5": "gaussian_3.5", "uniform_3.5": "uniform_3.5", "mask_50": "sensor_failure_WE"}
SEEDS = (0, 1, 2)
#: The options the model was chosen with in the third round (deterministic RePaint).
RECOMMENDED = "repaint_eta=0.0,resamples=1"
#: The fields that pick one run of a model from the store (the oracle defense, default sampler).
PINNED = "noise_std=from_attack,steps=4,repaint_steps=10,ensemble=1,when=always"


def source_networks(cities: list[str], manifest_path: Path) -> list[dict]:
    """Each source city's network from the corpus manifest; a city the corpus lacks is an error."""
    data = manifest_path.read_bytes()
    manifest = json.loads(data)
    by_name = {c["name"]: c for c in manifest["cities"]}
    missing = [c for c in cities if c not in by_name]
    if missing:
        raise ValueError(f"source cities {missing} are not in {manifest_path}; expected the corpus the model trained on")
    corpus = {"seed": manifest["seed"], "networks": manifest["networks"], "corpus_version": manifest["corpus_version"],
              "sumo_version": manifest["sumo_version"], "manifest_sha256": hashlib.sha256(data).hexdigest(),
              "command": f"mdrc corpus --out <folder> --networks {manifest['networks']} --seed {manifest['seed']}"}  # fmt: skip
    return [{"city": c, "scenario": {"name": by_name[c]["sumocfg"], "files_sha256": by_name[c]["files"]},
             "corpus": corpus} for c in cities]  # fmt: skip


def held_out_results(store: Path, model: str) -> dict:
    """Mean ATT / clean per test network (no defense, this model with RECOMMENDED, jinan_2 default)."""
    defenses = dict([parse_defense(f"model=model={model},{PINNED},{RECOMMENDED}"),
                     parse_defense(f"jinan_2=model=jinan_2,{PINNED},repaint_eta=1.0,resamples=2")])  # fmt: skip
    cells = collect(store, list(TEST_NETWORKS), "advanced_max_pressure", ATTACKS, defenses, list(SEEDS))
    out = {}
    for network in TEST_NETWORKS:
        row = {label: mean_ratio(cells, network, list(ATTACKS), label, SEEDS) for label in (UNDEFENDED, "model", "jinan_2")}
        if None in row.values():
            raise ValueError(f"{store} lacks a held-out cell of {network} ({row}); run the test contest first")
        out[network] = {k: round(v, 4) for k, v in row.items()}
    return {"controller": "advanced_max_pressure", "attacks": list(ATTACKS), "seeds": list(SEEDS),
            "metric": "mean over the attacks of ATT / clean ATT", "label": "oracle (the attack's noise level, perfect detector)",
            "networks": out, "page": "docs/results/cross_city.md (third round, the test contest)"}  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True, help="the trained corpus model (.pt)")
    parser.add_argument("--corpus", type=Path, required=True, help="the corpus folder it trained on (corpus.json)")
    parser.add_argument("--store", type=Path, default=Path("docs/results/store"))
    parser.add_argument("--name", default="cross_city", help="the shipped name (defense.model=NAME)")
    parser.add_argument("--out", type=Path, help="where to write it (default: the package's shipped checkpoints)")
    args = parser.parse_args(argv)
    manifest = args.corpus / "corpus.json"
    if not manifest.is_file():
        parser.error(f"{args.corpus} has no corpus.json; make it with mdrc corpus --seed <the model's corpus seed>")
    data = read_recovery(args.model)
    extra = dict(data.get("extra") or {})
    source = dict(extra.get("source") or {})
    if not source.get("cities"):
        parser.error(f"{args.model} names no source cities in its provenance; it cannot be shipped with its corpus")
    source["networks"] = source_networks(list(source["cities"]), manifest)
    extra["source"] = source
    extra["shipped"] = {"name": args.name, "from": args.model.as_posix(), "from_sha256": file_sha256(args.model),
                        "defense_options": RECOMMENDED, "held_out": held_out_results(args.store, args.model.as_posix()),
                        "command": "python scripts/ship_cross_city.py " + " ".join(argv if argv is not None else sys.argv[1:])}  # fmt: skip
    data["extra"] = extra
    out = args.out or shipped_recovery(args.name)
    torch_save_atomic(data, out)
    print(f"wrote {out}")
    for network, row in extra["shipped"]["held_out"]["networks"].items():
        print(f"  {network:24s} undefended {row['undefended']:.3f}  {args.name} {row['model']:.3f}  jinan_2 {row['jinan_2']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

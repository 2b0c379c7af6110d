"""Cost of the cross-city recipe's data step: ``mdrc collect --corpus`` on the local process pool and on Ray, side by side.

The same corpus cities, controller, seed and worker count on both backends, each into a fresh
buffer root, one after the other in this run (so both see the same machine load): wall clock,
seconds per city-episode, and the ratio Ray / process. The episodes are deterministic from the
city files and the seed, so both backends write the same transitions; the benchmark checks that
(the sha256 of every stored episode). A cluster changes the denominator, not the recipe: with
``RAY_ADDRESS`` set, ``--backend ray`` spreads the cities over its nodes, one simulation per
worker process (libsumo holds one per process).

Usage:
    mdrc corpus --out runs/corpus_dev --networks 3 --seed 2000
    python benchmarks/bench_cross_city.py --corpus runs/corpus_dev --out docs/results/bench_cross_city.json
"""

from __future__ import annotations

import argparse
import hashlib
import os
import platform
import tempfile
import time
from pathlib import Path

from mdrc_rl.cli import main as mdrc
from mdrc_rl.io import write_json_atomic, write_text_atomic
from mdrc_rl.scenarios.corpus import corpus_sumocfgs


def stored_episodes(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root`` except the buffers' settings, by path relative to it."""
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.suffix in (".pt", ".memmap", ".npy")}  # fmt: skip


def collect_seconds(corpus: Path, backend: str, workers: int, seed: int, root: Path) -> float:
    started = time.perf_counter()
    code = mdrc(["collect", "--corpus", str(corpus), "--controller", "max_pressure", "--seeds", str(seed), "--workers",
                 str(workers), "--backend", backend, "--root", str(root), "--quiet"])  # fmt: skip
    if code != 0:
        raise SystemExit(f"mdrc collect --backend {backend} failed ({code})")
    return time.perf_counter() - started


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--corpus", type=Path, required=True)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    cities = len(corpus_sumocfgs(args.corpus))
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for backend in ("process", "ray"):
            root = Path(tmp) / backend
            wall = collect_seconds(args.corpus, backend, args.workers, args.seed, root)
            rows[backend] = {"wall_seconds": wall, "seconds_per_city_episode": wall / cities,
                             "episodes": stored_episodes(root)}  # fmt: skip
    same = rows["process"]["episodes"] == rows["ray"]["episodes"] and bool(rows["process"]["episodes"])
    result = {
        "corpus": str(args.corpus), "cities": cities, "workers": args.workers, "seed": args.seed,
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                    "python": platform.python_version(), "load_1min_at_end": os.getloadavg()[0]},
        **{b: {k: v for k, v in r.items() if k != "episodes"} for b, r in rows.items()},
        "ray_over_process": rows["ray"]["wall_seconds"] / rows["process"]["wall_seconds"],
        "same_transitions": same,
    }  # fmt: skip
    text = "\n".join([
        "# Collecting a corpus: the local process pool against Ray", "",
        f"Made by: `python benchmarks/bench_cross_city.py --corpus {args.corpus}"
        f"{'' if args.out is None else ' --out ' + str(args.out)}`.",
        f"{cities} corpus cities, MaxPressure, seed {args.seed}, {args.workers} workers; {result['machine']['cores']} cores, "
        f"1-minute load {result['machine']['load_1min_at_end']:.1f} at the end (other jobs included).", "",
        "| backend | wall (s) | s per city-episode |", "|---|---|---|",
        *(f"| {b} | {rows[b]['wall_seconds']:.1f} | {rows[b]['seconds_per_city_episode']:.1f} |" for b in rows), "",
        f"Ray / process: **{result['ray_over_process']:.2f}x**; the same transitions on both: {same}.", ""])  # fmt: skip
    if args.out is not None:
        write_json_atomic(args.out, result)
        write_text_atomic(args.out.with_suffix(".md"), text)
    print(text)
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())

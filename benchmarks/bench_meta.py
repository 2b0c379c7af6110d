"""Cost of Reptile meta-training: the paper's training-cost table, measured on this CPU.

Settings (the paper's table): 2 cities T = 50, 3 cities T = 50, 3 cities T = 100, 5 cities
T = 150; each 3 meta-iterations x 30 inner steps, batch 16, the paper's denoiser. The
cities' data are one clean Advanced-MaxPressure episode each (seed 0), recorded into the
store ``runs/store`` when missing (the first run pays for SUMO; the timings never do).

Each setting runs in a fresh subprocess, which reports its wall clock for the meta-training
alone (data read and cut into windows beforehand) and its peak resident memory (the whole
process: Python, torch and the data). The paper measured 31.9-62.6 s on an RTX 4090
(42.75 s, 163 MiB GPU for 3 cities T = 100); the target here is 3 cities T = 100 in under 10 s.
A least-squares fit of the wall clock against (cities x inner steps x meta-iterations)
says how the cost grows.

Usage:
    python benchmarks/bench_meta.py --out docs/results/bench_meta.json
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

CITIES = ["jinan_1", "hangzhou_1", "cologne8", "jinan_2", "hangzhou_2"]
SETTINGS = [(2, 50), (3, 50), (3, 100), (5, 150)]
#: The paper's figure where DESIGN.md gives one per setting (its table spans 31.9-62.6 s).
PAPER_SECONDS = {(3, 100): 42.75}

_CHILD = r"""
import json, resource, sys, time, torch
torch.set_num_threads(1)
from mdrc_rl.trainers.reptile import ReptileConfig, ReptileTrainer
data, steps, meta, inner, out = json.loads(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
# the paper's meta-training alone: every window trained on, no validation rounds
trainer = ReptileTrainer(ReptileConfig(data=data, diffusion_steps=steps, meta_epochs=meta, inner_steps=inner,
                                       out_dir=out, logger="none", progress=False, val_fraction=0.0, ema_decay=0.0))
start = time.perf_counter()
trainer.train()
wall = time.perf_counter() - start
print(json.dumps({"wall_seconds": wall, "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "windows": sum(s.shape[0] for s in trainer._scaled)}))
"""


def city_data(store: str) -> list[str]:
    """One clean recording per city (collected once into ``store``)."""
    from mdrc_rl.collectors.recordings import recording, recording_config
    from mdrc_rl.runs.store import ResultStore

    return [str(recording(ResultStore(store), recording_config(c, "advanced_max_pressure", [0]))) for c in CITIES]


def fit(rows: list[dict]) -> dict:
    """wall = a + b * (cities * inner * meta) by least squares, with R^2."""
    xs = [r["cities"] * r["inner_steps"] * r["meta_iterations"] for r in rows]
    ys = [r["wall_seconds"] for r in rows]
    n, mx, my = len(xs), sum(xs) / len(xs), sum(ys) / len(ys)
    sxx = sum((x - mx) ** 2 for x in xs)
    b = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sxx if sxx else 0.0
    a = my - b * mx
    ss_res = sum((y - a - b * x) ** 2 for x, y in zip(xs, ys, strict=True))
    ss_tot = sum((y - my) ** 2 for y in ys)
    return {"intercept_s": a, "seconds_per_inner_step": b, "r2": 1 - ss_res / ss_tot if ss_tot else 1.0, "points": n}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="runs/store")
    parser.add_argument("--meta-iterations", type=int, default=3)
    parser.add_argument("--inner-steps", type=int, default=30)
    parser.add_argument("--out", default="docs/results/bench_meta.json")
    args = parser.parse_args()
    data = city_data(args.store)
    rows = []
    for cities, steps in SETTINGS:
        with tempfile.TemporaryDirectory() as out:
            proc = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(data[:cities]), str(steps),
                                   str(args.meta_iterations), str(args.inner_steps), out],
                                  capture_output=True, text=True, check=True)  # fmt: skip
        measured = json.loads(proc.stdout.strip().splitlines()[-1])
        rows.append({"cities": cities, "names": CITIES[:cities], "diffusion_steps": steps,
                     "meta_iterations": args.meta_iterations, "inner_steps": args.inner_steps,
                     "paper_seconds_rtx4090": PAPER_SECONDS.get((cities, steps)), **measured})  # fmt: skip
        print(json.dumps(rows[-1]))
    result = {"machine": f"{platform.machine()}, 2 vCPUs, Python {platform.python_version()}, torch 1 thread",
              "rows": rows, "fit": fit(rows)}  # fmt: skip
    from mdrc_rl.io import write_json_atomic, write_text_atomic

    write_json_atomic(args.out, result)
    lines = ["# Reptile meta-training cost (`benchmarks/bench_meta.py`)", "",
             f"Made by: `python benchmarks/bench_meta.py --out {args.out}`. {result['machine']}.",
             f"{args.meta_iterations} meta-iterations x {args.inner_steps} inner steps per city, batch 16, the paper's "
             "denoiser; wall clock of the meta-training alone, each setting in a fresh process.", "",
             "| cities | T | wall (s) | paper, RTX 4090 (s) | peak RSS (MiB) | windows |", "|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {', '.join(r['names'])} | {r['diffusion_steps']} | {r['wall_seconds']:.2f} | "
                     f"{r['paper_seconds_rtx4090'] or '– (table: 31.9-62.6)'} | {r['peak_rss_mib']:.0f} | {r['windows']} |")  # fmt: skip
    f = result["fit"]
    lines += ["", f"Fit: wall = {f['intercept_s']:.2f} s + {1000 * f['seconds_per_inner_step']:.1f} ms x (cities x inner steps "
              f"x meta-iterations), R^2 = {f['r2']:.3f}. T does not enter: each step draws one t per window.", ""]  # fmt: skip
    write_text_atomic(Path(args.out).with_suffix(".md"), "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""Hash what the controller sees in a set of defended episodes, to show a refactor changes no output.

Runs short grid2x2 episodes (600 s, Advanced-MaxPressure, seed 0) under attack with each MDRC
configuration the project ships (oracle and blind, stuck-zero, consistency boxed / dropped /
whole intersections, the trust box, white-box PGD through the chain, RobustLight, DMBP, DDPM)
and writes, per case, the episode's metrics and the sha256 of every decision's observation,
received observation and recovered history. Run it before and after a change and compare:

Usage:
    python scripts/hash_defended_episodes.py runs/before.json          # on the old code
    python scripts/hash_defended_episodes.py runs/after.json           # on the new code
    python scripts/hash_defended_episodes.py --compare runs/before.json runs/after.json

Issue 23's item 5 (MDRC as composed transforms) was checked this way: all 12 cases identical
(about 2.5 minutes on 2 cores). Timings are left out; everything else must match exactly.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

HARDENED = {"name": "mdrc", "model": "jinan_2", "noise_std": "estimate", "warm_start": "empty", "trust_radius": 4.0}
ALL_OF_IT = {**HARDENED, "consistency": 3.0, "eta": 1.0}
GAUSSIAN = {"name": "gaussian", "scale": 3.5}
PGD = {"name": "pgd", "scale": 3.0, "steps": 3}
#: Case -> (attack, defense).
CASES = {
    "gaussian": (GAUSSIAN, {"name": "mdrc", "model": "jinan_2"}),
    "gauss_blind": (GAUSSIAN, {"name": "mdrc", "model": "jinan_2", "noise_std": "estimate"}),
    "mask_stuck": ({"name": "sensor_failure", "directions": ["W"]}, {"name": "mdrc", "model": "jinan_2", "stuck_zero": 2.0}),
    "hardened_gauss": (GAUSSIAN, HARDENED),
    "all_minq": ({"name": "minq", "scale": 4.0}, ALL_OF_IT),
    "dropped_share": ({"name": "bias", "scale": 3.0}, {**ALL_OF_IT, "inconsistent": "dropped", "consistency_share": 0.5}),
    "pgd_all": (PGD, ALL_OF_IT),
    "pgd_h": (PGD, HARDENED),
    "robustlight": (GAUSSIAN, {"name": "robustlight", "model": "jinan_2", "repeats": 3}),
    "dmbp_mask": ({"name": "sensor_failure", "directions": ["N"]}, {"name": "dmbp", "model": "jinan_2"}),
    "ddpm": (GAUSSIAN, {"name": "mdrc_ddpm", "model": "jinan_2"}),
    "nosanity_consist": (GAUSSIAN, {"name": "mdrc", "model": "jinan_2", "sanity": False, "consistency": 2.0,
                                    "stuck_zero": 1.0, "trust_radius": 3.0}),  # fmt: skip
}


def hash_case(attack: dict, defense: dict) -> dict:
    from mdrc_rl import keys
    from mdrc_rl.runs.episode import run_episode

    digest = hashlib.sha256()

    def on_step(td):
        for key in (keys.OBSERVATION, keys.OBSERVATION_RECEIVED, keys.RECOVERY_HISTORY):
            value = td.get(key, None)
            if value is not None:
                digest.update(value.detach().contiguous().numpy().tobytes())

    result = run_episode("grid2x2", "advanced_max_pressure", 0, attack=attack, defense=defense, on_step=on_step,
                         progress=False, episode_seconds=600)  # fmt: skip
    out = {k: v for k, v in result.items() if not k.endswith("seconds") and not k.endswith("per_decision")}
    return {**out, "observations_sha256": digest.hexdigest()}


def compare(a: Path, b: Path) -> int:
    before, after = json.loads(a.read_text()), json.loads(b.read_text())
    failed = False
    for case in sorted(set(before) | set(after)):
        differ = sorted(k for k in set(before.get(case, {})) | set(after.get(case, {})) if before.get(case, {}).get(k) != after.get(case, {}).get(k))
        failed |= bool(differ)
        print(f"{case:18s} {'identical' if not differ else 'differs: ' + ', '.join(differ)}")
    return 1 if failed else 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", nargs="?", type=Path, help="where to write the hashes (JSON)")
    parser.add_argument("--cases", nargs="+", choices=list(CASES), default=list(CASES))
    parser.add_argument("--compare", nargs=2, type=Path, metavar=("BEFORE", "AFTER"))
    args = parser.parse_args(argv)
    if args.compare:
        return compare(*args.compare)
    if args.out is None:
        parser.error("give the output file, or --compare BEFORE AFTER")
    import torch
    from tqdm import tqdm

    torch.set_num_threads(1)
    results = {case: hash_case(*CASES[case]) for case in tqdm(args.cases, unit="episode")}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1, sort_keys=True, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""How far the noisiest reading of every stored noise attack stays from the ``absurd`` bound.

Two measurements (docs/reliability/readings.md):

1. **The recordings.** Every clean recording of the committed stores (``trajectories/`` of
   docs/results/store and docs/results/models), replayed through each noise attack of
   docs/results/attacks.md (Gaussian and uniform 3.5 / 4.0, seeds 0-4) and through the worst
   case of every l-inf attack of budget 4.0 (MAD, MinQ, PGD, bias, phase-aware, history
   poisoning: each reading moved by the full 4.0, both ways), against the city's capacity
   bounds (a ``TrafficSignalEnv`` of the city, reset once). Counts the readings each check
   would flag and the smallest distance of a noisy reading to the absurd bound.
2. **The stored records' Gaussian draws.** A Gaussian attack draws its noise from its own
   generator, seeded with the episode's seed, the same whatever the state: the draws of every
   stored Gaussian record (shape (N, 12, F), one draw per reset and decision) are reproduced
   here and their largest size reported. Every other attack of a stored record moves a reading
   by at most its scale (4.0 at most), and a clean reading is within the capacity bounds.

Run: ``.venv/bin/python scripts/absurd_margin.py [--seeds 5]``.
"""

from __future__ import annotations

import argparse
import glob
import json
from pathlib import Path

import torch
from torchrl.envs import Compose, TransformedEnv

from mdrc_rl import keys
from mdrc_rl.collectors.buffers import load_training_data
from mdrc_rl.envs import TrafficSignalEnv
from mdrc_rl.envs.replay import TrajectoryReplayEnv
from mdrc_rl.transforms import make_attack
from mdrc_rl.transforms.capacity import env_bounds
from mdrc_rl.transforms.sanity import ABSURD_MARGIN, CHECKS, SensorSanityCheck, absurd_bounds

ROOT = Path(__file__).resolve().parents[1]
STORES = (ROOT / "docs/results/store", ROOT / "docs/results/models")
NOISE = [("gaussian", 3.5), ("gaussian", 4.0), ("uniform", 3.5), ("uniform", 4.0)]
LINF_BUDGET = 4.0


def scenario_of(config: dict):
    name = config["scenario"]["name"]
    if name.endswith(".sumocfg") and not Path(name).is_file():  # a RESCO city of another venv's sumo-rl
        import sumo_rl

        name = str(Path(sumo_rl.__file__).parent / "nets" / "RESCO" / Path(name).parent.name / Path(name).name)
    return name


def bounds_of(scenario, features) -> tuple[torch.Tensor, torch.Tensor]:
    env = TrafficSignalEnv(scenario, seed=0, features=tuple(features))
    try:
        env.reset()
        return env_bounds(env, tuple(features))
    finally:
        env.close()


def distances(obs: torch.Tensor, valid: torch.Tensor, bounds) -> float:
    """Smallest distance of an existing reading to the absurd bound (sensor units)."""
    low, high = absurd_bounds(*bounds)
    exists = valid.bool().unsqueeze(-1).expand_as(obs)
    gap = torch.minimum(high - obs, obs - low)
    return float(gap[exists].min())


def replay(data: dict, attack: dict | None, seed: int, bounds) -> tuple[dict, float, float]:
    """Flag counts of every check, the smallest gap to the absurd bound, the largest |reading|."""
    env = TrajectoryReplayEnv(data["states"][0], data["phases"][0], data["valid"])
    check = SensorSanityCheck(data["features"], bounds=bounds, checks=CHECKS)
    parts = [t for t in (make_attack(attack, seed=seed) if attack else None, check) if t is not None]
    env = TransformedEnv(env, Compose(*parts))
    seen = []
    td = env.reset()
    while True:
        seen.append(td.get(keys.OBSERVATION_DELIVERED))
        td = env.step(td.set(keys.ACTION, td.get(keys.PHASE)[..., :4].argmax(-1)))[keys.NEXT]
        if bool(td.get(keys.DONE).all()):
            seen.append(td.get(keys.OBSERVATION_DELIVERED))
            break
    obs = torch.stack(seen)
    valid = data["valid"].expand(obs.shape[:-1])
    return dict(check.flag_counts), distances(obs, valid, bounds), float(obs[valid.bool()].abs().max())


def recordings() -> list[tuple[Path, dict]]:
    out = []
    for store in STORES:
        for record in sorted(glob.glob(str(store / "trajectories" / "*.json"))):
            folder = Path(record[: -len(".json")])
            if folder.is_dir():
                out.append((folder, json.loads(Path(record).read_text())["config"]))
    return out


def stored_gaussian_draws() -> tuple[float, int, list]:
    """The largest |draw| x scale of every stored Gaussian record's noise, and how many records."""
    shapes, n = {}, 0
    agents = {"jinan_1": 12, "hangzhou_1": 16, "cologne8": 8, "grid4x4.sumocfg": 16, "ingolstadt7.sumocfg": 7}
    for store in STORES:
        for kind in ("episode", "fidelity"):
            for path in glob.glob(str(store / kind / "*.json")):
                cfg = json.loads(Path(path).read_text())["config"]
                attack = cfg.get("attack") or {}
                if attack.get("name") != "gaussian":
                    continue
                if kind == "fidelity":
                    name = Path(str(cfg["recording"]["scenario"]["name"])).name
                    features = len(cfg["recording"]["env"]["features"])
                else:
                    name = Path(str(cfg["scenario"]["name"])).name
                    features = len(cfg["env"]["features"])
                key = (agents[name], features, int(cfg["seed"]))
                shapes[key] = max(shapes.get(key, 0.0), float(attack["scale"]))
                n += 1
    worst, rows = 0.0, []
    for (agents_n, features, seed), scale in sorted(shapes.items()):
        g = torch.Generator().manual_seed(seed)
        largest = max(float(torch.randn((agents_n, 12, features), generator=g).abs().max()) for _ in range(245))
        rows.append((agents_n, features, seed, scale, largest * scale))
        worst = max(worst, largest * scale)
    return worst, n, rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    args = parser.parse_args()
    worst_gap = float("inf")
    for folder, config in recordings():
        data = load_training_data(folder)
        bounds = bounds_of(scenario_of(config), data["features"])
        flags, gap, size = replay(data, None, 0, bounds)
        print(f"{folder.name}: clean  absurd={flags['absurd']} over_capacity={flags['over_capacity']} "
              f"gap={gap:.1f} max|x|={size:.1f}")  # fmt: skip
        for name, scale in NOISE:
            for seed in range(args.seeds):
                flags, gap, size = replay(data, {"name": name, "scale": scale}, seed, bounds)
                worst_gap = min(worst_gap, gap)
                print(f"  {name} {scale} seed {seed}: absurd={flags['absurd']} over_capacity={flags['over_capacity']} "
                      f"negative={flags['negative']} gap={gap:.1f} max|x|={size:.1f}")  # fmt: skip
        for sign in (1.0, -1.0):  # every l-inf attack of budget 4.0 at its worst: the full budget, one way
            shifted = dict(data, states=data["states"] + sign * LINF_BUDGET * data["valid"].unsqueeze(-1))
            flags, gap, size = replay(shifted, None, 0, bounds)
            worst_gap = min(worst_gap, gap)
            print(f"  l-inf {sign * LINF_BUDGET:+.1f} everywhere: absurd={flags['absurd']} gap={gap:.1f} max|x|={size:.1f}")
    print(f"smallest gap of a noisy reading to the absurd bound over all recordings: {worst_gap:.1f} sensor units")
    worst, n, rows = stored_gaussian_draws()
    for agents, features, seed, scale, largest in rows:
        print(f"  stored Gaussian draws N={agents} F={features} seed {seed} scale {scale:.1f}: largest |noise| {largest:.2f}")
    print(f"largest Gaussian noise of the {n} stored Gaussian records: {worst:.2f} sensor units "
          f"(absurd margin {ABSURD_MARGIN:g}; every other stored attack moves a reading by <= {LINF_BUDGET})")  # fmt: skip


if __name__ == "__main__":
    main()

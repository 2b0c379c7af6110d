"""Road flows on a real benchmark: what the loops see, what they cannot, and what counting them costs.

One episode of a scenario under Advanced-MaxPressure with ``road_flows=True`` and one without,
alternating (``--repeats`` pairs), same seed: the wall-time ratio, and from the flows episode
per kind of road (both ends controlled; a border road in, with no controlled intersection
upstream; a road out, with none downstream) the vehicles the two loops count and the share of
the balance no loop sees (trips that start or end on the road, teleports). That share is what a
conservation check cannot close from detectors alone.

Usage:
    python benchmarks/bench_flows.py --scenario jinan_1 --out docs/results/bench_flows.json
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import torch

from mdrc_rl import keys
from mdrc_rl.controllers import make_controller
from mdrc_rl.envs import TrafficSignalEnv
from mdrc_rl.envs.flows import COUNTS
from mdrc_rl.io import write_json_atomic, write_text_atomic


def run(scenario: str, flows: bool, seed: int) -> tuple[float, dict, dict | None]:
    env = TrafficSignalEnv(scenario, seed=seed, road_flows=flows)
    try:
        policy = make_controller("advanced_max_pressure", env)
        start = time.perf_counter()
        with torch.no_grad():
            td = env.rollout(10_000, policy, break_when_any_done=True)
        wall = time.perf_counter() - start
        roads = None
        if flows:
            nxt = td[keys.NEXT, keys.ROADS]
            roads = {k: nxt[k].numpy() for k in nxt.keys()}  # noqa: SIM118 (iterating a TensorDict walks its batch)
        return wall, env.episode_metrics(), roads
    finally:
        env.close()


def road_kinds(roads: dict) -> dict[str, dict]:
    """Totals per kind of road, and the share of each balance no loop sees."""
    up, down = roads["upstream"][0], roads["downstream"][0]
    kinds = {"internal (both ends controlled)": (up >= 0) & (down >= 0), "border in (none upstream)": (up < 0) & (down >= 0),
             "out (none downstream)": down < 0}  # fmt: skip
    out = {}
    for name, sel in kinds.items():
        tot = {k: int(roads[k][:, sel].sum()) for k in COUNTS}
        came = tot["entered"] + tot["departed"] + tot["teleported_in"]
        gone = tot["left"] + tot["arrived"] + tot["teleported_out"]
        unseen = roads["departed"][:, sel] + roads["teleported_in"][:, sel] - roads["arrived"][:, sel] - roads["teleported_out"][:, sel]
        out[name] = {"roads": int(sel.sum()), **tot,
                     "unseen_in_share": (tot["departed"] + tot["teleported_in"]) / came if came else None,
                     "unseen_out_share": (tot["arrived"] + tot["teleported_out"]) / gone if gone else None,
                     "max_unseen_per_road_interval": int(np.abs(unseen).max()) if unseen.size else 0}  # fmt: skip
    return out


def page(result: dict) -> str:
    lines = [
        f"# Road flows on {result['scenario']} (`benchmarks/bench_flows.py`)",
        "",
        f"Made by: `python benchmarks/bench_flows.py --scenario {result['scenario']} --repeats {result['repeats']}` "
        f"on {result['machine']}, torch {result['torch']}. Advanced-MaxPressure, seed {result['seed']}, one whole episode "
        "per run; runs alternate with and without flows.",
        "",
        f"- Wall time per episode: {result['wall_flows']:.1f} s with road flows, {result['wall_plain']:.1f} s without: "
        f"**{result['ratio']:.2f}x** ({result['roads']} roads read every simulated second). Load average at the start / "
        f"end: {result['load'][0]:.1f} / {result['load'][1]:.1f} on {result['cores']} cores (a ratio measured above about "
        "one job per core is not the cost).",
        f"- The simulation is unchanged: ATT {result['att_flows']:.2f} s with, {result['att_plain']:.2f} s without.",
        "",
        "| road | roads | entered (entry loop) | left (stop-bar loop) | departed on it | arrived on it | teleported in / out | "
        "no loop sees, in | no loop sees, out | largest unseen term, one road and interval |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, k in result["kinds"].items():
        share = lambda x: "–" if x is None else f"{100 * x:.1f}%"  # noqa: E731
        lines.append(f"| {name} | {k['roads']} | {k['entered']} | {k['left']} | {k['departed']} | {k['arrived']} | "
                     f"{k['teleported_in']} / {k['teleported_out']} | {share(k['unseen_in_share'])} | "
                     f"{share(k['unseen_out_share'])} | {k['max_unseen_per_road_interval']} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="jinan_1")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--out", default=None, help="write the JSON here and the page beside it (.md)")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    walls = {True: [], False: []}
    load_start = os.getloadavg()[0]
    for _ in range(args.repeats):
        for flows in (True, False):
            wall, metrics, roads = run(args.scenario, flows, args.seed)
            walls[flows].append(wall)
            if flows:
                flows_metrics, flows_roads = metrics, roads
            else:
                plain_metrics = metrics
    result = {
        "scenario": args.scenario, "seed": args.seed, "repeats": args.repeats,
        "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}", "torch": torch.__version__,
        "wall_flows": min(walls[True]), "wall_plain": min(walls[False]), "ratio": min(walls[True]) / min(walls[False]),
        "roads": int(flows_roads["on"].shape[1]), "att_flows": flows_metrics["att"], "att_plain": plain_metrics["att"],
        "kinds": road_kinds(flows_roads), "load": [load_start, os.getloadavg()[0]], "cores": os.cpu_count(),
    }  # fmt: skip
    print(page(result))
    if args.out:
        write_json_atomic(args.out, result)
        write_text_atomic(str(args.out).removesuffix(".json") + ".md", page(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

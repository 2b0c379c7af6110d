"""The env's cost per simulated second against a raw libsumo loop, side by side.

Both run the same FixedTime plan on the same scenario for a whole episode and read the
same quantities: every second the departed/arrived lists, halting vehicles on every edge
and vehicles on the monitored incoming edges (the metrics), and at every decision the
halting number, vehicles, speeds and positions on each monitored lane and the halting
number of each outgoing lane (the observation). The raw loop does this with bare libsumo
calls and Python lists; the env adds TorchRL specs, TensorDicts, the controller module
and the metrics bookkeeping. Runs alternate (env, raw, env, raw, ...) so drift in machine
load hits both.

Usage:
    python benchmarks/bench_env.py --scenario jinan_1 --repeats 2 --out docs/results/bench_env.json
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch

from mdrc_rl.controllers import make_controller
from mdrc_rl.envs import TrafficSignalEnv
from mdrc_rl.io import write_json_atomic


def run_env(scenario: str) -> tuple[float, dict]:
    env = TrafficSignalEnv(scenario)
    policy = make_controller("fixed_time", env)
    start = time.perf_counter()
    with torch.no_grad():
        env.rollout(10_000, policy, break_when_any_done=True)
    wall = time.perf_counter() - start
    layout = {
        "args": env._sumo_args(),
        "inputs": env._inputs,
        "tls": env.tls_ids,
        "green": env._green,
        "yellow": [
            [[t.yellow_state(a, b) for b in env.phase_names] for a in env.phase_names]
            for t in env.topologies
        ],
        "in_lanes": env.sensors.in_lanes,
        "lengths": env.sensors.in_lane_lengths.tolist(),
        "out_lanes": env.sensors.out_lanes,
        "edges": env._all_edges,
        "incoming_edges": env._incoming_edges,
        "seconds": int(env.episode_seconds),
        "metrics": env.episode_metrics(),
    }
    env.close()
    return wall, layout


def run_raw(layout: dict) -> tuple[float, int]:
    from mdrc_rl.envs.simulation import SumoSimulation

    sim = SumoSimulation()
    sim.start(layout["args"], layout["inputs"])
    ls = sim.sumo
    tls, green, yellow = layout["tls"], layout["green"], layout["yellow"]
    edges, incoming = layout["edges"], layout["incoming_edges"]
    arrived = departed = 0
    halting_total = incoming_total = 0
    start = time.perf_counter()
    phase = 0
    for i, t in enumerate(tls):
        ls.trafficlight.setRedYellowGreenState(t, green[i][0])
    for decision in range(layout["seconds"] // 15):
        # FixedTime: first green 15 s, then 25 s green + 5 s yellow per phase.
        new = ((decision * 15 + 15) // 30) % 4
        seconds = [15]
        if new != phase:
            for i, t in enumerate(tls):
                ls.trafficlight.setRedYellowGreenState(t, yellow[i][phase][new])
            seconds = [5, 10]
        for k, span in enumerate(seconds):
            if k == 1:
                for i, t in enumerate(tls):
                    ls.trafficlight.setRedYellowGreenState(t, green[i][new])
            for _ in range(span):
                ls.simulationStep()
                departed += len(ls.simulation.getDepartedIDList())
                arrived += len(ls.simulation.getArrivedIDList())
                halting_total += sum(ls.edge.getLastStepHaltingNumber(e) for e in edges)
                incoming_total += sum(ls.edge.getLastStepVehicleNumber(e) for e in incoming)
                ls.simulation.getStartingTeleportNumber()
        phase = new
        obs = []
        for lane, length in zip(layout["in_lanes"], layout["lengths"], strict=True):
            ids = ls.lane.getLastStepVehicleIDs(lane)
            h = ls.lane.getLastStepHaltingNumber(lane)
            running = sum(
                1
                for v in ids
                if ls.vehicle.getSpeed(v) >= 0.1 and ls.vehicle.getLanePosition(v) >= length - 167
            )
            obs.append((h, len(ids), running))
        obs += [ls.lane.getLastStepHaltingNumber(lane) for lane in layout["out_lanes"]]
    wall = time.perf_counter() - start
    sim.close()
    return wall, arrived


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="jinan_1")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    env_times, raw_times = [], []
    for r in range(args.repeats):
        wall, layout = run_env(args.scenario)
        env_times.append(wall)
        raw_wall, raw_arrived = run_raw(layout)
        raw_times.append(raw_wall)
        same = raw_arrived == layout["metrics"]["throughput"]
        print(
            f"repeat {r}: env {wall:.2f} s, raw libsumo {raw_wall:.2f} s, ratio {wall / raw_wall:.3f}"
            f" (throughput env {layout['metrics']['throughput']}, raw {raw_arrived}, same={same})"
        )
    seconds = layout["seconds"]
    result = {
        "scenario": args.scenario,
        "controller": "fixed_time",
        "simulated_seconds": seconds,
        "env_episode_s": statistics.fmean(env_times),
        "raw_episode_s": statistics.fmean(raw_times),
        "env_ms_per_sim_second": 1000 * statistics.fmean(env_times) / seconds,
        "raw_ms_per_sim_second": 1000 * statistics.fmean(raw_times) / seconds,
        "ratio_env_over_raw": statistics.fmean(e / r for e, r in zip(env_times, raw_times, strict=True)),
        "repeats": args.repeats,
        "machine": f"{platform.machine()} {platform.processor() or ''} Python {platform.python_version()}",
    }
    print(
        f"{args.scenario}: env {result['env_ms_per_sim_second']:.2f} ms per simulated s, raw "
        f"{result['raw_ms_per_sim_second']:.2f} ms; env/raw = {result['ratio_env_over_raw']:.3f} "
        f"(target <= 1.25); episode {result['env_episode_s']:.1f} s (target < 15 s)"
    )
    if args.out:
        write_json_atomic(args.out, result)


if __name__ == "__main__":
    main()

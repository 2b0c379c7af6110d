"""Cost per control step of every attack, next to the controller's own decision.

Real states are recorded from a scenario under Advanced-MaxPressure (the env is then
closed, so SUMO does not share the timing). Each attack then corrupts one decision's state
(all intersections at once, as in closed loop) and its time is measured beside the time of
the controller's forward pass on the same state, alternating the two so machine load hits
both alike. Policy-aware attacks query the controller they attack at their default budget
(the ``mad`` option of the attack group). Learned controllers use the scenario's shipped checkpoint,
or, where none is shipped (newyork_1), a freshly initialised network of the same size:
the cost does not depend on the weights.

Usage:
    python benchmarks/bench_attacks.py --scenarios jinan_1 newyork_1 --out docs/results/bench_attacks.json
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch

from mdrc_rl.configs import option_from_spec
from mdrc_rl.controllers import LEARNED, make_controller
from mdrc_rl.controllers.learned import q_network_for_env, q_policy, shipped_checkpoint
from mdrc_rl.envs import TrafficSignalEnv
from mdrc_rl.io import write_json_atomic, write_text_atomic
from mdrc_rl.transforms import attack_label, make_attack

ATTACKS = (
    "gaussian", "uniform", "mad", "minq", "mad:method=pgd", "minq:method=pgd",
    "mask_25", "mask_50", "kriging", "random_missing",
)  # fmt: skip
CONTROLLERS = ("advanced_max_pressure", "advanced_mplight", "advanced_colight")


def record_states(scenario: str, decisions: int, road_flows: bool = False):
    """States of ``decisions`` decisions under Adv-MP, plus a policy per controller (``road_flows``: with the loops' counts)."""
    env = TrafficSignalEnv(scenario, road_flows=road_flows)
    try:
        policies = {}
        for name in CONTROLLERS:
            if name in LEARNED and not shipped_checkpoint(name, scenario).exists():
                net = q_network_for_env(name, env)
                policies[name] = (q_policy(net, env.n_agents, len(env.phase_names)), "untrained, same size")
            else:
                policies[name] = (make_controller(name, env), "shipped" if name in LEARNED else "rule-based")
        amp = policies["advanced_max_pressure"][0]
        states, td = [], env.reset()
        with torch.no_grad():
            for _ in range(decisions):
                states.append(td.clone())
                td = env.step(amp(td))["next"]
        return states, policies, env.n_agents
    finally:
        env.close()


def time_per_call(fn, states, repeats: int) -> list[float]:
    """Seconds per call of ``fn`` on each state, ``repeats`` passes over the states."""
    out = []
    for _ in range(repeats):
        start = time.perf_counter()
        for td in states:
            fn(td.clone())
        out.append((time.perf_counter() - start) / len(states))
    return out


def bench(scenario: str, decisions: int, repeats: int) -> list[dict]:
    states, policies, n_agents = record_states(scenario, decisions)
    rows = []
    for controller, (policy, kind) in policies.items():
        for spec in ATTACKS:
            cfg = option_from_spec("attack", spec)
            attack = make_attack(cfg, policy=policy, seed=0)
            # A few warm-up calls, then attack and controller alternately.
            time_per_call(attack, states[:3], 1)
            time_per_call(policy, states[:3], 1)
            attack_t, policy_t = [], []
            with torch.no_grad():
                for _ in range(repeats):
                    attack_t += time_per_call(attack, states, 1)
                    policy_t += time_per_call(policy, states, 1)
            if cfg["name"] not in ("mad", "minq") and controller != CONTROLLERS[0]:
                continue  # policy-blind attacks cost the same whatever the controller
            a_ms, p_ms = 1e3 * statistics.median(attack_t), 1e3 * statistics.median(policy_t)
            rows.append({
                "scenario": scenario, "intersections": n_agents,
                "controller": controller if cfg["name"] in ("mad", "minq") else "any",
                "policy": kind, "attack": attack_label(cfg),
                "attack_ms": a_ms, "controller_ms": p_ms, "attack_over_controller": a_ms / p_ms,
            })  # fmt: skip
            print(f"{scenario:10s} {rows[-1]['controller']:22s} {rows[-1]['attack']:24s} {a_ms:8.2f} ms  (controller {p_ms:.2f} ms)")
    return rows


def markdown(rows: list[dict], command: str, threads: int) -> str:
    lines = [
        "# Attack cost per control step",
        "",
        f"Made by: `{command}`. Machine: {platform.machine()}, 2 vCPUs, torch threads {threads},",
        "Python " + platform.python_version() + ". Median over passes of the time to corrupt one",
        "decision's state (all intersections batched), beside the controller's own forward pass",
        "on the same states, measured alternately. Target: every attack under 5 ms per decision",
        "on jinan_1 at the default query budget (32 candidates in 4 rounds; white-box PGD:",
        "10 gradient steps).",
        "",
        "| scenario | N | attack | attacked controller | attack (ms) | controller forward (ms) | ratio |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        who = r["controller"] + (f" ({r['policy']})" if r["policy"] == "untrained, same size" else "")
        lines.append(
            f"| {r['scenario']} | {r['intersections']} | {r['attack']} | {who} | "
            f"{r['attack_ms']:.2f} | {r['controller_ms']:.2f} | {r['attack_over_controller']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenarios", nargs="+", default=["jinan_1", "newyork_1"])
    parser.add_argument("--decisions", type=int, default=20, help="recorded states per scenario")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: one core, as in a busy controller box)")
    parser.add_argument("--out", default="docs/results/bench_attacks.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = [r for s in args.scenarios for r in bench(s, args.decisions, args.repeats)]
    command = "python benchmarks/bench_attacks.py " + " ".join(argv if argv is not None else __import__("sys").argv[1:])
    write_json_atomic(args.out, {"machine": platform.machine(), "threads": args.threads, "rows": rows})
    write_text_atomic(args.out.replace(".json", ".md"), markdown(rows, command.strip(), args.threads))


if __name__ == "__main__":
    main()

"""Cost per decision of the adaptive attacks against MDRC, as ratios to MinQ in the same run.

States are recorded from a scenario under Advanced-MaxPressure (``bench_attacks.record_states``;
the env is then closed, so SUMO does not share the timing). Each state carries the four
recorded states before it as the recovery's history (``("agents", "recovery_history")``), as
a closed loop's FIFO would. The defense is MDRC with a shipped model behind the default
sanity check (``make_defense``), its noise std the attack scale (the oracle setting MinQ's
``from_attack`` gives). Each attack corrupts one decision's state (all intersections
batched), querying or differentiating ``defense -> controller`` as it does in closed loop;
within every pass it alternates with the reference, MinQ querying the defense at its default
budget (32 candidates in 4 rounds), so machine load hits both alike. Reported: the median
seconds per decision over passes and the ratio to the reference's median of the same passes.

Usage:
    python benchmarks/bench_adaptive.py --decisions 4 --repeats 2 --out docs/results/bench_adaptive.json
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_attacks import record_states  # noqa: E402

from mdrc_rl import keys  # noqa: E402
from mdrc_rl.configs import option_from_spec  # noqa: E402
from mdrc_rl.envs import DEFAULT_FEATURES  # noqa: E402
from mdrc_rl.io import write_json_atomic, write_text_atomic  # noqa: E402
from mdrc_rl.transforms import attack_label, make_attack  # noqa: E402
from mdrc_rl.transforms.defense_factory import make_defense, recovery_of  # noqa: E402

REFERENCE = "minq:scale={scale},knows_defense=true"
ATTACKS = (
    "minq:scale={scale}", "pgd:scale={scale}", "pgd:scale={scale},eot=4", "bias:scale={scale}",
    "phase_aware:scale={scale}", "phase_aware:scale={scale},pattern=avoid", "history_poison:scale={scale}",
    "history_lookahead:scale={scale}", "evade:scale={scale},method=hold", "evade:scale={scale},method=query",
    "evade:scale={scale}",
)  # fmt: skip
CONTROLLERS = ("advanced_max_pressure", "advanced_mplight")


def with_history(states: list, history: int) -> list:
    """Each state with the ``history`` states recorded before it (the first repeated) as its recovery history."""
    out = []
    for i, td in enumerate(states):
        past = [states[max(j, 0)].get(keys.OBSERVATION) for j in range(i - history, i)]
        out.append(td.clone().set(keys.RECOVERY_HISTORY, torch.stack(past, dim=-3)))
    return out


def build(spec: str, scale: float, policy, defense):
    """The attack of an option spec at ``scale``, given the controller and the defense."""
    return make_attack(option_from_spec("attack", spec.format(scale=scale)), policy=policy, seed=0, defense=defense)


def seconds_per_decision(fn, states) -> float:
    start = time.perf_counter()
    for td in states:
        fn(td.clone())
    return (time.perf_counter() - start) / len(states)


def bench(scenario: str, decisions: int, repeats: int, scale: float, model: str) -> tuple[list[dict], dict]:
    states, policies, n_agents = record_states(scenario, decisions + 4)
    defense = make_defense({"name": "mdrc", "model": model, "noise_std": scale}, DEFAULT_FEATURES)
    states = with_history(states, recovery_of(defense).model.history)[4:]
    rows, setting = [], {"scenario": scenario, "intersections": n_agents, "model": model, "scale": scale}
    with torch.no_grad():
        setting["defense_s"] = statistics.median(seconds_per_decision(defense, states) for _ in range(repeats))
    for controller in CONTROLLERS:
        policy = policies[controller][0]
        reference = build(REFERENCE, scale, policy, defense)
        for spec in (REFERENCE, *ATTACKS):
            attack = build(spec, scale, policy, defense)
            seconds_per_decision(attack, states[:1])  # warm-up
            attack_t, reference_t = [], []
            with torch.no_grad():  # as inside a closed-loop rollout
                for _ in range(repeats):
                    attack_t.append(seconds_per_decision(attack, states))
                    reference_t.append(seconds_per_decision(reference, states))
            a, r = statistics.median(attack_t), statistics.median(reference_t)
            label = attack_label(option_from_spec("attack", spec.format(scale=scale)))
            rows.append({"controller": controller, "attack": label, "attack_s": a, "reference_s": r, "ratio_to_minq": a / r})
            print(f"{controller:22s} {label:34s} {1e3 * a:9.1f} ms  (MinQ through MDRC {1e3 * r:7.1f} ms, x{a / r:.2f})")
    return rows, setting


def markdown(rows: list[dict], setting: dict, command: str, threads: int, wall: float) -> str:
    lines = [
        "# Adaptive attacks: cost per decision against MDRC",
        "",
        f"Made by: `{command}` ({wall:.0f} s).",
        f"Machine: {platform.machine()}, {os.cpu_count()} vCPUs shared with other jobs while it ran, torch threads",
        f"{threads}, Python {platform.python_version()}, CPU only. Scenario {setting['scenario']} ({setting['intersections']}",
        f"intersections); defense MDRC with the shipped model `{setting['model']}`, noise std {setting['scale']}, the",
        f"default sanity check (its own pass: {1e3 * setting['defense_s']:.1f} ms per decision); l-inf scale {setting['scale']}.",
        "",
        "Median milliseconds per decision over passes (all intersections batched); every pass alternates",
        "the attack with the reference, MinQ querying MDRC + controller (32 candidates in 4 rounds), and",
        "the ratio is to the reference's median of the same passes. `pgd_4.0_s20`: white-box PGD, 20",
        "steps through MDRC (BPDA); `_eot4`: 4 draws of the sampler's noise per step (MDRC at eta 0 is",
        "deterministic, so this row prices EOT, it buys nothing here); `poison_lookahead_..._s10`: 10 PGD",
        "steps on the deviation of the recovered state; `minq_4.0_q32r4`: MinQ querying the controller",
        "alone; `evade_*`: the detector-evasion attacks, each proposal cut to this defense's envelope (here the",
        "sanity bounds only: oracle MDRC has no quiet level; the cut against the hardened defense is dearer).",
        "What each attack does: docs/adaptive_attacks.md.",
        "",
        "| controller | attack | ms per decision | MinQ through MDRC (ms) | ratio to MinQ |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['controller']} | {r['attack']} | {1e3 * r['attack_s']:.2f} | {1e3 * r['reference_s']:.2f} | "
                     f"{r['ratio_to_minq']:.2f} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="jinan_1")
    parser.add_argument("--decisions", type=int, default=10, help="timed states (decisions) per pass")
    parser.add_argument("--repeats", type=int, default=3, help="passes over the states")
    parser.add_argument("--scale", type=float, default=4.0)
    parser.add_argument("--model", default="jinan_2", help="the MDRC model (shipped city or path)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: one core, as in a busy controller box)")
    parser.add_argument("--out", default="docs/results/bench_adaptive.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    rows, setting = bench(args.scenario, args.decisions, args.repeats, args.scale, args.model)
    wall = time.perf_counter() - start
    command = "python benchmarks/bench_adaptive.py " + " ".join(argv if argv is not None else sys.argv[1:])
    write_json_atomic(args.out, {"machine": platform.machine(), "threads": args.threads, **setting, "wall_s": wall, "rows": rows})
    write_text_atomic(args.out.replace(".json", ".md"), markdown(rows, setting, command.strip(), args.threads, wall))


if __name__ == "__main__":
    main()

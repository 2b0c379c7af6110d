"""Where a defended episode's time goes: undefended and defended episodes side by side in one run.

Each repeat runs the same closed-loop episode (scenario, controller, attack, seed) twice, without
the defense and with it, in one process under one torch thread; the order alternates between
repeats (undefended first, then defended first, ...) so drift in machine load hits both. Per
episode it records, in wall and in CPU seconds (``time.process_time``): the episode (wall: its
``wall_seconds``, reset to last step; CPU: the whole episode call, env and model setup
included); the part inside SUMO's ``simulationStep``; the env's own step and reset (SUMO, the
sensor reads and the metrics); the defense's own time (its ``_step`` and ``_reset``: sanity
check and recovery, the span ``defense_seconds_per_decision`` times); and the probe, the second
controller call per decision that ``decisions_changed`` counts.

Reported per repeat and as medians over the repeats, in both clocks, as ratios to the
defense's own time (1.0: the defended loop costs the recovery and nothing more):

- ``added / recovery`` = (defended - undefended) / recovery. It carries SUMO's difference:
  the two episodes decide differently, so SUMO simulates different traffic, and on a shared
  machine the same SUMO episode varies by tens of percent in wall time from one run to the next.
- ``outside SUMO``: the same with each episode's SUMO time taken out. The env's sensor reads
  also depend on the traffic, so this still varies by several percent between repeats.
- ``outside the env``: the same with each episode's env time taken out: what the defended
  loop itself adds beyond the recovery (the probe, the defense's place in the transform
  chain; in CPU seconds also the model load).
- ``probe / recovery``, and ``defended / undefended``.

CPU seconds are what to read on a shared machine: other jobs stretch the wall clock of either
episode (descheduled time), not its CPU time.

Usage:
    python benchmarks/bench_defended.py --scenario jinan_1 --repeats 3 --out docs/results/bench_defended.md
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import shlex
import statistics
import sys
import time
from pathlib import Path

import torch

from mdrc_rl.configs import option_from_spec
from mdrc_rl.io import write_json_atomic, write_text_atomic
from mdrc_rl.runs.grid import episode_config, run_config


def _timed(fn, spent: dict):
    def timed(*args, **kwargs):
        wall, cpu = time.perf_counter(), time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            spent["wall_s"] += time.perf_counter() - wall
            spent["cpu_s"] += time.process_time() - cpu
            spent["calls"] += 1

    return timed


@contextlib.contextmanager
def clocks():
    """Wall and CPU seconds inside SUMO's ``simulationStep``, the defense and the probe, while open.

    The defense is timed on the transform ``make_defense`` returns (its ``_step`` and ``_reset``),
    the same span ``defense_seconds_per_decision`` times; the probe is the second controller call
    per decision that ``decisions_changed`` counts (``_ChangedDecisions.update``).
    """
    import libsumo

    from mdrc_rl.envs import TrafficSignalEnv
    from mdrc_rl.runs import episode
    from mdrc_rl.transforms import defense_factory

    spent = {part: {"wall_s": 0.0, "cpu_s": 0.0, "calls": 0} for part in ("sumo", "env", "defense", "probe")}
    step, make_defense = libsumo.simulationStep, defense_factory.make_defense
    probe = episode._ChangedDecisions.update
    env_step, env_reset = TrafficSignalEnv._step, TrafficSignalEnv._reset

    def timed_defense(*args, **kwargs):
        transform = make_defense(*args, **kwargs)
        if transform is not None:
            for name in ("_step", "_reset"):
                setattr(transform, name, _timed(getattr(transform, name), spent["defense"]))
        return transform

    libsumo.simulationStep = _timed(step, spent["sumo"])
    defense_factory.make_defense = timed_defense
    episode._ChangedDecisions.update = _timed(probe, spent["probe"])
    TrafficSignalEnv._step, TrafficSignalEnv._reset = _timed(env_step, spent["env"]), _timed(env_reset, spent["env"])
    try:
        yield spent
    finally:
        libsumo.simulationStep, defense_factory.make_defense = step, make_defense
        episode._ChangedDecisions.update = probe
        TrafficSignalEnv._step, TrafficSignalEnv._reset = env_step, env_reset


def run_one(cfg: dict) -> dict:
    """One episode of ``cfg``: its wall, CPU, SUMO and defense seconds and the metrics that tell it apart."""
    with clocks() as spent:
        cpu = time.process_time()
        result = run_config(cfg)
        cpu = time.process_time() - cpu
    return {
        "wall_s": result["wall_seconds"],
        "cpu_s": cpu,
        "sumo_wall_s": spent["sumo"]["wall_s"],
        "sumo_cpu_s": spent["sumo"]["cpu_s"],
        "sumo_steps": spent["sumo"]["calls"],
        "env_wall_s": spent["env"]["wall_s"],
        "env_cpu_s": spent["env"]["cpu_s"],
        "defense_wall_s": spent["defense"]["wall_s"],
        "defense_cpu_s": spent["defense"]["cpu_s"],
        "probe_wall_s": spent["probe"]["wall_s"],
        "probe_cpu_s": spent["probe"]["cpu_s"],
        "defense_reported_s": result.get("defense_seconds_per_decision", 0.0) * result["decisions"],
        "decisions": result["decisions"],
        "att": result["att"],
        "decisions_changed": result.get("decisions_changed"),
    }


def _ratio(num: float, den: float) -> float:
    return num / den if den else float("nan")


def pair_ratios(undefended: dict, defended: dict) -> dict:
    """How the defended episode's extra time compares with the defense's own, in wall and CPU seconds."""
    out = {}
    for clock in ("wall", "cpu"):
        u, d = undefended[f"{clock}_s"], defended[f"{clock}_s"]
        u_out, d_out = u - undefended[f"sumo_{clock}_s"], d - defended[f"sumo_{clock}_s"]
        u_loop, d_loop = u - undefended[f"env_{clock}_s"], d - defended[f"env_{clock}_s"]
        recovery = defended[f"defense_{clock}_s"]
        out[f"{clock}_added_over_recovery"] = _ratio(d - u, recovery)
        out[f"{clock}_outside_sumo_added_over_recovery"] = _ratio(d_out - u_out, recovery)
        out[f"{clock}_outside_env_added_over_recovery"] = _ratio(d_loop - u_loop, recovery)
        out[f"{clock}_defended_over_undefended"] = _ratio(d, u)
        out[f"{clock}_probe_over_recovery"] = _ratio(defended[f"probe_{clock}_s"], recovery)
    return out


def markdown(result: dict) -> str:
    a, m = result["args"], result["median"]
    rows = [
        "# Where a defended episode's time goes: undefended vs defended, side by side",
        "",
        f"Made by: `{result['command']}`",
        f"(this machine: {result['machine']}; torch threads {result['torch_threads']}).",
        "",
        f"{a['scenario']}, {a['controller']}, attack `{a['attack']}`, defense `{a['defense']}`, seed {a['seed']}, "
        f"{result['decisions']} decisions per episode. Each repeat runs the undefended and the defended episode "
        "in one process, in alternating order. Wall: the episode's `wall_seconds` (reset to last step); CPU: "
        "the process's CPU seconds over the whole episode call (env and model setup included). SUMO: inside "
        "`simulationStep`; env: the env's own step and reset (SUMO, sensor reads, metrics). Recovery: the defense's own time (its `_step` and `_reset`: sanity check and "
        "recovery), the span `defense_seconds_per_decision` times.",
        "",
        "| repeat | first | clock | undefended (s) | defended (s) | SUMO u / d (s) | recovery (s) "
        "| added / recovery | outside SUMO | outside the env | probe / recovery | defended / undefended |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(result["repeats"]):
        u, d, q = r["undefended"], r["defended"], r["ratios"]
        for clock in ("wall", "cpu"):
            rows.append(
                f"| {i} | {r['first']} | {clock} | {u[f'{clock}_s']:.2f} | {d[f'{clock}_s']:.2f} "
                f"| {u[f'sumo_{clock}_s']:.2f} / {d[f'sumo_{clock}_s']:.2f} | {d[f'defense_{clock}_s']:.2f} "
                f"| {q[f'{clock}_added_over_recovery']:.2f} | {q[f'{clock}_outside_sumo_added_over_recovery']:.3f} "
                f"| {q[f'{clock}_outside_env_added_over_recovery']:.3f} | {q[f'{clock}_probe_over_recovery']:.3f} | {q[f'{clock}_defended_over_undefended']:.3f} |"
            )
    for clock in ("wall", "cpu"):
        rows.append(
            f"| median | | {clock} | {m[f'undefended_{clock}_s']:.2f} | {m[f'defended_{clock}_s']:.2f} "
            f"| {m[f'undefended_sumo_{clock}_s']:.2f} / {m[f'defended_sumo_{clock}_s']:.2f} "
            f"| {m[f'recovery_{clock}_s']:.2f} | **{m[f'{clock}_added_over_recovery']:.2f}** "
            f"| {m[f'{clock}_outside_sumo_added_over_recovery']:.3f} "
            f"| **{m[f'{clock}_outside_env_added_over_recovery']:.3f}** "
            f"| {m[f'{clock}_probe_over_recovery']:.3f} | **{m[f'{clock}_defended_over_undefended']:.3f}** |"
        )
    first = result["repeats"][0]
    rows += [
        "",
        "- `added / recovery` = (defended - undefended) / recovery: 1.0 is a defended loop that costs the "
        "recovery and nothing more. It carries SUMO's difference too: the two episodes decide differently, "
        "so SUMO simulates different traffic, and on a shared machine the same SUMO episode varies by tens "
        "of percent in wall time between runs.",
        "- `outside SUMO`: the same with each episode's SUMO time taken out; the env's sensor reads also "
        "depend on the traffic, so it still varies by several percent between repeats. `outside the env`: "
        "the same with each episode's env time (SUMO, sensor reads, metrics) taken out, what the defended "
        "loop itself adds beyond the recovery (the probe, the defense's place in the transform chain; in "
        "CPU also the model load).",
        "- `probe / recovery`: the second controller call per decision that `decisions_changed` counts, "
        "timed directly (skipped where the defense passed on, bit for bit, what it received).",
        f"- ATT undefended {first['undefended']['att']:.2f} s, defended {first['defended']['att']:.2f} s; "
        f"decisions_changed {first['defended']['decisions_changed']}; the same metrics in every repeat: "
        f"{result['same_metrics_every_repeat']}.",
        "",
    ]
    return "\n".join(rows)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="jinan_1")
    parser.add_argument("--controller", default="advanced_max_pressure")
    parser.add_argument("--attack", default="gaussian:scale=3.5", help="an attack spec, name:key=value,...")
    parser.add_argument("--defense", default="mdrc_paper", help="a defense spec, name:key=value,...")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seconds", type=int, default=None, help="episode length (default: the scenario's)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--out", default=None, help="a .md path; the .json beside it gets every number")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    env = {} if args.seconds is None else {"episode_seconds": args.seconds}
    attack = option_from_spec("attack", args.attack)
    configs = {
        "undefended": episode_config(args.scenario, args.controller, args.seed, attack, None, env),
        "defended": episode_config(args.scenario, args.controller, args.seed, attack,
                                   option_from_spec("defense", args.defense), env),
    }  # fmt: skip
    repeats = []
    for r in range(args.repeats):
        order = ("undefended", "defended") if r % 2 == 0 else ("defended", "undefended")
        runs = {role: run_one(configs[role]) for role in order}
        u, d = runs["undefended"], runs["defended"]
        q = pair_ratios(u, d)
        repeats.append({"first": order[0], "undefended": u, "defended": d, "ratios": q})
        print(
            f"repeat {r} ({order[0]} first): wall undefended {u['wall_s']:.2f} s (SUMO {u['sumo_wall_s']:.2f}), "
            f"defended {d['wall_s']:.2f} s (SUMO {d['sumo_wall_s']:.2f}), recovery {d['defense_wall_s']:.2f} s; "
            f"added/recovery wall {q['wall_added_over_recovery']:.2f} cpu {q['cpu_added_over_recovery']:.2f}; "
            f"outside SUMO wall {q['wall_outside_sumo_added_over_recovery']:.3f} "
            f"cpu {q['cpu_outside_sumo_added_over_recovery']:.3f}; outside the env wall "
            f"{q['wall_outside_env_added_over_recovery']:.3f} cpu {q['cpu_outside_env_added_over_recovery']:.3f}; probe/recovery {q['wall_probe_over_recovery']:.3f}",
            flush=True,
        )

    def med(fn):
        return statistics.median(fn(r) for r in repeats)

    keep = ("att", "decisions", "decisions_changed", "sumo_steps")
    median = {}
    for clock in ("wall", "cpu"):
        for role in ("undefended", "defended"):
            median[f"{role}_{clock}_s"] = med(lambda r, role=role, clock=clock: r[role][f"{clock}_s"])
            median[f"{role}_sumo_{clock}_s"] = med(lambda r, role=role, clock=clock: r[role][f"sumo_{clock}_s"])
        median[f"recovery_{clock}_s"] = med(lambda r, clock=clock: r["defended"][f"defense_{clock}_s"])
    median.update({k: med(lambda r, k=k: r["ratios"][k]) for k in repeats[0]["ratios"]})
    result = {
        "command": "python benchmarks/bench_defended.py " + shlex.join(sys.argv[1:] if argv is None else argv),
        "args": vars(args),
        "machine": f"{os.cpu_count()} vCPUs, {platform.machine()}, Python {platform.python_version()}",
        "torch_threads": torch.get_num_threads(),
        "decisions": repeats[0]["defended"]["decisions"],
        "repeats": repeats,
        "same_metrics_every_repeat": all(
            {k: r[role][k] for k in keep} == {k: repeats[0][role][k] for k in keep}
            for r in repeats for role in ("undefended", "defended")
        ),  # fmt: skip
        "median": median,
    }
    print(
        f"median: added/recovery wall {median['wall_added_over_recovery']:.2f} cpu {median['cpu_added_over_recovery']:.2f}; "
        f"outside SUMO wall {median['wall_outside_sumo_added_over_recovery']:.3f} "
        f"cpu {median['cpu_outside_sumo_added_over_recovery']:.3f}; outside the env wall "
        f"{median['wall_outside_env_added_over_recovery']:.3f} cpu {median['cpu_outside_env_added_over_recovery']:.3f}; "
        f"defended/undefended wall "
        f"{median['wall_defended_over_undefended']:.3f} cpu {median['cpu_defended_over_undefended']:.3f}; "
        f"probe/recovery {median['wall_probe_over_recovery']:.3f}"
    )
    if args.out:
        out = Path(args.out)
        write_json_atomic(out.with_suffix(".json"), result)
        write_text_atomic(out.with_suffix(".md"), markdown(result))
    return result


if __name__ == "__main__":
    main()

"""Soak test of the recovery service: at least 32,389 cycles through the real server over loopback, with faults.

The server is ``mdrc serve`` in its own process (jinan_1, Advanced-MaxPressure, the default defense, deadline
200 ms, fault injection on); the field is SUMO in this process (``mdrc_rl.serving.field``), as fast as the
service answers (accelerated), one jinan_1 episode (240 cycles) after another. Episodes 0-4 run without faults
(seeds 0-4): the references. Every later episode runs one fault kind, by its number, on the seed ``e % 5``:

- ``sensor_groups``: the west and east sensors of four signals report nothing (null) for 30 cycles, then return;
- ``nan_bursts``: every 40 cycles, one signal's readings are all NaN for 3 cycles;
- ``absurd_and_garbage``: readings a million times too large at two signals for 10 cycles; every 25 cycles the
  message is first sent garbled (random bytes, or the JSON cut in half), then again whole;
- ``slow_and_crash``: the model made 400 ms slow for 10 cycles (beyond the deadline), then crashing for 5;
- ``attack``: Gaussian noise of 3.5 on the field side, between the sensors and the network.

In the middle of the soak the server is killed (SIGKILL) and started again; the field's cycles meanwhile get no
answer, keep their phases, and are paced at 1 s each (a deployment's cycle), so the outage counts in seconds of
a 1 Hz loop, not in accelerated cycles. Every answered phase is checked against the plan independently of the
service (it exists at that signal; a change only after min green and clearance). Each finished episode is
appended to ``runs/soak/episodes.jsonl``, so a killed soak resumes at its next episode.

Report (``docs/results/deployment.md`` / ``.json``): decision availability (target >= 99.9%), out-of-plan
recommendations (target 0), latency p50/p99/max per cycle (target p99 <= 50 ms), fallbacks by cause, and the ATT
of the reference episodes against the same episodes in process (they should agree) and of each fault kind
against its seed's reference.

Usage:
    python benchmarks/soak_service.py                     # 135 episodes: 32,400 cycles
    python benchmarks/soak_service.py --episodes 8 --out runs/soak/short.md --log runs/soak/short.jsonl
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import platform
import random
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

from mdrc_rl.io import write_json_atomic, write_text_atomic
from mdrc_rl.serving.field import percentile, run_field

SCENARIO, CONTROLLER, SEEDS, CYCLES_PER_EPISODE = "jinan_1", "advanced_max_pressure", 5, 240
FAULTS = ("sensor_groups", "nan_bursts", "absurd_and_garbage", "slow_and_crash", "attack")
PAPER_CYCLES = 32_389


def fault_of(episode: int) -> str:
    return "none" if episode < SEEDS else FAULTS[episode % len(FAULTS)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``mdrc serve`` in its own process, started, killed and started again."""

    def __init__(self, port: int, log: Path) -> None:
        self.port, self.log, self.proc = port, log, None
        self.url = f"http://127.0.0.1:{port}"
        self.restarted: float | None = None  # seconds the last restart took to be ready

    def start(self) -> float:
        started = time.perf_counter()
        command = [str(Path(sys.executable).parent / "mdrc"), "serve", "--scenario", SCENARIO, "--controller", CONTROLLER,
                   "--port", str(self.port), "--deadline-ms", "200", "faults=true"]  # fmt: skip
        self.proc = subprocess.Popen(command, stdout=open(self.log, "a"), stderr=subprocess.STDOUT, start_new_session=True)  # noqa: SIM115
        while time.perf_counter() - started < 300:
            if self.proc.poll() is not None:
                raise SystemExit(f"the server exited ({self.proc.returncode}); see {self.log}")
            try:
                with urllib.request.urlopen(f"{self.url}/ready", timeout=1) as r:
                    if r.status == 200:
                        return time.perf_counter() - started
            except OSError:
                time.sleep(0.2)
        raise SystemExit(f"the server did not become ready in 300 s; see {self.log}")

    def restart(self) -> None:
        self.restarted = self.start()

    def kill(self) -> None:
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()

    def fault(self, **fault) -> None:
        request = urllib.request.Request(f"{self.url}/fault", data=json.dumps(fault).encode(), method="POST")
        with contextlib.suppress(OSError):  # the server is down: no fault to set
            urllib.request.urlopen(request, timeout=5).close()


def mutator(kind: str, rng: random.Random, server: Server, restart_at: int | None):
    """The per-cycle fault of an episode: changes the reading, sends garbage first, or acts on the server."""

    def mutate(reading: dict, cycle: int):
        obs = reading["observation"]
        if kind == "sensor_groups" and 60 <= cycle < 90:
            for i in range(4):
                for ch in range(6):  # W and E approaches
                    obs[i][ch] = [None] * len(obs[i][ch])
        elif kind == "nan_bursts" and cycle % 40 < 3 and cycle >= 40:
            i = (cycle // 40) % len(obs)
            obs[i] = [[float("nan")] * len(c) for c in obs[i]]
        elif kind == "absurd_and_garbage":
            if 100 <= cycle < 110:
                for i in (1, 5):
                    obs[i] = [[v * 1e6 for v in c] for c in obs[i]]
            if cycle % 25 == 10:
                whole = json.dumps(reading, allow_nan=True).encode()
                return whole[: len(whole) // 2] if cycle % 50 == 10 else bytes(rng.getrandbits(8) for _ in range(200))
        elif kind == "slow_and_crash":
            if cycle == 50:
                server.fault(slow_ms=400)
            elif cycle == 60:
                server.fault(slow_ms=0)
            elif cycle == 150:
                server.fault(crash=5)
        if restart_at is not None and cycle == restart_at:  # killed now, started again beside the running field
            server.kill()
            server.restarting = threading.Thread(target=server.restart, daemon=True)
            server.restarting.start()
        return reading

    return mutate


def plan_violations(log: list[dict], plan) -> int:
    """Answered phases outside the plan: a phase that does not exist at the signal, or a change before the last
    one's clearance and min green have passed (checked here, not by the service)."""
    bad, last_change = 0, [None] * len(plan.phases)
    shown = [row[0] for row in plan.phases]
    for entry in log:
        if entry.get("status") != 200:
            continue
        for i, p in enumerate(entry["phases"]):
            if p not in plan.phases[i]:
                bad += 1
            elif p != shown[i]:
                if last_change[i] is not None and entry["time"] - last_change[i] < plan.clearance + plan.min_green - 1e-9:
                    bad += 1
                last_change[i], shown[i] = entry["time"], p
    return bad


def run_episode_over_http(server: Server, episode: int, restart_at: int | None) -> dict:
    from mdrc_rl.envs import TrafficSignalEnv
    from mdrc_rl.serving.plan import SignalPlan

    kind, seed = fault_of(episode), episode % SEEDS
    server.restarted = None
    mutate = None if kind in ("none", "attack") else mutator(kind, random.Random(episode), server, restart_at)
    if mutate is None and restart_at is not None:
        mutate = mutator("none", random.Random(episode), server, restart_at)
    attack = {"name": "gaussian", "scale": 3.5} if kind == "attack" else None
    started = time.perf_counter()
    summary = asyncio.run(run_field(server.url, SCENARIO, seed=seed, attack=attack, mutate=mutate, timeout_ms=1000))
    if getattr(server, "restarting", None) is not None:
        server.restarting.join()
        server.restarting = None
    env = TrafficSignalEnv(SCENARIO, seed=seed)
    try:
        plan = SignalPlan.from_env(env)
    finally:
        env.close()
    answered = [e["ms"] for e in summary["log"] if e.get("status") == 200]
    return {"episode": episode, "fault": kind, "seed": seed, "cycles": summary["cycles"], "answered": len(answered),
            "recovered": summary["recovered"], "fallbacks": summary["fallbacks"], "refused": summary["refused"],
            "unavailable": summary["unavailable"], "out_of_plan": plan_violations(summary["log"], plan),
            "latency_ms": answered, "att": summary["att"], "restart_s": server.restarted,
            "wall_s": time.perf_counter() - started}  # fmt: skip


def in_process(seed: int) -> float:
    from mdrc_rl.runs.episode import run_episode

    return run_episode(SCENARIO, CONTROLLER, seed, defense="mdrc", progress=False)["att"]


def report(rows: list[dict], refs: dict, command: str, seconds: float) -> tuple[str, dict]:
    cycles = sum(r["cycles"] for r in rows)
    answered = sum(r["answered"] for r in rows)
    latency = [ms for r in rows for ms in r["latency_ms"]]
    fallbacks, refused = {}, {}
    for r in rows:
        for k, v in r["fallbacks"].items():
            fallbacks[k] = fallbacks.get(k, 0) + v
        for k, v in r["refused"].items():
            refused[k] = refused.get(k, 0) + v
    p50, p99, worst = percentile(latency, 50), percentile(latency, 99), max(latency)
    data = {"command": command, "seconds": seconds, "episodes": len(rows), "cycles": cycles, "answered": answered,
            "availability": answered / cycles, "out_of_plan": sum(r["out_of_plan"] for r in rows),
            "latency_ms": {"p50": p50, "p99": p99, "max": worst}, "fallbacks": fallbacks, "refused": refused,
            "unavailable": sum(r["unavailable"] for r in rows), "restarts": [r["restart_s"] for r in rows if r["restart_s"]],
            "in_process_att": refs, "machine": platform.machine()}  # fmt: skip
    by_fault: dict[str, list[dict]] = {}
    for r in rows:
        by_fault.setdefault(r["fault"], []).append(r)
    lines = [
        "# Deployment: the recovery service soaked with faults",
        "",
        f"Made by: `{command}` ({seconds / 60:.0f} min). Machine: {platform.machine()}, 2 vCPUs, Python {platform.python_version()}; "
        "server (`mdrc serve`, jinan_1, Advanced-MaxPressure, `defense=mdrc`, deadline 200 ms) and field (SUMO, "
        "`mdrc_rl.serving.field`) are two processes on it, over loopback HTTP. What each fault is and how the outage "
        "is paced: the docstring of `benchmarks/soak_service.py`.",
        "",
        "| measure | value | target |",
        "|---|---|---|",
        f"| cycles | {cycles:,} ({len(rows)} episodes of 240) | >= {PAPER_CYCLES:,} (the paper's) |",
        f"| decision availability | {100 * answered / cycles:.3f}% ({answered:,} answered) | >= 99.9% (paper: 99.79%) |",
        f"| out-of-plan phases | {data['out_of_plan']} | 0 |",
        f"| latency per cycle, p50 / p99 / max (ms) | {p50:.1f} / {p99:.1f} / {worst:.1f} | p99 <= 50 ms |",
        f"| fallbacks by cause | {', '.join(f'{k} {v}' for k, v in sorted(fallbacks.items())) or 'none'} | |",
        f"| refused messages | {', '.join(f'{k} {v}' for k, v in sorted(refused.items())) or 'none'} | |",
        f"| cycles unanswered (server down) | {data['unavailable']} | |",
        f"| server restarts (s to ready) | {', '.join(f'{s:.1f}' for s in data['restarts']) or 'none'} | |",
        "",
        "Latency is the field's round trip of an answered cycle (the reading out, the phases back), garbled first "
        "sends included where they happened.",
        "",
        "## ATT by fault (s; the reference episodes against the same episodes in process)",
        "",
        "| fault | episodes | ATT mean | ATT of the same seeds without faults | fallbacks | refused | out of plan |",
        "|---|---|---|---|---|---|---|",
    ]
    ref_att = {r["seed"]: r["att"] for r in by_fault.get("none", [])}
    for kind, group in by_fault.items():
        att = statistics.fmean(r["att"] for r in group)
        base = [ref_att[r["seed"]] for r in group if r["seed"] in ref_att]
        fb = sum(sum(r["fallbacks"].values()) for r in group)
        rf = sum(sum(r["refused"].values()) for r in group)
        lines.append(f"| {kind} | {len(group)} | {att:.1f} | {statistics.fmean(base):.1f} | {fb} | {rf} | "
                     f"{sum(r['out_of_plan'] for r in group)} |" if base else f"| {kind} | {len(group)} | {att:.1f} | – | {fb} | {rf} | – |")  # fmt: skip
    lines += ["", "In process (`run_episode`, the same defense and seeds, no service): "
              + ", ".join(f"seed {s}: {a:.2f} s (service: {ref_att.get(s, float('nan')):.2f} s)" for s, a in sorted(refs.items())), ""]
    return "\n".join(lines) + "\n", data


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=-(-PAPER_CYCLES // CYCLES_PER_EPISODE))
    parser.add_argument("--log", default="runs/soak/episodes.jsonl")
    parser.add_argument("--out", default="docs/results/deployment.md")
    args = parser.parse_args(argv)
    log = Path(args.log)
    log.parent.mkdir(parents=True, exist_ok=True)
    done = {json.loads(line)["episode"]: json.loads(line) for line in log.read_text().splitlines() if line.strip()} if log.exists() else {}
    server = Server(_free_port(), log.with_suffix(".server.log"))
    started = time.perf_counter()
    server.start()
    middle = args.episodes // 2
    try:
        for episode in range(args.episodes):
            if episode in done:
                continue
            row = run_episode_over_http(server, episode, restart_at=120 if episode == middle else None)
            with open(log, "a") as fh:  # one line per finished episode: a killed soak resumes after it
                fh.write(json.dumps(row) + "\n")
            done[episode] = row
            print(f"episode {episode} ({row['fault']}, seed {row['seed']}): {row['answered']}/{row['cycles']} answered, "
                  f"ATT {row['att']:.1f}, {row['wall_s']:.0f} s", flush=True)  # fmt: skip
    finally:
        server.kill()
    refs = {seed: in_process(seed) for seed in sorted({r["seed"] for r in done.values() if r["fault"] == "none"})}
    command = "python benchmarks/soak_service.py" + ("" if argv is None and len(sys.argv) == 1 else " " + " ".join(argv or sys.argv[1:]))
    text, data = report([done[e] for e in sorted(done)], refs, command, time.perf_counter() - started)
    write_text_atomic(args.out, text)
    write_json_atomic(Path(args.out).with_suffix(".json"), data)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

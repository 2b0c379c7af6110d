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
    mdrc export --format onnx --model jinan_2 out=runs/export/jinan_2                      # first, for the ONNX backend:
    python benchmarks/soak_service.py --defense-model runs/export/jinan_2 --episodes 30 ...   # the ONNX backend
    python benchmarks/soak_service.py --rate-hz 1 --episodes 2 --no-restart ...              # a 1 Hz loop, no faults
    python benchmarks/soak_service.py --log-field udot_6387 ...                               # a real log as the field

``--log-field``: the field is a real controller log (``mdrc_rl.serving.log_field``), replayed open loop into a
service of one intersection (``grid1x1``, the default defense without the road loops a log lacks): one episode per
hour of the log (12 for 6387), the same faults by episode number (the field-side attack is Gaussian noise of 3.5
added to the readings), the answers checked against the plan and, where the log has phases, compared with the log's
controller. Accelerated, a log's cycles follow each other within milliseconds (no simulation between them), so
a stalled recovery answers many more cycles ``busy`` than with SUMO as the field.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import functools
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
from datetime import datetime, timedelta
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

    def __init__(self, port: int, log: Path, model: str | None = None, scenario: str = SCENARIO, extra: tuple = ()) -> None:
        self.port, self.log, self.proc, self.model = port, log, None, model
        self.scenario, self.extra = scenario, tuple(extra)
        self.url = f"http://127.0.0.1:{port}"
        self.restarted: float | None = None  # seconds the last restart took to be ready

    def start(self) -> float:
        started = time.perf_counter()
        command = [str(Path(sys.executable).parent / "mdrc"), "serve", "--scenario", self.scenario, "--controller", CONTROLLER,
                   "--port", str(self.port), "--deadline-ms", "200", "faults=true",
                   *([f"defense.model={self.model}"] if self.model else []), *self.extra]  # fmt: skip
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
        if kind == "attack_on_log":  # the field-side Gaussian noise of 3.5 of a log's readings (SUMO's goes through run_field)
            reading["observation"] = [[[v + rng.gauss(0.0, 3.5) for v in c] for c in o] for o in obs]
        elif kind == "sensor_groups" and 60 <= cycle < 90:
            for i in range(min(4, len(obs))):
                for ch in range(6):  # W and E approaches
                    obs[i][ch] = [None] * len(obs[i][ch])
        elif kind == "nan_bursts" and cycle % 40 < 3 and cycle >= 40:
            i = (cycle // 40) % len(obs)
            obs[i] = [[float("nan")] * len(c) for c in obs[i]]
        elif kind == "absurd_and_garbage":
            if 100 <= cycle < 110:
                for i in sorted({1 % len(obs), 5 % len(obs)}):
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


def run_episode_over_http(server: Server, episode: int, restart_at: int | None, rate_hz: float | None = None) -> dict:
    from mdrc_rl.envs import TrafficSignalEnv
    from mdrc_rl.serving.plan import SignalPlan

    kind, seed = fault_of(episode), episode % SEEDS
    server.restarted = None
    mutate = None if kind in ("none", "attack") else mutator(kind, random.Random(episode), server, restart_at)
    if mutate is None and restart_at is not None:
        mutate = mutator("none", random.Random(episode), server, restart_at)
    attack = {"name": "gaussian", "scale": 3.5} if kind == "attack" else None
    started = time.perf_counter()
    summary = asyncio.run(run_field(server.url, SCENARIO, seed=seed, attack=attack, mutate=mutate, timeout_ms=1000, rate_hz=rate_hz))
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


#: ``--log-field``: the served city (one intersection), the defense without the road loops a log lacks, and the window.
LOG_SCENARIO = "grid1x1"
LOG_DEFENSE = ("defense.conservation=0", "defense.silent_window=0", "defense.floor=0")
LOG_WINDOWS = {"udot_6387": (datetime(2023, 6, 14, 12), 12), "udot_7115": (0.0, 1)}  # start, hours (7115: its 31 min)


@functools.lru_cache(maxsize=1)
def log_plan():
    """The served one-intersection city's signal plan (built once: every log episode checks against it)."""
    from mdrc_rl.envs import TrafficSignalEnv
    from mdrc_rl.serving.plan import SignalPlan

    env = TrafficSignalEnv(LOG_SCENARIO, seed=0)
    try:
        return SignalPlan.from_env(env)
    finally:
        env.close()


def run_log_episode_over_http(server: Server, name: str, episode: int, restart_at: int | None, rate_hz: float | None) -> dict:
    """Hour ``episode`` of the log replayed open loop (``mdrc_rl.serving.log_field``), with the fault of its number."""
    from mdrc_rl.serving.log_field import log_steps, replay_log

    start, hours = LOG_WINDOWS[name]
    seconds = 3600 if hours > 1 else 1860
    begin = start + timedelta(hours=episode) if isinstance(start, datetime) else start
    kind = fault_of(episode)
    steps = log_steps(name, begin, seconds)
    mutate = mutator("attack_on_log" if kind == "attack" else kind, random.Random(episode), server, restart_at)
    server.restarted = None
    started = time.perf_counter()
    summary = asyncio.run(replay_log(server.url, steps, mutate=mutate, timeout_ms=1000, rate_hz=rate_hz, seed=episode))
    if getattr(server, "restarting", None) is not None:
        server.restarting.join()
        server.restarting = None
    answered = [e["ms"] for e in summary["log"] if e.get("status") == 200]
    return {"episode": episode, "fault": kind, "seed": episode, "cycles": summary["cycles"], "answered": len(answered),
            "recovered": summary["recovered"], "fallbacks": summary["fallbacks"], "refused": summary["refused"],
            "unavailable": summary["unavailable"], "out_of_plan": plan_violations(summary["log"], log_plan()),
            "latency_ms": answered, "att": None, "agreement": summary["agreement"], "restart_s": server.restarted,
            "wall_s": time.perf_counter() - started, "window": str(begin)}  # fmt: skip


def in_process(seed: int, model: str | None = None) -> float:
    from mdrc_rl.runs.episode import run_episode

    return run_episode(SCENARIO, CONTROLLER, seed, defense=served_spec(model), progress=False)["att"]


def served_spec(model: str | None = None, log_field: bool = False) -> str:
    """The served defense as a spec: the default, with ``--defense-model``'s model and a log's missing loops."""
    options = [*([f"model={model}"] if model else []), *([o.removeprefix("defense.") for o in LOG_DEFENSE] if log_field else [])]
    return "mdrc" + (":" + ",".join(options) if options else "")


def served_label(model: str | None = None, log_field: bool = False) -> str:
    """The served defense's label (``runs.episode.defense_label``): which default a soak measured, in its log and report."""
    from mdrc_rl.configs import option_from_spec
    from mdrc_rl.runs.episode import defense_label
    from mdrc_rl.runs.grid import defense_identity

    return defense_label(defense_identity(option_from_spec("defense", served_spec(model, log_field))))


def read_log(log: Path, label: str) -> dict[int, dict]:
    """The finished episodes of a soak's log, by number; a log another defense wrote is refused (a resumed soak measures one)."""
    if not log.exists():
        return {}
    done = {}
    lines = log.read_text().splitlines()
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as error:
            if n == len(lines):  # the episode being written when the soak was killed: dropped, it runs again
                write_text_atomic(log, "".join(f"{kept}\n" for kept in lines[:-1]))
                print(f"{log}:{n}: a line cut short (the soak was killed while writing it) dropped; that episode runs again")
                break
            raise ValueError(f"{log}:{n} is not a JSON line ({error}); move the log aside to start the soak afresh") from None
        if row.get("defense") != label:
            raise ValueError(f"{log}:{n} was written serving {row.get('defense', 'an unlabelled defense')!r}, this soak serves "
                             f"{label!r}: give another --log, or move that one aside")  # fmt: skip
        done[int(row["episode"])] = row
    return done


def report(rows: list[dict], refs: dict, command: str, seconds: float, model: str | None = None,
           rate_hz: float | None = None, log_field: str | None = None, label: str | None = None) -> tuple[str, dict]:  # fmt: skip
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
            "in_process_att": refs, "machine": platform.machine(), "defense_model": model, "rate_hz": rate_hz,
            "log_field": log_field, "defense": label}  # fmt: skip
    by_fault: dict[str, list[dict]] = {}
    for r in rows:
        by_fault.setdefault(r["fault"], []).append(r)
    if log_field:
        served = (f"server (`mdrc serve`, {LOG_SCENARIO}, Advanced-MaxPressure, `defense=mdrc` without the road loops a log lacks "
                  f"(`{' '.join(LOG_DEFENSE)}`), deadline 200 ms) and field (the real log of UDOT signal {log_field.removeprefix('udot_')} "
                  "replayed open loop, `mdrc_rl.serving.log_field`: one episode per hour of it, the answers validated, not applied; "
                  "every feature the service reads is the step's detector count, as that module says)")
    else:
        served = ("server (`mdrc serve`, jinan_1, Advanced-MaxPressure, `defense=mdrc`" + (f" with `defense.model={model}`" if model else "")
                  + ", deadline 200 ms) and field (SUMO, `mdrc_rl.serving.field`, "
                  + (f"paced at {rate_hz:g} cycles per second" if rate_hz else "as fast as the service answers") + ")")
    lines = [
        "# Deployment: the recovery service soaked with faults" + (f", a real log as the field ({log_field})" if log_field else ""),
        "",
        f"Made by: `{command}` ({seconds / 60:.0f} min). Machine: {platform.machine()}, 2 vCPUs, Python {platform.python_version()}; "
        + served + " are two processes on it, over loopback HTTP. What each fault is and how the outage "
        "is paced: the docstring of `benchmarks/soak_service.py`." + (f" The defense served: `{label}`." if label else ""),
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
    ]
    if log_field:
        lines += ["## By fault (open loop: the share of answered steps whose phase is the one the log's controller showed, where "
                  "the log has phases)", "", "| fault | episodes | agreement with the log's controller | fallbacks | refused | out of plan |",
                  "|---|---|---|---|---|---|"]  # fmt: skip
        for kind, group in by_fault.items():
            agree = [r["agreement"] for r in group if r.get("agreement") is not None]
            fb = sum(sum(r["fallbacks"].values()) for r in group)
            rf = sum(sum(r["refused"].values()) for r in group)
            lines.append(f"| {kind} | {len(group)} | {statistics.fmean(agree):.1%} | {fb} | {rf} | {sum(r['out_of_plan'] for r in group)} |"
                         if agree else f"| {kind} | {len(group)} | – (no phases in the log) | {fb} | {rf} | {sum(r['out_of_plan'] for r in group)} |")  # fmt: skip
        lines.append("")
        return "\n".join(lines) + "\n", data
    lines += [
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
    parser.add_argument("--defense-model", default=None, help="the default defense's model: a shipped name, a .pt or an ONNX export folder")
    parser.add_argument("--rate-hz", type=float, default=None, help="cycles per second of wall time (default: as fast as answered)")
    parser.add_argument("--no-restart", action="store_true", help="do not kill and restart the server in the middle")
    parser.add_argument("--log-field", choices=sorted(LOG_WINDOWS), default=None,
                        help="replay a real controller log as the field (open loop, one episode per hour) instead of SUMO")
    args = parser.parse_args(argv)
    if args.log_field:
        args.episodes = min(args.episodes, LOG_WINDOWS[args.log_field][1])
    log = Path(args.log)
    log.parent.mkdir(parents=True, exist_ok=True)
    label = served_label(args.defense_model, bool(args.log_field))
    done = read_log(log, label)
    server = Server(_free_port(), log.with_suffix(".server.log"), args.defense_model,
                    *((LOG_SCENARIO, LOG_DEFENSE) if args.log_field else ()))  # fmt: skip
    started = time.perf_counter()
    server.start()
    middle = args.episodes // 2
    try:
        for episode in range(args.episodes):
            if episode in done:
                continue
            restart_at = 120 if episode == middle and not args.no_restart else None
            if args.log_field:
                row = run_log_episode_over_http(server, args.log_field, episode, restart_at, args.rate_hz)
            else:
                row = run_episode_over_http(server, episode, restart_at, args.rate_hz)
            row["defense"] = label
            with open(log, "a") as fh:  # one line per finished episode: a killed soak resumes after it
                fh.write(json.dumps(row) + "\n")
            done[episode] = row
            att = "open loop" if row["att"] is None else f"ATT {row['att']:.1f}"
            print(f"episode {episode} ({row['fault']}, seed {row['seed']}): {row['answered']}/{row['cycles']} answered, "
                  f"{att}, {row['wall_s']:.0f} s", flush=True)  # fmt: skip
    finally:
        server.kill()
    refs = {} if args.log_field else {seed: in_process(seed, args.defense_model) for seed in sorted({r["seed"] for r in done.values() if r["fault"] == "none"})}
    command = "python benchmarks/soak_service.py" + ("" if argv is None and len(sys.argv) == 1 else " " + " ".join(argv or sys.argv[1:]))
    text, data = report([done[e] for e in sorted(done)], refs, command, time.perf_counter() - started, args.defense_model, args.rate_hz,
                        args.log_field, label)  # fmt: skip
    write_text_atomic(args.out, text)
    write_json_atomic(Path(args.out).with_suffix(".json"), data)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

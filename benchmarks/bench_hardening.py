"""What the hardening options cost per control step, as ratios to blind MDRC and to the paper's MDRC in the same run.

States are recorded on the scenario under Advanced-MaxPressure (see bench_attacks.py) and
corrupted with Gaussian noise of scale 4.0, so every intersection is denoised. For each
scenario, alternating within every pass, on the same states:

- ``blind``: MDRCDefense with the shipped jinan_2 model, ``noise_std=None`` (estimated), quiet 1.5,
  noise window 4, as ``defense=mdrc defense.noise_std=estimate`` builds it;
- ``blind + empty start + trust 4``: the hardened defense of docs/results/hardening.md;
- ``... + consistency 3.0``: plus a forecast (RePaint of every channel) per step;
- ``... randomized (eta 1)``: stochastic DDIM steps instead of deterministic ones;
- ``... + conservation 2``: the hardened defense reading the loops at both ends of every road
  (the states are recorded with ``road_flows=True``; the other methods ignore those counts);
- ``oracle (paper MDRC)``: ``defense=mdrc_paper``, told the noise std (4.0): the step issue 26's cost
  target is a multiple of (bench_recovery's ``denoise``);
- ``default (defense=mdrc)``: the deployable defense, :data:`~mdrc_rl.configs.groups.DEPLOYED_MDRC`
  (the hardened defense, conservation 2, the stop-bar silence check, the floor, the tail test, the
  randomized recovery, the phase test and the offset test at the shifted reading's own level, the box spread), on its
  own model (``jinan_2_T150``; every other method runs ``--model``), and again on the same states under the
  phase-aware pattern 4.0 (the phase test's worst case: it fires at every intersection, and each decision is
  recovered twice) and under the constant bias 4.0 (the offset test's: the same);
- ``default before the own level``: the default with ``phase_level=pooled,conservation_spread=false`` (session 27's),
  on its own model, under the noise and again under the phase-aware pattern;
- ``default before the offset test``: that with ``offset_test=0.0`` too, on its own model;
- ``default before the phase test``: that with ``phase_test=0.0,offset_test=0.0``, on its own model;
- ``default before randomization``: with deterministic steps on ``--model`` and neither test
  (``mdrc_rl.configs.groups.DEFAULT_BEFORE_RANDOMIZED``).

Each method runs as a stateful step (``_call``: the FIFO advances), as inside an env.

Usage:
    python benchmarks/bench_hardening.py --scenarios jinan_1 --out docs/results/bench_hardening.json
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_attacks import record_states  # noqa: E402

from mdrc_rl.configs.groups import DEPLOYED_MDRC  # noqa: E402
from mdrc_rl.diffusion.checkpoint import shipped_recovery  # noqa: E402
from mdrc_rl.io import write_json_atomic, write_text_atomic  # noqa: E402
from mdrc_rl.transforms import (  # noqa: E402
    ConstantBiasAttack,
    GaussianNoiseAttack,
    MDRCDefense,
    PhaseAwareAttack,
    load_recovery,
)
from mdrc_rl.transforms.defense_factory import BLIND_QUIET, BLIND_WINDOW  # noqa: E402

HARDENED = {"warm_start": "empty", "trust_radius": 4.0}
#: The default on the same states under the phase-aware pattern 4.0 instead of the noise: the phase test fires.
PATTERN_ROW = "default (defense=mdrc), phase-aware pattern 4.0"
#: The default under the constant bias 4.0: the offset test fires.
BIAS_ROW = "default (defense=mdrc), constant bias 4.0"
#: The default before the own level (session 27's) under the phase-aware pattern: its second recovery pooled.
BEFORE_OWN_ROW = "default before the own level, phase-aware pattern 4.0"
#: What the defaults before session 28's had of its two changes.
POOLED = {"phase_level": "pooled", "conservation_spread": False}


def methods() -> dict[str, dict]:
    """Method name -> MDRCDefense options (blind: the noise level is estimated)."""
    blind = {"noise_std": None, "quiet": BLIND_QUIET, "noise_window": BLIND_WINDOW}
    default = {**blind, **{k: v for k, v in DEPLOYED_MDRC.items() if k not in ("noise_std", "model")}}
    return {
        "blind": blind,
        "blind + empty start + trust 4": {**blind, **HARDENED},
        "... + consistency 3.0": {**blind, **HARDENED, "consistency": 3.0},
        "... randomized (eta 1)": {**blind, **HARDENED, "eta": 1.0},
        "... + conservation 2": {**blind, **HARDENED, "conservation": 2.0},
        "oracle (paper MDRC)": {"noise_std": 4.0},
        "default before randomization": {**default, **POOLED, "eta": 0.0, "phase_test": 0.0, "offset_test": 0.0},
        "default before the phase test": {**default, **POOLED, "phase_test": 0.0, "offset_test": 0.0},
        "default before the offset test": {**default, **POOLED, "offset_test": 0.0},
        "default before the own level": {**default, **POOLED},
        "default (defense=mdrc)": default,
    }


def timed(recovery: MDRCDefense, states) -> float:
    recovery._episode = None  # a fresh episode per pass
    start = time.perf_counter()
    for td in states:
        recovery._call(td.clone())
    return (time.perf_counter() - start) / len(states)


def bench(scenario: str, decisions: int, repeats: int, model_path: Path) -> list[dict]:
    states, _policies, n_agents = record_states(scenario, decisions, road_flows=True)
    model = load_recovery(model_path)
    noisy = [GaussianNoiseAttack(4.0, seed=i)(td.clone()) for i, td in enumerate(states)]
    default_model = load_recovery(shipped_recovery(DEPLOYED_MDRC["model"]))  # the default's own model (jinan_2_T150)
    own = ("default before the own level", "default before the offset test", "default before the phase test", "default (defense=mdrc)")
    recoveries = {name: MDRCDefense(default_model if name in own else model, **options) for name, options in methods().items()}
    # the phase test's worst case: every intersection fits the pattern, so every decision is recovered twice
    patterned = [PhaseAwareAttack(4.0)(td.clone()) for td in states]
    biased = [ConstantBiasAttack(4.0)(td.clone()) for td in states]  # the offset test's: the same
    inputs = {**dict.fromkeys(recoveries, noisy), PATTERN_ROW: patterned, BIAS_ROW: biased}
    recoveries[PATTERN_ROW] = recoveries[BIAS_ROW] = recoveries["default (defense=mdrc)"]
    recoveries[BEFORE_OWN_ROW] = MDRCDefense(default_model, **methods()["default before the own level"])
    inputs[BEFORE_OWN_ROW] = patterned
    for name, recovery in recoveries.items():  # warm-up
        timed(recovery, inputs[name][:1])
    times = {name: [] for name in recoveries}
    for _ in range(repeats):
        for name, recovery in recoveries.items():
            times[name].append(timed(recovery, inputs[name]))
    rows = [{"scenario": scenario, "intersections": n_agents, "method": name, "ms": 1e3 * statistics.median(values)}
            for name, values in times.items()]  # fmt: skip
    oracle = next(r["ms"] for r in rows if r["method"].startswith("oracle"))
    for r in rows:
        r["over_blind"] = r["ms"] / rows[0]["ms"]
        r["over_oracle"] = r["ms"] / oracle
        print(f"{scenario:10s} {r['method']:32s} {r['ms']:8.2f} ms  {r['over_blind']:.2f}x blind  {r['over_oracle']:.2f}x oracle")
    return rows


def markdown(rows, command: str, threads: int) -> str:
    lines = [
        "# What hardening costs per control step",
        "",
        f"Made by: `{command}`. Machine: {platform.machine()}, 2 vCPUs, torch threads {threads}, Python",
        f"{platform.python_version()}. Median over passes; every method on the same recorded states under Gaussian",
        "noise 4.0 (the last rows: under the phase-aware pattern 4.0 and the constant bias 4.0, where the phase test and the offset test recover every decision twice), alternating within each pass; the ratios are to blind MDRC and to the paper's MDRC told the noise",
        "std (`defense=mdrc_paper`, the step issue 26's cost target of at most 3x is measured against) in the same run.",
        "",
        "| scenario | N | method | ms / step | / blind | / oracle |",
        "|---|---|---|---|---|---|",
    ]
    lines += [f"| {r['scenario']} | {r['intersections']} | {r['method']} | {r['ms']:.2f} | {r['over_blind']:.2f} | {r['over_oracle']:.2f} |"
              for r in rows]  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenarios", nargs="+", default=["jinan_1"])
    parser.add_argument("--decisions", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--model", default=str(shipped_recovery("jinan_2")))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="docs/results/bench_hardening.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = [r for s in args.scenarios for r in bench(s, args.decisions, args.repeats, Path(args.model))]
    command = "python benchmarks/bench_hardening.py " + " ".join(argv if argv is not None else sys.argv[1:])
    write_json_atomic(args.out, {"machine": platform.machine(), "threads": args.threads, "rows": rows})
    write_text_atomic(args.out.replace(".json", ".md"), markdown(rows, command.strip(), args.threads))


if __name__ == "__main__":
    main()

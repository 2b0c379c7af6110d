"""``docs/results/recovery.md``: how well MDRC recovers the state, and what that buys in ATT.

Fidelity (open loop): a clean recorded episode of each city (Advanced-MaxPressure, seed 0,
``runs/trajectories/<city>.pt``, collected when missing) is replayed through each attack and
each defense (none = the corrupted input, last value held, per-channel Kalman filter, MDRC);
MAE / RMSE / PSNR of what the controller would see against the clean state. Replaying the
same recording makes the defenses directly comparable.

ATT (closed loop): Advanced-MaxPressure and Advanced-MPLight with MDRC in front under each
attack, MAD and MinQ included, next to their clean and undefended ATTs (the latter from
``docs/results/attacks/``).
"""

from __future__ import annotations

import json
import platform
import statistics
from collections.abc import Sequence
from pathlib import Path

from torchrl.envs import Compose, TransformedEnv
from tqdm.auto import tqdm

from mdrc_rl import keys
from mdrc_rl.config import parse_attack_spec
from mdrc_rl.evaluation.closed_loop import Fidelity, defense_label
from mdrc_rl.evaluation.grid import load_results, mean_std, run_grid
from mdrc_rl.io import write_json_atomic
from mdrc_rl.transforms import attack_label, make_attack

ATTACKS = ("gaussian:scale=3.5", "gaussian:scale=4.0", "uniform:scale=3.5", "uniform:scale=4.0", "mask_25", "mask_50")
#: Closed loop adds the policy-aware attacks (they query the controller, not the defense).
POLICY_AWARE = ("mad:scale=3.5", "mad:scale=4.0", "minq:scale=3.5", "minq:scale=4.0")
#: The same attacker querying defense + controller (its undefended column stays empty).
DEFENSE_AWARE = ("mad:scale=4.0,knows_defense=true", "minq:scale=4.0,knows_defense=true")
DEFENSES = {
    "none": {"name": "none"},
    "last_value": {"name": "last_value"},
    "kalman": {"name": "kalman", "model": "jinan_2"},
    "mdrc": {"name": "mdrc", "model": "jinan_2"},
}
CONTROLLERS = ("advanced_max_pressure", "advanced_mplight")


def trajectory(scenario: str, directory: str | Path = "runs/trajectories", progress: bool = True) -> dict:
    """The clean recorded episode of a city (collected with Adv-MP, seed 0, if missing)."""
    from mdrc_rl.collectors import collect_trajectories, load_trajectories, save_trajectories

    path = Path(directory) / f"{scenario}.pt"
    if not path.exists():
        save_trajectories(collect_trajectories(scenario, "advanced_max_pressure", (0,), progress=progress), path)
    return load_trajectories(path)


def fidelity_run(data: dict, attack: dict, defense: dict, seed: int = 0) -> dict:
    """Replay episode 0 of ``data`` through the attack and defense; fidelity metrics."""
    from mdrc_rl.envs.replay import TrajectoryReplayEnv
    from mdrc_rl.transforms.defense_factory import make_defense

    env = TrajectoryReplayEnv(data["states"][0], data["phases"][0], data["valid"])
    parts = [make_attack(attack, seed=seed), make_defense(dict(defense), data["features"], attack=attack, seed=seed)]
    env = TransformedEnv(env, Compose(*[p for p in parts if p is not None]))
    fidelity = Fidelity()
    td = env.reset()
    while True:
        fidelity.update(td)
        # The recording ignores actions; keep the phase it shows.
        td = env.step(td.set(keys.ACTION, td.get(keys.PHASE)[..., :4].argmax(-1)))[keys.NEXT]
        if bool(td.get(keys.DONE).all()):
            fidelity.update(td)
            break
    return fidelity.summary()


def run_fidelity(scenarios, attack_specs, results_dir, progress=True) -> list[dict]:
    """Every missing (scenario, attack, defense) fidelity run, one JSON each."""
    out, recordings = [], {}
    jobs = [(s, a, d) for s in scenarios for a in attack_specs for d in DEFENSES]
    for scenario, spec, name in tqdm(jobs, desc="fidelity", disable=not progress):
        attack = parse_attack_spec(spec)
        path = Path(results_dir) / f"{scenario}__{attack_label(attack)}__{name}.json"
        if not path.exists():
            if scenario not in recordings:  # read (or collect) each city's recording once
                recordings[scenario] = trajectory(scenario, progress=progress)
            metrics = fidelity_run(recordings[scenario], attack, DEFENSES[name])
            write_json_atomic(path, {"scenario": scenario, "attack": attack_label(attack), "defense": name, **metrics})
        out.append(json.loads(path.read_text()))
    return out


def render(fidelity: list[dict], scenarios, attack_specs, controllers, seeds, closed_dirs, command, closed_specs=None) -> str:
    from mdrc_rl.evaluation.attacks_report import describe

    attacks = [parse_attack_spec(s) for s in attack_specs]
    closed_attacks = [parse_attack_spec(s) for s in (closed_specs or attack_specs)]
    lines = [
        "# State recovery: fidelity and closed-loop ATT",
        "",
        f"Made by: `{command}`. Machine: {platform.machine()}, 2 vCPUs, Python {platform.python_version()}.",
        "MDRC here is the single-city model trained on jinan_2 only (`mdrc train-recovery --scenario",
        "jinan_2`), so every city below is unseen by it. Kalman: process variance from the same",
        "training data, noise variance from the attack. Defenders are told the attack's noise std",
        "(`noise_std: from_attack`); masks come from a perfect fault detector.",
        "",
        "## Fidelity (open loop, one clean recorded episode per city replayed through attack and defense)",
        "",
        "MAE / RMSE / PSNR (dB) of the sensor values the controller sees, against the clean state,",
        "over existing channels and both features (pressure, running). Lower MAE/RMSE and higher",
        "PSNR are better; `corrupted input` is no defense.",
        "",
    ]
    table = {(r["scenario"], r["attack"], r["defense"]): r for r in fidelity}
    for scenario in scenarios:
        lines += [f"### {scenario}", "", "| attack | corrupted input | last value held | Kalman | MDRC |", "|---|---|---|---|---|"]
        for a in attacks:
            cells = []
            for d in DEFENSES:
                r = table.get((scenario, attack_label(a), d))
                cells.append("–" if r is None else f"{r['observed_mae']:.2f} / {r['observed_rmse']:.2f} / {r['observed_psnr']:.1f}")
            lines.append(f"| {describe(a)} | " + " | ".join(cells) + " |")
        lines.append("")
    results = [r for d in closed_dirs for r in load_results(d) if r["seed"] in seeds]
    groups: dict = {}
    for r in results:
        groups.setdefault((r["scenario"], r["controller"], r.get("attack", "none"), r.get("defense", "none")), []).append(r["att"])
    lines += [
        "## Closed loop: ATT (s) with MDRC in front",
        "",
        f"Seeds {', '.join(map(str, seeds))}, mean ± sample std; in brackets the ratio to the clean ATT.",
        "MAD and MinQ query the controller (the attacker does not know the defense), except in",
        "the rows marked \"knows the defense\", where they query MDRC followed by the controller.",
        "",
    ]
    mdrc = defense_label(dict(DEFENSES["mdrc"]))
    for scenario in scenarios:
        lines += [f"### {scenario}", "", "| attack | " + " | ".join(f"{c} no defense | {c} + MDRC" for c in controllers) + " |",
                  "|---|" + "---|---|" * len(controllers)]  # fmt: skip
        for a in closed_attacks:
            cells = []
            for c in controllers:
                clean = groups.get((scenario, c, "none", "none"))
                for d in ("none", mdrc):
                    att = groups.get((scenario, c, attack_label(a), d))
                    if not att or not clean:
                        cells.append("–")
                        continue
                    cells.append(f"{mean_std(att)} ({statistics.fmean(att) / statistics.fmean(clean):.2f}×)" + ("" if len(att) == len(seeds) else f" [{len(att)} seed]"))
            lines.append(f"| {describe(a)} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines) + "\n"


def report(scenarios: Sequence[str], attack_specs: Sequence[str], controllers: Sequence[str], seeds: Sequence[int],
           fidelity_dir, closed_dir, clean_dirs, attacks_dir, command, progress=True, closed_loop=True) -> str:  # fmt: skip
    """Run the missing fidelity runs and closed-loop episodes, then render."""
    fidelity = run_fidelity(scenarios, attack_specs, fidelity_dir, progress)
    closed_specs = [*attack_specs, *POLICY_AWARE, *DEFENSE_AWARE]
    if closed_loop:
        attacks = [parse_attack_spec(s) for s in closed_specs]
        for controller in controllers:
            run_grid(scenarios, [controller], seeds, closed_dir, progress=progress, attacks=attacks, defenses=[DEFENSES["mdrc"]])
    return render(fidelity, scenarios, attack_specs, controllers, seeds, [closed_dir, attacks_dir, *clean_dirs], command, closed_specs)

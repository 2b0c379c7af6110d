"""``docs/results/recovery.md``: how well a defense recovers the state, and what that buys in ATT.

Fidelity (open loop): a clean recorded episode of each city (the ``recovery`` experiment's
recording controller and seed; a store artefact, collected when missing) is replayed
through each attack and each defense of the experiment (none = the corrupted input, last
value held, per-channel Kalman filter, MDRC); MAE / RMSE / PSNR of what the controller would
see against the clean state, and (in records made since) the control fidelity of
:mod:`mdrc_rl.runs.fidelity`: signed biases, pressure order, decision agreement per controller.
Replaying the same recording makes the defenses directly comparable.

ATT (closed loop): the experiment's controllers with its closed-loop defense in front under
each attack, MAD and MinQ included, next to their clean and undefended ATTs. An MDRC defense
runs twice: as configured (the **oracle**, told the attack's noise std, ``noise_std:
from_attack``) and **blind** (:func:`blind_spec`: the same defense estimating the noise std,
``noise_std: estimate``); masks come from a perfect fault detector in both (imperfect
detectors: ``blind.md``). Every run is a record of the result store keyed by its full config.
"""

from __future__ import annotations

import platform
import statistics
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING
from torchrl.envs import Compose, TransformedEnv
from tqdm.auto import tqdm

from mdrc_rl import keys
from mdrc_rl.collectors.recordings import recording, recording_config
from mdrc_rl.configs import option_from_spec
from mdrc_rl.configs.commands import Report, ReportCommand, group_defaults
from mdrc_rl.runs.episode import Fidelity
from mdrc_rl.runs.grid import defense_identity, run_grid
from mdrc_rl.runs.intervals import DEFAULT_SEEDS, mean_interval
from mdrc_rl.runs.store import ResultStore, canonical, with_store
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.scenarios.load import scenario_label
from mdrc_rl.studies.prose import phrase, prose
from mdrc_rl.transforms import attack_label, make_attack

FIDELITY = "fidelity"
#: The code version of a fidelity run's results (``fidelity_run``: the replay, attacks, defenses):
#: bump it in the change that alters them, so the store computes the records older code made again
#: instead of reusing them (``runs/store.py``).
FIDELITY_CODE_VERSION = 1
#: The change that makes a defense spec blind: MDRC estimates the noise std instead of being told it.
BLIND = "noise_std=estimate"


def blind_spec(spec: str) -> str | None:
    """The blind twin of an MDRC defense spec (it estimates the noise std); None for other defenses.

    Examples:
        >>> blind_spec("mdrc_paper"), blind_spec("mdrc_paper:model=jinan_2"), blind_spec("kalman")
        ('mdrc_paper:noise_std=estimate', 'mdrc_paper:model=jinan_2,noise_std=estimate', None)
        >>> blind_spec("mdrc_paper:noise_std=estimate") is None, blind_spec("mdrc") is None  # already blind
        (True, True)
    """
    name, colon, _ = str(spec).partition(":")
    if name not in ("mdrc", "mdrc_paper") or option_from_spec("defense", spec).get("noise_std") == "estimate":
        return None
    return f"{spec}{',' if colon else ':'}{BLIND}"


def closed_loop_defenses(spec: str) -> dict[str, str]:
    """Column label -> defense spec of the closed loop: the defense, and for MDRC its blind twin.

    Examples:
        >>> closed_loop_defenses("mdrc_paper")
        {'MDRC oracle': 'mdrc_paper', 'MDRC blind': 'mdrc_paper:noise_std=estimate'}
        >>> closed_loop_defenses("kalman")
        {'kalman': 'kalman'}
    """
    blind = blind_spec(spec)
    if blind is None:
        return {str(spec).partition(":")[0]: spec}
    return {"MDRC oracle": spec, "MDRC blind": blind}


def replay_layout(data: dict):
    """The (P, 12) phase matrix and (N, P) phase availability of a recording, as the env builds them."""
    from mdrc_rl.layout import phase_names
    from mdrc_rl.phases import phase_availability, phase_matrix

    matrix = phase_matrix(phase_names(4))  # the replay env's action space
    return matrix, phase_availability(data["valid"], matrix)


def replay_policy(data: dict):
    """The recording's rule-based controller, reading the replayed states: what a policy-aware attack queries.

    Built from the layout as the env builds it (a phase's green channels, a phase available
    where it gives green to an existing movement). Learned controllers are not rebuilt here.

    Raises:
        ValueError: the recording's controller is not Advanced-MaxPressure or MaxPressure.
    """
    from tensordict.nn import TensorDictModule

    from mdrc_rl.controllers.rule_based import AdvancedMaxPressure, MaxPressure

    name, features = data.get("controller"), list(data["features"])
    matrix, available = replay_layout(data)
    out_keys = [keys.ACTION_VALUE, keys.ACTION]
    if name == "advanced_max_pressure":
        module = AdvancedMaxPressure(matrix, features.index("pressure"), features.index("running"), phase_available=available)
        return TensorDictModule(module, in_keys=[keys.OBSERVATION, keys.PHASE], out_keys=out_keys)
    if name == "max_pressure" and "raw_pressure" in features:
        return TensorDictModule(MaxPressure(matrix, features.index("raw_pressure"), phase_available=available),
                                in_keys=[keys.OBSERVATION], out_keys=out_keys)  # fmt: skip
    raise ValueError(f"a policy-aware attack replayed on a recording of {name!r} needs its controller; "
                     "only recordings of advanced_max_pressure or max_pressure can be attacked offline")  # fmt: skip


def shipped_learned_controllers(scenario) -> dict:
    """Name -> greedy policy of each learned controller shipped for ``scenario`` (none for other cities)."""
    from mdrc_rl.controllers.learned import LEARNED, load_controller, shipped_checkpoint

    name = scenario_label(scenario)
    return {c: load_controller(c, name) for c in sorted(LEARNED) if shipped_checkpoint(c, name).is_file()}


def fidelity_run(data: dict, attack: dict, defense: dict, seed: int = 0, controllers: Mapping | None = None) -> dict:
    """Replay episode 0 of ``data`` through the attack and defense; fidelity metrics.

    A policy-aware attack (MAD, MinQ) queries the recording's own controller
    (:func:`replay_policy`) on the states it corrupts. Beside MAE / RMSE / PSNR, the control
    fidelity (:mod:`mdrc_rl.runs.fidelity`): channel and phase-pressure biases, pressure order,
    and the decision agreement of the pressure controllers the features allow and of
    ``controllers`` (name -> policy, e.g. :func:`shipped_learned_controllers`).
    """
    from mdrc_rl.envs.replay import TrajectoryReplayEnv
    from mdrc_rl.runs.fidelity import ControlFidelity, policy_decider, rule_based_deciders
    from mdrc_rl.transforms.attacks.factory import ATTACKS
    from mdrc_rl.transforms.defense_factory import make_defense

    env = TrajectoryReplayEnv(data["states"][0], data["phases"][0], data["valid"])
    name = attack.get("name", "none")
    policy = replay_policy(data) if name in ATTACKS and ATTACKS[name].queries_policy else None
    parts = [make_attack(attack, seed=seed, policy=policy),
             make_defense(dict(defense), data["features"], attack=attack, seed=seed)]  # fmt: skip
    env = TransformedEnv(env, Compose(*[p for p in parts if p is not None]))
    matrix, available = replay_layout(data)
    deciders = rule_based_deciders(matrix, available, data["features"])
    deciders |= {name: policy_decider(policy) for name, policy in (controllers or {}).items()}
    fidelity = Fidelity(ControlFidelity(matrix, available, data["features"], deciders))
    td = env.reset()
    while True:
        fidelity.update(td)
        # The recording ignores actions; keep the phase it shows.
        td = env.step(td.set(keys.ACTION, td.get(keys.PHASE)[..., :4].argmax(-1)))[keys.NEXT]
        if bool(td.get(keys.DONE).all()):
            fidelity.update(td)
            break
    return fidelity.summary()


def run_fidelity(store: ResultStore, scenarios, attack_specs, defenses: Mapping[str, str], recorded_by: str,
                 recorded_seed: int, episode_seconds=None, progress=True, compute=True, fields=()) -> dict:  # fmt: skip
    """Every (scenario, attack, defense) fidelity result, keyed by canonical (attack, defense) configs.

    A stored result lacking one of ``fields`` (made before that metric was recorded, e.g.
    ``observed_agreement``) is computed again and replaced; by default every stored result is reused.
    """
    from mdrc_rl.collectors import load_training_data

    out, recordings, learned = {}, {}, {}
    jobs = [(s, a, d) for s in scenarios for a in attack_specs for d in defenses.values()]
    for scenario, spec, d_spec in tqdm(jobs, desc="fidelity", disable=not progress):
        attack, defense = option_from_spec("attack", spec), defense_identity(option_from_spec("defense", d_spec))
        rec = recording_config(scenario, recorded_by, [recorded_seed], episode_seconds=episode_seconds)
        config = {"kind": FIDELITY, "recording": rec, "episode": 0, "attack": attack, "defense": defense, "seed": 0}
        result = store.get(FIDELITY, config, FIDELITY_CODE_VERSION)
        if result is not None and not set(fields) <= set(result):
            result = None if compute else result
        if result is None and compute:
            if scenario not in recordings:  # read (or collect) each city's recording once
                recordings[scenario] = load_training_data(recording(store, rec, progress))
                learned[scenario] = shipped_learned_controllers(scenario)
            plain = {k: v for k, v in defense.items() if k != "checkpoint_sha256"}
            result = fidelity_run(recordings[scenario], attack, plain, controllers=learned[scenario])
            label = f"{scenario_label(scenario)}__{attack_label(attack)}__{defense['name']}"
            store.put(FIDELITY, config, result, label, FIDELITY_CODE_VERSION)
        if result is not None:
            out[(scenario_label(scenario), canonical(attack), canonical(defense))] = result
    return out


def _training_city(model: str) -> str | None:
    """The scenario a shipped model was trained on, from its checkpoint's provenance (None: not shipped, or not said)."""
    import torch

    from mdrc_rl.diffusion.checkpoint import shipped_recovery

    try:
        path = shipped_recovery(model)
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, ValueError, KeyError, RuntimeError):
        return None
    source = (checkpoint.get("extra") or {}).get("source") or {}
    return source.get("scenario") if isinstance(source, dict) else None


def trained_on(defense_spec: str, scenarios) -> list[str]:
    """Report lines: which city the defense's model learned from, and which rows are a transfer.

    Examples:
        >>> trained_on("mdrc", ["jinan_1", "hangzhou_1"])[1]
        'so hangzhou_1 is a road network it never saw; jinan_1 shares its road network (another demand, not another city).'
    """
    from mdrc_rl.scenarios import get_scenario, list_scenarios

    model = str(option_from_spec("defense", defense_spec).get("model", ""))
    known = {info.name for info in list_scenarios()}
    model = model if model in known else (_training_city(model) or model)  # jinan_2_T150: its checkpoint says jinan_2
    if model not in known:
        return prose("recovery_report", "model", model=model)
    network = get_scenario(model).network
    same = [s for s in scenarios if s in known and get_scenario(s).network == network]
    other = [s for s in scenarios if s not in same]
    parts = []
    if other:
        parts.append(phrase("recovery_report", "unseen_network" if len(other) == 1 else "unseen_networks", cities=", ".join(other)))
    if same:
        parts.append(phrase("recovery_report", "same_network" if len(same) == 1 else "same_networks", cities=", ".join(same)))
    return prose("recovery_report", "trained_on", model=model, transfers="; ".join(parts))


def render(fidelity: dict, closed: list[dict], scenarios, attack_specs, closed_specs, defenses: Mapping[str, str],
           closed_defense: str, controllers, seeds, command) -> str:  # fmt: skip
    """The Markdown report from fidelity results and closed-loop episodes."""
    scenarios = [scenario_label(s) for s in scenarios]  # results name a city given by files by its stem
    from mdrc_rl.studies.attacks_report import describe

    attacks = [option_from_spec("attack", s) for s in attack_specs]
    closed_attacks = [option_from_spec("attack", s) for s in closed_specs]
    columns = {label: canonical(defense_identity(option_from_spec("defense", spec))) for label, spec in defenses.items()}
    closed_columns = {label: canonical(defense_identity(option_from_spec("defense", spec)))
                      for label, spec in closed_loop_defenses(closed_defense).items()}  # fmt: skip
    trained = "\n".join(trained_on(closed_defense, scenarios))
    lines = prose("recovery_report", command=command, machine=platform.machine(), python=platform.python_version(), trained=trained)
    for scenario in scenarios:
        table = []
        for a in attacks:
            cells = []
            for d in columns.values():
                r = fidelity.get((scenario, canonical(a), d))
                cells.append("–" if r is None else f"{r['observed_mae']:.2f} / {r['observed_rmse']:.2f} / {r['observed_psnr']:.1f}")
            table.append([describe(a), *cells])
        lines += [*prose("recovery_report", "scenario", scenario=scenario), *markdown_table(["attack", *columns], table), ""]
    groups: dict = {}
    for r in closed:
        if r["seed"] in seeds:
            key = (r["scenario"], r["controller"], canonical(r["config"]["attack"]), canonical(r["config"]["defense"]))
            groups.setdefault(key, []).append(r["att"])
    lines += prose("recovery_report", "closed_loop", seeds=", ".join(map(str, seeds)))
    none_key = canonical({"name": "none"})
    for scenario in scenarios:
        header = [h for c in controllers for h in (f"{c} no defense", *(f"{c} + {label}" for label in closed_columns))]
        table = []
        for a in [{"name": "none"}, *closed_attacks]:
            cells = []
            for c in controllers:
                clean = groups.get((scenario, c, none_key, none_key))
                for d in (none_key, *closed_columns.values()):
                    att = groups.get((scenario, c, canonical(a), d))
                    if not att or not clean:
                        cells.append("–")
                        continue
                    cells.append(f"{mean_interval(att)} ({statistics.fmean(att) / statistics.fmean(clean):.2f}×)" + ("" if len(att) == len(seeds) else f" [{len(att)} seed]"))
            table.append(["clean" if a["name"] == "none" else describe(a), *cells])
        lines += [*prose("recovery_report", "scenario", scenario=scenario), *markdown_table(["attack", *header], table), ""]
    lines += blind_gaps(groups, scenarios, controllers, closed_attacks, closed_columns)
    return "\n".join(lines) + "\n"


def blind_gaps(groups: dict, scenarios, controllers, attacks, columns: Mapping[str, str]) -> list[str]:
    """Report lines: the largest blind / oracle ATT gaps of the closed loop (nothing without both)."""
    if set(columns) != {"MDRC oracle", "MDRC blind"}:
        return []
    from mdrc_rl.studies.attacks_report import describe

    gaps = []
    for scenario in scenarios:
        for c in controllers:
            for a in [{"name": "none"}, *attacks]:
                oracle, blind = (groups.get((scenario, c, canonical(a), columns[k])) for k in ("MDRC oracle", "MDRC blind"))
                if oracle and blind:
                    gaps.append((statistics.fmean(blind) / statistics.fmean(oracle) - 1.0, scenario, c,
                                 "clean" if a["name"] == "none" else describe(a)))  # fmt: skip
    if not gaps:
        return []
    gaps.sort(reverse=True)
    def cell(gap, scenario, controller, attack) -> str:
        return phrase("recovery_report", "gap", city=scenario, controller=controller, attack=attack, gap=f"{gap:+.1%}")

    within = sum(abs(g) <= 0.02 for g, *_ in gaps)
    return prose("recovery_report", "blind_gaps", within=within, cells=len(gaps), largest="; ".join(cell(*g) for g in gaps[:3]),
                 smallest=cell(*gaps[-1]))  # fmt: skip


def report(store: ResultStore, cfg, command: str) -> str:
    """Run the missing fidelity runs and closed-loop episodes of a ``recovery_report`` config, then render.

    The closed loop runs ``closed_loop_defense`` and, for MDRC, its blind twin
    (:func:`closed_loop_defenses`), each on clean traffic and under every attack.
    """
    from omegaconf import OmegaConf

    c = OmegaConf.to_container(cfg, resolve=True)
    progress = bool(c["progress"])
    fidelity = run_fidelity(store, c["scenarios"], c["attacks"], c["defenses"], c["recording_controller"],
                            c["recording_seed"], c["env"]["episode_seconds"], progress)  # fmt: skip
    closed_specs = [*c["attacks"], *c["closed_loop_attacks"]]
    attacks = [option_from_spec("attack", s) for s in closed_specs]
    defenses = [option_from_spec("defense", s) for s in closed_loop_defenses(c["closed_loop_defense"]).values()]
    closed = []
    for controller in c["controllers"]:
        # Clean and undefended runs are the attacks report's records when the settings agree.
        closed += run_grid(store, c["scenarios"], [controller], c["seeds"], attacks=[None], env=c["env"], progress=progress)
        undefended = [a for a in attacks if not a.get("knows_defense")]
        closed += run_grid(store, c["scenarios"], [controller], c["seeds"], attacks=undefended, env=c["env"],
                           progress=progress, run=not c["fidelity_only"])  # fmt: skip
        for defense in defenses:
            closed += run_grid(store, c["scenarios"], [controller], c["seeds"], attacks=[None, *attacks], defenses=[defense],
                               env=c["env"], progress=progress, run=not c["fidelity_only"])  # fmt: skip
    return render(fidelity, closed, c["scenarios"], c["attacks"], closed_specs, c["defenses"], c["closed_loop_defense"],
                  c["controllers"], c["seeds"], command)  # fmt: skip


@dataclass
class RecoveryReportCommand(ReportCommand):
    """``mdrc recovery-report``: recovery fidelity and closed-loop ATT with a defense."""

    defaults: list[Any] = group_defaults(("experiment", "recovery"))
    scenarios: list[str] = MISSING
    attacks: list[str] = MISSING
    """Attack specs of the fidelity tables and the closed loop."""
    closed_loop_attacks: list[str] = MISSING
    """Attack specs run in closed loop only (policy-aware ones query a live controller)."""
    defenses: dict[str, str] = MISSING
    """Fidelity columns: label -> defense spec (``name:key=value,...`` of the defense group)."""
    closed_loop_defense: str = MISSING
    """The defense spec in front of the controllers in closed loop."""
    controllers: list[str] = MISSING
    seeds: list[int] = field(default_factory=lambda: list(DEFAULT_SEEDS))
    recording_controller: str = "advanced_max_pressure"
    """Controller of the clean recorded episode the fidelity runs replay."""
    recording_seed: int = 0
    fidelity_only: bool = False
    """Skip the closed-loop episodes."""
    report: str = "docs/results/recovery.md"


COMMAND = Report("recovery-report", RecoveryReportCommand, with_store(report))

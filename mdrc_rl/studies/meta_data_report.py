"""``docs/results/meta_data.md``: what a meta-model should learn from, and how it should scale.

Two choices of :mod:`mdrc_rl.trainers.reptile` that ``meta.md`` takes for granted, measured
on held-out networks (leave one network out, as there):

- **Data.** ``light``: one clean Advanced-MaxPressure episode per source city (what
  ``meta.md``'s models learn from). ``wide``: each source city's buffer of
  ``mdrc collect`` episodes that reach congestion and unusual states (FixedTime jams,
  exploration, the clean copy of an attacked run) beside that episode. The wide models take
  ``wide_meta_epochs`` meta-epochs so that both spend about the same number of gradient steps.
- **Scaling.** ``shared``: one scaling from the pooled sources, stored in the model.
  ``per-city``: each source scaled by its own statistics in training; in the target the model is
  rescaled from the target's K clean few-shot samples (seed ``data_seed``, no evaluation data)
  and its weights are used zero-shot.

Each model's fidelity is measured on replayed target episodes recorded under
Advanced-MaxPressure (light traffic) and FixedTime (jams), and in closed loop. MDRC runs with
the oracle noise level (the attack's scale), labelled as such. Records live in the result
store; models are artefacts of ``model_store``, keyed by what they were trained on.
"""

from __future__ import annotations

import platform
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import MISSING

from mdrc_rl.configs import option_from_spec
from mdrc_rl.configs.commands import Report, ReportCommand, group_defaults
from mdrc_rl.runs.grid import defense_identity, run_grid
from mdrc_rl.runs.intervals import DEFAULT_SEEDS, mean_interval
from mdrc_rl.runs.store import ResultStore, canonical, checkpoint_sha256, with_store
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.scenarios.load import scenario_label
from mdrc_rl.studies.attacks_report import describe
from mdrc_rl.studies.meta_models import city_recording, meta_model, meta_model_of, train_artefact
from mdrc_rl.studies.meta_report import fidelity_cell
from mdrc_rl.studies.prose import phrase, prose
from mdrc_rl.studies.recovery_report import run_fidelity
from mdrc_rl.studies.render_only import run_then_render


def wide_buffers(cfg, sources, progress: bool, collect_missing: bool = True) -> list[tuple[dict, Path]]:
    """Each source city's buffer of the ``wide`` episodes (collected when missing): ``(identity, folder)``."""
    from mdrc_rl.collectors import CityBuffer, collect

    if collect_missing:
        for episode in cfg.wide_episodes:
            collect(list(sources), controller=episode["controller"], seeds=[int(episode["seed"])],
                    epsilon=float(episode.get("epsilon", 0.0)), attack=episode.get("attack"), root=cfg.buffers_root,
                    workers=1, progress=progress)  # fmt: skip
    out = []
    for source in sources:
        folder = Path(cfg.buffers_root) / scenario_label(source)
        if not (folder / "buffer.json").is_file():
            raise ValueError(f"no buffer at {folder}; run without render_only to collect it")
        buffer = CityBuffer.open(folder)
        episodes = buffer.episodes()
        if len(episodes) != len(cfg.wide_episodes):
            raise ValueError(f"the buffer {buffer.path} holds {len(episodes)} episodes, the experiment names "
                             f"{len(cfg.wide_episodes)}; give this experiment its own buffers_root")  # fmt: skip
        identity = {"buffer": buffer.settings, "episodes": sorted((e["settings"] for e in episodes.values()), key=canonical)}
        out.append((identity, buffer.path))
    return out


def rescaled_model(store: ResultStore, base: Path, target, cfg, train: bool = True) -> Path:
    """``base`` rescaled from the target's K clean samples (its weights unchanged), as an artefact."""
    from mdrc_rl.collectors import load_training_data
    from mdrc_rl.diffusion.checkpoint import load_recovery
    from mdrc_rl.trainers.fewshot import FewShotConfig, few_shot_samples
    from mdrc_rl.trainers.recovery_trainer import training_windows
    from mdrc_rl.trainers.windows import rescaled

    rec, path = city_recording(store, target, int(cfg.data_seed), cfg.progress, collect=train)
    shots = FewShotConfig(samples=int(cfg.samples), steps=0, eval_seeds=list(cfg.seeds))
    key = {"method": "rescaled", "base": checkpoint_sha256(base), "target": rec, "samples": int(cfg.samples)}

    def fit():
        samples = few_shot_samples(load_training_data(path), shots)
        model = rescaled(load_recovery(base), training_windows(samples, shots.history, shots.window, shots.samples))
        return model, {"rescaled_from": checkpoint_sha256(base), "samples": int(cfg.samples), "seed": int(cfg.data_seed)}

    return train_artefact(store, key, f"rescaled{cfg.samples}__{Path(base).stem.split('--')[0]}__{scenario_label(target)}", fit, train)


def models(cfg, held: dict, model_store: ResultStore, train: bool = True) -> dict[str, str]:
    """Label -> checkpoint of every model of one held-out city (trained when missing)."""
    target, sources, seed = held["target"], list(held["sources"]), int(cfg.source_seed)
    out = {}
    data = wide_buffers(cfg, sources, cfg.progress, collect_missing=train)  # the same buffers for every method
    for method in cfg.methods:
        light = {"meta_epochs": int(cfg.meta_epochs)}
        out[f"{method}, light, shared"] = str(meta_model(model_store, method, sources, seed, light, cfg.progress, train))
        per_city = meta_model(model_store, method, sources, seed, {**light, "scaling": "per_city"}, cfg.progress, train)
        out[f"{method}, light, per-city"] = str(rescaled_model(model_store, per_city, target, cfg, train))
        for epochs in cfg.wide_meta_epochs:
            wide = {"meta_epochs": int(epochs), "buffer_per_intersection": 240 * len(cfg.wide_episodes)}
            label = f"{method}__wide__{'+'.join(scenario_label(s) for s in sources)}"
            out[f"{method}, wide ({epochs} ep.), shared"] = str(meta_model_of(model_store, method, data, wide, label,
                                                                                cfg.progress, train))  # fmt: skip
    return out


def run(cfg, store: ResultStore, model_store: ResultStore, compute: bool = True) -> dict:
    """Train what is missing, then every fidelity and closed-loop result; per held-out city."""
    from omegaconf import OmegaConf

    env = OmegaConf.to_container(cfg.env, resolve=True)
    out = {}
    for name, held in cfg.held_out.items():
        held = OmegaConf.to_container(held, resolve=True)
        found = models(cfg, held, model_store, train=compute)
        defenses = {"corrupted input": "none", **{label: f"mdrc_paper:model={path}" for label, path in found.items()}}
        fidelity = {recorded_by: run_fidelity(store, [held["target"]], list(cfg.fidelity_attacks), defenses, recorded_by, 0,
                                              progress=cfg.progress, compute=compute)
                    for recorded_by in cfg.recorded_by}  # fmt: skip
        attacks = [option_from_spec("attack", s) for s in cfg.attacks]
        closed = [option_from_spec("defense", spec) for label, spec in defenses.items() if label != "corrupted input"]
        results = run_grid(store, [held["target"]], list(cfg.controllers), list(cfg.seeds), attacks=[None, *attacks], env=env,
                           progress=cfg.progress, run=compute)  # fmt: skip
        results += run_grid(store, [held["target"]], list(cfg.controllers), list(cfg.seeds), attacks=attacks, defenses=closed,
                            env=env, progress=cfg.progress, run=compute)  # fmt: skip
        out[name] = {"held": held, "models": found, "defenses": defenses, "fidelity": fidelity, "closed": results}
    return out


def _fidelity_tables(cfg, run_: dict, target: str) -> list[str]:
    attacks = [option_from_spec("attack", s) for s in cfg.fidelity_attacks]
    ids = {label: canonical(defense_identity(option_from_spec("defense", spec))) for label, spec in run_["defenses"].items()}
    lines = []
    for recorded_by, results in run_["fidelity"].items():
        table = [[label, *(fidelity_cell(results.get((target, canonical(a), ids[label])), a["name"] == "sensor_failure")
                           for a in attacks)] for label in run_["defenses"]]  # fmt: skip
        lines += [*prose("meta_data_report", "fidelity", recorded_by=recorded_by),
                  *markdown_table(["model", *(describe(a) for a in attacks)], table), ""]
    return lines


def _closed_loop(cfg, run_: dict) -> list[str]:
    groups: dict = {}
    for r in run_["closed"]:
        groups.setdefault((r["controller"], canonical(r["config"]["attack"]), r["config"]["defense"].get("model")), []).append(r["att"])
    labels = list(run_["models"])
    lines = []
    for controller in dict.fromkeys(r["controller"] for r in run_["closed"]):
        clean = groups.get((controller, canonical({"name": "none"}), None))
        if not clean:
            continue
        base = statistics.fmean(clean)
        table = []
        for spec in cfg.attacks:
            a = canonical(option_from_spec("attack", spec))
            cells = []
            for model in [None, *(run_["models"][m] for m in labels)]:
                att = groups.get((controller, a, model))
                cells.append(f"{mean_interval(att)} ({statistics.fmean(att) / base:.2f}×)" if att else "–")
            table.append([describe(option_from_spec("attack", spec)), *cells])
        lines += [*prose("meta_data_report", "closed_loop", controller=controller, seeds=", ".join(map(str, cfg.seeds)),
                         clean=mean_interval(clean)), *markdown_table(["attack", "undefended", *labels], table), ""]  # fmt: skip
    return lines


def comparisons(cfg, runs: dict) -> list[tuple[str, str, int, int, float]]:
    """(question, method, cells where the alternative has lower MAE, cells, mean MAE change) over every fidelity cell."""
    attacks = [canonical(option_from_spec("attack", s)) for s in cfg.fidelity_attacks]
    out = []
    for method in cfg.methods:
        questions = [(phrase("meta_data_report", "wide_question", meta_epochs=e), "light, shared", f"wide ({e} ep.), shared")
                     for e in cfg.wide_meta_epochs]  # fmt: skip
        questions.append((phrase("meta_data_report", "per_city_question"), "light, shared", "light, per-city"))
        for question, base, other in questions:
            wins, total, change = 0, 0, []
            for run_ in runs.values():
                target = scenario_label(run_["held"]["target"])
                ids = {k: canonical(defense_identity(option_from_spec("defense", run_["defenses"][f"{method}, {k}"])))
                       for k in (base, other)}  # fmt: skip
                for results in run_["fidelity"].values():
                    for a in attacks:
                        r0, r1 = results.get((target, a, ids[base])), results.get((target, a, ids[other]))
                        if r0 and r1:
                            total += 1
                            wins += r1["observed_mae"] < r0["observed_mae"]
                            change.append(r1["observed_mae"] - r0["observed_mae"])
            if total:
                out.append((question, method, wins, total, statistics.fmean(change)))
    return out


def render(cfg, runs: dict, command: str) -> str:
    """The Markdown report from :func:`run`'s results."""
    episodes = "; ".join(_episode_text(e) for e in cfg.wide_episodes)
    lines = prose("meta_data_report", command=command, model_store=cfg.model_store, source_seed=cfg.source_seed, meta_epochs=cfg.meta_epochs, wide_episodes=len(cfg.wide_episodes), episodes=episodes, wide_meta_epochs=' or '.join(str(e) for e in cfg.wide_meta_epochs), samples=cfg.samples, data_seed=cfg.data_seed, machine=platform.machine(), python=platform.python_version())
    lines += [
        *prose("meta_data_report", "summary"),
        *markdown_table(["question", "method", "alternative has lower MAE", "mean MAE change (sensor units)"],
                        [[q, m, f"{wins} of {total}", f"{change:+.2f}"] for q, m, wins, total, change in comparisons(cfg, runs)]),
        "",
    ]
    for name, run_ in runs.items():
        target = scenario_label(run_["held"]["target"])
        lines += prose("meta_data_report", "held_out", name=name, target=target,
                       sources=", ".join(scenario_label(s) for s in run_["held"]["sources"]))  # fmt: skip
        lines += _fidelity_tables(cfg, run_, target)
        lines += _closed_loop(cfg, run_)
    return "\n".join(lines) + "\n"


def _episode_text(episode) -> str:
    parts = [str(episode["controller"])]
    if float(episode.get("epsilon", 0.0)):
        parts.append(phrase("meta_data_report", "epsilon", epsilon=episode["epsilon"]))
    if episode.get("attack"):
        parts.append(phrase("meta_data_report", "clean_copy", attack=episode["attack"]))
    return phrase("meta_data_report", "episode", episode=", ".join(parts), seed=episode["seed"])


@dataclass
class MetaDataReportCommand(ReportCommand):
    """``mdrc meta-data-report``: light vs wide source data, shared vs per-city scaling, on held-out networks."""

    defaults: list[Any] = group_defaults(("experiment", "meta_data"))
    held_out: dict[str, Any] = MISSING
    """Name -> {target: a city, sources: cities of other networks}."""
    methods: list[str] = MISSING
    """Meta-trainers compared (pooled, reptile)."""
    wide_episodes: list[Any] = MISSING
    """The episodes of each source's wide buffer: {controller, seed, epsilon?, attack?}."""
    fidelity_attacks: list[str] = MISSING
    recorded_by: list[str] = MISSING
    """Controllers whose replayed target episode (seed 0) the fidelity is measured on."""
    attacks: list[str] = MISSING
    """Attack specs of the closed loop."""
    controllers: list[str] = MISSING
    seeds: list[int] = field(default_factory=lambda: list(DEFAULT_SEEDS))
    """Evaluation seeds (never used for training data or the per-city rescaling)."""
    source_seed: int = 0
    data_seed: int = 100
    """Seed of the target episode whose first ``samples`` decisions rescale the per-city models."""
    samples: int = 100
    meta_epochs: int = 25
    wide_meta_epochs: list[int] = field(default_factory=lambda: [6, 25])
    """Meta-epochs of the wide models, one model each (4 episodes per city: 6 spends about the light
    models' gradient steps, 25 their meta-epochs)."""
    buffers_root: str = "runs/buffers_cov"
    model_store: str = "runs/store"
    report: str = "docs/results/meta_data.md"
    render_only: bool = False
    """Write the report from the store alone: run, train and collect nothing; refused when none of its records is there."""


COMMAND = Report("meta-data-report", MetaDataReportCommand, with_store(run_then_render(run, render)))

"""``docs/results/meta.md``: is meta-learning worth it? Leave one network out, and compare.

For each held-out city (a network none of its sources shares), the models of
:mod:`mdrc_rl.studies.meta_models` are trained on one clean Advanced-MaxPressure episode
(seed ``source_seed``) of each source city; the target's own episode of ``data_seed`` feeds
the upper reference and the few-shot samples; evaluation uses seeds that never produced
training or few-shot data. Then:

- fidelity (MAE / RMSE / PSNR over all channels, and over the failed channels alone under a
  mask) of a replayed clean target episode (seed 0) under each offline attack, for every model;
- closed-loop ATT / clean of the controllers with each model of ``closed_loop_models`` in
  front, under every attack, seeds ``seeds``.

MDRC runs with the oracle noise level (the attack's scale, ``noise_std: from_attack``), as in
``recovery.md``; that is labelled in the tables. The models of :data:`BLIND_MODELS` also run
**blind** (estimating the noise std, ``noise_std: estimate``) in the closed loop and the
fidelity tables, as ``<model> blind``; the others do not, for cost. Every fidelity and episode result is a record
of the result store (``docs/results/store``), every model an artefact of ``model_store``.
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
from mdrc_rl.runs.grid import run_grid
from mdrc_rl.runs.intervals import DEFAULT_SEEDS, mean_interval
from mdrc_rl.runs.store import ResultStore, canonical, with_store
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.scenarios.load import scenario_label
from mdrc_rl.studies.any_city_report import controller_from_spec, controller_title
from mdrc_rl.studies.attacks_report import describe
from mdrc_rl.studies.figures import figures_dir, save_figure
from mdrc_rl.studies.meta_models import few_shot_job, meta_job, target_job, train_models
from mdrc_rl.studies.prose import phrase, prose
from mdrc_rl.studies.recovery_report import blind_spec, run_fidelity
from mdrc_rl.studies.render_only import require_records


def models(cfg, held: dict, model_store: ResultStore, progress: bool, train: bool = True) -> dict[str, str]:
    """Label -> checkpoint of every model of one held-out city (trained when missing)."""
    target, sources = held["target"], list(held["sources"])
    meta_kwargs = {"meta_epochs": int(cfg.meta_epochs)}
    first = {method: meta_job(model_store, method, sources, int(cfg.source_seed), meta_kwargs, progress, train)
             for method in ("reptile", "pooled")}  # fmt: skip
    first["target"] = target_job(model_store, target, int(cfg.data_seed), {"epochs": int(cfg.target_epochs)}, progress, train)
    # the independent trainings as one grid, then the few-shot ones that start from them as another
    out = {"single-source": str(cfg.single_source)}
    out |= {label: str(p) for label, p in zip(first, train_models(model_store, list(first.values()), train, progress), strict=True)}
    shots = {}
    for k in cfg.shots:
        shot = {"samples": int(k), "steps": int(cfg.fewshot_steps), "eval_seeds": list(cfg.seeds)}
        for base in ("reptile", "pooled", "scratch"):
            source = "scratch" if base == "scratch" else out[base]
            shots[f"few-shot {k} from {base}"] = few_shot_job(model_store, source, target, int(cfg.data_seed), shot, progress, train)
    out |= {label: str(p) for label, p in zip(shots, train_models(model_store, list(shots.values()), train, progress), strict=True)}
    return out


#: Models that also run blind (``noise_std: estimate``), beside their oracle runs. Reptile
#: only, for cost: every blind model adds 4 attacks x 2 controllers x 3 seeds episodes per
#: held-out target (96 in all; 30-50 s each on hangzhou_1 on this 2-vCPU machine when it is
#: shared), and Reptile is the method under study.
BLIND_MODELS = ("reptile",)


def _defense(model: str) -> str:
    return f"mdrc_paper:model={model}"


def blind_label(model: str) -> str:
    """The column label of a model's blind runs."""
    return f"{model} blind"


def _blind_models(cfg) -> list[str]:
    return [m for m in BLIND_MODELS if m in cfg.closed_loop_models]


def _columns(cfg, models: dict) -> dict[str, tuple]:
    """Closed-loop column label -> (model path, noise_std) of its defense; ``undefended``: (None, None).

    Each model of ``closed_loop_models`` runs with the oracle noise level; a blind model's
    column follows its oracle one.
    """
    out = {"undefended": (None, None)}
    for m in cfg.closed_loop_models:
        out[m] = (models.get(m), "from_attack")
        if m in _blind_models(cfg):
            out[blind_label(m)] = (models.get(m), "estimate")
    return out


def _column_key(defense: dict) -> tuple:
    """(model path, noise_std) of a defense config; (None, None) for no defense."""
    if defense.get("name", "none") == "none":
        return (None, None)
    return (defense.get("model"), defense.get("noise_std", "from_attack"))


def run(cfg, store: ResultStore, model_store: ResultStore, only=None, compute: bool = True) -> dict:
    """Train what is missing, then every fidelity and closed-loop result; per held-out city."""
    from omegaconf import OmegaConf

    env = OmegaConf.to_container(cfg.env, resolve=True)
    out = {}
    for name, held in cfg.held_out.items():
        if only and name not in only:
            continue
        held = OmegaConf.to_container(held, resolve=True)
        found = models(cfg, held, model_store, cfg.progress, train=compute)
        defenses = {"corrupted input": "none"}
        for label, path in found.items():
            defenses[label] = _defense(path)
            if label in _blind_models(cfg):  # the blind row beside the oracle one
                defenses[blind_label(label)] = blind_spec(_defense(path))
        fidelity = run_fidelity(store, [held["target"]], list(cfg.fidelity_attacks), defenses, "advanced_max_pressure", 0,
                                progress=cfg.progress, compute=compute)  # fmt: skip
        attacks = [option_from_spec("attack", s) for s in cfg.attacks]
        closed = [option_from_spec("defense", _defense(found[m])) for m in cfg.closed_loop_models]
        closed += [option_from_spec("defense", blind_spec(_defense(found[m]))) for m in _blind_models(cfg)]
        results = []
        for controller in [controller_from_spec(c) for c in held.get("controllers", cfg.controllers)]:
            results += run_grid(store, [held["target"]], [controller], list(cfg.seeds), attacks=[None, *attacks], env=env,
                                progress=cfg.progress, run=compute)  # fmt: skip
            results += run_grid(store, [held["target"]], [controller], list(cfg.seeds), attacks=attacks, defenses=closed,
                                env=env, progress=cfg.progress, run=compute)  # fmt: skip
        out[name] = {"held": held, "models": found, "defenses": defenses, "fidelity": fidelity, "closed": results}
    return out


def fidelity_cell(r: dict | None, masked: bool) -> str:
    """A fidelity table cell: MAE / RMSE / PSNR, and the failed channels' MAE under a mask."""
    if r is None:
        return "–"
    cell = f"{r['observed_mae']:.2f} / {r['observed_rmse']:.2f} / {r['observed_psnr']:.1f}"
    return cell + (f" (failed: {r['masked_mae']:.2f})" if masked and "masked_mae" in r else "")


def plot_shots(data: dict, shots, path: Path) -> Path:
    """Fidelity MAE under the first fidelity attack vs K, from Reptile / pooled / scratch, per held-out city."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(data), figsize=(3.8 * len(data), 3.2), squeeze=False)
    for ax, (name, points) in zip(axes[0], data.items(), strict=True):
        for base, series in points.items():
            xs = [k for k, v in series if v is not None]
            ax.plot(xs, [v for _, v in series if v is not None], marker="o", label=base)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("K target samples")
        ax.set_xticks([0, *shots])
    axes[0][0].set_ylabel("MAE (sensor units)")
    axes[0][0].legend(fontsize=8)
    return save_figure(fig, path)


def render(cfg, runs: dict, command: str) -> str:
    """The Markdown report from :func:`run`'s results."""
    seeds = list(cfg.seeds)
    lines = prose("meta_report", command=command, store=cfg.store, model_store=cfg.model_store, source_seed=cfg.source_seed, data_seed=cfg.data_seed, seeds=', '.join(map(str, seeds)), fewshot_steps=cfg.fewshot_steps, meta_epochs=cfg.meta_epochs, single_source=cfg.single_source, blind_models=', '.join(f'`{m}`' for m in _blind_models(cfg)), machine=platform.machine(), python=platform.python_version())
    lines += _summary(cfg, runs, seeds)
    shot_plot: dict = {}
    for name, run_ in runs.items():
        held = run_["held"]
        target = scenario_label(held["target"])
        same_network = _same_network(str(cfg.single_source), target)
        lines += prose("meta_report", "held_out", name=name, target=target, sources=", ".join(scenario_label(s) for s in held["sources"]))
        if same_network:
            lines += prose("meta_report", "same_network", model=cfg.single_source)
        attacks = [option_from_spec("attack", s) for s in cfg.fidelity_attacks]
        from mdrc_rl.runs.grid import defense_identity

        ids = {label: canonical(defense_identity(option_from_spec("defense", spec))) for label, spec in run_["defenses"].items()}
        table = [[label, *(fidelity_cell(run_["fidelity"].get((target, canonical(a), ids[label])), a["name"] == "sensor_failure")
                           for a in attacks)] for label in run_["defenses"]]  # fmt: skip
        lines += [*prose("meta_report", "fidelity"),
                  *markdown_table(["model", *(describe(a) for a in attacks)], table), ""]
        first = canonical(attacks[0])
        mae = {label: (run_["fidelity"].get((target, first, ids[label])) or {}).get("observed_mae") for label in ids}
        shot_plot[name] = {base: [(0, mae.get(base) if base != "scratch" else None)] +
                           [(k, mae.get(f"few-shot {k} from {base}")) for k in cfg.shots]
                           for base in ("reptile", "pooled", "scratch")}  # fmt: skip
        lines += _closed_loop(cfg, run_, target, seeds)
        lines += _verdict(cfg, run_, target, ids, attacks)
    if shot_plot:
        figure = plot_shots(shot_plot, list(cfg.shots), figures_dir(cfg) / "meta_fewshot.png")
        lines += prose("meta_report", "figure", attack=describe(option_from_spec("attack", cfg.fidelity_attacks[0])),
                       figure=figure.relative_to(figures_dir(cfg).parent).as_posix())  # fmt: skip
    return "\n".join(lines) + "\n"


def _summary(cfg, runs: dict, seeds) -> list[str]:
    """Mean ATT / clean over the closed-loop attacks, per held-out city and model, one table per controller."""
    lines = []
    for controller in dict.fromkeys(controller_from_spec(c)["name"] for c in cfg.controllers):
        labels = list(_columns(cfg, {}))
        table = []
        for name, run_ in runs.items():
            groups: dict = {}
            for r in run_["closed"]:
                if r["seed"] in seeds and r["controller"] == controller:
                    key = (canonical(r["config"]["attack"]), _column_key(r["config"]["defense"]))
                    groups.setdefault(key, []).append(r["att"])
            clean = groups.get((canonical({"name": "none"}), (None, None)))
            cells = []
            for column in _columns(cfg, run_["models"]).values():
                keys_ = [(canonical(option_from_spec("attack", a)), column) for a in cfg.attacks]
                ratios = [statistics.fmean(groups[k]) / statistics.fmean(clean) for k in keys_ if clean and k in groups]
                cells.append(f"{statistics.fmean(ratios):.2f}×" if len(ratios) == len(keys_) else "–")
            table.append([name, *cells])
        lines += [*prose("meta_report", "summary", controller=controller, attacks=len(cfg.attacks), seeds=", ".join(map(str, seeds))),
                  *markdown_table(["held out", *labels], table), ""]  # fmt: skip
    transferred = [f"{name} ({controller_title(c)})" for name, run_ in runs.items()
                   for c in (controller_from_spec(x) for x in run_["held"].get("controllers", []))
                   if c.get("transfer_from")]  # fmt: skip
    note = phrase("meta_report", "zero_shot", controllers=", ".join(transferred)) + " " if transferred else ""
    return [*lines, *prose("meta_report", "follows", zero_shot=note)]


def _same_network(model: str, target: str) -> bool:
    from mdrc_rl.scenarios import get_scenario, list_scenarios

    known = {i.name for i in list_scenarios()}
    return model in known and target in known and get_scenario(model).network == get_scenario(target).network


def _closed_loop(cfg, run_: dict, target: str, seeds) -> list[str]:
    groups: dict = {}
    for r in run_["closed"]:
        if r["seed"] in seeds:
            column = _column_key(r["config"]["defense"])
            groups.setdefault((r["controller"], canonical(r["config"]["attack"]), column), []).append(r["att"])
    columns = _columns(cfg, run_["models"])
    lines = []
    titles = {r["controller"]: controller_title(r["config"]["controller"]) for r in run_["closed"]}
    for controller in titles:
        clean = groups.get((controller, canonical({"name": "none"}), (None, None)))
        if not clean:
            continue
        base = statistics.fmean(clean)
        table = []
        for spec in cfg.attacks:
            a = canonical(option_from_spec("attack", spec))
            cells = []
            for column in columns.values():
                att = groups.get((controller, a, column))
                cells.append(f"{mean_interval(att)} ({statistics.fmean(att) / base:.2f}×)" if att else "–")
            table.append([describe(option_from_spec("attack", spec)), *cells])
        lines += [*prose("meta_report", "closed_loop", controller=titles[controller], clean=mean_interval(clean)),
                  *markdown_table(["attack", *columns], table), ""]  # fmt: skip
    return lines


def _verdict(cfg, run_: dict, target: str, ids: dict, attacks) -> list[str]:
    """Where Reptile beats pooling, said plainly (fidelity MAE, zero-shot and few-shot)."""
    pairs = [("reptile", "pooled")] + [(f"few-shot {k} from reptile", f"few-shot {k} from pooled") for k in cfg.shots]
    wins, total, losses = 0, 0, []
    for a in attacks:
        for mine, theirs in pairs:
            r1 = run_["fidelity"].get((target, canonical(a), ids.get(mine)))
            r2 = run_["fidelity"].get((target, canonical(a), ids.get(theirs)))
            if r1 and r2:
                total += 1
                if r1["observed_mae"] < r2["observed_mae"]:
                    wins += 1
                else:
                    losses.append(phrase("meta_report", "loss", model=mine, attack=describe(a), mae=f"{r1['observed_mae']:.2f}",
                                         pooled_mae=f"{r2['observed_mae']:.2f}"))  # fmt: skip
    if not total:
        return []
    pooled = " " + phrase("meta_report", "pooled_better", cells="; ".join(losses)) if losses else ""
    return prose("meta_report", "verdict", target=target, wins=wins, cells=total, pooled_better=pooled)


def report(store: ResultStore, cfg, command: str) -> str:
    """Run what is missing (unless ``render_only``), then render."""
    model_store = ResultStore(cfg.model_store)
    runs = run(cfg, store, model_store, list(cfg.only) or None, compute=not cfg.render_only)
    if cfg.render_only:
        require_records(command, store, model_store)
    return render(cfg, runs, command)


@dataclass
class MetaReportCommand(ReportCommand):
    """``mdrc meta-report``: leave one network out; Reptile vs pooled vs single-source vs target, zero- and few-shot."""

    defaults: list[Any] = group_defaults(("experiment", "meta"))
    held_out: dict[str, Any] = MISSING
    """Name -> {target: a city, sources: cities of other networks}."""
    only: list[str] = field(default_factory=list)
    """Run only these held-out entries (the others render from the store); empty: all."""
    fidelity_attacks: list[str] = MISSING
    """Attack specs of the offline fidelity tables (no policy-aware ones: they need a live controller)."""
    attacks: list[str] = MISSING
    """Attack specs of the closed loop."""
    controllers: list[str] = MISSING
    seeds: list[int] = field(default_factory=lambda: list(DEFAULT_SEEDS))
    """Evaluation seeds (never used for training or few-shot data)."""
    closed_loop_models: list[str] = MISSING
    """Model labels run in closed loop (single-source, reptile, pooled, target, few-shot K from reptile|pooled|scratch)."""
    shots: list[int] = MISSING
    """K of the few-shot models."""
    single_source: str = "jinan_2"
    """The shipped single-city model compared with."""
    source_seed: int = 0
    """Seed of the sources' recorded episodes."""
    data_seed: int = 100
    """Seed of the target's episode for the target-trained model and the few-shot samples."""
    meta_epochs: int = 25
    target_epochs: int = 90
    fewshot_steps: int = 300
    model_store: str = "runs/store"
    """Where the trained models are kept (artefacts keyed by their training)."""
    figures_dir: str | None = None
    """Where the figures are written; None: ``figures/`` beside ``report``."""
    report: str = "docs/results/meta.md"
    render_only: bool = False
    """Write the report from the store alone: run, train and collect nothing; refused when none of its records is there."""


COMMAND = Report("meta-report", MetaReportCommand, with_store(report))

"""``mdrc defenses-report``: MDRC against the defenses it is compared with, on the same cells.

Every defense is a config of the ``defense`` group (:mod:`mdrc_rl.transforms.defense_factory`):
RobustLight, DMBP and the ablations are :class:`~mdrc_rl.transforms.MDRCDefense`
configurations, the classical estimators are their own transforms. A defense spec of the
experiment may name two models that depend on the city it runs in:

- ``{target}``: the model trained on that city's own clean episode of ``data_seed`` (never an
  evaluation seed), :func:`~mdrc_rl.studies.meta_models.target_model`: what RobustLight,
  DMBP and the DDIM-on-the-target ablation run (the same model, so they differ in how they
  sample); the meta study's ``target`` model.
- ``{meta}``: the Reptile model meta-trained on ``meta_sources[city]`` (other networks), the
  meta study's ``reptile`` model (:func:`~mdrc_rl.studies.meta_models.meta_model`).

Fidelity replays the city's recorded clean episode (seed ``recording_seed``); the closed loop
runs ``closed_loop`` defenses for ``controllers`` and ``seeds``. Latency is not a record: it is
measured side by side by ``benchmarks/bench_defenses.py`` and its table is included when present.
"""

from __future__ import annotations

import contextlib
import json
import platform
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import MISSING

from mdrc_rl.configs import option_from_spec
from mdrc_rl.configs.commands import Report, ReportCommand, group_defaults
from mdrc_rl.runs.grid import defense_identity, run_grid
from mdrc_rl.runs.intervals import DEFAULT_SEEDS, mean_interval, paired_by_seed
from mdrc_rl.runs.store import ResultStore, canonical, with_store
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.studies.attacks_report import describe
from mdrc_rl.studies.meta_report import fidelity_cell
from mdrc_rl.studies.prose import phrase, prose
from mdrc_rl.studies.recovery_report import run_fidelity
from mdrc_rl.studies.render_only import require_records

#: The closed-loop column of MDRC estimating the noise level, compared cell by cell with oracle ``mdrc_paper``.
BLIND = "mdrc blind"
#: The label of the paper's MDRC (oracle noise level, perfect detector: ``mdrc_paper``) in the experiment.
PAPER = "mdrc paper"
#: The deployable default's column (``defense=mdrc``): set against the paper's oracle MDRC and against no defense.
DEFAULT = "mdrc default"
#: The paper's headline: mean ATT lowered vs RobustLight under attacks / under sensor masks (%).
PAPER_GAIN = {"attacks": 6.77, "masks": 12.75}


def city_models(cfg, city: str, model_store: ResultStore, train: bool = True) -> dict[str, str]:
    """Placeholder -> model path of a city (trained when missing, unless ``train=False``).

    ``target`` and ``meta`` (when ``meta_sources`` names the city's sources), and one per entry
    of ``target_variants`` / ``meta_variants``: the same training with those settings changed
    (the diffusion-step and meta-step sweeps).
    """
    from mdrc_rl.studies.meta_models import meta_job, target_job, train_models

    progress = bool(cfg.progress)
    jobs = {name: lambda s=dict(changes): target_job(model_store, city, int(cfg.data_seed), {"epochs": int(cfg.target_epochs), **s},
                                                    progress, train)
            for name, changes in {"target": {}, **cfg.target_variants}.items()}  # fmt: skip
    sources = list(cfg.meta_sources.get(city, []))
    if sources:
        jobs |= {name: lambda s=dict(changes): meta_job(model_store, "reptile", sources, int(cfg.source_seed),
                                                        {"meta_epochs": int(cfg.meta_epochs), **s}, progress, train)
                 for name, changes in {"meta": {}, **cfg.meta_variants}.items()}  # fmt: skip
    if train:  # every missing model as one grid on the runner
        made = {name: job() for name, job in jobs.items()}
        return {str(name): str(p) for name, p in zip(made, train_models(model_store, list(made.values()), True, progress), strict=True)}
    out = {}
    for name, job in jobs.items():  # rendering only: a model not trained yet leaves its defenses out (the report says which)
        with contextlib.suppress(ValueError):
            out[str(name)] = str(train_models(model_store, [job()], False)[0])
    return out


def city_defenses(cfg, models: dict[str, str]) -> dict[str, str]:
    """Label -> defense spec of one city, ``{target}`` / ``{meta}`` replaced by its models."""
    import re

    out = {}
    for label, spec in cfg.defenses.items():
        spec = str(spec)
        if any(name not in models for name in re.findall(r"\{(\w+)\}", spec)):
            continue  # a model this city has not (no meta sources)
        out[str(label)] = spec.format(**models)
    return out


def run(cfg, store: ResultStore, compute: bool = True, model_store: ResultStore | None = None) -> dict:
    """Per city: its models, defenses, fidelity results and closed-loop episodes."""
    from omegaconf import OmegaConf

    env = OmegaConf.to_container(cfg.env, resolve=True)
    model_store = model_store or ResultStore(cfg.model_store)
    out = {}
    for city in cfg.cities:
        models = city_models(cfg, city, model_store, train=compute)
        defenses = city_defenses(cfg, models)
        fidelity = run_fidelity(store, [city], list(cfg.attacks), defenses, cfg.recording_controller, int(cfg.recording_seed),
                                progress=bool(cfg.progress), compute=compute)  # fmt: skip
        attacks = [option_from_spec("attack", s) for s in cfg.attacks]
        closed_only = {str(label): str(spec) for label, spec in cfg.closed_loop_only.items()}
        closed_specs = {**defenses, **closed_only}
        closed_defenses = [option_from_spec("defense", closed_specs[label]) for label in cfg.closed_loop if label in closed_specs]
        results = []
        for controller in cfg.controllers:
            results += run_grid(store, [city], [controller], list(cfg.seeds), attacks=[None, *attacks], env=env,
                                progress=bool(cfg.progress), run=compute and not cfg.fidelity_only)  # fmt: skip
            results += run_grid(store, [city], [controller], list(cfg.seeds), attacks=attacks,
                                defenses=[d for d in closed_defenses if d["name"] != "none"], env=env,
                                progress=bool(cfg.progress), run=compute and not cfg.fidelity_only)  # fmt: skip
        out[city] = {"models": models, "defenses": defenses, "closed_only": closed_only, "fidelity": fidelity, "closed": results}
    return out


def _plain(defense: dict) -> str:
    return canonical({k: v for k, v in defense.items() if k != "checkpoint_sha256"})


def _closed_cells(results: list[dict]) -> dict:
    """(controller, attack canonical, defense canonical without sha) -> ATT of each seed (in seed order), and -> {seed: ATT}."""
    cells: dict = {}
    for r in results:
        c = r["config"]
        cells.setdefault((r["controller"], canonical(c["attack"]), _plain(c["defense"])), {})[int(r["seed"])] = float(r["att"])
    return {key: [by[s] for s in sorted(by)] for key, by in cells.items()}, cells


def mean_gain(pairs: list[tuple[float, float]]) -> float | None:
    """Mean relative ATT difference (%) of MDRC against a baseline over cells: mean of (b - m) / b.

    Positive: MDRC's ATT is lower. Examples:
        >>> round(mean_gain([(90.0, 100.0), (110.0, 100.0)]), 6), mean_gain([])
        (0.0, None)
    """
    if not pairs:
        return None
    return 100.0 * statistics.fmean((b - m) / b for m, b in pairs)


def largest_gap(pairs: list[tuple[str, float, float]]) -> tuple[str, float] | None:
    """The cell where blind and oracle differ most: ``(label, relative difference %)`` of (label, oracle, blind) triples.

    Positive: blind's ATT is higher. Examples:
        >>> largest_gap([("a", 100.0, 101.0), ("b", 100.0, 98.0)]), largest_gap([])
        (('b', -2.0), None)
    """
    if not pairs:
        return None
    label, oracle, blind = max(pairs, key=lambda p: abs(p[2] - p[1]) / p[1])
    return label, 100.0 * (blind - oracle) / oracle


def _training_cost(models: dict[str, str]) -> list[list[str]]:
    """A row per model: its file and its training time (the store's record, else the checkpoint's provenance)."""
    from mdrc_rl.diffusion.checkpoint import read_recovery, recovery_path
    from mdrc_rl.runs.store import read_record

    rows = []
    for label, model in models.items():
        path = recovery_path(model)
        record = path.with_suffix(".json")
        data = read_record(record, "recovery_model") if record.is_file() else None  # an invalid record is reported
        seconds = data["result"].get("train_seconds") if data is not None else None
        if seconds is None and path.is_file():
            seconds = read_recovery(path).get("extra", {}).get("train_seconds")
        rows.append([label, f"`{path.name}`", f"{seconds:.0f} s" if seconds else "not recorded"])
    return rows


def _bench_lines(path: Path) -> list[str]:
    if not path.is_file():
        return prose("defenses_report", "no_bench", path=path)
    text = path.read_text().strip().splitlines()
    body = [line for line in text if not line.startswith("# ")]
    return [*prose("defenses_report", "bench", path=path), *body, ""]


def render(cfg, runs: dict, command: str) -> str:
    """The Markdown report from :func:`run`'s results."""
    attacks = [option_from_spec("attack", s) for s in cfg.attacks]
    lines = prose("defenses_report", command=command, model_store=cfg.model_store, data_seed=cfg.data_seed, target_epochs=cfg.target_epochs, machine=platform.machine(), python=platform.python_version())
    for city, r in runs.items():
        lines += [*prose("defenses_report", "city", city=city),
                  *markdown_table(["model", "file", "training"], _training_cost({"mdrc (shipped)": "jinan_2", **r["models"]})), ""]
        ids = {label: _plain(defense_identity(option_from_spec("defense", spec))) for label, spec in r["defenses"].items()}
        by_plain = {(k[1], _plain(json.loads(k[2]))): v for k, v in r["fidelity"].items()}
        table = [[label, *(fidelity_cell(by_plain.get((canonical(a), ids[label])), a["name"] == "sensor_failure") for a in attacks)]
                 for label in r["defenses"]]  # fmt: skip
        lines += [*prose("defenses_report", "fidelity"),
                  *markdown_table(["defense", *(describe(a) for a in attacks)], table), ""]
        ids.update({label: _plain(defense_identity(option_from_spec("defense", spec))) for label, spec in r.get("closed_only", {}).items()})
        lines += _closed_tables(cfg, city, r, attacks, ids)
    lines += prose("defenses_report", "latency") + _bench_lines(Path(cfg.bench))
    return "\n".join(lines) + "\n"


def _closed_tables(cfg, city: str, r: dict, attacks: list[dict], ids: dict) -> list[str]:
    cells, seeded = _closed_cells(r["closed"])
    labels = [label for label in cfg.closed_loop if label in r["defenses"] or label in r.get("closed_only", {})]
    none_id = _plain(defense_identity(option_from_spec("defense", "none")))
    lines = []
    for controller in cfg.controllers:
        gains: dict[str, list] = {"attacks": [], "masks": []}
        blind: list[tuple[str, float, float]] = []
        deployed: list[tuple[str, float, float, Any, Any]] = []
        clean = cells.get((controller, canonical(option_from_spec("attack", "none")), none_id), [])
        base = statistics.fmean(clean) if clean else None
        table = []
        for a in attacks:
            row = []
            values = {}
            for label in labels:
                att = cells.get((controller, canonical(a), ids[label]), [])
                if len(att) == len(cfg.seeds):
                    values[label] = statistics.fmean(att)
                row.append("–" if not att else mean_interval(att) + (f" ({statistics.fmean(att) / base:.2f}×)" if base else "")
                           + ("" if len(att) == len(cfg.seeds) else f" (seeds: {len(att)})"))  # fmt: skip
            if PAPER in values and BLIND in values:
                blind.append((describe(a), values[PAPER], values[BLIND]))
            if PAPER in values and DEFAULT in values and "none" in values:
                paired = [paired_by_seed(seeded[(controller, canonical(a), ids[DEFAULT])], seeded[(controller, canonical(a), ids[k])])
                          for k in (PAPER, "none")]  # fmt: skip
                deployed.append((describe(a), values[PAPER], values[DEFAULT], *paired))
            if PAPER in values and "robustlight" in values:
                diff = paired_by_seed(*(seeded[(controller, canonical(a), ids[k])] for k in (PAPER, "robustlight")))
                clear = diff is not None and diff.beyond_zero
                gains["masks" if a["name"] == "sensor_failure" else "attacks"].append((values[PAPER], values["robustlight"], clear))
                if values["robustlight"] < values[PAPER]:
                    row[labels.index("robustlight")] += " " + phrase("defenses_report", "robustlight_wins" if clear else "robustlight_wins_within_spread")
            table.append([describe(a), *row])
        lines += [*prose("defenses_report", "closed_loop", controller=controller, seeds=", ".join(map(str, cfg.seeds)),
                         clean=mean_interval(clean) if clean else "–"), *markdown_table(["attack", *labels], table), ""]  # fmt: skip
        for kind, pairs in gains.items():
            gain = mean_gain([(m, b) for m, b, _ in pairs])
            wins = sum(1 for m, b, clear in pairs if clear and m < b), sum(1 for m, b, clear in pairs if clear and b < m)
            text = phrase("defenses_report", "gain_not_measured") if gain is None else phrase(
                "defenses_report", "gain_measured", gain=f"{gain:+.2f}", cells=len(pairs), mdrc_lower=wins[0], robustlight_lower=wins[1])
            lines += prose("defenses_report", "gain", kind=kind, city=city, controller=controller, difference=text,
                           paper=f"{PAPER_GAIN[kind]:.2f}")  # fmt: skip
        if (gap := largest_gap(blind)) is not None:
            within = sum(1 for _, o, b in blind if abs(b - o) <= 0.02 * o)
            lines += prose("defenses_report", "blind", blind=BLIND, city=city, controller=controller, within=within, cells=len(blind),
                           largest=f"{gap[1]:+.1f}", attack=gap[0])  # fmt: skip
        lines += _default_line(deployed, city, controller)
        lines.append("")
    return lines + _summary(cfg, cells, attacks, ids, labels, none_id)


def ranges_by_family(cells: list[tuple[str, float, float]]) -> dict[str, tuple[float, float]]:
    """The default's relative ATT difference to the paper's MDRC (%), least and largest, per attack family.

    ``cells`` are (attack label, paper ATT, default ATT); an attack's family is its label's first word; positive: the
    default's ATT is higher. Examples:
        >>> ranges_by_family([("Gaussian 3.5", 100.0, 103.0), ("Gaussian 4.0", 100.0, 101.0), ("MinQ 4.0", 200.0, 190.0)])
        {'Gaussian': (1.0, 3.0), 'MinQ': (-5.0, -5.0)}
    """
    gaps: dict[str, list[float]] = {}
    for label, paper, default in cells:
        gaps.setdefault(label.split()[0], []).append(100.0 * (default - paper) / paper)
    return {family: (min(values), max(values)) for family, values in gaps.items()}


def _default_line(deployed: list, city: str, controller: str) -> list[str]:
    """The deployable default against the paper's oracle MDRC and against no defense, cell by cell, paired by seed."""
    if not deployed:
        return []
    spans = ranges_by_family([(label, paper, default) for label, paper, default, _, _ in deployed])
    ranges = ", ".join(f"{family} {low:+.1f}%" + ("" if high == low else f" to {high:+.1f}%") for family, (low, high) in spans.items())
    above = sum(1 for *_, p, _ in deployed if p is not None and p.beyond_zero and p.mean > 0)
    below = sum(1 for *_, p, _ in deployed if p is not None and p.beyond_zero and p.mean < 0)
    worse = [label for label, *_, n in deployed if n is not None and n.beyond_zero and n.mean > 0]
    return prose("defenses_report", "default", default=DEFAULT, city=city, controller=controller, ranges=ranges,
                 cells=len(deployed), above=above, below=below, worse=len(worse),
                 worse_cells=f" ({', '.join(worse)})" if worse else "")  # fmt: skip


def _summary(cfg, cells: dict, attacks: list[dict], ids: dict, labels: list[str], none_id: str) -> list[str]:
    """Mean ATT / clean per defense over the attacks and over the masks, per controller (complete cells only)."""
    kinds = {"attacks": [a for a in attacks if a["name"] != "sensor_failure"],
             "masks": [a for a in attacks if a["name"] == "sensor_failure"]}  # fmt: skip
    header = [f"{c}, {k}" for c in cfg.controllers for k in kinds]
    table = []
    for label in labels:
        row = []
        for controller in cfg.controllers:
            clean = cells.get((controller, canonical(option_from_spec("attack", "none")), none_id), [])
            for group in kinds.values():
                ratios = [statistics.fmean(att) / statistics.fmean(clean) for a in group
                          if clean and len(att := cells.get((controller, canonical(a), ids[label]), [])) == len(cfg.seeds)]  # fmt: skip
                row.append(f"{statistics.fmean(ratios):.3f}× ({len(ratios)})" if ratios else "–")
        table.append([label, *row])
    return [*prose("defenses_report", "summary"),
            *markdown_table(["defense", *header], table), ""]


def report(store: ResultStore, cfg, command: str) -> str:
    """Run what is missing (unless ``render_only``), then render."""
    model_store = ResultStore(cfg.model_store)
    runs = run(cfg, store, compute=not cfg.render_only, model_store=model_store)
    if cfg.render_only:  # fidelity_only renders the closed-loop episodes the store has
        require_records(command, store, model_store, ignore=("episode",) if cfg.fidelity_only else ())
    return render(cfg, runs, command)


@dataclass
class DefensesReportCommand(ReportCommand):
    """``mdrc defenses-report``: MDRC against RobustLight, DMBP, the ablations and classical estimators."""

    defaults: list[Any] = group_defaults(("experiment", "defenses"))
    cities: list[str] = MISSING
    attacks: list[str] = MISSING
    """Attack specs of the fidelity tables and of the closed loop (the same cells)."""
    defenses: dict[str, str] = MISSING
    """Label -> defense spec; ``{target}``: the city's target-trained model, ``{meta}``: its Reptile model."""
    closed_loop: list[str] = MISSING
    """Labels of ``defenses`` (or ``closed_loop_only``) run in closed loop (``none`` among them: the undefended column)."""
    closed_loop_only: dict[str, str] = field(default_factory=dict)
    """Label -> defense spec run in closed loop only, not in the fidelity replay: a defense that reads the road
    loops (the default ``mdrc``'s conservation and stop-bar checks), which a replayed recording does not hold."""
    controllers: list[str] = MISSING
    seeds: list[int] = field(default_factory=lambda: list(DEFAULT_SEEDS))
    """Evaluation seeds (never a training seed: the per-city models learn from ``data_seed``)."""
    meta_sources: dict[str, list[str]] = field(default_factory=dict)
    """City -> source cities of its Reptile model (other networks); a city without: no ``{meta}`` defenses."""
    recording_controller: str = "advanced_max_pressure"
    recording_seed: int = 0
    """The recorded clean episode the fidelity runs replay."""
    data_seed: int = 100
    """Seed of the city's episode the target-trained model learns from."""
    target_variants: dict[str, Any] = field(default_factory=dict)
    """Placeholder -> training settings changed from the target model's (e.g. ``target_T50: {diffusion_steps: 50}``)."""
    meta_variants: dict[str, Any] = field(default_factory=dict)
    """Placeholder -> Reptile settings changed from the meta model's (``meta_mu001: {meta_step: 0.01}``)."""
    target_epochs: int = 90
    source_seed: int = 0
    meta_epochs: int = 25
    model_store: str = "runs/store"
    bench: str = "docs/results/bench_defenses.md"
    """The latency table of benchmarks/bench_defenses.py included in the report."""
    fidelity_only: bool = False
    """Skip the closed-loop episodes (render what the store has)."""
    render_only: bool = False
    """Write the report from the store alone: run, train and collect nothing; refused when none of its records is there."""
    report: str = "docs/results/defenses.md"


COMMAND = Report("defenses-report", DefensesReportCommand, with_store(report))

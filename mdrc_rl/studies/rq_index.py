"""``docs/results/README.md``: the paper's research questions, each with the reports that answer it and a headline table.

RQ1-RQ3 are closed-loop tables rerun at ``seeds`` (five by default) through the grid runner: the cells are
those of the defenses study (RQ1 noise and query attacks, RQ2 sensor masks: ``defenses.yaml``'s models and
defense specs) and of the meta study (RQ3 transfer to held-out networks: ``meta.yaml``'s models), so the seeds
those studies published are their records and only the seeds beyond are run here. Each cell is the mean ATT
over the seeds with its **95% Student t interval** (:func:`~mdrc_rl.runs.intervals.t_interval`), and the ratio to
the clean ATT; each comparison of two columns is **paired by seed**
(:func:`~mdrc_rl.runs.intervals.paired_difference`: the per-seed differences, their mean and 95% t interval, as a
percentage of the second column's mean), and the page counts the cells where that interval excludes zero, at all
the seeds and at the studies' first three alone. RQ4 (cost) is the side-by-side latency of
``benchmarks/bench_defenses.py``; RQ5 (settings) the fidelity of the defenses study's sweeps (one replayed episode,
no seeds); RQ6 (deployment, real data) is not built and the page says so.
"""

from __future__ import annotations

import json
import platform
import re
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import MISSING, OmegaConf

from mdrc_rl.configs import option_from_spec
from mdrc_rl.configs.commands import Report, ReportCommand, group_defaults
from mdrc_rl.runs.grid import CODE_VERSION, KIND, episode_config, episode_label
from mdrc_rl.runs.intervals import mean_interval, paired_difference
from mdrc_rl.runs.store import ResultStore, canonical, with_store
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.studies.attacks_report import describe
from mdrc_rl.studies.figures import figures_dir, save_figure
from mdrc_rl.studies.prose import prose
from mdrc_rl.studies.render_only import run_then_render

#: The seeds the defenses and meta studies published (the "3 seeds" counts of the page).
PUBLISHED_SEEDS = (0, 1, 2)
#: The paper's per-step inference on one RTX 4090, JiNan_1 (MDRC, RobustLight; ms), DESIGN.md.
PAPER_MS = {"gaussian": (33.4, 131.5), "uniform": (38.2, 173.8), "mad": (119.2, 1050.0), "minq": (119.0, 1081.0),
            "mask 25%": (72.6, 612.3), "mask 50%": (86.4, 997.5)}  # fmt: skip


def with_models(spec: str, models: Mapping[str, str]) -> str | None:
    """A defense spec with each ``{name}`` replaced by ``models[name]``; None when it names a model not there.

    Examples:
        >>> with_models("mdrc_paper:model={few-shot 100 from reptile}", {"few-shot 100 from reptile": "m.pt"})
        'mdrc_paper:model=m.pt'
        >>> with_models("robustlight:model={target}", {}) is None
        True
    """
    names = re.findall(r"\{([^{}]+)\}", spec)
    if any(n not in models for n in names):
        return None
    return re.sub(r"\{([^{}]+)\}", lambda m: str(models[m.group(1)]), spec)


def study_config(command: Report, overrides: Sequence[str] = ()):
    """Another study's composed config (its experiment): where the headline cells' models and settings come from."""
    from mdrc_rl.runs.config import load_config, register_command

    register_command(command.config_name, command.config)
    return load_config(command.config_name, overrides)


def headline_cells(cfg, store: ResultStore, model_store: ResultStore, train: bool) -> dict[str, dict]:
    """RQ -> {"rows": [(city, attack config)], "columns": {label: {city: defense config}}} of RQ1-RQ3."""
    from mdrc_rl.studies import defenses_report, meta_report

    out: dict[str, dict] = {}
    progress = ["progress=" + str(bool(cfg.progress)).lower()]
    defenses_cfg = study_config(defenses_report.COMMAND, progress)
    for rq, part in cfg.defended.items():
        columns: dict[str, dict] = {label: {} for label in cfg.defended_columns}
        for city in part.cities:
            found = defenses_report.city_models(defenses_cfg, city, model_store, train=train)
            for label, spec in cfg.defended_columns.items():
                if (resolved := with_models(str(spec), found)) is not None:
                    columns[label][city] = option_from_spec("defense", resolved)
        out[str(rq)] = {"rows": [(c, option_from_spec("attack", a)) for c in part.cities for a in part.attacks], "columns": columns}
    meta_cfg = study_config(meta_report.COMMAND, progress)
    columns = {label: {} for label in cfg.transfer_columns}
    rows = []
    for name in cfg.transfer.held_out:
        held = OmegaConf.to_container(meta_cfg.held_out[name], resolve=True)
        city = held["target"]
        found = meta_report.models(meta_cfg, held, model_store, bool(cfg.progress), train=train)
        for label, spec in cfg.transfer_columns.items():
            if (resolved := with_models(str(spec), found)) is not None:
                columns[label][city] = option_from_spec("defense", resolved)
        rows += [(city, option_from_spec("attack", a)) for a in cfg.transfer.attacks]
    out["RQ3"] = {"rows": rows, "columns": columns}
    return out


def run(cfg, store: ResultStore, model_store: ResultStore, compute: bool = True) -> dict[str, dict]:
    """Every headline episode (the missing ones run as one grid on the runner), ATT per cell and seed.

    Returns:
        RQ -> {"rows", "columns", "att": {(city, attack canonical, column): [ATT per seed present]},
        "clean": {city: [ATT per seed]}}.
    """
    from mdrc_rl.runs.runner import Cell, current_settings, run_cells

    env = OmegaConf.to_container(cfg.env, resolve=True)
    tables = headline_cells(cfg, store, model_store, train=compute)
    seeds = [int(s) for s in cfg.seeds]
    wanted: dict[tuple, dict] = {}
    for rq, table in tables.items():
        for city, attack in table["rows"]:
            for seed in seeds:
                wanted[(rq, city, "clean", "", seed)] = episode_config(city, cfg.controller, seed, env=env)
                for label, by_city in table["columns"].items():
                    if city in by_city:
                        wanted[(rq, city, canonical(attack), label, seed)] = episode_config(city, cfg.controller, seed, attack,
                                                                                         by_city[city], env)  # fmt: skip
    if compute:
        cells = [Cell(KIND, c, episode_label(c), CODE_VERSION) for c in wanted.values()]
        report = run_cells(store, cells, progress=bool(cfg.progress), **current_settings())
        if report.failed:
            raise ValueError("episodes failed: " + report.summary())
    for table in tables.values():
        table["att"], table["clean"] = {}, {}
    for (rq, city, attack, label, seed), config in wanted.items():
        result = store.get(KIND, config, CODE_VERSION)
        if result is None:
            continue
        target = tables[rq]["clean"].setdefault(city, {}) if attack == "clean" else tables[rq]["att"].setdefault((city, attack, label), {})
        target[seed] = float(result["att"])
    return tables


def interval_cell(values: Mapping[int, float], seeds: Sequence[int], clean: Mapping[int, float] | None = None) -> str:
    """``mean [low, high]`` (95% t) of the seeds present, the ratio to the clean mean, and how many seeds when not all.

    Examples:
        >>> interval_cell({0: 300.0, 1: 310.0, 2: 305.0}, [0, 1, 2], {0: 250.0, 1: 250.0, 2: 250.0})
        '305.0 [292.6, 317.4] (1.22×)'
        >>> interval_cell({0: 300.0}, [0, 1]), interval_cell({}, [0])
        ('300.0 (seeds: 1 of 2)', '–')
    """
    present = [values[s] for s in seeds if s in values]
    if not present:
        return "–"
    mean = statistics.fmean(present)
    text = mean_interval(present)
    base = [clean[s] for s in seeds if clean and s in clean]
    if base and len(present) == len(seeds):
        text += f" ({mean / statistics.fmean(base):.2f}×)"
    return text + ("" if len(present) == len(seeds) else f" (seeds: {len(present)} of {len(seeds)})")


def compare(a: Mapping[int, float], b: Mapping[int, float], seeds: Sequence[int]):
    """``a - b`` paired over the seeds both have (of ``seeds``), as % of b's mean: (mean, low, high, seeds) or None."""
    common = [s for s in seeds if s in a and s in b]
    if len(common) < 2:
        return None
    d = paired_difference([a[s] for s in common], [b[s] for s in common])
    base = statistics.fmean(b[s] for s in common)
    return 100.0 * d.mean / base, 100.0 * d.low / base, 100.0 * d.high / base, len(common)


def difference_cell(diff, seeds: int) -> str:
    """A paired difference (``compare``) as ``+1.4% [+1.2, +1.6]``, with the seeds it had when fewer than ``seeds``.

    Examples:
        >>> difference_cell((1.4, 1.2, 1.6, 5), 5), difference_cell((-0.5, -2.0, 1.0, 3), 5), difference_cell(None, 5)
        ('+1.4% [+1.2, +1.6]', '-0.5% [-2.0, +1.0] (3 of 5 seeds)', '–')
    """
    if diff is None:
        return "–"
    text = f"{diff[0]:+.1f}% [{diff[1]:+.1f}, {diff[2]:+.1f}]"
    return text if diff[3] == seeds else f"{text} ({diff[3]} of {seeds} seeds)"


def verdict(diff) -> str:
    """Which way a paired difference (``compare``) goes: ``lower``/``higher`` beyond its interval, else ``within``."""
    if diff is None:
        return "not measured"
    return "lower" if diff[2] < 0 else "higher" if diff[1] > 0 else "within"


def _bench_rows(path: Path) -> list[list[str]]:
    """RQ4: per city and attack, MDRC's and RobustLight's ms per step (bench_defenses.json) beside the paper's."""
    if not path.is_file():
        return []
    data = json.loads(path.read_text())
    rows = []
    for city, found in data["cities"].items():
        by = {}
        for cell in found["cells"]:
            by.setdefault(cell["attack_label"], {})[cell["defense"]] = cell["ms"]
        for attack, ms in by.items():
            if "mdrc_paper" not in ms or "robustlight" not in ms:
                continue
            paper = next((v for k, v in PAPER_MS.items() if attack.lower().startswith(k.lower())), None)
            rows.append([city, attack, f"{ms['mdrc_paper']:.1f}", f"{ms['robustlight']:.1f}", f"{ms['robustlight'] / ms['mdrc_paper']:.0f}×",
                         "–" if paper is None or city != "jinan_1" else f"{paper[0]} / {paper[1]} ({paper[1] / paper[0]:.1f}×)"])  # fmt: skip
    return rows


def _figure(cfg, tables: dict, seeds: list[int]) -> Path | None:
    """Forest plot: each comparison's paired difference (% of the second column) and interval, per cell."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(rq, pair) for rq, pairs in cfg.comparisons.items() for pair in pairs if rq in tables]
    if not panels:
        return None
    fig, axes = plt.subplots(len(panels), 1, figsize=(8, 1.1 + 0.32 * max(len(tables[rq]["rows"]) for rq, _ in panels) * len(panels)),
                             squeeze=False)  # fmt: skip
    for ax, (rq, (a, b)) in zip(axes[:, 0], panels, strict=True):
        table = tables[rq]
        names, means, errs = [], [], []
        for city, attack in table["rows"]:
            d = compare(table["att"].get((city, canonical(attack), a), {}), table["att"].get((city, canonical(attack), b), {}), seeds)
            if d is not None:
                names.append(f"{city}, {describe(attack)}")
                means.append(d[0])
                errs.append((d[0] - d[1], d[2] - d[0]))
        ys = range(len(names))
        ax.errorbar(means, list(ys), xerr=list(zip(*errs, strict=True)) if errs else None, fmt="o", color="tab:blue", capsize=3)
        ax.axvline(0.0, color="grey", lw=0.8)
        ax.set_yticks(list(ys), names, fontsize=7)
        ax.set_title(f"{rq}: {a} − {b} (% of {b}, paired by seed, 95% t)", fontsize=8)
    axes[-1, 0].set_xlabel("ATT difference (%)")
    return save_figure(fig, figures_dir(cfg) / "rq_index.png")


def render(cfg, tables: dict, command: str) -> str:
    """The Markdown page."""
    seeds = [int(s) for s in cfg.seeds]
    first = [s for s in PUBLISHED_SEEDS if s in seeds]
    lines = prose("rq_index", command=command, seeds=", ".join(map(str, seeds)), published=", ".join(map(str, first)),
                  controller=cfg.controller, machine=platform.machine(), python=platform.python_version())  # fmt: skip
    counts = []
    for rq in ("RQ1", "RQ2", "RQ3"):
        table = tables.get(rq)
        if table is None:
            continue
        labels = list(table["columns"])
        body = []
        for city, attack in table["rows"]:
            clean = table["clean"].get(city, {})
            body.append([city, describe(attack), *(interval_cell(table["att"].get((city, canonical(attack), label), {}), seeds, clean)
                                                    for label in labels)])  # fmt: skip
        cities = list(dict.fromkeys(c for c, _ in table["rows"]))
        clean_line = "; ".join(f"{c} {interval_cell(table['clean'].get(c, {}), seeds)}" for c in cities)
        lines += [*prose("rq_index", "rq1" if rq == "RQ1" else "rq2" if rq == "RQ2" else "rq3", clean=clean_line), *markdown_table(["city", "attack", *labels], body), ""]
        rows = []
        for a, b in cfg.comparisons.get(rq, []):
            for city, attack in table["rows"]:
                va, vb = (table["att"].get((city, canonical(attack), x), {}) for x in (a, b))
                d, d3 = compare(va, vb, seeds), compare(va, vb, first)
                rows.append([f"{a} − {b}", city, describe(attack), difference_cell(d, len(seeds)), verdict(d), verdict(d3)])
                counts.append((rq, f"{a} − {b}", verdict(d), verdict(d3)))
        if rows:
            lines += [*prose("rq_index", "paired", rq=rq, seeds=len(seeds), published=len(first)),
                      *markdown_table(["comparison", "city", "attack", "difference [95% t]", f"{len(seeds)} seeds", f"{len(first)} seeds"], rows), ""]  # fmt: skip
    lines += _count_lines(counts, len(seeds), len(first))
    figure = _figure(cfg, tables, seeds)
    if figure is not None:
        lines += prose("rq_index", "figure", figure=figure.relative_to(Path(cfg.report).parent).as_posix())
    bench = _bench_rows(Path(cfg.bench))
    lines += prose("rq_index", "rq4", bench=cfg.bench)
    lines += [*markdown_table(["city", "attack", "MDRC (ms)", "RobustLight (ms)", "RobustLight / MDRC", "paper, RTX 4090: MDRC / RobustLight (ms)"],
                              bench), ""] if bench else prose("rq_index", "no_bench", bench=cfg.bench)  # fmt: skip
    lines += prose("rq_index", "rest")
    return "\n".join(lines) + "\n"


def _count_lines(counts: list[tuple], n: int, n3: int) -> list[str]:
    """Per comparison: cells beyond the interval at all seeds (lower / higher), within, and the same at the first three."""
    by: dict[tuple, list] = {}
    for rq, pair, v, v3 in counts:
        by.setdefault((rq, pair), []).append((v, v3))
    rows = []
    for (rq, pair), found in by.items():
        tally = {k: sum(1 for v, _ in found if v == k) for k in ("lower", "higher", "within")}
        tally3 = {k: sum(1 for _, v in found if v == k) for k in ("lower", "higher", "within")}
        changed = sum(1 for v, v3 in found if v != v3)
        rows.append([rq, pair, len(found), f"{tally['lower']} / {tally['higher']} / {tally['within']}",
                     f"{tally3['lower']} / {tally3['higher']} / {tally3['within']}", changed])  # fmt: skip
    if not rows:
        return []
    return [*prose("rq_index", "counts", seeds=n, published=n3),
            *markdown_table(["RQ", "comparison", "cells", f"lower / higher / within, {n} seeds", f"same, {n3} seeds", "verdict changed"], rows), ""]  # fmt: skip


@dataclass
class RqIndexCommand(ReportCommand):
    """``mdrc rq-index``: the research questions, the reports that answer them, and headline tables at five seeds."""

    defaults: list[Any] = group_defaults(("experiment", "rq_index"))
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2, 3, 4])
    """Evaluation seeds of the headline tables (never a training seed: the models learn from seeds 0 and 100)."""
    controller: str = "advanced_max_pressure"
    defended: dict[str, Any] = MISSING
    """RQ -> {cities, attacks} of the defended tables (RQ1, RQ2)."""
    defended_columns: dict[str, str] = MISSING
    """Column label -> defense spec; ``{target}``: the city's target-trained model of the defenses study."""
    transfer: dict[str, Any] = MISSING
    """RQ3: {held_out: names of the meta study's held-out networks, attacks}."""
    transfer_columns: dict[str, str] = MISSING
    """Column label -> defense spec; ``{<model>}``: the meta study's model of that label for the held-out city."""
    comparisons: dict[str, Any] = field(default_factory=dict)
    """RQ -> [[a, b], ...]: columns compared paired by seed (a - b)."""
    model_store: str = "docs/results/models"
    bench: str = "docs/results/bench_defenses.json"
    """RQ4's latency, measured side by side by benchmarks/bench_defenses.py."""
    figures_dir: str | None = None
    render_only: bool = False
    """Write the page from the store alone: run and train nothing; refused when none of its records is there."""
    report: str = "docs/results/README.md"


COMMAND = Report("rq-index", RqIndexCommand, with_store(run_then_render(run, render)))

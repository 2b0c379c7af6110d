"""``docs/results/attacks.md``: controllers under every attack, with no defense.

The "base" column of the paper's tables. Every episode (clean ones included) is a record of
the result store, keyed by its full config, so the clean runs are shared with the baselines
and controllers reports when their settings agree, and run here when missing. The grid is
the ``attacks`` experiment (``mdrc_rl/configs/experiment/attacks.yaml``).
"""

from __future__ import annotations

import platform
import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import MISSING, OmegaConf

from mdrc_rl.configs import option_from_spec
from mdrc_rl.configs.commands import Report, ReportCommand, group_defaults
from mdrc_rl.runs.grid import run_grid
from mdrc_rl.runs.intervals import DEFAULT_SEEDS, mean_interval
from mdrc_rl.runs.store import ResultStore, canonical
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.scenarios.load import scenario_label
from mdrc_rl.studies.figures import figures_dir as figures_of
from mdrc_rl.studies.prose import prose
from mdrc_rl.studies.render_only import require_records


def describe(cfg: dict) -> str:
    """A readable name of an attack config for the tables.

    Examples:
        >>> describe({"name": "sensor_failure", "directions": ["W", "E"]})
        'mask 50% (W, E)'
        >>> describe({"name": "mad", "scale": 3.5, "queries": 32, "rounds": 4, "method": "query"})
        'MAD 3.5 (32 queries)'
        >>> describe({"name": "evade", "scale": 4.0, "method": "query", "queries": 32, "sparse": 8})
        'detector evasion 4.0 (32 queries, sparse 8)'
    """
    name = cfg["name"]
    if name == "none":
        return "clean"
    if name == "sensor_failure":
        dirs = list(cfg["directions"])
        return f"mask {25 * len(dirs)}% ({', '.join(dirs)})"
    if name == "intersection_failure":
        return f"kriging missing {100 * cfg['rate']:g}%"
    if name == "random_missing":
        return f"random missing {100 * cfg['rate']:g}%"
    titles = {"gaussian": "Gaussian", "uniform": "uniform", "mad": "MAD", "minq": "MinQ", "pgd": "white-box PGD",
              "bias": "constant bias", "phase_aware": "phase-aware pattern", "history_poison": "history poisoning",
              "loop_tamper": "stop-bar loops over-counting by", "evade": "detector evasion"}  # fmt: skip
    title = titles.get(name, name)
    text = f"{title} {float(cfg['scale'])!r}"
    if name == "history_poison":
        ramp = int(cfg.get("ramp_decisions", 8))
        text += f" ({cfg.get('method', 'drift')}" + ("" if ramp == 8 else f", ramp {ramp} decisions") + ")"
    if name == "phase_aware":
        text += f" ({cfg.get('pattern', 'hold')})"
    if name == "pgd" and int(cfg.get("eot", 1)) > 1:
        text += f" (EOT {int(cfg['eot'])})"
    if name == "pgd" and int(cfg.get("sparse", 0)):
        text += f" (sparse: {int(cfg['sparse'])} elements per intersection)"
    if name == "evade":
        how = {"pgd": "PGD", "query": f"{cfg.get('queries', 32)} queries", "hold": "hold pattern"}[cfg.get("method", "pgd")]
        if int(cfg.get("eot", 1)) > 1:
            how += f", EOT {int(cfg['eot'])}"
        if int(cfg.get("sparse", 0)):
            how += f", sparse {int(cfg['sparse'])}"
        if cfg.get("checks") is not None:
            how += ", inside " + " + ".join(cfg["checks"])
        text += f" ({how})"
    if name in ("mad", "minq"):
        how = f"{cfg.get('queries', 32)} queries" if cfg.get("method", "query") == "query" else "white-box PGD"
        if cfg.get("knows_defense"):
            how += ", knows the defense"
        text += f" ({how})"
    return text


def run(store: ResultStore, scenarios, controllers, attack_specs, seeds, env=None, progress=True, compute=True) -> tuple[list, list[dict]]:
    """The attack configs and every result of the grid (clean included), running what is missing."""
    attacks = [option_from_spec("attack", s) for s in attack_specs]
    results = []
    for controller in controllers:  # controller by controller: the first ones finish first
        results += run_grid(store, scenarios, [controller], seeds, attacks=[None, *attacks], env=env,
                            progress=progress, run=compute)  # fmt: skip
    return attacks, results


def plot_ratios(table: dict, scenarios, controllers, attacks, path: Path) -> Path:
    """Grouped bars: ATT under each attack / clean ATT, per controller, one panel per scenario."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(len(scenarios), 1, figsize=(11, 3.6 * len(scenarios)), squeeze=False)
    labels = [describe(a) for a in attacks]
    width = 0.8 / max(len(controllers), 1)
    for ax, scenario in zip(axes[:, 0], scenarios, strict=True):
        for i, controller in enumerate(controllers):
            clean = table.get((scenario, controller, canonical({"name": "none"})))
            values = []
            for a in attacks:
                att = table.get((scenario, controller, canonical(a)))
                values.append(att / clean if att is not None and clean else np.nan)
            ax.bar(np.arange(len(attacks)) + i * width, values, width, label=controller)
        ax.axhline(1.0, color="black", linewidth=0.8)
        ax.set_xticks(np.arange(len(attacks)) + width * (len(controllers) - 1) / 2)
        ax.set_xticklabels(labels, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel("ATT / clean ATT")
        ax.set_title(f"{scenario}: no defense")
        ax.legend(fontsize=8, ncol=len(controllers))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def render(scenarios, controllers, attacks, seeds, results, figures_dir, command) -> str:
    """The Markdown report from the grid's results (:func:`run`)."""
    scenarios = [scenario_label(s) for s in scenarios]  # results name a city given by files by its stem
    groups: dict[tuple[str, str, str], list[dict]] = {}
    for r in results:
        if r["seed"] in seeds:
            groups.setdefault((r["scenario"], r["controller"], canonical(r["config"]["attack"])), []).append(r)
    means = {k: statistics.fmean(r["att"] for r in rows) for k, rows in groups.items()}
    lines = prose("attacks_report", command=command, seeds=', '.join(map(str, seeds)), machine=platform.machine(), python=platform.python_version())
    clean_key = canonical({"name": "none"})
    order = [{"name": "none"}, *attacks]
    for scenario in scenarios:
        present = [c for c in controllers if (scenario, c, clean_key) in groups]
        table = []
        for a in order:
            key = canonical(a)
            cells = []
            for c in present:
                rows = groups.get((scenario, c, key))
                if not rows:
                    cells.append("–")
                    continue
                cell = mean_interval([r["att"] for r in rows])
                if key != clean_key:
                    cell += f" ({means[(scenario, c, key)] / means[(scenario, c, clean_key)]:.2f}×)"
                if len(rows) < len(seeds):
                    cell += f" [{len(rows)} seed{'s' if len(rows) > 1 else ''}]"
                cells.append(cell)
            table.append([describe(a), *cells])
        lines += [*prose("attacks_report", "scenario", scenario=scenario), *markdown_table(["attack", *present], table), ""]
    figure = plot_ratios(means, scenarios, controllers, attacks, Path(figures_dir) / "attacks_ratio.png")
    lines += prose("attacks_report", "figure", figure=Path(figure).relative_to(Path(figures_dir).parent).as_posix())
    return "\n".join(lines) + "\n"


def report(store: ResultStore, scenarios: Sequence[str], controllers: Sequence[str], attack_specs: Sequence[str],
           seeds: Sequence[int], figures_dir: str | Path, command: str, env=None, progress: bool = True,
           compute: bool = True) -> str:  # fmt: skip
    """Run the missing episodes (unless ``compute=False``: then every one must be in the store), then render the report."""
    attacks, results = run(store, scenarios, controllers, attack_specs, seeds, env, progress, compute)
    if not compute:
        require_records(command, store)
    return render(scenarios, controllers, attacks, seeds, results, figures_dir, command)


@dataclass
class AttacksReportCommand(ReportCommand):
    """``mdrc attacks-report``: controllers under every attack, no defense."""

    defaults: list[Any] = group_defaults(("experiment", "attacks"))
    scenarios: list[str] = MISSING
    controllers: list[str] = MISSING
    attacks: list[str] = MISSING
    """Attack specs: an option of the attack group with changes, ``name:key=value,key=value``."""
    seeds: list[int] = field(default_factory=lambda: list(DEFAULT_SEEDS))
    figures_dir: str | None = None
    """Where the figures are written; None: ``figures/`` beside ``report``."""
    report: str = "docs/results/attacks.md"
    render_only: bool = False
    """Write the report from the store alone: run, train and collect nothing; refused when none of its records is there."""


def _run(cfg, command_line: str) -> str:
    from mdrc_rl.controllers import required_features

    for c in cfg.controllers:
        required_features(c)
    return report(ResultStore(cfg.store), list(cfg.scenarios), list(cfg.controllers), list(cfg.attacks), list(cfg.seeds),
                  figures_of(cfg), command_line, env=OmegaConf.to_container(cfg.env, resolve=True), progress=cfg.progress,
                  compute=not cfg.render_only)  # fmt: skip


COMMAND = Report("attacks-report", AttacksReportCommand, _run)

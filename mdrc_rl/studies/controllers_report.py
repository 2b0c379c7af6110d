"""``docs/results/controllers.md``: trained controllers beside the rule-based ones.

For every shipped checkpoint, greedy evaluation episodes (records of the result store,
resumable) are run next to the reference controllers (FixedTime and Advanced-MaxPressure,
the ``controllers`` experiment) on the same seeds; the training history
kept in each checkpoint gives the learning curves (PNG, one per scenario).
"""

from __future__ import annotations

import json
import platform
import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import MISSING, OmegaConf

from mdrc_rl.configs.commands import Report, ReportCommand, group_defaults
from mdrc_rl.controllers import learned
from mdrc_rl.runs.grid import run_grid
from mdrc_rl.runs.intervals import DEFAULT_SEEDS, mean_interval
from mdrc_rl.runs.store import ResultStore
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.studies.figures import figures_dir
from mdrc_rl.studies.prose import prose

METRICS = ("att", "att_bench", "throughput", "mean_waiting_vehicles")


def shipped_runs() -> list[tuple[str, str, Path]]:
    """(scenario, controller, path) of every shipped controller checkpoint."""
    out = []
    for path in sorted(learned.CHECKPOINT_DIR.glob("*__*.pt")):
        controller, scenario = path.stem.split("__", 1)
        out.append((scenario, controller, path))
    return out


def plot_learning_curves(scenario: str, histories: dict[str, list[dict]], references: dict[str, float], path: Path) -> Path:
    """ATT per training round (epsilon-greedy episodes) with reference lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for controller, history in histories.items():
        ax.plot([r["round"] for r in history], [r["att"] for r in history], label=f"{controller} (training, ε-greedy)")
    for name, value in references.items():
        ax.axhline(value, linestyle="--", linewidth=1, color="gray" if name == "fixed_time" else "black", label=f"{name} (greedy eval)")
    ax.set_xlabel("training round (one 3,600 s episode each)")
    ax.set_ylabel("ATT (s)")
    ax.set_title(f"{scenario}: learning curves")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def render(
    store: ResultStore,
    seeds: Sequence[int],
    reference: Sequence[str],
    figures_dir: str | Path,
    command: str,
    env=None,
    progress: bool = True,
) -> str:
    """Evaluate what is missing, draw the curves, and return the Markdown report."""
    runs = shipped_runs()
    scenarios = sorted({s for s, _, _ in runs})
    results = []
    for scenario in scenarios:
        names = [c for s, c, _ in runs if s == scenario]
        results += run_grid(store, [scenario], [*reference, *names], seeds, env=env, progress=progress)
    lines = prose("controllers_report", command=command, seeds=', '.join(map(str, seeds)), reference=', '.join(reference), machine=platform.machine(), python=platform.python_version())
    for scenario in scenarios:
        rows = {}
        for r in results:
            if r["scenario"] == scenario:
                rows.setdefault(r["controller"], []).append(r)
        amp = rows.get("advanced_max_pressure")
        amp_att = statistics.fmean(r["att"] for r in amp) if amp else float("nan")
        lines += prose("controllers_report", "scenario", scenario=scenario)
        histories, references, table = {}, {}, []
        for controller in (*reference, *[c for s, c, _ in runs if s == scenario]):
            if controller not in rows:
                continue
            cells = [mean_interval([float(r[m]) for r in rows[controller]]) for m in METRICS]
            ratio = statistics.fmean(r["att"] for r in rows[controller]) / amp_att
            rounds = wall = "-"
            path = learned.shipped_checkpoint(controller, scenario)
            if path.exists():
                config = learned.read_checkpoint(path)["config"]
                rounds = f"{config['rounds_trained']} × {config['updates_per_round']}"
                wall = f"{config['train_seconds'] / 60:.0f} min"
                histories[controller] = json.loads(config.get("history", "[]"))
            else:
                references[controller] = statistics.fmean(r["att"] for r in rows[controller])
            table.append([controller, *cells, f"{ratio:.3f}", rounds, wall])
        lines += markdown_table(["controller", "ATT (s)", "ATT bench (s)", "throughput", "waiting veh.", "ATT / Adv-MP",
                                 "rounds × updates", "training wall-clock"], table)  # fmt: skip
        figure = plot_learning_curves(scenario, histories, references, Path(figures_dir) / f"learning_{scenario}.png")
        lines += prose("controllers_report", "curves", figure=Path(figure).relative_to(Path(figures_dir).parent).as_posix())
    return "\n".join(lines) + "\n"


@dataclass
class ControllersReportCommand(ReportCommand):
    """``mdrc controllers-report``: evaluate the shipped controllers, learning curves as PNG."""

    defaults: list[Any] = group_defaults(("experiment", "controllers"))
    seeds: list[int] = field(default_factory=lambda: list(DEFAULT_SEEDS))
    reference: list[str] = MISSING
    """Rule-based controllers evaluated beside the learned ones."""
    figures_dir: str | None = None
    """Where the figures are written; None: ``figures/`` beside ``report``."""
    report: str = "docs/results/controllers.md"


def _run(cfg, command_line: str) -> str:
    return render(ResultStore(cfg.store), list(cfg.seeds), list(cfg.reference), figures_dir(cfg), command_line,
                  env=OmegaConf.to_container(cfg.env, resolve=True), progress=cfg.progress)  # fmt: skip


COMMAND = Report("controllers-report", ControllersReportCommand, _run)

"""``docs/results/attacks.md``: controllers under every attack, with no defense.

The "base" column of the paper's tables. Episodes are a resumable grid (one JSON per run
in ``docs/results/attacks/``); the clean runs are the ones already in the baselines and
controllers result folders (same seeds, same settings), run there if missing.
"""

from __future__ import annotations

import platform
import statistics
from collections.abc import Sequence
from pathlib import Path

from mdrc_rl.config import parse_attack_spec
from mdrc_rl.evaluation.grid import load_results, mean_std, run_grid
from mdrc_rl.transforms import attack_label

#: The default grid: every attack at the paper's scales, masks and missing rates.
DEFAULT_ATTACKS = (
    "gaussian:scale=3.5", "gaussian:scale=4.0",
    "uniform:scale=3.5", "uniform:scale=4.0",
    "mad:scale=3.5", "mad:scale=4.0",
    "minq:scale=3.5", "minq:scale=4.0",
    "mask_25", "mask_50", "kriging", "random_missing",
)  # fmt: skip
DEFAULT_CONTROLLERS = ("advanced_max_pressure", "advanced_mplight", "advanced_colight", "fixed_time")
RULE_BASED_DIR = "docs/results/baselines"
LEARNED_DIR = "docs/results/controllers"


def describe(cfg: dict) -> str:
    """A readable name of an attack config for the tables.

    Examples:
        >>> describe({"name": "sensor_failure", "directions": ["W", "E"]})
        'mask 50% (W, E)'
        >>> describe({"name": "mad", "scale": 3.5, "queries": 32, "rounds": 4, "method": "query"})
        'MAD 3.5 (32 queries)'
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
    title = {"gaussian": "Gaussian", "uniform": "uniform", "mad": "MAD", "minq": "MinQ"}[name]
    text = f"{title} {float(cfg['scale']):.1f}"
    if name in ("mad", "minq"):
        how = f"{cfg.get('queries', 32)} queries" if cfg.get("method", "query") == "query" else "white-box PGD"
        if cfg.get("knows_defense"):
            how += ", knows the defense"
        text += f" ({how})"
    return text


def clean_dir(controller: str, clean_dirs: Sequence[str]) -> str:
    """Where a controller's clean runs live: ``clean_dirs`` = (rule-based, learned)."""
    from mdrc_rl.controllers import LEARNED

    return clean_dirs[1] if controller in LEARNED else clean_dirs[0]


def run(scenarios, controllers, attack_specs, seeds, results_dir, clean_dirs=(RULE_BASED_DIR, LEARNED_DIR), progress=True) -> list[dict]:
    """Run what is missing: clean runs into their folders, attacked runs into ``results_dir``."""
    attacks = [parse_attack_spec(s) for s in attack_specs]
    for scenario in scenarios:
        for controller in controllers:
            run_grid([scenario], [controller], seeds, clean_dir(controller, clean_dirs), progress=progress)
    for controller in controllers:  # controller by controller: the first ones finish first
        run_grid(scenarios, [controller], seeds, results_dir, progress=progress, attacks=attacks)
    return attacks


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
            clean = table.get((scenario, controller, "none"))
            values = []
            for a in attacks:
                att = table.get((scenario, controller, attack_label(a)))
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


def render(scenarios, controllers, attacks, seeds, results_dir, figures_dir, command, clean_dirs=(RULE_BASED_DIR, LEARNED_DIR)) -> str:
    """The Markdown report from the result files (run :func:`run` first)."""
    results = [
        r
        for d in dict.fromkeys([results_dir, *clean_dirs])
        for r in load_results(d)
        if r["seed"] in seeds and r["scenario"] in scenarios and r["controller"] in controllers
    ]
    groups: dict[tuple[str, str, str], list[dict]] = {}
    for r in results:
        groups.setdefault((r["scenario"], r["controller"], r.get("attack", "none")), []).append(r)
    means = {k: statistics.fmean(r["att"] for r in rows) for k, rows in groups.items()}
    lines = [
        "# Controllers under attack, no defense (the paper's \"base\" column)",
        "",
        f"Made by: `{command}`.",
        f"ATT in s, mean ± sample std over seeds {', '.join(map(str, seeds))} (SUMO seed and attack",
        "seed alike), and in brackets the ratio to the same controller's clean ATT. Clean runs",
        "are those of `docs/results/baselines/` and `docs/results/controllers/`. MAD and MinQ",
        "query the controller they attack, black box, with the budget of `configs/attack/mad.yaml`",
        "and `minq.yaml` unless the row says otherwise (32 candidates in 4 rounds per decision).",
        "FixedTime never reads its sensors, so every attack must leave it exactly at its clean ATT",
        "of the same seed: its column checks that an attack changes nothing but the observation",
        "(where it ran with fewer seeds, the ratio is to the mean clean ATT of seeds 0-2).",
        f"Machine: {platform.machine()}, 2 vCPUs, Python {platform.python_version()}.",
        "",
    ]
    order = [{"name": "none"}, *attacks]
    for scenario in scenarios:
        present = [c for c in controllers if (scenario, c, "none") in groups]
        lines += [f"## {scenario}", "", "| attack | " + " | ".join(present) + " |", "|---|" + "---|" * len(present)]
        for a in order:
            label = attack_label(a)
            cells = []
            for c in present:
                rows = groups.get((scenario, c, label))
                if not rows:
                    cells.append("–")
                    continue
                cell = mean_std([r["att"] for r in rows])
                if label != "none":
                    cell += f" ({means[(scenario, c, label)] / means[(scenario, c, 'none')]:.2f}×)"
                if len(rows) < len(seeds):
                    cell += f" [{len(rows)} seed{'s' if len(rows) > 1 else ''}]"
                cells.append(cell)
            lines.append(f"| {describe(a)} | " + " | ".join(cells) + " |")
        lines.append("")
    figure = plot_ratios(means, scenarios, controllers, attacks, Path(figures_dir) / "attacks_ratio.png")
    lines += [f"![ATT under attack / clean ATT]({Path(figure).relative_to(Path(figures_dir).parent).as_posix()})", ""]
    return "\n".join(lines) + "\n"


def report(
    scenarios: Sequence[str],
    controllers: Sequence[str],
    attack_specs: Sequence[str],
    seeds: Sequence[int],
    results_dir: str | Path,
    figures_dir: str | Path,
    command: str,
    clean_dirs: Sequence[str] = (RULE_BASED_DIR, LEARNED_DIR),
    progress: bool = True,
) -> str:
    """Run the missing episodes, then render the report."""
    attacks = run(scenarios, controllers, attack_specs, seeds, results_dir, clean_dirs, progress)
    return render(scenarios, controllers, attacks, seeds, results_dir, figures_dir, command, clean_dirs)

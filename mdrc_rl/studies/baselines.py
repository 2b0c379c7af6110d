"""``docs/results/baselines.md``: rule-based controllers on every scenario."""

from __future__ import annotations

import platform
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING, OmegaConf

from mdrc_rl.configs.commands import Report, ReportCommand, group_defaults
from mdrc_rl.runs.grid import run_grid, summarize
from mdrc_rl.runs.intervals import DEFAULT_SEEDS
from mdrc_rl.runs.store import ResultStore
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.scenarios.load import scenario_label
from mdrc_rl.studies.prose import prose

#: The paper's FixedTime figures (CityFlow, benchmark ATT convention), DESIGN.md.
PAPER_FIXED_TIME_BENCH = {
    "jinan_1": 428.11,
    "jinan_2": 368.76,
    "jinan_3": 383.01,
    "hangzhou_1": 495.57,
    "hangzhou_2": 406.65,
}
#: CityFlow's own ATT of FixedTime and MaxPressure's benchmark ATT there (DESIGN.md).
CITYFLOW_FIXED_TIME_ATT = {
    "jinan_1": 499.8,
    "jinan_2": 412.6,
    "jinan_3": 445.6,
    "hangzhou_1": 567.2,
    "hangzhou_2": 558.5,
}
CITYFLOW_MAX_PRESSURE_BENCH = {
    "jinan_1": 273.96,
    "jinan_2": 245.38,
    "jinan_3": 243.81,
    "hangzhou_1": 288.54,
    "hangzhou_2": 348.98,
}

METRICS = ("att", "att_bench", "throughput", "mean_waiting_vehicles", "awt", "teleports")


def render(results: Sequence[dict], command: str, scenarios: Sequence[str], controllers: Sequence[str]) -> str:
    """The Markdown report of a baselines grid."""
    scenarios = [scenario_label(s) for s in scenarios]  # results name a city given by files by its stem
    table = summarize(results, METRICS)
    lines = prose("baselines", command=command, machine=platform.machine(), system=platform.system(), python=platform.python_version())
    head = ["scenario", "controller", "seeds", "ATT (s)", "ATT bench (s)", "throughput", "waiting veh.", "AWT (s)", "teleports",
            "s / episode"]  # fmt: skip
    rows = []
    for scenario in scenarios:
        for controller in controllers:
            row = table.get((scenario, controller))
            if row is None:
                rows.append([scenario, controller, "not run", *[""] * 7])
                continue
            rows.append([scenario, controller, ",".join(map(str, row["seeds"])), *(row[m] for m in METRICS), f"{row['wall_seconds']:.0f}"])
    lines += markdown_table(head, rows)
    lines += prose("baselines", "paper")
    head = ["scenario", "FixedTime ATT bench, ours (SUMO)", "FixedTime, paper (CityFlow)", "FixedTime ATT, ours",
            "FixedTime ATT, CityFlow's own", "MaxPressure ATT bench, ours", "MaxPressure, CityFlow"]  # fmt: skip
    rows = []
    for scenario, paper in PAPER_FIXED_TIME_BENCH.items():
        ft = table.get((scenario, "fixed_time"), {})
        mp = table.get((scenario, "max_pressure"), {})
        rows.append([scenario, ft.get("att_bench", "-"), f"{paper:.2f}", ft.get("att", "-"), f"{CITYFLOW_FIXED_TIME_ATT[scenario]:.1f}",
                     mp.get("att_bench", "-"), f"{CITYFLOW_MAX_PRESSURE_BENCH[scenario]:.2f}"])  # fmt: skip
    lines += markdown_table(head, rows)
    return "\n".join(lines) + "\n"


@dataclass
class BaselinesCommand(ReportCommand):
    """``mdrc baselines``: rule-based controllers on many scenarios (resumable, through the store)."""

    defaults: list[Any] = group_defaults(("experiment", "baselines"))
    scenarios: list[str] = MISSING
    controllers: list[str] = MISSING
    seeds: list[int] = field(default_factory=lambda: list(DEFAULT_SEEDS))
    large: list[str] = field(default_factory=list)
    """Scenarios run with ``seeds_large`` only (196 intersections, minutes per episode)."""
    seeds_large: list[int] = field(default_factory=lambda: [0])
    report: str = "docs/results/baselines.md"


def _run(cfg, command_line: str) -> str:
    store, results = ResultStore(cfg.store), []
    env = OmegaConf.to_container(cfg.env, resolve=True)
    for scenario in cfg.scenarios:
        seeds = cfg.seeds_large if scenario in cfg.large else cfg.seeds
        results += run_grid(store, [scenario], list(cfg.controllers), list(seeds), env=env, progress=cfg.progress)
    return render(results, command_line, cfg.scenarios, cfg.controllers)


COMMAND = Report("baselines", BaselinesCommand, _run)

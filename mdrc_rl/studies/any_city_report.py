"""``docs/results/any_city.md``: controllers, attacks and MDRC on cities given only by their SUMO files.

The cities are RESCO networks shipped in the installed ``sumo-rl`` package, read from their
``.sumocfg`` as a user would give them (``${sumo_rl:...}`` in the ``any_city`` experiment
resolves to the package's folder). Learned controllers run **zero-shot** with a checkpoint
of another city (``transfer_from``); MDRC is the shipped model (trained on jinan_2), run as
configured (the oracle, told the attack's noise std) and blind beside it (estimating it,
:func:`~mdrc_rl.studies.recovery_report.blind_spec`). Every episode is a record of the
result store, keyed by its full config including the files' sha256. The grid is the ``any_city`` experiment (``mdrc_rl/configs/experiment/any_city.yaml``).
"""

from __future__ import annotations

import platform
import statistics
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import MISSING

from mdrc_rl.configs import option_from_spec
from mdrc_rl.configs.commands import Report, ReportCommand, group_defaults
from mdrc_rl.runs.grid import run_grid, scenario_spec
from mdrc_rl.runs.intervals import DEFAULT_SEEDS, mean_interval, paired_by_seed
from mdrc_rl.runs.store import ResultStore, canonical, with_store
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.scenarios.load import scenario_label
from mdrc_rl.studies.attacks_report import describe
from mdrc_rl.studies.figures import figures_dir, save_figure
from mdrc_rl.studies.prose import phrase, prose
from mdrc_rl.studies.recovery_report import blind_gaps, closed_loop_defenses
from mdrc_rl.studies.render_only import require_records


def controller_from_spec(spec: str) -> dict:
    """A controller config from ``name`` or ``name:key=value,...`` (``transfer_from``, ``checkpoint``).

    Examples:
        >>> controller_from_spec("advanced_mplight:transfer_from=hangzhou_1")
        {'name': 'advanced_mplight', 'transfer_from': 'hangzhou_1'}
        >>> controller_from_spec("fixed_time")
        {'name': 'fixed_time'}
    """
    name, _, changes = str(spec).partition(":")
    out = {"name": name}
    for change in filter(None, changes.split(",")):
        key, eq, value = change.partition("=")
        if not eq or key not in ("transfer_from", "checkpoint"):
            raise ValueError(f"bad controller change {change!r} in {spec!r}; expected transfer_from=... or checkpoint=...")
        out[key] = value
    return out


def controller_title(cfg: dict) -> str:
    """``advanced_mplight (zero-shot from hangzhou_1)`` for a transferred controller."""
    return cfg["name"] + (f" (zero-shot from {cfg['transfer_from']})" if cfg.get("transfer_from") else "")


def describe_city(city: str) -> dict:
    """Signals, channels and the time to build a city and open its env (measured now, fresh cache)."""
    from mdrc_rl.envs import TrafficSignalEnv
    from mdrc_rl.scenarios import load_scenario

    with tempfile.TemporaryDirectory() as cache, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        start = time.perf_counter()
        built = load_scenario(scenario_spec({"name": city}), cache)
        build_seconds = time.perf_counter() - start
        start = time.perf_counter()
        env = TrafficSignalEnv(built, unmappable="skip")
        open_seconds = time.perf_counter() - start
        try:
            valid = env.valid
            info = {
                "name": built.name,
                "path": city,
                "files": [p.name for p in built.input_files],
                "signals": env.n_agents,
                "unmapped": dict(env.unmapped_signals),
                "channels": int(valid.sum()),
                "channel_share": float(valid.float().mean()),
                "partial": int((valid.view(-1, 4, 3).any(-1).sum(-1) < 4).sum()),
                "phases_missing": int((~env.phase_available).sum()),
                "vehicles": len(built.planned_departures()),
                "random_flows": len(built.random_flows),
                "window": (built.begin, built.end),
                "build_seconds": build_seconds,
                "open_seconds": open_seconds,
            }
        finally:
            env.close()
    return info


def run(store: ResultStore, cities, controllers, attack_controllers, attack_specs, defense_spec, seeds, env=None,
        progress=True, compute=True) -> list[dict]:  # fmt: skip
    """Every episode of the grid (clean, attacked; both with the defense and with its blind twin), running what is missing."""
    attacks = [option_from_spec("attack", s) for s in attack_specs]
    results = run_grid(store, cities, controllers, seeds, env=env, progress=progress, run=compute)
    for spec in closed_loop_defenses(defense_spec).values():
        results += run_grid(store, cities, attack_controllers, seeds, attacks=[None, *attacks],
                            defenses=[option_from_spec("defense", spec)], env=env, progress=progress, run=compute)  # fmt: skip
    results += run_grid(store, cities, attack_controllers, seeds, attacks=attacks, env=env, progress=progress,
                        run=compute)  # fmt: skip
    return results


def run_seed_check(store: ResultStore, check: dict, attack_controllers, defense_spec, env=None, progress=True,
                   compute=True) -> list[dict]:  # fmt: skip
    """The ``seed_check`` episodes: one city, more seeds, undefended and each closed-loop defense."""
    if not check:
        return []
    attacks = [None if a in ("none", None) else option_from_spec("attack", a) for a in check["attacks"]]
    defenses = [None, *(option_from_spec("defense", spec) for spec in closed_loop_defenses(defense_spec).values())]
    return run_grid(store, [str(check["city"])], attack_controllers, [int(x) for x in check["seeds"]], attacks=attacks,
                    defenses=defenses, env=env, progress=progress, run=compute)  # fmt: skip


def paired_cell(a: dict[int, float], b: dict[int, float]) -> str:
    """``b - a`` seed by seed over the seeds both have: its mean, 95% t interval, the median and the seeds.

    Examples:
        >>> paired_cell({0: 100.0, 1: 110.0, 2: 90.0}, {0: 101.0, 1: 113.0, 2: 92.0})
        '+2.0 [-0.5, +4.5], median +2.0, 3 seeds'
    """
    d = paired_by_seed(b, a)
    if d is None:
        return "–"
    median = statistics.median(b[s] - a[s] for s in set(a) & set(b))
    return f"{d.mean:+.1f} [{d.low:+.1f}, {d.high:+.1f}], median {median:+.1f}, {d.seeds} seeds"


def seed_check_table(check: dict, results, attack_controllers, defense_spec: str) -> list[str]:
    """ATT over the check's seeds per controller and attack, and blind - oracle seed by seed."""
    if not check:
        return []
    city = scenario_label(str(check["city"]))
    seeds = [int(x) for x in check["seeds"]]
    columns = _defense_columns(defense_spec)
    att: dict[tuple, dict[int, float]] = {}
    for r in results:
        if r["seed"] in seeds and scenario_label(r["config"]["scenario"]) == city:
            att.setdefault(_key(r)[1:], {})[r["seed"]] = r["att"]
    labels = list(columns)
    lines = prose("any_city_report", "seed_check", city=city, first=seeds[0], last=seeds[-1], seeds=len(seeds))
    table = []
    for ctrl in attack_controllers:
        for a in check["attacks"]:
            attack = {"name": "none"} if a in ("none", None) else option_from_spec("attack", a)
            runs = {label: att.get((_plain(ctrl), canonical(attack), d), {}) for label, d in columns.items()}
            cells = [mean_interval(list(v.values())) if v else "–" for v in runs.values()]
            pair = paired_cell(runs[labels[1]], runs[labels[2]]) if len(labels) == 3 else "–"
            table.append([controller_title(ctrl), describe(attack), *cells, pair])
    return [*lines, *markdown_table(["controller", "attack", *labels, "blind - oracle, per seed"], table), ""]


def _defense_columns(defense_spec: str) -> dict[str, str]:
    """Column label -> plain defense identity: ``undefended``, then each closed-loop defense (oracle, blind)."""
    from mdrc_rl.runs.grid import defense_identity

    columns = {"undefended": _plain(defense_identity(None))}
    columns.update({label: _plain(defense_identity(option_from_spec("defense", spec)))
                    for label, spec in closed_loop_defenses(defense_spec).items()})  # fmt: skip
    return columns


def _plain(cfg: dict) -> str:
    """A controller or defense identity without its checkpoint hash, as a key."""
    return canonical({k: v for k, v in cfg.items() if k != "checkpoint_sha256"})


def _key(r: dict) -> tuple:
    cfg = r["config"]
    return (scenario_label(cfg["scenario"]), _plain(cfg["controller"]), canonical(cfg["attack"]), _plain(cfg["defense"]))


def plot(ratios: dict, path: Path) -> Path:
    """Bars of ATT / clean ATT per attack, undefended and with each defense, one panel per (city, controller).

    ``ratios``: (city, controller, attack) -> ``{label: ratio}``, the same labels in every entry.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = sorted({(city, ctrl) for city, ctrl, _ in ratios})
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False, sharey=True)
    for ax, (city, ctrl) in zip(axes[0], panels, strict=True):
        attacks = [a for c, k, a in ratios if (c, k) == (city, ctrl)]
        x = range(len(attacks))
        labels = list(ratios[(city, ctrl, attacks[0])])
        width = 0.8 / len(labels)
        for j, label in enumerate(labels):
            offset = (j - (len(labels) - 1) / 2) * width
            ax.bar([i + offset for i in x], [ratios[(city, ctrl, a)][label] for a in attacks], width=width, label=label)
        ax.axhline(1.0, color="black", linewidth=0.8)
        ax.set_xticks(list(x), attacks, rotation=40, ha="right", fontsize=8)
        ax.set_title(f"{city}\n{ctrl}", fontsize=9)
    axes[0][0].set_ylabel("ATT / clean ATT")
    axes[0][0].legend(fontsize=8)
    return save_figure(fig, path)


def render(cities_info, controllers, attack_controllers, attacks, seeds, results, figures_dir, command,
           defense: str = "mdrc_paper") -> str:  # fmt: skip
    """The Markdown report (``defense``: the experiment's defense spec; its blind twin is the extra column)."""
    columns = {("undefended" if label == "undefended" else f"+ {label}"): d for label, d in _defense_columns(defense).items()}
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        if r["seed"] in seeds:
            groups.setdefault(_key(r), []).append(r)
    clean, none, lines = canonical({"name": "none"}), columns["undefended"], []
    lines += prose("any_city_report", command=command, seeds=', '.join(map(str, seeds)), machine=platform.machine(), python=platform.python_version())
    table = []
    for c in cities_info:
        table.append([c["name"], ", ".join(c["files"]), c["signals"], f"{c['channels']} of {12 * c['signals']} ({100 * c['channel_share']:.0f}%)",
                      c["partial"], f"{c['phases_missing']} of {4 * c['signals']}", c["vehicles"], f"{c['build_seconds']:.2f}",
                      f"{c['open_seconds']:.2f}"])  # fmt: skip
        if c["unmapped"]:
            table.append(["", f"not mapped: {c['unmapped']}", *[""] * 7])
    lines += markdown_table(["city", "files", "signals", "existing channels", "signals missing an approach",
                             "(signal, phase) pairs unavailable", "vehicles planned", "build (s)", "open env (s)"], table)  # fmt: skip
    lines += prose("any_city_report", "cities")
    table = []
    for ctrl in controllers:
        cells = []
        for c in cities_info:
            rows = groups.get((c["name"], canonical(ctrl), clean, none), [])
            wall = statistics.fmean(r["wall_seconds"] for r in rows) if rows else None
            cells.append(f"{mean_interval([r['att'] for r in rows])} ({wall:.1f} s/episode)" if rows else "–")
        table.append([controller_title(ctrl), *cells])
    lines += markdown_table(["controller", *(c["name"] for c in cities_info)], table)
    lines += prose("any_city_report", "clean_att")
    first = cities_info[0]["path"] if cities_info else "<city>.sumocfg"
    inspect = "\n".join(phrase("any_city_report", "inspect", path=c["path"]) for c in cities_info)
    lines += prose("any_city_report", "commands", inspect=inspect, first=first)
    ratios, atts = {}, {}
    for c in cities_info:
        for ctrl in attack_controllers:
            base = groups.get((c["name"], canonical(ctrl), clean, none))
            if not base:
                continue
            base_att = statistics.fmean(r["att"] for r in base)
            table = []
            for a in [{"name": "none"}, *attacks]:
                cells = []
                for label, defense in columns.items():
                    rows = groups.get((c["name"], canonical(ctrl), canonical(a), defense))
                    if not rows:
                        cells.append("–")
                        continue
                    mean = statistics.fmean(r["att"] for r in rows)
                    atts[(c["name"], controller_title(ctrl), canonical(a), defense)] = [r["att"] for r in rows]
                    cells.append(f"{mean_interval([r['att'] for r in rows])} ({mean / base_att:.2f}×)")
                    if a["name"] != "none":
                        ratios.setdefault((c["name"], controller_title(ctrl), describe(a)), dict.fromkeys(columns))[label] = mean / base_att
                table.append([describe(a), *cells])
            lines += [*prose("any_city_report", "attacks", city=c["name"], controller=controller_title(ctrl)),
                      *markdown_table(["attack", *columns], table), ""]  # fmt: skip
    pair = {label.removeprefix("+ "): d for label, d in columns.items() if label != "undefended"}
    lines += blind_gaps(atts, [c["name"] for c in cities_info], [controller_title(c) for c in attack_controllers], attacks, pair)
    ratios = {k: v for k, v in ratios.items() if None not in v.values()}
    if ratios:
        figure = plot(ratios, Path(figures_dir) / "any_city_ratio.png")
        lines += prose("any_city_report", "figure", figure=figure.relative_to(Path(figures_dir).parent).as_posix())
    return "\n".join(lines) + "\n"


def report(store: ResultStore, cfg, command: str) -> str:
    """Describe the cities, run the missing episodes (unless ``render_only``), render the report."""
    from omegaconf import OmegaConf

    env = OmegaConf.to_container(cfg.env, resolve=True)
    cities = [str(c) for c in cfg.cities]
    controllers = [controller_from_spec(s) for s in cfg.controllers]
    attack_controllers = [controller_from_spec(s) for s in cfg.attack_controllers]
    info = [describe_city(c) for c in cities]
    results = run(store, cities, controllers, attack_controllers, list(cfg.attacks), cfg.defense, list(cfg.seeds),
                  env, cfg.progress, not cfg.render_only)  # fmt: skip
    check = OmegaConf.to_container(cfg.seed_check, resolve=True) if cfg.get("seed_check") else {}
    checked = run_seed_check(store, check, attack_controllers, cfg.defense, env, cfg.progress, not cfg.render_only)
    if cfg.render_only:
        require_records(command, store)
    attacks = [option_from_spec("attack", s) for s in cfg.attacks]
    text = render(info, controllers, attack_controllers, attacks, list(cfg.seeds), results, figures_dir(cfg), command,
                  cfg.defense)  # fmt: skip
    return text + "\n".join(["", *seed_check_table(check, checked, attack_controllers, cfg.defense)]) if check else text


@dataclass
class AnyCityReportCommand(ReportCommand):
    """``mdrc any-city-report``: controllers, attacks and MDRC on cities given by their SUMO files."""

    defaults: list[Any] = group_defaults(("experiment", "any_city"))
    cities: list[str] = MISSING
    """Cities by file (``.sumocfg``); ``${sumo_rl:nets/...}`` is a file of the installed sumo-rl."""
    controllers: list[str] = MISSING
    """Clean runs: ``name`` or ``name:transfer_from=<city>`` (a learned one, zero-shot)."""
    attack_controllers: list[str] = MISSING
    """Controllers run under every attack, undefended and with ``defense``."""
    attacks: list[str] = MISSING
    defense: str = MISSING
    """A defense spec of the defense group (``name:key=value,...``)."""
    seeds: list[int] = field(default_factory=lambda: list(DEFAULT_SEEDS))
    seed_check: dict[str, Any] = field(default_factory=dict)
    """Optional {city, seeds, attacks}: one city's attack-controller cells on more seeds, undefended and with each
    closed-loop defense, with blind - oracle seed by seed (a section of its own); empty: none."""
    figures_dir: str | None = None
    """Where the figures are written; None: ``figures/`` beside ``report``."""
    report: str = "docs/results/any_city.md"
    render_only: bool = False
    """Write the report from the store alone: run, train and collect nothing; refused when none of its records is there."""


COMMAND = Report("any-city-report", AnyCityReportCommand, with_store(report))

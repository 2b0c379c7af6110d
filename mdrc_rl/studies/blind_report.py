"""``docs/results/blind.md``: MDRC as deployed, without the attack's noise level or a perfect detector.

Every closed-loop result elsewhere gives MDRC the attack's noise level (``noise_std:
from_attack``) and, under sensor failures, the true failure mask. Here the same cells run
**blind**: ``noise_std: estimate`` (a robust per-intersection estimate pooled over the last
decisions, intersections estimated quiet left as received, ``mdrc_rl.transforms.defense_factory``)
and failures seen through an imperfect :class:`~mdrc_rl.transforms.FaultDetector`. Beside each
blind row stands the oracle row of the same cell, and for every MDRC run the share of
intersection-decisions it denoised, the share whose level was beyond the schedule's reach
(denoising started at T: the cap), and, on clean runs, the share of the controller's decisions
it changed.

The calibration of the estimate (its percentiles on clean recordings and under noise) is
computed from the committed recordings of ``docs/results/store/trajectories``.
"""

from __future__ import annotations

import platform
import statistics
from dataclasses import dataclass, field
from typing import Any

import torch
from omegaconf import MISSING

from mdrc_rl.collectors.recordings import stored_recordings
from mdrc_rl.configs import option_from_spec, resolve_option
from mdrc_rl.configs.commands import Report, ReportCommand, group_defaults
from mdrc_rl.runs.grid import run_grid
from mdrc_rl.runs.intervals import DEFAULT_SEEDS, by_seed, mean_interval, paired_by_seed
from mdrc_rl.runs.store import ResultStore, canonical, with_store
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.studies.attacks_report import describe
from mdrc_rl.studies.figures import figures_dir, save_figure
from mdrc_rl.studies.prose import phrase, prose
from mdrc_rl.studies.render_only import require_records


def _attack(spec) -> dict:
    return option_from_spec("attack", spec) if isinstance(spec, str) else resolve_option("attack", spec)


def _defense(spec) -> dict:
    return option_from_spec("defense", spec) if isinstance(spec, str) else resolve_option("defense", spec)


def _title(attack: dict) -> str:
    detector = attack.get("detector")
    text = describe(attack)
    if detector:
        text += ", " + phrase("blind_report", "detector", recall=f"{detector['recall']:g}", precision=f"{detector['precision']:g}")
    elif attack["name"] in ("sensor_failure", "intersection_failure", "random_channel_failure"):
        text += ", " + phrase("blind_report", "perfect_detector")
    return text


def calibration(recordings, levels=(("clean", 0.0, "gaussian"), ("Gaussian 1.0", 1.0, "gaussian"),
                                    ("Gaussian 3.5", 3.5, "gaussian"), ("uniform 3.5", 3.5, "uniform")),
                window: int = 4, seed: int = 0) -> dict[str, dict[str, list[float]]]:  # fmt: skip
    """Percentiles (1, 50, 99) of the pooled per-intersection estimate on recorded clean episodes.

    For each recording (a buffer folder or trajectory file) and level: noise of that kind is added to every
    decision's state, each intersection's robust estimate is taken against its previous clean
    state, and pooled as the root mean square over ``window`` decisions, as blind MDRC does.
    """
    from mdrc_rl.collectors import load_training_data
    from mdrc_rl.diffusion.noise_level import robust_noise_level

    out: dict = {}
    for path in recordings:
        data = load_training_data(path)
        states, valid = data["states"][0], data["valid"]  # (T, N, 12, F)
        g = torch.Generator().manual_seed(seed)
        rows = {}
        for label, scale, kind in levels:
            noise = torch.randn(states[1:].shape, generator=g) if kind == "gaussian" else torch.rand(states[1:].shape, generator=g) * 2 - 1
            obs = states[1:] + scale * noise
            est = torch.stack([robust_noise_level(obs[t], states[t], valid) for t in range(obs.shape[0])])  # (T-1, N)
            squares = est**2
            pooled = torch.stack([squares[max(0, t - window + 1) : t + 1].mean(0) for t in range(squares.shape[0])]).sqrt()
            rows[label] = [float(q) for q in torch.quantile(pooled.flatten(), torch.tensor([0.01, 0.5, 0.99]))]
        out[str(data["scenario"])] = rows
    return out


def forecast_residuals(recordings, model_spec: str = "jinan_2", seed: int = 0) -> dict[str, dict[str, list[float]]]:
    """Percentiles (50, 90, 99, 99.9) of clean readings' distance to the model's forecast and to the last value.

    For every decision of each recording (a buffer folder or trajectory file) but the first H, per existing
    channel, the largest feature's absolute difference between the reading and (a) the model's
    forecast from the H clean states before it and the phase (RePaint of every channel, as the
    consistency check makes it), (b) the state one decision before (the last value held). What a
    temporal check must tell an attack of 4.0 from.
    """
    from mdrc_rl.collectors import load_training_data
    from mdrc_rl.diffusion.checkpoint import load_recovery, recovery_path
    from mdrc_rl.trainers.recovery_trainer import training_windows

    model = load_recovery(recovery_path(model_spec))
    H, q = model.history, torch.tensor([0.5, 0.9, 0.99, 0.999])
    out: dict = {}
    for path in recordings:
        data = load_training_data(path)
        windows = training_windows(data, H, 1, data["states"].shape[1])  # (M, H + 1, 12, F): H states, then the reading
        hist, obs, v = windows["states"][:, :H], windows["states"][:, H], windows["valid"]
        forecast = model.inpaint(obs, torch.zeros_like(v), hist, windows["phases"][:, H], v,
                                 generator=torch.Generator().manual_seed(seed))  # fmt: skip
        rows = {"forecast": (obs - forecast).abs().amax(-1)[v], "last value": (obs - hist[:, -1]).abs().amax(-1)[v]}
        out[f"{data['scenario']}, {data['controller']}"] = {k: [float(x) for x in torch.quantile(r, q)] for k, r in rows.items()}
    return out


def _residual_table(residuals: dict) -> list[str]:
    if not residuals:
        return []
    lines = prose("blind_report", "residuals")
    table = [[name, *(" / ".join(f"{v:.2f}" for v in rows[k]) for k in ("forecast", "last value"))] for name, rows in residuals.items()]
    return [*lines, *markdown_table(["recording", "forecast", "last value"], table), ""]


def jam_fidelity(cfg, store: ResultStore, compute: bool = True) -> dict:
    """Fidelity of every defense on a replayed congested episode (``jam_recorded_by``, seed 0) per city."""
    from omegaconf import OmegaConf

    from mdrc_rl.studies.recovery_report import run_fidelity

    if not cfg.jam_recorded_by:
        return {}
    defenses = {"corrupted input": "none", **OmegaConf.to_container(cfg.defenses, resolve=True)}
    return run_fidelity(store, list(cfg.scenarios), list(cfg.jam_attacks), defenses, cfg.jam_recorded_by, 0,
                        progress=cfg.progress, compute=compute)  # fmt: skip


def _jam_table(cfg, fidelity: dict) -> list[str]:
    from omegaconf import OmegaConf

    from mdrc_rl.runs.grid import defense_identity
    from mdrc_rl.studies.meta_report import fidelity_cell

    if not fidelity:
        return []
    defenses = {"corrupted input": "none", **OmegaConf.to_container(cfg.defenses, resolve=True)}
    attacks = [option_from_spec("attack", a) for a in cfg.jam_attacks]
    lines = prose("blind_report", "jams", recorded_by=cfg.jam_recorded_by)
    table = []
    for scenario in cfg.scenarios:
        for label, spec in defenses.items():
            d = canonical(defense_identity(_defense(spec)))
            table.append([scenario, label, *(fidelity_cell(fidelity.get((scenario, canonical(a), d)), False) for a in attacks)])
    return [*lines, *markdown_table(["city", "defense", *(describe(a) for a in attacks)], table), ""]


def run(cfg, store: ResultStore, compute: bool = True) -> list[dict]:
    """Every episode of the report (undefended, oracle and blind cells), running what is missing."""
    from omegaconf import OmegaConf

    env = OmegaConf.to_container(cfg.env, resolve=True)
    attacks = [_attack(a) for a in OmegaConf.to_container(cfg.attacks, resolve=True)]
    defenses = [_defense(d) for d in OmegaConf.to_container(cfg.defenses, resolve=True).values()]
    results = run_grid(store, list(cfg.scenarios), list(cfg.controllers), list(cfg.seeds), attacks=[None, *attacks], env=env,
                       progress=cfg.progress, run=compute)  # fmt: skip
    results += run_grid(store, list(cfg.scenarios), list(cfg.controllers), list(cfg.seeds), attacks=[None, *attacks],
                        defenses=defenses, env=env, progress=cfg.progress, run=compute)  # fmt: skip
    detected = [_attack(a) for a in OmegaConf.to_container(cfg.detector_attacks, resolve=True)]
    blind = [_defense(d) for d in OmegaConf.to_container(cfg.detector_defenses, resolve=True).values()]
    results += run_grid(store, list(cfg.scenarios), list(cfg.controllers), list(cfg.seeds), attacks=detected, defenses=blind,
                        env=env, progress=cfg.progress, run=compute)  # fmt: skip
    if cfg.check_defense:
        checked = [_attack(a) for a in OmegaConf.to_container(cfg.check_attacks, resolve=True)]
        results += run_grid(store, list(cfg.scenarios), list(cfg.controllers), list(cfg.seeds), attacks=checked,
                            defenses=[_defense(cfg.check_defense)], env=env, progress=cfg.progress, run=compute)  # fmt: skip
    for item in _few_cells(cfg):
        results += run_grid(store, item["scenarios"], item["controllers"], item["seeds"], attacks=item["attacks"],
                            defenses=[item["defense"]], env=env, progress=cfg.progress, run=compute)  # fmt: skip
        references = [None] + ([_defense(cfg.defenses[item["against"]])] if item["against"] else [])
        # undefended and the reference column's cells, where the store has them (never run for this table)
        results += run_grid(store, item["scenarios"], item["controllers"], list(cfg.seeds), attacks=[None, *(a for a in item["attacks"] if a is not None)],
                            defenses=references, env=env, progress=False, run=False)  # fmt: skip
    if cfg.fixed_level_defense:
        results += run_grid(store, list(cfg.scenarios), list(cfg.controllers), list(cfg.seeds),
                            defenses=[_defense(cfg.fixed_level_defense)], env=env, progress=cfg.progress, run=compute)  # fmt: skip
    return results


def _few_cells(cfg) -> list[dict]:
    """The ``few_cells`` items with their defense and attacks resolved (a ``none`` attack is the clean run).

    Raises:
        ValueError: an item without ``label``, ``defense`` and ``attacks``, or ``against`` naming no column.
    """
    from omegaconf import OmegaConf

    items = OmegaConf.to_container(cfg.get("few_cells", []), resolve=True) or []
    out = []
    for item in items:
        optional = {"against", "scenarios", "controllers", "seeds"}
        if not isinstance(item, dict) or sorted(set(item) - optional) != ["attacks", "defense", "label"]:
            raise ValueError(f"a few_cells item is {{label, defense, attacks}} and optionally {sorted(optional)}, got {item!r}")
        scenarios = list(item.get("scenarios") or cfg.scenarios)
        controllers = list(item.get("controllers") or cfg.controllers)
        against = item.get("against")
        if against is not None and against not in cfg.defenses:
            raise ValueError(f"few_cells item {item['label']!r}: against={against!r} is not a column of defenses {list(cfg.defenses)}")
        attacks = [None if a in ("none", None) else _attack(a) for a in item["attacks"]]
        seeds = [int(x) for x in (item.get("seeds") or cfg.seeds)]
        out.append({"label": item["label"], "defense": _defense(item["defense"]), "spec": item["defense"], "attacks": attacks,
                    "against": against, "scenarios": scenarios, "controllers": controllers, "seeds": seeds})  # fmt: skip
    return out


def _few_cells_tables(cfg, groups) -> list[str]:
    """One table per ``few_cells`` item: ATT / clean and shares, beside its ``against`` column."""
    none = canonical({"name": "none"})
    lines = []
    for item in _few_cells(cfg):
        plain = _plain(item["defense"])
        ref = _plain(_defense(cfg.defenses[item["against"]])) if item["against"] else None
        head = ["city, controller", "attack", "undefended", *([item["against"]] if ref else []), item["label"], "shares"]
        seeds = phrase("blind_report", "all_seeds") if item["seeds"] == list(cfg.seeds) else _only(item["seeds"])
        lines += prose("blind_report", "few_cells", label=item["label"], spec=item["spec"], seeds=seeds)
        table = []
        for scenario in item["scenarios"]:
            for controller in item["controllers"]:
                clean = groups.get((scenario, controller, none, none), [])
                base = statistics.fmean(r["att"] for r in clean) if clean else None
                for attack in item["attacks"]:
                    a = none if attack is None else canonical(resolve_option("attack", attack))
                    title = "clean" if attack is None else _title(resolve_option("attack", attack))
                    runs = [r for r in groups.get((scenario, controller, a, plain), []) if r["config"]["seed"] in item["seeds"]] or None
                    cells = [_cell(groups.get((scenario, controller, a, none)), base)]
                    cells += [_cell(groups.get((scenario, controller, a, ref)), base)] if ref else []
                    missing = runs and len(runs) < len(item["seeds"])  # a cell short of seeds says which it has
                    have = [r["config"]["seed"] for r in runs or []]
                    cells += [_cell(runs, base) + (f" ({_only(have)})" if missing else ""), _shares(runs)]
                    table.append([f"{scenario}, {controller}", title, *cells])
        lines += [*markdown_table(head, table), ""]
    return lines


def _only(seeds) -> str:
    """``seed 1 only`` / ``seeds 1, 2 only``."""
    return phrase("blind_report", "one_seed" if len(seeds) == 1 else "some_seeds", seeds=", ".join(map(str, seeds)))


def _groups(results) -> dict:
    """(scenario, controller, attack, defense without its checkpoint hash) -> the runs of that cell."""
    from mdrc_rl.scenarios.load import scenario_label

    out: dict = {}
    seen = set()
    for r in results:
        c = r["config"]
        if canonical(c) in seen:  # a cell fetched twice (a few_cells reference column) counts once
            continue
        seen.add(canonical(c))
        key = (scenario_label(c["scenario"]), r["controller"], canonical(c["attack"]),
               canonical({k: v for k, v in c["defense"].items() if k != "checkpoint_sha256"}))  # fmt: skip
        out.setdefault(key, []).append(r)
    return out


def _plain(defense: dict) -> str:
    from mdrc_rl.runs.grid import defense_identity

    return canonical({k: v for k, v in defense_identity(defense).items() if k != "checkpoint_sha256"})


def _cell(runs, base: float | None) -> str:
    if not runs:
        return "–"
    att = [r["att"] for r in runs]
    ratio = f" ({statistics.fmean(att) / base:.3f}×)" if base else ""
    return f"{mean_interval(att)}{ratio}"


def _shares(runs) -> str:
    if not runs or "denoised_share" not in runs[0]:
        return "–"
    denoised = statistics.fmean(r["denoised_share"] for r in runs)
    capped = statistics.fmean(r["capped_share"] for r in runs)
    changed = [r["decisions_changed"] for r in runs if "decisions_changed" in r]
    text = f"{denoised:.0%} / {capped:.0%}"
    text += f" / {statistics.fmean(changed):.1%}" if changed else ""
    if all("observed_phase_bias" in r for r in runs) and any(abs(r.get("received_phase_bias", 0.0)) > 0 for r in runs):
        text += f" / {statistics.fmean(r['observed_phase_bias'] for r in runs):+.2f}"  # under a phase-aligned attack
    return text


def render(cfg, results: list[dict], command: str, calib: dict, jams: dict | None = None,
           residuals: dict | None = None) -> str:  # fmt: skip
    """The Markdown report."""
    from omegaconf import OmegaConf

    groups = _groups(results)
    attacks = [_attack(a) for a in OmegaConf.to_container(cfg.attacks, resolve=True)]
    defenses = {label: _defense(d) for label, d in OmegaConf.to_container(cfg.defenses, resolve=True).items()}
    detected = [_attack(a) for a in OmegaConf.to_container(cfg.detector_attacks, resolve=True)]
    blind = {label: _defense(d) for label, d in OmegaConf.to_container(cfg.detector_defenses, resolve=True).items()}
    none = canonical({"name": "none"})
    seeds = ", ".join(map(str, cfg.seeds))
    lines = [*prose("blind_report", "title", title=cfg.title), *(list(cfg.intro) + [""] if cfg.intro else [])]
    lines += prose("blind_report", command=command, experiment_name=cfg.experiment_name, seeds=seeds, oracle_label=cfg.oracle_label, oracle_model=defenses[cfg.oracle_label]['model'], oracle_reach=f"{_reach(defenses[cfg.oracle_label]):.2f}", machine=platform.machine(), python=platform.python_version())
    if calib:
        levels = list(next(iter(calib.values())))
        lines += [*prose("blind_report", "calibration"),
                  *markdown_table(["city", *levels], [[city, *(" / ".join(f"{v:.2f}" for v in rows[lv]) for lv in levels)]
                                                      for city, rows in calib.items()]), ""]  # fmt: skip
    lines += _targets(cfg, groups)
    lines += _residual_table(residuals or {})
    lines += _jam_table(cfg, jams or {})
    verdicts = []
    for scenario in cfg.scenarios:
        for controller in cfg.controllers:
            clean = groups.get((scenario, controller, none, none), [])
            base = statistics.fmean(r["att"] for r in clean) if clean else None
            labels = list(defenses)
            lines += prose("blind_report", "cell", city=scenario, controller=controller, clean=mean_interval([r["att"] for r in clean]) if clean else "–")
            table, share_rows = [], []
            for attack in [{"name": "none"}, *attacks]:
                a = canonical(resolve_option("attack", attack))
                cells = [_cell(groups.get((scenario, controller, a, none)), base)]
                shares = []
                row = {}
                for label, d in defenses.items():
                    runs = groups.get((scenario, controller, a, _plain(d)))
                    row[label] = runs
                    cells.append(_cell(runs, base))
                    shares.append(_shares(runs))
                title = "clean" if attack["name"] == "none" else _title(resolve_option("attack", attack))
                table.append([title, *cells])
                share_rows.append([title, *shares])
                verdicts += _verdict(cfg, scenario, controller, title, row, base)
            for attack in detected:
                a = canonical(attack)
                cells = ["–"]
                row = {}
                for label in defenses:
                    match = [v for k, v in blind.items() if k == label]
                    runs = groups.get((scenario, controller, a, _plain(match[0]))) if match else None
                    row[label] = runs
                    cells.append(_cell(runs, base))
                table.append([_title(attack), *cells])
                perfect = canonical(resolve_option("attack", {**attack, "detector": None}))
                row[cfg.oracle_label] = groups.get((scenario, controller, perfect, _plain(defenses[cfg.oracle_label])))
                verdicts += _verdict(cfg, scenario, controller, phrase("blind_report", "oracle_detector", attack=_title(attack)), row, base)
            lines += markdown_table(["attack", "undefended", *labels], table)
            fixed = groups.get((scenario, controller, none, _plain(_defense(cfg.fixed_level_defense)))) if cfg.fixed_level_defense else None
            if fixed and base:
                changed = statistics.fmean(r["decisions_changed"] for r in fixed)
                lines += prose("blind_report", "fixed_level", defense=cfg.fixed_level_defense, cell=_cell(fixed, base), changed=f"{changed:.1%}")
            lines += ["", *markdown_table(["attack", *labels], share_rows), ""]
    lines += _check_table(cfg, groups, defenses, blind)
    lines += _few_cells_tables(cfg, groups)
    if verdicts and cfg.blind_verdicts:
        lines += [*prose("blind_report", "verdicts"), *verdicts, ""]
        # a failure cell's verdict missed: it reads the words of the template's detector and missed blocks
        if detected and any("detector" in v and "missed" in v for v in verdicts):
            lines += prose("blind_report", "misses")
    return "\n".join(lines) + "\n"


def _targets(cfg, groups) -> list[str]:
    """Per attack (and city, where there are several): the largest ATT / clean of each defense over the controllers, against ``ratio_targets``."""
    if not cfg.ratio_targets:
        return []
    from omegaconf import OmegaConf

    none = canonical({"name": "none"})
    targets = OmegaConf.to_container(cfg.ratio_targets, resolve=True)
    defenses = {label: _defense(d) for label, d in OmegaConf.to_container(cfg.defenses, resolve=True).items()}
    cities = list(cfg.scenarios)
    per_city = len(cities) > 1  # one row per attack and city; with one city the row is the attack's
    lines = prose("blind_report", "targets_per_city" if per_city else "targets", controllers=", ".join(cfg.controllers),
                  cities=", ".join(cities))  # fmt: skip
    table, bars = [], []
    for spec, target in targets.items():
        a = canonical(_attack(spec))
        for rows in ([[c] for c in cities] if per_city else [cities]):
            cells, values = [], []
            for d in [none, *(_plain(x) for x in defenses.values())]:
                worst = None
                for scenario in rows:
                    for controller in cfg.controllers:
                        clean, runs = groups.get((scenario, controller, none, none)), groups.get((scenario, controller, a, d))
                        if clean and runs:
                            ratio = statistics.fmean(r["att"] for r in runs) / statistics.fmean(r["att"] for r in clean)
                            worst = ratio if worst is None else max(worst, ratio)
                values.append(worst)
                if worst is None:
                    cells.append("–")
                    continue
                verdict = "" if d == none else " " + phrase("blind_report", "met" if worst <= target else "target_missed")
                cells.append(f"{worst:.2f}×" + verdict)
            table.append([_title(_attack(spec)), *([rows[0]] if per_city else []), f"≤ {target:g}×", *cells])
            bars.append((_title(_attack(spec)) + (f", {rows[0]}" if per_city else ""), target, values))
    lines += markdown_table(["attack", *(["city"] if per_city else []), "target", "undefended", *defenses], table)
    if cfg.targets_figure:
        path = _targets_plot(bars, ["undefended", *defenses], figures_dir(cfg) / cfg.targets_figure)
        lines += ["", f"![worst ATT / clean per attack and defense]({path.relative_to(figures_dir(cfg).parent).as_posix()})"]
    worse = []
    for spec in targets:
        a = canonical(_attack(spec))
        for scenario in cfg.scenarios:
            for controller in cfg.controllers:
                bare = groups.get((scenario, controller, a, none))
                for label, d in defenses.items():
                    runs = groups.get((scenario, controller, a, _plain(d)))
                    diff = paired_by_seed(by_seed(runs), by_seed(bare)) if bare and runs else None
                    if diff is not None and diff.low > 0:
                        b, m = statistics.fmean(r["att"] for r in bare), statistics.fmean(r["att"] for r in runs)
                        worse.append(phrase("blind_report", "worse_cell", defense=label, attack=_title(_attack(spec)), city=scenario,
                                            controller=controller, change=f"{m / b - 1:+.0%}"))  # fmt: skip
    lines.append("")
    if worse:
        lines += prose("blind_report", "worse", cells="; ".join(worse))
    return [*lines, ""]


def _targets_plot(bars, columns, path):
    """Horizontal bars of the targets table (one group per attack and city), each target a tick; the PNG's path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 0.55 * len(bars) * len(columns) / 2 + 1.5))
    height = 0.8 / len(columns)
    for k, column in enumerate(columns):
        ys = [i + k * height for i in range(len(bars))]
        ax.barh(ys, [v[k] or 0.0 for _, _, v in bars], height=height, label=column)
    for i, (_, target, _) in enumerate(bars):
        ax.plot([target, target], [i - height / 2, i + 0.8 - height / 2], color="black", lw=1.5)
    ax.set_yticks([i + 0.4 - height / 2 for i in range(len(bars))], [name for name, _, _ in bars], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(left=0.9)
    ax.set_xlabel("worst ATT / clean over the controllers (black: the target)")
    ax.legend(fontsize=8, loc="lower right")
    return save_figure(fig, path)


def _check_table(cfg, groups, defenses: dict, blind: dict) -> list[str]:
    """ATT / clean of the blind defense with and without the consistency check, per cell of ``check_attacks``."""
    if not cfg.check_defense:
        return []
    from omegaconf import OmegaConf

    none = canonical({"name": "none"})
    plain = _plain(defenses[cfg.blind_label])
    checked = _plain(_defense(cfg.check_defense))
    attacks = [_attack(a) for a in OmegaConf.to_container(cfg.check_attacks, resolve=True)]
    lines = prose("blind_report", "check", defense=cfg.check_defense, stuck_zero=_defense(cfg.check_defense).get("stuck_zero"))
    table = []
    for scenario in cfg.scenarios:
        for controller in cfg.controllers:
            clean = groups.get((scenario, controller, none, none), [])
            base = statistics.fmean(r["att"] for r in clean) if clean else None
            for attack in attacks:
                a = canonical(attack)
                runs = groups.get((scenario, controller, a, checked))
                caught = f"{statistics.fmean(r['stuck_zero'] / r['decisions'] for r in runs):.2f}" \
                    if runs and "stuck_zero" in runs[0] else "–"
                table.append([f"{scenario}, {controller}", _title(attack) if attack["name"] != "none" else "clean",
                              _cell(groups.get((scenario, controller, a, plain)), base), _cell(runs, base), caught])  # fmt: skip
    return [*lines, *markdown_table(["city, controller", "attack", "blind", "blind + check", "channels caught per decision"], table), ""]


def _reach(defense: dict) -> float:
    """The noise std (sensor units) the defense's model starts at step T for."""
    from mdrc_rl.diffusion.checkpoint import load_recovery, recovery_path

    return load_recovery(recovery_path(str(defense["model"]))).reach


def _verdict(cfg, scenario: str, controller: str, title: str, row: dict, base: float | None) -> list[str]:
    """Blind within 2% of oracle on every cell, and within 1% of clean ATT on the clean run."""
    oracle, blind = row.get(cfg.oracle_label), row.get(cfg.blind_label)
    if not oracle or not blind or not base:
        return []
    o, b = statistics.fmean(r["att"] for r in oracle), statistics.fmean(r["att"] for r in blind)
    if title == "clean":
        gap = b / base - 1.0
        ok = abs(gap) <= 0.01
        return prose("blind_report", "verdict_clean", city=scenario, controller=controller, gap=f"{gap:+.1%}",
                     verdict=phrase("blind_report", "met" if ok else "missed"))  # fmt: skip
    gap = b / o - 1.0
    diff = paired_by_seed(by_seed(blind), by_seed(oracle))
    interval = "–" if diff is None else f"[{diff.low / o:+.1%}, {diff.high / o:+.1%}]"
    verdict = phrase("blind_report", "met") if gap <= 0.02 else phrase("blind_report", "missed_by", by=f"{gap - 0.02:.1%}")
    return prose("blind_report", "verdict", city=scenario, controller=controller, attack=title, gap=f"{gap:+.1%}",
                 interval=interval, verdict=verdict)  # fmt: skip


def report(store: ResultStore, cfg, command: str) -> str:
    """Run what is missing (unless ``render_only``), then render."""
    results = run(cfg, store, compute=not cfg.render_only)
    jam = jam_fidelity(cfg, store, compute=not cfg.render_only)
    if cfg.render_only:
        require_records(command, store)
    calib = calibration(stored_recordings(store, f"*__{cfg.calibration_controller}__seeds0--*")) \
        if cfg.calibration_controller else {}
    residuals = forecast_residuals([p for c in cfg.get("residual_recordings", []) for p in
                                    stored_recordings(store, f"{c}__seeds0--*")]) \
        if cfg.get("residual_recordings") else {}  # fmt: skip
    return render(cfg, results, command, calib, jam, residuals)


@dataclass
class BlindReportCommand(ReportCommand):
    """``mdrc blind-report``: MDRC with an estimated noise level and imperfect detectors, beside the oracle."""

    defaults: list[Any] = group_defaults(("experiment", "blind"))
    scenarios: list[str] = MISSING
    controllers: list[str] = MISSING
    seeds: list[int] = field(default_factory=lambda: list(DEFAULT_SEEDS))
    attacks: list[Any] = MISSING
    """Attack specs (or mappings) of the closed loop, run undefended and with every defense."""
    defenses: dict[str, Any] = MISSING
    """Column label -> defense spec."""
    detector_attacks: list[Any] = MISSING
    """Failure attacks (mappings) seen through an imperfect detector: ``{name: sensor_failure, directions: [W, E], detector: {recall: 0.8, precision: 1.0}}``."""
    detector_defenses: dict[str, Any] = MISSING
    """Column label (one of ``defenses``) -> the defense run under ``detector_attacks``."""
    fixed_level_defense: str = "mdrc_paper:noise_std=3.5"
    """Run on clean traffic only: MDRC told a fixed noise level when no attack is on (empty: none)."""
    ratio_targets: dict[str, float] = field(default_factory=dict)
    """Attack spec -> the largest ATT / clean allowed with the defenses (a table of met / missed)."""
    check_defense: str = ""
    """A blind defense with a consistency check, run on ``check_attacks`` beside the plain blind one; empty: none."""
    check_attacks: list[Any] = field(default_factory=list)
    few_cells: list[Any] = field(default_factory=list)
    """Defenses run on a few cells only (their cost): mappings ``{label, defense, attacks, against, scenarios}``,
    each a table of ``defense`` under ``attacks`` beside the ``against`` column of ``defenses`` on the same
    cells (``against`` and ``scenarios``, a subset of the report's, optional)."""
    residual_recordings: list[str] = field(default_factory=list)
    """``<scenario>__<controller>`` recordings of the store (seed 0): how far clean readings are from the
    model's forecast and from the last value (what a temporal check must tell an attack from); empty: none."""
    jam_recorded_by: str = ""
    """A controller whose replayed (seed 0) episode jams: fidelity of every defense there; empty: none."""
    jam_attacks: list[str] = field(default_factory=lambda: ["none", "gaussian:scale=3.5"])
    title: str = "MDRC blind: no oracle noise level, no perfect detector"
    intro: list[str] = field(default_factory=list)
    """Lines of text under the title."""
    experiment_name: str = "blind"
    oracle_label: str = "MDRC oracle"
    blind_label: str = "MDRC blind"
    targets_figure: str = ""
    """A PNG of the targets table, written under ``figures_dir`` (empty: none)."""
    figures_dir: str | None = None
    """Where figures go; None: ``figures/`` beside the report."""
    blind_verdicts: bool = True
    """Judge the blind column against the oracle one, cell by cell (false where the two columns are not that pair)."""
    calibration_controller: str = "advanced_max_pressure"
    """The estimate's calibration uses the store's recordings of this controller (seed 0)."""
    report: str = "docs/results/blind.md"
    render_only: bool = False
    """Write the report from the store alone: run, train and collect nothing; refused when none of its records is there."""


COMMAND = Report("blind-report", BlindReportCommand, with_store(report))

"""The deployable default (``defense=mdrc``) beside the paper's MDRC and no defense, against issue 26's targets.

``defense=mdrc`` is blind MDRC with the trust radius, the empty warm start, the conservation box, the stop-bar
silence check, the floor, the tail test, a randomized recovery on the T = 150 model, the phase and offset tests
(both second recoveries at the shifted reading's own level) and the box spread to the border approaches
(``mdrc_rl.configs.groups.DEPLOYED_MDRC``, docs/hardening.md "The default: what a deployment runs");
``defense=mdrc_paper`` is the paper's, told the attack's noise level (an oracle). Every episode goes through the
store (a cell there is not run again): on jinan_1 and hangzhou_1 with Advanced-MPLight and Advanced-MaxPressure,
and on grid4x4 given by its files (a network neither the model nor the choice of the default saw; MPLight
zero-shot from hangzhou_1), seeds 0-2. Every attack is run against the defense of its column (those that know the
defense differentiate through it, query it or read its thresholds). Writes ``docs/results/default_defense.md``. Run:
    python scripts/default_defense.py [--render-only] [--cities jinan_1 ...] [--defenses mdrc ...] [--backend local|ray|inline]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys

from mdrc_rl.configs import option_from_spec
from mdrc_rl.configs.groups import (
    DEFAULT_BEFORE_OFFSET_TEST,
    DEFAULT_BEFORE_OWN_LEVEL,
    DEFAULT_BEFORE_PHASE_TEST,
    DEFAULT_BEFORE_RANDOMIZED,
)
from mdrc_rl.io import write_text_atomic
from mdrc_rl.runs.config import sumo_rl_file
from mdrc_rl.runs.grid import CODE_VERSION, KIND, episode_config, episode_label
from mdrc_rl.runs.intervals import by_seed, mean_interval, paired_by_seed
from mdrc_rl.runs.runner import BACKENDS, Cell, run_cells
from mdrc_rl.runs.store import ResultStore
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.studies.attacks_report import describe

GRID4X4 = "nets/RESCO/grid4x4/grid4x4.sumocfg"
#: Column label -> defense spec. ``mdrc:model=jinan_2,eta=0.0`` is the default as it was before the randomized recovery
#: on the T = 150 model (session 24's, ``DEFAULT_BEFORE_RANDOMIZED``); with ``floor=0.0,quiet_tail=0.0`` as it was
#: before the lower anchor (session 20's), with ``quiet_tail=0.0`` before the upper quantiles' test (docs/hardening.md,
#: "A test with no half to hide in"; session 21's). Every spec names what it keeps from an older default, so that its
#: records keep their keys.
OLD = DEFAULT_BEFORE_RANDOMIZED
#: The column the default is compared with cell by cell: the default before the phase test's own level and the box
#: spread (session 27's).
BEFORE = "default before the own level"
#: The default without the box spread: the phase test's own level alone (session 27's candidate, whose records are
#: ``mdrc:phase_level=own`` on session 27's default).
OWN = "default without the box spread"
#: A candidate measured on a few rows: the default with a lower quiet level (``quiet=1.0``; ``evade`` knows it and walks
#: along it as it walks along the default's 1.5).
QUIET = "candidate: quiet level 1.0"
DEFENSES = {"undefended": "none", "paper MDRC (oracle)": "mdrc_paper", "default without the floor": f"{OLD},floor=0.0,quiet_tail=0.0",
            "default before the tail test": f"{OLD},quiet_tail=0.0", "default before randomization": OLD,
            "default on the cross-city model": "mdrc:model=cross_city,eta=0.0,repaint_eta=0.0,resamples=1,phase_test=0.0,offset_test=0.0"
                                               ",phase_level=pooled,conservation_spread=false",
            "randomized on jinan_2": "mdrc:model=jinan_2,phase_test=0.0,offset_test=0.0,phase_level=pooled,conservation_spread=false",
            "default before the phase test": DEFAULT_BEFORE_PHASE_TEST,
            "default before the offset test": DEFAULT_BEFORE_OFFSET_TEST,
            BEFORE: DEFAULT_BEFORE_OWN_LEVEL,
            OWN: "mdrc:conservation_spread=false",
            "default (`defense=mdrc`)": "mdrc",
            QUIET: "mdrc:quiet=1.0"}
#: The attacks that follow a gradient through the defense: against a randomized defense (``eta`` > 0) each averages it
#: over this many draws of the defense's sampler noise (EOT), so that the defense's draws are not a free mask.
GRADIENT_ATTACKS = ("pgd", "history_lookahead", "evade")
EOT = 4
FIGURE = "docs/results/figures/default_defense.png"
#: The columns the figure draws (every column is in the tables).
FIGURE_COLUMNS = ("undefended", "paper MDRC (oracle)", "default before randomization", BEFORE, "default (`defense=mdrc`)")
#: The attacks and their issue-26 targets (worst ATT / clean over the controllers); None: reported only.
ATTACKS = {
    "none": 1.01,
    "gaussian:scale=3.5": None,
    "mask_50": None,
    "minq:scale=4.0": 1.5,
    "bias": 1.15,
    "bias:scale=1.0": 1.15,
    "history_poison": 1.15,
    "phase_aware": 1.15,
    "phase_aware:scale=2.0": 1.15,
    "phase_aware:pattern=avoid": 1.15,
    "history_lookahead": 1.15,
    "evade:method=hold": 1.15,
    "evade:method=query": 1.5,
    "evade": 1.5,
    "pgd": 1.5,
}
#: A network given by its files: the cheaper rows (PGD through the defense costs minutes an episode).
FILE_ATTACKS = ("none", "gaussian:scale=3.5", "mask_50", "bias", "bias:scale=1.0", "phase_aware", "phase_aware:scale=2.0", "evade:method=hold")
CONTROLLERS = ("advanced_mplight", "advanced_max_pressure")
SEEDS = (0, 1, 2)
REPORT = "docs/results/default_defense.md"


def cities() -> dict[str, tuple[str, tuple, tuple]]:
    """Label -> (scenario, controllers, attack specs)."""
    out = {name: (name, CONTROLLERS, tuple(ATTACKS)) for name in ("jinan_1", "hangzhou_1")}
    out["grid4x4 (by file)"] = (sumo_rl_file(GRID4X4), ("advanced_mplight:transfer_from=hangzhou_1", "advanced_max_pressure"),
                                FILE_ATTACKS)  # fmt: skip
    return out


def _controller(spec: str):
    return option_from_spec("controller", spec) if ":" in spec else spec


def attack_against(attack: str, defense: str) -> str:
    """The row's attack as run against ``defense``: with EOT over :data:`EOT` draws where the defense is randomized.

    Examples:
        >>> attack_against("pgd", "mdrc"), attack_against("pgd", "mdrc:eta=0.0"), attack_against("evade:method=hold", "mdrc")
        ('pgd:eot=4', 'pgd', 'evade:method=hold')
    """
    if attack not in GRADIENT_ATTACKS or defense == "none" or not option_from_spec("defense", defense).get("eta", 0.0):
        return attack
    return f"{attack}:eot={EOT}"


def _cells(scenario, controller, attack, defense) -> list[Cell]:
    attack = attack_against(attack, defense)
    attack_cfg = None if attack == "none" else option_from_spec("attack", attack)
    defense_cfg = None if defense == "none" else option_from_spec("defense", defense)
    configs = [episode_config(scenario, _controller(controller), seed, attack_cfg, defense_cfg) for seed in SEEDS]
    return [Cell(KIND, cfg, episode_label(cfg), CODE_VERSION) for cfg in configs]


def _stored(store, scenario, controller, attack, defense) -> list[dict]:
    """The stored results of a cell's seeds, each with its config, in seed order."""
    found = ((c, store.get(c.kind, c.config, c.code_version)) for c in _cells(scenario, controller, attack, defense))
    return [{**result, "config": c.config} for c, result in found if result is not None]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="docs/results/store")
    parser.add_argument("--render-only", action="store_true", help="write the page from the store alone")
    parser.add_argument("--cities", nargs="+", default=None, help="run these city labels only (jinan_1, hangzhou_1, grid4x4)")
    parser.add_argument("--defenses", nargs="+", default=None, help="run these defense specs only (default: every column's)")
    parser.add_argument("--attacks", nargs="+", default=None, help="run these attack specs only (default: every row's)")
    parser.add_argument("--report", default=REPORT)
    parser.add_argument("--backend", default="local", choices=BACKENDS, help="where the missing episodes run (mdrc_rl.runs.runner)")
    parser.add_argument("--workers", type=int, default=None, help="episodes at once (default: this machine's CPUs)")
    args = parser.parse_args(argv)
    store = ResultStore(args.store)
    if not args.render_only:  # every missing episode, most telling first (every city's default, then the others), one grid
        cells = []
        for spec in args.defenses or sorted(DEFENSES.values(), key=lambda s: s != "mdrc"):
            for label, (scenario, controllers, attacks) in cities().items():
                if args.cities is not None and not any(label.startswith(c) for c in args.cities):
                    continue
                for attack in attacks:
                    if args.attacks is not None and attack not in args.attacks:
                        continue
                    for controller in controllers:
                        cells += _cells(scenario, controller, attack, spec)
        print(run_cells(store, cells, backend=args.backend, workers=args.workers).summary())
    write_text_atomic(args.report, render(store, FIGURE))
    return 0


def render(store, figure: str | None = None) -> str:
    """The page from the store; with ``figure``, the worst ratios' chart is written there too."""
    lines = [
        "# The deployable default against issue 26's targets",
        "",
        "Made by: `python scripts/default_defense.py` (every episode is a record of `docs/results/store/`; `--render-only`",
        "writes this page from the store alone). **default**: `defense=mdrc`, blind MDRC (noise level estimated per",
        "intersection), the empty warm start, the trust radius 4.0, the conservation box (2 vehicles), the stop-bar",
        "silence check (6 decisions), the conservation floor (3 vehicles), the tail test (`quiet_tail=2.5`: the blind",
        "estimate's 75th and 90th percentiles tested beside its median; `evade` knows it) and a randomized recovery",
        "(`eta=1.0`: every DDIM step draws fresh noise) on the shipped `jinan_2_T150` model (the same data as `jinan_2`,",
        "the schedule continued to T = 150), the phase test (`phase_test=2.0`: where what the recovery removed from an",
        "intersection's reading fits a pattern along one phase, it is taken out and the reading recovered again) and the",
        "offset test (`offset_test=1.0`: where it is a common offset, the same), both second recoveries at the level of",
        "the reading less what was taken out, this decision alone (`phase_level=own`), and the conservation box's cut",
        "spread to the border approaches (`conservation_spread=true`: where the box cut every anchored approach of an",
        "intersection, the approaches no loop bounds lose the least of those cuts too):",
        "docs/hardening.md, \"The default: what a deployment runs\". **default before the own level**:",
        f"`{DEFAULT_BEFORE_OWN_LEVEL}` (session 27's default: the phase test's second recovery pooled with the decisions",
        "the pattern lifted, the box on the anchored approaches alone). **default without the box spread**:",
        "`mdrc:conservation_spread=false` (the phase test at its own level alone; session 27's candidate).",
        "**candidate: quiet level 1.0**: `mdrc:quiet=1.0`, the default with the blind estimate's quiet level at 1.0 instead",
        "of 1.5 (`evade` reads it, as it reads every threshold), run on the clean, Gaussian, bias 1.0 and `evade` hold rows only.",
        f"**default before the offset test**: `{DEFAULT_BEFORE_OFFSET_TEST}` (session 26's default). **default before the phase test**:",
        f"`{DEFAULT_BEFORE_PHASE_TEST}` (session 25's default). **default before randomization**: `{OLD}`, the same on",
        "`jinan_2` with deterministic steps and neither test (the default until session 24). The row **phase-aware pattern",
        "2.0** is the attack at the phase test's threshold (what the recovery removes from it fits an amplitude under 2.0),",
        "the row **constant bias 1.0** the attack at the offset test's.",
        "**randomized on jinan_2**: `mdrc:model=jinan_2,phase_test=0.0,offset_test=0.0,phase_level=pooled,conservation_spread=false`, the randomized recovery on the T = 100 model (jinan_1's clean,",
        "Gaussian, PGD and look-ahead rows only). **default before the tail test**: the default before randomization",
        "with `quiet_tail=0.0` (docs/hardening.md \"A test with no half to hide in\"). **default without the floor**: with",
        "`floor=0.0,quiet_tail=0.0` (docs/hardening.md \"A lower anchor\"). **paper MDRC**: `defense=mdrc_paper`, told",
        "the attack's noise level and given a perfect fault detector (an oracle). **default on the cross-city model**: the",
        "default before randomization with the shipped `cross_city` model (trained on 27 generated networks, none of",
        "these three) and its shipped sampler settings (`repaint_eta=0.0,resamples=1`), run on grid4x4's rows and on",
        "jinan_1 and hangzhou_1 for clean, Gaussian, mask, bias and the phase-aware pattern. Model: the shipped `jinan_2`",
        "in every other column. Against a randomized column (`eta` > 0), every attack that follows a gradient through",
        f"the defense (white-box PGD, the look-ahead, `evade` PGD) averages it over {EOT} draws of the defense's noise",
        f"(EOT, `eot={EOT}`); against the others it runs as the row names it.",
        "ATT (s, mean over seeds 0, 1, 2 [95% Student t interval]) and / the controller's clean undefended ATT;",
        "every attack at l-inf 4.0 (Gaussian 3.5) and run against the defense of its column. **worse**: a defended cell",
        "whose difference from the undefended one, paired by seed, has its 95% t interval above zero. **changed**: the share of decisions the",
        "defense changed (the controller's action on what it saw against on what arrived). grid4x4 is given by its",
        "files (sumo-rl's RESCO grid4x4): a road network the model and the choice of the default never saw; its MPLight",
        "runs zero-shot from hangzhou_1. `–`: not run.",
        f"Machine: {platform.machine()}, Python {platform.python_version()}.",
        "",
        "## Against the targets (worst ATT / clean over the controllers)",
        "",
        f"![worst ATT / clean per attack, city and column]({FIGURE.removeprefix('docs/results/')})",
        "",
    ]
    results, worst_rows, worst = {}, [], {}
    for label, (scenario, controllers, attacks) in cities().items():
        for controller in controllers:
            clean = _stored(store, scenario, controller, "none", "none")
            base = statistics.fmean(r["att"] for r in clean) if len(clean) == len(SEEDS) else None
            for attack in attacks:
                for column, spec in DEFENSES.items():
                    got = _stored(store, scenario, controller, attack, spec)
                    results[(label, controller, attack, column)] = (got, base)
    for label, (_scenario, controllers, attacks) in cities().items():
        for attack in attacks:
            row = [describe(option_from_spec("attack", attack)) if attack != "none" else "clean", label,
                   "–" if ATTACKS.get(attack) is None else f"≤ {ATTACKS[attack]}×"]  # fmt: skip
            for column in DEFENSES:
                ratios = [statistics.fmean(r["att"] for r in got) / base for c in controllers
                          for got, base in [results[(label, c, attack, column)]] if base and len(got) == len(SEEDS)]  # fmt: skip
                if len(ratios) < len(controllers):
                    row.append("–")
                    continue
                text = f"{max(ratios):.2f}×"
                if column in FIGURE_COLUMNS:
                    worst.setdefault((row[0], label), {})[column] = max(ratios)
                target = ATTACKS.get(attack)
                if column != "undefended" and target is not None:
                    text += " met" if max(ratios) <= target else " **missed**"
                row.append(text)
            worst_rows.append(row)
    lines += [*markdown_table(["attack", "city", "target", *DEFENSES], worst_rows), ""]
    if figure is not None and worst:
        plot_worst(worst, figure)
    worse, compared = dict.fromkeys(DEFENSES, 0), dict.fromkeys(DEFENSES, 0)
    for label, (_scenario, controllers, attacks) in cities().items():
        for controller in controllers:
            rows = []
            for attack in attacks:
                row = [describe(option_from_spec("attack", attack)) if attack != "none" else "clean"]
                none_got, _ = results[(label, controller, attack, "undefended")]
                for column in DEFENSES:
                    got, base = results[(label, controller, attack, column)]
                    if len(got) != len(SEEDS):
                        row.append("–")
                        continue
                    atts = [r["att"] for r in got]
                    text = mean_interval(atts) + (f" ({statistics.fmean(atts) / base:.3f}×)" if base else "")
                    changed = [r["decisions_changed"] for r in got if r.get("decisions_changed") is not None]
                    if column != "undefended" and changed:
                        text += f", changed {100 * statistics.fmean(changed):.1f}%"
                    if column != "undefended" and len(none_got) == len(SEEDS):
                        compared[column] += 1
                        diff = paired_by_seed(by_seed(got), by_seed(none_got))
                        if diff is not None and diff.low > 0:
                            worse[column] += 1
                            text += " **worse**"
                    row.append(text)
                rows.append(row)
            lines += [f"## {label}, {controller}", "", *markdown_table(["attack", *DEFENSES], rows), ""]
    lines.insert(lines.index("## Against the targets (worst ATT / clean over the controllers)") + 2, _against_before(results))
    lines.insert(lines.index("## Against the targets (worst ATT / clean over the controllers)") + 2,
                 "Cells worse than undefended beyond the paired interval (city, controller and attack; clean included): "
                 + "; ".join(f"{column}: {worse[column]} of {compared[column]}" for column in list(DEFENSES)[1:]) + ".\n")
    return "\n".join(lines)


def _against_before(results: dict) -> str:
    """The default against the default before it (:data:`BEFORE`), cell by cell, paired by seed: where it is lower or higher."""
    verdicts = {"lower": [], "higher": [], "within": []}
    for (label, controller, attack, column), (got, _base) in results.items():
        if column != "default (`defense=mdrc`)":
            continue
        before, _ = results[(label, controller, attack, BEFORE)]
        if len(got) != len(SEEDS) or len(before) != len(SEEDS):
            continue
        diff = paired_by_seed(by_seed(got), by_seed(before))
        verdict = "lower" if diff.high < 0 else "higher" if diff.low > 0 else "within"
        name = describe(option_from_spec("attack", attack)) if attack != "none" else "clean"
        verdicts[verdict].append(f"{name} on {label} / {controller.split(':')[0]} "
                                 f"({100 * diff.mean / statistics.fmean(r['att'] for r in before):+.1f}%)")
    higher = "; ".join(verdicts["higher"]) or "none"
    return (f"The default against the {BEFORE}, cell by cell, paired by seed (95% t interval of the "
            f"per-seed difference): lower in {len(verdicts['lower'])}, within in {len(verdicts['within'])}, higher in "
            f"{len(verdicts['higher'])} ({higher}).\n")


def plot_worst(worst: dict, path: str) -> None:
    """Horizontal bars: each (attack, city) row's worst ATT / clean per column, on a log axis (1.0, 1.15 and 1.5 marked)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mdrc_rl.studies.figures import save_figure

    rows = list(worst)
    fig, ax = plt.subplots(figsize=(8, 0.32 * len(rows) * len(FIGURE_COLUMNS) / 2 + 1.5))
    height = 0.8 / len(FIGURE_COLUMNS)
    for k, column in enumerate(FIGURE_COLUMNS):
        ys = [i + (k - (len(FIGURE_COLUMNS) - 1) / 2) * height for i in range(len(rows))]
        ax.barh(ys, [worst[r].get(column, float("nan")) for r in rows], height=height, label=column.replace("`", ""))
    for x in (1.0, 1.15, 1.5):
        ax.axvline(x, color="grey", lw=0.6, ls="--")
    ax.set_xscale("log")
    ticks = (1.0, 1.15, 1.5, 2.0, 3.0, 5.0, 8.0)
    ax.set_xticks(ticks, [f"{t:g}×" for t in ticks], fontsize=7)
    ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
    ax.set_yticks(range(len(rows)), [f"{a} · {c}" for a, c in rows], fontsize=6)
    ax.invert_yaxis()
    ax.set_xlabel("worst ATT / clean over the two controllers (log)")
    ax.legend(fontsize=7, loc="lower right")
    save_figure(fig, path)


if __name__ == "__main__":
    sys.exit(main())

"""The detector-evasion attacks (``attack=evade``) against every closed-loop defense of docs/results/defenses.md.

On jinan_1 with the first controller and the seeds of ``experiment=defenses`` (Advanced-MaxPressure, seeds 0-2;
RobustLight under the hold pattern takes 5 min an episode here, so Advanced-CoLight was left out), through the store (a cell already there is not run again), the defenses resolved as that report
resolves them (the target-city models of ``docs/results/models``). Each attack is cut to the checks of the
defense it runs against: the defenses there have none but the sanity check's (MDRC oracle, RobustLight,
DMBP and Kalman never skip a decision; blind MDRC has the quiet level), so against them ``evade`` is the
uncut proposal through that defense. The hold pattern runs against all of them; the query proposal (32
candidates through the defense every decision) not against RobustLight (50 DDPM copies of 80 steps) and DMBP
(DDPM from step 80). PGD through these defenses is ``attack=pgd``'s (docs/results/hardening.md, adaptive.md). Writes ``docs/results/evasion_defenses.md``. Run:
    python scripts/evasion_defenses.py [--render-only] [--store docs/results/store]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys

from mdrc_rl.cli import load_command_config as load_config
from mdrc_rl.configs import option_from_spec
from mdrc_rl.io import write_text_atomic
from mdrc_rl.runs.grid import run_grid
from mdrc_rl.runs.intervals import mean_interval
from mdrc_rl.runs.store import ResultStore
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.studies.attacks_report import describe
from mdrc_rl.studies.defenses_report import city_defenses, city_models

CITY = "jinan_1"
#: Attack spec -> the closed-loop defenses (labels of defenses.yaml) it runs against.
ATTACKS = {
    "evade:method=hold": ("none", "mdrc paper", "mdrc blind", "mdrc default", "default before randomization", "robustlight", "dmbp",
                          "kalman"),
    "evade:method=query": ("none", "mdrc paper", "mdrc blind", "mdrc default", "default before randomization", "kalman"),
}
REPORT = "docs/results/evasion_defenses.md"


def _atts(results, seeds) -> list[float] | None:
    """The episodes' ATTs, None unless every seed is there."""
    return [r["att"] for r in results] if len(results) == len(seeds) else None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="docs/results/store")
    parser.add_argument("--render-only", action="store_true", help="write the page from the store alone")
    parser.add_argument("--report", default=REPORT)
    args = parser.parse_args(argv)
    cfg = load_config("defenses_report", [])
    store = ResultStore(args.store)
    models = city_models(cfg, CITY, ResultStore(cfg.model_store), train=False)
    specs = {**city_defenses(cfg, models), **cfg.closed_loop_only}
    seeds, controllers = list(cfg.seeds), list(cfg.controllers)[:1]  # Advanced-MaxPressure: RobustLight costs 5 min an episode
    labels = [label for label in cfg.closed_loop if label in specs]
    rows = {controller: [] for controller in controllers}
    for controller in controllers:
        clean = _atts(run_grid(store, [CITY], [controller], seeds, progress=False, run=not args.render_only), seeds)
        for attack_spec, against in ATTACKS.items():
            attack = option_from_spec("attack", attack_spec)
            row = [describe(attack)]
            for label in labels:
                if label not in against:
                    row.append("not run")
                    continue
                defenses = {} if label == "none" else {"defenses": [option_from_spec("defense", specs[label])]}
                got = run_grid(store, [CITY], [controller], seeds, attacks=[attack], progress=not args.render_only, run=not args.render_only,
                               **defenses)  # fmt: skip
                atts = _atts(got, seeds)
                if atts is None or clean is None:
                    row.append("–")
                    continue
                shares = [r.get("denoised_share") for r in got if r.get("denoised_share") is not None]
                text = f"{mean_interval(atts)} ({statistics.fmean(atts) / statistics.fmean(clean):.2f}×)"
                if shares:
                    text += f", denoised {100 * statistics.mean(shares):.0f}%"
                row.append(text)
            rows[controller].append(row)
        rows[controller].insert(0, ["clean, undefended", mean_interval(clean) if clean else "–", *[""] * (len(labels) - 1)])
    lines = [
        "# Attacks on the detectors against the defenses of defenses.md",
        "",
        f"Made by: `python scripts/evasion_defenses.py` (every episode is a record of `docs/results/store/`). {CITY},",
        f"ATT (s, mean over seeds {', '.join(map(str, seeds))} [95% Student t interval]) and / clean undefended; an l-inf budget of 4.0.",
        "Each `evade` attack is cut to the envelope of the checks of the defense of its column (docs/adaptive_attacks.md,",
        "`evade`). The defenses of docs/results/defenses.md have no check to hide under but the sanity bounds (MDRC",
        "oracle, RobustLight, DMBP and Kalman denoise every decision at the attack's level, an oracle setting); blind",
        "MDRC (`mdrc_paper:noise_std=estimate`) has its quiet level, which the attack keeps the estimate under, so blind MDRC",
        "passes its reading on; **mdrc default** (the deployable defense, `defense=mdrc`) has it too, with the trust radius,",
        "the conservation box, the stop-bar silence check, the conservation floor and the tail test (the estimate's upper quantiles), each of which the attack is cut to,",
        "a randomized recovery on the T = 150 model, the phase and offset tests at their own level and the box spread to the",
        "border (today's default, as in defenses.md since session 29, when it replaced session 25's default in this column; its",
        "cells are those of `docs/results/default_defense.md`); **default before randomization** is the default",
        "with deterministic steps on `jinan_2`, without those tests (the default until session 24). **denoised**: intersection-decisions the MDRC-family defense denoised. The query attack",
        "through RobustLight (50 DDPM copies from step 80) and DMBP (DDPM from step 80) was not run: hours an episode",
        "here. PGD through these defenses is `attack=pgd`'s (docs/results/hardening.md, docs/results/adaptive.md).",
        f"Defenses: {', '.join(f'**{label}** `{specs[label]}`' for label in labels)}.",
        f"Machine: {platform.machine()}, Python {platform.python_version()}.",
        "",
    ]
    for controller in controllers:
        lines += [f"## {CITY}, {controller}", "", *markdown_table(["attack", *labels], rows[controller]), ""]
    write_text_atomic(args.report, "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

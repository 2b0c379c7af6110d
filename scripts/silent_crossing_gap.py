"""The imperfect detector's gap with and without the stop-bar silence check (``silent_window``), from the store.

Issue 26's target: blind MDRC with a failure detector of recall 0.8 within 5% of the same defense with a perfect
detector. The conservation anchor's silent-approach check covers anchored approaches only; ``silent_window=6``
(``SilentCrossingCheck``) reads the stop-bar loops of every approach, border ones included. On jinan_1 and
hangzhou_1, Advanced-MPLight and Advanced-MaxPressure, seeds 0-2, the W and E sensors failed (mask 50%), through
the store (a cell there is not run again; the recall rows are ``experiment=conservation``'s detector cells).
Writes ``docs/results/silent_crossing.md``. Run:
    python scripts/silent_crossing_gap.py [--render-only] [--store docs/results/store]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys

from mdrc_rl.configs import option_from_spec, resolve_option
from mdrc_rl.io import write_text_atomic
from mdrc_rl.runs.grid import run_grid
from mdrc_rl.runs.intervals import mean_interval
from mdrc_rl.runs.store import ResultStore
from mdrc_rl.runs.tables import markdown_table

CONSERVATION = "mdrc_paper:noise_std=estimate,warm_start=empty,trust_radius=4.0,conservation=2.0"
DEFENSES = {"hardened + conservation 2": CONSERVATION, "+ silent 6": CONSERVATION + ",silent_window=6",
            "+ floor 3": CONSERVATION + ",silent_window=6,floor=3.0",
            "+ tail 2.5": CONSERVATION + ",silent_window=6,floor=3.0,quiet_tail=2.5",
            "+ randomized, T150": CONSERVATION + ",silent_window=6,floor=3.0,quiet_tail=2.5,model=jinan_2_T150,eta=1.0",
            "+ phase test 2": CONSERVATION + ",silent_window=6,floor=3.0,quiet_tail=2.5,model=jinan_2_T150,eta=1.0,phase_test=2.0",
            "+ offset test 1": CONSERVATION + ",silent_window=6,floor=3.0,quiet_tail=2.5,model=jinan_2_T150,eta=1.0,phase_test=2.0,"
                                              "offset_test=1.0",
            "+ own level, box spread": CONSERVATION + ",silent_window=6,floor=3.0,quiet_tail=2.5,model=jinan_2_T150,eta=1.0,"
                                                      "phase_test=2.0,offset_test=1.0,phase_level=own,conservation_spread=true"}  # fmt: skip
SCENARIOS, CONTROLLERS, SEEDS = ("jinan_1", "hangzhou_1"), ("advanced_mplight", "advanced_max_pressure"), (0, 1, 2)
RECALLS = (1.0, 0.8, 0.6)
REPORT = "docs/results/silent_crossing.md"


def _failure(recall: float):
    detector = None if recall == 1.0 else {"recall": recall, "precision": 1.0}
    return resolve_option("attack", {"name": "sensor_failure", "directions": ["W", "E"], "detector": detector})


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="docs/results/store")
    parser.add_argument("--render-only", action="store_true", help="write the page from the store alone")
    parser.add_argument("--report", default=REPORT)
    args = parser.parse_args(argv)
    store, run = ResultStore(args.store), not args.render_only
    lines = [
        "# The stop-bar silence check: missed sensor failures on border approaches",
        "",
        "Made by: `python scripts/silent_crossing_gap.py` (every episode is a record of `docs/results/store/`).",
        "The W and E sensors of every intersection fail (mask 50%); a detector of recall 0.8 or 0.6 (precision 1) tells",
        "the defense about that share of them, and a missed one reads 0 and is trusted. **hardened + conservation 2**:",
        f"`{CONSERVATION}` (docs/hardening.md): its silent-approach check catches a missed failure on an anchored",
        "approach only (one with loops at both ends). **+ silent 6**: the same with `silent_window=6`: an approach, border",
        "ones included, reading 0 everywhere for 6 decisions while 8 vehicles crossed its stop bars is taken as failed",
        "(defaults chosen on clean hours of jinan_2 and cologne8 only: `python scripts/silent_crossing_tuning.py`).",
        "**+ floor 3**: the same with `floor=3.0`, the loops' lower anchor (docs/hardening.md, \"A lower anchor\"): a",
        "missed failure's 0 on an anchored approach with old vehicles on it is raised towards what they must read.",
        "**+ tail 2.5**: the same with `quiet_tail=2.5`, the blind estimate's upper quantiles tested too (docs/hardening.md,",
        "\"A test with no half to hide in\"): the deployable default until session 24. **+ randomized, T150**: the same with",
        "`model=jinan_2_T150,eta=1.0` (randomized DDIM steps on the T = 150 model): the default until session 25. **+ phase",
        "test 2**: the same with `phase_test=2.0` (docs/hardening.md, \"The phase test\"): the default until session 26. **+ offset",
        "test 1**: the same with `offset_test=1.0` (docs/hardening.md, \"The offset test\"): the default until session 27. **+ own",
        "level, box spread**: the same with `phase_level=own,conservation_spread=true` (docs/hardening.md, \"The phase test at",
        "its own level, and the box spread to the border\"): the deployable default, `defense=mdrc`.",
        "ATT (s, mean over seeds 0, 1, 2 [95% Student t interval]); **gap**: ATT against the same column's perfect detector (target: within",
        "5% at recall 0.8). **flags**: approach channels the stop-bar check took as failed, per episode.",
        f"Machine: {platform.machine()}, Python {platform.python_version()}.",
        "",
    ]
    for scenario in SCENARIOS:
        for controller in CONTROLLERS:
            rows, base = [], {}
            clean = {label: run_grid(store, [scenario], [controller], list(SEEDS), defenses=[option_from_spec("defense", d)],
                                     progress=False, run=run) for label, d in DEFENSES.items()}  # fmt: skip
            rows.append(["clean", *(_att(clean[label]) for label in DEFENSES)])
            for recall in RECALLS:
                attack = _failure(recall)
                row = [f"mask 50% (W, E), {'perfect detector' if recall == 1.0 else f'detector recall {recall:g}'}"]
                for label, spec in DEFENSES.items():
                    got = run_grid(store, [scenario], [controller], list(SEEDS), attacks=[attack],
                                   defenses=[option_from_spec("defense", spec)], progress=run, run=run)  # fmt: skip
                    text = _att(got)
                    if recall == 1.0 and len(got) == len(SEEDS):
                        base[label] = statistics.mean(r["att"] for r in got)
                    elif label in base and len(got) == len(SEEDS):
                        text += f", gap {100 * (statistics.mean(r['att'] for r in got) / base[label] - 1):+.1f}%"
                    flags = [r["silent_crossing"] for r in got if r.get("silent_crossing") is not None]
                    if flags:
                        text += f", flags {statistics.mean(flags):.0f}"
                    row.append(text)
                rows.append(row)
            lines += [f"## {scenario}, {controller}", "", *markdown_table(["", *DEFENSES], rows), ""]
    write_text_atomic(args.report, "\n".join(lines))
    return 0


def _att(results) -> str:
    return mean_interval([r["att"] for r in results]) if len(results) == len(SEEDS) else "–"


if __name__ == "__main__":
    sys.exit(main())

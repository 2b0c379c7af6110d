"""ATT / clean of stored episodes, chosen by their config, without the files that made them.

``scripts/cross_city_closed_loop.py --render-only`` rebuilds each cell's config, so it needs
the city and model files (their sha256 are in the key). This page reads the episode records
themselves (``mdrc_rl.runs.stored_cells``): a defense is chosen by fields of its stored config
(``model=...``, ``repaint_eta=...``, any of them; wildcards), so a table can be rendered after
the models and networks it ran on are gone.

Usage:
    python scripts/store_cells.py --scenarios corpus2000_000_grid corpus2000_001_spider \
        --attacks gaussian_3.5 mask=sensor_failure_WE \
        --defense jinan_2=model=jinan_2,repaint_eta=1.0 \
        --seeds 0 1 --out docs/results/some_page.md
"""

from __future__ import annotations

import argparse
import shlex
import statistics
import sys
from pathlib import Path

from mdrc_rl.io import write_text_atomic
from mdrc_rl.runs.intervals import mean_interval
from mdrc_rl.runs.stored_cells import CLEAN, UNDEFENDED, collect, mean_ratio, parse_defense
from mdrc_rl.runs.tables import markdown_table


def parse_labelled(text: str, what: str) -> tuple[str, str]:
    """``label=value`` -> (label, value); a bare ``value`` is its own label.

    Examples:
        >>> parse_labelled("mask=sensor_failure_WE", "attack")
        ('mask', 'sensor_failure_WE')
        >>> parse_labelled("gaussian_3.5", "attack")
        ('gaussian_3.5', 'gaussian_3.5')
    """
    label, sep, value = text.partition("=")
    if not sep:
        return text, text
    if not label or not value:
        raise ValueError(f"{what} {text!r}: expected LABEL=VALUE or VALUE")
    return label, value


def render(cells, scenarios: list[str], attacks: list[str], defenses: list[str], seeds: list[int], command: str,
           title: str = "Stored episodes: ATT / clean") -> str:
    """The page: mean ATT/clean over the attacks per network and defense, then every cell."""
    columns = [UNDEFENDED, *defenses]
    lines = [
        f"# {title}",
        "",
        f"Made by: `{command}` (episode records of the store; a cell is the mean over the seeds it has).",
        "",
        "## Mean ATT / clean over the attacks (a network missing any cell of a column shows –)",
        "",
    ]
    summary, detail = [], []
    for scenario in scenarios:
        clean_atts = list(cells.get((scenario, CLEAN, UNDEFENDED), {}).values())
        clean = statistics.fmean(clean_atts) if clean_atts else None
        row = [scenario]
        for defense in columns:
            for attack in attacks:
                atts = [cells.get((scenario, attack, defense), {}).get(s) for s in seeds]
                atts = [a for a in atts if a is not None]
                if atts and clean:
                    detail.append([scenario, attack, defense, mean_interval(atts),
                                   f"{statistics.fmean(atts) / clean:.3f}", str(len(atts))])  # fmt: skip
            mean = mean_ratio(cells, scenario, attacks, defense, seeds)
            row.append("–" if mean is None else f"{mean:.3f}")
        summary.append(row)
    lines += markdown_table(["network", *columns], summary)
    lines += ["", "## Every cell (ATT mean over seeds [95% Student t interval])", ""]
    lines += markdown_table(["network", "attack", "defense", "ATT (s)", "/ clean", "seeds"], detail)
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, default=Path("docs/results/store"))
    parser.add_argument("--scenarios", nargs="+", required=True, help="scenario labels as the records name them")
    parser.add_argument("--controller", default="advanced_max_pressure")
    parser.add_argument("--attacks", nargs="+", required=True, help="LABEL=ATTACK or ATTACK, as the records name it")
    parser.add_argument("--defense", nargs="+", required=True, help="LABEL=FIELD=VALUE[,FIELD=VALUE...]")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--out", type=Path, help="write the page here (else print it)")
    parser.add_argument("--title", default="Stored episodes: ATT / clean", help="the page's heading")
    args = parser.parse_args(argv)
    try:
        attacks = dict(parse_labelled(a, "--attacks") for a in args.attacks)
        defenses = dict(parse_defense(d) for d in args.defense)
    except ValueError as err:
        parser.error(str(err))
    if UNDEFENDED in defenses:
        parser.error(f"{UNDEFENDED!r} is the records without a defense; name the defenses otherwise")
    if not (args.store / "episode").is_dir():
        parser.error(f"{args.store} has no episode records (expected {args.store / 'episode'})")
    cells = collect(args.store, args.scenarios, args.controller, attacks, defenses, args.seeds)
    command = "python scripts/store_cells.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    page = render(cells, args.scenarios, list(attacks), list(defenses), args.seeds, command, args.title)
    if args.out:
        write_text_atomic(args.out, page)
        print(f"wrote {args.out}")
    else:
        print(page, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())

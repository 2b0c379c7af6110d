"""Episode records of the store chosen by their config: ATT per (scenario, attack, defense, seed).

A closed-loop page (``scripts/cross_city_closed_loop.py``) rebuilds each cell's config, so it
needs the city and model files whose sha256 are in the key. This module reads the records
themselves: a defense is chosen by fields of its stored config (``model``, ``repaint_eta``, ...;
``*`` and ``?`` are wildcards), so results can be read after the models and networks they ran
on are gone (``scripts/store_cells.py``, the shipped cross-city model's provenance).
"""

from __future__ import annotations

import fnmatch
import statistics
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path

from mdrc_rl.runs.store import read_record

#: The label of the records without a defense.
UNDEFENDED = "undefended"
#: The attack label of the clean episodes (no attack, no defense).
CLEAN = "clean"


def parse_defense(text: str) -> tuple[str, dict[str, str]]:
    """``label=field=value,field=value`` -> (label, {field: value}), the fields a stored defense config must have.

    Examples:
        >>> parse_defense("shared=model=runs/keep/a.pt,repaint_eta=0.0")
        ('shared', {'model': 'runs/keep/a.pt', 'repaint_eta': '0.0'})
    """
    label, sep, rest = text.partition("=")
    fields = {}
    for part in rest.split(",") if sep else []:
        key, eq, value = part.partition("=")
        if not eq or not key:
            raise ValueError(f"--defense {text!r}: each field is FIELD=VALUE, got {part!r}")
        fields[key] = value
    if not label or not fields:
        raise ValueError(f"--defense {text!r}: expected LABEL=FIELD=VALUE[,FIELD=VALUE...]")
    return label, fields


def matches(defense: dict, fields: dict[str, str]) -> bool:
    """Whether a stored defense config has every field at the value given (as text; ``*`` and ``?`` are wildcards).

    Examples:
        >>> matches({"name": "mdrc", "model": "jinan_2", "repaint_eta": 1.0}, {"model": "jinan_2", "repaint_eta": "1.0"})
        True
        >>> matches({"name": "mdrc", "model": "jinan_2"}, {"model": "jinan_2", "repaint_eta": "1.0"})
        False
        >>> matches({"model": "runs/models/rescaled100__m__city_a.pt"}, {"model": "runs/models/rescaled100__m__*"})
        True
    """
    return all(key in defense and fnmatch.fnmatchcase(str(defense[key]), value) for key, value in fields.items())


def collect(store: Path, scenarios: list[str], controller: str, attacks: dict[str, str], defenses: dict[str, dict],
            seeds: list[int]) -> dict[tuple[str, str, str], dict[int, float]]:  # fmt: skip
    """(scenario, attack label, defense label) -> {seed: ATT} of the matching episode records.

    The clean cell is (scenario, CLEAN, UNDEFENDED). A record two defenses both match, or two
    records one defense matches for the same cell and seed, are refused: the fields given would
    not say which run a number belongs to.
    """
    wanted_attacks = {value: label for label, value in attacks.items()}
    cells: dict[tuple[str, str, str], dict[int, float]] = defaultdict(dict)
    for scenario in scenarios:
        for path in sorted((store / "episode").glob(f"{scenario}__{controller}__*.json")):
            record = read_record(path, "episode")
            if record is None:
                continue
            result, config = record["result"], record["config"]
            if result.get("scenario") != scenario or int(result["seed"]) not in seeds:
                continue
            attack = result.get("attack", "none")
            attack_label = CLEAN if attack == "none" else wanted_attacks.get(attack)
            if attack_label is None:
                continue
            defense = config.get("defense")
            if not defense or defense.get("name") == "none":
                labels = [UNDEFENDED]
            else:
                labels = [label for label, fields in defenses.items() if matches(defense, fields)]
            if len(labels) > 1:
                raise ValueError(f"{path}: matched by defenses {labels}; give fields that tell them apart")
            if labels and (attack_label != CLEAN or labels == [UNDEFENDED]):
                cell, seed = cells[(scenario, attack_label, labels[0])], int(result["seed"])
                if seed in cell:
                    raise ValueError(f"{path}: a second record of {labels[0]!r} for {scenario} {attack_label} seed {seed} "
                                     f"(defense {defense}); give fields that pick one")  # fmt: skip
                cell[seed] = float(result["att"])
    return cells


def mean_ratio(cells: Mapping, scenario: str, attacks: Sequence[str], defense: str, seeds: Sequence[int]) -> float | None:
    """Mean over ``attacks`` of (mean ATT over the seeds stored) / clean ATT; None if any cell or the clean run is missing.

    Examples:
        >>> cells = {("a", CLEAN, UNDEFENDED): {0: 100.0}, ("a", "g", "m"): {0: 110.0}, ("a", "u", "m"): {0: 130.0}}
        >>> round(mean_ratio(cells, "a", ["g", "u"], "m", [0]), 6)
        1.2
        >>> mean_ratio(cells, "a", ["g", "mask"], "m", [0]) is None
        True
    """
    clean = [cells.get((scenario, CLEAN, UNDEFENDED), {}).get(s) for s in seeds]
    clean = [c for c in clean if c is not None]
    ratios = []
    for attack in attacks:
        atts = [cells.get((scenario, attack, defense), {}).get(s) for s in seeds]
        atts = [a for a in atts if a is not None]
        if not atts or not clean:
            return None
        ratios.append(statistics.fmean(atts) / statistics.fmean(clean))
    return statistics.fmean(ratios)

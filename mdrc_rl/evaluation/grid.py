"""A resumable grid of closed-loop episodes (scenarios x controllers x attacks x seeds).

Every finished episode is written at once to its own JSON file (atomically), so a killed
grid resumes where it stopped: a run whose file exists is not run again.

Examples:
    >>> result_path("out", "jinan_1", "fixed_time", 2).as_posix()
    'out/jinan_1__fixed_time__seed2.json'
    >>> result_path("out", "jinan_1", "fixed_time", 2, attack="gaussian_3.5").as_posix()
    'out/jinan_1__fixed_time__gaussian_3.5__seed2.json'
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Sequence
from pathlib import Path

from tqdm.auto import tqdm

from mdrc_rl.evaluation.closed_loop import run_episode
from mdrc_rl.io import write_json_atomic


def result_path(
    results_dir: str | Path, scenario: str, controller: str, seed: int, attack: str = "none", defense: str = "none"
) -> Path:
    """Where the result of one episode is kept (``attack``/``defense`` are labels)."""
    middle = "" if attack == "none" else f"__{attack}"
    middle += "" if defense == "none" else f"__{defense}"
    return Path(results_dir) / f"{scenario}__{controller}{middle}__seed{seed}.json"


def run_grid(
    scenarios: Sequence[str],
    controllers: Sequence[str],
    seeds: Sequence[int],
    results_dir: str | Path,
    progress: bool = True,
    attacks: Sequence = (None,),
    defenses: Sequence = (None,),
    **env_cfg,
) -> list[dict]:
    """Run every missing episode of the grid; return all results, finished ones included.

    ``attacks`` are attack configs (``None``: clean), see :func:`mdrc_rl.transforms.make_attack`;
    ``defenses`` defense configs (``None``: none), see :mod:`mdrc_rl.transforms.defense_factory`.
    """
    from mdrc_rl.evaluation.closed_loop import defense_label
    from mdrc_rl.transforms import attack_label
    from mdrc_rl.transforms.attacks.factory import as_config_dict

    jobs = [(s, c, a, d, seed) for s in scenarios for c in controllers for a in attacks for d in defenses for seed in seeds]
    results = []
    bar = tqdm(jobs, desc="grid", unit="episode", disable=not progress)
    for scenario, controller, attack, defense, seed in bar:
        label, d_label = attack_label(attack), defense_label(as_config_dict(defense))
        path = result_path(results_dir, scenario, controller, seed, label, d_label)
        if path.exists():
            results.append(json.loads(path.read_text()))
            continue
        bar.set_postfix_str(f"{scenario} {controller} {label} {d_label} seed {seed}")
        result = run_episode(scenario, controller, seed, attack=attack, defense=defense, progress=False, **env_cfg)
        write_json_atomic(path, result)
        results.append(result)
    return results


def load_results(results_dir: str | Path) -> list[dict]:
    """Every result file of a grid directory."""
    return [json.loads(p.read_text()) for p in sorted(Path(results_dir).glob("*__seed*.json"))]


def mean_std(values: Sequence[float]) -> str:
    """``mean ± std`` (sample std; just the mean for one value).

    Examples:
        >>> mean_std([1.0, 2.0, 3.0])
        '2.0 ± 1.0'
        >>> mean_std([4.0])
        '4.0'
    """
    mean = statistics.fmean(values)
    if len(values) < 2:
        return f"{mean:.1f}"
    return f"{mean:.1f} ± {statistics.stdev(values):.1f}"


def summarize(results: Sequence[dict], metrics: Sequence[str]) -> dict[tuple[str, str], dict]:
    """Group results by (scenario, controller): per metric ``mean ± std`` and the seeds."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in results:
        groups.setdefault((r["scenario"], r["controller"]), []).append(r)
    out = {}
    for key, rows in groups.items():
        out[key] = {m: mean_std([float(r[m]) for r in rows]) for m in metrics}
        out[key]["seeds"] = sorted(int(r["seed"]) for r in rows)
        out[key]["wall_seconds"] = statistics.fmean(float(r["wall_seconds"]) for r in rows)
    return out

"""How well each fidelity metric ranks defenses by closed-loop ATT, over the cells of the result store.

Two kinds of cell (``mdrc_rl.runs.metric_ranking``):

- **closed loop**: the episodes of one (city, env, controller, attack, seed) with several
  defenses (the undefended one included); each episode record holds the fidelity of what its
  controller saw, so metric and ATT come from the same run.
- **replay**: the open-loop fidelity records (a clean recording replayed through an attack and a
  defense, ``studies/recovery_report.py``) joined to the closed-loop ATT, mean over seeds, of the
  same city, env, controller, attack and defense.

Records made before the control fidelity (``mdrc_rl/runs/fidelity.py``) hold MAE / RMSE / PSNR
(and some a phase bias) only. ``--replay`` computes the replays of the chosen cells again with
the new metrics and replaces their records (same config and code version, a superset of the
fields; the old fields are compared and any difference is printed).

Usage:
    python scripts/metric_vs_att.py                                    # rank what the store holds, write the page
    python scripts/metric_vs_att.py --replay --cities jinan_1 cologne8  # first add the new metrics to those replays
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
import warnings
from collections.abc import Mapping
from pathlib import Path

from mdrc_rl.runs.metric_ranking import (
    METRICS,
    CellKey,
    episode_cells,
    rank_against_att,
    replay_cells,
)
from mdrc_rl.runs.store import RecordWarning, ResultStore, canonical, file_sha256, read_record

#: The four attacks of issue 25, as the fidelity records configure them.
ATTACKS = {
    "gaussian 3.5": {"name": "gaussian", "scale": 3.5},
    "uniform 3.5": {"name": "uniform", "scale": 3.5},
    "MinQ 4.0": {"knows_defense": False, "method": "query", "name": "minq", "objective": "auto", "per_intersection": True,
                 "pgd_steps": 10, "queries": 32, "rounds": 4, "scale": 4.0},  # fmt: skip
    "50% mask": {"detector": None, "directions": ["W", "E"], "name": "sensor_failure"},
}
NEW_FIELDS = ("observed_agreement", "observed_pressure_bias_abs", "observed_channel_bias_abs")
#: The fields of the control fidelity (``runs/fidelity.py``), per role.
CONTROL_FIELDS = tuple(f"{role}_{name}" for role in ("observed", "received") for name in
                       ("channel_bias", "channel_bias_abs", "pressure_bias", "pressure_bias_abs", "pressure_order", "agreement"))


def with_control(old: Mapping | None, new: Mapping) -> dict:
    """A stored result with the control fidelity of ``new`` added, every value it held kept as it was.

    So the pages that print a stored record render byte for byte as before (a recomputed
    result also brings fields that newer code adds, such as ``masked_*``, and float noise).

    Examples:
        >>> with_control({"observed_mae": 1.0}, {"observed_mae": 1.0000001, "masked_mae": 2.0, "observed_agreement": {}})
        {'observed_mae': 1.0, 'observed_agreement': {}}
    """
    if old is None:
        return dict(new)
    return {**old, **{k: new[k] for k in CONTROL_FIELDS if k in new}}
OLD_FIELDS = ("observed_mae", "observed_rmse", "observed_psnr", "received_mae", "received_rmse", "received_psnr")


def read_kind(root: Path, kind: str) -> list[dict]:
    """Every valid record of ``kind`` under ``root`` (an invalid one is reported by the store and left out)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecordWarning)
        records = [read_record(path, kind) for path in sorted((root / kind).glob("*.json"))]
    return [r for r in records if r is not None]


def model_index(*folders: Path) -> dict[str, Path]:
    """sha256 -> a model file of these folders, so a replay finds a model whose recorded path is elsewhere."""
    return {file_sha256(p): p for folder in folders for p in sorted(folder.glob("*.pt"))}


def attack_name(attack: Mapping) -> str:
    return next((name for name, cfg in ATTACKS.items() if canonical(cfg) == canonical(attack)), canonical(attack))


def recompute_replays(store: ResultStore, fidelity: list[dict], episodes: list[dict], cities, attacks, models,
                      per_cell: int | None = None) -> int:  # fmt: skip
    """Replay again, with the control fidelity, the fidelity records of the replay cells of ``cities`` x ``attacks``
    (at most ``per_cell`` not yet recomputed of each cell)."""
    from mdrc_rl.collectors import load_training_data
    from mdrc_rl.collectors.recordings import recording
    from mdrc_rl.scenarios.load import scenario_label
    from mdrc_rl.studies.recovery_report import (
        FIDELITY,
        FIDELITY_CODE_VERSION,
        fidelity_run,
        shipped_learned_controllers,
    )

    wanted = {canonical(ATTACKS[a]) for a in attacks}
    joined = {id(result) for members in replay_cells(fidelity, episodes).values() for result, _ in members}
    todo = [r for r in fidelity if id(r["result"]) in joined and scenario_label(r["config"]["recording"]["scenario"]) in cities
            and canonical(r["config"]["attack"]) in wanted and not set(NEW_FIELDS) <= set(r["result"])]  # fmt: skip
    if per_cell is not None:  # the undefended and the shipped model first, then the rest by label and key
        cell_of = {id(result): key for key, members in replay_cells(fidelity, episodes).items() for result, _ in members}
        todo.sort(key=lambda r: (r["config"]["defense"]["name"] != "none", r["config"]["defense"].get("model") != "jinan_2",
                                 r["label"], r["key"]))  # fmt: skip
        taken: dict = {}
        kept = []
        for record in todo:
            cell = cell_of[id(record["result"])]
            taken[cell] = taken.get(cell, 0) + 1
            if taken[cell] <= per_cell:
                kept.append(record)
        todo = kept
    print(f"{len(todo)} replays to compute", file=sys.stderr)
    data, learned, done = {}, {}, 0
    for i, record in enumerate(todo):
        config = record["config"]
        rec, defense = config["recording"], dict(config["defense"])
        sha = defense.pop("checkpoint_sha256", None)
        if sha is not None and not re.fullmatch(r"[A-Za-z0-9_]+", str(defense.get("model", ""))):
            if sha not in models:
                print(f"skip {record['label']}: no model with sha256 {sha[:16]}", file=sys.stderr)
                continue
            defense["model"] = str(models[sha])
        city, which = scenario_label(rec["scenario"]), canonical(rec)
        if which not in data:  # a city may have several recordings (controllers, seeds)
            data[which] = load_training_data(recording(store, rec, progress=False, collect=False))
        if city not in learned:
            learned[city] = shipped_learned_controllers(city)
        start = time.perf_counter()
        result = fidelity_run(data[which], config["attack"], defense, seed=config.get("seed", 0), controllers=learned[city])
        moved = {k: (record["result"][k], result[k]) for k in OLD_FIELDS if k in record["result"]
                 and not math.isclose(record["result"][k], result[k], rel_tol=1e-9, abs_tol=1e-12)}  # fmt: skip
        if moved:
            print(f"  {record['label']}: stored values differ from the recomputed ones {moved}", file=sys.stderr)
        store.put(FIDELITY, config, with_control(record["result"], result), record["label"], FIDELITY_CODE_VERSION)
        done += 1
        print(f"[{i + 1}/{len(todo)}] {record['label']} {time.perf_counter() - start:.1f} s", file=sys.stderr)
    return done


#: The closed-loop defenses ``--closed-loop`` runs (defense group specs), beside no defense.
CLOSED_LOOP_DEFENSES = ("none", "mdrc_paper", "mdrc_paper:noise_std=estimate", "mdrc_paper:model=all_networks", "kalman")
CLOSED_LOOP_ATTACKS = ("gaussian:scale=3.5", "uniform:scale=3.5", "minq:scale=4.0", "mask_50")


def recompute_episodes(store: ResultStore, cities, seeds, controller: str = "advanced_max_pressure") -> int:
    """Run again (or for the first time) the closed-loop cells of ``cities``, so their records hold the control fidelity.

    A stored episode is replaced only by the same config's episode; its ATT is compared with the stored one.
    """
    from mdrc_rl.configs import option_from_spec
    from mdrc_rl.runs.grid import CODE_VERSION, KIND, episode_config, episode_label, run_config

    done = 0
    for city in cities:
        for attack in CLOSED_LOOP_ATTACKS:
            for defense in CLOSED_LOOP_DEFENSES:
                for seed in seeds:
                    cfg = episode_config(city, controller, seed, option_from_spec("attack", attack),
                                         option_from_spec("defense", defense))  # fmt: skip
                    old = store.get(KIND, cfg, CODE_VERSION)
                    if old is not None and set(NEW_FIELDS) <= set(old):
                        continue
                    start = time.perf_counter()
                    result = run_config(cfg)
                    if old is not None and not math.isclose(old["att"], result["att"], rel_tol=1e-9):
                        print(f"  {episode_label(cfg)}: stored ATT {old['att']} recomputed {result['att']}", file=sys.stderr)
                    store.put(KIND, cfg, with_control(old, result), episode_label(cfg), CODE_VERSION)
                    done += 1
                    print(f"{episode_label(cfg)} {time.perf_counter() - start:.1f} s", file=sys.stderr)
    return done


def _fmt(value: float, digits: int = 2) -> str:
    return "–" if value is None or math.isnan(value) else f"{value:+.{digits}f}"


def ranking_table(cells, title: str) -> list[str]:
    lines = [f"| metric ({title}) | cells | defenses | mean Kendall tau | mean Spearman rho | pairwise tau | cells with tau > 0 | pooled rho (ATT / cell mean) |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for metric in METRICS:
        r = rank_against_att(cells, metric)
        if not r.cells:
            lines.append(f"| {metric} | 0 | 0 | – | – | – | – | – |")
            continue
        lines.append(f"| {metric} | {r.cells} | {r.points} | {_fmt(r.kendall)} | {_fmt(r.spearman)} | {_fmt(r.pairwise)} | "
                     f"{r.positive:.0%} | {_fmt(r.pooled_spearman)} |")  # fmt: skip
    return lines


def split_table(cells, metrics, split, title: str) -> list[str]:
    """Mean within-cell Kendall tau per group of cells (``split(key)`` names the group) and metric, cells in brackets."""
    groups: dict[str, dict[CellKey, list]] = {}
    for key, members in cells.items():
        groups.setdefault(split(key), {})[key] = members
    lines = [f"| {title} | cells | " + " | ".join(metrics) + " |", "|---" * (len(metrics) + 2) + "|"]
    for name, group in sorted(groups.items()):
        rankings = [rank_against_att(group, m) for m in metrics]
        n = max(r.cells for r in rankings)
        if n:
            lines.append(f"| {name} | {n} | " + " | ".join(f"{_fmt(r.kendall)} ({r.cells})" for r in rankings) + " |")
    return lines


def cell_list(cells) -> list[str]:
    """A table of cells: city, controller, attack, how many defenses, seeds."""
    rows = []
    for key, members in sorted(cells.items()):
        seeds = key.detail.removeprefix("seeds ") if key.detail.startswith("seeds ") else json.loads(key.detail).get("seed")
        rows.append(f"| {key.scenario} | {key.controller} | {_attack_of(key)} | {len(members)} | {seeds} |")
    return ["| city | controller | attack | defenses | seeds |", "|---|---|---|---|---|", *rows]


def _attack_of(key: CellKey) -> str:
    return attack_name(json.loads(key.attack)) if key.attack.startswith("{") else key.attack


def scatter(cells, metrics, path: Path) -> Path:
    """Metric against ATT / cell mean, one panel per metric, one colour per cell."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mdrc_rl.studies.figures import save_figure

    fig, axes = plt.subplots(1, len(metrics), figsize=(4 * len(metrics), 3.6), squeeze=False)
    for ax, metric in zip(axes[0], metrics, strict=False):
        get = METRICS[metric][1]
        for key, members in cells.items():
            points = [(v, att) for result, att in members if (v := get(result, key.controller)) is not None]
            if len(points) < 3:
                continue
            mean = sum(a for _, a in points) / len(points)
            ax.scatter([v for v, _ in points], [a / mean for _, a in points], s=10, alpha=0.7)
        r = rank_against_att(cells, metric)
        ax.set_title(f"{metric}: tau {_fmt(r.kendall)} ({r.cells} cells)", fontsize=9)
        ax.set_xlabel(metric)
        ax.set_ylabel("ATT / cell mean")
    return save_figure(fig, path)


def _with_control(cells):
    """The cells' members measured with the control fidelity (cells with none left out)."""
    out = {k: [(r, a) for r, a in v if "observed_agreement" in r] for k, v in cells.items()}
    return {k: v for k, v in out.items() if v}


def _defended(cells):
    """The cells without their undefended member (cells left with fewer than 3 members drop out in the ranking)."""
    out = {k: [(r, a) for r, a in v if r.get("defense", "none") != "none"] for k, v in cells.items()}
    return {k: v for k, v in out.items() if v}


def verdict(cells, title: str) -> str:
    """One line: the metrics in order of their mean within-cell Kendall tau on ``cells``."""
    rankings = sorted((r for r in (rank_against_att(cells, m) for m in METRICS) if r.cells), key=lambda r: -r.kendall)
    return f"{title}: " + ", ".join(f"`{r.metric}` {_fmt(r.kendall)} ({r.cells} cells)" for r in rankings) + "."


def render(episode_c, replay_c, figure: Path, command: str) -> str:
    new = _with_control(replay_c)
    closed_new = _with_control(episode_c)
    lines = [
        "# Which fidelity metric predicts control?",
        "",
        f"Written by `{command}` from the records of `docs/results/store` (`scripts/metric_vs_att.py`).",
        "",
        "A **cell** is one (city, controller, attack, seeds) with several defenses, the undefended one included;",
        "a metric predicts control where, within a cell, the defense with the smaller error has the lower ATT.",
        "Every metric is oriented as an error (PSNR, pressure order and decision agreement negated), so a",
        "metric that ranks defenses like ATT has a **positive** correlation. Columns: the mean over cells of",
        "Kendall's tau-b and Spearman's rho between metric and ATT inside a cell; *pairwise tau*, over every",
        "pair of defenses of a cell pooled over cells, (concordant - discordant) / pairs; the share of cells",
        "with tau > 0; and Spearman's rho over all points pooled, ATT divided by its cell's mean ATT. A cell",
        "counts for a metric when at least 3 of its defenses have it.",
        "",
        "Metrics (of what the controller saw, against the clean state; `mdrc_rl/runs/fidelity.py`):",
        "",
        *[f"- `{name}`: {what}" for name, (what, _) in METRICS.items()],
        "",
        "Metrics in order of their mean within-cell Kendall tau (best first):",
        "",
        "- " + verdict(closed_new, "closed loop, episodes with the control fidelity"),
        "- " + verdict(_defended(closed_new), "the same, defenses only (the undefended run left out)"),
        "- " + verdict(new, "replays computed with the control fidelity"),
        "",
        "Two caveats. The replay's decision agreement is open loop: the recording's phases are those of the",
        "clean run, so Advanced-MaxPressure's keep rule is asked about phases the defended run may not have",
        "been in; and the recording is one light clean episode, so a state the defended loop never leaves",
        "(a jam that grows because a failed approach reads zero) is not in it: under the 50% mask the",
        "undefended replay can look close to clean while its closed loop is the worst of its cell (the mask",
        "row below). Closed-loop records measure the metric on the states the defended loop itself reached.",
        "And MAE / RMSE / PSNR differ from cell to cell mostly by the attack, which is why the pooled rho can",
        "be high where the within-cell tau is not.",
        "",
        "Records: the control fidelity is added to episode and fidelity results without a code-version bump",
        "(it changes no value an older record holds; `docs/results/store/README.md`). Older records lack it",
        "and count as not measured; `--replay` and `--closed-loop` computed the cells above again.",
        "",
        "## Closed loop: metric and ATT of the same episode",
        "",
        "Every attacked episode record of the store, grouped by (city, env, controller, attack, seed).",
        "Records made before the control fidelity hold MAE / RMSE / PSNR and, some, the phase bias only.",
        "",
        *ranking_table(episode_c, "closed loop"),
        "",
        "Per controller (mean within-cell Kendall tau, cells in brackets):",
        "",
        *split_table(episode_c, ["mae", "rmse", "-psnr", "|phase_bias|"], lambda k: k.controller, "controller"),
        "",
        f"The closed-loop cells whose episodes hold the control fidelity ({len(closed_new)} cells,",
        f"{sum(len(v) for v in closed_new.values())} episodes: `--closed-loop`), every metric on the same episodes:",
        "",
        *ranking_table(closed_new, "closed loop, with control fidelity"),
        "",
        "The same cells **without the undefended member**: which metric tells the better of two defenses",
        "(what selecting a recovery model needs; with the undefended run in a cell, every error metric",
        "ranks it last under noise, and the correlation partly measures that):",
        "",
        *ranking_table(_defended(closed_new), "closed loop, defenses only"),
        "",
        "Per attack, defenses only (mean within-cell Kendall tau, cells in brackets):",
        "",
        *split_table(_defended(closed_new), ["mae", "rmse", "pressure_bias", "1-agreement(own)", "|1-gain|",
                                             "|log spread|"], _attack_of, "attack"),
        "",
        *cell_list(closed_new),
        "",
        "## Replay fidelity against closed-loop ATT",
        "",
        "Open-loop replays of each city's clean Advanced-MaxPressure recording (seed 0) through an attack and",
        "a defense, joined to the mean closed-loop ATT (Advanced-MaxPressure, same attack and defense, seeds",
        "0-2). All replay cells, old metrics:",
        "",
        *ranking_table(replay_c, "replay, all"),
        "",
        f"The cells whose replays were computed again with the control fidelity ({len(new)} cells,",
        f"{sum(len(v) for v in new.values())} defenses), every metric on the same defenses:",
        "",
        *ranking_table(new, "replay, recomputed"),
        "",
        "Mean within-cell Kendall tau per attack (cells in brackets), recomputed replay cells:",
        "",
        *split_table(new, ["mae", "rmse", "channel_bias", "pressure_bias", "1-pressure_order", "1-agreement(own)",
                           "1-agreement(top1)"], _attack_of, "attack"),
        "",
        "Per city:",
        "",
        *split_table(new, ["mae", "rmse", "pressure_bias", "1-agreement(own)"], lambda k: k.scenario, "city"),
        "",
        f"![metric against ATT]({figure.name if figure.parent.name != 'figures' else 'figures/' + figure.name})",
        "",
        "Cells of the recomputed replays:",
        "",
        *cell_list(new),
        "",
    ]  # fmt: skip
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, default=Path("docs/results/store"))
    parser.add_argument("--models", type=Path, nargs="*", default=[Path("docs/results/models/recovery_model"),
                                                                  Path("mdrc_rl/diffusion/checkpoints")])  # fmt: skip
    parser.add_argument("--replay", action="store_true", help="compute the chosen replays again with the new metrics")
    parser.add_argument("--cities", nargs="*", default=["jinan_1", "cologne8"])
    parser.add_argument("--attacks", nargs="*", default=list(ATTACKS), choices=list(ATTACKS))
    parser.add_argument("--closed-loop", nargs="*", default=[], metavar="CITY",
                        help="run the closed-loop cells of these cities (Advanced-MaxPressure, the four attacks, "
                             f"defenses {', '.join(CLOSED_LOOP_DEFENSES)}) so their records hold the control fidelity")
    parser.add_argument("--per-cell", type=int, default=None, help="with --replay: at most this many replays per cell")
    parser.add_argument("--seeds", type=int, nargs="*", default=[0])
    parser.add_argument("--report", type=Path, default=Path("docs/results/fidelity_metrics.md"))
    parser.add_argument("--figure", type=Path, default=Path("docs/results/figures/fidelity_metrics.png"))
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)  # tiny controllers and a small denoiser: threads only contend on a shared machine
    if args.closed_loop:
        recompute_episodes(ResultStore(args.store), args.closed_loop, args.seeds)
    episodes, fidelity = read_kind(args.store, "episode"), read_kind(args.store, "fidelity")
    if args.replay:
        store = ResultStore(args.store)
        recompute_replays(store, fidelity, episodes, set(args.cities), args.attacks, model_index(*args.models), args.per_cell)
        fidelity = read_kind(args.store, "fidelity")
    episode_c, replay_c = episode_cells(episodes), replay_cells(fidelity, episodes)
    new = {k: [(r, a) for r, a in v if "observed_agreement" in r] for k, v in replay_c.items()}
    scatter(new, ["mae", "pressure_bias", "1-agreement(own)"], args.figure)
    command = "python scripts/metric_vs_att.py" + (" --replay --cities " + " ".join(args.cities) if args.replay else "")
    args.report.write_text(render(episode_c, replay_c, args.figure, command))
    print(args.report)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""How well a fidelity metric ranks defenses by closed-loop ATT.

A *cell* is one (city, env, controller, attack, seed set) with several defenses; each defense
has an ATT and fidelity metrics. A metric predicts control where, inside a cell, the defense
with the lower error has the lower ATT. Every metric is oriented as an error (larger =
worse: PSNR, pressure order and decision agreement are negated), so a metric that predicts
ATT has a positive rank correlation with it.

Examples:
    >>> cells = {CellKey("jinan_1", "advanced_max_pressure", "gaussian_3.5"): [({"observed_mae": 1.0}, 100.0), ({"observed_mae": 2.0}, 120.0), ({"observed_mae": 3.0}, 110.0)]}
    >>> r = rank_against_att(cells, "mae")
    >>> r.cells, r.points, round(r.kendall, 3), round(r.pairwise, 3)
    (1, 3, 0.333, 0.333)
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import NamedTuple


class CellKey(NamedTuple):
    """What the defenses of a cell share."""

    scenario: str
    controller: str
    attack: str
    detail: str = ""
    """The rest that must agree (seed or seeds, env settings), as text."""


#: A cell's members: (the fidelity result, the ATT) of each defense.
Cells = Mapping[CellKey, Sequence[tuple[Mapping, float]]]


def _field(name: str, sign: float = 1.0, absolute: bool = False) -> Callable[[Mapping, str], float | None]:
    def get(result: Mapping, controller: str) -> float | None:
        value = result.get(name)
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
            return None
        return sign * (abs(value) if absolute else value)

    return get


def _disagreement(controller: str | None = None) -> Callable[[Mapping, str], float | None]:
    """1 - the decision agreement of a named controller, or of the cell's own (``None``)."""

    def get(result: Mapping, cell_controller: str) -> float | None:
        share = (result.get("observed_agreement") or {}).get(controller or cell_controller)
        return None if share is None else 1.0 - share

    return get


def _per_feature(name: str, error: Callable[[float], float], positive: bool = False) -> Callable[[Mapping, str], float | None]:
    """The mean over features of ``error(value)`` of a per-feature list field (``observed_gain``, ``observed_spread``).

    A result without the field, or with a value that is not a finite number (and > 0 if
    ``positive``), counts as not measured.
    """

    def get(result: Mapping, controller: str) -> float | None:
        values = result.get(name)
        if not isinstance(values, (list, tuple)) or not values:
            return None
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and (v > 0 or not positive)
                   for v in values):  # fmt: skip
            return None
        return statistics.fmean(error(float(v)) for v in values)

    return get


#: Metric name -> (what it is, the error it reads from a result given the cell's controller).
METRICS: dict[str, tuple[str, Callable[[Mapping, str], float | None]]] = {
    "mae": ("MAE of what the controller saw", _field("observed_mae")),
    "rmse": ("RMSE", _field("observed_rmse")),
    "-psnr": ("PSNR, negated", _field("observed_psnr", -1.0)),
    "|phase_bias|": ("|mean signed error along the phase in force|", _field("observed_phase_bias", absolute=True)),
    "channel_bias": ("mean |signed bias| per channel and feature", _field("observed_channel_bias_abs")),
    "pressure_bias": ("mean |signed bias| of each phase's pressure", _field("observed_pressure_bias_abs")),
    "1-pressure_order": ("share of phase pairs ordered unlike the clean state", _field("observed_pressure_order", -1.0)),
    "1-agreement(own)": ("share of the cell's controller's decisions unlike on the clean state", _disagreement()),
    "1-agreement(AMP)": ("the same for Advanced-MaxPressure", _disagreement("advanced_max_pressure")),
    "1-agreement(top1)": ("the same for the top phase by pressure", _disagreement("pressure_top1")),
    "|1-gain|": ("|1 - cov(read, clean) / var(clean)|, mean over features: 0 when the true variation passes at its size",
                 _per_feature("observed_gain", lambda v: abs(1.0 - v))),
    "|log spread|": ("|log std(read) / std(clean)|, mean over features: 0 when what was read varies as much as the truth",
                     _per_feature("observed_spread", lambda v: abs(math.log(v)), positive=True)),
}


def _ranks(values: Sequence[float]) -> list[float]:
    """Average ranks (ties share the mean of their positions), 1-based."""
    order = sorted(range(len(values)), key=lambda i: values[i])
    ranks = [0.0] * len(values)
    i = 0
    while i < len(order):
        j = i
        while j + 1 < len(order) and values[order[j + 1]] == values[order[i]]:
            j += 1
        for k in range(i, j + 1):
            ranks[order[k]] = (i + j) / 2 + 1
        i = j + 1
    return ranks


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's rank correlation (average ranks for ties); NaN when either side is constant.

    Examples:
        >>> spearman([1, 2, 3, 4], [10, 20, 40, 30])
        0.8
    """
    if len(x) != len(y):
        raise ValueError(f"x has {len(x)} values and y {len(y)}: expected as many")
    if len(x) < 2:
        return math.nan
    rx, ry = _ranks(x), _ranks(y)
    if len(set(rx)) < 2 or len(set(ry)) < 2:
        return math.nan
    return statistics.correlation(rx, ry)


def _pair_signs(x: Sequence[float], y: Sequence[float]) -> tuple[int, int, int, int]:
    """(concordant, discordant, ties in x only, ties in y only) over all pairs."""
    con = dis = tx = ty = 0
    for i in range(len(x)):
        for j in range(i + 1, len(x)):
            dx, dy = x[i] - x[j], y[i] - y[j]
            if dx == 0 and dy == 0:
                continue
            if dx == 0:
                tx += 1
            elif dy == 0:
                ty += 1
            elif (dx > 0) == (dy > 0):
                con += 1
            else:
                dis += 1
    return con, dis, tx, ty


def kendall_tau(x: Sequence[float], y: Sequence[float]) -> float:
    """Kendall's tau-b; NaN when either side is constant.

    Examples:
        >>> kendall_tau([1, 2, 3], [1, 3, 2])
        0.3333333333333333
        >>> round(kendall_tau([1, 1, 2], [1, 2, 3]), 4)
        0.8165
    """
    if len(x) != len(y):
        raise ValueError(f"x has {len(x)} values and y {len(y)}: expected as many")
    con, dis, tx, ty = _pair_signs(x, y)
    denominator = math.sqrt((con + dis + tx) * (con + dis + ty))
    return (con - dis) / denominator if denominator else math.nan


class MetricRanking(NamedTuple):
    """How one metric ranks the defenses of the cells by ATT."""

    metric: str
    cells: int
    """Cells with at least ``min_members`` defenses measured by the metric."""
    points: int
    """Defenses (cell members) in those cells."""
    kendall: float
    """Mean over cells of Kendall's tau-b within the cell."""
    spearman: float
    """Mean over cells of Spearman's rho within the cell."""
    pairwise: float
    """Kendall-type tau over every pair of defenses of a cell, pooled over cells: (concordant - discordant) / pairs."""
    positive: float
    """Share of cells with a positive tau."""
    pooled_spearman: float
    """Spearman's rho over all points pooled, ATT divided by its cell's mean ATT."""


def rank_against_att(cells: Cells, metric: str, min_members: int = 3) -> MetricRanking:
    """Rank correlation of a metric (:data:`METRICS`) with ATT, within each cell and pooled.

    Args:
        cells: Cell key (its ``controller`` is the one of ``1-agreement(own)``) -> its
            members (fidelity result, ATT).
        metric: A name of :data:`METRICS`.
        min_members: A cell with fewer measured members is left out.

    Raises:
        ValueError: an unknown metric.
    """
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; expected one of {sorted(METRICS)}")
    get = METRICS[metric][1]
    taus, rhos, pooled_x, pooled_y = [], [], [], []
    con = dis = pairs = points = 0
    for key, members in cells.items():
        controller = getattr(key, "controller", "")
        measured = [(v, att) for result, att in members if (v := get(result, controller)) is not None]
        if len(measured) < min_members:
            continue
        x, y = [v for v, _ in measured], [att for _, att in measured]
        points += len(measured)
        tau, rho = kendall_tau(x, y), spearman(x, y)
        if not math.isnan(tau):
            taus.append(tau)
        if not math.isnan(rho):
            rhos.append(rho)
        c, d, tx, ty = _pair_signs(x, y)
        con, dis, pairs = con + c, dis + d, pairs + c + d + tx + ty
        mean_att = statistics.fmean(y)
        pooled_x += x
        pooled_y += [a / mean_att for a in y]
    n_cells = len(taus)

    def mean(values):
        return statistics.fmean(values) if values else math.nan

    return MetricRanking(metric, n_cells, points, mean(taus), mean(rhos), (con - dis) / pairs if pairs else math.nan,
                         sum(t > 0 for t in taus) / n_cells if n_cells else math.nan,
                         spearman(pooled_x, pooled_y) if len(pooled_x) > 1 else math.nan)  # fmt: skip


def _without_defense(config: Mapping) -> str:
    from mdrc_rl.runs.store import canonical, identity

    return canonical(identity({k: v for k, v in config.items() if k != "defense"}))


def episode_cells(records: Iterable[Mapping]) -> dict[CellKey, list[tuple[Mapping, float]]]:
    """Closed-loop cells of episode records: one per config without its defense (scenario, env, controller, attack, seed).

    Each member is one defense's episode, whose result holds the fidelity of what its
    controller saw: metric and ATT come from the same run. Only attacked episodes count; the
    undefended one is a member like any defense.

    Examples:
        >>> from mdrc_rl.runs.records import example_result
        >>> def rec(defense, att, mae):
        ...     result = example_result("episode", attack="gaussian_3.5", defense=defense, att=att, observed_mae=mae)
        ...     return {"config": {"seed": 0, "attack": {"name": "gaussian"}, "defense": {"name": defense}}, "result": result}
        >>> [(key.attack, len(members)) for key, members in episode_cells([rec("none", 9.0, 3.0), rec("mdrc", 5.0, 1.0)]).items()]
        [('gaussian_3.5', 2)]
    """
    out: dict[CellKey, list[tuple[Mapping, float]]] = {}
    for record in records:
        result, config = record["result"], record["config"]
        if result.get("attack", "none") == "none" or "observed_mae" not in result:
            continue
        key = CellKey(result["scenario"], result["controller"], result["attack"], _without_defense(config))
        out.setdefault(key, []).append((result, float(result["att"])))
    return out


def replay_cells(fidelity_records: Iterable[Mapping], episode_records: Iterable[Mapping]) -> dict[CellKey, list[tuple[Mapping, float]]]:
    """Cells joining open-loop replay fidelity to closed-loop ATT of the same city, controller, attack and defense.

    A replay of a clean recording (its scenario, env and controller) through an attack and a
    defense is matched to the closed-loop episodes with that scenario, env, controller, attack
    and defense; its ATT is their mean over seeds, and the cell's key holds the seeds, so only
    defenses measured on the same seeds are ranked together.

    Examples:
        >>> from mdrc_rl.runs.records import example_result
        >>> rec = {"scenario": {"name": "jinan_1"}, "env": {}, "controller": {"name": "amp"}}
        >>> fid = {"config": {"recording": rec, "attack": {"name": "g"}, "defense": {"name": "none"}}, "result": {"observed_mae": 3.0}}
        >>> ep = [{"config": {"scenario": {"name": "jinan_1"}, "env": {}, "controller": {"name": "amp"}, "attack": {"name": "g"},
        ...        "defense": {"name": "none"}, "seed": s}, "result": example_result("episode", att=a)} for s, a in ((0, 9.0), (1, 11.0))]
        >>> [(key.detail, members[0][1]) for key, members in replay_cells([fid], ep).items()]
        [('seeds 0,1', 10.0)]
    """
    from mdrc_rl.runs.store import canonical, identity
    from mdrc_rl.scenarios.load import scenario_label

    def match(config: Mapping) -> str:
        return canonical(identity({k: config.get(k) for k in ("scenario", "env", "controller", "attack", "defense")}))

    atts: dict[str, dict[int, float]] = {}
    for record in episode_records:
        atts.setdefault(match(record["config"]), {})[int(record["config"]["seed"])] = float(record["result"]["att"])
    out: dict[CellKey, list[tuple[Mapping, float]]] = {}
    for record in fidelity_records:
        config = record["config"]
        rec = config["recording"]
        found = atts.get(match({**{k: rec.get(k) for k in ("scenario", "env", "controller")},
                                "attack": config["attack"], "defense": config["defense"]}))  # fmt: skip
        if not found:
            continue
        seeds = sorted(found)
        scenario = scenario_label(rec["scenario"]["name"] if isinstance(rec["scenario"], Mapping) else rec["scenario"])
        key = CellKey(scenario, rec["controller"]["name"], canonical(config["attack"]), "seeds " + ",".join(map(str, seeds)))
        out.setdefault(key, []).append((record["result"], statistics.fmean(found[s] for s in seeds)))
    return out

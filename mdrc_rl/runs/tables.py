"""Plain-text and Markdown tables of episode metrics."""

from __future__ import annotations

from collections.abc import Sequence

#: (metric key, column header) of the standard table.
COLUMNS = (
    ("att", "ATT (s)"),
    ("att_bench", "ATT bench (s)"),
    ("sumo_duration_arrived", "SUMO dur. arrived (s)"),
    ("throughput", "throughput"),
    ("mean_waiting_vehicles", "waiting veh."),
    ("awt", "AWT (s)"),
    ("teleports", "teleports"),
)


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.1f}"
    return str(value)


def format_metrics_table(rows: Sequence[dict], markdown: bool = False) -> str:
    """A table with one row per result dict (scenario, controller, attack, defense, seed, metrics).

    The attack and defense are the labels of ``run_episode``'s result (``none`` when absent),
    so a printed ATT always says what it was measured under.

    Examples:
        >>> print(format_metrics_table([{"scenario": "s", "controller": "c", "attack": "gaussian_3.5",
        ...     "defense": "mdrc", "seed": 0, "att": 1.0, "att_bench": 0.5, "sumo_duration_arrived": 0.9,
        ...     "throughput": 3, "mean_waiting_vehicles": 0.0, "awt": 0.0, "teleports": 0}], markdown=True))
        | scenario | controller | attack | defense | seed | ATT (s) | ATT bench (s) | SUMO dur. arrived (s) | throughput | waiting veh. | AWT (s) | teleports |
        |---|---|---|---|---|---|---|---|---|---|---|---|
        | s | c | gaussian_3.5 | mdrc | 0 | 1.0 | 0.5 | 0.9 | 3 | 0.0 | 0.0 | 0 |
    """
    header = ["scenario", "controller", "attack", "defense", "seed"] + [h for _, h in COLUMNS]
    body = [
        [str(r.get("scenario")), str(r.get("controller")), str(r.get("attack", "none")), str(r.get("defense", "none")),
         str(r.get("seed"))]
        + [_fmt(r.get(k, "")) for k, _ in COLUMNS]
        for r in rows
    ]
    if markdown:
        return "\n".join(markdown_table(header, body))
    widths = [max(len(h), *(len(row[i]) for row in body)) for i, h in enumerate(header)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths, strict=True))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)) for row in body]
    return "\n".join(lines)


def table_row(cells: Sequence) -> str:
    """One Markdown table row: ``| a | b |`` (an empty cell is ``| |``).

    Examples:
        >>> table_row(["jinan_1", 3, ""])
        '| jinan_1 | 3 | |'
    """
    return "|" + "".join(f" {c} |" if str(c) != "" else " |" for c in cells)


def markdown_table(header: Sequence, rows: Sequence[Sequence]) -> list[str]:
    """The lines of a Markdown table: the header, the separator, a line per row of cells.

    Every report's tables are made here, so they share one format.

    Examples:
        >>> print("\\n".join(markdown_table(["attack", "ATT (s)"], [["gaussian 3.5", "316.5 ± 1.0"]])))
        | attack | ATT (s) |
        |---|---|
        | gaussian 3.5 | 316.5 ± 1.0 |
    """
    return [table_row(header), "|" + "---|" * len(header), *(table_row(r) for r in rows)]

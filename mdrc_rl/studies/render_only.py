"""Rendering a report from its records alone (``render_only``): refused when none is there, said when some are not.

A store that holds none of the records a report reads is another store, changed settings or
a grid not computed yet: a page of "–" cells would only hide that, so it is refused, saying
how many records are missing and the command that computes them. A page may show a few
cells that were never run (``hardening.md`` runs its costliest items on some seeds only and
says so in the cell); then the page is rendered and stderr says how many records it lacks.

Examples:
    >>> compute_command("mdrc attacks-report store=/tmp/s --render-only --quiet")
    'mdrc attacks-report store=/tmp/s --quiet'
"""

from __future__ import annotations

import sys
from collections.abc import Callable

from mdrc_rl.runs.store import ResultStore


def compute_command(command: str) -> str:
    """The command line as typed, less what makes it render only."""
    return " ".join(t for t in command.split() if t != "--render-only" and not t.lstrip("+").startswith("render_only="))


def require_records(command: str, *stores: ResultStore, ignore: tuple[str, ...] = ()) -> None:
    """``ValueError`` when a store holds none of the records the report asked it for; a warning when it lacks some.

    Kinds in ``ignore`` aside. Call it after the report has read what it shows and before
    anything is drawn or written.
    """
    lacking, absent_total, asked_total = [], 0, 0
    for store in stores:
        for kind, (absent, asked) in store.absent().items():
            if kind in ignore:
                continue
            absent_total, asked_total = absent_total + absent, asked_total + asked
            if absent:
                lacking.append(f"{absent} of {asked} {kind} records of {store.root}")
    if lacking and absent_total < asked_total:
        print(f"mdrc: warning: render_only: {absent_total} of the {asked_total} records this report reads are missing "
              f"({'; '.join(lacking)}); their cells show '–'. `{compute_command(command)}` computes them.", file=sys.stderr)
    elif lacking:
        raise ValueError(
            f"render_only: all {absent_total} of the records this report reads are missing "
            f"({'; '.join(lacking)}), so nothing was written; compute them with `{compute_command(command)}` "
            "or give store= a store that holds them"
        )


def run_then_render(run: Callable, render: Callable[..., str]) -> Callable[[ResultStore, object, str], str]:
    """A report over a result store and ``cfg.model_store``: ``run(cfg, store, model_store, compute=)`` (computing
    nothing when ``cfg.render_only``, and then refused by :func:`require_records` if its records are absent), then
    ``render(cfg, runs, command)``."""

    def report(store: ResultStore, cfg, command: str) -> str:
        model_store = ResultStore(cfg.model_store)
        runs = run(cfg, store, model_store, compute=not cfg.render_only)
        if cfg.render_only:
            require_records(command, store, model_store)
        return render(cfg, runs, command)

    return report

"""Learning curves of recovery trainings: a validation metric against gradient steps and against wall time.

Every denoiser trainer's history rows carry ``grad_steps`` (so far), ``seconds`` (training
wall time so far, validation excluded), ``train_loss`` and, on validation rounds, the
``val/...`` metrics (:mod:`mdrc_rl.trainers.convergence`). A run is given as its saved
model (the history is in its provenance), its training checkpoint (``training_state.pt``,
also while it runs) or the rows themselves.

Usage::

    python -m mdrc_rl.studies.learning_curves curves.png reptile=runs/meta/r/mdrc__r.pt \\
        pooled=runs/meta/p/training_state.pt single=runs/recovery/jinan_2/mdrc__jinan_2.pt

Examples:
    >>> rows = [{"grad_steps": 10, "seconds": 1.0, "val/recovered_mae": 2.0}, {"grad_steps": 20, "seconds": 2.0},
    ...         {"grad_steps": 30, "seconds": 3.0, "val/recovered_mae": 1.5}]
    >>> curve(rows, "val/recovered_mae")
    ([10, 30], [1.0, 3.0], [2.0, 1.5])
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from mdrc_rl.studies.figures import save_figure


def run_history(run) -> list[dict]:
    """The history rows of a run: a saved recovery model, a training checkpoint, or the rows."""
    if not isinstance(run, str | Path):
        return list(run)
    path = Path(run)
    from mdrc_rl.trainers.checkpointing import load_training_state

    try:
        return list(load_training_state(path)["history"])
    except ValueError:
        from mdrc_rl.diffusion.checkpoint import read_recovery

        return list(read_recovery(path)["extra"]["history"])


def curve(rows: Sequence[Mapping], metric: str) -> tuple[list[int], list[float], list[float]]:
    """Gradient steps, wall seconds and ``metric`` of the rows that have it."""
    kept = [r for r in rows if metric in r]
    return [int(r["grad_steps"]) for r in kept], [float(r["seconds"]) for r in kept], [float(r[metric]) for r in kept]


def learning_curves(runs: Mapping[str, object], out: str | Path, metric: str = "val/recovered_mae") -> Path:
    """One PNG of ``metric`` (lower is better) against gradient steps (left) and wall seconds (right), one line per run.

    Args:
        runs: Label -> a run (:func:`run_history`).
        out: The PNG to write.
        metric: A history key (``val/recovered_mae``, ``val/loss``, ``val/<city>/recovered_mae``, ``train_loss``).

    Raises:
        ValueError: a run has no row with ``metric``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for label, run in runs.items():
        steps, seconds, values = curve(run_history(run), metric)
        if not values:
            raise ValueError(f"run {label!r} has no {metric!r} in its history (trained without validation?)")
        best = min(range(len(values)), key=values.__getitem__)
        for ax, x in zip(axes, (steps, seconds), strict=True):
            (line,) = ax.plot(x, values, label=label, marker=".")
            ax.plot([x[best]], [values[best]], marker="*", markersize=12, color=line.get_color())
    axes[0].set_xlabel("gradient steps")
    axes[1].set_xlabel("training wall time (s)")
    axes[0].set_ylabel(metric + " (lower is better; * best)")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend()
    return save_figure(fig, out)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m mdrc_rl.studies.learning_curves OUT.png LABEL=RUN ... [--metric KEY]``."""
    args = list(sys.argv[1:] if argv is None else argv)
    metric = "val/recovered_mae"
    if "--metric" in args:
        i = args.index("--metric")
        metric = args[i + 1]
        del args[i : i + 2]
    if len(args) < 2 or not all("=" in a for a in args[1:]):
        print(main.__doc__, file=sys.stderr)
        return 2
    runs = dict(a.split("=", 1) for a in args[1:])
    print(learning_curves(runs, args[0], metric))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

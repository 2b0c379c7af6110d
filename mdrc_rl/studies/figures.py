"""Saving report figures: one place for the PNG settings."""

from __future__ import annotations

from pathlib import Path


def save_figure(fig, path: str | Path, dpi: int = 120) -> Path:
    """Lay out, write (creating the folder) and close a matplotlib figure; its path."""
    import matplotlib.pyplot as plt

    path = Path(path)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def figures_dir(cfg) -> Path:
    """Where a report's figures go: ``cfg.figures_dir``, or (None) ``figures/`` beside ``cfg.report``.

    Beside the report, so its links (relative to the report's folder) hold wherever it is
    written, and a report written elsewhere creates nothing in the current folder.

    Examples:
        >>> figures_dir({"figures_dir": None, "report": "/tmp/x/attacks.md"}).as_posix()
        '/tmp/x/figures'
    """
    chosen = cfg["figures_dir"]
    return Path(chosen) if chosen else Path(cfg["report"]).parent / "figures"

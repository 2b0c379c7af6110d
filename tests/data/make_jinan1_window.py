"""Regenerate ``jinan1_window.pt``: a short real window of clean jinan_1 observations.

The shipped-checkpoint tests (``tests/test_checkpoint_loading.py``) corrupt this window and
check that the shipped MDRC model (trained on jinan_2) recovers it. It was made with::

    .venv/bin/python tests/data/make_jinan1_window.py

which runs ``collect_trajectories("jinan_1", "advanced_max_pressure", seeds=(0,),
episode_seconds=1200)`` (one 1,200 s SUMO episode of 80 decisions of 15 s, 12
intersections) and keeps its second half, decisions 40-79 (600-1,200 s): the first ten
minutes start from an empty network and hold so few vehicles that "all zeros" is already a
good guess. Only plain tensors are kept, so the file loads with ``weights_only=True``:

- ``states`` (T, N, 12, F) float32: clean observations (features ``pressure``, ``running``),
- ``phases`` (T, N, 8) float32: the one-hot phase in force at each observation,
- ``valid`` (N, 12) bool: the channels that exist at each intersection,
- ``features``, ``scenario``, ``controller``, ``seed``, ``episode_seconds``, ``decisions``:
  provenance.
"""

from __future__ import annotations

from pathlib import Path

import torch

from mdrc_rl.collectors import collect_trajectories

OUT = Path(__file__).with_name("jinan1_window.pt")
EPISODE_SECONDS = 1200.0
#: The decisions kept (the second ten minutes).
WINDOW = slice(40, 80)


def make_window() -> dict:
    """Run the episode and return the fixture's content."""
    data = collect_trajectories(
        "jinan_1", "advanced_max_pressure", seeds=(0,), episode_seconds=EPISODE_SECONDS, progress=False
    )
    return {
        "states": data["states"][0, WINDOW].float().clone(),
        "phases": data["phases"][0, WINDOW].float().clone(),
        "valid": data["valid"].bool().clone(),
        "features": list(data["features"]),
        "scenario": data["scenario"],
        "controller": data["controller"],
        "seed": int(data["seeds"][0]),
        "episode_seconds": EPISODE_SECONDS,
        "decisions": [WINDOW.start, WINDOW.stop],
    }


if __name__ == "__main__":
    window = make_window()
    torch.save(window, OUT)
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes): states {tuple(window['states'].shape)}")

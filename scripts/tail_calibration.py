"""The blind estimate's upper quantiles on clean and noisy traffic: the evidence for ``quiet_tail=2.5``.

For each committed clean recording (Advanced-MaxPressure, seed 0, ``docs/results/store/trajectories``), noise of
each kind is added to every decision's state and each intersection's three estimates are taken against its
previous clean state, as blind MDRC takes them against its last recovered one: the median's
(:func:`~mdrc_rl.diffusion.noise_level.robust_noise_level`) and the 75th and 90th percentiles'
(:func:`~mdrc_rl.diffusion.noise_level.quantile_noise_levels`), each pooled as the root mean square over the last 4
decisions. The threshold is chosen on the networks no study evaluates the default on (cologne8 and the three
generated corpus networks); jinan_1, hangzhou_1 and grid4x4 are printed as held-out checks. Writes
``docs/results/tail_calibration.md``. Run:
    python scripts/tail_calibration.py
"""

from __future__ import annotations

import argparse
import platform

import torch

from mdrc_rl.collectors import load_training_data
from mdrc_rl.collectors.recordings import stored_recordings
from mdrc_rl.diffusion.noise_level import quantile_noise_levels, robust_noise_level
from mdrc_rl.io import write_text_atomic
from mdrc_rl.runs.store import ResultStore
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.transforms.defense_factory import BLIND_QUIET, BLIND_WINDOW

TAIL = 2.5
TUNING = ("cologne8", "corpus1000_000_grid", "corpus1000_001_spider", "corpus1000_002_rand")
LEVELS = (("clean", 0.0, "gaussian"), ("Gaussian 1.0", 1.0, "gaussian"), ("Gaussian 3.5", 3.5, "gaussian"),
          ("uniform 3.5", 3.5, "uniform"))  # fmt: skip
REPORT = "docs/results/tail_calibration.md"


def pooled_estimates(states: torch.Tensor, valid: torch.Tensor, scale: float, kind: str, g: torch.Generator) -> torch.Tensor:
    """(T - 1, N, 3): the median's, the 75th and the 90th percentile's estimates, pooled over ``BLIND_WINDOW``."""
    noise = torch.randn(states[1:].shape, generator=g) if kind == "gaussian" else torch.rand(states[1:].shape, generator=g) * 2 - 1
    obs = states[1:] + scale * noise
    est = torch.stack([torch.cat([robust_noise_level(obs[t], states[t], valid)[:, None],
                                  quantile_noise_levels(obs[t], states[t], valid)], -1) for t in range(obs.shape[0])])  # fmt: skip
    squares = est**2
    return torch.stack([squares[max(0, t - BLIND_WINDOW + 1) : t + 1].mean(0) for t in range(squares.shape[0])]).sqrt()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", default="docs/results/store")
    parser.add_argument("--report", default=REPORT)
    args = parser.parse_args(argv)
    rows, alarms = [], []
    for path in stored_recordings(ResultStore(args.store), "*__advanced_max_pressure__seeds0--*"):
        data = load_training_data(path)
        city = str(data["scenario"])
        states, valid = data["states"][0], data["valid"]
        g = torch.Generator().manual_seed(0)
        role = "tuning" if city in TUNING else "held out"
        fired = []
        for label, scale, kind in LEVELS:
            pooled = pooled_estimates(states, valid, scale, kind, g).reshape(-1, 3)
            q = torch.quantile(pooled, torch.tensor([0.01, 0.5, 0.99, 0.999]), dim=0)  # (4, 3)
            cells = [" / ".join(f"{float(x):.2f}" for x in q[:, j]) for j in range(3)]
            rows.append([city, role, label, *cells])
            quiet = pooled[:, 0] <= BLIND_QUIET
            tail = pooled[:, 1:].amax(-1) > TAIL
            fired.append(f"{100 * float((quiet & tail).float().mean()):.2f}% / {100 * float((~quiet | tail).float().mean()):.2f}%")
        alarms.append([city, role, *fired])
    lines = [
        "# The blind estimate's upper quantiles: choosing `quiet_tail`",
        "",
        "Made by: `python scripts/tail_calibration.py` (the committed clean recordings of `docs/results/store/trajectories`,",
        "Advanced-MaxPressure, seed 0; noise drawn with seed 0).",
        "",
        f"Percentiles 1 / 50 / 99 / 99.9 (sensor units) of the per-intersection estimates pooled over {BLIND_WINDOW} decisions:",
        "the median's (what `quiet` tests), the 75th percentile's and the 90th percentile's (what `quiet_tail` tests).",
        "The threshold is chosen on the `tuning` networks alone; `held out` are the networks the default is evaluated on.",
        "",
        *markdown_table(["city", "role", "traffic", "median", "75th percentile", "90th percentile"], rows),
        "",
        f"Share of intersection-decisions the tail test alone sends to the denoiser (quiet by the median at {BLIND_QUIET}, an upper",
        f"estimate above {TAIL}) / the share denoised with both tests:",
        "",
        *markdown_table(["city", "role", *[label for label, _, _ in LEVELS]], alarms),
        "",
        f"Machine: {platform.machine()}, Python {platform.python_version()}, torch {torch.__version__}.",
        "",
    ]
    write_text_atomic(args.report, "\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

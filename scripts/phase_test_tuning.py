"""The phase test's thresholds: its amplitude and t statistic under noise and under the phase-aware pattern.

On jinan_2 and cologne8 only (source cities; never an evaluation network), Advanced-MaxPressure, seed 0, through
the default with its phase test off (``mdrc:phase_test=0.0``): at every intersection-decision the recovery's own
residual (what it removed from the reading) is fitted as the phase test fits it
(:func:`mdrc_rl.transforms.phase_pattern.fit_phase_pattern`), and the quantiles of ``|a|`` and of its t statistic are
written to ``docs/results/phase_test_tuning.md``: under Gaussian, uniform and MinQ noise at 4.0 (what the test must
not take for a pattern) and under the phase-aware pattern at 4.0 (what it is for). Episodes are run here, not stored
(the residuals are not in a record). Run:
    python scripts/phase_test_tuning.py [--report docs/results/phase_test_tuning.md]
"""

from __future__ import annotations

import argparse
import platform
import sys

import torch

from mdrc_rl.configs.groups import DEPLOYED_MDRC
from mdrc_rl.io import write_text_atomic
from mdrc_rl.runs.episode import run_episode
from mdrc_rl.runs.tables import markdown_table
from mdrc_rl.transforms.phase_pattern import PATTERN_T, fit_phase_pattern
from mdrc_rl.transforms.recovery import MDRCRecovery

CITIES = ("jinan_2", "cologne8")
ATTACKS = {"Gaussian 4.0": "gaussian:scale=4.0", "uniform 4.0": "uniform:scale=4.0", "MinQ 4.0": "minq:scale=4.0",
           "phase-aware pattern 4.0": "phase_aware"}  # fmt: skip
DEFENSE = "mdrc:phase_test=0.0"
CONTROLLER = "advanced_max_pressure"
QUANTILES = (0.5, 0.9, 0.99, 0.999)
REPORT = "docs/results/phase_test_tuning.md"
#: The default's amplitude threshold (``DEPLOYED_MDRC["phase_test"]``).
THRESHOLD = float(DEPLOYED_MDRC["phase_test"])


def residual_statistics(city: str, attack: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``|a|`` and t of every intersection-decision of one episode, from the recovery's residual at each env step."""
    amplitudes, ts = [], []
    original = MDRCRecovery._recover_flat

    def recording(self, obs_f, hist_f, trusted_f, valid_f, phase_f, batch, update, grad, generator):
        out = original(self, obs_f, hist_f, trusted_f, valid_f, phase_f, batch, update, grad, generator)
        if update:  # the env step's recovery, not an attacker's query
            a, _, t = fit_phase_pattern((obs_f - out).detach(), trusted_f & valid_f)
            amplitudes.append(a.abs())
            ts.append(t)
        return out

    MDRCRecovery._recover_flat = recording
    try:
        run_episode(city, CONTROLLER, 0, attack=attack, defense=DEFENSE, progress=False)
    finally:
        MDRCRecovery._recover_flat = original
    return torch.cat(amplitudes), torch.cat(ts)


def _row(city: str, label: str, x: torch.Tensor, over: tuple[float, ...]) -> list[str]:
    q = torch.quantile(x, torch.tensor(QUANTILES, dtype=x.dtype))
    return [city, label, *(f"{float(v):.2f}" for v in q), f"{float(x.max()):.2f}",
            *(f"{100 * float((x > v).float().mean()):.1f}%" for v in over)]  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--report", default=REPORT)
    args = parser.parse_args(argv)
    amplitude_rows, t_rows = [], []
    for city in CITIES:
        for label, attack in ATTACKS.items():
            a, t = residual_statistics(city, attack)
            amplitude_rows.append(_row(city, label, a, (2.0, 3.0)))
            fires = (a > THRESHOLD) & (t > PATTERN_T)  # what the default's test does with these residuals
            t_rows.append([*_row(city, label, t, (4.0, PATTERN_T)), f"{100 * float(fires.float().mean()):.2f}%"])
            print(city, label, amplitude_rows[-1][2:], t_rows[-1][2:], flush=True)
    quantiles = [f"q{100 * q:g}" for q in QUANTILES]
    lines = [
        "# The phase test's thresholds",
        "",
        "Made by: `python scripts/phase_test_tuning.py`. jinan_2 and cologne8 (source cities only), Advanced-MaxPressure,",
        f"seed 0, through `{DEFENSE}` (the default with the test off): per intersection-decision, what the recovery removed",
        "from the reading fitted as the phase test fits it (`mdrc_rl/transforms/phase_pattern.py`: `a * s_p + c` over the",
        "trusted channels and both features, the phase that explains most). The test fires where `|a|` exceeds",
        f"`phase_test` (2.0 in the default) and t exceeds {PATTERN_T:g} (`PATTERN_T`). docs/hardening.md, \"The phase test\".",
        f"Machine: {platform.machine()}, Python {platform.python_version()}.",
        "",
        "## The amplitude, abs(a) (sensor units)",
        "",
        *markdown_table(["city", "attack", *quantiles, "max", "> 2.0", "> 3.0"], amplitude_rows),
        "",
        "## The t statistic",
        "",
        *markdown_table(["city", "attack", *quantiles, "max", "> 4", f"> {PATTERN_T:g}", f"fires (amplitude > {THRESHOLD:g} and t > {PATTERN_T:g})"],
                        t_rows),
        "",
    ]
    write_text_atomic(args.report, "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The phase and offset tests' thresholds: their amplitudes and t statistics under noise and under what they are for.

On jinan_2 and cologne8 only (source cities; never an evaluation network), Advanced-MaxPressure, seed 0, through
the default with both tests off (``DEFENSE``, session 25's default): at every intersection-decision the recovery's own
residual (what it removed from the reading) is fitted as the phase test fits it
(:func:`mdrc_rl.transforms.phase_pattern.fit_phase_pattern`), and the quantiles of ``|a|`` and of its t statistic are
written to ``docs/results/phase_test_tuning.md``: under Gaussian, uniform and MinQ noise at 4.0 (what the test must
not take for a pattern) and under the phase-aware pattern at 4.0 (what it is for). The same residuals are fitted for
the offset test's common offset per feature (:func:`mdrc_rl.transforms.phase_pattern.fit_offset`), with clean
traffic, the constant bias and the drift beside them. Episodes are run here (one process each, two at a time), not
stored (the residuals are not in a record). Run:
    python scripts/phase_test_tuning.py [--report docs/results/phase_test_tuning.md] [--workers 2]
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
from mdrc_rl.transforms.phase_pattern import OFFSET_T, PATTERN_T, fit_offset, fit_phase_pattern
from mdrc_rl.transforms.recovery import MDRCRecovery

CITIES = ("jinan_2", "cologne8")
ATTACKS = {"Gaussian 4.0": "gaussian:scale=4.0", "uniform 4.0": "uniform:scale=4.0", "MinQ 4.0": "minq:scale=4.0",
           "phase-aware pattern 4.0": "phase_aware"}  # fmt: skip
#: Run for the offset test only (the phase test's tables keep the attacks it was chosen on).
OFFSET_ATTACKS = {"clean": "none", "constant bias 4.0": "bias", "drift 4.0": "history_poison", "constant bias 1.0": "bias:scale=1.0",
                  "constant bias 0.5": "bias:scale=0.5"}  # fmt: skip
DEFENSE = "mdrc:phase_test=0.0,offset_test=0.0,phase_level=pooled,conservation_spread=false"
CONTROLLER = "advanced_max_pressure"
QUANTILES = (0.5, 0.9, 0.99, 0.999)
REPORT = "docs/results/phase_test_tuning.md"
#: The default's amplitude thresholds (``DEPLOYED_MDRC["phase_test"]``, ``DEPLOYED_MDRC["offset_test"]``).
THRESHOLD = float(DEPLOYED_MDRC["phase_test"])
OFFSET_THRESHOLD = float(DEPLOYED_MDRC["offset_test"])
#: The offset thresholds the table counts (the default's among them).
OFFSET_CANDIDATES = (0.25, 0.5, 1.0, 1.5)


def residual_statistics(city: str, attack: str) -> dict[str, torch.Tensor]:
    """``|a|`` and t of the phase fit, and the largest ``|c_f|`` and its t of the offset fit, of every
    intersection-decision of one episode, from the recovery's residual at each env step."""
    torch.set_num_threads(1)  # one episode per core
    rows = {"a": [], "t": [], "c": [], "t_c": []}
    original = MDRCRecovery._recover_flat

    def recording(self, obs_f, hist_f, trusted_f, valid_f, phase_f, batch, update, grad, generator):
        out = original(self, obs_f, hist_f, trusted_f, valid_f, phase_f, batch, update, grad, generator)
        if update:  # the env step's recovery, not an attacker's query
            residual, counted = (obs_f - out).detach(), trusted_f & valid_f
            a, phase, t = fit_phase_pattern(residual, counted)
            offset, t_offset = fit_offset(residual, counted, a, phase)
            largest = offset.abs().argmax(-1, keepdim=True)  # the feature whose offset is largest
            rows["a"].append(a.abs())
            rows["t"].append(t)
            rows["c"].append(offset.abs().gather(-1, largest).squeeze(-1))
            rows["t_c"].append(t_offset.gather(-1, largest).squeeze(-1))
        return out

    MDRCRecovery._recover_flat = recording
    try:
        run_episode(city, CONTROLLER, 0, attack=attack, defense=DEFENSE, progress=False)
    finally:
        MDRCRecovery._recover_flat = original
    return {k: torch.cat(v) for k, v in rows.items()}


def _task(job: tuple[str, str]) -> dict[str, list[float]]:
    """One episode in a worker: plain lists back (a tensor's shared memory dies with the worker)."""
    return {k: v.tolist() for k, v in residual_statistics(*job).items()}


def _row(city: str, label: str, x: torch.Tensor, over: tuple[float, ...]) -> list[str]:
    q = torch.quantile(x, torch.tensor(QUANTILES, dtype=x.dtype))
    return [city, label, *(f"{float(v):.2f}" for v in q), f"{float(x.max()):.2f}",
            *(f"{100 * float((x > v).float().mean()):.1f}%" for v in over)]  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--report", default=REPORT)
    parser.add_argument("--workers", type=int, default=2, help="episodes at once (one process each)")
    args = parser.parse_args(argv)
    from tqdm import tqdm

    from mdrc_rl.collectors.collect import worker_pool

    jobs = [(city, label, attack) for city in CITIES for label, attack in {**ATTACKS, **OFFSET_ATTACKS}.items()]
    with worker_pool(args.workers, tasks_per_worker=1) as pool:  # libsumo: one simulation per process
        results = list(tqdm(pool.map(_task, [(city, attack) for city, _, attack in jobs]), total=len(jobs), desc="episodes"))
    amplitude_rows, t_rows, offset_rows, offset_t_rows = [], [], [], []
    for (city, label, _), lists in zip(jobs, results, strict=True):
        x = {k: torch.tensor(v, dtype=torch.float64) for k, v in lists.items()}
        if label in ATTACKS:
            a, t = x["a"], x["t"]
            amplitude_rows.append(_row(city, label, a, (2.0, 3.0)))
            fires = (a > THRESHOLD) & (t > PATTERN_T)  # what the default's test does with these residuals
            t_rows.append([*_row(city, label, t, (4.0, PATTERN_T)), f"{100 * float(fires.float().mean()):.2f}%"])
        c, t_c = x["c"], x["t_c"]
        offset_rows.append(_row(city, label, c, OFFSET_CANDIDATES))
        fires = [f"{100 * float(((c > v) & (t_c > OFFSET_T)).float().mean()):.2f}%" for v in OFFSET_CANDIDATES]
        offset_t_rows.append([*_row(city, label, t_c, (4.0, OFFSET_T)), *fires])
    quantiles = [f"q{100 * q:g}" for q in QUANTILES]
    candidates = [f"fires at {v:g}" + (" (default)" if v == OFFSET_THRESHOLD else "") for v in OFFSET_CANDIDATES]
    lines = [
        "# The phase and offset tests' thresholds",
        "",
        "Made by: `python scripts/phase_test_tuning.py`. jinan_2 and cologne8 (source cities only), Advanced-MaxPressure,",
        f"seed 0, through `{DEFENSE}` (the default with both tests off): per intersection-decision, what the recovery removed",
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
        "## The offset test: the largest common offset of a feature, abs(c_f) (sensor units)",
        "",
        "The same fit's offset per feature (`fit_offset`: each feature's mean over the trusted channels less the",
        "pattern's share), the larger of the two features per intersection-decision. The test takes it out where it",
        f"exceeds `offset_test` ({OFFSET_THRESHOLD:g} in the default) and its t exceeds {OFFSET_T:g} (`OFFSET_T`). Clean",
        "traffic, and the constant bias at 1.0 and 0.5, are not denoised at all here (the blind estimate is quiet):",
        "nothing is removed, and there is nothing to fit.",
        "",
        *markdown_table(["city", "attack", *quantiles, "max", *(f"> {v:g}" for v in OFFSET_CANDIDATES)], offset_rows),
        "",
        "## The offset's t statistic",
        "",
        *markdown_table(["city", "attack", *quantiles, "max", "> 4", f"> {OFFSET_T:g}", *candidates], offset_t_rows),
        "",
    ]
    write_text_atomic(args.report, "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

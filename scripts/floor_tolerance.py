"""How far the conservation floor's bound is from the truth on the tuning cities: the evidence for ``floor=3.0``.

Per anchored approach and decision, the bound ``sum(running + pressure) >= road_count_old - road_fed`` (tolerance 0)
on the true (clean) state, and ``road_count_old - sum(running + queue)`` (the old vehicles the features miss: still
moving beyond 167 m). Measured on jinan_2 and cologne8 only (never on a test city): a clean hour under
Advanced-MaxPressure, and jinan_2 under the phase-aware pattern through the default (its congestion; the clean
state the attack hides is what is checked). With ``--sweep``, also ``evade``'s hold pattern on jinan_2
(Advanced-MPLight, seed 0) through the default at floor tolerances 1, 3 and 5. Prints a table; writes nothing. Run:
    python scripts/floor_tolerance.py [--sweep]
"""

from __future__ import annotations

import argparse
import sys

import torch

from mdrc_rl import keys
from mdrc_rl.configs.groups import DEFAULT_BEFORE_RANDOMIZED
from mdrc_rl.runs.episode import run_episode

FEATURES = ("pressure", "running", "queue")
#: The default's tolerance (``DEPLOYED_MDRC["floor"]``): where the true state is below the floor by more, the floor raises it.
TOLERANCE = 3.0
RUNS = (("jinan_2", "advanced_max_pressure", None), ("cologne8", "advanced_max_pressure", None),
        ("jinan_2", "advanced_max_pressure", "phase_aware"))  # fmt: skip


def _per_approach(x: torch.Tensor) -> torch.Tensor:
    return x.reshape(*x.shape[:-1], 4, 3).sum(-1)


def measure(city: str, controller: str, attack: str | None) -> dict:
    """The worst violation of the bound (tolerance 0) and the most old vehicles missed, on the clean state."""
    worst = {"violation": 0.0, "missed": 0.0, "checked": 0, "beyond": 0}

    def on_step(td):
        old, fed = td.get(keys.ROAD_COUNT_OLD, None), td.get(keys.ROAD_FED, None)
        if old is None or fed is None:
            return
        clean = td.get(keys.OBSERVATION_CLEAN, td.get(keys.OBSERVATION_RECEIVED, td.get(keys.OBSERVATION)))
        anchored = ~old.isnan()
        floor_sum = _per_approach(clean[..., 0] + clean[..., 1])
        held = _per_approach(clean[..., 1] + clean[..., 2])
        if not bool(anchored.any()):
            return
        worst["violation"] = max(worst["violation"], float(((old - fed) - floor_sum)[anchored].max()))
        worst["missed"] = max(worst["missed"], float((old - held)[anchored].max()))
        worst["checked"] += int(anchored.sum())
        worst["beyond"] += int((((old - fed) - floor_sum) > TOLERANCE)[anchored].sum())

    # the default reads the loops (road flows on); the env observes queue too, which the model does not (passed through)
    # the default as it was when the tolerance was chosen (before the tail test: its numbers in docs/hardening.md)
    result = run_episode(city, controller, seed=0, attack=attack, defense=f"{DEFAULT_BEFORE_RANDOMIZED},quiet_tail=0.0", features=FEATURES, on_step=on_step,
                         progress=False)  # fmt: skip
    return {**worst, "att": result["att"]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweep", action="store_true", help="also evade's hold pattern on jinan_2 at tolerances 1, 3, 5")
    args = parser.parse_args(argv)
    print(f"| city | controller | traffic | approach-decisions | bound violated by at most | beyond {TOLERANCE:g} | old vehicles missed at most |")
    print("|---|---|---|---|---|---|---|")
    for city, controller, attack in RUNS:
        m = measure(city, controller, attack)
        print(f"| {city} | {controller} | {attack or 'clean'} | {m['checked']} | {m['violation']:.2f} | {m['beyond']} | {m['missed']:.2f} |",
              flush=True)  # fmt: skip
    if args.sweep:
        for tolerance in (1.0, 3.0, 5.0):
            result = run_episode("jinan_2", "advanced_mplight", seed=0, attack="evade:method=hold", defense=f"{DEFAULT_BEFORE_RANDOMIZED},floor={tolerance}",
                                 progress=False)  # fmt: skip
            print(f"jinan_2 advanced_mplight evade:method=hold, floor={tolerance:g}: ATT {result['att']:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""What the conservation anchor knows and what it leaves an attacker, measured on clean episodes.

For each city, one clean episode (Advanced-MaxPressure, seed 0, road flows on) with the defense's
:class:`~mdrc_rl.transforms.conservation.RoadAnchor` in the loop, and per decision:

- how far the loops' count of each anchored approach is from the vehicles really on it (SUMO's
  ``on``): the anchor's error, what ``conservation``'s tolerance must cover;
- how many approaches are anchored (the others start at a border road: no entry loop);
- the false alarms of the silent-approach check (an approach reading 0 while the loops say
  ``busy`` vehicles have been on it ``age`` seconds), for a few ages and counts: the defaults were
  chosen on jinan_2 and cologne8 only;
- the inflation budget an attacker keeps on an anchored approach: the l-inf attack may add 4.0 to
  each of the 6 elements the box bounds (pressure and running of 3 channels: 24 vehicles); the box
  lets through only the loops' count + tolerance less what the clean reading already claims.

Run:
    python scripts/conservation_budget.py --out docs/results/conservation.md
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from torchrl.envs import TransformedEnv

from mdrc_rl import keys
from mdrc_rl.controllers import make_controller
from mdrc_rl.envs import TrafficSignalEnv
from mdrc_rl.io import write_text_atomic
from mdrc_rl.transforms.conservation import DEFAULT_AGE, DEFAULT_BUSY, RoadAnchor, bound_elements

FEATURES = ("pressure", "running")
BUDGET = 4.0
SELECTION = ("jinan_2", "cologne8")
REPORTED = ("jinan_1", "hangzhou_1")
AGES = (30.0, 45.0, 60.0)
BUSY = (1.0, 2.0, 3.0)


def measure(city: str, tolerance: float) -> dict:
    """One clean episode of ``city``: the anchor's error, the silent check's false alarms by (age, busy), the budget left."""
    env = TrafficSignalEnv(city, features=FEATURES, road_flows=True)
    try:
        policy = make_controller("advanced_max_pressure", env)
        in_loop = RoadAnchor()
        with torch.no_grad():
            td = TransformedEnv(env, in_loop).rollout(10_000, policy, break_when_any_done=True)
    finally:
        env.close()
    states = [td[0].exclude(keys.NEXT), *td[keys.NEXT].unbind(0)]
    anchors = [RoadAnchor(age) for age in AGES]  # replayed over the episode's loop counts, one per age
    elements = bound_elements(FEATURES)
    errors, rooms, alarms = [], [], {(a, b): 0 for a in AGES for b in BUSY}
    silent_total = anchored = total = 0
    for state in states:
        per_age = {age: anchor.recover(state.clone(), update=True)[keys.ROAD_COUNT_OLD] for age, anchor in zip(AGES, anchors, strict=True)}
        count = state[keys.ROAD_COUNT]
        ok = ~count.isnan()
        roads = state[keys.ROADS]
        feeds = roads["downstream"] >= 0
        truth = torch.zeros(count.numel()).index_add_(0, (roads["downstream"] * 4 + roads["approach"])[feeds], roads["on"][feeds].float()).reshape(count.shape)
        errors.append((count - truth)[ok].numpy())
        obs = state[keys.OBSERVATION]
        claim = obs[..., list(elements)].clamp(min=0).reshape(obs.shape[0], 4, -1).sum(-1)
        rooms.append((count + tolerance - claim).clamp(min=0)[ok].numpy())
        silent = (obs == 0).all(-1).reshape(obs.shape[0], 4, 3).all(-1)
        silent_total += int((silent & ok).sum())
        for age in AGES:
            for busy in BUSY:
                alarms[(age, busy)] += int((silent & (per_age[age] >= busy)).sum())
        anchored += int(ok.sum())
        total += int(state[keys.VALID].reshape(-1, 4, 3).any(-1).sum())  # approaches that exist
    errors, rooms = np.concatenate(errors), np.concatenate(rooms)
    full = 3 * len(elements) * BUDGET
    return {"city": city, "anchored": anchored / len(states), "approaches": total / len(states), "decisions": len(states),
            "error_min": float(errors.min()), "error_max": float(errors.max()), "error_share": float((errors != 0).mean()),
            "alarms": alarms, "silent": silent_total, "room_median": float(np.median(rooms)),
            "room_p90": float(np.percentile(rooms, 90)), "tamper": in_loop.stats["loop_tamper"], "budget_left": float(np.minimum(rooms, full).mean() / full), "full": full}  # fmt: skip


def render(rows: list[dict], tolerance: float, command: str) -> str:
    lines = ["# Vehicle conservation: what the loops know, and what they leave an attacker", "",
             f"Made by: `{command}` (this machine; one clean episode per city, Advanced-MaxPressure, seed 0,",
             "features pressure + running). The loops are those of `road_flows=True` (docs/sensing.md, \"Road flows\"),",
             "integrated by the defense's `RoadAnchor` (`mdrc_rl/transforms/conservation.py`).", "",
             "## The anchor's error and reach", "",
             "Loops' count minus the vehicles really on the approach (SUMO), over every anchored approach-decision.", "",
             "| city | anchored approaches | error min / max (vehicles) | share not exact | junction-balance alarms |",
             "|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['city']} | {r['anchored']:.0f} of {r['approaches']:.0f} | {r['error_min']:+.0f} / {r['error_max']:+.0f} "
                     f"| {r['error_share']:.1%} | {r['tamper']} |")  # fmt: skip
    lines += ["", "An approach is anchored when every road feeding it starts at a controlled intersection (whose exit",
              "is the road's entry loop); the others start at the border or behind an unsignalized junction and have",
              "no entry loop: the defense leaves them alone. The error is what no loop sees: trips that begin inside a",
              "road (cologne8 inserts some vehicles there), and SUMO's jam teleports. A trip that ends at a road's end",
              "(SUMO's default arrival position) crosses its stop-bar loop and is counted. The junction balance (what a",
              "junction's stop-bar loops let in less what its exits' entry loops count, never below 0 with untouched",
              "loops) raised no alarm on any clean hour: no road lost its anchor.", "",
              "## False alarms of the silent-approach check on clean traffic", "",
              "Approach-decisions where an anchored approach reads exactly 0 in every channel and feature while the loops",
              "say at least *busy* vehicles have been on it for *age* seconds (out of those that read all zero).",
              f"The defaults (age {DEFAULT_AGE:g} s, busy {DEFAULT_BUSY:g}) were chosen on {' and '.join(SELECTION)} only: the",
              "smallest age and count with no false alarm there. jinan_1 shares jinan_2's road network, so its row is",
              "not held-out evidence; hangzhou_1's is.", "",
              "| city | all-zero | " + " | ".join(f"age {a:g} s, busy {b:g}" for a in AGES for b in BUSY) + " |",
              "|---|---|" + "---|" * (len(AGES) * len(BUSY))]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['city']}{' (selection)' if r['city'] in SELECTION else ''} | {r['silent']} | "
                     + " | ".join(str(r["alarms"][(a, b)]) for a in AGES for b in BUSY) + " |")  # fmt: skip
    lines += ["", "## The inflation budget an attacker keeps", "",
              f"An l-inf attack of {BUDGET:g} may add {BUDGET:g} to each element the box bounds ({rows[0]['full']:.0f} vehicles per",
              f"approach: pressure and running of 3 channels). After the box (tolerance {tolerance:g}) it keeps, per anchored",
              "approach, the loops' count + tolerance less what the clean reading already claims.", "",
              "| city | room median | room 90th pct | share of the inflation budget left |", "|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['city']} | {r['room_median']:.1f} | {r['room_p90']:.1f} | {r['budget_left']:.0%} |")
    lines += ["", "The box bounds from above only: an attack that lowers readings (hides a queue) is not limited by it,",
              "and on an unanchored approach nothing is. The silent-approach check is the one lower bound: an approach",
              "read as empty while its loops hold old vehicles.", "",
              "## Tampering with the loops", "",
              "The anchor is an integral: an entry-loop count raised by d once raises the road's count by d for good.",
              "Alone, that trips the junction balance at the road's upstream junction (its exits counted more than its",
              "stop bars let in), and every road at that junction loses its anchor for the episode: the defense is then",
              "the hardened one without conservation there, never worse. To pass it the attacker must also raise a",
              "stop-bar count at that junction by d, which lowers that road's count by d: free only on a border road,",
              "which has no anchor. So d vehicles of inflation room on a road cost two loop counts, once, next to the",
              "border (tests/test_conservation.py builds both). The other direction is cheaper and is the anchor's open",
              "weakness: a stop-bar count raised by d lowers the road's count by d and raises the junction's balance,",
              "which has no upper check (trips that end at a stop line make it drift: by up to 13-20 vehicles an hour on",
              "these cities), so one tampered loop can make the box cut d true vehicles off an approach."]  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/results/conservation.md"))
    parser.add_argument("--cities", nargs="+", default=[*SELECTION, *REPORTED])
    parser.add_argument("--tolerance", type=float, default=2.0)
    args = parser.parse_args(argv)
    rows = [measure(city, args.tolerance) for city in args.cities]
    command = "python scripts/conservation_budget.py" + (f" --out {args.out}" if args.out != Path("docs/results/conservation.md") else "")
    write_text_atomic(args.out, render(rows, args.tolerance, command))
    print(args.out.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Signal plans, and the check every recommended phase passes before it reaches a signal controller.

A controller recommends a phase per intersection each cycle; a real controller only takes what its signal plan
allows. :class:`SignalPlan` holds, per intersection, the phases that exist there (a phase that gives green to no
existing movement is not in the plan) and the timing constraints: the shortest green, the longest green
(optional), and the clearance between two greens (yellow, then all-red). :class:`PlanGuard` keeps each
intersection's signal state across cycles (its phase, when its green began, whether it is clearing) and turns a
recommendation into a :class:`Decision` that never leaves the plan:

- a phase that does not exist at the intersection, or not a phase at all: the current phase is held
  (``not_in_plan``);
- during a clearance (yellow or all-red after a change): the phase being changed to (``in_clearance``); a change
  is never cut short and no green follows another without its clearance;
- a change before the current green has lasted ``min_green``: held (``min_green``);
- the current phase kept past ``max_green``: the next phase of the plan's order that exists there (``max_green``);
- otherwise the recommendation, a change starting its clearance of ``yellow + all_red`` seconds.

Examples:
    >>> plan = SignalPlan(phases=[[0, 1, 2, 3]], min_green=10.0, max_green=60.0, yellow=5.0)
    >>> guard = PlanGuard(plan, start=0.0)
    >>> guard.decide([1], now=5.0)[0].reason  # too soon after the first green
    'min_green'
    >>> d = guard.decide([1], now=15.0)[0]
    >>> d.phase, d.changed, d.clearance_until
    (1, True, 20.0)
    >>> guard.decide([2], now=18.0)[0].phase, guard.decide([2], now=18.0)[0].reason
    (1, 'in_clearance')
"""

from __future__ import annotations

import dataclasses
import json
import math
import operator
from collections.abc import Sequence
from pathlib import Path

#: Why a recommendation was not passed on as given (None: it was).
REASONS = ("not_in_plan", "in_clearance", "min_green", "max_green")


@dataclasses.dataclass(frozen=True)
class SignalPlan:
    """Phases and timing constraints of each intersection.

    Args:
        phases: Per intersection, the phase indices that exist there, in the plan's order (the order a forced
            change after ``max_green`` follows).
        min_green: Shortest green after a change (s).
        max_green: Longest a phase may be kept (s); None: no limit.
        yellow: Yellow after every change (s).
        all_red: All-red after the yellow (s).
        ids: Names of the intersections (the signals' ids); default ``0..N-1``.

    Raises:
        ValueError: an intersection with no phase, negative or repeated phases, timings that are not finite and
            non-negative, ``max_green`` below ``min_green``, or ``ids`` of another length or repeated.
    """

    phases: Sequence[Sequence[int]]
    min_green: float = 10.0
    max_green: float | None = None
    yellow: float = 5.0
    all_red: float = 0.0
    ids: Sequence[str] | None = None

    def __post_init__(self) -> None:
        phases = [tuple(int(p) for p in row) for row in self.phases]
        for i, row in enumerate(phases):
            if not row or len(set(row)) != len(row) or min(row) < 0:
                raise ValueError(f"intersection {i}: phases must be distinct indices >= 0, at least one; got {list(row)}")
        for name in ("min_green", "yellow", "all_red"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be a finite number of seconds >= 0, got {value!r}")
        if self.max_green is not None and not (math.isfinite(self.max_green) and self.max_green >= self.min_green):
            raise ValueError(f"max_green must be None or a finite number of seconds >= min_green ({self.min_green}), got {self.max_green!r}")
        ids = [str(i) for i in range(len(phases))] if self.ids is None else [str(i) for i in self.ids]
        if len(ids) != len(phases) or len(set(ids)) != len(ids):
            raise ValueError(f"ids must name each of the {len(phases)} intersections once, got {ids}")
        object.__setattr__(self, "phases", tuple(phases))
        object.__setattr__(self, "ids", tuple(ids))

    @property
    def clearance(self) -> float:
        """Seconds between two greens: yellow, then all-red."""
        return float(self.yellow) + float(self.all_red)

    @classmethod
    def from_env(cls, env, max_green: float | None = None) -> SignalPlan:
        """The plan of a :class:`~mdrc_rl.envs.TrafficSignalEnv`: its available phases per signal, its yellow, and
        the shortest green a change leaves (one decision interval less the yellow); ``max_green`` as given."""
        available = env.phase_available.bool().tolist()
        phases = [[p for p, ok in enumerate(row) if ok] for row in available]
        return cls(phases, min_green=float(env.decision_interval - env.yellow), max_green=max_green, yellow=float(env.yellow),
                   ids=list(env.tls_ids))  # fmt: skip

    def to_json(self) -> dict:
        return {"ids": list(self.ids), "phases": [list(p) for p in self.phases], "min_green": self.min_green,
                "max_green": self.max_green, "yellow": self.yellow, "all_red": self.all_red}  # fmt: skip

    @classmethod
    def from_file(cls, path: str | Path) -> SignalPlan:
        """A plan file (the JSON of :meth:`to_json`); ``ValueError`` naming the file when it is not one."""
        try:
            data = json.loads(Path(path).read_text())
            unknown = set(data) - {"ids", "phases", "min_green", "max_green", "yellow", "all_red"}
            if unknown:
                raise ValueError(f"unknown keys {sorted(unknown)}")
            return cls(**data)
        except (OSError, json.JSONDecodeError, TypeError, ValueError, AttributeError) as err:
            raise ValueError(f"{path} is not a signal plan ({err}); expected the JSON of SignalPlan.to_json") from err


@dataclasses.dataclass(frozen=True)
class Decision:
    """What one intersection is told: the phase, whether a change begins now, why the recommendation was not taken
    (None: it was; else one of :data:`REASONS`), and until when the intersection clears (yellow and all-red)."""

    phase: int
    changed: bool
    reason: str | None
    clearance_until: float


@dataclasses.dataclass
class _Signal:
    phase: int
    green_since: float  # when the current phase's green began (the end of its clearance)
    target: int | None = None  # the phase a clearance leads to
    clearance_until: float = -math.inf


def _phase_index(value) -> int | None:
    """A recommendation as a phase index (any integer type, numpy's too), or None for anything else."""
    if isinstance(value, bool):
        return None
    try:
        return operator.index(value)
    except TypeError:
        return None


class PlanGuard:
    """Each intersection's signal state across cycles, and the plan check of :mod:`mdrc_rl.serving.plan`.

    Args:
        plan: The signal plan.
        start: The time of the first green (s, the clock the recommendations come with).
        phases: The phase each intersection starts in (default: its plan's first).
    """

    def __init__(self, plan: SignalPlan, start: float = 0.0, phases: Sequence[int] | None = None) -> None:
        self.plan = plan
        first = [row[0] for row in plan.phases] if phases is None else [int(p) for p in phases]
        for i, p in enumerate(first):
            if p not in plan.phases[i]:
                raise ValueError(f"intersection {plan.ids[i]}: start phase {p} is not in its plan {list(plan.phases[i])}")
        self._signals = [_Signal(p, float(start)) for p in first]

    def current(self) -> list[int]:
        """The phase each intersection shows or is clearing to."""
        return [s.target if s.target is not None else s.phase for s in self._signals]

    def decide(self, recommended: Sequence, now: float) -> list[Decision]:
        """The decision per intersection for the controller's recommended phases at time ``now`` (s).

        Raises:
            ValueError: another number of recommendations than intersections, or a time that is not finite.
        """
        if len(recommended) != len(self._signals):
            raise ValueError(f"expected one recommended phase per intersection ({len(self._signals)}), got {len(recommended)}")
        if not math.isfinite(now):
            raise ValueError(f"now must be a finite time in seconds, got {now!r}")
        return [self._decide(i, r, float(now)) for i, r in enumerate(recommended)]

    def _decide(self, i: int, recommended, now: float) -> Decision:
        plan, s = self.plan, self._signals[i]
        if s.target is not None and now >= s.clearance_until:  # the clearance ended: the new green began
            s.phase, s.target = s.target, None
        if s.target is not None:
            return Decision(s.target, False, "in_clearance", s.clearance_until)
        allowed = plan.phases[i]
        wanted = _phase_index(recommended)
        green = now - s.green_since
        if wanted is None or wanted not in allowed:
            reason = "not_in_plan"
            wanted = s.phase
            if plan.max_green is None or green < plan.max_green:
                return Decision(s.phase, False, reason, s.clearance_until)
        else:
            reason = None
        if wanted == s.phase:
            if plan.max_green is not None and green >= plan.max_green and len(allowed) > 1:
                wanted, reason = allowed[(allowed.index(s.phase) + 1) % len(allowed)], "max_green"
            else:
                return Decision(s.phase, False, reason, s.clearance_until)
        elif green < plan.min_green:
            return Decision(s.phase, False, "min_green", s.clearance_until)
        s.target, s.clearance_until = wanted, now + plan.clearance
        s.green_since = s.clearance_until
        if plan.clearance == 0:
            s.phase, s.target = wanted, None
        return Decision(wanted, True, reason, s.clearance_until)

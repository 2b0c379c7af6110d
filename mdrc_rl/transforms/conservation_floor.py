"""``ConservationFloor``: a lower anchor from the loops, what each approach holds at least.

The conservation box (:class:`~mdrc_rl.transforms.conservation.ConservationBox`) bounds each
approach's counted vehicles from above. An attack that *deflates* approaches (the phase-aware
pattern's -4 on every lane the phase in force does not serve) is not bounded by it: with the
features ``pressure`` and ``running``, a lane may legitimately read ``running`` 0 (a queue) and a
negative ``pressure`` (its exit fuller than it). The loops give a floor all the same.

A vehicle that has been on its road for at least the anchor's ``age`` (the
:class:`~mdrc_rl.transforms.conservation.RoadAnchor`'s ``road_count_old``) is within 167 m of the
stop line or halted, so the approach's ``running`` plus its ``queue`` counts it: per approach,
``sum(running + queue) >= old``. ``pressure`` is the queue less the mean queue per lane of the road
each movement feeds, and that mean is at most the vehicles per lane the loops count on those roads
(``road_fed``), so ``sum(running + pressure) >= old - fed``. This stage projects each anchored
approach onto ``{sum >= old - fed - tolerance}`` after the recovery: the Euclidean projection onto a
half-space (every counted element of the approach raised by one common amount), capped at the trust
box's upper side when a radius is given (then the common amount is found by bisection). The truth
lies in the set while the loops and the age rule hold (``tolerance`` absorbs old vehicles still
moving beyond the 167 m), and the set is convex: the projection never moves a state further from the
truth. An attacker who wants to deflate an approach now has to lower its loops' count too, at both
ends of the road and consistently over time (docs/hardening.md, "A lower anchor").

On clean hours of jinan_2 and cologne8 the floor with no tolerance exceeds the true sum by at most
1.67 vehicles, so the default's 3 never raises a clean state there; under the phase-aware pattern's
congestion on jinan_2, 4 of 8,160 approach-decisions are below it by up to 1 more
(``scripts/floor_tolerance.py``). Where the features count every vehicle (``count``) the floor is
``old`` itself.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from mdrc_rl import keys
    >>> floor = ConservationFloor(("pressure", "running"), tolerance=1.0)
    >>> obs = torch.zeros(1, 12, 2); obs[0, :3] = -2.0  # W deflated: 6 elements at -2, a sum of -12
    >>> old, fed = torch.tensor([[9.0, 0.0, 0.0, 0.0]]), torch.tensor([[2.0, 0.0, 0.0, float("nan")]])
    >>> td = TensorDict({keys.OBSERVATION: obs, keys.ROAD_COUNT_OLD: old, keys.ROAD_FED: fed}, [])
    >>> out = floor(td)[keys.OBSERVATION]
    >>> round(float(out[0, :3].sum()), 4), out[0, 0].tolist()  # raised to 9 - 2 - 1 = 6, one common amount
    (6.0, [1.0, 1.0])
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from mdrc_rl import keys
from mdrc_rl.layout import TURNS
from mdrc_rl.transforms.conservation import N_APPROACHES
from mdrc_rl.transforms.state_transform import StatefulStateTransform, valid_of
from mdrc_rl.transforms.trust import trust_centre

#: The features a floor reads, tried in this order: ``count`` alone (it counts every vehicle), else ``running`` with
#: ``queue`` (halting vehicles), else ``running`` with ``pressure`` (the queue less what the fed roads may hold).
FLOOR_KINDS = ("count", "queue", "pressure")
#: The bisection steps of the capped projection (the common raise, to 2^-24 of the shortfall).
_BISECTIONS = 24


def floor_elements(features) -> tuple[tuple[int, ...], str]:
    """The indices of the features a floor sums per approach, and which kind of floor they give.

    Examples:
        >>> floor_elements(("pressure", "running")), floor_elements(("queue", "running", "count"))
        (((1, 0), 'pressure'), ((2,), 'count'))

    Raises:
        ValueError: neither ``count`` nor ``running`` with ``queue`` or ``pressure`` is observed.
    """
    features = tuple(features)
    if "count" in features:
        return (features.index("count"),), "count"
    for kind in ("queue", "pressure"):
        if "running" in features and kind in features:
            return (features.index("running"), features.index(kind)), kind
    raise ValueError(f"a conservation floor needs count, or running with queue or pressure, among the features, got {list(features)}")


def raise_to_sum(values: torch.Tensor, bound: torch.Tensor, free: torch.Tensor, cap: torch.Tensor | None = None) -> torch.Tensor:
    """Each row of ``values`` projected onto ``{z: sum(z) >= bound}``, only its ``free`` entries moved, each at most ``cap``.

    The projection raises the free entries by one common amount (the Euclidean projection onto the
    half-space); with a cap, an entry stops at its cap and the others take the rest, and a row that
    cannot reach the bound ends with every free entry at its cap. A row whose bound is NaN, or
    already met, is returned as it is.

    Args:
        values: (..., M).
        bound: (...).
        free: (..., M) bool.
        cap: (..., M) or None.

    Examples:
        >>> v = torch.tensor([[0.0, 0.0, 5.0]])
        >>> raise_to_sum(v, torch.tensor([8.0]), torch.tensor([[True, True, True]])).tolist()
        [[1.0, 1.0, 6.0]]
        >>> capped = raise_to_sum(v, torch.tensor([8.0]), torch.ones(1, 3, dtype=torch.bool), cap=torch.tensor([[0.5, 9.0, 9.0]]))
        >>> [round(x, 4) for x in capped[0].tolist()]
        [0.5, 1.25, 6.25]
    """
    short = bound - values.sum(-1)
    need = short > 0  # NaN: False
    if not bool(need.any()):
        return values
    n = free.sum(-1).clamp(min=1).to(values.dtype)
    if cap is None:
        raised = values + torch.where(free, (short / n).unsqueeze(-1), torch.zeros_like(values))
        return torch.where(need.unsqueeze(-1), raised, values)
    cap = torch.where(free, torch.maximum(cap, values), values)
    lo, hi = torch.zeros_like(short), torch.nan_to_num(short, nan=0.0).clamp(min=0.0)
    target = torch.nan_to_num(bound, nan=0.0)
    for _ in range(_BISECTIONS):
        mid = (lo + hi) / 2
        total = torch.minimum(values + mid.unsqueeze(-1), cap).sum(-1)
        enough = total >= target
        lo, hi = torch.where(enough, lo, mid), torch.where(enough, mid, hi)
    raised = torch.where(free, torch.minimum(values + hi.unsqueeze(-1), cap), values)
    return torch.where(need.unsqueeze(-1), raised, values)


class ConservationFloor(StatefulStateTransform):
    """Raises each anchored approach's counted sum to at least the loops' floor less ``tolerance`` (module docstring).

    Args:
        features: The observation's feature names (:func:`floor_elements`).
        tolerance: Vehicles (>= 0) the floor is lowered by: old vehicles the features may miss.
        radius: The trust box's radius (sensor units): no element is raised beyond its reading plus it. 0: no cap.

    Raises:
        ValueError: a negative tolerance or radius, or features no floor can be read from.
    """

    reads = (keys.OBSERVATION, keys.OBSERVATION_RECEIVED, keys.TRUST_CENTRE, keys.VALID, keys.ROAD_COUNT_OLD, keys.ROAD_FED)
    writes = (keys.OBSERVATION,)

    def __init__(self, features, tolerance: float, radius: float = 0.0) -> None:
        super().__init__()
        for name, value in (("tolerance", tolerance), ("radius", radius)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
                raise ValueError(f"{name} must be a number >= 0, got {value!r}")
        self.features, self.tolerance, self.radius = tuple(features), float(tolerance), float(radius)
        self.elements, self.kind = floor_elements(self.features)
        self.stats = {"floor_raised": 0}
        self.differentiable = False
        self.query_generator: torch.Generator | None = None

    def bound(self, td: TensorDictBase) -> torch.Tensor:
        """(…, N, 4): the floor of each approach's counted sum, tolerance included (NaN: unanchored)."""
        old = td.get(keys.ROAD_COUNT_OLD, None)
        if old is None:
            raise KeyError(f"{type(self).__name__} needs {keys.ROAD_COUNT_OLD}: put a RoadAnchor in front (MDRCDefense builds the chain)")
        bound = old - self.tolerance
        if self.kind == "pressure":
            fed = td.get(keys.ROAD_FED, None)
            if fed is None:
                raise KeyError(f"{type(self).__name__} on pressure needs {keys.ROAD_FED}: the env's road flows must carry "
                               "feeders and lanes (TrafficSignalEnv with road_flows=True)")  # fmt: skip
            bound = bound - fed
        return bound

    def rows(self, x: torch.Tensor) -> torch.Tensor:
        """(…, N, 4, 3 * E): each approach's counted elements."""
        counted = x.index_select(-1, torch.tensor(self.elements, device=x.device))
        return counted.reshape(*x.shape[:-2], N_APPROACHES, len(TURNS) * len(self.elements))

    def recover(self, td: TensorDictBase, update: bool) -> TensorDictBase:
        out = td.get(keys.OBSERVATION)
        bound = self.bound(td).to(out.dtype)
        valid = valid_of(td, out[..., 0])
        free = valid.unsqueeze(-1).expand(*valid.shape, len(self.elements))
        free = free.reshape(*valid.shape[:-1], N_APPROACHES, len(TURNS) * len(self.elements))
        rows = self.rows(out)
        cap = None
        if self.radius:
            reading = trust_centre(td)  # the reading unless the phase test moved the box
            cap = None if reading is None else self.rows(reading.to(out.dtype)) + self.radius
        source = rows.detach() if self.differentiable else rows
        raised = raise_to_sum(source, bound.expand(rows.shape[:-1]), free.expand(rows.shape), None if cap is None else cap.expand(rows.shape))
        if self.differentiable and not update:  # straight-through, like every clamp an attacker differentiates
            raised = rows + (raised - rows).detach()
        if update:
            self.stats["floor_raised"] += int((raised != rows).any(-1).sum())
        index = torch.tensor(self.elements, device=out.device)
        lifted = out.clone()
        lifted[..., index] = raised.reshape(*out.shape[:-1], len(self.elements))
        return td.set(keys.OBSERVATION, lifted)

    def __repr__(self) -> str:
        cap = "" if not self.radius else f", radius={self.radius}"
        return f"ConservationFloor(tolerance={self.tolerance}, kind={self.kind!r}{cap})"

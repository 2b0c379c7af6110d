"""Vehicle conservation as an anchor for the defense: what the loops at both ends of a road say it holds.

The env's road flows (``road_flows=True``, :mod:`mdrc_rl.envs.flows`) are the counts of two
detectors per road, separate from the lane sensors the controller's features come from: an
entry loop at the road's upstream end and a stop-bar loop at its downstream end. Over a road,
what entered minus what left is the change in what it holds, so the loops integrate to the
vehicles on it, a number an attacker cannot move by perturbing the lane sensors: it has to
perturb both loops, consistently, across time. Three stages of
:class:`~mdrc_rl.transforms.MDRCDefense` (``conservation: tolerance``) use it:

- :class:`RoadAnchor`: integrates each road's loops (``on += entered - left``, a trip ending at
  the road's end, SUMO's default arrival position, crosses the stop-bar loop and counts as
  left) and writes, per approach, the vehicles on it (``("agents", "road_count")``) and how
  many of them have been there at least ``age`` seconds (``road_count_old``: the vehicles on
  the road ``age`` ago less every vehicle that has left since). A road whose upstream end is
  not a controlled intersection (a border road, or one behind an unsignalized junction) has no
  entry loop here: its approach is not anchored (NaN) and the other stages leave it alone.
- :class:`SilentApproachCheck`: an anchored approach reading exactly 0 in every channel and
  feature while the loops say at least ``busy`` vehicles have been on it for ``age`` seconds
  (long enough to reach the stop line's 167 m or to halt) is a sensor failure: all its
  channels are untrusted and inpainted. This is the check a missed failure cannot pass.
- :class:`SilentCrossingCheck` (``silent_window``): the same for every approach, border ones
  included, from the stop-bar loops alone: all zero for ``window`` decisions while ``crossed``
  vehicles crossed its stop bars is a failed sensor (a missed failure on a border approach).
- :class:`ConservationBox`: after the recovery, each anchored approach's vehicles as the
  features count them (per channel, the positive parts of ``running`` and of one halting
  feature: ``queue``, else ``pressure``, else ``raw_pressure``; or ``count`` alone) are cut to
  the loops' count plus ``tolerance``, by the Euclidean projection onto that set. The truth
  lies in it (``running + queue <= count`` on every lane, and the pressures are at most the
  queues), and the set is convex, so the projection never moves a state further from the
  truth, whatever the recovery or the attacker did (while the loops' count errs by at most
  ``tolerance``).

The loops' count is exact but for vehicles no loop sees: trips starting or ending inside a
road (a parking place) and SUMO's jam teleports. Measured over a clean hour
(``docs/results/conservation.md``): within 2 vehicles of the truth on every anchored approach of
jinan_1, jinan_2, hangzhou_1 and cologne8. Each junction's balance guards the loops themselves
(:data:`JUNCTION_SLACK`): one tampered entry count trips it, and the roads there lose their anchor.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from mdrc_rl import keys
    >>> box = ConservationBox(("pressure", "running"), tolerance=1.0)
    >>> obs = torch.zeros(1, 12, 2); obs[0, 0] = torch.tensor([4.0, 3.0]); obs[0, 1, 0] = -2.0
    >>> count = torch.tensor([[2.0, float("nan"), 0.0, 0.0]])
    >>> out = box(TensorDict({keys.OBSERVATION: obs, keys.ROAD_COUNT: count}, []))[keys.OBSERVATION]
    >>> out[0, :3].tolist()  # 7 vehicles claimed on W, 2 + 1 allowed: both positive parts lowered by 2
    [[2.0, 1.0], [-2.0, 0.0], [0.0, 0.0]]
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded

from mdrc_rl import keys
from mdrc_rl.layout import APPROACHES, TURNS
from mdrc_rl.transforms.state_transform import StatefulStateTransform, fits, sensed, valid_of
from mdrc_rl.transforms.trust import mask_spec

#: The features whose positive parts bound the vehicles of a channel, tried in this order:
#: ``count`` alone, else ``running`` plus the first halting feature present.
HALTING = ("queue", "pressure", "raw_pressure")
#: Defaults chosen on clean hours of jinan_2 and cologne8 (Advanced-MaxPressure; never on the
#: test cities): vehicles on a road for 60 s are within 167 m of the stop line or halted, and no
#: approach of those two reads all zero while 3 such vehicles are on it (docs/results/conservation.md).
DEFAULT_AGE, DEFAULT_BUSY = 60.0, 3.0
#: :class:`SilentCrossingCheck`'s: chosen on clean hours of jinan_2 and cologne8 (Advanced-MaxPressure, seed 0; never on
#: the test cities). All zero for 6 decisions while 8 vehicles crossed the stop bars: 0 false alarms on jinan_2, 2
#: approach-decisions of 7,712 on cologne8 (whose lanes some movements bypass); 4 decisions and 8 vehicles: 0 and 3.
DEFAULT_SILENT_WINDOW, DEFAULT_SILENT_CROSSED = 6, 8.0  # scripts/silent_crossing_tuning.py
N_APPROACHES = len(APPROACHES)
#: A junction whose stop-bar loops have let in fewer vehicles than its exits' entry loops counted, by more than
#: this, has a tampered (or broken) loop: every road at it is left unanchored for the rest of the episode. On
#: clean hours of jinan_1, jinan_2, hangzhou_1 and cologne8 that difference never goes below 0.
JUNCTION_SLACK = 1.0


def _static(relation: torch.Tensor) -> torch.Tensor:
    """A road relation (…, R) as (R,): it is the same in every row."""
    return relation.reshape(-1, relation.shape[-1])[0]


def bound_elements(features) -> tuple[int, ...]:
    """Indices of the features whose positive parts, summed per channel, are at most its vehicles.

    Examples:
        >>> bound_elements(("pressure", "running")), bound_elements(("queue", "count"))
        ((1, 0), (1,))

    Raises:
        ValueError: none of count, running, queue, pressure, raw_pressure is observed.
    """
    features = tuple(features)
    if "count" in features:
        return (features.index("count"),)
    chosen = [features.index("running")] if "running" in features else []
    halting = next((f for f in HALTING if f in features), None)
    chosen += [] if halting is None else [features.index(halting)]
    if not chosen:
        raise ValueError(f"conservation needs one of count, running, {', '.join(HALTING)} among the features, got {list(features)}")
    return tuple(chosen)


def _per_channel(per_approach: torch.Tensor) -> torch.Tensor:
    """(..., N, 4) -> (..., N, 12): each approach's value on its three channels."""
    return per_approach.repeat_interleave(len(TURNS), dim=-1)


class RoadAnchor(StatefulStateTransform):
    """Integrates the loops of every road into the vehicles on each approach (``road_count``, ``road_count_old``).

    The network is taken to start empty, as every bundled scenario does (SUMO inserts every
    vehicle after the start). A direct call (an attacker's query, a replay sample) applies the
    TensorDict's interval to the episode's state without advancing it; with no episode state
    (outside an env) it integrates from an empty network.

    Args:
        age: Seconds a vehicle must have been on the road to count as old (> 0).
        decision_interval: Seconds per decision (the loops' counting interval).

    Raises:
        KeyError: the TensorDict has no road flows (the env needs ``road_flows=True``).
    """

    reads = (keys.OBSERVATION, keys.ROAD_ENTERED, keys.ROAD_LEFT, keys.ROAD_ARRIVED, keys.ROAD_UPSTREAM,
             keys.ROAD_DOWNSTREAM, keys.ROAD_APPROACH, keys.ROAD_FEEDERS, keys.ROAD_LANES)  # fmt: skip
    writes = (keys.ROAD_COUNT, keys.ROAD_COUNT_OLD, keys.ROAD_FED)

    def __init__(self, age: float = DEFAULT_AGE, decision_interval: float = 15.0) -> None:
        super().__init__()
        if isinstance(age, bool) or not isinstance(age, (int, float)) or not age > 0:
            raise ValueError(f"age must be a number of seconds > 0, got {age!r}")
        self.age = float(age)
        self.lag = max(1, math.ceil(self.age / float(decision_interval)))
        self.stats = {"loop_tamper": 0}

    def recover(self, td: TensorDictBase, update: bool) -> TensorDictBase:
        roads = td.get(keys.ROADS, None)
        if roads is None:
            raise KeyError(f"{type(self).__name__} needs the road flows ({keys.ROADS!r}): make the env with road_flows=True")
        entered, left, arrived = (td.get(k).to(torch.float32) for k in (keys.ROAD_ENTERED, keys.ROAD_LEFT, keys.ROAD_ARRIVED))
        crossed = left + arrived  # what the stop-bar loop counts
        observation = td.get(keys.OBSERVATION)
        n_agents = observation.shape[-3]
        up, down, approach = (_static(td.get(k)) for k in (keys.ROAD_UPSTREAM, keys.ROAD_DOWNSTREAM, keys.ROAD_APPROACH))
        state = self._episode
        if state is None or not fits(state["suspect"].shape, entered.shape):
            zeros = torch.zeros((*entered.shape[:-1], self.lag + 1, entered.shape[-1]), dtype=torch.float32, device=entered.device)
            state = {"anchors": zeros, "crossed": zeros[..., 1:, :].clone(), "balance": zeros.new_zeros((*entered.shape[:-1], n_agents)),
                     "suspect": torch.zeros(entered.shape, dtype=torch.bool, device=entered.device)}  # fmt: skip
        # anchors (..., lag + 1, R): the counts at the last lag + 1 decisions, oldest first; crossed: the stop-bar counts of the last lag
        anchors, past = state["anchors"], state["crossed"]
        now = (anchors[..., -1, :] + entered - crossed).clamp(min=0.0)
        old = (anchors[..., 1, :] - past[..., 1:, :].sum(-2) - crossed).clamp(min=0.0)  # on the road lag decisions ago, less all gone since
        # Each junction: what its stop-bar loops let in, less what its exits' entry loops counted, is what is inside it (>= 0)
        into = crossed.new_zeros((*crossed.shape[:-1], n_agents)).index_add_(-1, down[down >= 0], crossed[..., down >= 0])
        out_of = crossed.new_zeros((*crossed.shape[:-1], n_agents)).index_add_(-1, up[up >= 0], entered[..., up >= 0])
        balance = state["balance"] + into - out_of
        tampered = balance < -JUNCTION_SLACK
        suspect = state["suspect"] | ((down >= 0) & tampered[..., down.clamp(min=0)]) | ((up >= 0) & tampered[..., up.clamp(min=0)])
        if update:
            self.stats["loop_tamper"] += int((suspect & ~state["suspect"]).sum())
            self._episode = {"anchors": torch.cat([anchors[..., 1:, :], now.detach().unsqueeze(-2)], -2),
                             "crossed": torch.cat([past[..., 1:, :], crossed.unsqueeze(-2)], -2),
                             "balance": balance.detach(), "suspect": suspect}  # fmt: skip
        count, count_old = self._per_approach(observation.shape[:-3], n_agents, now, old, up, down, approach, suspect)
        td.set(keys.ROAD_COUNT, count).set(keys.ROAD_COUNT_OLD, count_old)
        feeders, lanes = td.get(keys.ROAD_FEEDERS, None), td.get(keys.ROAD_LANES, None)
        if feeders is not None and lanes is not None:
            fed = self._fed(observation.shape[:-3], n_agents, now, suspect, up, _static(feeders), _static(lanes))
            td.set(keys.ROAD_FED, fed)
        return td

    @staticmethod
    def _fed(batch: torch.Size, n_agents: int, now, suspect, up, feeders, lanes) -> torch.Tensor:
        """(…, N, 4): per approach, the vehicles per lane on what each of its channels feeds, summed (NaN: a suspect road)."""
        bits = ((feeders.unsqueeze(-1) >> torch.arange(len(APPROACHES) * len(TURNS), device=feeders.device)) & 1).bool()
        bits = bits & (up >= 0).unsqueeze(-1)
        road, channel = bits.nonzero(as_tuple=True)
        row = up[road] * len(APPROACHES) * len(TURNS) + channel
        rows = n_agents * len(APPROACHES) * len(TURNS)
        lead = now.shape[:-1]
        vehicles = now.new_zeros((*lead, rows)).index_add_(-1, row, now[..., road])
        per_lane = now.new_zeros(rows).index_add_(0, row, lanes[road].to(now.dtype))
        tampered = now.new_zeros((*suspect.shape[:-1], rows)).index_add_(-1, row, suspect[..., road].to(now.dtype)) > 0
        bound = torch.where(per_lane > 0, vehicles / per_lane.clamp(min=1.0), torch.zeros_like(vehicles))
        bound = torch.where(tampered, torch.full_like(bound, float("nan")), bound)
        fed = bound.reshape(*lead, n_agents, N_APPROACHES, len(TURNS)).sum(-1)
        return fed.expand(*batch, -1, -1)

    @staticmethod
    def _per_approach(batch: torch.Size, n_agents: int, now, old, up, down, approach, suspect):
        """Sum the roads into (…, N, 4); NaN on an approach any of whose roads has no upstream loop or a suspect one."""
        feeds = down >= 0
        slot = (down * N_APPROACHES + approach)[feeds]
        lead = now.shape[:-1]
        count = now.new_zeros((*lead, n_agents * N_APPROACHES)).index_add_(-1, slot, now[..., feeds])
        count_old = now.new_zeros((*lead, n_agents * N_APPROACHES)).index_add_(-1, slot, old[..., feeds])
        blind = torch.zeros((*suspect.shape[:-1], n_agents * N_APPROACHES), device=now.device).index_add_(
            -1, slot, ((up < 0) | suspect)[..., feeds].float()) > 0  # fmt: skip
        fed = torch.zeros(n_agents * N_APPROACHES, dtype=torch.bool, device=now.device)
        fed[slot] = True
        unanchored = blind | ~fed
        nan = torch.full_like(count, float("nan"))
        count, count_old = torch.where(unanchored, nan, count), torch.where(unanchored, nan, count_old)
        shape = (*lead, n_agents, N_APPROACHES)
        count, count_old = count.reshape(shape), count_old.reshape(shape)
        return count.expand(*batch, -1, -1), count_old.expand(*batch, -1, -1)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        obs = observation_spec[keys.OBSERVATION]
        shape = (*obs.shape[:-2], N_APPROACHES)
        for key in (keys.ROAD_COUNT, keys.ROAD_COUNT_OLD, keys.ROAD_FED):
            observation_spec[key] = Unbounded(shape, dtype=torch.float32)
        return observation_spec

    def __repr__(self) -> str:
        return f"RoadAnchor(age={self.age})"


def _needs_count(td: TensorDictBase, key, who: str) -> torch.Tensor:
    value = td.get(key, None)
    if value is None:
        raise KeyError(f"{who} needs {key}: put a RoadAnchor in front (MDRCDefense builds the chain)")
    return value


class SilentApproachCheck(StatefulStateTransform):
    """An anchored approach reading 0 everywhere while old vehicles are on it: its sensor failed (untrusted, not held).

    Args:
        busy: Vehicles on the road for at least the anchor's age (> 0).
    """

    reads = (keys.OBSERVATION, keys.SENSOR_MASK, keys.VALID, keys.HELD_TO_READING, keys.ROAD_COUNT_OLD)
    writes = (keys.SENSOR_MASK, keys.HELD_TO_READING)

    def __init__(self, busy: float = DEFAULT_BUSY) -> None:
        super().__init__()
        if isinstance(busy, bool) or not isinstance(busy, (int, float)) or not busy > 0:
            raise ValueError(f"busy must be a number of vehicles > 0, got {busy!r}")
        self.busy = float(busy)
        self.stats = {"silent_busy": 0}

    def recover(self, td: TensorDictBase, update: bool) -> TensorDictBase:
        received, trusted = sensed(td)
        valid = valid_of(td, trusted)
        old = _needs_count(td, keys.ROAD_COUNT_OLD, type(self).__name__)
        silent = (received == 0).all(-1).reshape(*received.shape[:-2], N_APPROACHES, len(TURNS)).all(-1)
        failed = _per_channel(silent & (old >= self.busy)) & valid  # NaN (unanchored) compares False
        if update:
            self.stats["silent_busy"] += int((failed & trusted).sum())
        held = td.get(keys.HELD_TO_READING, None)
        held = trusted & valid if held is None else held.bool()  # absent: the box holds every trusted channel
        return td.set(keys.HELD_TO_READING, held & ~failed).set(keys.SENSOR_MASK, trusted & ~failed)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        return mask_spec(observation_spec, keys.SENSOR_MASK, keys.HELD_TO_READING)

    def __repr__(self) -> str:
        return f"SilentApproachCheck(busy={self.busy})"


class SilentCrossingCheck(StatefulStateTransform):
    """An approach, anchored or not, silent for ``window`` decisions while its stop-bar loops counted ``crossed`` vehicles: failed.

    The stop-bar loops exist on every road into a controlled intersection, border roads included,
    so this check covers the approaches :class:`SilentApproachCheck` cannot (no entry loop): a
    vehicle that crosses the stop bar drove through the lane sensors' range first, so an approach
    whose every channel and feature has read exactly 0 at each of the last ``window`` decisions
    while at least ``crossed`` vehicles crossed its stop bars over them has a failed sensor. Its
    channels are untrusted and not held (inpainted) for as long as both hold.

    Args:
        window: Decisions the approach must have read all zero (>= 1).
        crossed: Vehicles over those decisions (> 0).
    """

    reads = (keys.OBSERVATION, keys.SENSOR_MASK, keys.VALID, keys.HELD_TO_READING, keys.ROAD_LEFT, keys.ROAD_ARRIVED,
             keys.ROAD_DOWNSTREAM, keys.ROAD_APPROACH)  # fmt: skip
    writes = (keys.SENSOR_MASK, keys.HELD_TO_READING)

    def __init__(self, window: int = DEFAULT_SILENT_WINDOW, crossed: float = DEFAULT_SILENT_CROSSED) -> None:
        super().__init__()
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"window must be a whole number of decisions >= 1, got {window!r}")
        if isinstance(crossed, bool) or not isinstance(crossed, (int, float)) or not crossed > 0:
            raise ValueError(f"crossed must be a number of vehicles > 0, got {crossed!r}")
        self.window, self.crossed = window, float(crossed)
        self.stats = {"silent_crossing": 0}

    def recover(self, td: TensorDictBase, update: bool) -> TensorDictBase:
        received, trusted = sensed(td)
        valid = valid_of(td, trusted)
        if td.get(keys.ROADS, None) is None:
            raise KeyError(f"{type(self).__name__} needs the road flows ({keys.ROADS!r}): make the env with road_flows=True")
        lead, n_agents = received.shape[:-3], received.shape[-3]
        by_approach = lambda x: x.reshape(*lead, n_agents, N_APPROACHES, len(TURNS))  # noqa: E731
        silent = by_approach((received == 0).all(-1) | ~valid).all(-1) & by_approach(valid).any(-1)  # (…, N, 4)
        left = td.get(keys.ROAD_LEFT).to(torch.float32) + td.get(keys.ROAD_ARRIVED).to(torch.float32)
        down, approach = _static(td.get(keys.ROAD_DOWNSTREAM)), _static(td.get(keys.ROAD_APPROACH))
        feeds = down >= 0
        now = left.new_zeros((*left.shape[:-1], n_agents * N_APPROACHES)).index_add_(
            -1, (down * N_APPROACHES + approach)[feeds], left[..., feeds]).reshape(*left.shape[:-1], n_agents, N_APPROACHES)  # fmt: skip
        state = self._episode
        if state is None or not fits(state["silent_runs"].shape, silent.shape):
            state = {"silent_runs": torch.zeros(silent.shape, device=silent.device),
                     "silent_crossings": now.new_zeros((*now.shape[:-2], self.window - 1, n_agents, N_APPROACHES))}  # fmt: skip
        runs = torch.where(silent, state["silent_runs"] + 1, torch.zeros_like(silent, dtype=torch.float32))
        over = state["silent_crossings"].sum(-3) + now
        failed = _per_channel((runs >= self.window) & (over >= self.crossed)) & valid
        if update:
            self.stats["silent_crossing"] += int((failed & trusted).sum())
            self._episode = {"silent_runs": runs, "silent_crossings": torch.cat([state["silent_crossings"], now.unsqueeze(-3)], -3)[..., 1:, :, :]}
        held = td.get(keys.HELD_TO_READING, None)
        held = trusted & valid if held is None else held.bool()
        return td.set(keys.HELD_TO_READING, held & ~failed).set(keys.SENSOR_MASK, trusted & ~failed)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        return mask_spec(observation_spec, keys.SENSOR_MASK, keys.HELD_TO_READING)

    def __repr__(self) -> str:
        return f"SilentCrossingCheck(window={self.window}, crossed={self.crossed})"


def project_positive_sum(values: torch.Tensor, limit: torch.Tensor) -> torch.Tensor:
    """The Euclidean projection of each row of ``values`` onto ``{z: sum(max(z, 0)) <= limit}``.

    Negative entries stay; positive ones are lowered by a common amount (and cut at 0) until
    their sum is the limit. A row already inside, or whose limit is NaN, is returned as it is.

    Args:
        values: (..., M).
        limit: (...), >= 0 or NaN.

    Examples:
        >>> project_positive_sum(torch.tensor([[3.0, 1.0, -1.0]]), torch.tensor([2.0])).tolist()
        [[2.0, 0.0, -1.0]]
    """
    positive = values.clamp(min=0.0)
    over = positive.sum(-1) > limit  # NaN: False
    if not bool(over.any()):
        return values
    ordered = positive.sort(-1, descending=True).values
    cumulative = ordered.cumsum(-1) - limit.unsqueeze(-1)
    ranks = torch.arange(1, values.shape[-1] + 1, device=values.device, dtype=values.dtype)
    shift = cumulative / ranks
    k = ((ordered - shift) > 0).sum(-1, keepdim=True).clamp(min=1)  # the entries that stay positive
    lam = shift.gather(-1, k - 1).clamp(min=0.0)
    projected = torch.where(values > 0, (values - lam).clamp(min=0.0), values)
    return torch.where(over.unsqueeze(-1), projected, values)


def spread_to_border(rows: torch.Tensor, cut: torch.Tensor, limit: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The box's cut (:func:`project_positive_sum`) spread to the unanchored approaches of each intersection.

    Where every anchored approach (finite ``limit``) of an intersection with a positive counted
    element was lowered, each unanchored approach's positive elements are lowered by the least of
    those amounts (and cut at 0). An intersection with no such anchored approach is left alone.

    Args:
        rows: (..., N, 4, K) an approach's counted elements, as read.
        cut: The same, after the projection.
        limit: (..., N, 4) the loops' bound (NaN: unanchored).

    Returns:
        The cut with the spread, and (..., N, 4) which approaches the spread lowered.

    Examples:
        >>> rows = torch.tensor([[[2.0, 0.0], [2.0, 0.0], [2.0, -1.0], [1.5, 0.5]]])
        >>> limit = torch.tensor([[1.0, 1.0, 0.5, float("nan")]])
        >>> cut, spread = spread_to_border(rows, project_positive_sum(rows, limit), limit)
        >>> cut[0, 3].tolist(), spread.tolist()
        ([0.5, 0.0], [[False, False, False, True]])
    """
    lowered = (rows - cut).amax(-1)  # each approach's common amount (0: inside its bound)
    anchored = limit.isfinite()
    counting = anchored & (rows.clamp(min=0.0).sum(-1) > 0)
    every = ((lowered > 0) | ~counting).all(-1) & counting.any(-1)  # (..., N)
    least = torch.where(counting, lowered, torch.full_like(lowered, float("inf"))).amin(-1)
    amount = torch.where(every, least, torch.zeros_like(least)).unsqueeze(-1).expand_as(lowered)
    spread = ~anchored & (amount > 0) & (rows > 0).any(-1)
    lowered_rows = torch.where(rows > 0, (rows - amount.unsqueeze(-1)).clamp(min=0.0), rows)
    return torch.where(spread.unsqueeze(-1), lowered_rows, cut), spread


class ConservationBox(StatefulStateTransform):
    """Projects each anchored approach's counted vehicles onto at most the loops' count plus ``tolerance``.

    The projection lowers an approach's positive counted elements by one common amount. With
    ``spread``, where every anchored approach of an intersection that counts any vehicle was cut,
    the smallest of their amounts is taken from its unanchored approaches too (border roads, whose
    count no loop bounds): a reading lifted at every approach is lifted at the ones no loop sees
    as well, and cutting the anchored ones alone would turn a common offset, which leaves the
    comparison between approaches as it was, into a difference between them (docs/hardening.md,
    "The box spread to the border"). An approach is never lowered by more than the least any
    anchored approach of its intersection was: an attacker who lifts the anchored approaches to
    lower the border ones could lower those directly.

    Args:
        features: The observation's feature names (which elements count vehicles: :func:`bound_elements`).
        tolerance: Vehicles (>= 0): the loops' count may be this far below the truth.
        spread: Spread the cut to the unanchored approaches of an intersection whose anchored ones were all cut.

    Examples:
        >>> from tensordict import TensorDict
        >>> obs = torch.ones(1, 12, 1) * 2.0  # one intersection, every channel counts 2 vehicles
        >>> count = torch.tensor([[3.0, 3.0, 3.0, float("nan")]])  # its last approach is a border road
        >>> td = TensorDict({keys.OBSERVATION: obs, keys.ROAD_COUNT: count}, [])
        >>> box = ConservationBox(("count",), 0.0, spread=True)
        >>> box.recover(td, update=True).get(keys.OBSERVATION)[0, :, 0].tolist()
        [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
        >>> box.stats["box_spread"]
        1
    """

    reads = (keys.OBSERVATION, keys.ROAD_COUNT)
    writes = (keys.OBSERVATION,)

    def __init__(self, features, tolerance: float, spread: bool = False) -> None:
        super().__init__()
        if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)) or not tolerance >= 0:
            raise ValueError(f"tolerance must be a number of vehicles >= 0, got {tolerance!r}")
        if not isinstance(spread, bool):
            raise TypeError(f"spread must be a bool, got {spread!r}")
        self.features, self.tolerance, self.spread = tuple(features), float(tolerance), spread
        self.elements = bound_elements(self.features)
        self.stats = {"conservation_cut": 0, "box_spread": 0}
        self.differentiable = False
        self.query_generator: torch.Generator | None = None

    def recover(self, td: TensorDictBase, update: bool) -> TensorDictBase:
        out = td.get(keys.OBSERVATION)
        count = _needs_count(td, keys.ROAD_COUNT, type(self).__name__)
        index = torch.tensor(self.elements, device=out.device)
        counted = out.index_select(-1, index)  # (..., N, 12, E)
        rows = counted.reshape(*out.shape[:-2], N_APPROACHES, len(TURNS) * len(self.elements))
        limit = (count + self.tolerance).to(out.dtype)
        read = rows.detach() if self.differentiable else rows
        cut = project_positive_sum(read, limit)
        if self.spread:
            cut, spread = spread_to_border(read, cut, limit)
            if update:
                self.stats["box_spread"] += int(spread.sum())
        cut = cut.reshape(counted.shape)
        if self.differentiable and not update:  # straight-through, like every clamp an attacker differentiates
            cut = counted + (cut - counted).detach()
        if update:
            self.stats["conservation_cut"] += int((cut != counted).any(-1).sum())
        bounded = out.clone()
        bounded[..., index] = cut
        return td.set(keys.OBSERVATION, bounded)

    def __repr__(self) -> str:
        spread = ", spread=True" if self.spread else ""
        return f"ConservationBox(tolerance={self.tolerance}, elements={[self.features[i] for i in self.elements]}{spread})"



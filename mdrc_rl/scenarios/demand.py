"""The vehicles a SUMO demand plans: ``<vehicle>``, ``<trip>`` and ``<flow>`` elements.

ATT counts every vehicle planned within the episode, inserted or not (DESIGN.md), so the
plan must be known before SUMO runs. :func:`planned_vehicles` reads it from the demand
files exactly as SUMO expands them:

- ``<vehicle>`` and ``<trip>``: one vehicle at ``depart``.
- ``<flow>`` with ``period``, ``vehsPerHour`` or ``number``: vehicles ``<flow id>.<i>`` at
  ``begin + i * period`` for ``i = 0, 1, ...`` while before ``end`` (SUMO's default end is
  24 h) and, when ``number`` is given, fewer than ``number``; ``vehsPerHour`` means
  ``period = 3600 / vehsPerHour``; ``number`` alone spreads the vehicles evenly,
  ``period = (end - begin) / number``.
- ``<flow>`` with ``probability`` or a random period (``period="exp(0.1)"``): which vehicles
  exist depends on SUMO's seed, so these flows are returned separately (their id and
  vClass) and the env adds each of their vehicles to the plan when SUMO creates it, at its
  departure step.

Only the departures within the episode are listed (a flow's first one in it is found by
bisection, not by counting up), and at most
:data:`~mdrc_rl.limits.MAX_DEPARTURES_PER_EPISODE` of them over all the files, a random
flow counted by its expected number: a flow that plans more is refused, named, before any
departure is listed.

Persons and containers are not vehicles and are skipped. vClasses come from the
``<vType>`` of each element (``passenger`` where none is set; a ``<vTypeDistribution>``
takes its members' vClass when they share one).

Examples:
    >>> import tempfile
    >>> path = Path(tempfile.mkdtemp()) / "demand.rou.xml"
    >>> _ = path.write_text('<routes><vType id="amb" vClass="emergency"/>'
    ...     '<trip id="t" depart="5" from="a" to="b"/>'
    ...     '<flow id="f" begin="0" end="10" period="4" from="a" to="b"/>'
    ...     '<flow id="p" type="amb" begin="0" end="9" probability="0.1" from="a" to="b"/></routes>')
    >>> plan = planned_vehicles([path], begin=0, end=3600)
    >>> plan.vehicles
    [('f.0', '0', 'passenger'), ('f.1', '4', 'passenger'), ('t', '5', 'passenger'), ('f.2', '8', 'passenger')]
    >>> plan.random_flows
    {'p': 'emergency'}
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from mdrc_rl.limits import MAX_DEPARTURES_PER_EPISODE

#: SUMO's vClass when a vType sets none.
DEFAULT_VCLASS = "passenger"
#: SUMO's default end of a flow: 24 hours.
FLOW_DEFAULT_END = 86400.0
_NOT_VEHICLES = ("person", "personFlow", "container", "containerFlow")


@dataclass
class DemandPlan:
    """What the demand files plan.

    Attributes:
        vehicles: ``(id, depart text, vclass)`` of each vehicle planned within the episode,
            sorted by departure (ties in file order).
        random_flows: Flow id -> vClass of the flows whose vehicles depend on SUMO's seed.
    """

    vehicles: list[tuple[str, str, str]] = field(default_factory=list)
    random_flows: dict[str, str] = field(default_factory=dict)


def _seconds(text: str | None, what: str, where: str) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {what} is {text!r}; expected seconds") from None
    if not math.isfinite(value):
        raise ValueError(f"{where}: {what} is {text!r}; expected a finite number of seconds")
    return value


def _text(value: float) -> str:
    """Seconds as SUMO writes them: ``4`` for whole numbers, else the shortest repr."""
    return str(int(value)) if float(value).is_integer() else repr(round(value, 6))


def _first_at_least(begin: float, period: float, x: float) -> int:
    """The first ``i >= 0`` with ``begin + i * period >= x`` (``period`` > 0, finite).

    A bisection on the very expression of the expansion, so the index is the one counting
    up from 0 would reach, without listing the departures before it.
    """
    if begin >= x:
        return 0
    high = max(1, math.ceil((x - begin) / period))
    while begin + high * period < x:
        high *= 2
    low = 0
    while low < high:
        mid = (low + high) // 2
        if begin + mid * period >= x:
            high = mid
        else:
            low = mid + 1
    return low


@dataclass(frozen=True)
class _Flow:
    """A ``<flow>``'s timing: vehicle ``i < count`` departs at ``begin + i * period`` while before ``end``."""

    begin: float
    end: float
    count: int | None
    period: float | None
    """None: a random flow (``probability``, ``exp(...)``, ``normc(...)``)."""
    rate: float = 0.0
    """A random flow's mean vehicles per second."""


def _flow(flow: ET.Element, where: str) -> _Flow:
    fid = flow.get("id")
    begin = _seconds(flow.get("begin", "0"), f"flow {fid!r} begin", where)
    end = _seconds(flow.get("end", str(FLOW_DEFAULT_END)), f"flow {fid!r} end", where)
    number, count = flow.get("number"), None
    if number is not None:
        try:
            count = int(number)
        except ValueError:
            raise ValueError(f"{where}: flow {fid!r} has number {number!r}; expected an integer") from None
        if count < 0:
            raise ValueError(f"{where}: flow {fid!r} has a negative number {count}")
    period_text, vph, probability = flow.get("period"), flow.get("vehsPerHour"), flow.get("probability")
    if probability is not None:
        return _Flow(begin, end, count, None, _rate(probability, f"flow {fid!r} probability", where))
    if (period_text or "").startswith(("exp(", "normc(")):
        # exp(r): r vehicles a second on average; normc(mean, ...): one every mean seconds
        first = period_text[period_text.index("(") + 1 :].rstrip(")").split(",")[0]
        value = _rate(first, f"flow {fid!r} period {period_text!r}", where)
        return _Flow(begin, end, count, None, value if period_text.startswith("exp(") else 1.0 / max(value, 1e-300))
    if period_text is not None:
        period = _seconds(period_text, f"flow {fid!r} period", where)
    elif vph is not None:
        rate = _seconds(vph, f"flow {fid!r} vehsPerHour", where)
        period = 3600.0 / rate if rate > 0 else math.inf
    elif count is not None:
        period = (end - begin) / count if count else math.inf
    else:
        raise ValueError(
            f"{where}: flow {fid!r} sets none of period, vehsPerHour, probability or number; "
            "SUMO needs one to know how many vehicles it plans"
        )
    if period <= 0:
        raise ValueError(f"{where}: flow {fid!r} has a period of {period} s; expected more than 0")
    return _Flow(begin, end, count, period)


def _rate(text: str, what: str, where: str) -> float:
    value = _seconds(text, what, where)
    if value < 0:
        raise ValueError(f"{where}: {what} is {text!r}; expected a number >= 0")
    return value


def _departing(flow: _Flow, begin: float, end: float) -> range:
    """The indices of a deterministic flow's vehicles departing within ``[begin, end)``, none listed."""
    if math.isinf(flow.period) or flow.count == 0:  # begin + 0 * inf is NaN: SUMO plans no vehicle
        return range(0)
    stop = _first_at_least(flow.begin, flow.period, min(flow.end, end))
    if flow.count is not None:
        stop = min(stop, flow.count)
    return range(min(_first_at_least(flow.begin, flow.period, begin), stop), stop)


def _expected(flow: _Flow, begin: float, end: float) -> float:
    """About how many vehicles a random flow creates within ``[begin, end)`` (at most ``number``)."""
    overlap = min(flow.end, end) - max(flow.begin, begin)
    expected = flow.rate * overlap if overlap > 0 and flow.rate > 0 else 0.0
    return expected if flow.count is None else min(expected, float(flow.count))


def _check_budget(planned: float, where: str, element: str) -> None:
    if planned > MAX_DEPARTURES_PER_EPISODE:
        raise ValueError(
            f"{where}: {element} brings the departures planned in the episode to {planned:.6g}, above "
            f"the limit of {MAX_DEPARTURES_PER_EPISODE:,} (mdrc_rl.limits.MAX_DEPARTURES_PER_EPISODE); "
            "expected a lower rate or number, or a shorter episode"
        )


def _vclasses(roots: Sequence[ET.Element]) -> dict[str, str]:
    vclass = {"DEFAULT_VEHTYPE": DEFAULT_VCLASS}
    for root in roots:
        for vtype in root.iter("vType"):
            vclass[vtype.get("id")] = vtype.get("vClass", DEFAULT_VCLASS)
        for dist in root.iter("vTypeDistribution"):
            members = {m.get("vClass", DEFAULT_VCLASS) for m in dist.iter("vType")}
            members |= {vclass.get(t, DEFAULT_VCLASS) for t in (dist.get("vTypes") or "").split()}
            vclass[dist.get("id")] = members.pop() if len(members) == 1 else DEFAULT_VCLASS
    return vclass


def planned_vehicles(files: Sequence[str | Path], begin: float, end: float) -> DemandPlan:
    """The vehicles of ``files`` planned to depart within ``[begin, end)``.

    Args:
        files: Route, trip or flow files (and additional files, which may hold demand too).
        begin: Episode begin (s).
        end: Episode end (s).

    Raises:
        ValueError: A file is missing or not XML, a vehicle departs at a non-numeric time
            (e.g. ``triggered``) or names an unknown vType, or a flow is malformed. The
            message names the file and the element.
    """
    roots = []
    for path in files:
        try:
            roots.append((str(path), ET.parse(path).getroot()))
        except FileNotFoundError:
            raise ValueError(f"demand file {path} does not exist") from None
        except ET.ParseError as err:
            raise ValueError(f"demand file {path} is not well-formed XML ({err})") from None
    vclass = _vclasses([root for _, root in roots])
    rows: list[tuple[float, int, str, str, str]] = []
    plan = DemandPlan()
    planned = 0.0  # departures within the episode so far; a random flow's by expectation
    for where, root in roots:
        for element in root:
            if element.tag in _NOT_VEHICLES or element.tag not in ("vehicle", "trip", "flow"):
                continue
            vid = element.get("id")
            type_id = element.get("type", "DEFAULT_VEHTYPE")
            if type_id not in vclass:
                raise ValueError(f"{where}: {element.tag} {vid!r} has unknown type {type_id!r}")
            if element.tag == "flow":
                flow = _flow(element, where)
                if flow.period is None:
                    expected = _expected(flow, begin, end)
                    planned += expected
                    _check_budget(planned, where, f"random flow {vid!r} (about {expected:.6g} vehicles)")
                    if flow.begin < end and flow.end > begin:  # it can plan vehicles in the window
                        plan.random_flows[vid] = vclass[type_id]
                    continue
                indices = _departing(flow, begin, end)
                planned += len(indices)
                _check_budget(planned, where, f"flow {vid!r} ({len(indices):,} vehicles)")
                for i in indices:
                    depart = flow.begin + i * flow.period
                    rows.append((depart, len(rows), f"{vid}.{i}", _text(depart), vclass[type_id]))
                continue
            text = element.get("depart")
            depart = _seconds(text, f"vehicle {vid!r} depart", where)
            if begin <= depart < end:
                planned += 1
                _check_budget(planned, where, f"{element.tag} {vid!r}")
                rows.append((depart, len(rows), vid, text, vclass[type_id]))
    rows.sort(key=lambda row: (row[0], row[1]))
    plan.vehicles = [(vid, text, cls) for _, _, vid, text, cls in rows]
    return plan

"""Episode metrics, exactly as DESIGN.md defines them.

- ``att``: average travel time over every vehicle whose *planned* departure falls in the
  episode: (arrival time, or episode end if it has not arrived) minus planned departure.
  Insertion delay counts, so a controller that blocks entry is not rewarded.
- ``att_bench``: the benchmark convention of the paper's tables: time spent on the incoming
  lanes of signalized intersections, summed over the intersections a vehicle crosses, a
  vehicle still there at the end counted to the end; averaged over the vehicles that
  entered the network. Computed exactly as (vehicle-seconds on those lanes) / (vehicles
  entered), since the sum over vehicles of their time on a lane set is the sum over time of
  the vehicles on it.
- ``sumo_duration_arrived``: SUMO's tripinfo ``duration`` (arrival minus actual departure)
  averaged over arrived vehicles only; labelled as such because it ignores the rest.
- ``throughput``: vehicles arrived during the episode.
- ``mean_waiting_vehicles``: halting vehicles on the incoming lanes of the signalized
  intersections, averaged over decisions.
- ``awt``: mean waiting time per vehicle that entered the network, waiting being SUMO's
  (speed < 0.1 m/s), summed over the whole network and every simulated second.
- ``per_class``: ``att`` and ``awt`` per vehicle class (``regular``, ``emergency``).

Examples:
    >>> m = EpisodeMetrics([("a", 0.0, "passenger"), ("b", 1.0, "passenger")], begin=0, end=10)
    >>> m.record_step(1.0, departed=["a"], arrived=[], halting=1, on_incoming=1)
    >>> m.record_step(2.0, departed=["b"], arrived=["a"], halting=0, on_incoming=1)
    >>> s = m.summary()
    >>> s["att"], s["throughput"], s["awt"]
    (5.5, 1, 0.5)
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

EMERGENCY_CLASS = "emergency"


class EpisodeMetrics:
    """Accumulates one episode's per-vehicle and per-step counts.

    Args:
        planned: ``(vehicle id, planned departure, SUMO vClass)`` of every vehicle of the
            scenario; those departing outside ``[begin, end)`` are ignored.
        begin: Simulation time at which the episode starts (s).
        end: Simulation time at which the episode ends (s).
        step_length: Simulated seconds per SUMO step.
    """

    def __init__(
        self,
        planned: Sequence[tuple[str, float, str]],
        begin: float,
        end: float,
        step_length: float = 1.0,
    ) -> None:
        if end <= begin:
            raise ValueError(f"episode end {end} must be after its begin {begin}")
        self.begin = float(begin)
        self.end = float(end)
        self.step_length = float(step_length)
        self.planned = {vid: float(t) for vid, t, _ in planned if begin <= t < end}
        self.vclass = {vid: c for vid, _, c in planned}
        self.departed: dict[str, float] = {}
        self.arrived: dict[str, float] = {}
        self.emergency_waiting: dict[str, float] = {}
        self.halting_seconds = 0.0
        self.incoming_seconds = 0.0
        self.decision_queues: list[float] = []
        self.teleports = 0
        self.steps = 0
        self.time = self.begin

    def record_step(
        self,
        time: float,
        departed: Iterable[str],
        arrived: Iterable[str],
        halting: float,
        on_incoming: float,
        teleports: int = 0,
    ) -> None:
        """Record one SUMO step.

        Args:
            time: SUMO's time stamp of the step's events (the time the step began, as in
                its tripinfo output).
            departed: Vehicles inserted in this step.
            arrived: Vehicles that reached their destination in this step.
            halting: Halting vehicles in the whole network after the step.
            on_incoming: Vehicles on incoming lanes of signalized intersections.
            teleports: Vehicles SUMO teleported in this step (jam resolution).
        """
        self.time = float(time)
        self.steps += 1
        for vid in departed:
            self.departed[vid] = self.time
        for vid in arrived:
            self.arrived[vid] = self.time
        self.halting_seconds += halting * self.step_length
        self.incoming_seconds += on_incoming * self.step_length
        self.teleports += int(teleports)

    def plan(self, vid: str, depart: float, vclass: str) -> None:
        """Add a vehicle to the plan once its departure is known (a random flow's vehicle).

        It counts only if ``depart`` falls in the episode, like the vehicles planned upfront.
        """
        self.vclass[vid] = vclass
        if self.begin <= depart < self.end:
            self.planned[vid] = float(depart)

    def record_emergency_waiting(self, waiting: dict[str, float]) -> None:
        """Latest accumulated waiting time of emergency vehicles still in the network."""
        self.emergency_waiting.update(waiting)

    def record_decision(self, queue: float) -> None:
        """Halting vehicles on the monitored incoming lanes at a decision."""
        self.decision_queues.append(float(queue))

    def _att(self, vehicles: Iterable[str]) -> tuple[float, int]:
        times = [self.arrived.get(v, self.end) - self.planned[v] for v in vehicles]
        return (sum(times) / len(times) if times else float("nan")), len(times)

    def summary(self) -> dict:
        """All metrics of the episode so far, as a JSON-ready dict."""
        att, n_planned = self._att(self.planned)
        durations = [self.arrived[v] - self.departed[v] for v in self.arrived if v in self.departed]
        n_entered = len(self.departed)
        emergency = [v for v in self.planned if self.vclass.get(v) == EMERGENCY_CLASS]
        regular = [v for v in self.planned if self.vclass.get(v) != EMERGENCY_CLASS]
        emv_wait = sum(self.emergency_waiting.get(v, 0.0) for v in emergency)
        n_emv_entered = sum(1 for v in emergency if v in self.departed)
        n_reg_entered = n_entered - n_emv_entered

        def ratio(a: float, b: int) -> float:
            return a / b if b else float("nan")

        per_class = {"regular": {"att": self._att(regular)[0], "n": len(regular)}}
        if emergency:
            per_class["regular"]["awt"] = ratio(self.halting_seconds - emv_wait, n_reg_entered)
            per_class["emergency"] = {
                "att": self._att(emergency)[0],
                "awt": ratio(emv_wait, n_emv_entered),
                "n": len(emergency),
            }
        else:
            per_class["regular"]["awt"] = ratio(self.halting_seconds, n_entered)
        return {
            "att": att,
            "att_bench": ratio(self.incoming_seconds, n_entered),
            "sumo_duration_arrived": ratio(sum(durations), len(durations)),
            "throughput": len(self.arrived),
            "mean_waiting_vehicles": ratio(sum(self.decision_queues), len(self.decision_queues)),
            "awt": ratio(self.halting_seconds, n_entered),
            "vehicles_planned": n_planned,
            "vehicles_entered": n_entered,
            "teleports": self.teleports,
            "sim_seconds": self.steps * self.step_length,
            "per_class": per_class,
        }

"""``TrafficSignalEnv``: a TorchRL multi-agent env over one SUMO city (libsumo).

One decision every ``decision_interval`` seconds (15 by default). When an intersection
changes phase, the first ``yellow`` seconds (5) of the interval are its yellow; otherwise
the current green goes on. A 3,600 s episode is 240 decisions. All intersections act at
once; per-intersection tensors live in the ``"agents"`` group with leading dim N.

Keys (see :mod:`mdrc_rl.keys`): ``("agents", "observation")`` (N, 12, F) sensor values,
``("agents", "phase")`` (N, 8) one-hot current phase, ``("agents", "valid")`` (N, 12)
existing channels, ``"sim_time"`` seconds since the episode began; action
``("agents", "action")`` (N,) phase index; reward ``("agents", "reward")`` (N, 1);
``done``/``terminated``/``truncated`` at the root. The episode ends by time (truncated).
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from mdrc_rl import keys
from mdrc_rl.configs.groups import REWARDS, UNMAPPABLE
from mdrc_rl.envs.features import DEFAULT_FEATURES, MovementSensors, check_features
from mdrc_rl.envs.flows import RoadFlowSensors
from mdrc_rl.envs.metrics import EMERGENCY_CLASS, EpisodeMetrics
from mdrc_rl.envs.simulation import SumoSimulation
from mdrc_rl.envs.specs import assign_specs
from mdrc_rl.envs.topology import (
    LinkGeometry,
    MovementTopology,
    heading_of,
    mapping_problem,
    movement_topology,
)
from mdrc_rl.layout import APPROACHES, MAX_PHASES, N_CHANNELS, phase_names
from mdrc_rl.limits import MAX_EPISODE_SECONDS, MAX_SEED
from mdrc_rl.phases import phase_availability, phase_matrix

#: What to do with signals the layout cannot map; the first is the default.


class TrafficSignalEnv(EnvBase):
    """Signal control of every traffic light of one SUMO scenario.

    Creating the env opens the process's libsumo simulation (one per process: a second
    env in the same process raises until the first is closed).

    Args:
        scenario: A registry name (see ``mdrc scenarios``), a city's files (a ``.sumocfg``
            path, or a mapping ``{"name": "city.net.xml", "routes": [...]}``), or a
            built scenario; see :func:`mdrc_rl.scenarios.load_scenario`.
        seed: SUMO's random seed for the first episode.
        features: Per-channel sensor features, see :mod:`mdrc_rl.envs.features`.
        n_phases: 4 (WT_ET, NT_ST, WL_EL, NL_SL) or 8.
        decision_interval: Simulated seconds per decision.
        yellow: Seconds of yellow when a phase changes (part of the interval).
        episode_seconds: Episode length; defaults to the scenario's (3,600 s).
        reward: ``"queue"`` (halting vehicles on the incoming lanes) or ``"pressure"``
            (absolute intersection pressure: halting vehicles on the incoming lanes minus
            those on the outgoing lanes, each lane once), each times ``-reward_scale``.
        reward_scale: Scale of the negative reward (the benchmarks use 0.25).
        time_to_teleport: SUMO's jam teleport threshold in s (-1 disables teleports);
            teleports are counted in the metrics.
        emergency_share: For Cologne8, the share of trips turned into emergency vehicles.
        unmappable: What to do with signals that cannot be mapped to the 12 movement
            channels and the benchmark phases (see ``docs/channel_mapping.md``): ``"error"``
            refuses the city and names each signal with its reason; ``"skip"`` leaves them
            on the network's own program, listed in ``unmapped_signals``.
        cache_dir: Where converted scenarios are built.
        sumo_options: Extra SUMO command-line options.
        road_flows: Also count, each decision interval, the vehicles crossing both ends of
            every road of the controlled intersections (the ``"roads"`` group, see
            :mod:`mdrc_rl.envs.flows`): what a deployment's stop-bar and entry loops read.
            Off by default: it reads every road each simulated second.
        device: Torch device of the output tensors.

    Examples:
        >>> env = TrafficSignalEnv("grid2x2", episode_seconds=60)
        >>> td = env.rollout(10)
        >>> td["agents", "observation"].shape     # 4 decisions, 4 junctions, 12 channels, 2 features
        torch.Size([4, 4, 12, 2])
        >>> env.episode_metrics()["sim_seconds"]
        60.0
        >>> env.close()
    """

    def __init__(
        self,
        scenario,
        *,
        seed: int = 0,
        features: Sequence[str] = DEFAULT_FEATURES,
        n_phases: int = 4,
        decision_interval: int = 15,
        yellow: int = 5,
        episode_seconds: float | None = None,
        reward: str = "queue",
        reward_scale: float = 0.25,
        time_to_teleport: float = 300.0,
        emergency_share: float | None = None,
        unmappable: str = "error",
        cache_dir=None,
        sumo_options: Sequence[str] = (),
        road_flows: bool = False,
        device: str | torch.device = "cpu",
    ) -> None:
        self.features = check_features(features)
        self.phase_names = phase_names(n_phases)
        if not 0 <= yellow < decision_interval:
            raise ValueError(
                f"yellow ({yellow} s) must be >= 0 and shorter than the decision interval "
                f"({decision_interval} s)"
            )
        if unmappable not in UNMAPPABLE:
            raise ValueError(f"unmappable must be one of {UNMAPPABLE}, got {unmappable!r}")
        self.unmappable = unmappable
        if reward not in REWARDS:
            raise ValueError(f"unknown reward {reward!r}; expected one of {REWARDS}")
        from mdrc_rl.scenarios import load_scenario

        scenario = load_scenario(scenario, cache_dir, emergency_share=emergency_share, n_phases=n_phases)
        self.scenario = scenario
        self.decision_interval = int(decision_interval)
        self.yellow = int(yellow)
        # `0` is a value (refused below), not "the scenario's length".
        self.episode_seconds = float(scenario.duration if episode_seconds is None else episode_seconds)
        if not self.decision_interval <= self.episode_seconds <= MAX_EPISODE_SECONDS:
            raise ValueError(
                f"episode_seconds must be between one decision ({self.decision_interval} s) and "
                f"{MAX_EPISODE_SECONDS} s (a week), got {self.episode_seconds}"
            )
        if isinstance(seed, bool) or not 0 <= int(seed) <= MAX_SEED:
            raise ValueError(f"seed must be an integer in [0, {MAX_SEED}] (SUMO's seed range), got {seed}")
        self.reward_kind = reward
        self.reward_scale = float(reward_scale)
        self.time_to_teleport = float(time_to_teleport)
        self.sumo_options = tuple(sumo_options)
        if not isinstance(road_flows, bool):
            raise TypeError(f"road_flows must be True or False, got {road_flows!r}")
        self._road_flows = road_flows
        self._seed = int(seed)
        self._planned = scenario.planned_departures()
        self._emergency = {v for v, _, c in self._planned if c == EMERGENCY_CLASS}
        self._random_flows = dict(scenario.random_flows)

        self._sim = SumoSimulation()
        self._sim.start(self._sumo_args(), self._inputs)
        self._fresh = True
        self.last_episode_metrics: dict | None = None
        try:
            self._discover()
        except Exception:
            self._sim.close()
            raise
        super().__init__(device=device, batch_size=torch.Size(()))
        self._make_spec()

    # ------------------------------------------------------------------ set-up
    @property
    def _inputs(self) -> tuple:
        return self.scenario.input_files

    def _sumo_args(self) -> list[str]:
        s = self.scenario
        return [
            "sumo",
            "-n", str(s.net_file),
            "-r", ",".join(map(str, s.route_files)),
            *(["-a", ",".join(map(str, s.additional_files))] if s.additional_files else []),
            *(["--route-steps", "0"] if s.load_all_routes else []),
            "-b", str(int(s.begin)),
            "--seed", str(self._seed),
            "--step-length", "1",
            "--time-to-teleport", str(self.time_to_teleport),
            "--waiting-time-memory", str(int(self.episode_seconds) + 1),
            "--no-step-log", "true",
            "--no-warnings", "true",
            "--duration-log.disable", "true",
            *self.sumo_options,
        ]  # fmt: skip

    def _discover(self) -> None:
        """Read every traffic light's links and lanes and build the channel layout."""
        sumo = self._sim.sumo
        self.tls_ids = tuple(sorted(sumo.trafficlight.getIDList()))
        if not self.tls_ids:
            raise ValueError(
                f"scenario {self.scenario.name!r} has no traffic lights in {self.scenario.net_file}; "
                "expected a network with at least one <tlLogic>"
            )
        topologies: list[MovementTopology] = []
        lane_lengths: dict[str, float] = {}
        edge_lanes: dict[str, tuple[str, ...]] = {}
        for tls in self.tls_ids:
            links = []
            for index, group in enumerate(sumo.trafficlight.getControlledLinks(tls)):
                for in_lane, out_lane, _via in group:
                    for lane in (in_lane, out_lane):
                        if lane not in lane_lengths:
                            lane_lengths[lane] = sumo.lane.getLength(lane)
                    out_edge = sumo.lane.getEdgeID(out_lane)
                    if out_edge not in edge_lanes:
                        n = sumo.edge.getLaneNumber(out_edge)
                        edge_lanes[out_edge] = tuple(f"{out_edge}_{i}" for i in range(n))
                    links.append(
                        LinkGeometry(
                            index=index,
                            in_lane=in_lane,
                            out_lane=out_lane,
                            in_edge=sumo.lane.getEdgeID(in_lane),
                            out_edge=out_edge,
                            in_heading=heading_of(sumo.lane.getShape(in_lane), at_end=True),
                            out_heading=heading_of(sumo.lane.getShape(out_lane), at_end=False),
                        )
                    )
            topologies.append(movement_topology(tls, links))
        topologies = self._drop_unmappable(topologies)
        self.tls_ids = tuple(t.tls_id for t in topologies)
        self.topologies = tuple(topologies)
        # Where each intersection is: the mean stop-line point of its incoming lanes
        # (a joined traffic light spans several junctions, so no single node position).
        ends = [
            [sumo.lane.getShape(lane)[-1] for lanes in t.channel_in_lanes for lane in lanes]
            for t in topologies
        ]
        self.positions = torch.tensor(np.array([np.mean(e, axis=0) for e in ends]), dtype=torch.float32)
        self.n_agents = len(topologies)
        self.sensors = MovementSensors(topologies, self.features, lane_lengths, edge_lanes)
        self.flows = RoadFlowSensors(topologies, edge_lanes) if self._road_flows else None
        self.valid = torch.tensor(np.stack([t.valid for t in topologies]), dtype=torch.bool)
        self._green = [[t.green_state(p) for p in self.phase_names] for t in topologies]
        self._incoming_edges = tuple(sorted({lane.rsplit("_", 1)[0] for lane in self.sensors.in_lanes}))
        self._all_edges = tuple(sumo.edge.getIDList())
        # Rows: phases, columns: channels; 1 where the phase gives the channel green.
        self.phase_matrix = phase_matrix(self.phase_names)
        # A phase is available where it gives green to at least one existing movement.
        self.phase_available = phase_availability(self.valid, self.phase_matrix)

    def _drop_unmappable(self, topologies: list[MovementTopology]) -> list[MovementTopology]:
        """Refuse (``unmappable="error"``) or set aside (``"skip"``) the signals the layout cannot map.

        A skipped signal keeps the program of the network file, is not observed or
        controlled, and is listed in ``unmapped_signals`` (id -> reason) and in a warning.
        """
        problems = {t.tls_id: mapping_problem(t, len(self.phase_names)) for t in topologies}
        self.unmapped_signals = {tls: why for tls, why in problems.items() if why is not None}
        if not self.unmapped_signals:
            return topologies
        listing = "; ".join(f"signal {tls!r}: {why}" for tls, why in self.unmapped_signals.items())
        where = f"scenario {self.scenario.name!r} ({self.scenario.net_file})"
        kept = [t for t in topologies if t.tls_id not in self.unmapped_signals]
        if self.unmappable == "error" or not kept:
            hint = ("leave them on their own program with unmappable='skip' (config: scenario.unmappable=skip)"
                    if kept else "no signal of this network can be mapped")  # fmt: skip
            raise ValueError(f"{where}: {len(self.unmapped_signals)} signal(s) cannot be mapped to the 12 movement "
                             f"channels and benchmark phases: {listing}; {hint}")  # fmt: skip
        warnings.warn(f"{where}: these signals keep their own program and are not controlled: {listing}", stacklevel=3)
        return kept

    @property
    def upstream_channels(self) -> torch.Tensor:
        """Which movements of which intersection feed each approach, bool (N, 4, N, 12).

        ``upstream_channels[i, a, j, d]`` is True where channel ``d`` of intersection ``j``
        sends its traffic onto an incoming edge of approach ``a`` (W, E, N, S) of
        intersection ``i``: one of the channel's outgoing edges is one of the approach's
        incoming edges, so ``j`` is the signalized intersection at the other end of that
        edge. An approach with no True entry has no signalized intersection directly
        upstream: a boundary approach, or one reached through an unsignalized (or skipped)
        junction. Built from the channel layout, with no simulation call; a new tensor
        each time.

        Examples:
            >>> env = TrafficSignalEnv("grid2x2", episode_seconds=60)
            >>> up = env.upstream_channels
            >>> up.shape
            torch.Size([4, 4, 4, 12])
            >>> up.any(-1).any(-1).int().tolist()   # per junction, fed approaches W, E, N, S
            [[0, 1, 1, 0], [0, 1, 0, 1], [1, 0, 1, 0], [1, 0, 0, 1]]
            >>> up[0, 1].nonzero().tolist()   # 1_1's east approach: 2_1's westbound E_T, N_R, S_L
            [[2, 4], [2, 8], [2, 9]]
            >>> env.close()
        """
        feeds: dict[str, list[tuple[int, int]]] = {}  # edge -> (intersection, channel) sending onto it
        for j, topo in enumerate(self.topologies):
            for d, edges in enumerate(topo.channel_out_edges):
                for edge in edges:
                    feeds.setdefault(edge, []).append((j, d))
        relation = torch.zeros(self.n_agents, len(APPROACHES), self.n_agents, N_CHANNELS, dtype=torch.bool)
        for i, topo in enumerate(self.topologies):
            for c, lanes in enumerate(topo.channel_in_lanes):
                for edge in {lane.rsplit("_", 1)[0] for lane in lanes}:  # a SUMO lane id is <edge>_<index>
                    for j, d in feeds.get(edge, ()):
                        relation[i, c // 3, j, d] = True  # channel = 3 * approach + turn
        return relation

    def _make_spec(self) -> None:
        assign_specs(self, self.n_agents, len(self.features), len(self.phase_names),
                     n_roads=None if self.flows is None else self.flows.n_roads)  # fmt: skip

    def _set_seed(self, seed: int | None) -> None:
        # SUMO draws its randomness from --seed; it takes effect at the next reset.
        if seed is not None:
            self._seed = int(seed)

    # ------------------------------------------------------------------ dynamics
    @property
    def sim_time(self) -> float:
        """Seconds since the episode began."""
        return self._sim.sumo.simulation.getTime() - self.scenario.begin

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if not self._sim.is_open:
            raise RuntimeError("this env has been closed; create a new one")
        if not self._fresh:
            self._sim.start(self._sumo_args(), self._inputs)
        self._fresh = False
        sumo = self._sim.sumo
        self.metrics = EpisodeMetrics(
            self._planned, self.scenario.begin, self.scenario.begin + self.episode_seconds
        )
        self._phase = np.zeros(self.n_agents, dtype=np.int64)
        try:
            for i, tls in enumerate(self.tls_ids):
                sumo.trafficlight.setRedYellowGreenState(tls, self._green[i][0])
            values = self.sensors.read(sumo)
            if self.flows is not None:
                self.flows.start(sumo)
        except self._sim.errors as err:
            raise self._sim.guard(err, "reset") from err
        return self._observation(values, reward=None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION)
        action = np.asarray(action.detach().cpu().reshape(-1), dtype=np.int64)
        if action.shape != (self.n_agents,):
            raise ValueError(
                f"action must hold one phase per intersection, shape ({self.n_agents},), "
                f"got {tuple(action.shape)}"
            )
        if (action < 0).any() or (action >= len(self.phase_names)).any():
            raise ValueError(
                f"actions must be phase indices in [0, {len(self.phase_names)}), got "
                f"{sorted(set(action.tolist()))}"
            )
        sumo = self._sim.sumo
        try:
            changing = np.flatnonzero(action != self._phase)
            green_seconds = self.decision_interval
            if changing.size and self.yellow:
                for i in changing:
                    old, new = self.phase_names[self._phase[i]], self.phase_names[action[i]]
                    state = self.topologies[i].yellow_state(old, new)
                    sumo.trafficlight.setRedYellowGreenState(self.tls_ids[i], state)
                self._simulate(self.yellow)
                green_seconds -= self.yellow
            for i in changing:
                sumo.trafficlight.setRedYellowGreenState(self.tls_ids[i], self._green[i][action[i]])
            self._phase = action
            self._simulate(green_seconds)
            values = self.sensors.read(sumo)
        except self._sim.errors as err:
            raise self._sim.guard(err, f"step at t={self.metrics.time}") from err
        return self._observation(values, reward=self._reward(values))

    def _simulate(self, seconds: int) -> None:
        sumo = self._sim.sumo
        edge = sumo.edge
        simulation = sumo.simulation
        for _ in range(int(seconds)):
            sumo.simulationStep()
            departed, arrived = simulation.getDepartedIDList(), simulation.getArrivedIDList()
            if self.flows is not None:
                self.flows.observe(sumo, departed, arrived)
            # SUMO stamps a step's departures and arrivals with the time the step began.
            self.metrics.record_step(
                simulation.getTime() - 1.0,
                departed,
                arrived,
                halting=sum(map(edge.getLastStepHaltingNumber, self._all_edges)),
                on_incoming=sum(map(edge.getLastStepVehicleNumber, self._incoming_edges)),
                teleports=simulation.getStartingTeleportNumber(),
            )
            if self._random_flows:
                self._plan_random_flows(simulation.getTime() - 1.0, simulation.getLoadedIDList())
            if self._emergency:
                self._track_emergency()

    def _plan_random_flows(self, time: float, loaded) -> None:
        """Add the vehicles SUMO just created for a random flow to the plan (see :mod:`.demand`)."""
        for vid in loaded:
            vclass = self._random_flows.get(vid.rpartition(".")[0])
            if vclass is not None:
                self.metrics.plan(vid, time, vclass)
                if vclass == EMERGENCY_CLASS:
                    self._emergency.add(vid)

    def _track_emergency(self) -> None:
        vehicle = self._sim.sumo.vehicle
        present = [v for v in vehicle.getIDList() if v in self._emergency]
        self.metrics.record_emergency_waiting(
            {v: vehicle.getAccumulatedWaitingTime(v) for v in present}
        )

    def _reward(self, values: dict[str, np.ndarray]) -> np.ndarray:
        if self.reward_kind == "queue":
            per_agent = values["intersection_queue"]
        else:
            per_agent = np.abs(values["intersection_pressure"])
        return -self.reward_scale * per_agent

    def _observation(self, values: dict[str, np.ndarray], reward) -> TensorDictBase:
        self.metrics.record_decision(float(values["intersection_queue"].sum()))
        phase = torch.zeros(self.n_agents, MAX_PHASES)
        phase[torch.arange(self.n_agents), torch.as_tensor(self._phase)] = 1.0
        sim_time = self.sim_time
        done = torch.tensor([sim_time >= self.episode_seconds - 1e-6])
        if done.item():
            # Kept past the next reset, which a collector performs right away.
            self.last_episode_metrics = self.metrics.summary()
        agents = {
            "observation": torch.as_tensor(self.sensors.stack(values), dtype=torch.float32),
            "phase": phase,
            "valid": self.valid.clone(),
        }
        if reward is not None:
            agents["reward"] = torch.as_tensor(reward, dtype=torch.float32).unsqueeze(-1)
        out = TensorDict(
            {
                keys.AGENTS: TensorDict(agents, batch_size=(self.n_agents,)),
                keys.SIM_TIME: torch.tensor(int(round(sim_time))),
                keys.DONE: done,
                keys.TERMINATED: torch.zeros(1, dtype=torch.bool),
                keys.TRUNCATED: done.clone(),
            },
            batch_size=(),
            device=self.device,
        )
        if self.flows is not None:
            roads = {**self.flows.read(), **self.flows.relations()}
            out[keys.ROADS] = TensorDict({k: torch.as_tensor(v) for k, v in roads.items()},
                                         batch_size=(self.flows.n_roads,), device=self.device)  # fmt: skip
        return out

    # ------------------------------------------------------------------ results
    def episode_metrics(self) -> dict:
        """Metrics of the current (or just finished) episode, see :mod:`.metrics`.

        ``last_episode_metrics`` keeps those of the last finished episode after a reset.
        """
        return self.metrics.summary()

    def close(self, *, raise_if_closed: bool = True) -> None:
        self._sim.close()
        try:
            super().close(raise_if_closed=raise_if_closed)
        except TypeError:
            super().close()

    def __del__(self) -> None:  # pragma: no cover - interpreter shutdown order varies
        sim = self.__dict__.get("_sim")
        if sim is not None:
            with contextlib.suppress(Exception):
                sim.close()

"""One cycle of the recovery service, in process: readings in, a validated phase per intersection out.

:class:`RecoveryPipeline` holds what a deployment runs between the field's sensors and its signal controller: the
defense (the sanity check and MDRC, as ``defense=`` builds it), the unchanged controller, and the signal plan
check (:class:`~mdrc_rl.serving.plan.PlanGuard`). It is built from a scenario: the scenario's env is opened once,
to learn the layout (the signals, their channels and available phases, the roads' static structure) and to build
the controller and the plan, then closed; the service itself runs no simulation.

The defense and the controller see exactly what they see in :func:`~mdrc_rl.runs.episode.run_episode`: the
readings enter a :class:`ReadingEnv`, a TorchRL env whose observations are the readings the field sent, and the
defense is a transform of it, so its reset and step semantics (the recovered history, the checks' state) are
TorchRL's, as in the closed loop. The phase the controller is conditioned on is the one the plan check last let
through. A cycle's steps:

1. :meth:`RecoveryPipeline.check` refuses an unusable reading (``ValueError`` naming what is wrong: shapes, ids,
   times, non-numbers where numbers go); the sanity check of the defense flags what is physically impossible
   (NaN, negative, absurd counts) as failed sensors, which the recovery then inpaints;
2. the defense recovers the state, the controller recommends a phase per intersection;
3. the plan check turns the recommendation into what the plan allows (:class:`~mdrc_rl.serving.plan.Decision`).

:meth:`RecoveryPipeline.hold` is the safe fallback the service answers with when a cycle fails or is too slow:
the current phases, through the same plan check (so a phase held past its maximum green still moves on).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, EnvBase, TransformedEnv

from mdrc_rl import keys
from mdrc_rl.serving.plan import Decision, PlanGuard, SignalPlan

#: The road-flow entries the field sends each cycle (per road, in the layout's road order); the static ones
#: (``upstream``, ``downstream``, ``approach``, ``feeders``, ``lanes``) are the layout's.
ROAD_READINGS = ("on", "entered", "left", "departed", "arrived", "teleported_in", "teleported_out")
#: Largest count a road-flow entry may hold (vehicles on or through a road in one decision).
MAX_ROAD_COUNT = 100_000


class ReadingEnv(EnvBase):
    """A TorchRL env whose reset and step return the reading last fed: the service's stand-in for the simulator.

    Its specs are the layout env's, so the defense transforms built for that env take it unchanged, and so are the
    static facts the transforms read from their env at reset (the feature names; the sensors' lanes and the
    network file, from which the sanity check's capacity bounds come); the action a step is given is not applied
    (the field applies the validated phase).
    """

    def __init__(self, template: TensorDictBase, specs_from: EnvBase) -> None:
        super().__init__(batch_size=torch.Size([]))
        self.features = tuple(specs_from.features)
        self.sensors, self.scenario = specs_from.sensors, specs_from.scenario
        self.full_observation_spec = specs_from.full_observation_spec.clone()
        self.full_action_spec = specs_from.full_action_spec.clone()
        self.full_reward_spec = specs_from.full_reward_spec.clone()
        self.full_done_spec = specs_from.full_done_spec.clone()
        self._template = template.clone()
        self._reading: TensorDictBase | None = None

    def feed(self, reading: TensorDictBase) -> None:
        self._reading = reading

    def _reset(self, tensordict=None, **kwargs) -> TensorDictBase:
        return self._reading.clone()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self._reading.clone()
        out.set(keys.REWARD, torch.zeros(self._template.get(keys.VALID).shape[0], 1))
        return out

    def _set_seed(self, seed):
        return seed


@dataclasses.dataclass
class CycleResult:
    """What one cycle decided, and how long the defense and the controller took (ms)."""

    decisions: list[Decision]
    recommended: list[int]
    recovered: torch.Tensor
    received: torch.Tensor
    sensor_mask: torch.Tensor | None
    ms: float


class RecoveryPipeline:
    """The defense, the controller and the plan check of one city (module docstring).

    Args:
        scenario: The city (a name, its files, or a scenario mapping), as ``mdrc simulate`` takes it.
        controller: The controller's name or config (``{"name": ..., "checkpoint": ...}``).
        defense: A defense config or spec (``"mdrc"``: the deployable default).
        plan: The signal plan; None: the scenario's (:meth:`~mdrc_rl.serving.plan.SignalPlan.from_env`).
        max_green: The plan's longest green when it comes from the scenario (s; None: no limit).
        seed: Seed of the defense's draws.
        env: Env settings of the scenario (``decision_interval``, ``yellow``, ``features``).
    """

    def __init__(self, scenario, controller="advanced_max_pressure", defense="mdrc", plan: SignalPlan | None = None,
                 max_green: float | None = None, seed: int = 0, **env) -> None:  # fmt: skip
        from mdrc_rl.configs import option_from_spec
        from mdrc_rl.envs import TrafficSignalEnv
        from mdrc_rl.runs.episode import controller_policy, episode_features
        from mdrc_rl.transforms.attacks.factory import as_config_dict
        from mdrc_rl.transforms.defense_factory import needs_road_flows

        defense_cfg = as_config_dict(option_from_spec("defense", defense) if isinstance(defense, str) else defense)
        controller_cfg = {"name": controller} if isinstance(controller, str) else dict(controller)
        features = episode_features(controller_cfg["name"], env.pop("features", None) or ("pressure", "running"))
        self.road_flows = needs_road_flows(defense_cfg, None)
        layout = TrafficSignalEnv(scenario, seed=seed, features=features, road_flows=self.road_flows, **env)
        try:
            template = layout.reset()
            self.policy = controller_policy(controller_cfg, layout)
            self.plan = plan or SignalPlan.from_env(layout, max_green=max_green)
            self.ids = tuple(layout.tls_ids)
            self.features = tuple(features)
            self.decision_interval = float(layout.decision_interval)
            self._reading_env = ReadingEnv(template, layout)
        finally:
            layout.close()
        if tuple(self.plan.ids) != self.ids:
            raise ValueError(f"the plan names intersections {list(self.plan.ids)}, the scenario {list(self.ids)}")
        self._template = template
        self.defense_cfg, self.controller_cfg = defense_cfg, controller_cfg
        self._build(seed)
        self.guard: PlanGuard | None = None
        self._last_time: float | None = None
        self._td: TensorDictBase | None = None

    @property
    def started(self) -> bool:
        return self.guard is not None

    def restart(self, seed: int | None = None) -> None:
        """Forget the signals' state and the defense's history: the next reading starts a new run (its time may
        begin again), as a field device starting over would. With ``seed``, the defense is built again with that
        seed for its draws (RePaint's noise, a randomized recovery), as ``run_episode`` builds one per episode: a
        run on a seed then recovers what the in-process episode of that seed recovers."""
        if seed is not None:
            self._build(int(seed))
        self.guard, self._td, self._last_time = None, None, None

    def _build(self, seed: int) -> None:
        from mdrc_rl.transforms.defense_factory import make_defense, sanity_check_of
        from mdrc_rl.transforms.sanity import AbsurdReadingClamp

        defense_t = make_defense(self.defense_cfg, self.features, seed=seed)
        stages = [] if defense_t is None else [defense_t]
        check = None if defense_t is None else sanity_check_of(defense_t)
        if check is None or not {"absurd", "over_capacity"} & set(check.checks):
            stages.append(AbsurdReadingClamp(self.features))  # as run_episode: nothing absurd reaches the controller
        self.defense, self.seed = defense_t, seed
        self.env = TransformedEnv(self._reading_env, Compose(*stages))

    # ------------------------------------------------------------------ input
    def check(self, reading: Mapping) -> dict:
        """The reading as tensors, or ``ValueError`` saying what is wrong with it.

        A reading is ``{"time": s, "observation": (N, 12, F) numbers, "ids": [N signal ids] (optional, in the
        layout's order), "sensor_ok": (N, 12) booleans (optional), "roads": {entry: (R,) counts} (the defense reads
        the road loops: every entry of :data:`ROAD_READINGS`), "phases": [the phase each signal shows] (optional:
        where a new run, or a restarted service, takes the signals' state from)}``. Non-finite and negative sensor values are let
        through to the sanity check (it flags them as failed sensors); a time must be finite and later than the
        last cycle's (a duplicate or an out-of-order reading is refused).
        """
        if not isinstance(reading, Mapping):
            raise ValueError(f"a reading is a JSON object, got {type(reading).__name__}")
        unknown = set(reading) - {"time", "observation", "ids", "sensor_ok", "roads", "phases"}
        if unknown:
            raise ValueError(f"unknown fields {sorted(unknown)}; expected time, observation, ids, sensor_ok, roads, phases")
        now = reading.get("time")
        if isinstance(now, bool) or not isinstance(now, (int, float)) or not math.isfinite(now):
            raise ValueError(f"time must be a finite number of seconds, got {now!r}")
        if self._last_time is not None and now <= self._last_time:
            what = "a duplicate of" if now == self._last_time else "older than"
            raise ValueError(f"time {now} is {what} the last cycle's ({self._last_time}); readings must come in order")
        if "ids" in reading and list(reading["ids"]) != list(self.ids):
            raise ValueError(f"ids must be the signals {list(self.ids)} in this order, got {reading['ids']}")
        n, f = len(self.ids), len(self.features)
        observation = _tensor(reading.get("observation"), (n, 12, f), "observation", torch.float32)
        out = {"time": float(now), "observation": observation}
        if reading.get("phases") is not None:  # what the field shows: where a new run (or a restarted service) starts
            shown = reading["phases"]
            if not isinstance(shown, list) or len(shown) != n or not all(isinstance(p, int) and not isinstance(p, bool) for p in shown):
                raise ValueError(f"phases must be the phase index each of the {n} signals shows, got {shown!r}")
            # a phase out of the plan (an env's initial green of an unavailable phase) starts from the plan's first
            out["phases"] = [p if p in row else row[0] for p, row in zip(shown, self.plan.phases, strict=True)]
        if reading.get("sensor_ok") is not None:
            ok = _tensor(reading["sensor_ok"], (n, 12), "sensor_ok", torch.float32, booleans=True)
            if not bool(((ok == 0) | (ok == 1)).all()):
                raise ValueError("sensor_ok must hold true/false (or 1/0) per channel")
            out["sensor_ok"] = ok.bool()
        if self.road_flows:
            roads = reading.get("roads")
            if not isinstance(roads, Mapping) or set(roads) != set(ROAD_READINGS):
                got = sorted(roads) if isinstance(roads, Mapping) else roads
                raise ValueError(f"this defense reads the road loops: roads must hold {list(ROAD_READINGS)}, got {got}")
            r = self._template.get("roads").batch_size[0]
            out["roads"] = {}
            for name in ROAD_READINGS:
                value = _tensor(roads[name], (r,), f"roads.{name}", torch.float64)
                if not bool(torch.isfinite(value).all()) or bool((value < 0).any()) or bool((value > MAX_ROAD_COUNT).any()) \
                        or not bool((value == value.round()).all()):  # fmt: skip
                    raise ValueError(f"roads.{name} must hold whole vehicle counts in [0, {MAX_ROAD_COUNT}]")
                out["roads"][name] = value.long()
        return out

    # ------------------------------------------------------------------ the cycle
    def cycle(self, reading: Mapping) -> CycleResult:
        """Check the reading, recover, decide and validate (``ValueError``: an unusable reading, nothing changed)."""
        checked = self.check(reading)
        recommended, out, ms = self.recommend(checked)
        return self.decide(checked, recommended, out, ms)

    def recommend(self, checked: dict) -> tuple[list[int], TensorDictBase, float]:
        """The defense and the controller on a checked reading: the recommended phases, what the controller saw,
        and the milliseconds it took. The service runs it off its event loop, under a deadline; the defense's state
        (its recovered history) advances with every reading it is given, answered in time or not."""
        started = time.perf_counter()
        td = self._reading_td(checked)
        self._reading_env.feed(td)
        with torch.no_grad():
            if self._td is None:
                out = self.env.reset()
            else:
                out = self.env.step(self._td.set(keys.ACTION, self._action))["next"]
            out = self.policy(out)
        self._td = out
        recommended = [int(a) for a in out.get(keys.ACTION).reshape(-1).tolist()]
        return recommended, out, 1e3 * (time.perf_counter() - started)

    def decide(self, checked: dict, recommended: Sequence[int], out: TensorDictBase, ms: float) -> CycleResult:
        """The plan check of a recommendation, which becomes the phases sent (and what the next cycle is conditioned on)."""
        decisions = self._guard(checked["time"], checked.get("phases")).decide(recommended, checked["time"])
        self._sent(decisions, checked["time"])
        mask = out.get(keys.SENSOR_MASK, None)
        return CycleResult(decisions, list(recommended), out.get(keys.OBSERVATION).clone(), checked["observation"],
                           None if mask is None else mask.clone(), ms)  # fmt: skip

    def hold(self, now: float, shown: Sequence[int] | None = None) -> list[Decision]:
        """The safe fallback at ``now``: the current phases kept, through the plan check (so a phase held past its
        maximum green still moves on, and a clearance under way completes)."""
        if self._last_time is not None and now <= self._last_time:
            now = self._last_time  # a fallback never moves the clock back
        guard = self._guard(now, shown)
        decisions = guard.decide(guard.current(), now)
        self._sent(decisions, now)
        return decisions

    def _guard(self, now: float, shown: Sequence[int] | None = None) -> PlanGuard:
        if self.guard is None:
            self.guard = PlanGuard(self.plan, start=now, phases=shown)
        return self.guard

    def _sent(self, decisions: Sequence[Decision], now: float) -> None:
        self._action = torch.tensor([d.phase for d in decisions], dtype=torch.long)
        self._last_time = now

    def _reading_td(self, checked: dict) -> TensorDictBase:
        td = self._template.clone()
        td.set(keys.OBSERVATION, checked["observation"])
        if self.guard is not None:
            phases = self.guard.current()
        else:
            phases = checked.get("phases") or [row[0] for row in self.plan.phases]
        td.set(keys.PHASE, torch.nn.functional.one_hot(torch.tensor(phases), 8).float())
        if "sensor_ok" in checked:
            td.set(keys.SENSOR_MASK, checked["sensor_ok"] & td.get(keys.VALID))
        for name, value in checked.get("roads", {}).items():
            td.set(("roads", name), value)
        td.set("sim_time", torch.tensor(int(checked["time"])))
        for key in ("done", "terminated", "truncated"):
            td.set(key, torch.zeros(1, dtype=torch.bool))
        return td


def _tensor(value, shape: Sequence[int], name: str, dtype, booleans: bool = False) -> torch.Tensor:
    """``value`` (nested lists of numbers, or of true/false with ``booleans``; ``null`` read as NaN) as a tensor
    of ``shape``, or ``ValueError``."""
    if value is None:
        raise ValueError(f"{name} is missing; expected shape {tuple(shape)}")
    try:
        out = torch.tensor(_nulls_as_nan(value, booleans), dtype=dtype)
    except (TypeError, ValueError, RuntimeError, OverflowError) as err:
        raise ValueError(f"{name} must be numbers of shape {tuple(shape)}: {err}") from err
    if tuple(out.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(out.shape)}")
    return out


def _nulls_as_nan(value, booleans: bool = False):
    if value is None:
        return math.nan
    if isinstance(value, (list, tuple)):
        return [_nulls_as_nan(v, booleans) for v in value]
    if isinstance(value, (str, bytes, dict)) or (isinstance(value, bool) and not booleans):
        raise TypeError(f"{value!r} is not a number")
    return value


def reading_from(td: TensorDictBase, now: float, road_flows: bool, ids: Sequence[str] | None = None,
                 phases: Sequence[int] | None = None) -> dict:  # fmt: skip
    """The reading a field device sends for an env's TensorDict (the observation, the sensor-health flags when the
    TensorDict has a sensor mask, the road loops when asked, the phases it shows when given)."""
    out = {"time": float(now), "observation": td.get(keys.OBSERVATION).tolist()}
    mask = td.get(keys.SENSOR_MASK, None)
    if mask is not None:  # a fault detector's verdict on the field side travels as the sensor-health flags
        out["sensor_ok"] = mask.bool().tolist()
    if phases is not None:
        out["phases"] = [int(p) for p in phases]
    if ids is not None:
        out["ids"] = list(ids)
    if road_flows:
        out["roads"] = {name: td.get(("roads", name)).tolist() for name in ROAD_READINGS}
    return out


__all__ = ["ROAD_READINGS", "CycleResult", "ReadingEnv", "RecoveryPipeline", "reading_from"]

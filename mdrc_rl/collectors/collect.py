"""Multi-city offline collection with TorchRL collectors into one on-disk buffer per city.

:func:`collect_city` runs one episode per missing seed of one city, each with a
:class:`torchrl.collectors.Collector` whose one batch is the whole episode, and writes each
finished episode to the city's :class:`~mdrc_rl.collectors.buffers.CityBuffer` at once: a
killed collection resumes with the episodes it lacks. Under an attack the controller acts on
the attacked observation and the buffer keeps the clean copy. With ``epsilon`` > 0 each
intersection takes a random *available* phase with that probability
(:class:`AvailablePhaseExploration`, seeded from the episode seed).

:func:`collect` runs several cities at once, each in its own process (libsumo holds one
simulation per process): a ``spawn`` process pool (``backend="process"``), or Ray tasks on
a local or connected Ray instance (``backend="ray"``, the optional extra ``mdrc_rl[ray]``).

A worker process dies with the process that started it: on Linux the kernel sends it SIGKILL
when its parent dies (``PR_SET_PDEATHSIG``, set as it starts), and everywhere it checks
before each episode that its parent is still the one that started it (so a ``kill -9`` of
``mdrc collect`` leaves no orphan writing episodes). A local Ray instance started here dies
with its driver the same way (Ray starts its processes sharing the driver's fate); on a
connected instance Ray ends a dead driver's tasks. Each city's buffer has one writer at a
time (its writer lock, :meth:`CityBuffer.create`).
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tqdm.auto import tqdm

from mdrc_rl import keys
from mdrc_rl.collectors.buffers import CityBuffer, episode_name, episode_rows, episode_settings
from mdrc_rl.envs import DEFAULT_FEATURES

BACKENDS = ("process", "ray")
DEFAULT_ROOT = "runs/buffers"
RAY_MISSING = "backend='ray' needs Ray, the optional extra: pip install 'mdrc_rl[ray]'"


class AvailablePhaseExploration(TensorDictModuleBase):
    """A policy whose action, per intersection with probability ``epsilon``, is a random available phase.

    The random phase is uniform over the intersection's available phases
    (``env.phase_available``), never one that gives green to no existing movement. Writes
    ``("agents", "explored")``. The draws of a decision come from a generator seeded with
    ``(seed, sim_time)`` (a call counter when the input has no ``sim_time``), so an extra
    call, such as the dry run a TorchRL collector makes on the first observation, changes
    no later draw.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> greedy = TensorDictModule(lambda o: torch.zeros(o.shape[0], dtype=torch.long),
        ...                           in_keys=[("agents", "observation")], out_keys=[("agents", "action")])
        >>> available = torch.tensor([[True, False, True, False]] * 3)
        >>> policy = AvailablePhaseExploration(greedy, available, epsilon=1.0, seed=0)
        >>> td = TensorDict({"agents": TensorDict({"observation": torch.zeros(3, 12, 2)}, [3])})
        >>> sorted(set(policy(td)["agents", "action"].tolist()) - {0, 2})
        []
    """

    def __init__(self, policy, phase_available: torch.Tensor, epsilon: float, seed: int) -> None:
        super().__init__()
        if not 0.0 <= float(epsilon) <= 1.0:
            raise ValueError(f"epsilon must be a probability in [0, 1], got {epsilon}")
        available = torch.as_tensor(phase_available, dtype=torch.bool)
        if available.ndim != 2 or not available.any(-1).all():
            raise ValueError(f"phase_available must be (N, n_phases) with an available phase per intersection, got {available}")
        self.policy = policy
        self.available = available
        self.epsilon = float(epsilon)
        self.seed, self.calls = int(seed), 0
        self.in_keys = list(dict.fromkeys([*policy.in_keys, keys.SIM_TIME]))
        self.out_keys = [*policy.out_keys, keys.EXPLORED]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.policy(tensordict)
        action = tensordict.get(keys.ACTION)
        n = self.available.shape[0]
        explored = torch.zeros(n, dtype=torch.bool)
        clock = tensordict.get(keys.SIM_TIME, None)
        self.calls += 1
        if self.epsilon > 0:
            step = int(clock) if clock is not None else self.calls
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + step)
            explored = torch.rand(n, generator=g) < self.epsilon
            random = torch.multinomial(self.available.float(), 1, generator=g).squeeze(-1)
            action = torch.where(explored, random.to(action.device), action)
        tensordict.set(keys.ACTION, action)
        tensordict.set(keys.EXPLORED, explored.to(action.device))
        return tensordict


def collect_city(
    scenario,
    controller="advanced_max_pressure",
    seeds: Sequence[int] = (0,),
    *,
    epsilon: float = 0.0,
    attack=None,
    features: Sequence[str] = DEFAULT_FEATURES,
    episode_seconds: float | None = None,
    env: Mapping | None = None,
    root: str | Path = DEFAULT_ROOT,
    progress: bool = True,
    position: int | None = None,
) -> CityBuffer:
    """Collect the missing episodes (one per seed) of one city into its buffer ``<root>/<city>/``.

    Args:
        scenario: Anything :func:`mdrc_rl.scenarios.load_scenario` takes (name, files, mapping).
        controller: A controller name, or a mapping with ``name`` and ``checkpoint`` /
            ``transfer_from`` (see :func:`mdrc_rl.runs.grid.controller_identity`).
        seeds: One episode per seed (SUMO's seed; attack and exploration draws too).
        epsilon: Probability that an intersection takes a random available phase.
        attack: None (clean), an attack config mapping or spec (``"gaussian:scale=3.5"``).
        features: The features stored (the env also observes what the controller reads).
        episode_seconds: Episode length; None: the scenario's.
        env: Other :class:`~mdrc_rl.configs.groups.EnvConfig` settings.
        root: The folder holding one buffer per city.
        progress: Progress bars (episodes, and decisions within each).
        position: The progress bars' line (one per city when several run at once).

    Returns:
        The city's buffer.

    Raises:
        ValueError: bad settings, or a buffer of other settings at ``<root>/<city>``.
    """
    with CityBuffer.create(root, scenario, features=features, env=_env_settings(env, episode_seconds)) as buffer:
        wanted = [episode_settings(controller, buffer.city, seed, epsilon, attack) for seed in seeds]
        missing = [s for s in wanted if not buffer.is_intact(episode_name(s))]
        bar = tqdm(total=len(wanted), initial=len(wanted) - len(missing), desc=f"collect {buffer.city}", unit="episode",
                   disable=not progress, position=position, leave=position is None)  # fmt: skip
        for settings in missing:
            _exit_if_orphaned()
            start = time.perf_counter()
            rows, metrics = collect_episode(buffer, controller, settings, progress=progress, position=position)
            _exit_if_orphaned()
            buffer.add_episode(settings, rows, {"wall_seconds": time.perf_counter() - start, "metrics": metrics})
            bar.update(1)
        bar.close()
    return buffer


def _env_settings(env: Mapping | None, episode_seconds: float | None) -> dict:
    return {**dict(env or {}), **({} if episode_seconds is None else {"episode_seconds": episode_seconds})}


def collect_episode(buffer: CityBuffer, controller, settings: Mapping, progress: bool = False,
                    position: int | None = None) -> tuple[TensorDictBase, dict]:  # fmt: skip
    """One episode of ``settings`` with a TorchRL :class:`~torchrl.collectors.Collector`: its rows and metrics."""
    from torchrl.collectors import Collector
    from torchrl.envs import TransformedEnv

    from mdrc_rl.envs import TrafficSignalEnv
    from mdrc_rl.runs.episode import episode_features
    from mdrc_rl.runs.grid import resolve_controller, scenario_spec
    from mdrc_rl.transforms import make_attack

    scenario, features = buffer.settings["scenario"], list(buffer.features)
    controller_cfg = resolve_controller(controller)
    env_features = episode_features(controller_cfg["name"], features)
    seed = int(settings["seed"])
    base = TrafficSignalEnv(scenario_spec(scenario), seed=seed, features=env_features,
                            unmappable=scenario.get("unmappable", "error"), **buffer.settings["env"])  # fmt: skip
    env = base
    try:
        policy = _make_policy(controller_cfg, base)
        attack = make_attack(settings["attack"], policy=policy, seed=seed) if settings["attack"] else None
        if attack is not None:
            env = TransformedEnv(base, attack)
        steps = math.ceil(base.episode_seconds / base.decision_interval)  # the env is done at the first decision past the end
        desc = f"{buffer.city} {episode_name(settings).split('--')[0]}"
        with tqdm(total=steps, desc=desc, unit="dec", disable=not progress, position=position, leave=False) as bar:
            explorer = AvailablePhaseExploration(policy, base.phase_available, settings["epsilon"], seed)
            ticking = _DecisionProgress(explorer, bar, base.decision_interval)
            # One batch = the whole episode: frames are decisions of the unbatched env.
            collector = Collector(env, ticking, frames_per_batch=steps, total_frames=steps,
                                  auto_register_policy_transforms=False)  # fmt: skip
            batch = next(iter(collector))
            collector.shutdown()
        metrics = dict(base.last_episode_metrics or {})
    finally:
        env.close(raise_if_closed=False)
    return _rows_of(batch, len(features), base.valid, desc), metrics


class _DecisionProgress(TensorDictModuleBase):
    """Runs ``policy`` and moves a progress bar to the decision the observation's clock says."""

    def __init__(self, policy, bar, interval: int) -> None:
        super().__init__()
        self.policy, self.bar, self.interval = policy, bar, int(interval)
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.policy(tensordict)
        decision = int(tensordict.get(keys.SIM_TIME)) // self.interval + 1
        if decision > self.bar.n:
            self.bar.update(decision - self.bar.n)
        return out


def _make_policy(cfg: Mapping, env):
    """The controller module a resolved controller config asks for (shipped, from a file, or transferred)."""
    from mdrc_rl.controllers import make_controller
    from mdrc_rl.controllers.learned import load_controller

    if cfg.get("checkpoint"):
        return load_controller(cfg["name"], path=cfg["checkpoint"], env=env)
    return make_controller(cfg["name"], env, transfer_from=cfg.get("transfer_from"))


def _rows_of(batch: TensorDictBase, n_features: int, valid: torch.Tensor, what: str) -> TensorDictBase:
    """A collector batch of one whole episode (T,) as buffer rows (T, N), clean states only."""
    done = batch.get((keys.NEXT, keys.DONE)).reshape(-1)
    if not (bool(done[-1]) and not bool(done[:-1].any())) or int(batch.get(keys.SIM_TIME)[0]) != 0:
        raise ValueError(f"{what}: the collector's batch is not one whole episode (done at {done.nonzero().flatten().tolist()})")
    clean = keys.OBSERVATION_CLEAN if keys.OBSERVATION_CLEAN in batch.keys(include_nested=True) else keys.OBSERVATION
    agents = batch.get(keys.AGENTS)
    return episode_rows(
        states=batch.get(clean)[..., :n_features],
        next_states=batch.get((keys.NEXT, *clean))[..., :n_features],
        phases=agents.get("phase"),
        actions=batch.get(keys.ACTION),
        explored=batch.get(keys.EXPLORED),
        valid=valid,
    )


# ---------------------------------------------------------------------------- many cities
#: The pid of the process that started this worker (None outside a worker of :func:`worker_pool`).
_PARENT_PID: int | None = None
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _die_with_parent(parent_pid: int) -> None:
    """A worker's initializer: be killed when the parent dies (Linux), and exit now if it already has."""
    import signal

    global _PARENT_PID
    _PARENT_PID = parent_pid
    if sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed: a worker would outlive its parent")
    _exit_if_orphaned()  # the parent died before the signal was asked for


def _exit_if_orphaned() -> None:
    """In a worker whose parent has died, exit at once (no episode is written by an orphan)."""
    if _PARENT_PID is not None and os.getppid() != _PARENT_PID:
        os._exit(1)


def worker_pool(workers: int, tasks_per_worker: int | None = None):
    """A ``spawn`` process pool whose workers die with this process (see the module docstring); a worker is replaced
    after ``tasks_per_worker`` tasks (None: kept)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    context = multiprocessing.get_context("spawn")  # a fresh interpreter: no inherited libsumo state
    return ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_die_with_parent,
                               initargs=(os.getpid(),), max_tasks_per_child=tasks_per_worker)  # fmt: skip


def _collect_task(kwargs: dict) -> dict:
    """Run :func:`collect_city` in a worker process: the buffer's summary, with the worker's pid and times."""
    torch.set_num_threads(1)  # one city per core: SUMO and a small policy
    started = time.time()
    summary = collect_city(**kwargs).summary()
    return {**summary, "pid": os.getpid(), "started": started, "finished": time.time()}


def collect(
    cities: Sequence,
    controller="advanced_max_pressure",
    seeds: Sequence[int] = (0,),
    *,
    epsilon: float = 0.0,
    attack=None,
    features: Sequence[str] = DEFAULT_FEATURES,
    episode_seconds: float | None = None,
    env: Mapping | None = None,
    root: str | Path = DEFAULT_ROOT,
    workers: int = 2,
    backend: str = "process",
    progress: bool = True,
) -> dict[str, dict]:
    """Collect several cities at once, each in its own process, into ``<root>/<city>/``.

    The arguments are those of :func:`collect_city`, for every city, and:

    Args:
        cities: Scenarios (names, files or mappings), each with a distinct short name.
        workers: Cities collected at the same time (one process each).
        backend: ``"process"`` (a ``spawn`` process pool) or ``"ray"`` (one Ray task per
            city, on the running Ray instance or a local one started here with ``workers`` CPUs).

    Returns:
        Per city (short name, in the order given): :meth:`CityBuffer.summary`, plus the
        worker's ``pid`` and the ``started`` / ``finished`` times (s since the epoch).

    Raises:
        ValueError: bad settings or a buffer of other settings (both checked for every city
            before any process starts), two cities of one name, an unknown backend, Ray
            missing, or the cities that failed, each with its error.
    """
    import importlib.util

    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "ray" and importlib.util.find_spec("ray") is None:
        raise ValueError(RAY_MISSING)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    if not cities:
        raise ValueError("collect needs at least one city")
    # Every city's buffer is opened (created, or checked against the settings) before any process starts.
    names = []
    for city in cities:
        with CityBuffer.create(root, city, features=features, env=_env_settings(env, episode_seconds)) as buffer:
            names.append(buffer.city)  # released at once: the worker takes the writer lock
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"cities {twice} are given twice (each city's buffer has one writer); give each once")
    if not seeds:
        raise ValueError("collect needs at least one seed")
    for name in names:  # settings errors before any process starts
        for seed in seeds:
            episode_settings(controller, name, seed, epsilon, attack)
    tasks = [dict(scenario=c, controller=controller, seeds=list(seeds), epsilon=epsilon, attack=attack, features=list(features),
                  episode_seconds=episode_seconds, env=dict(env or {}), root=str(root), progress=progress, position=i + 1)
             for i, c in enumerate(cities)]  # fmt: skip
    run = _run_ray if backend == "ray" else _run_processes
    results, errors = run(tasks, names, workers, progress)
    if errors:
        raise ValueError("collection failed for " + "; ".join(f"{n}: {e}" for n, e in errors.items())
                         + (f" (finished: {sorted(results)})" if results else ""))  # fmt: skip
    return {n: results[n] for n in names}


def _run_processes(tasks: list[dict], names: list[str], workers: int, progress: bool):
    from concurrent.futures import as_completed

    results, errors = {}, {}
    # one process per city, as documented: a worker that finished its city before the other worker was up would
    # otherwise take the next city too (seen under load: two cities, one pid)
    with worker_pool(min(workers, len(tasks)), tasks_per_worker=1) as pool:
        futures = {pool.submit(_collect_task, t): n for t, n in zip(tasks, names, strict=True)}
        with tqdm(total=len(tasks), desc="cities", unit="city", disable=not progress, position=0) as bar:
            for future in as_completed(futures):
                name = futures[future]
                try:
                    results[name] = future.result()
                except Exception as err:  # noqa: BLE001 - reported with the city's name below
                    errors[name] = f"{type(err).__name__}: {err}"
                bar.update(1)
    return results, errors


def _run_ray(tasks: list[dict], names: list[str], workers: int, progress: bool):
    try:
        import ray
    except ImportError as err:
        raise ValueError(RAY_MISSING) from err
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=progress)
    try:
        # max_calls=1: a fresh worker process per city (libsumo's one simulation per process).
        remote = ray.remote(num_cpus=1, max_calls=1)(_collect_task)
        pending = {remote.remote(t): n for t, n in zip(tasks, names, strict=True)}
        results, errors = {}, {}
        with tqdm(total=len(tasks), desc="cities (ray)", unit="city", disable=not progress, position=0) as bar:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                name = pending.pop(done[0])
                try:
                    results[name] = ray.get(done[0])
                except Exception as err:  # noqa: BLE001 - a RayTaskError wraps the worker's error
                    cause = getattr(err, "cause", None) or err
                    errors[name] = f"{type(cause).__name__}: {cause}"
                bar.update(1)
    finally:
        if started:
            ray.shutdown()
    return results, errors

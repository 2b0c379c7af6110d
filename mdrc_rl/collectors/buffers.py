"""One on-disk replay buffer per city: clean transitions, one episode per folder, with provenance.

Layout, under ``<root>/<city>/`` (``<city>`` is the scenario's short name)::

    buffer.json                    settings every episode shares (format, scenario identity
                                   with file hashes, features, env settings)
    <episode name>/                one collected episode: a TensorDict memmap (meta.json and
        meta.json, *.memmap        one .memmap file per entry) with batch (T, N) = (decisions,
        episode.json               intersections), and episode.json: its settings (controller
                                   and checkpoint sha256, epsilon, attack, seed) and a summary

An episode's name is derived from its settings (``advanced_max_pressure__eps0.1__seed3--<hash>``,
the hash being that of every setting), so a resumed collection skips the episodes that
exist and writes the missing ones. An episode is written into ``.tmp-<name>-<pid>``, checked
complete (every memmap of its shape, then ``episode.json``) and renamed into place: a killed
run leaves at most a ``.tmp-*`` folder. One writer per buffer at a time:
:meth:`CityBuffer.create` takes the buffer's writer lock (``.writer.lock``, an ``flock``
held until :meth:`CityBuffer.close`, the end of a ``with`` block, or the writer's death) and
refuses a second writer; only the lock holder removes the ``.tmp-*`` folders a killed writer
left, and replaces an episode found incomplete.

Reading treats a buffer as untrusted (buffers are exchanged between machines):
:meth:`CityBuffer.episode` checks every file of an episode before mapping it and never
unpickles (:mod:`mdrc_rl.collectors.episode_files`).

Each row is one (decision, intersection): the keys ``BUFFER_*`` of :mod:`mdrc_rl.keys`
(clean state, phase in force, next clean state, action, whether it was explored, valid
mask, intersection, episode id, decision index, ``("next", "done")`` on the last decision).
:meth:`CityBuffer.trajectories` gives the same data in the trajectory-file format
(:func:`~mdrc_rl.collectors.load_trajectories`), so one trainer reads both.

Examples:
    >>> import tempfile, torch
    >>> buffer = CityBuffer.create(tempfile.mkdtemp(), "grid2x2", env={"episode_seconds": 60})
    >>> buffer.city, buffer.features, len(buffer.episodes())
    ('grid2x2', ('pressure', 'running'), 0)
    >>> settings = episode_settings("fixed_time", "grid2x2", seed=0)
    >>> name = buffer.add_episode(settings, dummy_episode(4, 2, 2)).name
    >>> name.startswith("fixed_time__eps0__seed0--"), buffer.transitions()
    (True, 8)
    >>> buffer.replay_buffer(batch_size=3).sample()["city"]
    'grid2x2'
    >>> buffer.trajectories()["states"].shape       # (E, T, N, 12, F)
    torch.Size([1, 4, 2, 12, 2])
    >>> buffer.windows(length=3, buffer=4)["states"].shape   # 2 starts x 2 intersections
    torch.Size([4, 3, 12, 2])
    >>> buffer.close()      # the writer lock is released: another writer may open it
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from mdrc_rl import keys
from mdrc_rl.collectors.episode_files import (
    check_episode_folder,
    read_episode_folder,
    read_json_file,
    row_layout,
)
from mdrc_rl.envs import DEFAULT_FEATURES
from mdrc_rl.io import WriterLock, write_json_atomic
from mdrc_rl.layout import MAX_PHASES, N_CHANNELS

FORMAT = "mdrc_rl.city_buffer"
FORMAT_VERSION = 1
SETTINGS_FILE = "buffer.json"
EPISODE_FILE = "episode.json"
TMP_PREFIX = ".tmp-"
LOCK_FILE = ".writer.lock"
#: Env settings that change the stored states (reward settings do not).
_ENV_KEYS = ("n_phases", "decision_interval", "yellow", "episode_seconds", "time_to_teleport")
_ROW_KEYS = tuple(row_layout(1))


def buffer_settings(scenario, features: Sequence[str] = DEFAULT_FEATURES, env: Mapping | None = None) -> dict:
    """The settings a city's buffer is keyed by: scenario identity (file hashes too), features, env.

    ``env`` holds any :class:`~mdrc_rl.configs.groups.EnvConfig` settings (``features`` there
    are ignored: the stored ones are ``features``); the reward settings are left out, and an
    ``episode_seconds`` of None becomes the scenario's length (the same data either way).

    Examples:
        >>> s = buffer_settings("grid2x2", env={"episode_seconds": 120})
        >>> s["city"], s["features"], s["env"]["episode_seconds"], s["env"]["decision_interval"]
        ('grid2x2', ['pressure', 'running'], 120.0, 15)
    """
    from mdrc_rl.envs.features import check_features
    from mdrc_rl.runs.grid import resolve_env, resolve_scenario, scenario_spec
    from mdrc_rl.scenarios import load_scenario
    from mdrc_rl.scenarios.load import scenario_label

    features = list(check_features(features))
    env_cfg = resolve_env({**dict(env or {}), "features": features})
    scenario_cfg = resolve_scenario(scenario)
    if env_cfg["episode_seconds"] is None:
        env_cfg["episode_seconds"] = float(load_scenario(scenario_spec(scenario_cfg)).duration)
    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "city": scenario_label(scenario_cfg),
        "scenario": scenario_cfg,
        "features": features,
        "env": {k: env_cfg[k] for k in _ENV_KEYS},
        "rows": "one per (decision, intersection); an episode's batch is (T, N)",
    }


def episode_settings(controller, city: str, seed: int, epsilon: float = 0.0, attack=None) -> dict:
    """An episode's collection settings: controller identity, epsilon, attack (None: clean), seed.

    ``controller`` is a name or a mapping (``name``, ``checkpoint`` or ``transfer_from``);
    its identity carries the checkpoint's sha256. ``attack`` is None, a config mapping or a
    spec (``"gaussian:scale=3.5"``), resolved with every default filled in.

    Examples:
        >>> s = episode_settings("advanced_max_pressure", "grid2x2", seed=3, epsilon=0.1, attack="gaussian:scale=3.5")
        >>> s["controller"]["name"], s["epsilon"], s["attack"], s["seed"]
        ('advanced_max_pressure', 0.1, {'name': 'gaussian', 'scale': 3.5}, 3)
    """
    from mdrc_rl.configs import option_from_spec, resolve_option
    from mdrc_rl.configs.checks import check_seed
    from mdrc_rl.runs.grid import controller_identity

    check_seed("seed", seed)
    epsilon = float(epsilon)
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be a probability in [0, 1], got {epsilon}")
    attack_cfg = option_from_spec("attack", attack) if isinstance(attack, str) else resolve_option("attack", attack)
    return {
        "controller": controller_identity(controller, city),
        "epsilon": epsilon,
        "attack": None if attack_cfg["name"] == "none" else attack_cfg,
        "seed": int(seed),
    }


def episode_name(settings: Mapping) -> str:
    """A readable folder name of an episode's settings, ending in their hash (so it is unique).

    Examples:
        >>> episode_name({"controller": {"name": "fixed_time", "checkpoint_sha256": None},
        ...               "epsilon": 0.1, "attack": None, "seed": 3})
        'fixed_time__eps0.1__seed3--...'
    """
    from mdrc_rl.runs.store import config_key
    from mdrc_rl.scenarios.load import scenario_label
    from mdrc_rl.transforms import attack_label

    controller = settings["controller"]
    parts = [controller["name"] + (f"_from_{scenario_label(controller['transfer_from'])}" if controller.get("transfer_from") else "")]
    parts.append(f"eps{float(settings['epsilon']):g}")
    if settings["attack"] is not None:
        parts.append(attack_label(settings["attack"]))
    parts.append(f"seed{int(settings['seed'])}")
    return "__".join(parts) + f"--{config_key(settings)[:10]}"


def episode_id(city: str, name: str) -> int:
    """A non-negative int64 id of a city's episode, from a hash of both (the same in every run).

    Examples:
        >>> episode_id("grid2x2", "fixed_time__eps0__seed0--0123456789") != episode_id("city", "fixed_time__eps0__seed0--0123456789")
        True
    """
    import hashlib

    return int(hashlib.sha256(f"{city}/{name}".encode()).hexdigest()[:15], 16)


def _differences(wanted: Mapping, found: Mapping, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ (nested mappings compared key by key)."""
    out = []
    for key in sorted(set(wanted) | set(found)):
        a, b = wanted.get(key), found.get(key)
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            out += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}")
    return out


def dummy_episode(steps: int, intersections: int, features: int, phases: int = 4) -> TensorDict:
    """An episode TensorDict of the buffer layout filled with small numbers (docs and tests)."""
    g = torch.Generator().manual_seed(steps * 1000 + intersections)
    states = torch.rand(steps + 1, intersections, N_CHANNELS, features, generator=g) * 10
    action = torch.randint(phases, (steps, intersections), generator=g)
    phase = torch.zeros(steps, intersections, MAX_PHASES)
    phase[..., 0] = 1.0
    return episode_rows(states[:-1], states[1:], phase, action, torch.zeros(steps, intersections, dtype=torch.bool),
                        torch.ones(intersections, N_CHANNELS, dtype=torch.bool))  # fmt: skip


def episode_rows(states, next_states, phases, actions, explored, valid) -> TensorDict:
    """The rows of one episode, batch (T, N), from per-decision tensors of every intersection.

    Args:
        states: Clean states (T, N, 12, F) at each decision.
        next_states: Clean states (T, N, 12, F) at the next decision.
        phases: The phase in force at each decision, one-hot (T, N, 8).
        actions: The phase chosen, (T, N).
        explored: Whether exploration chose it, bool (T, N).
        valid: Existing channels, bool (N, 12).

    The episode id is set by :meth:`CityBuffer.add_episode`.
    """
    t, n = states.shape[:2]
    done = torch.zeros(t, n, 1, dtype=torch.bool)
    done[-1] = True
    return TensorDict(
        {
            keys.BUFFER_STATE: states.float(),
            keys.BUFFER_NEXT_STATE: next_states.float(),
            keys.BUFFER_PHASE: phases.float(),
            keys.BUFFER_ACTION: actions.long(),
            keys.BUFFER_EXPLORED: explored.bool(),
            keys.BUFFER_VALID: valid.bool().expand(t, n, N_CHANNELS).clone(),
            keys.BUFFER_INTERSECTION: torch.arange(n).expand(t, n).clone(),
            keys.BUFFER_EPISODE: torch.zeros(t, n, dtype=torch.long),
            keys.BUFFER_DECISION: torch.arange(t).unsqueeze(1).expand(t, n).clone(),
            keys.BUFFER_NEXT_DONE: done,
        },
        batch_size=(t, n),
    )


class CityBuffer:
    """One city's on-disk replay buffer (see the module docstring for the layout).

    Use :meth:`create` to collect into a buffer (it is created, or an existing one with the
    same settings is reused; any other is refused; it holds the writer lock until
    :meth:`close`, so use it in a ``with`` block) and :meth:`open` to read one.
    """

    def __init__(self, path: Path, settings: dict, lock: WriterLock | None = None) -> None:
        self.path = Path(path)
        self.settings = settings
        self._lock = lock

    def close(self) -> None:
        """Release the writer lock (a buffer from :meth:`create`); it stays readable."""
        if self._lock is not None:
            self._lock.release()

    def __enter__(self) -> CityBuffer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ opening
    @classmethod
    def create(cls, root: str | Path, scenario, *, features: Sequence[str] = DEFAULT_FEATURES,
               env: Mapping | None = None) -> CityBuffer:  # fmt: skip
        """The buffer of ``scenario`` under ``root`` with these settings, created when missing, open for writing.

        Takes the buffer's writer lock (held until :meth:`close` or the process ends), then
        removes the ``.tmp-*`` folders a killed writer left.

        Raises:
            ValueError: ``<root>/<city>/`` holds a buffer of other settings (the message
                names the differing keys), something that is not a buffer, or a buffer
                another writer holds (the message names its pid).
        """
        settings = buffer_settings(scenario, features, env)
        path = Path(root) / settings["city"]
        if path.exists() and not (path / SETTINGS_FILE).is_file() and _foreign(path):
            raise ValueError(f"{path} exists and is not a city buffer (no {SETTINGS_FILE}); choose another root")
        path.mkdir(parents=True, exist_ok=True)
        lock = WriterLock(path / LOCK_FILE, f"the buffer {path}")
        try:
            _settle_settings(path, settings)
            for tmp in path.glob(TMP_PREFIX + "*"):  # no other writer lives: these are a killed one's
                shutil.rmtree(tmp, ignore_errors=True)
        except BaseException:
            lock.release()
            raise
        return cls(path, settings, lock)

    @classmethod
    def open(cls, path: str | Path) -> CityBuffer:
        """An existing buffer folder (``<root>/<city>``), for reading.

        Raises:
            ValueError: no ``buffer.json`` there, or not a buffer of this format version.
        """
        path = Path(path)
        file = path / SETTINGS_FILE
        if not file.is_file():
            raise ValueError(f"{path} is not a city buffer: no {SETTINGS_FILE} (collect one with `mdrc collect`)")
        settings = read_json_file(file, SETTINGS_FILE)
        if settings.get("format") != FORMAT or settings.get("version") != FORMAT_VERSION:
            raise ValueError(f"{file} is not an mdrc_rl city buffer of version {FORMAT_VERSION} "
                             f"(format {settings.get('format')!r}, version {settings.get('version')!r})")  # fmt: skip
        features, city = settings.get("features"), settings.get("city")
        if not isinstance(features, list) or not features or not all(isinstance(f, str) for f in features) \
                or not isinstance(city, str):  # fmt: skip
            raise ValueError(f"{file}: features {features!r} and city {city!r}; expected a non-empty list of names and a name")
        return cls(path, settings)

    # ------------------------------------------------------------------ contents
    @property
    def city(self) -> str:
        return self.settings["city"]

    @property
    def features(self) -> tuple[str, ...]:
        return tuple(self.settings["features"])

    def episodes(self) -> dict[str, dict]:
        """Every published episode: name -> its ``episode.json`` (settings and summary), by name.

        Reading one (:meth:`episode`) checks that it is complete.

        Raises:
            ValueError: an ``episode.json`` that is not a small JSON object.
        """
        out = {}
        for folder in sorted(p for p in self.path.iterdir() if p.is_dir() and not p.name.startswith(TMP_PREFIX)):
            file = folder / EPISODE_FILE
            if file.is_file():
                out[folder.name] = read_json_file(file, EPISODE_FILE)
        return out

    def __contains__(self, name: str) -> bool:
        """Whether an episode of this name is published (its folder holds ``episode.json``)."""
        return _plain_name(name) and (self.path / name / EPISODE_FILE).is_file()

    def episode(self, name: str) -> TensorDict:
        """One episode's rows, batch (T, N), memory-mapped read-only from disk after every file is checked.

        Raises:
            ValueError: no such episode, or an episode that is incomplete or not of this
                buffer's layout (see :func:`~mdrc_rl.collectors.episode_files.check_episode_folder`).
        """
        if name not in self:
            raise ValueError(f"no episode {name!r} in the buffer {self.path}; it holds {list(self.episodes())}")
        try:
            info = read_json_file(self.path / name / EPISODE_FILE, EPISODE_FILE)
            return read_episode_folder(self.path / name, info.get("decisions"), info.get("intersections"), len(self.features))
        except ValueError as err:
            raise ValueError(f"the episode {name!r} of the buffer {self.path} is refused: {err}. Remove its folder, "
                             "or collect into this buffer again (its writer replaces an episode it cannot read)") from err  # fmt: skip

    def is_intact(self, name: str) -> bool:
        """Whether the episode ``name`` is published and :meth:`episode` reads it (complete, of this layout, finite)."""
        try:
            self.episode(name)
        except ValueError:
            return False
        return True

    def transitions(self) -> int:
        """Rows in the buffer: decisions x intersections, summed over episodes."""
        return sum(int(info["transitions"]) for info in self.episodes().values())

    # ------------------------------------------------------------------ writing
    def add_episode(self, settings: Mapping, rows: TensorDictBase, summary: Mapping | None = None) -> Path:
        """Write one episode's rows (batch (T, N), see :func:`episode_rows`) under its settings' name.

        An intact episode that exists already is kept as it is (its folder is returned); one
        that is not (incomplete, damaged) is replaced.

        Raises:
            ValueError: rows of another layout (keys, features, or (T, N) unlike the episodes
                present), or a buffer not opened for writing (:meth:`create`).
        """
        if self._lock is None or not self._lock.held:
            raise ValueError(f"the buffer {self.path} is not open for writing: CityBuffer.create takes its writer lock")
        name = episode_name(settings)
        final = self.path / name
        if self.is_intact(name):
            return final
        self._check_rows(rows)
        rows = rows.clone()
        rows.set(keys.BUFFER_EPISODE, torch.full(rows.batch_size, episode_id(self.city, name), dtype=torch.long))
        info = {"name": name, "settings": dict(settings), "decisions": rows.batch_size[0],
                "intersections": rows.batch_size[1], "transitions": rows.numel(), **dict(summary or {})}  # fmt: skip
        tmp = self.path / f"{TMP_PREFIX}{name}-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            rows.memmap_(prefix=tmp)
            write_json_atomic(tmp / EPISODE_FILE, info)  # last: its presence marks a complete episode
            check_episode_folder(tmp, info["decisions"], info["intersections"], len(self.features))  # just before publishing
            if final.exists():  # published but unreadable: only the lock holder gets here
                os.rename(final, self.path / f"{TMP_PREFIX}incomplete-{name}-{os.getpid()}")
                shutil.rmtree(self.path / f"{TMP_PREFIX}incomplete-{name}-{os.getpid()}")
            _publish(tmp, final)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return final

    def _check_rows(self, rows: TensorDictBase) -> None:
        missing = [k for k in _ROW_KEYS if k not in rows.keys(include_nested=True)]
        if rows.batch_dims != 2 or missing:
            raise ValueError(f"an episode's rows have batch (T, N) and keys {list(_ROW_KEYS)}; got batch "
                             f"{tuple(rows.batch_size)}, missing {missing}")  # fmt: skip
        f = len(self.features)
        if rows.get(keys.BUFFER_STATE).shape[-2:] != (N_CHANNELS, f):
            raise ValueError(f"states must be (T, N, {N_CHANNELS}, {f}) for features {self.features}, "
                             f"got {tuple(rows.get(keys.BUFFER_STATE).shape)}")  # fmt: skip
        if not torch.isfinite(rows.get(keys.BUFFER_STATE)).all():
            raise ValueError("an episode's states contain NaN or infinite values")
        present = self.episodes()
        if present:
            first = next(iter(present.values()))
            if (first["decisions"], first["intersections"]) != tuple(rows.batch_size):
                raise ValueError(f"episodes of {self.path} have (T, N) = ({first['decisions']}, {first['intersections']}); "
                                 f"got {tuple(rows.batch_size)}")  # fmt: skip

    # ------------------------------------------------------------------ reading
    def rows(self, names: Sequence[str] | None = None) -> TensorDict:
        """All rows of the episodes ``names`` (all by default), flat (E*T*N,), in memory."""
        names = list(self.episodes()) if names is None else list(names)
        if not names:
            raise ValueError(f"the buffer {self.path} holds no episodes yet; collect some with `mdrc collect`")
        return torch.cat([self.episode(n).to_tensordict().reshape(-1) for n in names])

    def replay_buffer(self, batch_size: int = 16, generator: torch.Generator | None = None):
        """A :class:`torchrl.data.ReplayBuffer` over a :class:`~torchrl.data.TensorStorage` of every row.

        Each sample carries the city's name under ``"city"``: a buffer holds one city only,
        so a sample never mixes cities.
        """
        from torchrl.data import ReplayBuffer, TensorStorage

        data = self.rows()
        data.set_non_tensor(keys.BUFFER_CITY, self.city)
        return ReplayBuffer(storage=TensorStorage(data), batch_size=batch_size, generator=generator)

    def state_range(self, percentiles: Sequence[float] = (1, 50, 99)) -> dict[str, dict[str, float]]:
        """Per feature, over existing channels of every stored state: min, percentiles, max, mean.

        What the recovery model trained on this buffer has seen (congestion included or not).
        """
        data = self.rows()
        valid = data.get(keys.BUFFER_VALID)
        states = data.get(keys.BUFFER_STATE)
        out = {}
        for i, feature in enumerate(self.features):
            values = states[..., i][valid].numpy()
            row = {"min": float(values.min())}
            row.update({f"p{p:g}": float(v) for p, v in zip(percentiles, np.percentile(values, percentiles), strict=True)})
            row.update({"max": float(values.max()), "mean": float(values.mean())})
            out[feature] = row
        return out

    def trajectories(self, names: Sequence[str] | None = None) -> dict:
        """The episodes (all by default, by name) in the trajectory-file format of :func:`load_trajectories`.

        ``states`` (E, T, N, 12, F), ``phases`` (E, T, N, 8), ``valid`` (N, 12), ``features``,
        ``scenario`` (the city), ``controller`` (the names, joined by ``+`` when several),
        ``seeds`` (one per episode).
        """
        from mdrc_rl.collectors.trajectories import FORMAT as TRAJECTORIES

        episodes = self.episodes()
        names = list(episodes) if names is None else list(names)
        if not names:
            raise ValueError(f"the buffer {self.path} holds no episodes yet; collect some with `mdrc collect`")
        data = [self.episode(n) for n in names]
        shapes = sorted({tuple(d.batch_size) for d in data})
        if len(shapes) > 1:
            raise ValueError(f"the episodes of the buffer {self.path} have several (T, N): {shapes}; expected one")
        controllers = list(dict.fromkeys(episodes[n]["settings"]["controller"]["name"] for n in names))
        return {
            "format": TRAJECTORIES,
            "scenario": self.city,
            "controller": "+".join(controllers),
            "seeds": [int(episodes[n]["settings"]["seed"]) for n in names],
            "features": list(self.features),
            "states": torch.stack([d.get(keys.BUFFER_STATE).clone() for d in data]),
            "phases": torch.stack([d.get(keys.BUFFER_PHASE).clone() for d in data]),
            "valid": data[0].get(keys.BUFFER_VALID)[0].clone(),
        }

    def windows(self, length: int, buffer: int, names: Sequence[str] | None = None) -> TensorDict:
        """The training windows of the episodes ``names`` (all by default): see :func:`~mdrc_rl.collectors.windows.decision_windows`.

        ``length`` consecutive decisions of one intersection, from its last ``buffer``
        decisions, batch (M,): what the recovery trainers' replay buffers sample.
        """
        from mdrc_rl.collectors.windows import decision_windows

        return decision_windows(self.trajectories(names), length, buffer)

    def summary(self) -> dict:
        """Episodes, transitions and the state range, as the ``collect`` command prints them."""
        episodes = self.episodes()
        return {
            "city": self.city,
            "path": str(self.path),
            "episodes": len(episodes),
            "transitions": sum(int(i["transitions"]) for i in episodes.values()),
            "state_range": self.state_range() if episodes else {},
        }


def _publish(tmp: Path, final: Path) -> None:
    """Move a complete episode folder into place (one rename: it appears whole or not at all)."""
    os.rename(tmp, final)


def _settle_settings(path: Path, settings: dict) -> None:
    """Write a new buffer's settings, or check an existing buffer's against them (under the writer lock)."""
    from mdrc_rl.runs.store import identity

    file = path / SETTINGS_FILE
    if not file.is_file():
        if _foreign(path):
            raise ValueError(f"{path} exists and is not a city buffer (no {SETTINGS_FILE}); choose another root")
        write_json_atomic(file, settings)
        return
    found = CityBuffer.open(path).settings
    differ = _differences(identity(settings), identity(found))  # a city's files found elsewhere: the same buffer
    if differ:
        raise ValueError(
            f"the buffer {path} was collected with other settings ({', '.join(differ)} differ: "
            f"{', '.join(f'{k}={_get(found, k)!r}, requested {_get(settings, k)!r}' for k in differ)}); "
            "it is neither reused nor overwritten: collect into another root (--root) or remove it"
        )


def _foreign(path: Path) -> bool:
    """Whether a folder without ``buffer.json`` holds anything a writer did not leave."""
    return any(p for p in path.iterdir() if not p.name.startswith(TMP_PREFIX) and p.name != LOCK_FILE)


def _plain_name(name) -> bool:
    """Whether ``name`` can be an episode folder of a buffer (one path part, not a writer's temporary)."""
    return isinstance(name, str) and bool(name) and name not in (".", "..") and "/" not in name and "\\" not in name \
        and not name.startswith(TMP_PREFIX)  # fmt: skip


def _get(settings: Mapping, dotted: str):
    for part in dotted.split("."):
        settings = settings.get(part) if isinstance(settings, Mapping) else None
    return settings


def source_network(path: str | Path, city: str | None = None) -> dict:
    """What a training source's road network is, for a model's provenance.

    The city, and for a city buffer its scenario (the files and their sha256, as the buffer
    recorded them); for a city of a generated corpus (``mdrc corpus``) also that corpus: its
    folder, seed and the sha256 of its ``corpus.json``. A trajectory file gives its city only
    (``city`` when the caller has read the file already, else read from it).
    """
    import hashlib
    import json

    from mdrc_rl.scenarios.corpus import MANIFEST

    path = Path(path)
    if not (path / SETTINGS_FILE).is_file():
        return {"city": city if city is not None else str(load_training_data(path)["scenario"])}
    settings = CityBuffer.open(path).settings
    out = {"city": settings["city"], "scenario": settings["scenario"]}
    name = Path(str(settings["scenario"].get("name", "")))
    manifest = name.parent.parent / MANIFEST
    if name.suffix == ".sumocfg" and manifest.is_file():
        data = manifest.read_bytes()
        out["corpus"] = {"folder": str(manifest.parent), "seed": json.loads(data)["seed"],
                         "manifest_sha256": hashlib.sha256(data).hexdigest()}  # fmt: skip
    return out


def load_training_data(path: str | Path) -> dict:
    """Trajectories to train on: a city buffer folder read through :class:`CityBuffer`, or a trajectory file.

    Trajectory files are the legacy format, read alongside; both give the same dict.
    """
    from mdrc_rl.collectors.trajectories import load_trajectories

    path = Path(path)
    if path.is_dir():
        if not (path / "buffer.json").is_file():
            raise ValueError(f"{path} is a folder without buffer.json; expected a city buffer (mdrc collect) or a trajectory file")
        return CityBuffer.open(path).trajectories()
    if not path.is_file():
        raise ValueError(f"no city data at {path}; expected a buffer folder (runs/buffers/<city>) or a trajectory file")
    return load_trajectories(path)

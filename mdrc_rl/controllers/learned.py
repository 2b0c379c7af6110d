"""Learned controllers (Advanced-MPLight, Advanced-CoLight): networks, policies, checkpoints.

A controller checkpoint is a plain dict of tensors and primitives, read with
``torch.load(..., weights_only=True)`` (nothing in it is executed). It carries what the
network needs to be rebuilt and checked: the controller name, the scenario it was trained
on, the intersection count, the observation layout (features, phases, channels) and the
training config. Loading it into another scenario or layout is a ``ValueError``, unless
a zero-shot transfer is asked for explicitly (``transfer_from``, see :func:`load_controller`):
then only the layout must match, and CoLight's neighbour table is recomputed for the new
city (its weights do not depend on the number of intersections, only on the layout).

A checkpoint file is untrusted input: its sizes (intersections, phases, features, network
widths in ``model_kwargs``, CoLight's neighbour table) are checked against sane bounds
before the network is built, and its weights must have exactly the network's keys and
shapes and be finite; anything else is a ``ValueError`` naming the file and the field or
parameter at fault.

Examples:
    >>> sorted(LEARNED)
    ['advanced_colight', 'advanced_mplight']
"""

from __future__ import annotations

import math
import numbers
from importlib import resources
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Categorical
from torchrl.modules import QValueModule

from mdrc_rl import keys
from mdrc_rl.checkpoint_checks import check_keys, check_size, load_weights, read_checkpoint_file
from mdrc_rl.controllers.colight import CoLightQNet, nearest_neighbours
from mdrc_rl.controllers.mplight import FRAPQNet
from mdrc_rl.io import safe_name
from mdrc_rl.layout import MAX_PHASES, N_CHANNELS, phase_channels

FORMAT = "mdrc_rl.controller"
FORMAT_VERSION = 1
#: Learned controller -> (features it observes, reward it is trained on).
LEARNED: dict[str, tuple[tuple[str, ...], str]] = {
    "advanced_mplight": (("pressure", "running"), "pressure"),
    "advanced_colight": (("pressure", "running"), "queue"),
}
CHECKPOINT_DIR = Path(str(resources.files("mdrc_rl.controllers") / "checkpoints"))
#: The command that writes controller checkpoints (named in load errors).
WRITTEN_BY = "mdrc train-controller"
#: Most intersections a checkpoint may declare.
MAX_AGENTS = 4096
#: Most features per channel a layout may declare.
MAX_FEATURES = 64
#: Size settings each network accepts in ``model_kwargs`` and their allowed ranges; both
#: also take a positive finite float ``obs_scale``.
MODEL_SIZE_LIMITS: dict[str, dict[str, tuple[int, int]]] = {
    "advanced_mplight": {"embed_dim": (1, 4096), "hidden_dim": (1, 4096)},
    "advanced_colight": {"embed_dim": (1, 4096), "n_heads": (1, 64), "head_dim": (1, 4096)},
}
#: Neighbours each CoLight intersection attends over (itself included).
COLIGHT_NEIGHBOURS = 5
#: Keys every controller checkpoint has.
REQUIRED_KEYS = (
    "format", "format_version", "controller", "scenario", "n_agents", "layout", "model_kwargs",
    "neighbours", "state_dict",
)  # fmt: skip


def layout_of(env) -> dict:
    """The observation layout a checkpoint must match."""
    return {
        "features": list(env.features),
        "phase_names": list(env.phase_names),
        "n_channels": N_CHANNELS,
    }


def build_q_network(controller: str, layout: dict, n_agents: int, neighbours=None, **model_kwargs) -> nn.Module:
    """The Q-network of ``controller`` for a layout (and, for CoLight, a neighbour table)."""
    n_features = len(layout["features"])
    if controller == "advanced_mplight":
        return FRAPQNet(layout["phase_names"], n_features, **model_kwargs)
    if controller == "advanced_colight":
        if neighbours is None or neighbours.shape[0] != n_agents:
            raise ValueError("advanced_colight needs an (N, k) neighbour table for its N intersections")
        return CoLightQNet(neighbours, len(layout["phase_names"]), n_features, **model_kwargs)
    raise ValueError(f"unknown learned controller {controller!r}; expected one of {sorted(LEARNED)}")


def q_network_for_env(controller: str, env, n_neighbours: int = COLIGHT_NEIGHBOURS, **model_kwargs) -> nn.Module:
    """A fresh Q-network for ``env`` (CoLight's ``n_neighbours`` nearest from the env's positions)."""
    neighbours = nearest_neighbours(env.positions, k=n_neighbours) if controller == "advanced_colight" else None
    return build_q_network(controller, layout_of(env), env.n_agents, neighbours, **model_kwargs)


def q_policy(q_network: nn.Module, n_agents: int, n_phases: int) -> TensorDictSequential:
    """Greedy policy: Q-values, then argmax (TorchRL's QValueModule conventions)."""
    # Per-intersection spec: the module's batch dims (…, N) come from the Q-values.
    spec = Categorical(n_phases, dtype=torch.int64)
    del n_agents
    return TensorDictSequential(
        TensorDictModule(q_network, in_keys=[keys.OBSERVATION, keys.PHASE], out_keys=[keys.ACTION_VALUE]),
        QValueModule(
            action_value_key=keys.ACTION_VALUE,
            out_keys=[keys.ACTION, keys.ACTION_VALUE, keys.CHOSEN_ACTION_VALUE],
            spec=spec,
        ),
    )


def checkpoint_dict(controller: str, env, q_network: nn.Module, config: dict, model_kwargs: dict) -> dict:
    """Everything needed to rebuild and check a trained controller."""
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "controller": controller,
        "scenario": env.scenario.name,
        "n_agents": env.n_agents,
        "layout": layout_of(env),
        "model_kwargs": dict(model_kwargs),
        "neighbours": getattr(q_network, "neighbours", None),
        "state_dict": q_network.state_dict(),
        "config": config,
    }


def read_checkpoint(path: str | Path) -> dict:
    """Load a controller checkpoint safely (``weights_only=True``) and check its settings.

    Raises:
        ValueError: the file is missing, empty, truncated, not a torch file, holds objects
            that are not plain data, is not an mdrc_rl controller checkpoint, has another
            format version, or has settings out of range (see :func:`check_checkpoint_settings`).
    """
    data = read_checkpoint_file(path, FORMAT, "controller checkpoint", WRITTEN_BY)
    if data.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{path} has checkpoint format version {data.get('format_version')!r}; this "
            f"version of mdrc_rl reads {FORMAT_VERSION}"
        )
    check_checkpoint_settings(data, str(path))
    return data


def check_checkpoint_settings(data: dict, source: str = "controller checkpoint") -> None:
    """Check a checkpoint dict's sizes before a network is built from them.

    Args:
        data: The checkpoint dict (see :func:`checkpoint_dict`).
        source: Where it was read (the file), for messages.

    Raises:
        ValueError: a missing key; an unknown controller; ``n_agents`` not an int in [1,
            :data:`MAX_AGENTS`]; a layout with other keys, ``n_channels`` not 12, 1 to
            :data:`MAX_FEATURES` feature names or 1 to 8 valid phase names; unknown or out
            of range ``model_kwargs`` (:data:`MODEL_SIZE_LIMITS`); a CoLight neighbour
            table that is not an (n_agents, k) integer tensor of indices in [0, n_agents).

    Examples:
        >>> layout = {"features": ["pressure", "running"], "phase_names": ["WT_ET", "NT_ST"], "n_channels": 12}
        >>> data = dict.fromkeys(REQUIRED_KEYS)
        >>> data.update(controller="advanced_mplight", n_agents=4, layout=layout, model_kwargs={"hidden_dim": 10**9})
        >>> check_checkpoint_settings(data, "c.pt")
        Traceback (most recent call last):
        ...
        ValueError: c.pt: model_kwargs hidden_dim=1000000000 is out of range: expected an int in [1, 4096]
    """
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise ValueError(f"{source} lacks the controller checkpoint keys {missing}; it has {sorted(data)}")
    controller = data["controller"]
    if controller not in LEARNED:
        raise ValueError(f"{source} controller={controller!r}: expected one of {sorted(LEARNED)}")
    n_agents = check_size(data["n_agents"], "n_agents", 1, MAX_AGENTS, source)
    layout = data["layout"]
    check_keys(layout, ("features", "phase_names", "n_channels"), f"{source}: layout")
    if layout["n_channels"] != N_CHANNELS:
        raise ValueError(f"{source}: layout n_channels={layout['n_channels']!r}; expected {N_CHANNELS}")
    _check_names(layout["features"], "features", MAX_FEATURES, source)
    _check_names(layout["phase_names"], "phase_names", MAX_PHASES, source)
    for name in layout["phase_names"]:
        try:
            phase_channels(name)
        except ValueError as err:
            raise ValueError(f"{source}: layout phase_names holds {name!r}, not a phase: {err}") from err
    limits = MODEL_SIZE_LIMITS[controller]
    kwargs = data["model_kwargs"]
    check_keys(kwargs, (), f"{source}: model_kwargs of {controller}", optional=(*limits, "obs_scale"))
    for field, (low, high) in limits.items():
        if field in kwargs:
            check_size(kwargs[field], field, low, high, f"{source}: model_kwargs")
    scale = kwargs.get("obs_scale", 1.0)
    if isinstance(scale, bool) or not isinstance(scale, numbers.Real) or not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"{source}: model_kwargs obs_scale={scale!r}: expected a positive finite float")
    _check_neighbours(data["neighbours"], controller, n_agents, source)


def _check_names(names: object, field: str, most: int, source: str) -> None:
    if not isinstance(names, list | tuple) or not 1 <= len(names) <= most or not all(isinstance(n, str) for n in names):
        raise ValueError(f"{source}: layout {field}={names!r}: expected a list of 1 to {most} names")


def _check_neighbours(neighbours: object, controller: str, n_agents: int, source: str) -> None:
    """CoLight gathers rows by these indices: a bad table would index out of the batch."""
    if controller != "advanced_colight":
        if neighbours is not None:
            raise ValueError(f"{source}: a {controller} checkpoint has no neighbour table, got {type(neighbours).__name__}")
        return
    if not isinstance(neighbours, torch.Tensor) or neighbours.is_floating_point() or neighbours.dtype == torch.bool:
        raise ValueError(f"{source}: neighbours must be an integer tensor, got {neighbours!r:.80}")
    if neighbours.dim() != 2 or neighbours.shape[0] != n_agents or not 1 <= neighbours.shape[1] <= n_agents:
        raise ValueError(
            f"{source}: neighbours has shape {tuple(neighbours.shape)}; expected ({n_agents}, k) "
            f"with 1 <= k <= {n_agents} for its {n_agents} intersections"
        )
    if bool(((neighbours < 0) | (neighbours >= n_agents)).any()):
        raise ValueError(f"{source}: neighbours holds indices outside [0, {n_agents}) for its {n_agents} intersections")


def check_matches(data: dict, env, source: str) -> None:
    """Refuse a checkpoint made for another scenario, intersection count or layout."""
    problems = []
    if data["scenario"] != env.scenario.name:
        problems.append(f"scenario {data['scenario']!r} != env's {env.scenario.name!r}")
    if data["n_agents"] != env.n_agents:
        problems.append(f"{data['n_agents']} intersections != env's {env.n_agents}")
    if data["layout"] != layout_of(env):
        problems.append(f"layout {data['layout']} != env's {layout_of(env)}")
    if problems:
        raise ValueError(f"controller checkpoint {source} does not fit this env: " + "; ".join(problems))


def q_network_from_checkpoint(data: dict, source: str = "controller checkpoint") -> nn.Module:
    """The Q-network of a checkpoint dict, with its weights, in eval mode.

    Args:
        data: The checkpoint dict (see :func:`checkpoint_dict`).
        source: Where it was read (the file), for messages.

    Raises:
        ValueError: settings out of range (see :func:`check_checkpoint_settings`, checked
            before the network is built); weights with missing or unknown entries, another
            shape than the network's, or NaN / infinite values; a CoLight state_dict whose
            neighbour table differs from the checkpoint's.
    """
    check_checkpoint_settings(data, source)
    net = build_q_network(
        data["controller"], data["layout"], data["n_agents"], data.get("neighbours"), **data["model_kwargs"]
    )
    load_weights(net, data["state_dict"], source)
    if data["neighbours"] is not None and not torch.equal(net.neighbours, data["neighbours"].long()):
        raise ValueError(f"{source}: state_dict 'neighbours' differs from the checkpoint's neighbour table")
    return net.eval()


def policy_from_checkpoint(data: dict, source: str = "controller checkpoint") -> TensorDictSequential:
    """The greedy policy of a checkpoint dict (errors: see :func:`q_network_from_checkpoint`)."""
    net = q_network_from_checkpoint(data, source)
    return q_policy(net, data["n_agents"], len(data["layout"]["phase_names"]))


def check_layout(data: dict, env, source: str) -> None:
    """Refuse a checkpoint whose observation layout (features, phases, channels) is not the env's."""
    want = layout_of(env)
    diff = [f"{k} {data['layout'].get(k)!r} != env's {want[k]!r}" for k in want if data["layout"].get(k) != want[k]]
    if diff:
        raise ValueError(
            f"controller checkpoint {source} has another observation layout than this env, so it "
            f"cannot run here (not even zero-shot): " + "; ".join(diff)
        )


def transfer_q_network(data: dict, env, source: str = "controller checkpoint") -> nn.Module:
    """A checkpoint's Q-network moved, with the same weights, onto another city's ``env``.

    Advanced-MPLight's FRAP net is shared by all intersections: it is rebuilt as is.
    Advanced-CoLight's weights are shared by all intersections and neighbours too (the
    attention runs over a fixed k); only its neighbour table belongs to a city, so it is
    recomputed from ``env.positions`` with the checkpoint's k. A weight whose shape
    changes with the intersection count refuses the transfer (none does today).

    Args:
        data: The checkpoint dict (see :func:`checkpoint_dict`), of any scenario.
        env: The target env; it must have the checkpoint's layout (:func:`check_layout`).
        source: Where it was read (the file), for messages.

    Raises:
        ValueError: the checkpoint is invalid (see :func:`q_network_from_checkpoint`); its
            layout differs from the env's; a CoLight checkpoint on a city with fewer than k
            intersections; a weight whose shape depends on the intersection count.
    """
    source_net = q_network_from_checkpoint(data, source)
    check_layout(data, env, source)
    controller, kwargs = data["controller"], data["model_kwargs"]
    if controller != "advanced_colight":
        return source_net
    k = source_net.neighbours.shape[1]
    if env.n_agents < k:
        raise ValueError(
            f"{source}: advanced_colight attends over each intersection's {k} nearest, so it needs "
            f"at least {k} intersections for a zero-shot transfer; this city ({env.scenario.name!r}) "
            f"has {env.n_agents}. Use advanced_mplight (any number of intersections) or train "
            f"advanced_colight on this city"
        )
    target = q_network_for_env(controller, env, n_neighbours=k, **kwargs)
    weights = {name: t for name, t in source_net.state_dict().items() if name != "neighbours"}
    own = target.state_dict()
    sized = [f"{n} {tuple(t.shape)} -> {tuple(own[n].shape)}" for n, t in weights.items() if t.shape != own[n].shape]
    if sized:
        raise ValueError(
            f"{source}: {controller} cannot transfer from {data['n_agents']} to {env.n_agents} "
            f"intersections: the weights {sized} depend on the intersection count"
        )
    target.load_state_dict({**own, **weights})
    return target.eval()


def shipped_checkpoint(controller: str, scenario: str) -> Path:
    """Path of the checkpoint shipped in the package for a controller and scenario.

    Raises:
        ValueError: either is not a plain file name (the file would lie outside the package).
    """
    return CHECKPOINT_DIR / f"{safe_name(controller, 'controller')}__{safe_name(scenario, 'scenario')}.pt"


def transfer_checkpoint(name: str, transfer_from: str | Path) -> Path:
    """The checkpoint file ``transfer_from`` names: an existing file, or a city's shipped one.

    Raises:
        ValueError: it is neither an existing file nor a scenario with a shipped ``name``
            checkpoint (the shipped ones are listed).
    """
    if Path(transfer_from).is_file():
        return Path(transfer_from)
    try:
        path = shipped_checkpoint(name, str(transfer_from))
    except ValueError:  # a missing file's path, not a city's name
        path = None
    if path is None or not path.is_file():
        raise ValueError(
            f"transfer_from={str(transfer_from)!r} is neither a checkpoint file nor a city with a "
            f"shipped {name} checkpoint; shipped for: {_shipped_cities(name)}"
        )
    return path


def controller_checkpoint(name: str, scenario: str, transfer_from: str | Path | None = None) -> Path | None:
    """The checkpoint file a controller loads on ``scenario`` (``None`` for a rule-based one).

    Args:
        name: A controller name (see ``mdrc_rl.controllers.CONTROLLERS``).
        scenario: The city it runs on.
        transfer_from: A city or checkpoint file to run zero-shot (see :func:`load_controller`).

    Raises:
        ValueError: an unknown name; ``transfer_from`` for a rule-based controller or
            naming no checkpoint (see :func:`transfer_checkpoint`).

    Examples:
        >>> controller_checkpoint("advanced_mplight", "grid2x2", transfer_from="jinan_1").name
        'advanced_mplight__jinan_1.pt'
        >>> controller_checkpoint("max_pressure", "grid2x2") is None
        True
    """
    from mdrc_rl.controllers.factory import required_features  # factory imports this module

    required_features(name)
    if name not in LEARNED:
        if transfer_from is not None:
            raise ValueError(
                f"transfer_from={str(transfer_from)!r} applies only to learned controllers "
                f"{sorted(LEARNED)}; {name!r} is rule-based and has no checkpoint"
            )
        return None
    if transfer_from is not None:
        return transfer_checkpoint(name, transfer_from)
    return shipped_checkpoint(name, scenario)


def _shipped_cities(name: str) -> list[str]:
    return sorted(p.stem.split("__", 1)[1] for p in CHECKPOINT_DIR.glob(f"{name}__*.pt"))


def load_controller(
    name: str,
    scenario: str | None = None,
    *,
    path: str | Path | None = None,
    env=None,
    transfer_from: str | Path | None = None,
):
    """A trained controller as a greedy TensorDict policy.

    Args:
        name: ``"advanced_mplight"`` or ``"advanced_colight"``.
        scenario: Load the checkpoint shipped for this scenario (with ``transfer_from``:
            the env's scenario, checked against it).
        path: Or load this checkpoint file.
        env: If given, the checkpoint must fit it (scenario, intersections, layout).
        transfer_from: Run a checkpoint of another city zero-shot on ``env`` (required):
            a scenario with a shipped checkpoint, or a checkpoint file. Its scenario and
            intersection count may differ from the env's; its layout may not (see
            :func:`transfer_q_network`).

    Raises:
        ValueError: unknown name, no shipped checkpoint for the scenario, or a checkpoint
            that is corrupt, not ours, or made for another scenario or layout; with
            ``transfer_from``: no env, a ``path`` too, another layout, or a CoLight
            checkpoint on a city with fewer intersections than its neighbour count.

    Examples:
        >>> import mdrc_rl
        >>> env = mdrc_rl.make_env("grid2x2", episode_seconds=60)
        >>> policy = load_controller("advanced_mplight", env=env, transfer_from="jinan_1")
        >>> env.rollout(2, policy)["agents", "action"].shape
        torch.Size([2, 4])
        >>> env.close()
    """
    if name not in LEARNED:
        raise ValueError(f"unknown learned controller {name!r}; expected one of {sorted(LEARNED)}")
    if transfer_from is not None:
        return _load_transferred(name, scenario, path, env, transfer_from)
    if path is None:
        if scenario is None:
            raise ValueError("give a scenario (shipped checkpoint) or a checkpoint path")
        path = shipped_checkpoint(name, scenario)
        if not path.is_file():
            shipped = sorted(p.stem for p in CHECKPOINT_DIR.glob(f"{name}__*.pt"))
            raise ValueError(
                f"no shipped {name} checkpoint for scenario {scenario!r}; shipped: {shipped}. "
                f"Train one with `mdrc train-controller --scenario {scenario} --controller {name}`, "
                f"or run a checkpoint of another city zero-shot with transfer_from=<city> "
                f"(config: controller.transfer_from=<city>)"
            )
    data = _read_named(name, path)
    if scenario is not None and data["scenario"] != scenario:
        raise ValueError(f"{path} was trained on {data['scenario']!r}, not {scenario!r}")
    if env is not None:
        check_matches(data, env, str(path))
    return policy_from_checkpoint(data, str(path))


def _read_named(name: str, path: str | Path) -> dict:
    data = read_checkpoint(path)
    if data["controller"] != name:
        raise ValueError(f"{path} holds a {data['controller']} controller, not {name}")
    return data


def _load_transferred(name: str, scenario, path, env, transfer_from) -> TensorDictSequential:
    if env is None:
        raise ValueError(f"transfer_from={str(transfer_from)!r} needs the env the checkpoint is to run on (env=...)")
    if path is not None:
        raise ValueError(f"give either path={str(path)!r} or transfer_from={str(transfer_from)!r}, not both")
    if scenario is not None and scenario != env.scenario.name:
        raise ValueError(f"scenario {scenario!r} is not the env's {env.scenario.name!r}")
    by_city = not Path(transfer_from).is_file()
    source = transfer_checkpoint(name, transfer_from)
    data = _read_named(name, source)
    if by_city and data["scenario"] != transfer_from:
        raise ValueError(f"{source} was trained on {data['scenario']!r}, not {transfer_from!r}")
    net = transfer_q_network(data, env, str(source))
    return q_policy(net, env.n_agents, len(env.phase_names))

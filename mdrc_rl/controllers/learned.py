"""Learned controllers (Advanced-MPLight, Advanced-CoLight): networks, policies, checkpoints.

A controller checkpoint is a plain dict of tensors and primitives, read with
``torch.load(..., weights_only=True)`` (nothing in it is executed). It carries what the
network needs to be rebuilt and checked: the controller name, the scenario it was trained
on, the intersection count, the observation layout (features, phases, channels) and the
training config. Loading it into another scenario or layout is a ``ValueError``.

Examples:
    >>> sorted(LEARNED)
    ['advanced_colight', 'advanced_mplight']
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Categorical
from torchrl.modules import QValueModule

from mdrc_rl import keys
from mdrc_rl.controllers.colight import CoLightQNet, nearest_neighbours
from mdrc_rl.controllers.mplight import FRAPQNet
from mdrc_rl.envs.topology import N_CHANNELS
from mdrc_rl.io import load_plain

FORMAT = "mdrc_rl.controller"
FORMAT_VERSION = 1
#: Learned controller -> (features it observes, reward it is trained on).
LEARNED: dict[str, tuple[tuple[str, ...], str]] = {
    "advanced_mplight": (("pressure", "running"), "pressure"),
    "advanced_colight": (("pressure", "running"), "queue"),
}
CHECKPOINT_DIR = Path(str(resources.files("mdrc_rl.controllers") / "checkpoints"))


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


def q_network_for_env(controller: str, env, **model_kwargs) -> nn.Module:
    """A fresh Q-network for ``env`` (CoLight's neighbours from the env's positions)."""
    neighbours = nearest_neighbours(env.positions, k=5) if controller == "advanced_colight" else None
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
    """Load a controller checkpoint safely (``weights_only=True``) and check its format.

    Raises:
        ValueError: the file is missing, corrupt, not a torch file, holds objects that are
            not plain data, or is not an mdrc_rl controller checkpoint.
    """
    data = load_plain(path, FORMAT, "controller checkpoint")
    if data.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{path} has checkpoint format version {data.get('format_version')!r}; this "
            f"version of mdrc_rl reads {FORMAT_VERSION}"
        )
    return data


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


def policy_from_checkpoint(data: dict) -> TensorDictSequential:
    """The greedy policy of a checkpoint dict."""
    net = build_q_network(
        data["controller"], data["layout"], data["n_agents"], data.get("neighbours"), **data["model_kwargs"]
    )
    try:
        net.load_state_dict(data["state_dict"])
    except RuntimeError as err:
        raise ValueError(f"checkpoint weights do not fit the {data['controller']} network: {err}") from err
    net.eval()
    return q_policy(net, data["n_agents"], len(data["layout"]["phase_names"]))


def shipped_checkpoint(controller: str, scenario: str) -> Path:
    """Path of the checkpoint shipped in the package for a controller and scenario."""
    return CHECKPOINT_DIR / f"{controller}__{scenario}.pt"


def load_controller(name: str, scenario: str | None = None, *, path: str | Path | None = None, env=None):
    """A trained controller as a greedy TensorDict policy.

    Args:
        name: ``"advanced_mplight"`` or ``"advanced_colight"``.
        scenario: Load the checkpoint shipped for this scenario.
        path: Or load this checkpoint file.
        env: If given, the checkpoint must fit it (scenario, intersections, layout).

    Raises:
        ValueError: unknown name, no shipped checkpoint for the scenario, or a checkpoint
            that is corrupt, not ours, or made for another scenario or layout.
    """
    if name not in LEARNED:
        raise ValueError(f"unknown learned controller {name!r}; expected one of {sorted(LEARNED)}")
    if path is None:
        if scenario is None:
            raise ValueError("give a scenario (shipped checkpoint) or a checkpoint path")
        path = shipped_checkpoint(name, scenario)
        if not path.is_file():
            shipped = sorted(p.stem for p in CHECKPOINT_DIR.glob(f"{name}__*.pt"))
            raise ValueError(
                f"no shipped {name} checkpoint for scenario {scenario!r}; shipped: {shipped}. "
                f"Train one with `mdrc train-controller --scenario {scenario} --controller {name}`"
            )
    data = read_checkpoint(path)
    if data["controller"] != name:
        raise ValueError(f"{path} holds a {data['controller']} controller, not {name}")
    if scenario is not None and data["scenario"] != scenario:
        raise ValueError(f"{path} was trained on {data['scenario']!r}, not {scenario!r}")
    if env is not None:
        check_matches(data, env, str(path))
    return policy_from_checkpoint(data)
